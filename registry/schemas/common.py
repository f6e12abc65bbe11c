"""What the schemas of every entity share: the validated types (hashes, names, whole numbers, sizes),
the strict body config, the page of a list and the error body."""

from __future__ import annotations

import re
from typing import Annotated, Any, Generic, TypeVar

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, StringConstraints

API_PREFIX = "/api/v1"
#: A sha256 as stored and as it appears in paths: 64 lowercase hex digits.
SHA256_PATTERN = r"^[0-9a-f]{64}$"
#: A sha256 as the API accepts it in bodies and filters: either case (stored lowercase).
SHA256_INPUT_PATTERN = r"^[0-9a-fA-F]{64}$"

# The constraint sits on the type itself (not behind a before-validator, whose input pydantic cannot
# describe), so the published JSON schema carries the very pattern that is checked.
Sha256 = Annotated[str, StringConstraints(pattern=SHA256_INPUT_PATTERN), AfterValidator(str.lower)]
#: Names end up in file names (downloads, robot caches): no path separators, no leading dot.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+=@-]{0,199}$")
#: JSON request bodies: unknown fields refused, and strict types, so a body is accepted exactly when
#: its published JSON schema says so (lax mode took `false` or `"5"` for an integer).
BODY_CONFIG = ConfigDict(extra="forbid", strict=True)


def _whole_number(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


#: An integer as JSON Schema means it: 3 and 3.0 are both integers, which strict mode alone would
#: not take. Constraints go before it in ``Annotated`` so that they stay in the published schema.
WholeNumber = BeforeValidator(_whole_number)
#: The largest integer every JSON client reads exactly (JavaScript's Number.MAX_SAFE_INTEGER, and a
#: float's 53-bit mantissa), well within the BIGINT columns that store it: 8 PiB as a byte count.
JSON_SAFE_INT_MAX = 2**53 - 1
#: Sizes and counts: the bound is in the schema, so no client sends what the database cannot store.
Count = Annotated[int, Field(ge=0, le=JSON_SAFE_INT_MAX), WholeNumber]
T = TypeVar("T")


class ListPage(BaseModel, Generic[T]):
    """A page of a list: ``next`` is the cursor of the following page (``?cursor=``), null on the last."""

    data: list[T]
    count: int = Field(description="Number of items matching the filters, over all pages.")
    next: str | None = None


class ErrorPublic(BaseModel):
    """Every 4xx/5xx body."""

    error: str = Field(description="Stable machine-readable code, e.g. 'unpaired_lora'.")
    detail: str = Field(description="What is wrong and how to fix it.")
    field: str | None = Field(None, description="The input at fault, where there is one.")
