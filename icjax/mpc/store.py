"""The MPC's QPs by horizon length, with their solver workspaces, under one memory budget.

A shrinking horizon ``N_k = min(N, M - k)`` needs one QP per length (fixed data: the Hessian,
the constraint matrices, their factorisations in the backend's workspace). At ``N = 800`` these
do not all fit in memory, and a study holds many MPCs (one per horizon, per weight): so every
`QPStore` of the process shares one budget, ``CACHE_BYTES``. This is the library's one cache
bounded by bytes rather than by entries (`icjax._cache`), because a QP's size varies by orders
of magnitude with ``N``. Eviction: the asking store's least recently used QP first, then the
least recently used QP of the store holding the most. A store is owned by its `MPC`; the set of
live stores is a ``WeakSet`` (a collected MPC's QPs leave the budget with it).
"""

from __future__ import annotations

import weakref
from typing import Callable

import numpy as np

__all__ = ["QPStore", "CACHE_BYTES", "nbytes"]

#: the memory the per-horizon QPs of all MPCs of the process hold together
CACHE_BYTES = 2 * 2**30

#: every store alive in the process (their QPs share CACHE_BYTES)
_LIVE: "weakref.WeakSet[QPStore]" = weakref.WeakSet()


def nbytes(qp) -> int:
    """An estimate of a QP's memory with its solver workspaces: its arrays, three times (the
    backends copy and factorise ``H`` and ``C``)."""
    arrays = [a for a in vars(qp).values() if isinstance(a, np.ndarray) or hasattr(a, "data")]
    size = sum(a.nbytes if isinstance(a, np.ndarray) else a.data.nbytes for a in arrays)
    return 3 * int(size)


class QPStore:
    """The QPs of one MPC by horizon length (most recently used last) and their workspaces."""

    def __init__(self):
        self._qps: dict = {}
        _LIVE.add(self)

    def __len__(self) -> int:
        return len(self._qps)

    @property
    def nbytes(self) -> int:
        return sum(q.nbytes for q in self._qps.values())

    def get(self, N: int, build: Callable[[int], object]):
        """The QP of horizon ``N``, built by ``build(N)`` (making room for it) if absent."""
        qp = self._qps.pop(N, None)
        if qp is None:
            qp = build(N)
            qp.nbytes = nbytes(qp)
            self._make_room(qp.nbytes)
        self._qps[N] = qp
        return qp

    @staticmethod
    def workspace(qp, backend, thread: int = 0):
        """``backend``'s workspace for ``qp``: one per thread where the backend runs in parallel
        (a second thread's copy holds its factorisations again, which the QP's size counts)."""
        key = (backend.name, thread if backend.parallel else 0)
        if key not in qp.cache:
            if qp.cache:
                qp.nbytes += 2 * qp.nbytes // 3
            qp.cache[key] = backend.workspace(qp)
        return qp.cache[key]

    def clear(self) -> None:
        self._qps.clear()

    def _make_room(self, size: int) -> None:
        """Evict QPs until ``size`` more bytes fit in ``CACHE_BYTES`` over every live store."""
        live = list(_LIVE)
        total = sum(s.nbytes for s in live)
        while total + size > CACHE_BYTES:
            victim = self if self._qps else max(live, key=lambda s: s.nbytes)
            if not victim._qps:
                return
            total -= victim._qps.pop(next(iter(victim._qps))).nbytes
