"""Experts: the upload's ``ExpertUploadMetadata``, ``ExpertPublic``, ``ExpertList`` (and its JSON straight
from rows), the sorts a list accepts, and the rules of names and tags an upload is held to."""

from __future__ import annotations

import re
from collections.abc import Sequence
from datetime import datetime
from typing import Any, Literal

import pydantic_core
from pydantic import BaseModel, ConfigDict, Field, computed_field

from registry.schemas.common import API_PREFIX, ListPage

TAG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:+/=@-]{0,99}$")
MAX_TAGS = 32


class ExpertUploadMetadata(BaseModel):
    """The multipart ``metadata`` part. Values the file header also gives must agree with it."""

    model_config = ConfigDict(extra="forbid")

    task_instruction: str | None = None
    backbone_hash: str | None = None
    alpha: float | None = None
    rank: int | None = None
    scaling: str | None = None
    target_modules: list[str] | None = None
    modules_to_save: list[str] | None = None
    dtype: str | None = None
    name: str | None = None
    tags: list[str] | None = None
    format_version: int | None = None


class ExpertPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    task_instruction: str
    normalized_instruction: str
    backbone_hash: str
    rank: int
    alpha: float
    scaling: str
    target_modules: list[str]
    modules_to_save: list[str]
    dtype: str
    size_bytes: int
    sha256: str
    format_version: int
    version: int
    tags: list[str]
    uploader: str | None
    created_at: datetime
    yanked: bool
    yanked_at: datetime | None
    success_rate: float | None = Field(description="Success rate of the latest evaluation; null if never evaluated.")

    @computed_field  # type: ignore[prop-decorator]
    @property
    def file_url(self) -> str:
        return f"{API_PREFIX}/experts/{self.id}/file"


ExpertList = ListPage[ExpertPublic]
#: ExpertPublic's fields that are columns of ``experts`` (all but the computed ``file_url``), in order.
_EXPERT_COLUMN_FIELDS = tuple(ExpertPublic.model_fields)


def expert_page_json(rows: Sequence[Any], count: int, next_cursor: str | None) -> bytes:
    """The JSON of ``ExpertList`` for Core rows of every ``experts`` column (``crud.list_expert_rows``), whose
    order is ExpertPublic's field order.

    The same bytes as ``ExpertList(...).model_dump_json()`` (``tests/registry/test_catalog_cache.py``
    compares them), without validating each row again: the rows come from our own typed columns, and
    validating a page of 500 cost more than reading it.
    """
    data = []
    for row in rows:
        item = dict(zip(_EXPERT_COLUMN_FIELDS, row, strict=True))
        item["file_url"] = f"{API_PREFIX}/experts/{item['id']}/file"
        data.append(item)
    return pydantic_core.to_json({"data": data, "count": count, "next": next_cursor})


ExpertSort = Literal[
    "created_at",
    "-created_at",
    "name",
    "-name",
    "instruction",
    "-instruction",
    "size_bytes",
    "-size_bytes",
    "version",
    "-version",
    "success_rate",
    "-success_rate",
    "id",
    "-id",
]
