"""The library's one cache rule: a bounded mapping that evicts the least recently used entry.

What is cached is what took long to build and is asked for again with the same inputs: the
compiled Monte Carlo chunks and family probes (`icjax.monte_carlo`: a repeated or resumed
study does not recompile), an MPC's compiled plant functions, the vehicle's discovered designs
(`icjax.quadrotor.designs` at other horizons). Each such cache is an `LRU` owned by the module
or object it serves, with a bound on its number of entries; ``cache.clear()`` empties it.
The one cache bounded by bytes instead is the MPC's QPs by horizon length (`icjax.mpc.store`):
a QP's size grows with its horizon by orders of magnitude, so a count would not bound memory.

Keys are values (tuples of numbers, strings, bytes) or, for objects compared by identity
(functions, controllers: pytrees of arrays are not hashable), `Same` wrappers, which hold the
object itself: while the entry exists the object is alive, so no other object can be mistaken
for it (a bare ``id()`` can be reused once its object is collected).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable

__all__ = ["LRU", "Same"]


class Same:
    """A key part that is equal only to the same object (``is``), and keeps that object alive."""

    __slots__ = ("obj",)

    def __init__(self, obj: Any):
        self.obj = obj

    def __hash__(self) -> int:
        return id(self.obj)

    def __eq__(self, other) -> bool:
        return isinstance(other, Same) and other.obj is self.obj

    def __repr__(self) -> str:
        return f"Same({type(self.obj).__name__})"


class LRU:
    """At most ``maxsize`` entries; the least recently used one goes first."""

    def __init__(self, maxsize: int):
        if int(maxsize) < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize!r}")
        self.maxsize = int(maxsize)
        self._data: OrderedDict = OrderedDict()

    def get(self, key, make: Callable[[], Any]):
        """The entry of ``key``, built by ``make()`` if absent (evicting the least recently used)."""
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        value = make()
        self._data[key] = value
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)
        return value

    def clear(self) -> None:
        self._data.clear()

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key) -> bool:
        return key in self._data
