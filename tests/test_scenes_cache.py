"""KeptCache: one build per key while kept, the oldest dropped first, safe from two threads."""

from __future__ import annotations

import threading

from scenes.cache import KeptCache


def test_builds_once_keeps_the_newest_and_drops_the_oldest():
    cache, builds = KeptCache(2), []

    def build(k):
        builds.append(k)
        return k * 10

    assert [cache.get_or_build(k, lambda k=k: build(k)) for k in (1, 1, 2, 1)] == [10, 10, 20, 10]
    assert builds == [1, 2]
    cache.get_or_build(3, lambda: build(3))  # drops 1, the oldest
    assert cache.get_or_build(2, lambda: build(2)) == 20 and cache.get_or_build(1, lambda: build(1)) == 10
    assert builds == [1, 2, 3, 1]
    cache.clear()
    cache.get_or_build(2, lambda: build(2))
    assert builds[-1] == 2


def test_two_threads_get_one_value_per_key():
    cache, out = KeptCache(4), []
    start = threading.Barrier(2)

    def worker():
        start.wait()
        out.append([cache.get_or_build(k, lambda k=k: ("v", k)) for k in range(4)])

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert out[0] == out[1] == [("v", k) for k in range(4)]
    assert len(cache._items) == 4
