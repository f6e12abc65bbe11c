"""The reader-writer lock between forward passes (readers) and switches (the writer)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

__all__ = ["RWLock"]


class RWLock:
    """Many readers (forward passes) or one writer (a switch), phase-fair.

    A waiting writer blocks new readers (a switch is not starved by a stream of forward
    passes), and the readers that queued while a writer held the lock go first when it
    releases (back-to-back switches do not starve inference). Reads nest within a thread.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._readers = 0
        self._readers_waiting = 0
        self._writer = False
        self._writers_waiting = 0
        self._reader_turn = False
        self._local = threading.local()

    def read_depth(self) -> int:
        return int(getattr(self._local, "depth", 0))

    @contextlib.contextmanager
    def read(self) -> Iterator[None]:
        depth = self.read_depth()
        if depth == 0:
            with self._cond:
                self._readers_waiting += 1
                try:
                    while self._writer or (self._writers_waiting and not self._reader_turn):
                        self._cond.wait()
                    self._readers += 1
                finally:
                    self._readers_waiting -= 1
                    if self._readers_waiting == 0 and self._reader_turn:
                        self._reader_turn = False
                        self._cond.notify_all()
        self._local.depth = depth + 1
        try:
            yield
        finally:
            self._local.depth = depth
            if depth == 0:
                with self._cond:
                    self._readers -= 1
                    if self._readers == 0:
                        self._cond.notify_all()

    @contextlib.contextmanager
    def write(self) -> Iterator[None]:
        with self._cond:
            self._writers_waiting += 1
            try:
                while self._writer or self._readers or self._reader_turn:
                    self._cond.wait()
            finally:
                self._writers_waiting -= 1
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._reader_turn = self._readers_waiting > 0
                self._cond.notify_all()
