"""What the templates see: small typed view models and the experts table's URL state.

Queries (``overview.py``, ``experts_table.py``, ``expert_detail.py``) fill these; templates only format them.
Keeping the arithmetic here (share used, how many more experts fit, the full-checkpoint comparison) means the page
and its tests compute each figure one way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Any
from urllib.parse import urlencode

from manager.constants import format_size, parse_size
from manager.errors import ConfigError
from registry.crud import BackboneUsage, LibraryStats
from registry.dashboard.charts import Chart

PAGE_SIZES = (25, 50, 100, 200)
DEFAULT_PAGE_SIZE = 50


@dataclass(frozen=True)
class WhatIfRow:
    id: int
    instruction: str
    size_bytes: int
    success_rate: float | None
    version: int


@dataclass(frozen=True)
class WhatIf:
    """The answer to "with this budget, which experts would a robot keep?".

    ``selected``/``left_out`` are the first rows of each list, for display; the counts,
    bytes and id lists cover all of them.
    """

    backbone_hash: str
    budget_bytes: int
    budget_text: str
    tasks_total: int
    bytes_total: int
    selected: tuple[WhatIfRow, ...]
    left_out: tuple[WhatIfRow, ...]
    tasks_fit: int
    bytes_used: int
    selected_ids: tuple[int, ...]
    left_out_ids: tuple[int, ...]

    @property
    def left_out_count(self) -> int:
        return len(self.left_out_ids)

    @property
    def share(self) -> float:
        return self.bytes_used / self.budget_bytes if self.budget_bytes else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "backbone_hash": self.backbone_hash,
            "budget_bytes": self.budget_bytes,
            "tasks_total": self.tasks_total,
            "tasks_fit": self.tasks_fit,
            "bytes_used": self.bytes_used,
            "selected": list(self.selected_ids),
            "left_out": list(self.left_out_ids),
        }


@dataclass(frozen=True)
class BackboneView:
    """One backbone's overview card.

    Every figure is read off ``usage``, the ``crud.BackboneUsage`` that ``GET
    /api/v1/stats`` serializes, so the page and the API cannot disagree.
    """

    usage: BackboneUsage
    architecture: str | None
    param_count: int | None
    chart: Chart
    whatif: WhatIf | None = None
    whatif_error: str | None = None
    whatif_text: str = ""

    @property
    def hash(self) -> str:
        return self.usage.hash

    @property
    def name(self) -> str:
        return self.usage.name

    @property
    def experts(self) -> int:
        return self.usage.expert_count

    @property
    def tasks(self) -> int:
        return self.usage.task_count

    @property
    def total_bytes(self) -> int:
        return self.usage.total_bytes

    @property
    def median_bytes(self) -> int | None:
        return self.usage.median_expert_bytes

    @property
    def checkpoint_bytes(self) -> int | None:
        return self.usage.backbone_size_bytes

    @property
    def budget_bytes(self) -> int | None:
        """None when no budget is in force (a default of 0 means "no budget")."""
        return self.usage.budget_bytes or None

    @property
    def budget_is_default(self) -> bool:
        return self.usage.budget_source == "default"

    @property
    def short_hash(self) -> str:
        return self.hash[:12]

    @property
    def anchor(self) -> str:
        return f"bb-{self.hash[:12]}"

    @property
    def share_used(self) -> float | None:
        return self.usage.used_fraction if self.budget_bytes else None

    @property
    def remaining_bytes(self) -> int | None:
        return None if self.budget_bytes is None else self.budget_bytes - self.total_bytes

    @property
    def more_fit(self) -> int | None:
        """How many more experts of the median size fit in what is left of the budget."""
        return self.usage.experts_that_fit if self.budget_bytes else None

    @property
    def full_bytes(self) -> int | None:
        """The same library as one full checkpoint per task."""
        return self.usage.full_checkpoint_bytes or None

    @property
    def savings_ratio(self) -> float | None:
        if not self.full_bytes or not self.total_bytes:
            return None
        return self.full_bytes / self.total_bytes

    @property
    def slider_max(self) -> int:
        """Upper end of the what-if slider: room for the whole library and then some."""
        top = max(self.total_bytes, self.budget_bytes or 0, self.median_bytes or 0)
        return max(int(top * 1.25), 1_000_000)

    @property
    def slider_step(self) -> int:
        return max(1, (self.median_bytes or self.slider_max // 100) // 4)


@dataclass(frozen=True)
class Overview:
    """The whole page: ``stats`` is exactly what ``GET /api/v1/stats`` serializes."""

    stats: LibraryStats
    backbones: tuple[BackboneView, ...]

    @property
    def experts(self) -> int:
        return self.stats.expert_count

    @property
    def total_bytes(self) -> int:
        return self.stats.total_bytes

    @property
    def default_budget_bytes(self) -> int | None:
        return self.stats.budget_bytes or None


@dataclass(frozen=True)
class ExpertRow:
    id: int
    name: str
    task_instruction: str
    backbone_hash: str
    backbone_name: str
    rank: int
    size_bytes: int
    version: int
    success_rate: float | None
    base_success_rate: float | None
    yanked: bool
    created_at: datetime

    @property
    def gain(self) -> float | None:
        if self.success_rate is None or self.base_success_rate is None:
            return None
        return self.success_rate - self.base_success_rate


SORT_COLUMNS = ("instruction", "backbone", "rank", "size", "version", "success", "base", "gain", "created")
NUMERIC_SORTS = frozenset({"rank", "size", "version", "success", "base", "gain", "created"})


@dataclass(frozen=True)
class TableState:
    """The experts table's sort, filters and page, parsed from (and written back to) a query string."""

    sort: str = "created"
    order: str = "desc"
    q: str = ""
    backbone: str = ""
    min_success: float | None = None
    include_yanked: bool = False
    page: int = 1
    per_page: int = DEFAULT_PAGE_SIZE
    errors: tuple[str, ...] = field(default=())

    @classmethod
    def from_query(cls, params: Mapping[str, str]) -> TableState:
        """Lenient parsing: a bad value falls back to the default and says so, never a 500."""
        errors: list[str] = []
        sort = params.get("sort", "created")
        if sort not in SORT_COLUMNS:
            errors.append(f"unknown sort column {sort!r}; sorting by upload time")
            sort = "created"
        order = params.get("order", "desc" if sort in NUMERIC_SORTS else "asc")
        if order not in ("asc", "desc"):
            order = "desc"
        min_success: float | None = None
        raw = params.get("min_success", "").strip().rstrip("%")
        if raw:
            try:
                value = float(raw)
                min_success = value / 100 if value > 1 else value
                if not 0 <= min_success <= 1:
                    raise ValueError
            except ValueError:
                errors.append(f"minimum success {params.get('min_success')!r} is not a percentage; ignored")
                min_success = None
        page = _int(params.get("page"), 1, lo=1)
        per_page = _int(params.get("per_page"), DEFAULT_PAGE_SIZE, lo=1)
        if per_page not in PAGE_SIZES:
            per_page = min(PAGE_SIZES, key=lambda s: abs(s - per_page))
        return cls(
            sort=sort,
            order=order,
            q=params.get("q", "").strip()[:500],
            backbone=params.get("backbone", "").strip()[:64],
            min_success=min_success,
            include_yanked=params.get("include_yanked", "") in ("1", "on", "true"),
            page=page,
            per_page=per_page,
            errors=tuple(errors),
        )

    def query(self, **changes: Any) -> dict[str, str]:
        state = replace(self, **changes)
        out: dict[str, str] = {}
        if state.q:
            out["q"] = state.q
        if state.backbone:
            out["backbone"] = state.backbone
        if state.min_success is not None:
            out["min_success"] = f"{state.min_success * 100:g}"
        if state.include_yanked:
            out["include_yanked"] = "1"
        if (state.sort, state.order) != ("created", "desc"):
            out["sort"] = state.sort
            out["order"] = state.order
        if state.per_page != DEFAULT_PAGE_SIZE:
            out["per_page"] = str(state.per_page)
        if state.page != 1:
            out["page"] = str(state.page)
        return out

    def url(self, **changes: Any) -> str:
        q = self.query(**changes)
        return "/experts" + (f"?{urlencode(q)}" if q else "")

    @property
    def min_success_text(self) -> str:
        return "" if self.min_success is None else f"{self.min_success * 100:g}"

    @property
    def offset(self) -> int:
        return (self.page - 1) * self.per_page

    @property
    def filtered(self) -> bool:
        return bool(self.q or self.backbone or self.min_success is not None or self.include_yanked)


