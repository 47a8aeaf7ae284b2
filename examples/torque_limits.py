"""How often the flat method's box on ``u = p''`` asks the rover for torques its motors lack.

The MuJoCo rover (``harness/plants/mujoco_rover.py``) maps the controller's ``u = p''`` to wheel
torques through the flat map with the measured heading, forward speed and yaw rate and clips
the motor commands at ``torque_limit`` without a word. This script rebuilds the commanded
(pre-clip) wheel torques of every physics step from a run's log -- the plant's input path on
the logged ``u``, ``x``, ``heading`` and ``yaw_rate``, with the plant's own nominal ``M``,
``J``, ``La`` and wheel geometry -- and measures

* the time share of steps whose commanded torque exceeds the limit on either wheel;
* the largest excess in N m and in % of the limit;

for every mode of every library double-integrator rover scenario (``rover_*_v1`` on the
``mujoco_rover`` plant), and then runs the torque-limit pair side by side:
``rover_ch4_delay_torque_box_v1`` (the box QP) and ``rover_ch4_delay_torque_v1`` (the NLP of
``bspline_flat_torque``), printing the violation, the errors, the cost and the solve times,
and, for the NLP, how far the heading the plans predicted drifts from the rover's.

Last, the CPU time per solve of both solvers on the same states, interleaved.

Run from the repository root: ``.venv/bin/python examples/torque_limits.py [--library]
[--pair] [--timing]`` (all three without flags).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from harness.experiment import build_plant_for, build_setup, compare_scenario, run_mode
from harness.metrics import summarize
from harness.runner import RunLog
from harness.scenario import Scenario, list_scenarios, load_scenario
from rhc.flat import flat_input_to_wrench
from rhc.ocp import differential_drive_rows
from rhc.plan import Plan
from rhc.solvers.base import OCPSolver

PAIR = ("rover_ch4_delay_torque_box_v1", "rover_ch4_delay_torque_v1")
"""The box QP and the NLP on the same rover, delay and limit."""


def commanded_torques(log: RunLog, scenario: Scenario) -> tuple[np.ndarray, float]:
    """Commanded wheel torques ``(N, 2)`` (right, left; N m at the wheel, before the clip) of
    every physics step of a double-integrator rover run, and the motors' limit in N m.

    Step ``i``: ``(F, tau)`` of the flat map at the state read before it (``u[i]``,
    ``th = heading[i]``, ``v = cos th v_x + sin th v_y``, ``w = yaw_rate[i]``) with the plant's
    nominal ``M``, ``J``, ``La``; wheel torques ``r/2 (F +- tau/b)`` divided by the nominal
    gear factor (the motor command times the true gear).
    """
    plant = build_plant_for(scenario, build_setup(scenario).model)
    params, const = plant.params, plant.constants
    n = log.u.shape[0]
    th = log.extra["heading"][:n]
    vx, vy = log.x[:n, 1], log.x[:n, 3]
    s = np.column_stack(
        [np.zeros(n), np.zeros(n), th, np.cos(th) * vx + np.sin(th) * vy, log.extra["yaw_rate"][:n]]
    )
    wrench = flat_input_to_wrench(log.u, s, plant.flat)
    rows, _ = differential_drive_rows(const.wheel_radius, const.half_track, params.torque_limit)
    torques = wrench @ rows[[0, 2], 5:].T / params.nominal_gear_factor
    return torques, float(params.torque_limit)


def violation(log: RunLog, scenario: Scenario) -> dict[str, float]:
    """``share`` (of the run's time with a commanded torque over the limit), ``excess`` (N m)
    and ``excess_pct`` (% of the limit) of one run."""
    torques, limit = commanded_torques(log, scenario)
    peak = np.abs(torques).max(axis=1)
    over = peak > limit
    dt = np.diff(log.t)[: len(peak)]
    excess = float(max(peak.max() - limit, 0.0)) if peak.size else float("nan")
    return {
        "share": float(dt[over].sum() / dt.sum()) if dt.size else float("nan"),
        "excess": excess,
        "excess_pct": 100.0 * excess / limit,
        "peak": float(peak.max()) if peak.size else float("nan"),
    }


def library_scenarios() -> list[str]:
    """The library's double-integrator scenarios on the MuJoCo rover (flat input path)."""
    names = []
    for name in list_scenarios():
        if not (name.startswith("rover_") and name.endswith("_v1")) or name in PAIR:
            continue
        sc = load_scenario(name)
        if sc.plant.kind == "mujoco_rover" and sc.model.name == "double_integrator_2d":
            names.append(name)
    return names


def library_table() -> None:
    """One row per scenario and mode: share of time over the limit, largest excess."""
    print(
        "| scenario | limit (N m) | mode | time over the limit | peak commanded (N m) "
        "| max excess (N m) | max excess (% of limit) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in library_scenarios():
        sc = load_scenario(name)
        for mode, log in compare_scenario(sc).items():
            v = violation(log, sc)
            limit = sc.plant.params.torque_limit
            print(
                f"| `{name}` | {limit:g} | {mode} | {100 * v['share']:.1f} % | {v['peak']:.3f} "
                f"| {v['excess']:.3f} | {v['excess_pct']:.0f} % |"
            )


class RecordingSolver:
    """A solver that keeps every plan it returns (to compare its initial headings)."""

    def __init__(self, inner: OCPSolver) -> None:
        self.inner, self.ocp, self.name = inner, inner.ocp, inner.name
        self.plans: list[Plan] = []

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """The inner solver's plan, recorded."""
        plan = self.inner.solve(x0, warm_start)
        self.plans.append(plan)
        return plan


def heading_drift(log: RunLog, plans: list[Plan], period: float) -> float:
    """Largest difference (rad) between the heading a plan started from and the rover's at
    that plan's start: ``t_k`` (``ideal``, ``delayed``) or ``t_k + h`` (the predict-ahead
    modes), plan ``k`` solved in period ``k``; nan for plans without a heading."""
    ahead = log.mode in ("unmodified", "corrected")
    heading, worst = log.extra["heading"], float("nan")
    for k, plan in enumerate(plans):
        th0 = (plan.multipliers or {}).get("heading0")
        j = int(round((log.t_k[k] + (period if ahead else 0.0)) / log.dt))
        if th0 is None or not plan.success or j >= heading.size:
            continue
        diff = abs(float((heading[j] - th0 + np.pi) % (2 * np.pi) - np.pi))
        worst = diff if np.isnan(worst) else max(worst, diff)
    return worst


def pair_table() -> None:
    """The box QP and the NLP side by side on the torque-limit scenario, every mode."""
    print(
        "| solver | mode | time over the limit | max excess (N m, % of limit) | final error "
        "| integrated cost | IAE | solve median / p95 (ms) | heading drift (rad) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    runs = {}
    for name in PAIR:
        sc = load_scenario(name)
        setup = build_setup(sc)
        for mode in sc.modes:
            proxy = RecordingSolver(setup.solver)
            log = run_mode(replace(setup, solver=proxy), mode, sc.seed)
            runs[mode, name] = (sc, log, proxy.plans)
    for mode in load_scenario(PAIR[0]).modes:
        for name in PAIR:
            sc, log, plans = runs[mode, name]
            v = violation(log, sc)
            m = summarize(log, sc.ocp.Q_array, sc.ocp.R_array)
            drift = heading_drift(log, plans, sc.controller.period)
            print(
                f"| `{sc.solver.name}` | {mode} | {100 * v['share']:.1f} % "
                f"| {v['excess']:.3f} ({v['excess_pct']:.0f} %) | {m['final_state_error']:.4f} "
                f"| {m['integrated_cost']:.3f} | {m['iae_total']:.3f} "
                f"| {1e3 * m['solve_time_median']:.1f} / {1e3 * m['solve_time_p95']:.1f} "
                f"| {'-' if np.isnan(drift) else f'{drift:.3f}'} |"
            )


def timing_table(repeats: int = 3) -> None:
    """CPU time per solve (``time.process_time``) of the box QP and the NLP on the same
    problems, interleaved (QP, NLP, QP, NLP, ...): every period's state of the NLP's ``ideal``
    run, each solver warm-started from its own previous plan, ``repeats`` passes."""
    nlp_scenario = load_scenario(PAIR[1])
    log = run_mode(build_setup(nlp_scenario), "ideal", nlp_scenario.seed)
    solvers = {name: build_setup(load_scenario(name)).solver for name in PAIR}
    times: dict[str, list[float]] = {name: [] for name in PAIR}
    for _ in range(repeats):
        warm: dict[str, Plan | None] = dict.fromkeys(PAIR)
        for x0 in log.x_k:
            for name, solver in solvers.items():
                start = time.process_time()
                plan = solver.solve(x0, warm[name])
                times[name].append(time.process_time() - start)
                warm[name] = plan if plan.success else warm[name]
    print("| solver | CPU per solve: median / p95 / max (ms) |")
    print("|---|---|")
    for name, solver in solvers.items():
        ms = 1e3 * np.array(times[name])
        print(
            f"| `{solver.name}` | {np.median(ms):.2f} / {np.percentile(ms, 95):.2f} "
            f"/ {ms.max():.2f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--library", action="store_true", help="the library scenarios only")
    parser.add_argument("--pair", action="store_true", help="the torque-limit pair only")
    parser.add_argument("--timing", action="store_true", help="CPU time per solve only")
    args = parser.parse_args()
    every = not (args.library or args.pair or args.timing)
    if args.library or every:
        library_table()
        print()
    if args.pair or every:
        pair_table()
        print()
    if args.timing or every:
        timing_table()


if __name__ == "__main__":
    main()
