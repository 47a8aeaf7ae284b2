"""Summary plots of a sweep folder (records: :mod:`harness.sweeps.records`).

* ``final_error_by_mode.png``: distribution of the final-state error ``|x(t_end)|`` per mode;
* ``correction_ratio_vs_bh.png``: ``final_error(corrected) / final_error(unmodified)`` for each
  (parameter point, seed) against ``b h`` (measured ``max |g|`` times the period), Proposition
  1's quantity: the correction helps (ratio < 1) while ``(b h)^2`` is small;
* ``ultimate_bound_vs_r.png``: the empirical ultimate bound (``max |x|`` over the last quarter of
  the run) against the chapter-3 certificate's radius ``r`` (points below the diagonal respect
  the certificate); without certificates, the bound's distribution per mode.

Only runs with ``status = "ok"`` enter the plots.

The campaign tables per grid cell are :mod:`harness.sweeps.campaign`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from harness.sweeps.records import load_records  # noqa: E402


def metric_value(rec: Mapping[str, Any], key: str) -> float:
    """A record's metric ``key`` as a float (nan when absent or null)."""
    v = rec.get("metrics", {}).get(key)
    return math.nan if v is None else float(v)


def ok_records(records: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The records whose run ended with ``status = "ok"``."""
    return [r for r in records if r.get("status") == "ok"]


def modes_of(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """The controller modes present in ``records`` (sorted)."""
    return sorted({str(r["mode"]) for r in records})


def point_key(rec: Mapping[str, Any]) -> str:
    """The (parameter point, seed) a record belongs to, as a string: pairs modes' runs."""
    return json.dumps(rec.get("params", {}), sort_keys=True) + f"|{rec.get('seed')}"


def correction_pairs(
    records: Sequence[Mapping[str, Any]], metric: str = "final_error"
) -> list[tuple[float, float]]:
    """``(b h, metric(corrected) / metric(unmodified))`` per (parameter point, seed).

    ``b h`` is taken from the unmodified run (both runs see the same disturbance realisation;
    the measured ``g`` differs only through the trajectories). Pairs with a zero or non-finite
    denominator are left out.
    """
    by_mode: dict[str, dict[str, Mapping[str, Any]]] = {"corrected": {}, "unmodified": {}}
    for rec in ok_records(records):
        if rec["mode"] in by_mode:
            by_mode[rec["mode"]][point_key(rec)] = rec
    out = []
    for key, unmod in by_mode["unmodified"].items():
        corr = by_mode["corrected"].get(key)
        if corr is None:
            continue
        den, num, bh = (
            metric_value(unmod, metric),
            metric_value(corr, metric),
            metric_value(unmod, "bh"),
        )
        if math.isfinite(den) and den > 0 and math.isfinite(num) and math.isfinite(bh):
            out.append((bh, num / den))
    return out


def final_error_figure(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Box plot (with the runs as dots) of the final-state error per mode."""
    ok = ok_records(records)
    modes = modes_of(ok)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    data = [[metric_value(r, "final_error") for r in ok if r["mode"] == m] for m in modes]
    if modes:
        ax.boxplot(data, tick_labels=modes, showfliers=False)
        for i, vals in enumerate(data, start=1):
            ax.plot([i] * len(vals), vals, "o", ms=3, alpha=0.5, color="tab:blue")
        if all(v > 0 for vals in data for v in vals if math.isfinite(v)):
            ax.set_yscale("log")
    ax.set_ylabel("final-state error |x(t_end)|")
    ax.set_title(f"final-state error per mode ({len(ok)} runs)")
    return fig


def correction_ratio_figure(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Scatter of the corrected/unmodified final-error ratio against ``b h``."""
    pairs = correction_pairs(records)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    if pairs:
        bh, ratio = zip(*pairs, strict=True)
        ax.plot(bh, ratio, "o", ms=4, alpha=0.7)
        if all(r > 0 for r in ratio):
            ax.set_yscale("log")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("b h  (max |g| x period)")
    ax.set_ylabel("final error: corrected / unmodified")
    ax.set_title(f"neighbouring-extremal correction vs b h ({len(pairs)} pairs)")
    return fig


def ultimate_bound_figure(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Empirical ultimate bound against the certificate radius ``r`` (or per mode without it)."""
    ok = ok_records(records)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    with_r = [r for r in ok if math.isfinite(metric_value(r, "r_certificate"))]
    if with_r:
        for mode in modes_of(with_r):
            sel = [r for r in with_r if r["mode"] == mode]
            ax.plot(
                [metric_value(r, "r_certificate") for r in sel],
                [metric_value(r, "ultimate_bound") for r in sel],
                "o",
                ms=4,
                alpha=0.7,
                label=mode,
            )
        hi = max(
            max(metric_value(r, "r_certificate"), metric_value(r, "ultimate_bound")) for r in with_r
        )
        lo = min(
            min(metric_value(r, "r_certificate"), metric_value(r, "ultimate_bound")) for r in with_r
        )
        if lo > 0 and hi / lo > 20:  # the certificate is far from the data: log-log
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="bound = r")
        else:
            ax.plot([0, hi], [0, hi], "k--", lw=0.8, label="bound = r")
        ax.set_xlabel("certificate radius r")
        ax.legend()
        ax.set_title("empirical ultimate bound vs certificate")
    else:
        modes = modes_of(ok)
        data = [[metric_value(r, "ultimate_bound") for r in ok if r["mode"] == m] for m in modes]
        if modes:
            ax.boxplot(data, tick_labels=modes, showfliers=False)
        ax.set_title("empirical ultimate bound per mode (no [robustness] certificate)")
    ax.set_ylabel("max |x| over the last quarter of the run")
    return fig


def sweep_figures(records: Sequence[Mapping[str, Any]]) -> dict[str, Figure]:
    """The summary figures by file stem."""
    return {
        "final_error_by_mode": final_error_figure(records),
        "correction_ratio_vs_bh": correction_ratio_figure(records),
        "ultimate_bound_vs_r": ultimate_bound_figure(records),
    }


def write_sweep_plots(out_dir: str | Path, dpi: int = 120) -> dict[str, Path]:
    """Write the summary figures of a sweep folder as PNG into ``out_dir/plots``."""
    out_dir = Path(out_dir)
    records = list(load_records(out_dir).values())
    plots = out_dir / "plots"
    plots.mkdir(exist_ok=True)
    paths = {}
    for name, fig in sweep_figures(records).items():
        path = plots / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths[name] = path
    return paths
