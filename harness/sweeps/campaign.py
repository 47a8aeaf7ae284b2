"""Campaign tables and figures: per grid cell, how often ``corrected`` beats ``unmodified``.

Pairs are matched by parameter point and seed (both runs see the same disturbance and the
same initial state). ``python -m harness.sweeps.campaign OUT [OUT ...]`` prints the tables as
Markdown; ``--figures DIR --prefix P`` also writes the campaign figures there.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from harness import tables
from harness.sweeps.plots import metric_value, ok_records, plt, point_key, ultimate_bound_figure
from harness.sweeps.records import load_records

# --------------------------------------------------------------------------------------------
# campaign tables
# --------------------------------------------------------------------------------------------


AXIS_LABELS = {
    "controller.period": "h",
    "disturbance.0.amp": "b",
    "robustness.b": "b_cert",
    "plant.params.wheel_friction": "mu",
    "plant.wheel_friction": "mu",
}
"""Short labels of common grid paths in the figures (others: the path's last component)."""


def grid_axes(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """The parameter paths that take more than one value over ``records`` (sorted)."""
    values: dict[str, set[str]] = {}
    for rec in records:
        for k, v in rec.get("params", {}).items():
            values.setdefault(k, set()).add(json.dumps(v))
    return sorted(k for k, vs in values.items() if len(vs) > 1)


def _cell(rec: Mapping[str, Any], axes: Sequence[str]) -> tuple[Any, ...]:
    return tuple(rec.get("params", {}).get(a) for a in axes)


def paired_runs(
    records: Sequence[Mapping[str, Any]], a: str = "corrected", b: str = "unmodified"
) -> list[tuple[Mapping[str, Any], Mapping[str, Any]]]:
    """``(record of mode a, record of mode b)`` for every (parameter point, seed) run in both."""
    by_mode: dict[str, dict[str, Mapping[str, Any]]] = {a: {}, b: {}}
    for rec in ok_records(records):
        if rec["mode"] in by_mode:
            by_mode[rec["mode"]][point_key(rec)] = rec
    return [(ra, by_mode[b][k]) for k, ra in by_mode[a].items() if k in by_mode[b]]


def win_table(
    records: Sequence[Mapping[str, Any]],
    metric: str = "final_error",
    axes: Sequence[str] | None = None,
    a: str = "corrected",
    b: str = "unmodified",
    reference: str = "ideal",
) -> list[dict[str, Any]]:
    """Per grid cell: how often mode ``a`` beats mode ``b`` on ``metric`` (strictly smaller).

    Returns one row per cell (sorted), with the cell's parameter values under their paths and
    ``n`` (pairs), ``wins``, ``fraction`` (wins / n), ``median_ratio`` (of metric a / metric b),
    ``bh_median`` (median measured ``b h`` of the ``b`` runs) and ``a_median``, ``b_median``.
    With ``reference`` runs (default ``ideal``) present, also ``recovered_median``: the median
    of ``(metric b - metric a) / (metric b - metric reference)``, the share of the delay's
    penalty that ``a`` removes (1: all of it, 0: none, < 0: ``a`` is worse than ``b``).
    Runs that are not ``ok`` in either mode are left out of the pairs.
    """
    axes = grid_axes(records) if axes is None else list(axes)
    refs = {
        point_key(r): metric_value(r, metric) for r in ok_records(records) if r["mode"] == reference
    }
    cells: dict[tuple[Any, ...], list[tuple[float, float, float, float]]] = {}
    for ra, rb in paired_runs(records, a, b):
        va, vb = metric_value(ra, metric), metric_value(rb, metric)
        if math.isfinite(va) and math.isfinite(vb):
            vr = refs.get(point_key(rb), math.nan)
            cells.setdefault(_cell(rb, axes), []).append((va, vb, metric_value(rb, "bh"), vr))
    rows = []
    for key in sorted(cells, key=lambda k: tuple(json.dumps(v) for v in k)):
        arr = np.array(cells[key])
        ratio = arr[:, 0] / np.where(arr[:, 1] > 0, arr[:, 1], np.nan)
        wins = int(np.sum(arr[:, 0] < arr[:, 1]))
        row = {
            **dict(zip(axes, key, strict=True)),
            "n": len(arr),
            "wins": wins,
            "fraction": wins / len(arr),
            "median_ratio": float(np.nanmedian(ratio)),
            "bh_median": float(np.nanmedian(arr[:, 2])),
            "a_median": float(np.median(arr[:, 0])),
            "b_median": float(np.median(arr[:, 1])),
        }
        if refs:
            gap = arr[:, 1] - arr[:, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                share = np.where(gap != 0, (arr[:, 1] - arr[:, 0]) / gap, np.nan)
            row["recovered_median"] = (
                float(np.nanmedian(share)) if np.isfinite(share).any() else math.nan
            )
        rows.append(row)
    return rows


def ball_table(
    records: Sequence[Mapping[str, Any]], axes: Sequence[str] | None = None
) -> list[dict[str, Any]]:
    """Per grid cell and mode: how often the state ends inside ``B_r`` and the ultimate bound.

    Columns: the cell's parameters, ``mode``, ``n``, ``r`` (the certificate's radius, the same
    for every run of a cell), ``inside`` (runs with ``|x(t_end)| <= r``), ``fraction``,
    ``bound_max`` and ``bound_p95`` (of the empirical ultimate bound ``max |x|`` over the last
    quarter of each run), ``ratio_max = bound_max / r``. Runs without a certificate are skipped.
    """
    axes = grid_axes(records) if axes is None else list(axes)
    cells: dict[tuple[Any, ...], list[tuple[float, float, float]]] = {}
    for rec in ok_records(records):
        r = metric_value(rec, "r_certificate")
        if not math.isfinite(r):
            continue
        key = (*_cell(rec, axes), rec["mode"])
        cells.setdefault(key, []).append(
            (r, metric_value(rec, "final_error"), metric_value(rec, "ultimate_bound"))
        )
    rows = []
    for key in sorted(cells, key=lambda k: tuple(json.dumps(v) for v in k)):
        arr = np.array(cells[key])
        inside = int(np.sum(arr[:, 1] <= arr[:, 0]))
        bound_max = float(np.max(arr[:, 2]))
        rows.append(
            {
                **dict(zip(axes, key[:-1], strict=True)),
                "mode": key[-1],
                "n": len(arr),
                "r": float(np.max(arr[:, 0])),
                "inside": inside,
                "fraction": inside / len(arr),
                "bound_max": bound_max,
                "bound_p95": float(np.percentile(arr[:, 2], 95)),
                "ratio_max": bound_max / float(np.max(arr[:, 0])),
            }
        )
    return rows


def markdown_table(rows: Sequence[Mapping[str, Any]], digits: int = 3) -> str:
    """Rows (same keys) as a GitHub Markdown table; floats to ``digits`` significant digits."""
    if not rows:
        return "(no rows)\n"
    cols = list(rows[0])

    def fmt(v: Any) -> str:
        if isinstance(v, float) and not float(v).is_integer():
            return f"{v:.{digits}g}"
        return str(v)

    return tables.markdown_table(cols, [[row[c] for c in cols] for row in rows], cell=fmt)


ESTIMATOR_METRICS = (
    "steady_state_error",
    "g_hat_error_rms",
    "g_hat_error_rms_tail",
    "estimation_time_mean",
)
"""The disturbance observer's record metrics (``harness.metrics.summarize``): the steady-state
error, the estimate's RMS error against the plant's ``g`` over the run and its steady-state
window (state-derivative units), and the mean per-period ``estimation_time`` (s, wall clock)."""


def estimator_table(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per mode whose ok records hold ``g_hat_error_rms`` (the observer modes), and per metric
    of :data:`ESTIMATOR_METRICS`: ``n``, median, p90 and max over the runs."""
    rows: list[dict[str, Any]] = []
    ok = ok_records(records)
    for mode in sorted({r["mode"] for r in ok}):
        sel = [r for r in ok if r["mode"] == mode]
        if not any(math.isfinite(metric_value(r, "g_hat_error_rms")) for r in sel):
            continue
        for metric in ESTIMATOR_METRICS:
            v = np.array([metric_value(r, metric) for r in sel])
            v = v[np.isfinite(v)]
            if v.size:
                rows.append(
                    {
                        "mode": mode,
                        "metric": metric,
                        "n": int(v.size),
                        "median": float(np.median(v)),
                        "p90": float(np.percentile(v, 90)),
                        "max": float(np.max(v)),
                    }
                )
    return rows


WIN_METRICS = ("final_error", "steady_state_error", "ultimate_bound", "integrated_cost")
"""The metrics of the win tables of :func:`campaign_report` by default (smaller is better)."""


def pair_summary(
    records: Sequence[Mapping[str, Any]],
    pairs: Sequence[tuple[str, str]],
    metrics: Sequence[str],
) -> list[dict[str, Any]]:
    """One row per mode pair ``(a, b)`` over every parameter point and seed (pooled): ``n``
    (pairs with both runs ok) and, per metric, ``<metric> wins`` (runs where ``a`` is strictly
    smaller, ``"w/n"`` over the pairs where both values are finite) and ``<metric> a/b``
    (the median of the ratio ``a / b``)."""
    rows = []
    for a, b in pairs:
        pairs_ab = paired_runs(records, a, b)
        row: dict[str, Any] = {"a": a, "b": b, "n": len(pairs_ab)}
        for metric in metrics:
            v = np.array([(metric_value(ra, metric), metric_value(rb, metric))
                          for ra, rb in pairs_ab]).reshape(-1, 2)  # fmt: skip
            v = v[np.all(np.isfinite(v), axis=1)]
            wins = int(np.sum(v[:, 0] < v[:, 1]))
            ratio = v[:, 0] / np.where(v[:, 1] > 0, v[:, 1], np.nan)
            row[f"{metric} wins"] = f"{wins}/{len(v)}"
            finite = ratio[np.isfinite(ratio)]
            row[f"{metric} a/b"] = float(np.median(finite)) if finite.size else math.nan
        rows.append(row)
    return rows


def status_by_mode(
    records: Sequence[Mapping[str, Any]], metrics: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """Per mode: ``runs``, ``ok``, ``failed`` and ``error`` counts (the failures per mode) and
    the median of each of ``metrics`` over its ok runs (``<metric> median``)."""
    counts: dict[str, dict[str, Any]] = {}
    for rec in records:
        row = counts.setdefault(str(rec["mode"]), {"runs": 0, "ok": 0, "failed": 0, "error": 0})
        row["runs"] += 1
        status = str(rec.get("status"))
        row[status if status in row else "error"] += 1
    ok = ok_records(records)
    for mode, row in counts.items():
        for metric in metrics:
            v = np.array([metric_value(r, metric) for r in ok if r["mode"] == mode])
            v = v[np.isfinite(v)]
            row[f"{metric} median"] = float(np.median(v)) if v.size else math.nan
    return [{"mode": mode, **row} for mode, row in counts.items()]


def pair_summary_figure(
    records: Sequence[Mapping[str, Any]],
    pairs: Sequence[tuple[str, str]],
    metrics: Sequence[str],
) -> Figure:
    """Grouped bars: per mode pair ``a vs b``, the fraction of paired runs where ``a`` is
    smaller on each metric, with its binomial standard error (0.5 dotted: a coin toss)."""
    rows = pair_summary(records, pairs, metrics)
    fig, ax = plt.subplots(figsize=(max(6.4, 1.3 * len(rows) + 2.0), 4.2), layout="constrained")
    width = 0.8 / max(1, len(metrics))
    for j, metric in enumerate(metrics):
        frac, err = [], []
        for row in rows:
            wins, n = (int(v) for v in row[f"{metric} wins"].split("/"))
            f = wins / n if n else math.nan
            frac.append(f)
            err.append(math.sqrt(max(f * (1 - f), 1e-12) / n) if n else math.nan)
        xs = np.arange(len(rows)) + (j - 0.5 * (len(metrics) - 1)) * width
        ax.bar(xs, frac, width, yerr=err, capsize=2, label=metric)
    ax.axhline(0.5, color="k", lw=0.8, ls=":")
    ax.set_xticks(np.arange(len(rows)), [f"{r['a']}\nvs {r['b']}\n(n = {r['n']})" for r in rows])
    ax.set_ylim(0.0, 1.05)
    ax.set_ylabel("fraction of paired runs where a < b")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("paired wins")
    return fig


# --------------------------------------------------------------------------------------------
# campaign figures
# --------------------------------------------------------------------------------------------


def win_fraction_figure(
    records: Sequence[Mapping[str, Any]], bins: int = 8, a: str = "corrected", b: str = "unmodified"
) -> Figure:
    """Fraction of pairs where ``a`` beats ``b`` (final error, ultimate bound, cost) vs ``b h``.

    Pairs are binned by ``b h`` in quantile bins (equal counts); each point is a bin's win
    fraction with its binomial standard error, plotted at the bin's median ``b h``.
    """
    pairs = paired_runs(records, a, b)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    bh = np.array([metric_value(rb, "bh") for _, rb in pairs])
    keep = np.isfinite(bh)
    if keep.sum() >= bins:
        edges = np.quantile(bh[keep], np.linspace(0.0, 1.0, bins + 1))
        idx = np.clip(np.searchsorted(edges, bh, side="right") - 1, 0, bins - 1)
        for metric, style in (
            ("final_error", "o-"),
            ("ultimate_bound", "^-."),
            ("integrated_cost", "s--"),
        ):
            win = np.array(
                [metric_value(ra, metric) < metric_value(rb, metric) for ra, rb in pairs]
            )
            xs, ys, es = [], [], []
            for k in range(bins):
                sel = keep & (idx == k)
                if sel.any():
                    frac = float(win[sel].mean())
                    xs.append(float(np.median(bh[sel])))
                    ys.append(frac)
                    es.append(math.sqrt(max(frac * (1 - frac), 1e-12) / sel.sum()))
            ax.errorbar(xs, ys, yerr=es, fmt=style, ms=4, capsize=2, label=metric)
        ax.legend()
    ax.axhline(0.5, color="k", lw=0.8, ls=":")
    if keep.any() and np.all(bh[keep] > 0):
        ax.set_xscale("log")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("b h  (measured max |g| x period h)")
    ax.set_ylabel(f"fraction of runs where {a} < {b}")
    ax.set_title(f"{a} vs {b}: win fraction against b h ({len(pairs)} pairs)")
    return fig


def ratio_by_cell_figure(
    records: Sequence[Mapping[str, Any]],
    metric: str = "final_error",
    a: str = "corrected",
    b: str = "unmodified",
) -> Figure:
    """Box plots of ``metric(a) / metric(b)`` per grid cell, labelled by the cell's parameters."""
    axes = grid_axes(records)
    cells: dict[tuple[Any, ...], list[float]] = {}
    for ra, rb in paired_runs(records, a, b):
        va, vb = metric_value(ra, metric), metric_value(rb, metric)
        if math.isfinite(va) and math.isfinite(vb) and vb > 0:
            cells.setdefault(_cell(rb, axes), []).append(va / vb)
    keys = sorted(cells, key=lambda k: tuple(json.dumps(v) for v in k))
    width = max(6.4, 0.6 * len(keys) + 1.5)
    fig, ax = plt.subplots(figsize=(width, 4.4), layout="constrained")
    if keys:
        short = [AXIS_LABELS.get(name, name.split(".")[-1]) for name in axes]
        labels = ["\n".join(f"{n}={v}" for n, v in zip(short, k, strict=True)) for k in keys]
        ax.boxplot([cells[k] for k in keys], tick_labels=labels, showfliers=True)
        ax.tick_params(axis="x", labelsize=8)
        if all(v > 0 for k in keys for v in cells[k]):
            ax.set_yscale("log")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel(f"{metric}: {a} / {b}")
    ax.set_title(f"{metric}: {a} / {b} per cell (< 1: {a} better)", fontsize=10)
    return fig


def campaign_figures(records: Sequence[Mapping[str, Any]]) -> dict[str, Figure]:
    """The campaign figures by name: win fraction vs b h and ratios per cell (when the records
    hold corrected/unmodified pairs), ultimate bound vs ``r`` (when they hold certificates)."""
    figs = {}
    n_pairs = len(paired_runs(records))
    if n_pairs:
        figs["win_fraction_vs_bh"] = win_fraction_figure(
            records, bins=min(12, max(3, n_pairs // 25))
        )
        figs["final_error_ratio_by_cell"] = ratio_by_cell_figure(records, "final_error")
        figs["cost_ratio_by_cell"] = ratio_by_cell_figure(records, "integrated_cost")
    if any(math.isfinite(metric_value(r, "r_certificate")) for r in ok_records(records)):
        figs["ultimate_bound_vs_r"] = ultimate_bound_figure(records)
    return figs


def campaign_report(
    records: Sequence[Mapping[str, Any]],
    pairs: Sequence[tuple[str, str]] = (("corrected", "unmodified"),),
    pool: bool = False,
    metrics: Sequence[str] = WIN_METRICS,
) -> str:
    """Markdown: status counts, the win tables (final error, cost, and the steady-state error
    when recorded) of each ``(a, b)`` mode pair, the observer modes' estimator table
    (:func:`estimator_table`) and the ``B_r`` table. ``pool=True`` pools
    every parameter point into one row (a sweep of random draws has one point per draw);
    ``metrics``: those of the win tables."""
    status: dict[str, int] = {}
    for rec in records:
        status[str(rec.get("status"))] = status.get(str(rec.get("status")), 0) + 1
    parts = [f"runs: {len(records)}; status: {json.dumps(status, sort_keys=True)}\n"]
    axes = grid_axes(records)
    bad: dict[tuple[Any, ...], int] = {}
    for rec in records:
        if rec.get("status") != "ok":
            key = (*_cell(rec, axes), rec["mode"], rec.get("status"))
            bad[key] = bad.get(key, 0) + 1
    if bad:
        rows = [
            {**dict(zip(axes, k[:-2], strict=True)), "mode": k[-2], "status": k[-1], "runs": n}
            for k, n in sorted(bad.items(), key=lambda kv: json.dumps(kv[0]))
        ]
        parts.append(f"\nruns that are not ok:\n\n{markdown_table(rows)}")
    for a, b in pairs:
        for metric in metrics:
            rows = win_table(records, metric, [] if pool else None, a, b)
            if rows:
                parts.append(f"\n{a} beats {b} on {metric}:\n\n{markdown_table(rows)}")
    estimator = estimator_table(records)
    if estimator:
        parts.append(f"\nthe disturbance observer, per mode:\n\n{markdown_table(estimator)}")
    balls = ball_table(records)
    if balls:
        parts.append(
            f"\nending inside B_r, empirical ultimate bound vs r:\n\n{markdown_table(balls)}"
        )
    return "".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m harness.sweeps.campaign OUT [OUT ...] [--figures DIR --prefix P]``: the report.

    Records of several folders are pooled (e.g. a sweep and its extension to larger ``b``).
    """
    parser = argparse.ArgumentParser(description="Campaign tables and figures of a sweep folder")
    parser.add_argument("out", nargs="+", help="sweep folder(s) (runs/*.json); records pooled")
    parser.add_argument("--figures", default=None, help="also write the campaign figures here")
    parser.add_argument("--prefix", default="sweep_", help="file-name prefix of the figures")
    parser.add_argument(
        "--pair",
        action="append",
        default=None,
        metavar="A,B",
        help="compare mode A with mode B (repeatable; default corrected,unmodified)",
    )
    parser.add_argument("--pool", action="store_true", help="one row over all parameter points")
    parser.add_argument(
        "--metric",
        action="append",
        default=None,
        help=f"a metric of the win tables (repeatable; default {', '.join(WIN_METRICS)})",
    )
    parser.add_argument(
        "--summary",
        action="store_true",
        help="print one row per pair (pooled wins and median ratios per metric) and the "
        "failures per mode; with --figures write <prefix>paired_wins.png",
    )
    args = parser.parse_args(argv)
    pairs = []
    for text in args.pair or ["corrected,unmodified"]:
        names = text.split(",")
        if len(names) != 2 or not all(names):
            parser.error(f"--pair: found {text!r}; expected two modes 'A,B'")
        pairs.append((names[0], names[1]))
    records = [rec for out in args.out for rec in load_records(out).values()]
    metrics = tuple(args.metric or WIN_METRICS)
    if args.summary:
        print(markdown_table(pair_summary(records, pairs, metrics)))
        print(markdown_table(status_by_mode(records, metrics)), end="")
        if args.figures:
            folder = Path(args.figures)
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"{args.prefix}paired_wins.png"
            fig = pair_summary_figure(records, pairs, metrics)
            fig.savefig(path, dpi=110)
            plt.close(fig)
            print(f"wrote {path}")
        return 0
    print(campaign_report(records, pairs, args.pool, metrics), end="")
    if args.figures:
        folder = Path(args.figures)
        folder.mkdir(parents=True, exist_ok=True)
        for name, fig in campaign_figures(records).items():
            path = folder / f"{args.prefix}{name}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
