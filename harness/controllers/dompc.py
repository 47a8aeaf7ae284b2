"""do-mpc's model predictive controller as an external mode (``dompc``) of the testbed.

:class:`DompcSolver` builds a ``do_mpc.controller.MPC`` once on the scenario's nominal model
(its CasADi ``f(x, u)``) and OCP (horizon ``T``, weights ``Q``, ``R``, ``P``, input box) and
satisfies the :class:`rhc.solvers.base.OCPSolver` contract: ``solve(x0, warm_start) -> Plan``,
through do-mpc's own ``make_step``, never raising. :func:`build` wraps it in
:class:`harness.controllers.base.PlanController` (``ideal`` timing: plan from ``x_k`` at
``t_k``, apply the plan's first ``h`` at once), so ``dompc`` is to be compared with ``ideal``.

Discretisation (``docs/controllers.md`` has the numbers): do-mpc holds the input constant over
each of ``N = T / t_step`` intervals and discretises the states by Radau collocation of degree
``collocation_deg`` on ``collocation_ni`` finite elements per interval. Its objective is a
*sum* ``sum_k l(x_k, u_k) + m(x_N)`` over the interval starts, so the integral cost
``int_0^T (x'Qx + u'Ru) dt`` must be discretised by the adapter:

* ``cost = "quadrature"`` (default): the integral is a further state ``c' = x'Qx + u'Ru``,
  ``c(0) = 0``, collocated with the model, and the objective is ``m = c(T) + x(T)'P x(T)``
  (``l = 0``). Radau collocation of degree ``s`` integrates polynomials of degree ``2s - 2``
  exactly; on the double integrator with held inputs the integrand is a quartic in ``t``, so
  ``collocation_deg = 3`` makes the objective the exact continuous cost: the optimum then
  differs from the project's continuous one only because the input is piecewise constant
  (do-mpc's optimum is larger, by ``O(t_step^2)``).
* ``cost = "stage_sum"``: do-mpc's usual Lagrange term ``l = t_step (x_k'Q x_k + u_k'R u_k)``,
  a left-rectangle rule (first-order accurate): a different problem whose optimum can lie on
  either side of the continuous one.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from harness.controllers.base import PlanController
from harness.runner import whole_multiple
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus
from rhc.solvers.base import checked_initial_state
from rhc.solvers.ipopt_common import ipopt_options, ipopt_status

if TYPE_CHECKING:
    from harness.experiment import Setup

COSTS = ("quadrature", "stage_sum")
"""How the integral cost is discretised (see the module docstring)."""


@dataclass(frozen=True)
class DompcSettings:
    """The ``[controller.dompc]`` table.

    Attributes:
        t_step: Input hold interval and collocation interval in s (> 0; ``T / t_step`` must be
            a whole number).
        collocation_deg: Degree of the Radau collocation polynomial per finite element (1..5).
        collocation_ni: Finite elements per interval (>= 1).
        cost: ``"quadrature"`` or ``"stage_sum"`` (module docstring).
        warm_start: Start each solve from the previous plan's NLP solution and multipliers
            (do-mpc's own habit); False starts every solve from ``x0`` held, ``u = 0``.
        max_iter: IPOPT iteration limit (>= 1).
        tol: IPOPT convergence tolerance (> 0), as for the project's transcription solver.
    """

    t_step: float = 0.1
    collocation_deg: int = 3
    collocation_ni: int = 1
    cost: str = "quadrature"
    warm_start: bool = True
    max_iter: int = 500
    tol: float = 1e-9

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_step) and self.t_step > 0):
            raise ValueError(
                f"DompcSettings.t_step must be a finite number > 0 s, got {self.t_step}"
            )
        if not 1 <= self.collocation_deg <= 5:
            raise ValueError(
                f"DompcSettings.collocation_deg must be in 1..5, got {self.collocation_deg}"
            )
        if self.collocation_ni < 1:
            raise ValueError(
                f"DompcSettings.collocation_ni must be >= 1, got {self.collocation_ni}"
            )
        if self.cost not in COSTS:
            raise ValueError(f"DompcSettings.cost must be one of {COSTS}, got {self.cost!r}")
        if self.max_iter < 1:
            raise ValueError(f"DompcSettings.max_iter must be >= 1, got {self.max_iter}")
        if not (math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"DompcSettings.tol must be a finite number > 0, got {self.tol}")


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence do-mpc's import notices (optional features) and CasADi's numpy notice."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module=r"do_mpc(\.|$)")
        warnings.filterwarnings("ignore", category=FutureWarning, module=r"casadi(\.|$)")
        yield


def _import_do_mpc() -> Any:
    with _quiet():
        import do_mpc

    return do_mpc


class DompcSolver:
    """do-mpc's MPC on one OCP, with the ``OCPSolver`` contract.

    A solve sets only the initial state and the warm start (taken from ``warm_start``, never
    from the previous call), calls ``MPC.make_step`` and returns a zero-order-hold
    :class:`~rhc.plan.Plan` on the grid ``k * t_step``: ``x`` at the interval starts, ``u``
    held on each interval (the last row repeats the last input), ``cost`` the NLP objective,
    ``lam = None``, and in ``multipliers`` the NLP's primal and dual vectors (the next warm
    start) and ``nlp_iterations`` (IPOPT's iteration count).

    Raises (at construction):
        ValueError: ``T / t_step`` is not a whole number, or the OCP has a terminal set or a
            terminal equality (do-mpc's MPC offers only box bounds on the terminal state).
    """

    name = "dompc"

    def __init__(self, ocp: OCP, settings: DompcSettings | None = None) -> None:
        settings = DompcSettings() if settings is None else settings
        n = whole_multiple(ocp.horizon, settings.t_step)
        if n is None:
            raise ValueError(
                f"the horizon T = {ocp.horizon} s is not a whole multiple of t_step = "
                f"{settings.t_step} s"
            )
        if ocp.terminal_alpha is not None or ocp.terminal_constraint is not None:
            raise ValueError(
                "do-mpc's MPC has no terminal set x'Px <= alpha or terminal equality; "
                "use ocp.terminal_set = false"
            )
        self.ocp = ocp
        self.settings = settings
        self.n_intervals = n
        self._quadrature = settings.cost == "quadrature"
        self._mpc = self._build()
        self._grid = np.arange(n + 1) * settings.t_step
        self._grid[-1] = ocp.horizon

    # -- construction ------------------------------------------------------------------------
    def _model_f(self) -> ca.Function:
        f = self.ocp.model.f
        if f.is_a("SXFunction"):
            return f
        try:
            return f.expand()
        except RuntimeError as err:
            raise ValueError(
                f"the nominal model's f cannot be expanded to SX for do-mpc: {err}"
            ) from None

    def _build(self) -> Any:
        do_mpc = _import_do_mpc()
        ocp, s = self.ocp, self.settings
        nx, nu = ocp.model.nx, ocp.model.nu
        f = self._model_f()
        with _quiet():
            model = do_mpc.model.Model("continuous", "SX")
            x = model.set_variable("_x", "x", shape=(nx, 1))
            u = model.set_variable("_u", "u", shape=(nu, 1))
            model.set_rhs("x", f(x, u))
            if self._quadrature:
                model.set_variable("_x", "cost", shape=(1, 1))
                model.set_rhs("cost", ca.bilin(ocp.Q, x, x) + ca.bilin(ocp.R, u, u))
            model.setup()
            x, u = model.x["x"], model.u["u"]
            stage = ca.bilin(ocp.Q, x, x) + ca.bilin(ocp.R, u, u)
            terminal = ca.bilin(ocp.P, x, x)

            mpc = do_mpc.controller.MPC(model)
            ms = mpc.settings
            ms.n_horizon = self.n_intervals
            ms.t_step = s.t_step
            ms.collocation_type = "radau"
            ms.collocation_deg = s.collocation_deg
            ms.collocation_ni = s.collocation_ni
            ms.store_full_solution = False
            ms.store_lagr_multiplier = False
            ms.store_solver_stats = ["success", "iter_count"]
            ms.nlpsol_opts = ipopt_options(s.max_iter, s.tol)
            if self._quadrature:
                mpc.set_objective(mterm=model.x["cost"] + terminal, lterm=ca.DM(0))
            else:
                mpc.set_objective(mterm=terminal, lterm=s.t_step * stage)
            mpc.set_rterm(u=np.zeros(nu))  # no input-rate penalty: the project's OCP has none
            if ocp.u_lb is not None:
                mpc.bounds["lower", "_u", "u"] = np.asarray(ocp.u_lb, dtype=float)
            if ocp.u_ub is not None:
                mpc.bounds["upper", "_u", "u"] = np.asarray(ocp.u_ub, dtype=float)
            mpc.setup()
        n = self.n_intervals
        idx_x = [np.asarray(mpc._opt_x.f["_x", k, 0, -1]).ravel() for k in range(n + 1)]
        idx_u = [np.asarray(mpc._opt_x.f["_u", k, 0]).ravel() for k in range(n)]
        self._idx_x = np.array(idx_x, dtype=int)
        self._idx_u = np.array(idx_u, dtype=int)
        return mpc

    # -- solving -----------------------------------------------------------------------------
    def _augmented(self, x0: np.ndarray) -> np.ndarray:
        return np.concatenate([x0, [0.0]]) if self._quadrature else x0

    def _start(self, x0: np.ndarray, warm_start: Plan | None) -> None:
        """Set do-mpc's initial guess: the warm start's NLP vectors, else ``x0`` held, u = 0."""
        mpc = self._mpc
        mpc.reset_history()  # do-mpc's per-step log and clock: nothing carries between solves
        mult = None if warm_start is None else warm_start.multipliers
        if self.settings.warm_start and mult is not None and "nlp_x" in mult:
            w_x, w_lx, w_lg = mult["nlp_x"], mult["nlp_lam_x"], mult["nlp_lam_g"]
            if w_x.shape == (mpc.n_opt_x,) and w_lg.shape == (mpc.n_opt_lagr,):
                mpc.opt_x_num.master = ca.DM(w_x)
                mpc.lam_x_num = ca.DM(w_lx)
                mpc.lam_g_num = ca.DM(w_lg)
                mpc.flags["initial_run"] = True  # pass the multipliers too
                mpc.flags["set_initial_guess"] = True
                return
        mpc.x0 = self._augmented(x0)
        mpc.u0 = np.zeros(self.ocp.model.nu)
        mpc.set_initial_guess()
        mpc.flags["initial_run"] = False  # no multipliers from an earlier problem

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)`` with do-mpc's ``make_step``; never raises on failure."""
        start = time.perf_counter()
        x0, failed = checked_initial_state(x0, self.ocp, self.name, start)
        if failed is not None:
            return failed
        mpc = self._mpc
        try:
            self._start(x0, warm_start)
            with _quiet():
                mpc.make_step(self._augmented(x0))
        except Exception as exc:  # a broken solve is a failed plan, not a crash
            return self._failed(f"do-mpc raised {type(exc).__name__}: {exc}", start)
        stats = mpc.solver_stats
        status, message = ipopt_status(stats)
        w = np.asarray(mpc.opt_x_num_unscaled.master, dtype=float).ravel()
        xs = w[self._idx_x]
        us = w[self._idx_u]
        nx = self.ocp.model.nx
        x, cost_state = xs[:, :nx], xs[:, nx:]
        terminal = float(x[-1] @ self.ocp.P @ x[-1])
        if self._quadrature:
            cost = float(cost_state[-1, 0]) + terminal
        else:
            stage = np.einsum("ki,ij,kj->k", x[:-1], self.ocp.Q, x[:-1])
            stage += np.einsum("ki,ij,kj->k", us, self.ocp.R, us)
            cost = float(self.settings.t_step * stage.sum()) + terminal
        if not (np.all(np.isfinite(w)) and math.isfinite(cost)) and status is SolveStatus.OPTIMAL:
            status, message = SolveStatus.FAILED, f"non-finite solution ({message})"
        multipliers = {
            "nlp_x": np.asarray(mpc.opt_x_num.master, dtype=float).ravel(),
            "nlp_lam_x": np.asarray(mpc.lam_x_num, dtype=float).ravel(),
            "nlp_lam_g": np.asarray(mpc.lam_g_num, dtype=float).ravel(),
            "nlp_iterations": float(stats.get("iter_count", math.nan)),
        }
        return Plan(
            t=self._grid,
            x=x,
            u=np.vstack([us, us[-1:]]),
            lam=None,
            cost=cost,
            status=status,
            message=message,
            solve_time=time.perf_counter() - start,
            solver=self.name,
            u_interp="zoh",
            multipliers=multipliers,
        )

    def _failed(self, message: str, start: float) -> Plan:
        from rhc.plan import failed_plan

        ocp = self.ocp
        return failed_plan(
            ocp.model.nx,
            ocp.model.nu,
            ocp.horizon,
            self.name,
            message,
            time.perf_counter() - start,
        )


def plan_info(plan: Plan) -> dict[str, float]:
    """The per-period diagnostic of a do-mpc plan: IPOPT's iteration count."""
    mult = plan.multipliers or {}
    return {"nlp_iterations": float(mult.get("nlp_iterations", math.nan))}


def build(setup: Setup, period: float, **params: Any) -> PlanController:
    """The ``dompc`` mode's controller: do-mpc on ``setup.ocp``, ``ideal`` timing.

    Args:
        setup: The scenario's built model and OCP.
        period: Control period ``h`` in s.
        **params: :class:`DompcSettings` fields (the ``[controller.dompc]`` table).
    """
    settings = DompcSettings(**params)
    solver = DompcSolver(setup.ocp, settings)
    return PlanController("dompc", period, solver, warm_start=settings.warm_start, info=plan_info)
