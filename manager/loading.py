"""Load an expert from whatever a user points at: a CORAL expert file or a PEFT adapter folder.

Above both readers (:mod:`manager.expert` for files, :mod:`manager.peft` for adapters), so
neither needs the other.
"""

from __future__ import annotations

import os
from pathlib import Path

from manager.expert import Expert, read_expert_file
from manager.peft import import_peft

__all__ = ["load_expert"]


def load_expert(path: str | os.PathLike[str], *, sha256: str | None = None, compute_sha256: bool = False) -> Expert:
    """Read an expert file (validated first) or a PEFT adapter folder into an :class:`Expert`.

    ``sha256`` records a digest the caller already verified (the cache does, at download);
    ``compute_sha256`` hashes the file here instead (~30 ms per 26 MB, so not by default).
    """
    p = Path(path)
    if p.is_dir():
        return import_peft(p)
    return read_expert_file(p, sha256=sha256, compute_sha256=compute_sha256)
