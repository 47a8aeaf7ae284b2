"""Tables of run metrics: the printed fixed-width table, Markdown and CSV for run folders.

Numbers are shown to 6 significant digits (:func:`format_cell`); CSV keeps full precision.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from harness import metrics as mt

TABLE_KEYS = (
    "final_state_error",
    "integrated_cost",
    "iae_total",
    "peak_norm_tail",
    "time_to_ball",
    "fraction_in_ball",
    "solve_time_median",
    "solve_time_p95",
    "solve_time_max",
    "deadline_misses",
    "fallback_count",
    "dx0_norm_max",
    "du_max_max",
)
"""Metrics shown in the printed table when present (all are written to the run folder)."""

TAIL_SECONDS = 10.0
"""Length in s of the "last part" of the results table's tail metrics (``..._last_10s``)."""

WINDOW_SECONDS = 5.0
"""Length in s of the windows of the oscillation-amplitude / cost table (``windows.csv``)."""

RESULT_KEYS = ("final_state_error", "integrated_cost", "rms_state_last_10s")
"""Leading columns of ``results_table.md`` / ``.csv``; ``peak_abs_<x>_last_10s`` per state
follows."""


TRACKING_COLUMNS = (
    ("tracking_rms", "tracking RMS (m)", "RMS (m)", ".4f"),
    ("lateral_max", "max lateral (m)", "lat max (m)", ".4f"),
    ("final_position_error", "final position (m)", "final pos (m)", ".4f"),
    ("final_heading_error", "final heading (rad)", "final th (rad)", ".4f"),
    ("tracking_cost", "cost", "cost", ".3f"),
    ("torque_saturation_time", "torque saturated (s)", "torque sat (s)", ".2f"),
)
"""``(metric key, header, short header, format)`` of the tracking table's metric columns
(keys of :func:`harness.metrics.tracking_summary`); the timing columns follow them."""

TRACKING_TIMING_HEADERS = (
    ("solve median / p95 / max (ms)", "on-line part median (ms)", "deadline misses"),
    ("solve med / p95 / max (ms)", "on-line (ms)", "misses"),
)
"""Headers (long, short) of the tracking table's timing columns."""


def tracking_rows(
    metrics: Mapping[str, Mapping[str, float]],
) -> tuple[list[str], list[list[Any]]]:
    """Header and rows (SI units, full precision) of the tracking table of a tracking
    scenario: one row per mode, ``mode`` and :data:`harness.metrics.TRACKING_KEYS`."""
    keys = list(mt.TRACKING_KEYS)
    return ["mode", *keys], [[mode, *(row.get(k, math.nan) for k in keys)] for mode, row in
                             metrics.items()]  # fmt: skip


