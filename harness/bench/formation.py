"""Bench section ``formation``: the N-rover closed loop against the number of rovers.

Rows, one per ``N`` in :data:`FORMATION_NS` (:func:`harness.formation.scaling_rows`): the
distributed linear RHC (line cost and communication graphs, delay 0, no loss) on the N-rover
MuJoCo world, ``loop_duration`` s simulated, no rendering: real-time factor, wall time per
physics step (controller included) and per rover, the controller's time per period, and a bare
``mj_step`` of the same world (the physics floor). ``N = 1`` is the one-rover plant under the
same per-rover LQ. Target: ``N = 16`` at least 5x real time.

Parallel rows, one per ``N`` in :data:`PARALLEL_NS` (:func:`parallel_rows`): ``N`` rovers
swapping places through the centre of a circle (complete graphs, collision penalty: the rovers
whose terms are active solve their own QP), the controller with the rovers' QPs in this process
and in :data:`PARALLEL_WORKERS` processes fed the same states: its wall time per period each,
QPs per period, and whether the plans are equal bit for bit.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from harness.bench.results import Results

FORMATION_NS = (1, 2, 4, 8, 16, 32)
"""Numbers of rovers of the scaling rows."""
PARALLEL_NS = (8, 16, 32)
"""Numbers of rovers of the parallel rows."""
PARALLEL_WORKERS = 2
"""Processes of the parallel rows."""
TARGET_N = 16
TARGET_RTF = 5.0


def row_name(n: int) -> str:
    """The row of ``N = n`` rovers."""
    return f"formation distributed closed loop, N = {n} (dt = 0.002 s, h = 0.1 s)"


def parallel_name(n: int) -> str:
    """The parallel row of ``N = n`` rovers."""
    return f"formation swap, rovers' QPs serial vs {PARALLEL_WORKERS} processes, N = {n}"


def swap_scenario(n_rovers: int, duration: float) -> Any:
    """``N`` rovers on a circle of ``N / 4`` m (at least 3 m) swapping to the antipodes:
    the library's ``formation_swap_v1`` weights, complete graphs, ideal network."""
    from harness.formation import parse_formation

    radius = max(3.0, 0.25 * n_rovers)
    return parse_formation(
        {
            "name": f"formation_swap_bench_{n_rovers}_v1",
            "formation": {
                "n_rovers": n_rovers,
                "shape": "swap",
                "spacing": radius,
                "graph": "complete",
                "start": "circle",
                "start_radius": radius,
                "start_jitter": 0.1,
                "w_rel": 0.1,
                "r": 5.0,
                "safe_distance": 1.5,
            },
            "plant": {"dt": 0.002},
            "run": {"duration": duration, "seeds": [0], "modes": ["distributed"]},
        },
        f"parallel benchmark N = {n_rovers}",
    )


def parallel_rows(ns: tuple[int, ...], duration: float) -> list[dict[str, float]]:
    """Serial against parallel QPs of the swap formation for each ``N`` in ``ns``.

    The closed loop runs once (serial); then two fresh controllers, one solving the rovers'
    QPs in this process and one in :data:`PARALLEL_WORKERS` processes, are given the same
    measured states period by period, interleaved (serial, parallel, serial, ...), and each
    ``solve`` is timed. Each row: ``n_rovers``, ``qps_per_period`` (rovers solving their own QP,
    mean), ``ctrl_ms_serial`` and ``ctrl_ms_parallel`` (the controller's wall time per period,
    mean), ``speedup`` (their ratio), ``rtf`` (the closed loop's, serial) and ``identical``
    (1 when every plan of the two controllers is equal bit for bit).
    """
    from harness.formation import formation_executor, run_formation
    from rhc.formation import DistributedFormationRHC, Network, neighbour_graph

    rows = []
    with formation_executor(workers=PARALLEL_WORKERS) as (executor, chunks):
        for n in ns:
            sc = swap_scenario(n, duration)
            log = run_formation(sc, "distributed", 0)
            spec = sc.formation
            problem = spec.problem(spec.offsets())
            comm = neighbour_graph(spec.comm_graph, n)
            ctrls = [
                DistributedFormationRHC(problem, Network(comm)),
                DistributedFormationRHC(problem, Network(comm), executor, chunks),
            ]
            ctrls[1].solve(log.x[0])  # start the workers
            ctrls[1].reset()
            times = np.zeros((len(log.x) - 1, 2))
            same, qps = True, []
            for k, x in enumerate(log.x[:-1]):
                plans = []
                for c, ctrl in enumerate(ctrls):
                    t0 = time.perf_counter()
                    plans.append(ctrl.solve(x, float(log.t[k])))
                    times[k, c] = time.perf_counter() - t0
                same = same and np.array_equal(plans[0].u, plans[1].u)
                qps.append(ctrls[0].own_qps)
            serial, parallel = times.mean(axis=0) * 1e3
            rows.append(
                {
                    "n_rovers": float(n),
                    "qps_per_period": float(np.mean(qps)),
                    "ctrl_ms_serial": float(serial),
                    "ctrl_ms_parallel": float(parallel),
                    "speedup": float(serial / parallel),
                    "rtf": float(log.t[-1] / log.wall_time),
                    "identical": 1.0 if same else 0.0,
                }
            )
    return rows


