"""Benchmark results: sample statistics, the results table, the targets and their report.

A :class:`Results` collects rows (a named figure with its samples' median and spread) per
section, and the targets evaluated on them (:func:`evaluate_targets`: ratios or medians
measured in the same run, each ``PASS`` or ``MISS``); :func:`format_results` prints them for a
terminal and :func:`markdown_table` for ``docs/performance.md``.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np

LIBRARIES = ("numpy", "scipy", "casadi", "mujoco", "daqp", "osqp", "control", "pymunk", "av")
"""Libraries whose versions are recorded with the results."""
SAME_OPTIMUM_RTOL = 1e-6
"""Relative cost difference under which two same-parametrisation optima count as equal."""
LOOP_MODES = ("ideal", "corrected")
"""Controller modes whose closed-loop real-time factor is measured."""


# ------------------------------------------------------------------------------ statistics
@dataclass(frozen=True)
class Stats:
    """Summary of samples (seconds, or any unit): count, median, p10, p90, min, max."""

    n: int
    median: float
    p10: float
    p90: float
    min: float
    max: float


def summarize_samples(samples: Sequence[float]) -> Stats:
    """Median and spread of ``samples`` (finite values only; NaNs when there are none)."""
    a = np.asarray(samples, dtype=float).reshape(-1)
    a = a[np.isfinite(a)]
    if a.size == 0:
        nan = float("nan")
        return Stats(0, nan, nan, nan, nan, nan)
    p10, med, p90 = np.percentile(a, [10.0, 50.0, 90.0])
    return Stats(int(a.size), float(med), float(p10), float(p90), float(a.min()), float(a.max()))


def time_calls(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Fastest wall time in s of ``repeats`` calls of ``fn`` and the last call's result."""
    best = math.inf
    out = None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


# ------------------------------------------------------------------------------ results
@dataclass
class Results:
    """Everything measured: ``rows`` per section, ``targets``, ``profiles``, ``machine``."""

    machine: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    rows: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    targets: list[dict[str, Any]] = field(default_factory=list)
    profiles: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def add(self, section: str, name: str, stats: Stats | None = None, **extra: Any) -> None:
        """Add a row; ``stats`` (seconds) become ``median_s``, ``p10_s``, ``p90_s``, ``n``."""
        row: dict[str, Any] = {"name": name}
        if stats is not None:
            row.update(median_s=stats.median, p10_s=stats.p10, p90_s=stats.p90, n=stats.n)
        row.update(extra)
        self.rows.setdefault(section, []).append(row)

    def row(self, section: str, name: str) -> dict[str, Any] | None:
        """The row called ``name`` in ``section``, or None."""
        for r in self.rows.get(section, []):
            if r["name"] == name:
                return r
        return None

    def target(self, name: str, value: float, limit: float, kind: str, unit: str = "") -> None:
        """Record a target: ``kind`` ``">="`` or ``"<="``; NaN values count as MISS."""
        ok = bool(np.isfinite(value) and (value >= limit if kind == ">=" else value <= limit))
        self.targets.append(
            {"name": name, "value": value, "limit": limit, "kind": kind, "unit": unit, "pass": ok}
        )

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable dict (NaN and inf written as null)."""

        def clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list | tuple):
                return [clean(x) for x in v]
            if isinstance(v, float | np.floating):
                return float(v) if math.isfinite(v) else None
            if isinstance(v, np.integer | np.bool_):
                return v.item()
            return v

        return clean(
            {
                "machine": self.machine,
                "config": self.config,
                "rows": self.rows,
                "targets": self.targets,
                "profiles": self.profiles,
                "notes": self.notes,
            }
        )


def machine_info() -> dict[str, Any]:
    """CPU model (``/proc/cpuinfo``), core count, platform, Python and library versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {}
    for lib in LIBRARIES:
        try:
            versions[lib] = metadata.version({"control": "control", "av": "av"}.get(lib, lib))
        except metadata.PackageNotFoundError:
            versions[lib] = "not installed"
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_1min": load,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
    }


# ------------------------------------------------------------------------------ targets
TARGET_ROWS: dict[str, tuple[str, str]] = {
    "qp": ("solvers", "bspline_flat QP daqp (box, cold)"),
    "qp_warm": ("solvers", "bspline_flat QP daqp (box, closed-loop warm)"),
    "map": ("solvers", "bspline_flat map (no box)"),
    "ipopt": ("solvers", "CasADi+IPOPT same B-spline problem (box, cold)"),
    "transcription": ("solvers", "CasADi+IPOPT transcription multiple_shooting N=50 (box)"),
    "python_control": (
        "solvers",
        "python-control flatsys.solve_flat_optimal, same B-spline basis (box)",
    ),
    "dompc": ("solvers", "do-mpc MPC.make_step, N=50 collocation (box, closed-loop warm)"),
    "control_mpc": ("solvers", "python-control create_mpc_iosystem step, 10 steps of 0.5 s (box)"),
    "correct_free": ("correction", "extremal.correct on-line part (no box, unconstrained)"),
    "correct_box": ("correction", "extremal.correct on-line part (box, active_set)"),
}
"""The rows (section, name) the targets are formed from; ``tests/test_bench.py`` checks that a
benchmark run emits every one of them, so renaming a row cannot silently drop its target."""

