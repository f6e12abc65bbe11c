"""Instruction text normalization, shared by the registry's catalog and the router.

Both sides must agree byte for byte on the normalized form, or an exact lookup
on the robot would miss a row the registry indexed.
"""

from __future__ import annotations

import re
import unicodedata

_PUNCT_RE = re.compile(r"[^\w\s]", re.UNICODE)
_SPACE_RE = re.compile(r"\s+", re.UNICODE)


def normalize_instruction(text: str) -> str:
    """Case-fold, drop punctuation, collapse whitespace.

    >>> normalize_instruction("  Pick up the BLACK bowl, and place it on the plate. ")
    'pick up the black bowl and place it on the plate'
    """
    text = unicodedata.normalize("NFKC", text).casefold()
    text = text.replace("_", " ")
    text = _PUNCT_RE.sub(" ", text)
    return _SPACE_RE.sub(" ", text).strip()
