"""Chart geometry for the dashboard's hand-written, server-rendered SVG charts.

The server computes every coordinate, so a page with JavaScript off still shows
a complete chart; ``static/dashboard.js`` only adds tooltips and moves the
what-if budget line. Templates (``_charts.html``) turn a :class:`Chart` into
markup, so no SVG is spelled here and no chart library is fetched at run time.

Two charts:

* :func:`library_size_chart`: cumulative bytes of a backbone's library by upload
  time, a step line (the library only grows at an upload), with the storage
  budget as a horizontal line. One marker per upload up to ``max_points``;
  above that, uploads are grouped into equal time buckets so a 10,000-expert
  library still renders a few hundred elements.
* :func:`evaluation_chart`: success rate per evaluation, in posting order, with
  the base model's success on the task as a reference line when it is known.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone

from manager.constants import format_size

#: Above this many uploads the size chart groups uploads into time buckets.
MAX_POINTS = 160
#: A budget more than this many times the library's size is drawn as an arrow
#: label above the plot instead of squashing the curve flat against the axis.
BUDGET_SCALE_LIMIT = 8.0

_TIME_STEPS = (
    0.1,
    0.2,
    0.5,
    1,
    2,
    5,
    10,
    15,
    30,
    60,
    120,
    300,
    600,
    900,
    1800,
    3600,
    2 * 3600,
    3 * 3600,
    6 * 3600,
    12 * 3600,
    86400,
    2 * 86400,
    7 * 86400,
    14 * 86400,
    30 * 86400,
    61 * 86400,
    91 * 86400,
    182 * 86400,
    365 * 86400,
)


@dataclass(frozen=True)
class Tick:
    pos: float
    label: str


@dataclass(frozen=True)
class Point:
    """One marker; ``label`` and ``value`` become its tooltip and its accessible name."""

    x: float
    y: float
    label: str
    value: str
    raw: float


@dataclass(frozen=True)
class HLine:
    """A horizontal reference line (budget, base success); ``y`` is None when off scale."""

    kind: str
    label: str
    value: float
    y: float | None


@dataclass(frozen=True)
class Chart:
    """Everything a template needs to draw one chart; plot box in SVG user units."""

    chart_id: str
    title: str
    desc: str
    width: int
    height: int
    left: float
    top: float
    right: float
    bottom: float
    y_max: float
    points: tuple[Point, ...]
    line_path: str
    area_path: str
    x_ticks: tuple[Tick, ...]
    y_ticks: tuple[Tick, ...]
    lines: tuple[HLine, ...] = ()
    x_label: str = ""
    y_label: str = ""
    note: str = ""
    #: ``bytes`` or ``percent``: how the JS formats values it computes (what-if line).
    unit: str = "bytes"
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def plot_width(self) -> float:
        return self.right - self.left

    @property
    def plot_height(self) -> float:
        return self.bottom - self.top

    @property
    def whatif_visible(self) -> bool:
        """True when the server drew the what-if line (a no-JS what-if request)."""
        return any(line.kind == "whatif" and line.y is not None for line in self.lines)

    def y_for(self, value: float) -> float | None:
        """SVG y of a data value, None above the top of the scale."""
        if self.y_max <= 0 or value > self.y_max * 1.0001:
            return None
        return self.bottom - (value / self.y_max) * self.plot_height


def compact_size(n: float) -> str:
    """Axis labels: ``200 MB``, ``1.5 GB`` (no trailing ``.0``)."""
    if n <= 0:
        return "0"
    text = format_size(round(n))
    number, _, unit = text.partition(" ")
    if number.endswith(".0"):
        number = number[:-2]
    return f"{number} {unit}"


def nice_step(span: float, target: int = 5) -> float:
    """A 1/2/2.5/5 x 10^k step giving about ``target`` intervals over ``span``."""
    if span <= 0:
        return 1.0
    raw = span / max(1, target)
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def nice_max(value: float, target: int = 5) -> tuple[float, float]:
    """The top of a scale starting at 0 that holds ``value``, and its tick step."""
    if value <= 0:
        return 1.0, 0.25
    step = nice_step(value, target)
    top = math.ceil(value / step - 1e-9) * step
    if top < value:
        top += step
    return top, step


def _time_ticks(t0: float, t1: float, x_of: _Scale) -> tuple[Tick, ...]:
    span = max(t1 - t0, 1.0)
    step = next((s for s in _TIME_STEPS if span / s <= 7), _TIME_STEPS[-1])
    if step < 1:
        fmt = "%H:%M:%S.%f"
    elif step < 60:
        fmt = "%H:%M:%S"
    elif step < 86400:
        fmt = "%H:%M"
    elif span < 365 * 86400:
        fmt = "%d %b"
    else:
        fmt = "%b %Y"
    first = math.ceil(t0 / step) * step
    ticks = []
    t = first
    while t <= t1 + 1e-6:
        label = datetime.fromtimestamp(t, tz=timezone.utc).strftime(fmt)
        if step < 1:
            label = label[:-5]  # tenths of a second
        ticks.append(Tick(x_of(t), label))
        t += step
    return tuple(ticks)


class _Scale:
    """Linear map from a data interval to a pixel interval."""

    def __init__(self, d0: float, d1: float, p0: float, p1: float) -> None:
        self.d0, self.d1, self.p0, self.p1 = d0, d1, p0, p1

    def __call__(self, v: float) -> float:
        if self.d1 == self.d0:
            return (self.p0 + self.p1) / 2
        return self.p0 + (v - self.d0) / (self.d1 - self.d0) * (self.p1 - self.p0)


def _fmt_time(dt: datetime) -> str:
    return dt.astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def _r(v: float) -> str:
    return f"{v:.1f}".rstrip("0").rstrip(".")


@dataclass(frozen=True)
class Step:
    """Uploads that the chart draws as one marker: ``uploads`` experts adding ``added`` bytes, the last at ``end``."""

    end: datetime
    added: int
    uploads: int


def bucket_edges(t0: float, t1: float, max_points: int) -> tuple[float, float]:
    """Start and width (seconds) of the equal time buckets over [t0, t1]; shared with the SQL bucketing."""
    return t0, max((t1 - t0) / max_points, 1e-6)


def steps_from_uploads(uploads: Sequence[tuple[datetime, int]], max_points: int = MAX_POINTS) -> list[Step]:
    """One step per upload, or equal time buckets when there are more than ``max_points`` uploads."""
    uploads = sorted(uploads, key=lambda u: u[0])
    if len(uploads) <= max_points:
        return [Step(when, size, 1) for when, size in uploads]
    start, width = bucket_edges(uploads[0][0].timestamp(), uploads[-1][0].timestamp(), max_points)
    out: list[Step] = []
    current: list[tuple[datetime, int]] = []
    current_idx = -1
    for when, size in uploads:
        idx = min(int((when.timestamp() - start) / width), max_points - 1)
        if idx != current_idx and current:
            out.append(Step(current[-1][0], sum(s for _, s in current), len(current)))
            current = []
        current_idx = idx
        current.append((when, size))
    if current:
        out.append(Step(current[-1][0], sum(s for _, s in current), len(current)))
    return out


@dataclass(frozen=True)
class _Bucket:
    end: datetime
    added: int
    uploads: int
    cumulative: int


def _cumulate(steps: Sequence[Step]) -> list[_Bucket]:
    total = 0
    out = []
    for st in sorted(steps, key=lambda st: st.end):
        total += st.added
        out.append(_Bucket(st.end, st.added, st.uploads, total))
    return out


def library_size_chart(
    steps: Sequence[Step],
    *,
    budget_bytes: int | None,
    chart_id: str,
    whatif_bytes: int | None = None,
    now: datetime | None = None,
    width: int = 720,
    height: int = 280,
) -> Chart:
    """Cumulative library bytes over upload time against the budget (``steps``: see :func:`steps_from_uploads`)."""
    left, top, right, bottom = 64.0, 24.0, width - 20.0, height - 36.0
    buckets = _cumulate(steps)
    total = buckets[-1].cumulative if buckets else 0
    now = now or datetime.now(timezone.utc)

    scale_budget = (
        budget_bytes is not None and budget_bytes > 0 and (total == 0 or budget_bytes <= total * BUDGET_SCALE_LIMIT)
    )
    y_top_value = max(total, budget_bytes if scale_budget and budget_bytes else 0)
    y_max, y_step = nice_max(y_top_value * 1.08 if y_top_value else 0)
    y = _Scale(0.0, y_max, bottom, top)

    if buckets:
        t0 = buckets[0].end.timestamp()
        t_last = buckets[-1].end.timestamp()
        # Run the line on towards "now" so a library that stopped growing reads as flat, but by at
        # most a fifth of its history, so a quiet spell never squeezes the uploads into one edge.
        span = t_last - t0 if t_last > t0 else 3600.0
        t1 = t_last + min(max(now.timestamp() - t_last, 0.0), span * 0.2)
        t1 = max(t1, t_last + span * 0.02)
        t0 -= span * 0.02
    else:
        t1 = now.timestamp()
        t0 = t1 - 86400
    x = _Scale(t0, t1, left, right)

    points = []
    for b in buckets:
        what = (
            f"+{b.uploads} experts ({format_size(b.added)})" if b.uploads > 1 else f"+1 expert ({format_size(b.added)})"
        )
        points.append(
            Point(
                x(b.end.timestamp()),
                y(b.cumulative),
                label=_fmt_time(b.end),
                value=f"{format_size(b.cumulative)} total · {what}",
                raw=float(b.cumulative),
            )
        )

    line = ""
    area = ""
    if points:
        seg = [f"M{_r(points[0].x)},{_r(bottom)}", f"V{_r(points[0].y)}"]
        for prev, p in itertools.pairwise(points):
            seg.append(f"H{_r(p.x)}")
            if p.y != prev.y:
                seg.append(f"V{_r(p.y)}")
        seg.append(f"H{_r(right)}")
        line = " ".join(seg)
        area = f"{line} V{_r(bottom)} Z"

    lines: list[HLine] = []
    note = ""
    if budget_bytes is not None and budget_bytes > 0:
        by = y(budget_bytes) if scale_budget else None
        lines.append(HLine("budget", f"Budget {compact_size(budget_bytes)}", float(budget_bytes), by))
        if by is None:
            ratio = budget_bytes / total if total else 0
            note = f"Budget {format_size(budget_bytes)} is {ratio:,.0f}× the library, above this scale."
    if whatif_bytes is not None and whatif_bytes > 0:
        wy = y(whatif_bytes) if whatif_bytes <= y_max else None
        lines.append(HLine("whatif", f"What-if {compact_size(whatif_bytes)}", float(whatif_bytes), wy))

    y_ticks = tuple(Tick(y(v), compact_size(v)) for v in _frange(0.0, y_max, y_step))
    if buckets:
        desc = (
            f"{sum(b.uploads for b in buckets)} uploads from {_fmt_time(buckets[0].end)} "
            f"to {_fmt_time(buckets[-1].end)}; "
            f"library now {format_size(total)}"
        )
    else:
        desc = "No experts uploaded yet."
    if budget_bytes:
        desc += f"; budget {format_size(budget_bytes)} ({100 * total / budget_bytes:.1f}% used)."
    return Chart(
        chart_id=chart_id,
        title="Library size over time",
        desc=desc,
        width=width,
        height=height,
        left=left,
        top=top,
        right=right,
        bottom=bottom,
        y_max=y_max,
        points=tuple(points),
        line_path=line,
        area_path=area,
        x_ticks=_time_ticks(t0, t1, x),
        y_ticks=y_ticks,
        lines=tuple(lines),
        x_label="upload time (UTC)",
        y_label="library size",
        note=note,
        unit="bytes",
    )


def _frange(start: float, stop: float, step: float) -> list[float]:
    n = round((stop - start) / step)
    return [start + i * step for i in range(n + 1)]


@dataclass(frozen=True)
class EvalPoint:
    """One evaluation as the chart sees it."""

    created_at: datetime
    success_rate: float
    episodes: int
    successes: int
    suite: str


def evaluation_chart(
    evaluations: Sequence[EvalPoint],
    *,
    base_success_rate: float | None,
    chart_id: str,
    width: int = 1080,
    height: int = 260,
) -> Chart:
    """Success rate of each evaluation in posting order (0-100 %), base success as a dashed line."""
    left, top, right, bottom = 52.0, 24.0, width - 20.0, height - 36.0
    y = _Scale(0.0, 1.0, bottom, top)
    n = len(evaluations)
    pad = (right - left) * (0.5 / n if n > 1 else 0.5)
    x = _Scale(0.0, float(max(n - 1, 1)), left + pad if n > 1 else left, right - pad if n > 1 else right)
    points = []
    for i, ev in enumerate(evaluations):
        px = x(float(i)) if n > 1 else (left + right) / 2
        points.append(
            Point(
                px,
                y(ev.success_rate),
                label=f"#{i + 1} · {_fmt_time(ev.created_at)}",
                value=f"{100 * ev.success_rate:.1f}% ({ev.successes}/{ev.episodes} episodes, {ev.suite})",
                raw=ev.success_rate,
            )
        )
    line = ""
    if points:
        line = "M" + " L".join(f"{_r(p.x)},{_r(p.y)}" for p in points)
    lines = []
    if base_success_rate is not None:
        lines.append(HLine("base", f"Base {100 * base_success_rate:.0f}%", base_success_rate, y(base_success_rate)))
    every = max(1, math.ceil(n / 8))
    x_ticks = tuple(Tick(p.x, f"#{i + 1}") for i, p in enumerate(points) if i % every == 0 or i == n - 1)
    y_ticks = tuple(Tick(y(v / 100), f"{v}%") for v in range(0, 101, 25))
    if n:
        latest = evaluations[-1].success_rate
        desc = f"{n} evaluations; latest {100 * latest:.1f}% success"
        if base_success_rate is not None:
            desc += f" against the base model's {100 * base_success_rate:.1f}%"
        desc += "."
    else:
        desc = "No evaluations yet."
    return Chart(
        chart_id=chart_id,
        title="Evaluation history",
        desc=desc,
        width=width,
        height=height,
        left=left,
        top=top,
        right=right,
        bottom=bottom,
        y_max=1.0,
        points=tuple(points),
        line_path=line,
        area_path="",
        x_ticks=x_ticks,
        y_ticks=y_ticks,
        lines=tuple(lines),
        x_label="evaluation (in posting order)",
        y_label="success rate",
        unit="percent",
    )
