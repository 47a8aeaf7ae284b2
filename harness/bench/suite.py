"""Benchmarks: the project's solvers against the baselines, in one process, on the same problems.

``rhc-harness bench`` (or ``python -m harness.bench``) measures, with the machine and the
library versions printed alongside:

* ``solvers`` -- the thesis's OCP (2D double integrator, ``T = 5`` s, ``N = 10`` spline
  intervals, ``Q = R = I``, ``P`` from :func:`rhc.terminal.terminal_ingredients`), with the box
  ``|u_i| <= 1`` and without it, from seeded initial states drawn in a box around
  ``[5, -1, -6, 0]`` (cold) and along a perturbed closed-loop state sequence (warm-started from
  the previous plan): the flat B-spline QP with every backend, CasADi + IPOPT on the same
  problem, CasADi + IPOPT direct transcription (multiple shooting and collocation) and
  python-control (``flatsys.solve_flat_optimal`` on the same B-spline basis, and
  ``optimal.solve_optimal_trajectory``). Every result is re-evaluated under the project's
  *exact* cost (:func:`exact_cost`: matrix exponentials, no quadrature error), so "same
  optimum" is a checked number, not a claim;
* ``correction`` -- the on-line part of the neighbouring-extremal correction
  (:func:`rhc.extremal.correct`) against a full solve of the same problem, and the per-period
  correction and sweep times logged by a ``corrected`` closed loop;
* ``closed_loop`` -- real-time factor (simulated s / wall s) of the ODE, MuJoCo and pymunk plants,
  the bare MuJoCo step rate, and the same loop followed by video (render + encode the replay);
* ``video`` -- frames per second of rendering and of H.264 encoding at 640x480;
* ``sweep`` -- runs per second of an ODE and a MuJoCo rover sweep in process, on 1 and 2 local
  workers, on a started local pool and on a started local Dask cluster of 2, with the results
  compared run by run.

Each figure is a median with p10/p90 over the samples; targets are ratios or medians measured in
the same run and print ``PASS`` / ``MISS``. Timings are wall-clock (``time.perf_counter``) and
depend on the machine and its load; the numbers of a run are comparable with each other, not
with another machine's. ``--json PATH`` saves everything; ``docs/performance.md`` keeps a table.
"""

from __future__ import annotations

import cProfile
import importlib.util
import io
import logging
import math
import os
import pstats
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.bench.baselines import (
    IpoptKnotBaseline,
    exact_cost,
    python_control_flat,
    python_control_ocp,
)
from harness.bench.results import (
    LOOP_MODES,
    Results,
    Stats,
    evaluate_targets,
    machine_info,
    summarize_samples,
    time_calls,
)
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.plan import Plan

SECTIONS = ("solvers", "correction", "closed_loop", "video", "sweep", "nonlinear", "formation")
"""Benchmark sections, in the order they run."""

THESIS_X0 = (5.0, -1.0, -6.0, 0.0)
"""Initial state of the thesis's double-integrator examples (ch. 2, 3)."""
STATE_BOX = (2.0, 1.0, 2.0, 1.0)
"""Half widths of the box around :data:`THESIS_X0` the initial states are drawn from."""
QP_BACKENDS = ("daqp", "osqp", "qpoases")
"""QP backends of the ``bspline_flat`` solver that are benchmarked."""
ROVER_X0 = (1.0, 0.0, -0.8, 0.0)
"""Initial off-axis point state of the rover runs (m, m/s): inside the 4 m arena."""


OPTIONAL_PACKAGES: dict[str, tuple[str, str]] = {
    "control": ("python-control", "bench"),
    "distributed": ("dask.distributed", "distributed"),
    "do_mpc": ("do-mpc", "dompc"),
}
"""Import name -> (package, extra of this project that installs it) of the optional baselines."""

PYTHON_CONTROL_ROWS = (
    "python-control flatsys.solve_flat_optimal, same B-spline basis (box)",
    "python-control optimal.solve_optimal_trajectory (box)",
)
"""The python-control baseline rows of the ``solvers`` section."""
MPC_STEP_ROWS = {
    "do_mpc": (
        "do-mpc MPC.make_step, N=50 collocation (box, cold)",
        "do-mpc MPC.make_step, N=50 collocation (box, closed-loop warm)",
    ),
    "control": ("python-control create_mpc_iosystem step, 10 steps of 0.5 s (box)",),
}
"""The controller-step baseline rows (what a user of do-mpc or python-control would call once
per control period), by the package they need."""
DOMPC_STATES = 10
"""At most this many states are solved by each do-mpc row (a cold step takes about a second)."""
MPC_STEP_DT = 0.5
"""Sampling time in s of python-control's discrete-time MPC (the knot spacing of ``T = 5`` s
with ``N = 10`` spline intervals)."""


def missing_baselines() -> dict[str, str]:
    """Import name -> "not measured" message, for each :data:`OPTIONAL_PACKAGES` not installed."""
    out = {}
    for module, (package, extra) in OPTIONAL_PACKAGES.items():
        if importlib.util.find_spec(module) is None:
            out[module] = (
                f"not measured: {package} is not installed "
                f'(pip install -e ".[{extra}]", or pip install rhc-testbed[{extra}])'
            )
    return out


