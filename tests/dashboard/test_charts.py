"""The chart geometry the server draws (no browser needed)."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

from registry.dashboard.charts import (
    MAX_POINTS,
    EvalPoint,
    compact_size,
    evaluation_chart,
    library_size_chart,
    nice_max,
    steps_from_uploads,
)

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=timezone.utc)


def uploads(n: int, *, every: timedelta = timedelta(hours=7), size: int = 26_000_000) -> list[tuple[datetime, int]]:
    return [(T0 + i * every, size + i) for i in range(n)]


def test_one_point_per_upload_with_the_running_total() -> None:
    ups = uploads(12)
    c = library_size_chart(
        steps_from_uploads(ups), budget_bytes=1_000_000_000, chart_id="c", now=T0 + timedelta(days=5)
    )
    assert len(c.points) == 12
    assert [p.raw for p in c.points] == [float(sum(s for _, s in ups[: i + 1])) for i in range(12)]
    ys = [p.y for p in c.points]
    xs = [p.x for p in c.points]
    assert ys == sorted(ys, reverse=True), "a growing library climbs (SVG y grows downwards)"
    assert xs == sorted(xs) and c.left <= xs[0] and xs[-1] <= c.right
    assert all(c.top <= y <= c.bottom for y in ys)
    (budget,) = c.lines
    assert budget.kind == "budget" and budget.y is not None and c.top <= budget.y < c.points[-1].y
    assert c.line_path.startswith("M") and c.area_path.endswith("Z")


def test_large_libraries_are_bucketed_but_keep_the_total() -> None:
    ups = uploads(10_000, every=timedelta(minutes=3), size=1000)
    c = library_size_chart(steps_from_uploads(ups), budget_bytes=None, chart_id="c", now=T0)
    assert len(c.points) <= MAX_POINTS
    assert c.points[-1].raw == sum(s for _, s in ups)
    assert "experts" in c.points[-1].value


def test_a_budget_far_above_the_library_is_a_note_not_a_flat_line() -> None:
    c = library_size_chart(steps_from_uploads(uploads(3, size=1000)), budget_bytes=4_000_000_000, chart_id="c", now=T0)
    (budget,) = c.lines
    assert budget.y is None and "above this scale" in c.note
    assert c.y_max < 10_000
    # Within scale the note is empty and the axis holds the budget.
    c = library_size_chart(steps_from_uploads(uploads(3, size=1000)), budget_bytes=5000, chart_id="c", now=T0)
    assert c.lines[0].y is not None and not c.note and c.y_max >= 5000


def test_what_if_line_and_empty_library() -> None:
    c = library_size_chart([], budget_bytes=4_000_000_000, whatif_bytes=1_000_000_000, chart_id="c", now=T0)
    assert not c.points and c.line_path == "" and c.desc.startswith("No experts")
    assert {line.kind for line in c.lines} == {"budget", "whatif"} and c.whatif_visible


def test_single_upload_and_tick_labels() -> None:
    c = library_size_chart(steps_from_uploads(uploads(1)), budget_bytes=100_000_000, chart_id="c", now=T0)
    assert len(c.points) == 1 and c.x_ticks
    assert all(t.label for t in c.y_ticks) and c.y_ticks[0].label == "0"


def test_nice_scales() -> None:
    assert nice_max(0) == (1.0, 0.25)
    top, step = nice_max(6_900_000)
    assert top >= 6_900_000 and top / step <= 6
    assert compact_size(200_000_000) == "200 MB" and compact_size(1_500_000_000) == "1.5 GB"


def test_evaluation_chart() -> None:
    evals = [EvalPoint(T0 + timedelta(days=i), r, 50, int(r * 50), "libero") for i, r in enumerate((0.4, 0.6, 0.72))]
    c = evaluation_chart(evals, base_success_rate=0.1, chart_id="e")
    assert len(c.points) == 3 and [p.raw for p in c.points] == [0.4, 0.6, 0.72]
    (base,) = c.lines
    assert base.kind == "base" and base.y is not None and base.y > c.points[0].y
    assert "72.0%" in c.desc and "10.0%" in c.desc
    assert evaluation_chart([], base_success_rate=None, chart_id="e").desc == "No evaluations yet."
