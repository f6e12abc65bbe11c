"""An LRU bounded by bytes, for decoded experts and their device-ready factors.

(``cachetools`` has no byte-bounded LRU with an explicit size per entry and is not a
dependency; this is 40 lines.)
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

__all__ = ["ByteLRU"]


class ByteLRU:
    """An LRU bounded by the bytes of its values (entries bigger than the bound are not kept)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[Any, tuple[Any, int]] = OrderedDict()
        self.nbytes = 0
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
            return item[0]

    def put(self, key: Any, value: Any, nbytes: int) -> None:
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self.nbytes -= old[1]
            if nbytes > self.capacity:
                return
            self._items[key] = (value, nbytes)
            self.nbytes += nbytes
            while self.nbytes > self.capacity:
                _, (_, n) = self._items.popitem(last=False)
                self.nbytes -= n

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.nbytes = 0

    def __len__(self) -> int:
        return len(self._items)