TARGET_ROW_PREFIXES: dict[str, tuple[str, str]] = {
    mode: ("closed_loop", f"mujoco_rover closed loop ({mode},") for mode in LOOP_MODES
}
"""Closed-loop rows named by prefix (the rest of the name states dt and h)."""


def evaluate_targets(res: Results) -> None:
    """The performance targets, each a ratio or median measured in this run."""
    qp = res.row(*TARGET_ROWS["qp"])
    qp_warm = res.row(*TARGET_ROWS["qp_warm"])
    um = res.row(*TARGET_ROWS["map"])
    ip = res.row(*TARGET_ROWS["ipopt"])
    tr = res.row(*TARGET_ROWS["transcription"])
    pc = res.row(*TARGET_ROWS["python_control"])
    if pc is not None and "median_s" not in pc:
        pc = None  # not measured (python-control missing)
    if qp and ip:
        res.target(
            "flat QP vs IPOPT same problem (speed-up)",
            ip["median_s"] / qp["median_s"],
            50.0,
            ">=",
            "x",
        )
        res.target(
            "IPOPT same problem: cost rel. difference",
            ip["max_rel_cost_vs_qp"],
            SAME_OPTIMUM_RTOL,
            "<=",
        )
    if qp and tr:
        res.target(
            "flat QP vs IPOPT transcription (speed-up)",
            tr["median_s"] / qp["median_s"],
            50.0,
            ">=",
            "x",
        )
    if qp and pc:
        res.target(
            "flat QP vs python-control flat (speed-up)",
            pc["median_s"] / qp["median_s"],
            1000.0,
            ">=",
            "x",
        )
        res.target(
            "python-control flat: cost rel. difference",
            pc["max_rel_cost_vs_qp"],
            SAME_OPTIMUM_RTOL,
            "<=",
        )
    for key, label, limit in (
        ("dompc", "do-mpc make_step (closed-loop warm)", 50.0),
        ("control_mpc", "python-control MPC step", 1000.0),
    ):
        step = res.row(*TARGET_ROWS[key])
        if qp_warm and step and "median_s" in step:
            res.target(
                f"flat QP warm vs {label} (speed-up)",
                step["median_s"] / qp_warm["median_s"],
                limit,
                ">=",
                "x",
            )
    if qp:
        res.target("constrained solve median (cold)", qp["median_s"] * 1e6, 50.0, "<=", "us")
    if qp_warm:
        res.target("constrained solve median (warm)", qp_warm["median_s"] * 1e6, 50.0, "<=", "us")
    if um:
        res.target("unconstrained solve median", um["median_s"] * 1e6, 10.0, "<=", "us")
    for key, label in (
        ("correct_free", "no box, unconstrained"),
        ("correct_box", "box, active_set"),
    ):
        row = res.row(*TARGET_ROWS[key])
        if row:
            res.target(f"correction on-line / solve ({label})", row["ratio_to_solve"], 0.10, "<=")
    for mode, (section, prefix) in TARGET_ROW_PREFIXES.items():
        for row in res.rows.get(section, []):
            if row["name"].startswith(prefix) and "rtf" in row:
                res.target(
                    f"MuJoCo closed loop real-time factor ({mode}, no video)",
                    row["rtf"],
                    MUJOCO_RTF_TARGETS[mode],
                    ">=",
                    "x",
                )
    _sweep_targets(res)


MUJOCO_RTF_TARGETS = {"ideal": 150.0, "corrected": 100.0}
"""Real-time factor targets of the bench's MuJoCo rover loop per mode (one solve per period;
the correction adds the prediction, the sweep and the on-line part)."""

SWEEP_TARGETS = {"speedup": 1.8, "dask_vs_local": 0.9, "overhead_ms": 5.0}
"""Sweep targets: 2 workers' speed-up against in process, Dask's runs/s against the started
local pool's, and the pool's overhead per run (ms)."""


