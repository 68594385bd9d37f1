"""The one cache rule (icjax._cache): least recently used out first, identity keys that keep
their object alive."""

import gc
import weakref

import pytest

from icjax._cache import LRU, Same


def test_lru_evicts_the_least_recently_used_and_builds_once():
    built = []
    cache = LRU(2)

    def make(v):
        built.append(v)
        return v * 10

    assert cache.get("a", lambda: make(1)) == 10
    assert cache.get("b", lambda: make(2)) == 20
    assert cache.get("a", lambda: make(99)) == 10  # a hit: not rebuilt, now the most recent
    assert cache.get("c", lambda: make(3)) == 30  # evicts "b", the least recently used
    assert "a" in cache and "c" in cache and "b" not in cache and len(cache) == 2
    assert built == [1, 2, 3]
    cache.clear()
    assert len(cache) == 0
    with pytest.raises(ValueError, match="maxsize"):
        LRU(0)


def test_same_is_identity_and_holds_its_object():
    class Thing:
        pass

    a, b = Thing(), Thing()
    assert Same(a) == Same(a) and Same(a) != Same(b) and hash(Same(a)) == hash(Same(a))
    cache = LRU(4)
    cache.get((Same(a), 1), lambda: "entry")
    alive = weakref.ref(a)
    del a
    gc.collect()
    assert alive() is not None  # the key keeps it: its id cannot be reused by another object
    cache.clear()
    gc.collect()
    assert alive() is None
