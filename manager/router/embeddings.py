"""EmbeddingStore: catalog embeddings cached in memory and on disk, per model."""

from __future__ import annotations

import contextlib
import hashlib
import os
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from filelock import FileLock


class EmbeddingStore:
    """Catalog embeddings by (model, normalized instruction), in memory and in one ``.npz`` file.

    The file holds ``keys`` (sha256 of the normalized instruction, ascii) and ``vectors``
    (float32). Writers take an exclusive ``flock`` on ``<key>.lock``, merge with what is
    on disk, and publish with an atomic rename, so concurrent robots never read a torn
    file and never lose each other's entries. A corrupt or unreadable file is ignored
    (the embeddings are recomputed), never fatal: it is a cache.
    """

    _memory: dict[tuple[str, str], np.ndarray] = {}
    _memory_lock = threading.Lock()

    def __init__(self, directory: Path | None, model_key: str) -> None:
        self.directory = directory
        self.model_key = model_key
        self.path = directory / f"{model_key}.npz" if directory else None

    @staticmethod
    def text_key(normalized: str) -> str:
        return hashlib.sha256(normalized.encode()).hexdigest()

    def _read_disk(self) -> dict[str, np.ndarray]:
        if self.path is None or not self.path.is_file():
            return {}
        try:
            with np.load(self.path, allow_pickle=False) as z:
                keys = [k.decode() for k in z["keys"].tolist()]
                vecs = np.asarray(z["vectors"], dtype=np.float32)
            if vecs.ndim != 2 or len(keys) != vecs.shape[0]:
                return {}
            return dict(zip(keys, vecs, strict=True))
        except Exception:
            return {}

    def get_many(self, normalized: Sequence[str]) -> dict[str, np.ndarray]:
        """Vectors already known, by normalized text (memory first, then disk)."""
        found: dict[str, np.ndarray] = {}
        missing: list[str] = []
        with self._memory_lock:
            for text in normalized:
                vec = self._memory.get((self.model_key, text))
                if vec is not None:
                    found[text] = vec
                else:
                    missing.append(text)
        if missing and self.path is not None:
            disk = self._read_disk()
            with self._memory_lock:
                for text in missing:
                    vec = disk.get(self.text_key(text))
                    if vec is not None:
                        found[text] = vec
                        self._memory[(self.model_key, text)] = vec
        return found

    def put_many(self, vectors: Mapping[str, np.ndarray]) -> None:
        if not vectors:
            return
        with self._memory_lock:
            for text, vec in vectors.items():
                self._memory[(self.model_key, text)] = vec
        if self.path is None or self.directory is None:
            return
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with FileLock(self.directory / f"{self.model_key}.lock", mode=0o644):
                merged = self._read_disk()
                merged.update({self.text_key(t): v for t, v in vectors.items()})
                keys = np.array([k.encode() for k in merged], dtype="S64")
                vecs = np.stack(list(merged.values())).astype(np.float32)
                tmp = self.directory / f".{self.model_key}.{os.getpid()}.{threading.get_ident()}.tmp.npz"
                try:
                    with open(tmp, "wb") as fh:
                        np.savez(fh, keys=keys, vectors=vecs)
                        fh.flush()
                        os.fsync(fh.fileno())
                    os.replace(tmp, self.path)
                finally:
                    with contextlib.suppress(FileNotFoundError):
                        tmp.unlink()
        except OSError:
            pass  # a read-only or full disk costs a re-embed at the next boot, nothing more
