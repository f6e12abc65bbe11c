"""Decoded experts and their device-ready factors, least recently used out first, bounded in bytes.

``cachetools.LRUCache`` (the project's one LRU) with each entry's size given by the caller
(a tensor's bytes are known where it is made, not cheaply from the object) and a lock, since
``prepare(background=True)`` fills it from another thread.
"""

from __future__ import annotations

import threading
from typing import Any

from cachetools import LRUCache

__all__ = ["ByteLRU"]


class ByteLRU:
    """An LRU bounded by the bytes of its values (entries bigger than the bound are not kept)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: LRUCache[Any, tuple[Any, int]] = LRUCache(maxsize=capacity, getsizeof=lambda item: item[1])
        self._lock = threading.Lock()

    @property
    def nbytes(self) -> int:
        return int(self._items.currsize)

    def get(self, key: Any) -> Any:
        with self._lock:
            item = self._items.get(key)
        return None if item is None else item[0]

    def put(self, key: Any, value: Any, nbytes: int) -> None:
        with self._lock:
            self._items.pop(key, None)
            if nbytes <= self.capacity:
                self._items[key] = (value, nbytes)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)