@dataclass(frozen=True)
class TablePage:
    rows: tuple[ExpertRow, ...]
    total: int
    state: TableState

    @property
    def pages(self) -> int:
        return max(1, -(-self.total // self.state.per_page))

    @property
    def first(self) -> int:
        return 0 if not self.total else self.state.offset + 1

    @property
    def last(self) -> int:
        return self.state.offset + len(self.rows)

    def page_links(self) -> list[int | None]:
        """Page numbers to show, ``None`` for an ellipsis: 1 … 4 5 [6] 7 8 … 200."""
        n, cur = self.pages, self.state.page
        keep = {1, n, *range(max(1, cur - 2), min(n, cur + 2) + 1)}
        out: list[int | None] = []
        prev = 0
        for p in sorted(keep):
            if p - prev > 1:
                out.append(None)
            out.append(p)
            prev = p
        return out


def parse_budget(text: str) -> int:
    """``"2GB"`` or ``"1500000000"`` to bytes, with the robot side's own parser (``CORAL_CACHE_BUDGET`` rules)."""
    value = parse_size(text.strip(), name="budget")
    if value <= 0:
        raise ConfigError("budget must be more than 0 bytes", field="budget", fix="Enter a size such as 2GB or 500MB.")
    return value


def budget_text(n: int) -> str:
    """A size that :func:`parse_budget` reads back to (about) the same bytes, for the form's value."""
    return format_size(n).replace(".0 ", " ").replace(" ", "").replace("kB", "KB")


def _int(raw: str | None, default: int, *, lo: int) -> int:
    try:
        value = int(raw) if raw not in (None, "") else default
    except ValueError:
        return default
    return max(lo, value)