# ------------------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs and how many samples it takes.

    Attributes:
        n_states: Seeded initial states drawn in the box around :data:`THESIS_X0`.
        n_closed_loop: Length of the closed-loop state sequence (warm-started solves).
        repeats: Timed calls per state for the fast solvers (the fastest of them is the sample,
            which filters out preemption by other processes).
        n_ipopt: States solved by the IPOPT baselines.
        n_python_control: States solved by each python-control baseline (seconds per solve).
        loop_duration: Simulated length in s of each closed-loop real-time-factor run.
        loop_repeats: Runs of each closed loop, the modes interleaved (rows: median and
            spread; a 10 s MuJoCo loop lasts under 0.1 s, and single runs of it ranged from
            113x to 166x real time within one bench run).
        video_duration: Simulated length in s rendered into the video benchmark.
        sweep_runs: Runs of the ODE sweep throughput measurement.
        rover_sweep_runs: Runs of the MuJoCo rover sweep throughput measurement.
        sweep_duration: Simulated length in s of each sweep run.
        sweep_repeats: Interleaved rounds over the sweep executors (rows give their median).
        dask: Also measure a local Dask cluster.
        seed: Seed of every random draw of the benchmark.
        sections: Which of :data:`SECTIONS` to run.
        profile: Keep cProfile's top entries of the solve loops and the MuJoCo loop.
    """

    n_states: int = 200
    n_closed_loop: int = 100
    repeats: int = 5
    n_ipopt: int = 40
    n_python_control: int = 3
    loop_duration: float = 10.0
    loop_repeats: int = 11
    video_duration: float = 2.0
    sweep_runs: int = 200
    rover_sweep_runs: int = 60
    sweep_duration: float = 2.0
    sweep_repeats: int = 3
    dask: bool = True
    seed: int = 0
    sections: tuple[str, ...] = SECTIONS
    profile: bool = False

    def __post_init__(self) -> None:
        for name in (
            "n_states",
            "n_closed_loop",
            "repeats",
            "n_ipopt",
            "n_python_control",
            "loop_repeats",
            "sweep_repeats",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BenchConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("sweep_runs", "rover_sweep_runs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise ValueError(f"BenchConfig.{name} must be an int >= 2, got {v!r}")
        for name in ("loop_duration", "video_duration", "sweep_duration"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"BenchConfig.{name} must be a number of seconds > 0, got {v!r}")
        unknown = sorted(set(self.sections) - set(SECTIONS))
        if unknown:
            raise ValueError(f"unknown bench section(s) {unknown}; known: {list(SECTIONS)}")

    @classmethod
    def quick(cls, **overrides: Any) -> BenchConfig:
        """A configuration that runs in about a minute (fewer samples, short runs)."""
        values: dict[str, Any] = {
            "n_states": 40,
            "n_closed_loop": 30,
            "repeats": 3,
            "n_ipopt": 6,
            "n_python_control": 1,
            "loop_duration": 2.0,
            "loop_repeats": 3,
            "video_duration": 0.5,
            "sweep_runs": 40,
            "rover_sweep_runs": 12,
            "sweep_duration": 1.0,
            "sweep_repeats": 1,
            "dask": False,
        }
        values.update(overrides)
        return cls(**values)


# ------------------------------------------------------------------------------ problems
@dataclass(frozen=True)
class ThesisProblem:
    """The thesis's double-integrator OCP, with and without the input box."""

    constrained: OCP
    unconstrained: OCP
    knots: np.ndarray
    n_intervals: int


def thesis_problem(horizon: float = 5.0, n_intervals: int = 10) -> ThesisProblem:
    """``T = horizon`` s, ``Q = R = I``, ``P`` from the terminal ingredients (box ``|u| <= 1``)."""
    from rhc.terminal import terminal_ingredients

    model = double_integrator_2d()
    q, r = np.eye(4), np.eye(2)
    box = np.ones(2)
    ti = terminal_ingredients(model, q, r, u_lb=-box, u_ub=box)
    p = np.asarray(ti.P)
    return ThesisProblem(
        constrained=OCP(model, horizon, q, r, p, u_lb=-box, u_ub=box),
        unconstrained=OCP(model, horizon, q, r, p),
        knots=np.linspace(0.0, horizon, n_intervals + 1),
        n_intervals=n_intervals,
    )