def _sweep_targets(res: Results) -> None:
    """Per sweep problem (rows ``"<problem>: <executor>"`` of ``harness.bench.suite``)."""
    rows = {r["name"]: r for r in res.rows.get("sweep", []) if "runs_per_s" in r}
    for problem in ("ode", "rover"):
        cold = rows.get(f"{problem}: local, 2 workers")
        pool = rows.get(f"{problem}: local pool, 2 workers (started)")
        dask = rows.get(f"{problem}: dask LocalCluster, 2 workers (started)")
        for label, row in (("started in the sweep", cold), ("started pool", pool)):
            if row is not None:
                res.target(
                    f"{problem} sweep: 2 workers vs in process ({label})",
                    row["speedup"],
                    SWEEP_TARGETS["speedup"],
                    ">=",
                    "x",
                )
        if pool is not None:
            res.target(
                f"{problem} sweep: pool overhead per run (started pool)",
                pool["pool_overhead_ms_per_run"],
                SWEEP_TARGETS["overhead_ms"],
                "<=",
                "ms",
            )
        if pool is not None and dask is not None:
            res.target(
                f"{problem} sweep: dask / started local pool runs per s",
                dask["runs_per_s"] / pool["runs_per_s"],
                SWEEP_TARGETS["dask_vs_local"],
                ">=",
            )
        measured = [r for n, r in rows.items() if n.startswith(f"{problem}: ")]
        if len(measured) > 1:
            res.target(
                f"{problem} sweep: runs differing from in process (all executors)",
                float(sum(r["differing_runs"] for r in measured)),
                0.0,
                "<=",
            )


def _fmt_time(s: float) -> str:
    if not isinstance(s, float | int) or not math.isfinite(s):
        return "-"
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.3g}"
    return str(v)


def format_results(res: Results) -> str:
    """Human-readable report: machine, one table per section, targets with PASS / MISS."""
    m = res.machine
    lines = [
        f"rhc-testbed bench  {m.get('date', '')}",
        f"cpu: {m.get('cpu')}  cores: {m.get('cores')}  load(1 min): {_fmt(m.get('load_1min'))}",
        f"platform: {m.get('platform')}  python {m.get('python')}",
        "versions: " + ", ".join(f"{k} {v}" for k, v in m.get("versions", {}).items()),
    ]
    for section, rows in res.rows.items():
        lines += ["", f"== {section} =="]
        for row in rows:
            if "median_s" in row:
                head = (
                    f"  {row['name']:<66} median {_fmt_time(row['median_s']):>10}  "
                    f"p10 {_fmt_time(row['p10_s']):>10}  p90 {_fmt_time(row['p90_s']):>10}  "
                    f"n {row['n']}"
                )
            else:
                head = f"  {row['name']}"
            rest = {
                k: v for k, v in row.items() if k not in ("name", "median_s", "p10_s", "p90_s", "n")
            }
            lines.append(head)
            if rest:
                lines.append("      " + "  ".join(f"{k}={_fmt(v)}" for k, v in rest.items()))
    lines += ["", "== targets =="]
    for t in res.targets:
        lines.append(
            f"  {'PASS' if t['pass'] else 'MISS'}  {t['name']:<52} {_fmt(t['value'])} {t['unit']}"
            f"  (target {t['kind']} {_fmt(t['limit'])} {t['unit']})"
        )
    for name, text in res.profiles.items():
        lines += ["", f"== profile: {name} ==", text]
    return "\n".join(lines)


def _cell(row: dict[str, Any]) -> str:
    if row.get("median_s") is not None:
        return (
            f"{_fmt_time(row['median_s'])} (p10 {_fmt_time(row['p10_s'])}, "
            f"p90 {_fmt_time(row['p90_s'])}, n {row['n']})"
        )
    keys = ("rtf", "fps", "runs_per_s", "steps_per_s", "value_s", "error")
    parts = [f"{k} {_fmt(row[k])}" for k in keys if k in row and row[k] is not None]
    return ", ".join(parts) or "-"


def markdown_table(data: dict[str, Any]) -> str:
    """Markdown of a saved result (:meth:`Results.to_json`): machine line, rows, targets."""
    m = data.get("machine", {})
    versions = ", ".join(f"{k} {v}" for k, v in m.get("versions", {}).items())
    quick = " (quick)" if data.get("config", {}).get("n_states", 200) < 200 else ""
    lines = [
        f"### {m.get('date', '')}{quick}",
        "",
        f"{m.get('cpu')}, {m.get('cores')} cores, load {_fmt(m.get('load_1min'))}; "
        f"{m.get('platform')}; Python {m.get('python')}; {versions}",
        "",
        "| section | measurement | result |",
        "|---|---|---|",
    ]
    for section, rows in data.get("rows", {}).items():
        for row in rows:
            lines.append(f"| {section} | {row['name']} | {_cell(row)} |")
    lines += ["", "| target | value | criterion | |", "|---|---|---|---|"]
    for t in data.get("targets", []):
        value = "-" if t["value"] is None else f"{_fmt(float(t['value']))} {t['unit']}"
        lines.append(
            f"| {t['name']} | {value} | {t['kind']} {_fmt(float(t['limit']))} {t['unit']} "
            f"| {'PASS' if t['pass'] else 'MISS'} |"
        )
    return "\n".join(lines) + "\n"