def _ms(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{1e3 * value:.3f}"


def tracking_cells(row: Mapping[str, float]) -> list[str]:
    """One mode's cells of the tracking table: :data:`TRACKING_COLUMNS` in their formats, the
    solve time per period median / p95 / max and the on-line part's median in ms, the deadline
    misses; ``-`` where a value does not apply. A failed run (``failed`` = 1) shows
    ``failed at <t_end> s`` in place of its trajectory metrics (its timing stays)."""
    v = {k: float(x) for k, x in row.items()}
    if v.get("failed") == 1.0:
        t_end = v.get("t_end", math.nan)
        cells = [f"failed at {t_end:.1f} s", *([""] * (len(TRACKING_COLUMNS) - 1))]
    else:
        cells = [
            f"{v[k]:{fmt}}" if math.isfinite(v.get(k, math.nan)) else "-"
            for k, _, _, fmt in TRACKING_COLUMNS
        ]
    solve = " / ".join(_ms(v.get(f"solve_time_{q}", math.nan)) for q in ("median", "p95", "max"))
    misses = v.get("deadline_misses", math.nan)
    cells += [solve, _ms(v.get("online_time_median", math.nan))]
    cells.append(f"{misses:.0f}" if math.isfinite(misses) else "-")
    return cells


def tracking_markdown(metrics: Mapping[str, Mapping[str, float]]) -> str:
    """The tracking table as Markdown, one row per mode (``docs/results_nonlinear.md``'s
    layout, cells by :func:`tracking_cells`)."""
    head = ["mode", *(h for _, h, _, _ in TRACKING_COLUMNS), *TRACKING_TIMING_HEADERS[0]]
    rows = [[str(mode), *tracking_cells(row)] for mode, row in metrics.items()]
    return markdown_table(head, rows, cell=str)


def tracking_text(metrics: Mapping[str, Mapping[str, float]]) -> str:
    """The tracking table as printed: short headers, columns aligned (:func:`plain_table`)."""
    head = ["mode", *(h for _, _, h, _ in TRACKING_COLUMNS), *TRACKING_TIMING_HEADERS[1]]
    rows = [[str(mode), *tracking_cells(row)] for mode, row in metrics.items()]
    return plain_table(head, rows, cell=str)


def format_table(metrics: Mapping[str, Mapping[str, float]], keys: Sequence[str] = ()) -> str:
    """A fixed-width table: one row per run (mode), one column per metric."""
    if not metrics:
        return "(no runs)"
    present = [k for k in (keys or TABLE_KEYS) if any(k in m for m in metrics.values())]
    if not present:
        present = sorted({k for m in metrics.values() for k in m})
    width = max(12, *(len(k) for k in present))
    head = f"{'mode':<12}" + "".join(f" {k:>{width}}" for k in present)
    lines = [head, "-" * len(head)]
    for mode, row in metrics.items():
        cells = []
        for k in present:
            v = row.get(k, math.nan)
            cells.append(f" {format_cell(v):>{width}}")
        lines.append(f"{mode:<12}" + "".join(cells))
    return "\n".join(lines)


def format_cell(value: Any) -> str:
    """A table cell: ints and bools as they are, other numbers to 6 significant digits."""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return "nan" if math.isnan(v) else f"{v:.6g}"


def results_rows(
    logs: Mapping[str, Any], metrics: Mapping[str, Mapping[str, float]]
) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the results table: one row per mode, :data:`RESULT_KEYS` and
    ``peak_abs_<x>_last_10s`` per state."""
    first = next(iter(logs.values()))
    tag = mt.seconds_label(TAIL_SECONDS)
    keys = [*RESULT_KEYS, *(f"peak_abs_{n}_last_{tag}" for n in first.state_names)]
    rows = [[mode, *(metrics[mode].get(k, math.nan) for k in keys)] for mode in logs]
    return ["mode", *keys], rows


def window_rows(logs: Mapping[str, Any], Q: Any, R: Any) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the per-window table: for every mode and :data:`WINDOW_SECONDS`
    window, the oscillation amplitude (half peak-to-peak) of each state and the window's
    integrated cost."""
    first = next(iter(logs.values()))
    head = ["mode", "window", *(f"amp_{n}" for n in first.state_names), "cost"]
    rows: list[list[Any]] = []
    for mode, log in logs.items():
        edges, amp = mt.window_amplitudes(log.t, log.x, WINDOW_SECONDS)
        cost = mt.window_costs(log.t, log.x, log.u, Q, R, WINDOW_SECONDS)
        for k in range(len(edges) - 1):
            rows.append([mode, f"{edges[k]:g}-{edges[k + 1]:g} s", *amp[k], cost[k]])
    return head, rows


def markdown_table(
    head: Sequence[str],
    rows: Sequence[Sequence[Any]],
    cell: Callable[[Any], str] = format_cell,
) -> str:
    """A GitHub-flavoured Markdown table; ``cell`` formats each value (default 6 digits)."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def csv_table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Comma-separated values, full precision (``repr`` of each float), header first."""

    def cell(v: Any) -> str:
        return repr(float(v)) if isinstance(v, float) else str(v)

    return "\n".join([",".join(head), *(",".join(cell(v) for v in row) for row in rows)]) + "\n"


def plain_table(
    head: Sequence[str],
    rows: Sequence[Sequence[Any]],
    cell: Callable[[Any], str] = format_cell,
) -> str:
    """A fixed-width text table, columns right-aligned; ``cell`` formats each value."""
    width = [max(len(h), *(len(cell(r[i])) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(f"{h:>{w}}" for h, w in zip(head, width, strict=True))]
    lines.append("-" * len(lines[0]))
    for row in rows:
        lines.append("  ".join(f"{cell(v):>{w}}" for v, w in zip(row, width, strict=True)))
    return "\n".join(lines)