def bench_formation(cfg: object, res: Results) -> None:
    """Add the scaling rows, the ``N = 16`` real-time target and the parallel rows to
    ``res``."""
    from harness.formation import scaling_rows

    sec = "formation"
    duration = float(cfg.loop_duration)  # type: ignore[attr-defined]
    for row in scaling_rows(FORMATION_NS, duration):
        n = int(row.pop("n_rovers"))
        res.add(sec, row_name(n), None, **row)
    target = res.row(sec, row_name(TARGET_N))
    res.target(
        f"{TARGET_N} rovers, distributed linear RHC closed loop (x real time)",
        float("nan") if target is None else target["rtf"],
        TARGET_RTF,
        ">=",
        "x",
    )
    for row in parallel_rows(PARALLEL_NS, duration):
        n = int(row.pop("n_rovers"))
        res.add(sec, parallel_name(n), None, **row)


def plot_scaling(
    distributed: list[dict[str, float]], centralised: list[dict[str, float]], path: str
) -> None:
    """The scaling figure: real-time factor (wall and CPU) and wall time per physics step
    against ``N``, distributed and centralised, with the bare ``mj_step`` and the 5x target.

    Args:
        distributed, centralised: :func:`harness.formation.scaling_rows` of each mode.
        path: The PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def col(rows: list[dict[str, float]], key: str) -> tuple[np.ndarray, np.ndarray]:
        return np.array([r["n_rovers"] for r in rows]), np.array([r[key] for r in rows])

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for rows, label, style, colour in (
        (distributed, "distributed", "o", "C0"),
        (centralised, "centralised", "s", "C1"),
    ):
        n, rtf = col(rows, "rtf")
        _, rtf_cpu = col(rows, "rtf_cpu")
        _, us = col(rows, "us_per_physics_step")
        ax1.plot(n, rtf, style + "-", color=colour, label=f"{label}, wall time")
        ax1.plot(n, rtf_cpu, style + "--", color=colour, alpha=0.6, label=f"{label}, CPU time")
        ax2.plot(n, us, style + "-", color=colour, label=f"{label}, wall time")
        dt_us = 2000.0  # the physics step dt = 2 ms in us
        ax2.plot(
            n, dt_us / rtf_cpu, style + "--", color=colour, alpha=0.6, label=f"{label}, CPU time"
        )
    n, bare = col(distributed, "mj_step_us")
    ax2.plot(n, bare, "k:", label="bare mj_step, wall time")
    ax1.axhline(
        TARGET_RTF, color="r", lw=0.8, ls="--", label=f"target {TARGET_RTF:g}x at N = {TARGET_N}"
    )
    for ax in (ax1, ax2):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("rovers N")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    ax1.set_ylabel("real-time factor (simulated / elapsed)", fontsize=9)
    ax2.set_ylabel("us per physics step, controller included", fontsize=9)
    fig.suptitle(
        "N-rover formation closed loop: dt = 2 ms, h = 0.1 s, 10 s simulated, no rendering",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """``python -m harness.bench.formation [--duration S] [--figure PNG] [--no-parallel]``:
    the scaling rows of both modes and the parallel rows, as JSON; the scaling figure."""
    import argparse
    import json

    from harness.formation import scaling_rows

    parser = argparse.ArgumentParser(prog="python -m harness.bench.formation")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s per run")
    parser.add_argument("--figure", default=None, help="write the scaling figure here (PNG)")
    parser.add_argument("--no-parallel", action="store_true", help="skip the parallel rows")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration: found {args.duration}; expected a number > 0 s")
    dist = scaling_rows(FORMATION_NS, args.duration)
    cent = scaling_rows(FORMATION_NS[1:], args.duration, mode="centralised")
    out: dict[str, Any] = {"distributed": dist, "centralised": cent}
    if not args.no_parallel:
        out["parallel"] = parallel_rows(PARALLEL_NS, args.duration)
    print(json.dumps(out, indent=1))
    if args.figure:
        plot_scaling(dist, cent, args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
