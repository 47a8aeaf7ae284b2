"""The comparison table and figures of docs/results_nonlinear.md.

Runs the unicycle scenarios (``rover_unicycle_pose_v1``, ``rover_unicycle_lemniscate_v1``) on
the MuJoCo rover in every mode -- ``ideal``, ``unmodified``, ``corrected``, ``advanced_step``,
``rti`` with the simulated delay, and ``unmodified`` / ``corrected`` once more with
``delay_source = "measured"`` (the solve's wall time decides when the plan arrives) -- and
prints one Markdown table per scenario with :func:`harness.metrics.tracking_metrics`, the
solve times per period (median, p95, max; for ``rti`` the feedback phase), the on-line part of
the correcting modes and the deadline misses; writes ``docs/figures/<scenario>_paths.png``
(the paths of every mode with the reference drawn).

Run from the repository root: ``.venv/bin/python examples/nonlinear_comparison.py [--out DIR]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from harness.experiment import build_setup, run_mode  # noqa: E402
from harness.metrics import deadline_misses, solve_time_stats, tracking_metrics  # noqa: E402
from harness.scenario import load_scenario, parse_scenario  # noqa: E402

SCENARIOS = ("rover_unicycle_pose_v1", "rover_unicycle_lemniscate_v1")
SIMULATED = ("ideal", "unmodified", "corrected", "advanced_step", "rti")
MEASURED = ("unmodified", "corrected")
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"


def _measured(scenario):
    data = scenario.resolved()
    data["controller"]["delay_source"] = "measured"
    return parse_scenario(data, source=f"{scenario.source} (delay_source = measured)")


def _row(label: str, setup, log) -> dict[str, float | str]:
    ocp = setup.ocp
    limit = setup.scenario.resolved()["ocp"]["wheels"]["torque_limit"]
    m = tracking_metrics(
        log.t, log.x, log.u, ocp.reference, ocp.Q, ocp.R, log.extra.get("wheel_torque"), limit
    )
    st = solve_time_stats(log.solve_time)
    online = log.info.get("correction_time")
    m.update(
        mode=label,
        solve_median=st["median"],
        solve_p95=st["p95"],
        solve_max=st["max"],
        online_median=float(np.nanmedian(online)) if online is not None else float("nan"),
        misses=deadline_misses(log.deadline_missed),
        failure="" if log.failure is None else log.failure.cause,
    )
    return m


def _table(rows: list[dict]) -> str:
    head = (
        "| mode | tracking RMS (m) | max lateral (m) | final position (m) | final heading (rad) "
        "| cost | torque saturated (s) | solve median / p95 / max (ms) | on-line part median "
        "(ms) | deadline misses |"
    )
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['mode']} | {r['tracking_rms']:.4f} | {r['lateral_max']:.4f} | "
            f"{r['final_position_error']:.4f} | {r['final_heading_error']:.4f} | "
            f"{r['tracking_cost']:.3f} | {r['torque_saturation_time']:.2f} | "
            f"{1e3 * r['solve_median']:.3f} / {1e3 * r['solve_p95']:.3f} / "
            f"{1e3 * r['solve_max']:.3f} | {1e3 * r['online_median']:.3f} | {r['misses']} |"
            + (f" failed: {r['failure']}" if r["failure"] else "")
        )
    return "\n".join(lines)


def _figure(name: str, setup, logs: dict, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ref = setup.ocp.reference
    if ref is not None:
        tt = np.linspace(0, setup.scenario.run.duration, 600)
        pr = np.array([ref.at(t)[0][:2] for t in tt])
        ax.plot(pr[:, 0], pr[:, 1], "k--", lw=2, label="reference")
    else:
        ax.plot([0], [0], "k*", ms=12, label="target pose")
    for label, log in logs.items():
        ax.plot(log.x[:, 0], log.x[:, 1], lw=1.2, label=label)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(name)
    ax.legend(fontsize=7, loc="best")
    path = out / f"{name}_paths.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder of the figures")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in SCENARIOS:
        scenario = load_scenario(name)
        setup = build_setup(scenario)
        rows, logs = [], {}
        for mode in SIMULATED:
            log = run_mode(setup, mode, scenario.seed)
            rows.append(_row(mode, setup, log))
            logs[mode] = log
        measured = build_setup(_measured(scenario))
        for mode in MEASURED:
            log = run_mode(measured, mode, scenario.seed)
            rows.append(_row(f"{mode} (measured)", measured, log))
        print(f"\n### {name}\n")
        print(_table(rows))
        print(f"\nfigure: {_figure(name, setup, logs, args.out)}")


if __name__ == "__main__":
    main()
