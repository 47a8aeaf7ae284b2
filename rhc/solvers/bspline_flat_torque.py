"""The thesis's flat B-spline method with the rover's wheel torque limits: an NLP.

The flat outputs ``p = (p_x, p_y)`` of the double integrator (the off-axis point ``La`` ahead
of the axle) are the clamped cubic B-splines of :mod:`rhc.solvers.bspline_flat` (same basis,
same exact quadratic cost, same input box at the knots). What the box on ``u = p''`` cannot
say is added: the wheel rows of the OCP's :class:`~rhc.ocp.FlatDrive` (``|tau_r|, |tau_l| <=
torque_limit``, optionally the wheel speeds), written through the flat map (:mod:`rhc.flat`)
on the unicycle state and wrench that ``p, p', p''`` and the heading give.

The heading ``th`` is the internal (zero) dynamics of the off-axis point,
``th' = w = (-sin th p_x' + cos th p_y') / La`` (:func:`rhc.flat.casadi_flat_functions`,
``flat_to_state``). It is integrated along the spline inside the NLP by RK4
(``heading_substeps`` steps per plan-grid step, ``p'`` of the spline at each stage) from the
initial heading ``th0``, a parameter of the NLP: the headings at the nodes are NLP variables
tied node to node by the RK4 defects (multiple shooting of the zero dynamics, so the
constraint derivatives stay sparse; 1.7 times less CPU per solve than one RK4 chain through
all nodes, the same optimum to 2e-12). A plan's heading is the RK4 chain along its spline,
equal to the variables to IPOPT's tolerance.

Where the limits hold: at the plan-grid nodes, ``n_intervals * samples_per_interval + 1``
points uniformly on ``[0, T]`` (the defaults: 81 points, every 0.0625 s for ``T = 5`` s),
with the heading of the RK4 chain. Between the nodes nothing is imposed: the torques there
are smooth functions of time (the heading, ``p'`` and ``p''`` are continuous) and exceed the
limit by at most what one node spacing lets them (measured in the tests and
``docs/results_nonlinear.md``).

The initial heading: the solver's plan carries its heading trajectory
(``multipliers["heading"]``); the next solve takes it at ``warm_start_shift`` (the period),
i.e. the heading predicted by the previous plan. Without such a plan (the first solve, or a
warm start from another solver) the heading is taken along the velocity ``p'``, or toward the
origin (the regulation target) at rest: the rover plant's ``heading_policy = "from_velocity"``.
The heading is not measured: a plant heading that drifts from the predicted one makes the
NLP's torques differ from the plant's by the drift (measured in ``docs/results_nonlinear.md``).

Warm start: the previous plan shifted by ``warm_start_shift`` (its outputs fitted by least
squares on the spline basis, held at constant velocity past its end); without one, the
box / unconstrained QP optimum of :class:`~rhc.solvers.bspline_flat.BSplineFlatSolver` at ``x0``.

Costates: those of the linear adjoint along the spline trajectory (as the QP's); exact when no
wheel row is active, otherwise they leave out the rows' multipliers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rhc.flat import casadi_flat_functions
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.base import checked_initial_state
from rhc.solvers.bspline_flat import (
    BSplineFlatSettings,
    BSplineFlatSolver,
    double_integrator_flat,
)
from rhc.solvers.ipopt_common import ipopt_options, ipopt_status
from rhc.solvers.settings import SettingsError, check_int

MAX_HEADING_STEPS = 100_000
"""Largest number of RK4 steps of the heading over the horizon (the NLP's expression size)."""
_VEL_EPS = 1e-9  # m/s: below this the velocity gives no heading


@dataclass(frozen=True)
class BSplineFlatTorqueSettings(BSplineFlatSettings):
    """Settings of ``"bspline_flat_torque"`` (:class:`BSplineFlatTorqueSolver`): those of
    :class:`~rhc.solvers.bspline_flat.BSplineFlatSettings` (the basis, the plan grid whose
    points are the nodes where the wheel rows hold, the cold start's QP backend, IPOPT's
    iteration limit and tolerance) and the heading's integration and warm start."""

    tol: float = 1e-8
    """IPOPT convergence tolerance (> 0); looser than the flat solver's, as the NLP is
    nonconvex."""
    heading_substeps: int = 2
    """RK4 steps of the heading per plan-grid step (>= 1)."""
    warm_start_shift: float = 0.0
    """Time in s by which the previous plan is advanced for the warm start and the initial
    heading (set it to the control period); 0 takes the old plan from its start."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "heading_substeps", 1, MAX_HEADING_STEPS)
        steps = self.n_intervals * self.samples_per_interval * self.heading_substeps
        if steps > MAX_HEADING_STEPS:
            raise SettingsError(
                type(self).__name__,
                "heading_substeps",
                self.heading_substeps,
                f"n_intervals * samples_per_interval * heading_substeps <= {MAX_HEADING_STEPS}",
            )
        value = self.warm_start_shift
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1e9:
            raise SettingsError(type(self).__name__, "warm_start_shift", value, "a number >= 0 s")


class BSplineFlatTorqueSolver(BSplineFlatSolver):
    """Flat B-splines of the double integrator with the wheel rows of ``ocp.flat_drive``.

    Args:
        ocp: A double-integrator OCP with :attr:`~rhc.ocp.OCP.flat_drive`; an input box is
            honoured, a terminal set or equality is refused.
        settings: :class:`BSplineFlatTorqueSettings` (None: the defaults).

    Plans carry in ``multipliers``: ``spline_coefficients``; ``heading`` ``(K,)`` (rad) and
    ``wheel_rows`` ``(K, m)`` (``G [s; wrench]`` of the drive's rows, torque rows in N m first)
    on the plan grid; ``heading0`` (rad), the initial heading used.
    """

    name = "bspline_flat_torque"
    honours_flat_drive = True

    def __init__(self, ocp: OCP, settings: BSplineFlatTorqueSettings | None = None) -> None:
        settings = BSplineFlatTorqueSettings() if settings is None else settings
        if not isinstance(settings, BSplineFlatTorqueSettings):
            raise TypeError(
                f"settings must be BSplineFlatTorqueSettings, got {type(settings).__name__}"
            )
        drive = ocp.flat_drive
        if drive is None:
            raise ValueError(
                "bspline_flat_torque needs OCP.flat_drive (the wheel limits through the flat "
                "map; in a scenario, [ocp.wheels] torque_limit on a double-integrator model)"
            )
        if ocp.terminal_alpha is not None or ocp.terminal_constraint is not None:
            raise ValueError(
                "bspline_flat_torque takes no terminal set or terminal equality; use "
                "ocp.terminal_set = false"
            )
        super().__init__(ocp, settings, flat=double_integrator_flat())
        self.settings: BSplineFlatTorqueSettings = settings
        self.drive = drive
        self.heading_substeps = settings.heading_substeps
        self.warm_start_shift = float(settings.warm_start_shift)
        self._build_torque_nlp()

    # ------------------------------------------------------------------ construction
    def _states_at(self, times: np.ndarray, c: ca.SX) -> ca.SX:
        """Double-integrator states ``[p_x, p_x', p_y, p_y']`` ``(4, len(times))`` of ``c``."""
        maps = self._sx @ self.basis.z_matrix(times, 2)  # (n, 4, n_var)
        return ca.reshape(ca.DM(maps.reshape(-1, self.n_var)) @ c, 4, len(times))

    def _build_torque_nlp(self) -> None:
        """The NLP ``min c'Hc`` over ``[c; th_1..th_{K-1}]`` s.t. ``x(0) = x0``, the box, the
        heading's RK4 defects node to node, ``G [s; wrench] <= g`` at the nodes."""
        fun = casadi_flat_functions(self.drive.flat)
        g_rows, g_rhs = self.drive.rows()
        c = ca.SX.sym("c", self.n_var)
        par = ca.SX.sym("p", 5)  # [x0 (4), th0]
        grid, m = self.t_grid, self.heading_substeps
        k = grid.size
        dt = (grid[1] - grid[0]) / m if k > 1 else 0.0
        # RK4 stage times: every substep start and midpoint, and the horizon's end
        n_steps = (k - 1) * m
        stage_t = np.concatenate([np.arange(2 * n_steps) * 0.5 * dt, [grid[-1]]])
        stage_x = self._states_at(stage_t, c)

        def node_step(th: ca.SX, node: int) -> ca.SX:
            """The heading at node ``node + 1`` from ``th`` at ``node``: ``m`` RK4 steps."""
            for i in range(node * m, (node + 1) * m):
                k1 = fun.flat_to_state(stage_x[:, 2 * i], th)[4]  # w = th'
                k2 = fun.flat_to_state(stage_x[:, 2 * i + 1], th + 0.5 * dt * k1)[4]
                k3 = fun.flat_to_state(stage_x[:, 2 * i + 1], th + 0.5 * dt * k2)[4]
                k4 = fun.flat_to_state(stage_x[:, 2 * i + 2], th + dt * k3)[4]
                th = th + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return th

        z = ca.reshape(ca.DM(self._z_grid.reshape(-1, self.n_var)) @ c, 6, k)  # [y, y', y'']
        x_nodes = ca.reshape(ca.DM(self._x_grid_map.reshape(-1, self.n_var)) @ c, 4, k)

        def wheel_rows(th_nodes: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
            s_nodes = fun.flat_to_state.map(k)(x_nodes, th_nodes)  # (5, K)
            wrench = fun.input_to_wrench.map(k)(z[4:6, :], s_nodes)  # (2, K)
            return ca.DM(g_rows) @ ca.vertcat(s_nodes, wrench), s_nodes, wrench  # (m, K)

        # the heading integrated along the spline in one chain: plans and warm starts
        chain = [par[4]]
        for node in range(k - 1):
            chain.append(node_step(chain[-1], node))
        th_chain = ca.horzcat(*chain)  # (1, K)
        self._trajectory_fn = ca.Function(
            "flat_torque_trajectory",
            [c, par],
            [th_chain, *wheel_rows(th_chain)],
            ["c", "p"],
            ["heading", "rows", "s", "wrench"],
        )
        # the NLP carries the node headings as variables (sparse derivatives, cheap Hessian)
        th_var = ca.SX.sym("th", k - 1)
        th_nodes = ca.horzcat(par[4], th_var.T)
        defects = ca.vertcat(*[th_var[i] - node_step(th_nodes[i], i) for i in range(k - 1)])
        rows = wheel_rows(th_nodes)[0]
        g = [ca.DM(self._a_eq) @ c - par[:4], defects]
        lbg, ubg = [np.zeros(4), np.zeros(k - 1)], [np.zeros(4), np.zeros(k - 1)]
        if self._box_rows.size:
            g.append(ca.DM(self._a_in) @ c)
            lbg.append(self._in_lb)
            ubg.append(self._in_ub)
        g.append(ca.vec(rows))  # column-major: node by node
        lbg.append(np.full(rows.numel(), -np.inf))
        ubg.append(np.tile(g_rhs, k))
        w = ca.vertcat(c, th_var)
        nlp = {"x": w, "p": par, "f": ca.bilin(ca.DM(self._hess), c, c), "g": ca.vertcat(*g)}
        options = ipopt_options(self.settings.max_iter, self.settings.tol)
        options["ipopt.bound_relax_factor"] = 0.0  # the limits held exactly, not relaxed
        self._torque_nlp = ca.nlpsol(f"{self.name}_ipopt", "ipopt", nlp, options)
        self._torque_lbg = np.concatenate(lbg)
        self._torque_ubg = np.concatenate(ubg)

    # ------------------------------------------------------------------ helpers
    def initial_heading(self, x0: np.ndarray, warm_start: Plan | None) -> float:
        """The heading (rad) a solve from ``x0 (4,)`` starts with: the warm-start plan's at
        ``warm_start_shift`` when it carries one, else along ``p'`` (toward the origin at
        rest)."""
        heading = None if warm_start is None else (warm_start.multipliers or {}).get("heading")
        if heading is not None and np.shape(heading) == warm_start.t.shape:  # type: ignore[union-attr]
            th = float(np.interp(self.warm_start_shift, warm_start.t, heading))  # type: ignore[union-attr]
            if math.isfinite(th):
                return th
        if math.hypot(x0[1], x0[3]) > _VEL_EPS:
            return math.atan2(x0[3], x0[1])
        return math.atan2(-x0[2], -x0[0]) if math.hypot(x0[0], x0[2]) > 1e-12 else 0.0

    def _shifted_coefficients(self, warm_start: Plan) -> np.ndarray | None:
        """Control points fitted to the warm-start plan's outputs advanced by the shift,
        held at their final velocity past the plan's end; None if it is not usable."""
        if not (np.isfinite(warm_start.x).all() and warm_start.x.shape[1] == 4):
            return None
        horizon, nc = self.ocp.horizon, self.basis.n_coef
        t_fit = np.linspace(0.0, horizon, 3 * nc) + self.warm_start_shift
        t_old, x_old = warm_start.t, warm_start.x
        end = float(t_old[-1])
        inside = np.minimum(t_fit, end)
        y = np.column_stack([np.interp(inside, t_old, x_old[:, j]) for j in (0, 2)])
        y += np.column_stack([x_old[-1, 1], x_old[-1, 3]]) * (t_fit - inside)[:, None]
        b0 = self.basis.matrix(t_fit - self.warm_start_shift, 0)
        coef = np.linalg.lstsq(b0, y, rcond=None)[0]  # (nc, 2)
        return coef.T.reshape(2 * nc)

    def trajectory(self, coef: np.ndarray, th0: float) -> dict[str, np.ndarray]:
        """The NLP's own values on the plan grid for control points ``coef (n_var,)`` and
        initial heading ``th0`` (rad): ``heading (K,)``, ``rows (K, m)``, unicycle state
        ``s (K, 5)``, wrench ``(K, 2)`` (N, N m)."""
        par = np.concatenate([self._a_eq @ coef, [th0]])
        out = self._trajectory_fn(c=coef, p=par)
        return {
            "heading": np.asarray(out["heading"], dtype=float).reshape(-1),
            "rows": np.asarray(out["rows"], dtype=float).T,
            "s": np.asarray(out["s"], dtype=float).T,
            "wrench": np.asarray(out["wrench"], dtype=float).T,
        }

    # ------------------------------------------------------------------ solve
    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0 (4,)``; ``warm_start`` is the previous plan (any solver)."""
        start = time.perf_counter()
        x0, failure = checked_initial_state(x0, self.ocp, self.name, start)
        if failure is not None:
            return failure
        try:
            return self._solve_torque(x0, warm_start, start)
        except Exception as exc:  # a solve never raises: report the cause
            return failed_plan(
                4,
                2,
                self.ocp.horizon,
                self.name,
                f"{type(exc).__name__}: {exc}",
                time.perf_counter() - start,
            )

    def _solve_torque(self, x0: np.ndarray, warm_start: Plan | None, start: float) -> Plan:
        th0 = self.initial_heading(x0, warm_start)
        guess = None if warm_start is None else self._shifted_coefficients(warm_start)
        if guess is None:  # cold start: the box / unconstrained QP optimum
            qp = super().solve(x0)
            guess = (qp.multipliers or {}).get("spline_coefficients") if qp.success else None
        args = {
            "p": np.concatenate([x0, [th0]]),
            "lbg": self._torque_lbg,
            "ubg": self._torque_ubg,
        }
        if guess is not None:
            guess = np.asarray(guess, dtype=float)
            th_guess = self.trajectory(guess, th0)["heading"][1:]
            args["x0"] = np.concatenate([guess, th_guess])
        sol = self._torque_nlp(**args)
        status, text = ipopt_status(self._torque_nlp.stats())
        if status is not SolveStatus.OPTIMAL:
            return failed_plan(
                4,
                2,
                self.ocp.horizon,
                self.name,
                f"IPOPT: {text}",
                time.perf_counter() - start,
                status=status,
            )
        coef = np.asarray(sol["x"], dtype=float).reshape(-1)[: self.n_var]
        traj = self.trajectory(coef, th0)
        extra = {"heading": traj["heading"], "wheel_rows": traj["rows"], "heading0": th0}
        return self._plan(
            coef, float(sol["f"]), SolveStatus.OPTIMAL, f"IPOPT: {text}", start, extra=extra
        )
