"""Uploading expert files: multipart ``POST /experts``, streamed from disk (never read whole).

Safe to retry: the registry answers 200 with the existing record for the same bytes, so each
attempt opens the file afresh and sends it again.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from manager.client.transport import RegistryTransport
from manager.errors import NotFoundError


def _file_body(p: Path, meta_json: str) -> Callable[[], dict[str, Any]]:
    """One attempt's multipart parts: the file, opened anew, and the ``metadata`` part."""

    def body() -> dict[str, Any]:
        fh = open(p, "rb")  # noqa: SIM115 - closed by _request after the attempt
        return {
            "files": {"file": (p.name, fh, "application/octet-stream")},
            "data": {"metadata": meta_json},
            "_close": fh.close,
        }

    return body


class Uploads(RegistryTransport):
    """The two upload calls: by named fields (:meth:`push_expert`) or with the API's metadata as given."""

    def push_expert(
        self,
        path: str | os.PathLike[str],
        *,
        task_instruction: str,
        backbone_hash: str,
        alpha: float,
        name: str | None = None,
        tags: Sequence[str] = (),
    ) -> dict[str, Any]:
        """Upload an expert file, streamed from disk (never read whole). Returns the expert record.

        Safe to retry: the registry answers 200 with the existing record for the same bytes.
        """
        p = Path(path)
        if not p.is_file():
            raise NotFoundError(
                f"expert file {p} does not exist", field="path", fix="Pass the path of a .safetensors expert file."
            )
        meta: dict[str, Any] = {"task_instruction": task_instruction, "backbone_hash": backbone_hash, "alpha": alpha}
        if name is not None:
            meta["name"] = name
        if tags:
            meta["tags"] = list(tags)
        resp = self._request("POST", "/experts", body_factory=_file_body(p, json.dumps(meta)))
        return dict(self._json(resp))

    def upload_expert(self, path: str | os.PathLike[str], metadata: Mapping[str, Any]) -> tuple[dict[str, Any], bool]:
        """Upload an expert file with the API's ``metadata`` part as given (what it leaves out, the registry reads
        from the file header). Returns the record and True when new (201), False when the same bytes
        were there (200)."""
        p = Path(path)
        resp = self._request("POST", "/experts", body_factory=_file_body(p, json.dumps(dict(metadata))))
        return dict(self._json(resp)), resp.status_code == 201


__all__ = ["Uploads"]
