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
* ``sweep`` -- runs per second with 1 and 2 local workers and on a local Dask cluster.

Each figure is a median with p10/p90 over the samples; targets are ratios or medians measured in
the same run and print ``PASS`` / ``MISS``. Timings are wall-clock (``time.perf_counter``) and
depend on the machine and its load; the numbers of a run are comparable with each other, not
with another machine's. ``--json PATH`` saves everything; ``docs/performance.md`` keeps a table.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import logging
import math
import os
import platform
import pstats
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg as sla

from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.plan import Plan

SECTIONS = ("solvers", "correction", "closed_loop", "video", "sweep")
"""Benchmark sections, in the order they run."""

THESIS_X0 = (5.0, -1.0, -6.0, 0.0)
"""Initial state of the thesis's double-integrator examples (ch. 2, 3)."""
STATE_BOX = (2.0, 1.0, 2.0, 1.0)
"""Half widths of the box around :data:`THESIS_X0` the initial states are drawn from."""
QP_BACKENDS = ("daqp", "osqp", "qpoases")
"""QP backends of the ``bspline_flat`` solver that are benchmarked."""
LIBRARIES = ("numpy", "scipy", "casadi", "mujoco", "daqp", "osqp", "control", "pymunk", "av")
"""Libraries whose versions are recorded with the results."""
SAME_OPTIMUM_RTOL = 1e-6
"""Relative cost difference under which two same-parametrisation optima count as equal."""
U0_MARGIN = 1e-9
"""How far inside the box python-control's fixed initial input is put (input units)."""
ROVER_X0 = (1.0, 0.0, -0.8, 0.0)
"""Initial off-axis point state of the rover runs (m, m/s): inside the 4 m arena."""
LOOP_MODES = ("ideal", "corrected")
"""Controller modes whose closed-loop real-time factor is measured."""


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
        video_duration: Simulated length in s rendered into the video benchmark.
        sweep_runs: Runs per sweep throughput measurement.
        sweep_duration: Simulated length in s of each sweep run.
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
    video_duration: float = 2.0
    sweep_runs: int = 8
    sweep_duration: float = 2.0
    dask: bool = True
    seed: int = 0
    sections: tuple[str, ...] = SECTIONS
    profile: bool = False

    def __post_init__(self) -> None:
        for name in ("n_states", "n_closed_loop", "repeats", "n_ipopt", "n_python_control"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BenchConfig.{name} must be an int >= 1, got {v!r}")
        if isinstance(self.sweep_runs, bool) or not isinstance(self.sweep_runs, int):
            raise ValueError(f"BenchConfig.sweep_runs must be an int >= 2, got {self.sweep_runs!r}")
        if self.sweep_runs < 2:
            raise ValueError(f"BenchConfig.sweep_runs must be an int >= 2, got {self.sweep_runs!r}")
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
            "video_duration": 0.5,
            "sweep_runs": 4,
            "sweep_duration": 1.0,
            "dask": False,
        }
        values.update(overrides)
        return cls(**values)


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


