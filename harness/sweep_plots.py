"""Summary plots of a sweep folder (see :mod:`harness.sweep`).

* ``final_error_by_mode.png``: distribution of the final-state error ``|x(t_end)|`` per mode;
* ``correction_ratio_vs_bh.png``: ``final_error(corrected) / final_error(unmodified)`` for each
  (parameter point, seed) against ``b h`` (measured ``max |g|`` times the period), Proposition
  1's quantity: the correction helps (ratio < 1) while ``(b h)^2`` is small;
* ``ultimate_bound_vs_r.png``: the empirical ultimate bound (``max |x|`` over the last quarter of
  the run) against the chapter-3 certificate's radius ``r`` (points below the diagonal respect
  the certificate); without certificates, the bound's distribution per mode.

Only runs with ``status = "ok"`` enter the plots.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


def _metric(rec: Mapping[str, Any], key: str) -> float:
    v = rec.get("metrics", {}).get(key)
    return math.nan if v is None else float(v)


def _ok(records: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in records if r.get("status") == "ok"]


def _modes(records: Sequence[Mapping[str, Any]]) -> list[str]:
    return sorted({str(r["mode"]) for r in records})


def _point_key(rec: Mapping[str, Any]) -> str:
    import json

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
    for rec in _ok(records):
        if rec["mode"] in by_mode:
            by_mode[rec["mode"]][_point_key(rec)] = rec
    out = []
    for key, unmod in by_mode["unmodified"].items():
        corr = by_mode["corrected"].get(key)
        if corr is None:
            continue
        den, num, bh = _metric(unmod, metric), _metric(corr, metric), _metric(unmod, "bh")
        if math.isfinite(den) and den > 0 and math.isfinite(num) and math.isfinite(bh):
            out.append((bh, num / den))
    return out


def final_error_figure(records: Sequence[Mapping[str, Any]]) -> Figure:
    """Box plot (with the runs as dots) of the final-state error per mode."""
    ok = _ok(records)
    modes = _modes(ok)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    data = [[_metric(r, "final_error") for r in ok if r["mode"] == m] for m in modes]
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
    ok = _ok(records)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    with_r = [r for r in ok if math.isfinite(_metric(r, "r_certificate"))]
    if with_r:
        for mode in _modes(with_r):
            sel = [r for r in with_r if r["mode"] == mode]
            ax.plot(
                [_metric(r, "r_certificate") for r in sel],
                [_metric(r, "ultimate_bound") for r in sel],
                "o",
                ms=4,
                alpha=0.7,
                label=mode,
            )
        hi = max(max(_metric(r, "r_certificate"), _metric(r, "ultimate_bound")) for r in with_r)
        ax.plot([0, hi], [0, hi], "k--", lw=0.8, label="bound = r")
        ax.set_xlabel("certificate radius r")
        ax.legend()
        ax.set_title("empirical ultimate bound vs certificate")
    else:
        modes = _modes(ok)
        data = [[_metric(r, "ultimate_bound") for r in ok if r["mode"] == m] for m in modes]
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
    from harness.sweep import load_records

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
