"""Atomic writes and file digests: what every writer in the repository relies on."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from manager.fs import atomic_write, fsync_dir, sha256_file


def test_atomic_write_writes_bytes_and_chunks(tmp_path: Path) -> None:
    assert atomic_write(tmp_path / "a" / "x.bin", b"abc").read_bytes() == b"abc"
    assert atomic_write(tmp_path / "y.bin", iter([b"ab", b"cd"])).read_bytes() == b"abcd"
    fsync_dir(tmp_path)


def test_atomic_write_keeps_the_old_file_and_no_temp_when_writing_fails(tmp_path: Path) -> None:
    target = tmp_path / "x.bin"
    target.write_bytes(b"old")

    def chunks() -> Iterator[bytes]:
        yield b"new"
        raise RuntimeError("cut")

    with pytest.raises(RuntimeError):
        atomic_write(target, chunks())
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.bin"]


def test_sha256_file_reads_in_chunks(tmp_path: Path) -> None:
    data = bytes(range(256)) * 100
    (tmp_path / "f").write_bytes(data)
    assert sha256_file(tmp_path / "f", chunk_bytes=7) == hashlib.sha256(data).hexdigest()
