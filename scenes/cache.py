"""A thread-safe cache that keeps the newest few values: texture atlases (:func:`scenes.mesh.atlas_for`) and
the generator's built scenes, which a serial run fills from two threads (its lookahead)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class KeptCache(Generic[V]):
    """key -> value, at most ``size`` entries, the oldest dropped first.

    :meth:`get_or_build` builds outside the lock, so a slow build never blocks the other thread's lookups;
    two threads building one key at once both build it, and the later value is kept (builds here are
    deterministic, so the two are equal)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: dict[Hashable, V] = {}
        self._lock = threading.Lock()

    def get_or_build(self, key: Hashable, build: Callable[[], V]) -> V:
        with self._lock:
            if key in self._items:
                return self._items[key]
        value = build()
        with self._lock:
            self._items.pop(key, None)
            while len(self._items) >= self.size:
                self._items.pop(next(iter(self._items)))
            self._items[key] = value
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