def initial_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` states ``(n, 4)`` uniform in the box :data:`STATE_BOX` around :data:`THESIS_X0`."""
    half = np.asarray(STATE_BOX)
    return np.asarray(THESIS_X0) + rng.uniform(-1.0, 1.0, size=(n, 4)) * half


def closed_loop_states(
    solver: Any, x0: np.ndarray, n: int, h: float, rng: np.random.Generator, noise: float = 0.02
) -> list[np.ndarray]:
    """States of a perturbed closed loop: ``x_{k+1} = x*(h; x_k) + N(0, noise^2)``.

    Each state is near the previous plan's prediction, which is where warm starts pay off.
    """
    states = [np.asarray(x0, dtype=float)]
    for _ in range(n - 1):
        plan = solver.solve(states[-1])
        states.append(plan.x_at(h) + rng.normal(0.0, noise, size=plan.x.shape[1]))
    return states


# ------------------------------------------------------------------------------ solvers
def _plan_cost(ocp: OCP, x0: np.ndarray, plan: Plan) -> float:
    return exact_cost(ocp, x0, plan.t, plan.u, plan.u_interp)


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def _profile(fn: Callable[[], Any], top: int = 15) -> str:
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def _time_project(
    solver: Any, states: Sequence[np.ndarray], warm: bool, repeats: int
) -> tuple[Stats, list[Plan]]:
    """Per-state fastest-of-``repeats`` ``solve()`` times; warm: previous plan as warm start."""
    samples, plans = [], []
    prev: Plan | None = None
    for x0 in states:
        guess = prev if warm else None
        dt, plan = time_calls(lambda x0=x0, g=guess: solver.solve(x0, warm_start=g), repeats)
        samples.append(dt)
        plans.append(plan)
        prev = plan if plan.success else prev
    return summarize_samples(samples), plans


def bench_solvers(cfg: BenchConfig, res: Results, rng: np.random.Generator) -> None:
    """The thesis OCP: project QP backends / map vs IPOPT and python-control; same-optimum check."""
    from rhc.solvers import make_solver

    prob = thesis_problem()
    box_states = list(initial_states(rng, cfg.n_states))
    sec = "solvers"

    # The project's solvers, constrained, every backend.
    reference: dict[int, float] = {}
    for backend in QP_BACKENDS:
        solver = make_solver("bspline_flat", prob.constrained, {"qp_backend": backend})
        seq = closed_loop_states(solver, THESIS_X0, cfg.n_closed_loop, 0.1, rng)
        cold, plans = _time_project(solver, box_states, False, cfg.repeats)
        warm, _ = _time_project(solver, seq, True, cfg.repeats)
        seq_cold, _ = _time_project(solver, seq, False, cfg.repeats)
        costs = [_plan_cost(prob.constrained, x, p) for x, p in zip(box_states, plans, strict=True)]
        reported = [p.cost for p in plans]
        ok = sum(p.success for p in plans)
        if backend == "daqp":
            reference = dict(enumerate(costs))
            daqp_solver, daqp_plans = solver, plans
        spread = max(_rel(c, reference[i]) for i, c in enumerate(costs))
        res.add(
            sec,
            f"bspline_flat QP {backend} (box, cold)",
            cold,
            success=f"{ok}/{len(plans)}",
            max_rel_cost_vs_daqp=spread,
            max_rel_reported_vs_exact=max(_rel(r, c) for r, c in zip(reported, costs, strict=True)),
            parametrisation="same",
        )
        res.add(sec, f"bspline_flat QP {backend} (box, closed-loop warm)", warm)
        res.add(sec, f"bspline_flat QP {backend} (box, closed-loop cold)", seq_cold)
        qp = getattr(solver, "_qp", None)
        if qp is not None:
            kernel = [
                time_calls(lambda x=x, qp=qp: qp.solve(x, None), cfg.repeats)[0] for x in box_states
            ]
            res.add(sec, f"QP backend call only: {backend} (box, cold)", summarize_samples(kernel))

    # Unconstrained: precomputed linear map, and the same problem through the QP path.
    umap = make_solver("bspline_flat", prob.unconstrained)
    useq = closed_loop_states(umap, THESIS_X0, cfg.n_closed_loop, 0.1, rng)
    ustats, uplans = _time_project(umap, box_states, False, cfg.repeats)
    res.add(sec, "bspline_flat map (no box)", ustats, parametrisation="same")
    res.add(sec, "bspline_flat map (no box, closed loop)", _time_project(umap, useq, False, 1)[0])
    gain = getattr(umap, "_gain", None)
    if gain is not None:
        kern = [time_calls(lambda x=x: gain @ x, cfg.repeats)[0] for x in box_states]
        res.add(sec, "map kernel only: c = G x0 (no box)", summarize_samples(kern))
    uqp = make_solver("bspline_flat", prob.unconstrained, {"precompute_unconstrained": False})
    uq_stats, uq_plans = _time_project(uqp, box_states, False, cfg.repeats)
    res.add(
        sec,
        "bspline_flat QP daqp (no box)",
        uq_stats,
        max_rel_cost_vs_map=max(
            _rel(a.cost, b.cost) for a, b in zip(uq_plans, uplans, strict=True)
        ),
    )
    lq = make_solver("lq_exact", prob.unconstrained)
    lq_stats, _ = _time_project(lq, box_states[: cfg.n_ipopt], False, 1)
    res.add(sec, "lq_exact Riccati oracle (no box)", lq_stats, parametrisation="different (exact)")

    # IPOPT on the same problem.
    ipopt = IpoptKnotBaseline(prob.constrained, prob.knots)
    samples, rels = [], []
    for i, x0 in enumerate(box_states[: cfg.n_ipopt]):
        start = time.perf_counter()
        u, ok = ipopt.solve(x0)
        samples.append(time.perf_counter() - start)
        rels.append(_rel(exact_cost(prob.constrained, x0, prob.knots, u, "linear"), reference[i]))
    res.add(
        sec,
        "CasADi+IPOPT same B-spline problem (box, cold)",
        summarize_samples(samples),
        max_rel_cost_vs_qp=max(rels),
        parametrisation="same",
    )
    warm_samples, prev = [], None
    for x0 in closed_loop_states(daqp_solver, THESIS_X0, cfg.n_ipopt, 0.1, rng):
        start = time.perf_counter()
        prev, _ = ipopt.solve(x0, prev)
        warm_samples.append(time.perf_counter() - start)
    res.add(sec, "CasADi+IPOPT same B-spline problem (box, warm)", summarize_samples(warm_samples))

    # IPOPT direct transcription (the do-mpc style).
    for method in ("multiple_shooting", "collocation"):
        tr = make_solver("transcription", prob.constrained, {"n_intervals": 50, "method": method})
        samples, rels = [], []
        for i, x0 in enumerate(box_states[: cfg.n_ipopt]):
            plan = tr.solve(x0)
            samples.append(plan.solve_time)
            rels.append((_plan_cost(prob.constrained, x0, plan) - reference[i]) / reference[i])
        res.add(
            sec,
            f"CasADi+IPOPT transcription {method} N=50 (box)",
            summarize_samples(samples),
            median_rel_cost_vs_qp=float(np.median(rels)),
            parametrisation="different (piecewise-constant u, 50 intervals)",
        )

    # python-control.
    missing = missing_baselines().get("control")
    if missing is not None:
        for name in PYTHON_CONTROL_ROWS:
            res.add(sec, name, None, error=missing)
    else:
        _bench_python_control(cfg, res, prob, box_states, daqp_plans, reference)
    _bench_mpc_steps(cfg, res, prob, box_states, daqp_solver, daqp_plans, reference, rng)

    if cfg.profile:
        res.profiles["bspline_flat QP daqp (box)"] = _profile(
            lambda: [daqp_solver.solve(x) for x in box_states]
        )
        res.profiles["bspline_flat map (no box)"] = _profile(
            lambda: [umap.solve(x) for x in box_states * 5]
        )


def _bench_python_control(
    cfg: BenchConfig,
    res: Results,
    prob: ThesisProblem,
    box_states: np.ndarray,
    daqp_plans: Sequence[Plan],
    reference: Sequence[float],
) -> None:
    """The python-control baselines on the thesis problem (rows :data:`PYTHON_CONTROL_ROWS`)."""
    sec = "solvers"
    samples, rels, msgs = [], [], []
    for i, x0 in enumerate(box_states[: cfg.n_python_control]):
        u0 = daqp_plans[i].u[0]
        start = time.perf_counter()
        traj = python_control_flat(prob.constrained, prob.knots, x0, u0)
        samples.append(time.perf_counter() - start)
        u = np.asarray(traj.eval(prob.knots)[1]).T
        rels.append(_rel(exact_cost(prob.constrained, x0, prob.knots, u, "linear"), reference[i]))
        msgs.append(str(traj.message))
    res.add(
        sec,
        PYTHON_CONTROL_ROWS[0],
        summarize_samples(samples),
        max_rel_cost_vs_qp=max(rels),
        parametrisation="same (u(0) fixed to the QP's, exact quadrature)",
        message=msgs[0],
    )
    samples, rels = [], []
    for i, x0 in enumerate(box_states[: cfg.n_python_control]):
        start = time.perf_counter()
        r = python_control_ocp(prob.constrained, prob.knots, x0)
        samples.append(time.perf_counter() - start)
        u = np.asarray(r.inputs).T
        rels.append(
            (exact_cost(prob.constrained, x0, prob.knots, u, "linear") - reference[i])
            / reference[i]
        )
    res.add(
        sec,
        PYTHON_CONTROL_ROWS[1],
        summarize_samples(samples),
        median_rel_cost_vs_qp=float(np.median(rels)),
        parametrisation="same inputs (linear on knots), trapezoidal cost on the knots",
    )


def _bench_mpc_steps(
    cfg: BenchConfig,
    res: Results,
    prob: ThesisProblem,
    box_states: Sequence[np.ndarray],
    daqp_solver: Any,
    daqp_plans: Sequence[Plan],
    reference: dict[int, float],
    rng: np.random.Generator,
) -> None:
    """do-mpc's ``make_step`` and python-control's MPC I/O system on the thesis problem (rows
    :data:`MPC_STEP_ROWS`; a missing package: its rows say so)."""
    sec = "solvers"
    missing = missing_baselines()
    for module, rows in MPC_STEP_ROWS.items():
        if module in missing:
            for name in rows:
                res.add(sec, name, None, error=missing[module])
    n = min(cfg.n_ipopt, DOMPC_STATES)
    if "do_mpc" not in missing:
        from harness.controllers.dompc import DompcSettings, DompcSolver

        cold = DompcSolver(prob.constrained, DompcSettings(t_step=0.1, warm_start=False))
        samples, rels, ok = [], [], 0
        for i, x0 in enumerate(box_states[:n]):
            plan = cold.solve(x0)
            samples.append(plan.solve_time)
            ok += plan.success
            rels.append((_plan_cost(prob.constrained, x0, plan) - reference[i]) / reference[i])
        res.add(
            sec,
            MPC_STEP_ROWS["do_mpc"][0],
            summarize_samples(samples),
            success=f"{ok}/{len(samples)}",
            median_rel_cost_vs_qp=float(np.median(rels)),
            parametrisation="different (piecewise-constant u on 50 intervals, Radau degree 3, "
            "exact cost quadrature)",
        )
        warm = DompcSolver(prob.constrained, DompcSettings(t_step=0.1, warm_start=True))
        samples, prev = [], None
        for x0 in closed_loop_states(daqp_solver, THESIS_X0, n, 0.1, rng):
            plan = warm.solve(x0, prev)
            samples.append(plan.solve_time)
            prev = plan if plan.success else prev
        res.add(sec, MPC_STEP_ROWS["do_mpc"][1], summarize_samples(samples))
    if "control" not in missing:
        step = python_control_mpc(prob.constrained, MPC_STEP_DT)
        samples, du = [], []
        for i, x0 in enumerate(box_states[: cfg.n_python_control]):
            start = time.perf_counter()
            u0 = step(x0)
            samples.append(time.perf_counter() - start)
            du.append(float(np.max(np.abs(u0 - daqp_plans[i].u[0]))))
        res.add(
            sec,
            MPC_STEP_ROWS["control"][0],
            summarize_samples(samples),
            max_abs_u0_vs_qp=max(du),
            parametrisation="different (discrete time, u held 0.5 s, cost summed on the steps)",
        )


def python_control_mpc(ocp: OCP, dt: float) -> Callable[[np.ndarray], np.ndarray]:
    """One step of ``control.optimal.create_mpc_iosystem`` on ``ocp``'s model discretised with
    a zero-order hold of ``dt`` s: ``step(x) -> u`` ``(nu,)``, the controller's output for the
    measured state ``x`` ``(nx,)`` (one optimisation over ``T / dt`` held inputs, cost
    ``sum dt (x'Qx + u'Ru) + x(T)'Px``, the input box on every step)."""
    import warnings

    import control
    import control.optimal as opt

    from harness.bench.baselines import _linear_model

    a, b = _linear_model(ocp)
    sys_d = control.c2d(control.ss(a, b, np.eye(a.shape[0]), 0), dt)
    timepts = np.arange(round(ocp.horizon / dt) + 1) * dt
    mpc = opt.create_mpc_iosystem(
        sys_d,
        timepts,
        opt.quadratic_cost(sys_d, dt * np.asarray(ocp.Q), dt * np.asarray(ocp.R)),
        trajectory_constraints=[
            opt.input_range_constraint(sys_d, ocp.lower_bound(), ocp.upper_bound())
        ],
        terminal_cost=opt.quadratic_cost(sys_d, np.asarray(ocp.P), None),
    )
    guess = np.zeros(mpc.nstates)

    def step(x: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.asarray(mpc.output(0.0, guess, np.asarray(x, dtype=float))).reshape(-1)

    return step


# ------------------------------------------------------------------------------ correction
def bench_correction(cfg: BenchConfig, res: Results, rng: np.random.Generator) -> None:
    """On-line correction vs a full solve; per-period times of a ``corrected`` closed loop."""
    from harness.experiment import build_setup, run_mode
    from harness.scenario import load_scenario
    from rhc import extremal
    from rhc.solvers import make_solver

    sec = "correction"
    prob = thesis_problem()
    h = 0.5
    states = list(initial_states(rng, min(cfg.n_states, 50)))
    for label, ocp, variant in (
        ("no box, unconstrained", prob.unconstrained, "unconstrained"),
        ("box, active_set", prob.constrained, "active_set"),
    ):
        solver = make_solver("bspline_flat", ocp)
        ham = extremal.Hamiltonian(ocp)
        settings = extremal.SweepSettings(variant=variant)
        t_corr, t_sweep, t_solve, t_act = [], [], [], []
        for x0 in states:
            dt, plan = time_calls(lambda x0=x0, s=solver: s.solve(x0), cfg.repeats)
            t_solve.append(dt)
            ds, data = time_calls(
                lambda p=plan, hm=ham, st=settings: extremal.prepare(p, hm, st), 1
            )
            t_sweep.append(ds)
            dx0 = rng.normal(0.0, 0.1, size=4)
            dc, corr = time_calls(lambda d=data, e=dx0: extremal.correct(d, e, h), cfg.repeats)
            t_corr.append(dc)
            taus = np.arange(50) * (h / 50)
            t_act.append(
                time_calls(lambda c=corr, ts=taus: [c.u_at(s) for s in ts], 1)[0] / taus.size
            )
        solve_s = summarize_samples(t_solve)
        corr_s = summarize_samples(t_corr)
        res.add(sec, f"full solve ({label})", solve_s)
        res.add(
            sec,
            f"extremal.correct on-line part ({label})",
            corr_s,
            ratio_to_solve=corr_s.median / solve_s.median,
        )
        res.add(sec, f"Correction.u_at per physics step ({label})", summarize_samples(t_act))
        res.add(sec, f"extremal.prepare sweep, off-line ({label})", summarize_samples(t_sweep))

    # The per-period numbers a corrected closed loop logs (thesis ch. 4 scenario).
    scenario = load_scenario("thesis_ch4_delay_v1")
    setup = build_setup(scenario)
    logs = {mode: run_mode(setup, mode, scenario.seed) for mode in ("unmodified", "corrected")}
    cor = logs["corrected"]
    res.add(
        sec,
        "ch4 corrected loop: correction_time per period",
        summarize_samples(cor.info.get("correction_time", [])),
    )
    res.add(
        sec,
        "ch4 corrected loop: sweep_time per period",
        summarize_samples(cor.info.get("sweep_time", [])),
    )
    per_u = logs["unmodified"].wall_time / logs["unmodified"].n_periods
    per_c = cor.wall_time / cor.n_periods
    res.add(
        sec,
        "ch4 loop wall time per period: corrected minus unmodified",
        None,
        value_s=per_c - per_u,
        unmodified_s=per_u,
        corrected_s=per_c,
    )
    # The disturbance observer's share of an observer mode's on-line time per period (solve,
    # sweep, prediction, correction and estimation, as the loop logs them; target <= 10 %).
    # ideal+observer with lq_exact: the "solve" is the Riccati oracle's matrix product, so the
    # estimator's fixed cost is a large share there (docs/results_offset_free.md, with the
    # measurement behind before_median_s: the per-call estimator the fused path replaced).
    # Beside it, the same mode without the observer: what the whole offset-free path (the
    # estimator and the solve in target coordinates) adds to the period's on-line time.
    scenario = load_scenario("thesis_ch4_offset_free_v1")
    setup = build_setup(scenario)
    keys = ("sweep_time", "prediction_time", "correction_time", "estimation_time")

    def online(log: Any) -> np.ndarray:
        parts = [log.solve_time, *(log.info[k] for k in keys if k in log.info)]
        return np.nansum(parts, axis=0)

    # each mode and its plain twin run loop_repeats times, interleaved (40 periods a run):
    # the medians are over all their periods
    modes = ("corrected+observer", "ideal+observer")
    runs: dict[str, list[Any]] = {}
    for _ in range(cfg.loop_repeats):
        for mode in modes:
            for name in (mode, mode.removesuffix("+observer")):
                runs.setdefault(name, []).append(run_mode(setup, name, scenario.seed))
    for mode in modes:
        obs_runs, plain_runs = runs[mode], runs[mode.removesuffix("+observer")]
        plain = float(np.median(np.concatenate([online(log) for log in plain_runs])))
        busy = float(np.median(np.concatenate([online(log) for log in obs_runs])))
        est = summarize_samples(np.concatenate([log.info["estimation_time"] for log in obs_runs]))
        res.add(
            sec,
            f"ch4 {mode} loop: estimation_time per period",
            est,
            ratio_to_period_online=est.median / busy,
            before_median_s=ESTIMATOR_BEFORE_S[mode],
            online_s=busy,
            without_observer_online_s=plain,
            added_to_mode_ratio=(busy - plain) / plain,
        )


ESTIMATOR_BEFORE_S = {"corrected+observer": 30e-6, "ideal+observer": 80e-6}
"""The estimator rows' per-period ``estimation_time`` median before the fused on-line path (the
estimator of commit 46985a2 on this row's scenario, run interleaved with the fused one on the
development machine: 24 to 36 us and 67 to 117 us over the runs; then 28 to 35 % of
``ideal+observer``'s on-line time; ``docs/results_offset_free.md``, "Cost of the estimator
on-line"). A time, not a ratio: the rest of the loop has changed since."""


# ------------------------------------------------------------------------------ closed loop
def rover_scenario(kind: str, duration: float, mode: str = "corrected") -> Any:
    """The ch. 3 double-integrator OCP on plant ``kind`` for ``duration`` s (rovers: no extra
    disturbance, start at :data:`ROVER_X0` inside the arena)."""
    from harness.scenario import load_scenario, parse_scenario

    data = load_scenario("thesis_ch3_bounded_perturbation_v1").resolved()
    if kind != "ode":
        data["plant"] = {"kind": kind, "dt": 0.002}
        data["disturbance"] = []
        data["run"]["x0"] = list(ROVER_X0)
        data.pop("robustness", None)
    data["run"]["duration"] = duration
    data["run"]["seeds"] = [0]
    data["controller"]["modes"] = [mode]
    return parse_scenario(data, source=f"bench {kind} loop")


def _mujoco_step_rate(setup: Any, scenario: Any, n: int = 2000) -> float:
    """Bare ``mj_step`` calls per second on the rover plant's compiled model."""
    import mujoco

    from harness.experiment import build_plant_for

    plant = build_plant_for(scenario, setup.model)
    model, data = plant.model, plant.data
    start = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(model, data)
    return n / (time.perf_counter() - start)


def bench_closed_loop(cfg: BenchConfig, res: Results, with_video: bool) -> None:
    """Real-time factor per plant and mode, without and (MuJoCo) with the video of the replay.

    ``ideal`` costs one solve per period; ``corrected`` adds the prediction, the sweep and the
    on-line correction (all computed in the loop's thread, so they count here). Each loop runs
    ``loop_repeats`` times, the modes interleaved (the same logs each time); the rows give the
    median wall time and its spread (a MuJoCo loop lasts a tenth of a second, so a single run
    is at the mercy of the machine's other work).
    """
    from harness.experiment import build_setup, run_mode

    sec = "closed_loop"
    for kind in ("ode", "mujoco_rover", "pymunk_rover"):
        try:
            scenario = rover_scenario(kind, cfg.loop_duration)
            setup = build_setup(scenario)
            logs = {mode: run_mode(setup, mode, 0) for mode in LOOP_MODES}
            walls = {mode: [log.wall_time] for mode, log in logs.items()}
            for _ in range(cfg.loop_repeats - 1):
                for mode in LOOP_MODES:
                    walls[mode].append(run_mode(setup, mode, 0).wall_time)
        except Exception as exc:  # a missing engine is reported, the rest goes on
            res.add(sec, f"{kind} closed loop", None, error=f"{type(exc).__name__}: {exc}")
            continue
        for mode, log in logs.items():
            steps = len(log.t) - 1
            sim = float(log.t[-1] - log.t[0])
            wall = summarize_samples(walls[mode])
            res.add(
                sec,
                f"{kind} closed loop ({mode}, dt = {log.dt:g} s, h = {log.period:g} s)",
                wall,
                rtf=sim / wall.median,
                rtf_p10=sim / wall.p90,
                rtf_p90=sim / wall.p10,
                simulated_s=sim,
                us_per_physics_step=wall.median / max(steps, 1) * 1e6,
                solve_median_s=float(np.nanmedian(log.solve_time)),
                failure=None if log.failure is None else log.failure.cause,
            )
        if kind == "mujoco_rover":
            rate = _mujoco_step_rate(setup, scenario)
            res.add(
                sec,
                "mujoco bare mj_step (rover model)",
                None,
                steps_per_s=rate,
                rtf_bound=rate * logs["ideal"].dt,
                us_per_step=1e6 / rate,
            )
            if cfg.profile:
                res.profiles["mujoco_rover closed loop (ideal)"] = _profile(
                    lambda su=setup: run_mode(su, "ideal", 0)
                )
            if with_video:
                _video_after(cfg, res, scenario, kind)


def _video_after(cfg: BenchConfig, res: Results, scenario: Any, kind: str) -> None:
    """The closed loop followed by its video (replayed in the MuJoCo scene from the logged
    ``qpos``), and the render / whole-call frame rates of that video with 1 and 2 render
    processes (the closed-loop row uses the 1-process video). The pymunk rover is drawn in 2-D
    without OpenGL, so only the MuJoCo rover is filmed here."""
    from harness.experiment import build_setup, run_mode
    from harness.video.compose import VideoSettings, render_single_video
    from harness.video.scenes import rover_scene_builder

    vlog = run_mode(
        build_setup(scenario.with_overrides(duration=cfg.video_duration)), "corrected", 0
    )
    label = f"{kind} closed loop + video (corrected, 640x480, 30 fps)"
    outs = {}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            for procs in (1, 2):
                outs[procs] = render_single_video(
                    vlog,
                    rover_scene_builder(),
                    Path(tmp) / "bench.mp4",
                    "corrected",
                    VideoSettings(render_procs=procs),
                )
        except Exception as exc:  # no GL backend: reported, the rest goes on
            res.add("closed_loop", label, None, error=f"{type(exc).__name__}: {exc}")
            return
    out = outs[1]
    sim = float(vlog.t[-1] - vlog.t[0])
    res.add(
        "closed_loop",
        label,
        None,
        rtf=sim / (vlog.wall_time + out.total_s),
        simulated_s=sim,
        loop_s=vlog.wall_time,
        video_s=out.total_s,
    )
    for procs, o in outs.items():
        for what, seconds in (
            ("render (pose, mj_forward, draw)", o.render_s),
            ("render + encode", o.total_s),
        ):
            res.add(
                "video",
                f"{what} 640x480, {kind} replay, {procs} render process{'es' if procs > 1 else ''}",
                None,
                fps=o.n_frames / seconds,
                frames=o.n_frames,
                render_procs=o.render_procs,
            )


def bench_encode(cfg: BenchConfig, res: Results, n_frames: int = 60) -> None:
    """H.264 encode-only frames per second at 640x480 (synthetic moving frames)."""
    from harness.video.compose import VideoWriter

    w, h = 640, 480
    yy, xx = np.mgrid[0:h, 0:w]
    frames = [
        ((np.stack([xx + 7 * i, yy + 3 * i, xx + yy], axis=-1) % 256).astype(np.uint8))
        for i in range(n_frames)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        with VideoWriter(Path(tmp) / "enc.mp4", w, h, 30, threaded=False) as writer:
            for f in frames:
                writer.write(f)
        dt = time.perf_counter() - start
    res.add(
        "video",
        "encode only (libx264, veryfast, crf 23) 640x480",
        None,
        fps=n_frames / dt,
        frames=n_frames,
    )
    _ = cfg


# ------------------------------------------------------------------------------ sweep
SWEEP_EXECUTORS = (
    "in process (workers = 0)",
    "local, 1 worker",
    "local, 2 workers",
    "local, 2 workers (spawned)",
    "local pool, 2 workers (started)",
    "dask LocalCluster, 2 workers (started)",
)
"""The executors of each sweep problem, measured in this order, each on every problem in turn
(rows ``"<problem>: <executor>"``).

``local`` starts its workers inside the timed sweep as ``rhc-harness sweep --workers N`` does
(forked where that is safe, :data:`harness.sweeps.run.START_METHODS`; the row's
``start_method`` says how they were started in each round), ``(spawned)`` is the same with
``start_method="spawn"`` (the baseline: every worker an interpreter with its imports); a
started :class:`harness.sweeps.run.LocalPool` and a Dask cluster are long-lived, so
their start-up (processes and imports) is timed apart as ``startup_s`` (the median over the
rounds). Each is started for its own rows of a round and closed after them, so its workers
build their setups inside the timed sweeps as the other executors do, and each row starts
once the processes of the one before have exited (an idle cluster's heartbeats, or a
finished sweep's workers winding down, would take the cores from the row being timed). The
Dask rows run in a child process (:func:`_dask_round`), whose client's threads would
otherwise stay in this one."""
SWEEP_WORKERS = (0, 1, 2, 2, 2, 2)
"""Worker processes of each of :data:`SWEEP_EXECUTORS`."""
SWEEP_START_METHODS = ("auto", "auto", "auto", "spawn", "auto", "auto")
"""``start_method`` of each of :data:`SWEEP_EXECUTORS` (the in-process and Dask rows ignore it)."""
SWEEP_PROBLEMS = ("ode", "rover")
"""``ode``: the ch. 3 scenario; ``rover``: the bench's MuJoCo rover problem (mode ``ideal``)."""


def _sweep_spec(cfg: BenchConfig, problem: str = "ode") -> Any:
    """The sweep of ``problem`` (:data:`SWEEP_PROBLEMS`): ``sweep_runs`` / ``rover_sweep_runs``
    seeds of ``sweep_duration`` s runs in mode ``ideal``."""
    from harness.scenario import load_scenario
    from harness.sweeps.spec import parse_sweep

    if problem == "ode":
        data = load_scenario("thesis_ch3_bounded_perturbation_v1").resolved()
        data["run"]["duration"] = cfg.sweep_duration
        runs = cfg.sweep_runs
    else:
        data = rover_scenario("mujoco_rover", cfg.sweep_duration, "ideal").resolved()
        runs = cfg.rover_sweep_runs
    data["controller"]["modes"] = ["ideal"]
    data["sweep"] = {"name": f"bench_sweep_{problem}", "seeds": runs, "modes": ["ideal"]}
    return parse_sweep(data, source=f"bench {problem} sweep")


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used (``/proc/<pid>/stat``; nan
    where there is none)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _timed_sweep(
    spec: Any, pids: Sequence[int] = (), **kwargs: Any
) -> tuple[Any, float, float, float]:
    """One sweep into a temporary folder, every setup built inside it (caches cleared).

    Returns the result and the CPU seconds during the sweep of this process, of the busiest
    and of all of the worker processes ``pids`` (nan when no pids are given)."""
    from harness.sweeps.run import clear_setup_cache, run_sweep

    clear_setup_cache()
    before = [process_cpu_s(pid) for pid in pids]
    cpu = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        out = run_sweep(spec, Path(tmp) / "sweep", **kwargs)
    cpu = time.process_time() - cpu
    after = [process_cpu_s(pid) for pid in pids]
    used = [b - a for a, b in zip(before, after, strict=True)]
    return out, cpu, max(used, default=math.nan), sum(used) if used else math.nan


def _start_local_pool() -> tuple[Any, float]:
    """A started :class:`~harness.sweeps.run.LocalPool` of 2 and its start-up in s."""
    from harness.sweeps.run import LocalPool

    start = time.perf_counter()
    return LocalPool(2), time.perf_counter() - start


DASK_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
"""The bench cluster's worker settings, as ``docs/performance.md`` recommends for sweeps: the
statistical profiler samples the running task's stack every 10 ms, which cost the workers
5-10 % of a sweep's time here (its figures are for the dashboard only)."""


def _start_dask() -> tuple[Any, Any, float]:
    """A started 2-worker Dask client and cluster (:data:`DASK_WORKER_CONFIG`) and its
    start-up in s (raises when the cluster does not start)."""
    import dask
    from distributed import Client, LocalCluster

    start = time.perf_counter()
    with dask.config.set(DASK_WORKER_CONFIG):  # the nannies hand it to their workers
        cluster = LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
        )
    client = Client(cluster)
    from harness.sweeps.run import import_plants

    client.run(import_plants)  # what a started LocalPool has (it imports harness.sweeps.run)
    return client, cluster, time.perf_counter() - start


def _dask_round(specs: dict[str, Any]) -> tuple[float, dict[str, tuple[Any, tuple[float, ...]]]]:
    """The Dask rows of one round, in this process: a cluster started (:func:`_start_dask`),
    every problem's sweep timed on it (:func:`_timed_sweep`), the cluster closed.

    Returns the start-up (s) and ``problem -> (sweep result, CPU seconds)``. The bench runs it
    in a child process (:func:`_in_child`): a cluster's client leaves threads behind for the
    life of its process (Dask's offload thread), and with another thread alive the local
    rows' workers could not be forked as ``rhc-harness sweep`` forks them.
    """
    logging.disable(logging.INFO)  # the cluster's closing lines would drown the report
    client, cluster, startup = _start_dask()
    try:
        outs = {}
        for problem, spec in specs.items():
            pids = sorted(int(pid) for pid in client.run(os.getpid).values())
            _wait_for_exiting_children(pids)
            out, *cpu = _timed_sweep(spec, pids, scheduler=client)
            outs[problem] = (out, tuple(cpu))
        return startup, outs
    finally:
        client.close()
        cluster.close()


def _in_child(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a child process (forked where that is safe, else spawned), its result
    returned or its exception raised here."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from harness.sweeps.run import resolve_start_method

    ctx = mp.get_context(resolve_start_method("auto"))
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as child:
        return child.submit(fn, *args).result()


def _wait_for_exiting_children(keep: Sequence[int], timeout_s: float = 10.0) -> None:
    """Wait (at most ``timeout_s``) until the child processes other than ``keep`` (a started
    pool's workers) have exited: a sweep's own workers and a closed cluster's processes wind
    down after it returns, and would take CPU from the next row's timing."""
    import multiprocessing as mp

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(child.pid in keep for child in mp.active_children()):
            return
        time.sleep(0.02)


def bench_sweep(cfg: BenchConfig, res: Results) -> None:
    """Runs per second of a ``sweep_runs``-run ODE sweep and a ``rover_sweep_runs``-run MuJoCo
    rover sweep on every executor of :data:`SWEEP_EXECUTORS`, ``sweep_repeats`` interleaved
    rounds (rows: medians and spread of the rounds).

    Per row: ``speedup`` against in process, ``pool_overhead_ms_per_run`` (the workers' time,
    wall x workers, minus the in-process wall, per run: start-up, transfers, idle tails) and
    ``differing_runs`` (runs whose status or simulation metrics differ from the in-process
    records; 0 when the results are identical).
    """
    from harness.sweeps.records import differing_runs
    from harness.sweeps.run import resolve_start_method

    specs = {problem: _sweep_spec(cfg, problem) for problem in SWEEP_PROBLEMS}
    walls: dict[tuple[str, str], list[float]] = {}
    cpus: dict[tuple[str, str], list[tuple[float, ...]]] = {}
    first: dict[tuple[str, str], Any] = {}
    errors: dict[str, str] = {}  # executor label -> why it has no row
    startups: dict[str, list[float]] = {}
    methods: dict[tuple[str, str], list[str]] = {}  # how the local workers were started
    local_pool, dask_label = SWEEP_EXECUTORS[4], SWEEP_EXECUTORS[5]
    labels = [label for label in SWEEP_EXECUTORS if cfg.dask or label != dask_label]
    if cfg.dask and (missing := missing_baselines().get("distributed")) is not None:
        errors[dask_label] = missing

    def record(problem: str, label: str, out: Any, cpu: Sequence[float]) -> None:
        walls.setdefault((problem, label), []).append(out.wall_time)
        cpus.setdefault((problem, label), []).append(tuple(cpu))
        first.setdefault((problem, label), out)

    for _ in range(cfg.sweep_repeats):
        for label in labels:
            if label in errors:
                continue
            _wait_for_exiting_children(())
            if label == dask_label:
                try:  # in a child process, which the cluster's threads stay in
                    startup, outs = _in_child(_dask_round, specs)
                except Exception as exc:  # an executor that does not start is a result
                    errors[label] = f"{type(exc).__name__}: {exc}"
                    continue
                startups.setdefault(label, []).append(startup)
                for problem, (out, cpu) in outs.items():
                    record(problem, label, out, cpu)
                continue
            index = SWEEP_EXECUTORS.index(label)
            pool = None
            if label == local_pool:  # started for its own rows of the round
                try:
                    pool, startup = _start_local_pool()
                except Exception as exc:
                    errors[label] = f"{type(exc).__name__}: {exc}"
                    continue
                startups.setdefault(label, []).append(startup)
            try:
                for problem, spec in specs.items():
                    if pool is not None:
                        kwargs: dict[str, Any] = {"scheduler": pool}
                        pids = pool.pids
                        method = pool.start_method
                    else:
                        kwargs = {
                            "workers": SWEEP_WORKERS[index],
                            "start_method": SWEEP_START_METHODS[index],
                        }
                        pids = []
                        method = resolve_start_method(SWEEP_START_METHODS[index])
                    _wait_for_exiting_children(pids)
                    if SWEEP_WORKERS[index]:
                        methods.setdefault((problem, label), []).append(method)
                    out, *cpu = _timed_sweep(spec, pids, **kwargs)
                    record(problem, label, out, cpu)
            finally:
                if pool is not None:
                    pool.close()
    for problem, spec in specs.items():
        n_runs = len(spec.tasks())
        base_key = (problem, SWEEP_EXECUTORS[0])
        base = float(np.median(walls[base_key]))
        for i, label in enumerate(SWEEP_EXECUTORS):
            name = f"{problem}: {label}"
            if (problem, label) not in walls:
                if label in errors:
                    res.add("sweep", name, None, error=errors[label])
                continue
            stats = summarize_samples(walls[(problem, label)])
            n_workers = SWEEP_WORKERS[i]
            out = first[(problem, label)]
            extra: dict[str, Any] = {
                "runs_per_s": n_runs / stats.median,
                "runs": n_runs,
                "failed": out.failed,
                "simulated_s_per_run": cfg.sweep_duration,
                "differing_runs": len(differing_runs(first[base_key].records, out.records)),
            }
            if n_workers:
                extra["speedup"] = base / stats.median
                extra["pool_overhead_ms_per_run"] = (stats.median * n_workers - base) / n_runs * 1e3
            cpu, worker_cpu, workers_cpu = np.median(np.array(cpus[(problem, label)]), axis=0)
            base_cpu = float(np.median([c[0] for c in cpus[base_key]]))
            extra["cpu_s_this_process"] = float(cpu)
            if math.isfinite(worker_cpu):
                # Load-independent figures: the busiest worker's CPU bounds the wall time on
                # idle cores, and the CPU beyond the in-process run's is the pool's cost.
                extra["cpu_s_busiest_worker"] = float(worker_cpu)
                extra["idle_core_speedup_bound"] = base_cpu / max(float(worker_cpu), float(cpu))
                extra["cpu_overhead_ms_per_run"] = (
                    (float(workers_cpu) + float(cpu) - base_cpu) / n_runs * 1e3
                )
            if label in startups:
                extra["startup_s"] = float(np.median(startups[label]))
            if (problem, label) in methods:
                extra["start_method"] = ", ".join(sorted(set(methods[(problem, label)])))
            res.add("sweep", name, stats, **extra)


# ------------------------------------------------------------------------------ running
def run_bench(cfg: BenchConfig, progress: Callable[[str], None] | None = None) -> Results:
    """Run the configured sections and evaluate the targets."""
    res = Results(machine=machine_info(), config=asdict(cfg))
    rng = np.random.default_rng(cfg.seed)
    say = progress or (lambda _msg: None)
    if "solvers" in cfg.sections:
        say("solvers: thesis OCP, project QP vs IPOPT vs python-control")
        bench_solvers(cfg, res, rng)
    if "correction" in cfg.sections:
        say("correction: on-line part vs full solve")
        bench_correction(cfg, res, rng)
    if "closed_loop" in cfg.sections:
        say("closed loop: ODE, MuJoCo, pymunk real-time factors")
        bench_closed_loop(cfg, res, with_video="video" in cfg.sections)
    if "video" in cfg.sections:
        say("video: encode frames per second")
        bench_encode(cfg, res)
    if "sweep" in cfg.sections:
        say("sweep: runs per second vs workers")
        bench_sweep(cfg, res)
    if "nonlinear" in cfg.sections:
        from harness.bench.nonlinear import bench_nonlinear

        say("nonlinear: unicycle NMPC, RTI, advanced step on the MuJoCo rover")
        bench_nonlinear(cfg, res)
    if "formation" in cfg.sections:
        from harness.bench.formation import bench_formation

        say("formation: N-rover distributed RHC closed loop, N = 1 .. 32")
        bench_formation(cfg, res)
    evaluate_targets(res)
    return res