# ------------------------------------------------------------------------------ exact cost
def _interval_maps(
    a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, h: float, ramp: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition and cost of one interval of ``x' = Ax + Bu`` with ``u`` linear in time.

    The augmented state ``z = [x, u, u']`` (``ramp``) or ``z = [x, u]`` (held input) obeys
    ``z' = F z``; over ``[0, h]``: ``x(h) = (e^{Fh})[:nx] z(0)`` and
    ``int_0^h (x'Qx + u'Ru) dt = z(0)' W z(0)`` with ``W = int_0^h e^{F's} C e^{Fs} ds`` by Van
    Loan's block exponential. Returns ``(phi (nx, nz), W (nz, nz))``.
    """
    nx, nu = b.shape
    nz = nx + (2 if ramp else 1) * nu
    f = np.zeros((nz, nz))
    f[:nx, :nx] = a
    f[:nx, nx : nx + nu] = b
    if ramp:
        f[nx : nx + nu, nx + nu :] = np.eye(nu)
    c = np.zeros((nz, nz))
    c[:nx, :nx] = q
    c[nx : nx + nu, nx : nx + nu] = r
    big = np.block([[-f.T, c], [np.zeros((nz, nz)), f]])
    e = sla.expm(big * h)
    e_f = e[nz:, nz:]
    w = e_f.T @ e[:nz, nz:]
    return e_f[:nx], 0.5 * (w + w.T)


def _linear_model(ocp: OCP) -> tuple[np.ndarray, np.ndarray]:
    if not ocp.model.is_linear:
        raise ValueError(f"exact cost needs a linear model, got {ocp.model.name!r}")
    return ocp.model.linearize_origin()


def exact_cost(ocp: OCP, x0: np.ndarray, t: np.ndarray, u: np.ndarray, interp: str) -> float:
    """Cost ``int (x'Qx + u'Ru) dt + x(T)'Px`` of the input ``u`` applied from ``x0``, exactly.

    The state is propagated exactly (matrix exponential) under the input -- the trajectory a
    solver reports is not used, so this is an independent evaluation of any solver's answer.

    Args:
        ocp: Problem with a linear model; the cost runs over ``[t[0], t[-1]]``.
        x0: Initial state ``(nx,)``.
        t: Input grid ``(K,)`` in s, strictly increasing.
        u: Inputs ``(K, nu)`` on ``t``.
        interp: ``"linear"`` (piecewise linear between grid points) or ``"zoh"`` (``u[i]`` held
            on ``[t[i], t[i+1])``).
    """
    if interp not in ("linear", "zoh"):
        raise ValueError(f"interp must be 'linear' or 'zoh', got {interp!r}")
    a, b = _linear_model(ocp)
    q, r, p = np.asarray(ocp.Q), np.asarray(ocp.R), np.asarray(ocp.P)
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    if u.shape != (t.size, b.shape[1]):
        raise ValueError(f"u must have shape ({t.size}, {b.shape[1]}), got {u.shape}")
    ramp = interp == "linear"
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    x = np.asarray(x0, dtype=float).reshape(-1)
    cost = 0.0
    for i in range(t.size - 1):
        h = float(t[i + 1] - t[i])
        key = round(h, 12)
        if key not in cache:
            cache[key] = _interval_maps(a, b, q, r, h, ramp)
        phi, w = cache[key]
        parts = [x, u[i]] + ([(u[i + 1] - u[i]) / h] if ramp else [])
        z = np.concatenate(parts)
        cost += float(z @ w @ z)
        x = phi @ z
    return cost + float(x @ p @ x)


def knot_cost_matrix(ocp: OCP, knots: np.ndarray) -> np.ndarray:
    """``M`` with ``J = v' M v``, ``v = [x0, u(knots[0]), ..., u(knots[-1])]``, ``u`` linear.

    The inputs of a C2 cubic flat-output spline of the double integrator are exactly the
    piecewise-linear functions on its knots, and with ``x(0) = x0`` fixed every such input is
    one spline: this is the flat B-spline problem written in the knot values of ``u``.
    Shape ``(nx + K nu, nx + K nu)``.
    """
    a, b = _linear_model(ocp)
    nx, nu = b.shape
    k = len(knots)
    nv = nx + k * nu
    xmap = np.zeros((nx, nv))
    xmap[:, :nx] = np.eye(nx)

    def sel(i: int) -> np.ndarray:
        s = np.zeros((nu, nv))
        s[:, nx + i * nu : nx + (i + 1) * nu] = np.eye(nu)
        return s

    m = np.zeros((nv, nv))
    for i in range(k - 1):
        h = float(knots[i + 1] - knots[i])
        phi, w = _interval_maps(a, b, np.asarray(ocp.Q), np.asarray(ocp.R), h, True)
        z = np.vstack([xmap, sel(i), (sel(i + 1) - sel(i)) / h])
        m += z.T @ w @ z
        xmap = phi @ z
    m += xmap.T @ np.asarray(ocp.P) @ xmap
    return 0.5 * (m + m.T)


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


# ------------------------------------------------------------------------------ baselines
class IpoptKnotBaseline:
    """CasADi + IPOPT on the flat B-spline problem written in the knot values of ``u``.

    Decision ``U = [u(knots)]`` (``K nu``), parameter ``x0``; objective ``v'Mv`` from
    :func:`knot_cost_matrix` (the exact cost), the box as variable bounds. Same feasible set and
    objective as the project's QP, so the same optimum. Built once; a solve sets ``x0``.
    """

    def __init__(self, ocp: OCP, knots: np.ndarray, tol: float = 1e-10) -> None:
        from rhc.solvers.ipopt_common import ipopt_options

        nx, nu = ocp.model.nx, ocp.model.nu
        self.knots = np.asarray(knots, dtype=float)
        self.nu = nu
        n_u = self.knots.size * nu
        m = knot_cost_matrix(ocp, self.knots)
        uvar = ca.SX.sym("U", n_u)
        x0 = ca.SX.sym("x0", nx)
        v = ca.vertcat(x0, uvar)
        nlp = {"x": uvar, "p": x0, "f": ca.bilin(ca.DM(m), v, v)}
        self._solver = ca.nlpsol("bench_knot_ipopt", "ipopt", nlp, ipopt_options(200, tol))
        self._lbx = np.tile(ocp.lower_bound(), self.knots.size)
        self._ubx = np.tile(ocp.upper_bound(), self.knots.size)

    def solve(self, x0: np.ndarray, warm: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """Knot inputs ``(K, nu)`` and IPOPT's success flag."""
        args: dict[str, Any] = {"p": x0, "lbx": self._lbx, "ubx": self._ubx}
        if warm is not None:
            args["x0"] = warm.reshape(-1)
        sol = self._solver(**args)
        ok = bool(self._solver.stats().get("success", False))
        return np.asarray(sol["x"], dtype=float).reshape(-1, self.nu), ok


def _flat_double_integrator() -> Any:
    import control.flatsys as fs

    def forward(x: np.ndarray, u: np.ndarray, params: Any = None) -> list[np.ndarray]:
        return [np.array([x[0], x[1], u[0]]), np.array([x[2], x[3], u[1]])]

    def reverse(z: Sequence[np.ndarray], params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.array([z[0][0], z[0][1], z[1][0], z[1][1]]),
            np.array([z[0][2], z[1][2]]),
        )

    return fs.FlatSystem(forward, reverse, inputs=2, states=4, name="double_integrator_flat")


class _WeightedStageCost:
    """Stage cost reweighted so python-control's left Riemann sum is a Gauss-Legendre rule.

    ``solve_flat_optimal`` sums ``cost(x(t_i), u(t_i)) (t_{i+1} - t_i)`` over its ``timepts``
    in order; calling it with ``weight_i / (t_{i+1} - t_i)`` applied makes the sum exact for the
    piecewise-polynomial integrand (4 Gauss points per piece; weight 0 at the knots, which are
    in ``timepts`` for the input box).
    """

    def __init__(self, q: np.ndarray, r: np.ndarray, scale: np.ndarray) -> None:
        self.q, self.r, self.scale = q, r, scale
        self.i = 0

    def __call__(self, x: np.ndarray, u: np.ndarray) -> float:
        value = float(x @ self.q @ x + u @ self.r @ u) * self.scale[self.i]
        self.i = (self.i + 1) % self.scale.size
        return value


def python_control_flat(ocp: OCP, knots: np.ndarray, x0: np.ndarray, u0: np.ndarray) -> Any:
    """``control.flatsys.solve_flat_optimal`` on the project's B-spline basis, exact quadrature.

    python-control fixes the initial input; ``u0`` is the project optimum's ``u*(0)`` so the
    feasible set contains that optimum. Returns the ``SystemTrajectory``.
    """
    import control.flatsys as fs
    import scipy.optimize as so

    xi, wi = np.polynomial.legendre.leggauss(4)
    lo, hi = knots[:-1, None], knots[1:, None]
    nodes = (0.5 * (hi - lo) * xi + 0.5 * (lo + hi)).reshape(-1)
    weights = (0.5 * (hi - lo) * wi).reshape(-1)
    timepts = np.union1d(knots, nodes)
    w = np.zeros(timepts.size)
    w[np.searchsorted(timepts, nodes)] = weights
    cost = _WeightedStageCost(np.asarray(ocp.Q), np.asarray(ocp.R), w[:-1] / np.diff(timepts))
    basis = fs.BSplineFamily(knots, 3, smoothness=2, vars=2)
    sel = np.hstack([np.zeros((2, 4)), np.eye(2)])
    cons = [(so.LinearConstraint, sel, ocp.lower_bound(), ocp.upper_bound())]
    p = np.asarray(ocp.P)
    # An input exactly at a bound at t = 0 (fixed by u0, so the box row there has a zero
    # gradient) makes SLSQP report "incompatible constraints"; keep u0 a hair inside the box.
    lb, ub = ocp.lower_bound(), ocp.upper_bound()
    u0 = np.clip(np.asarray(u0, dtype=float), lb + U0_MARGIN, ub - U0_MARGIN)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fs.solve_flat_optimal(
            _flat_double_integrator(),
            timepts,
            x0,
            u0,
            cost,
            basis=basis,
            terminal_cost=lambda x, u: float(x @ p @ x),
            trajectory_constraints=cons,
            minimize_method="SLSQP",
            minimize_options={"ftol": 1e-12, "maxiter": 500},
        )


def python_control_ocp(ocp: OCP, knots: np.ndarray, x0: np.ndarray) -> Any:
    """``control.optimal.solve_optimal_trajectory`` (shooting; inputs on ``knots``, linear)."""
    import control
    import control.optimal as opt

    a, b = _linear_model(ocp)
    sys_ = control.ss(a, b, np.eye(a.shape[0]), 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return opt.solve_optimal_trajectory(
            sys_,
            knots,
            x0,
            opt.quadratic_cost(sys_, np.asarray(ocp.Q), np.asarray(ocp.R)),
            trajectory_constraints=[
                opt.input_range_constraint(sys_, ocp.lower_bound(), ocp.upper_bound())
            ],
            terminal_cost=opt.quadratic_cost(sys_, np.asarray(ocp.P), None),
            print_summary=False,
        )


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
    n = prob.n_intervals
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
        "python-control flatsys.solve_flat_optimal, same B-spline basis (box)",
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
        "python-control optimal.solve_optimal_trajectory (box)",
        summarize_samples(samples),
        median_rel_cost_vs_qp=float(np.median(rels)),
        parametrisation="same inputs (linear on knots), trapezoidal cost on the knots",
    )

    if cfg.profile:
        res.profiles["bspline_flat QP daqp (box)"] = _profile(
            lambda: [daqp_solver.solve(x) for x in box_states]
        )
        res.profiles["bspline_flat map (no box)"] = _profile(
            lambda: [umap.solve(x) for x in box_states * 5]
        )
    _ = n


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
    on-line correction (all computed in the loop's thread, so they count here).
    """
    from harness.experiment import build_setup, run_mode

    sec = "closed_loop"
    for kind in ("ode", "mujoco_rover", "pymunk_rover"):
        try:
            scenario = rover_scenario(kind, cfg.loop_duration)
            setup = build_setup(scenario)
            logs = {mode: run_mode(setup, mode, 0) for mode in LOOP_MODES}
        except Exception as exc:  # a missing engine is reported, the rest goes on
            res.add(sec, f"{kind} closed loop", None, error=f"{type(exc).__name__}: {exc}")
            continue
        for mode, log in logs.items():
            steps = len(log.t) - 1
            sim = float(log.t[-1] - log.t[0])
            res.add(
                sec,
                f"{kind} closed loop ({mode}, dt = {log.dt:g} s, h = {log.period:g} s)",
                None,
                rtf=sim / log.wall_time,
                wall_s=log.wall_time,
                simulated_s=sim,
                us_per_physics_step=log.wall_time / max(steps, 1) * 1e6,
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
    ``qpos``), and the render / whole-call frame rates of that video. The pymunk rover logs a
    planar pose, not a MuJoCo ``qpos``, so only the MuJoCo rover is filmed here."""
    from harness.experiment import build_setup, run_mode
    from harness.video import VideoSettings, render_single_video, rover_scene_builder

    vlog = run_mode(
        build_setup(scenario.with_overrides(duration=cfg.video_duration)), "corrected", 0
    )
    label = f"{kind} closed loop + video (corrected, 640x480, 30 fps)"
    with tempfile.TemporaryDirectory() as tmp:
        try:
            out = render_single_video(
                vlog, rover_scene_builder(), Path(tmp) / "bench.mp4", "corrected", VideoSettings()
            )
        except Exception as exc:  # no GL backend: reported, the rest goes on
            res.add("closed_loop", label, None, error=f"{type(exc).__name__}: {exc}")
            return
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
    for what, seconds in (
        ("render (pose, mj_forward, draw)", out.render_s),
        ("render + encode", out.total_s),
    ):
        res.add(
            "video",
            f"{what} 640x480, {kind} replay",
            None,
            fps=out.n_frames / seconds,
            frames=out.n_frames,
        )


def bench_encode(cfg: BenchConfig, res: Results, n_frames: int = 60) -> None:
    """H.264 encode-only frames per second at 640x480 (synthetic moving frames)."""
    from harness.video import VideoWriter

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
def _sweep_spec(cfg: BenchConfig) -> Any:
    from harness.scenario import load_scenario
    from harness.sweep import parse_sweep

    data = load_scenario("thesis_ch3_bounded_perturbation_v1").resolved()
    data["run"]["duration"] = cfg.sweep_duration
    data["sweep"] = {"name": "bench_sweep", "seeds": cfg.sweep_runs, "modes": ["ideal"]}
    return parse_sweep(data, source="bench sweep")


def _record_sweep(res: Results, cfg: BenchConfig, label: str, spec: Any, **kwargs: Any) -> None:
    from harness.sweep import run_sweep

    with tempfile.TemporaryDirectory() as tmp:
        out = run_sweep(spec, Path(tmp) / "sweep", **kwargs)
    res.add(
        "sweep",
        label,
        None,
        runs_per_s=out.throughput,
        runs=out.finished,
        failed=out.failed,
        wall_s=out.wall_time,
        simulated_s_per_run=cfg.sweep_duration,
    )


def bench_sweep(cfg: BenchConfig, res: Results) -> None:
    """Runs per second: in process, 1 and 2 local workers, a local Dask cluster of 1 and 2.

    Worker start-up (spawned interpreters importing CasADi, MuJoCo, ...) is part of the figure,
    as it is part of every sweep.
    """
    spec = _sweep_spec(cfg)
    _record_sweep(res, cfg, "in process (workers = 0)", spec, workers=0)
    for n in (1, 2):
        _record_sweep(res, cfg, f"local, {n} worker{'s' if n > 1 else ''}", spec, workers=n)
    if not cfg.dask:
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        res.add("sweep", "dask LocalCluster", None, error=f"{type(exc).__name__}: {exc}")
        return
    logger = logging.getLogger("distributed")
    level = logger.level
    logger.setLevel(logging.ERROR)  # the scheduler's INFO lines would drown the report
    try:
        for n in (1, 2):
            _dask_sweep(res, cfg, spec, n, LocalCluster, Client)
    finally:
        logger.setLevel(level)


def _dask_sweep(
    res: Results, cfg: BenchConfig, spec: Any, n: int, local_cluster: Any, client_cls: Any
) -> None:
    """One Dask measurement; the cluster's start-up is timed apart (a cluster is long-lived)."""
    label = f"dask LocalCluster, {n} worker{'s' if n > 1 else ''}"
    start = time.perf_counter()
    try:
        with (
            local_cluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
                silence_logs=logging.ERROR,
            ) as cluster,
            client_cls(cluster) as client,
        ):
            startup = time.perf_counter() - start
            _record_sweep(res, cfg, label, spec, scheduler=client)
            res.rows["sweep"][-1]["cluster_startup_s"] = startup
    except Exception as exc:  # a cluster that does not start is a result, not a crash
        res.add("sweep", label, None, error=f"{type(exc).__name__}: {exc}")


# ------------------------------------------------------------------------------ targets
def evaluate_targets(res: Results) -> None:
    """The performance targets, each a ratio or median measured in this run."""
    qp = res.row("solvers", "bspline_flat QP daqp (box, cold)")
    qp_warm = res.row("solvers", "bspline_flat QP daqp (box, closed-loop warm)")
    um = res.row("solvers", "bspline_flat map (no box)")
    ip = res.row("solvers", "CasADi+IPOPT same B-spline problem (box, cold)")
    tr = res.row("solvers", "CasADi+IPOPT transcription multiple_shooting N=50 (box)")
    pc = res.row("solvers", "python-control flatsys.solve_flat_optimal, same B-spline basis (box)")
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
    if qp:
        res.target("constrained solve median (cold)", qp["median_s"] * 1e6, 50.0, "<=", "us")
    if qp_warm:
        res.target("constrained solve median (warm)", qp_warm["median_s"] * 1e6, 50.0, "<=", "us")
    if um:
        res.target("unconstrained solve median", um["median_s"] * 1e6, 10.0, "<=", "us")
    for label in ("no box, unconstrained", "box, active_set"):
        row = res.row("correction", f"extremal.correct on-line part ({label})")
        if row:
            res.target(f"correction on-line / solve ({label})", row["ratio_to_solve"], 0.10, "<=")
    for row in res.rows.get("closed_loop", []):
        for mode in LOOP_MODES:
            if row["name"].startswith(f"mujoco_rover closed loop ({mode},") and "rtf" in row:
                res.target(
                    f"MuJoCo closed loop real-time factor ({mode}, no video)",
                    row["rtf"],
                    100.0,
                    ">=",
                    "x",
                )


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
    evaluate_targets(res)
    return res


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


def _config_from_args(args: argparse.Namespace) -> BenchConfig:
    sections = tuple(args.only) if args.only else SECTIONS
    if args.skip:
        sections = tuple(s for s in sections if s not in args.skip)
    overrides: dict[str, Any] = {"sections": sections, "profile": args.profile, "seed": args.seed}
    if args.no_dask:
        overrides["dask"] = False
    return BenchConfig.quick(**overrides) if args.quick else BenchConfig(**overrides)


def _configure(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--quick", action="store_true", help="fewer samples, about a minute")
    parser.add_argument("--json", default=None, metavar="PATH", help="save the results as JSON")
    parser.add_argument(
        "--markdown", default=None, metavar="PATH", help="save the results as a Markdown table"
    )
    parser.add_argument(
        "--only", nargs="+", choices=SECTIONS, default=None, help="run only these sections"
    )
    parser.add_argument(
        "--skip", nargs="+", choices=SECTIONS, default=None, help="skip these sections"
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="print cProfile's top entries of the solve and MuJoCo loops",
    )
    parser.add_argument("--no-dask", action="store_true", help="do not start a Dask cluster")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    parser.set_defaults(handler=bench_main)
    return parser


def add_bench_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bench [--quick] [--json PATH] [--only ...] [--skip ...] [--profile]``."""
    parser = subparsers.add_parser(
        "bench",
        help="benchmark the solvers, the correction, the plants, video and sweeps",
        description="Run the project's solvers and the baselines on the same problems in one "
        "process; print medians, p10/p90, ratios and PASS/MISS per target.",
    )
    return _configure(parser)


def register_cli(subparsers: Any, parsers: Any) -> None:
    """CLI extension hook (see :mod:`harness.cli`): adds the ``bench`` command."""
    del parsers  # bench adds no options to run/compare
    add_bench_command(subparsers)


def bench_main(args: argparse.Namespace) -> int:
    """Entry point of the ``bench`` command; returns 0 (misses are results, not errors)."""
    cfg = _config_from_args(args)
    res = run_bench(cfg, progress=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True))
    print(format_results(res))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res.to_json(), indent=2) + "\n", encoding="utf-8")
        print(f"\nresults written to {path}")
    if args.markdown:
        path = Path(args.markdown)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(markdown_table(res.to_json()), encoding="utf-8")
        print(f"table written to {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m harness.bench``."""
    parser = _configure(argparse.ArgumentParser(prog="python -m harness.bench"))
    return bench_main(parser.parse_args(argv))


__all__ = [
    "SECTIONS",
    "BenchConfig",
    "IpoptKnotBaseline",
    "Results",
    "Stats",
    "ThesisProblem",
    "add_bench_command",
    "bench_main",
    "exact_cost",
    "format_results",
    "initial_states",
    "knot_cost_matrix",
    "machine_info",
    "markdown_table",
    "python_control_flat",
    "python_control_ocp",
    "register_cli",
    "run_bench",
    "summarize_samples",
    "thesis_problem",
    "time_calls",
]

if __name__ == "__main__":
    sys.exit(main())
