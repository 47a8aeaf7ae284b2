"""Full nonlinear MPC (IPOPT on the shooting NLP) and advanced-step NMPC.

* :class:`NMPCSolver` (``"nmpc"``): the :class:`~rhc.solvers.shooting.ShootingNLP` solved by
  IPOPT, warm-started from the previous plan shifted by ``warm_start_shift`` (the controller's
  period: the part of the old plan that is meant for the new start). Honours the OCP's input
  box, linear constraints ``G [x; u] <= g``, time-varying reference, terminal set and terminal
  equality.
* :class:`AdvancedStepNMPC` (``"advanced_step"``, Zavala & Biegler 2009): during a period the
  NLP is solved at the *predicted* next state ``x_pred`` and its parametric sensitivity
  ``dw*/dx0`` is formed from the KKT system at that solution; when the state ``x`` is
  measured, the plan is ``w* + (dw*/dx0)(x - x_pred)`` -- one matrix-vector product. The
  sensitivity holds the active set of the solution fixed (strict complementarity): the
  equality rows, the inequality rows and bounds whose IPOPT multiplier exceeds
  ``active_tol``. The corrected inputs are clipped to the box as a safeguard.

KKT sensitivity: with ``L = f + lam_c'c + lam_w'w`` and the active rows ``c_A``,
``[H J_A'; J_A 0] [dw; dlam] = [-L_wp; -c_A,p] dp``. Here ``p`` enters only the rows
``X_0 - x0``, so ``L_wp = 0`` and ``c_A,p = -I`` on those rows: the sensitivity is the
primal part of ``KKT^-1 [0; E]`` (``E`` the identity on the ``X_0`` rows). ``H`` and ``J``
are CasADi's automatic derivatives of the same NLP IPOPT solved.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.base import checked_initial_state
from rhc.solvers.ipopt_common import ipopt_options, ipopt_status
from rhc.solvers.settings import SettingsError, check_int, check_positive
from rhc.solvers.shooting import SHOOTING_MAX_INTERVALS, ShootingNLP


def check_shift(settings: object) -> None:
    """``warm_start_shift`` must be a finite number >= 0 (s)."""
    value = settings.warm_start_shift  # type: ignore[attr-defined]
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1e9:
        raise SettingsError(type(settings).__name__, "warm_start_shift", value, "a number >= 0 s")


@dataclass(frozen=True)
class NMPCSettings:
    """Settings of ``"nmpc"`` and ``"advanced_step"``."""

    n_intervals: int = 20
    """Control intervals ``N`` (input held on each), 1..SHOOTING_MAX_INTERVALS."""
    rk4_substeps: int = 4
    """RK4 steps per interval, 1..1000."""
    max_iter: int = 200
    """IPOPT iteration limit."""
    tol: float = 1e-8
    """IPOPT convergence tolerance (> 0)."""
    warm_start_shift: float = 0.0
    """Time in s by which a warm-start plan is advanced before it is sampled (set it to the
    control period: the shifted plan); 0 samples the old plan from its start."""
    active_tol: float = 1e-7
    """A multiplier above this counts its row or bound as active (advanced step)."""

    def __post_init__(self) -> None:
        check_int(self, "n_intervals", 1, SHOOTING_MAX_INTERVALS)
        check_int(self, "rk4_substeps", 1, 1000)
        check_int(self, "max_iter", 1, 10**6)
        check_positive(self, "tol")
        check_positive(self, "active_tol")
        check_shift(self)


@dataclass(frozen=True)
class RawSolution:
    """The last IPOPT solution: primal ``w (n_w,)``, multipliers ``lam_c (n_c,)`` of the rows
    and ``lam_w (n_w,)`` of the bounds, parameters ``p = [x0; t0]``."""

    w: np.ndarray
    lam_c: np.ndarray
    lam_w: np.ndarray
    p: np.ndarray


def plan_from(
    nlp: ShootingNLP,
    w: np.ndarray,
    lam_c: np.ndarray | None,
    cost: float,
    status: SolveStatus,
    message: str,
    solve_time: float,
    solver: str,
    multipliers: dict | None = None,
) -> Plan:
    """A zero-order-hold :class:`Plan` from shooting variables ``w``; costates
    ``lam(t_k) = -mu_k`` from the ``X_0`` and continuity multipliers when ``lam_c`` is given."""
    x, u = nlp.split(w)
    lam = None
    if lam_c is not None:
        lam = -lam_c[: nlp.n_equality_rows].reshape(nlp.n + 1, nlp.nx)
    return Plan(
        t=nlp.t_grid,
        x=x,
        u=np.vstack([u, u[-1:]]),
        lam=lam,
        cost=cost,
        status=status,
        message=message,
        solve_time=solve_time,
        solver=solver,
        u_interp="zoh",
        multipliers=multipliers,
    )


class NMPCSolver:
    """IPOPT on the multiple-shooting NLP, warm-started from the shifted previous plan.

    Args:
        ocp: Any OCP (box, linear rows, reference, terminal set or equality).
        settings: :class:`NMPCSettings` (None: the defaults).
    """

    name = "nmpc"
    honours_linear_constraints = True
    honours_reference = True

    def __init__(self, ocp: OCP, settings: NMPCSettings | None = None) -> None:
        settings = NMPCSettings() if settings is None else settings
        if not isinstance(settings, NMPCSettings):
            raise TypeError(f"settings must be NMPCSettings, got {type(settings).__name__}")
        self.ocp = ocp
        self.settings = settings
        self.nlp = ShootingNLP(ocp, settings.n_intervals, settings.rk4_substeps)
        self.t_grid = self.nlp.t_grid
        problem = {"x": self.nlp.w, "p": self.nlp.p, "f": self.nlp.cost, "g": self.nlp.constraints}
        options = ipopt_options(settings.max_iter, settings.tol)
        options["ipopt.bound_relax_factor"] = 0.0  # limits held exactly, not relaxed by 1e-8
        self._solver = ca.nlpsol(f"{self.name}_ipopt", "ipopt", problem, options)
        self.last: RawSolution | None = None
        self._kkt_fn: ca.Function | None = None

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None, t0: float = 0.0) -> Plan:
        """Solve from ``x0 (nx,)`` at absolute time ``t0`` (s, the reference's clock)."""
        start = time.perf_counter()
        x0, failure = checked_initial_state(x0, self.ocp, self.name, start)
        if failure is not None:
            return failure
        nx, nu = self.ocp.model.nx, self.ocp.model.nu
        p = np.append(x0, float(t0))
        w0 = self.nlp.guess(x0, warm_start, self.settings.warm_start_shift)
        try:
            sol = self._solver(
                x0=w0, p=p, lbx=self.nlp.lbw, ubx=self.nlp.ubw, lbg=self.nlp.lbc, ubg=self.nlp.ubc
            )
            status, text = ipopt_status(self._solver.stats())
        except Exception as exc:  # a solve never raises: report the cause
            elapsed = time.perf_counter() - start
            msg = f"{type(exc).__name__}: {exc}"
            return failed_plan(nx, nu, self.ocp.horizon, self.name, msg, elapsed)
        label = f"IPOPT (multiple shooting): {text}"
        if status is not SolveStatus.OPTIMAL:
            elapsed = time.perf_counter() - start
            return failed_plan(nx, nu, self.ocp.horizon, self.name, label, elapsed, status=status)
        w = np.asarray(sol["x"], dtype=float).reshape(-1)
        lam_c = np.asarray(sol["lam_g"], dtype=float).reshape(-1)
        lam_w = np.asarray(sol["lam_x"], dtype=float).reshape(-1)
        self.last = RawSolution(w, lam_c, lam_w, p)
        return plan_from(
            self.nlp,
            w,
            lam_c,
            float(sol["f"]),
            status,
            label,
            time.perf_counter() - start,
            self.name,
        )

    # ------------------------------------------------------------------ sensitivity
    def _kkt_parts(self) -> ca.Function:
        """``(w, p, lam_c) -> (Hessian of the Lagrangian, constraint Jacobian)``, built once."""
        if self._kkt_fn is None:
            lam = ca.SX.sym("lam_c", self.nlp.constraints.shape[0])
            lag = self.nlp.cost + ca.dot(lam, self.nlp.constraints)
            hess = ca.hessian(lag, self.nlp.w)[0]
            jac = ca.jacobian(self.nlp.constraints, self.nlp.w)
            self._kkt_fn = ca.Function("kkt", [self.nlp.w, self.nlp.p, lam], [hess, jac])
        return self._kkt_fn

    def sensitivity(self, active_tol: float | None = None) -> np.ndarray:
        """``dw*/dx0`` ``(n_w, nx)`` at the last solution, the active set held fixed.

        Raises:
            RuntimeError: no successful solve yet.
            numpy.linalg.LinAlgError: the KKT matrix is singular (no strict complementarity
                or no linear independence of the active rows).
        """
        if self.last is None:
            raise RuntimeError("sensitivity needs a successful solve first")
        tol = self.settings.active_tol if active_tol is None else active_tol
        last, nlp, nx = self.last, self.nlp, self.nlp.nx
        hess, jac = self._kkt_parts()(last.w, last.p, last.lam_c)
        hess, jac = np.asarray(hess, dtype=float), np.asarray(jac, dtype=float)
        equality = nlp.lbc == nlp.ubc
        rows = np.flatnonzero(equality | (np.abs(last.lam_c) > tol))
        bounds = np.flatnonzero(np.abs(last.lam_w) > tol)
        n_w, n_a = nlp.n_w, rows.size + bounds.size
        j_a = sp.vstack([sp.csr_matrix(jac[rows]), sp.eye(n_w, format="csr")[bounds]])
        kkt = sp.bmat([[sp.csr_matrix(hess), j_a.T], [j_a, None]], format="csc")
        rhs = np.zeros((n_w + n_a, nx))
        x0_rows = np.searchsorted(rows, np.arange(nx))  # rows 0..nx-1 are X_0 - x0 (all active)
        rhs[n_w + x0_rows, np.arange(nx)] = 1.0
        # sparse LU: the KKT matrix is banded by stage, and no multithreaded dense BLAS call
        # is left spinning into the next IPOPT solve
        try:
            lu = spla.splu(kkt)
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise np.linalg.LinAlgError(f"KKT matrix singular: {exc}") from None
        return lu.solve(rhs)[:n_w]


class AdvancedStepNMPC:
    """Advanced-step NMPC: :meth:`prepare` at the predicted state, :meth:`update` at the
    measured one (see the module docstring).

    ``solve(x0)`` is ``prepare(x0)`` then ``update(x0)``: the converged NMPC plan itself.
    """

    name = "advanced_step"
    honours_linear_constraints = True
    honours_reference = True

    def __init__(self, ocp: OCP, settings: NMPCSettings | None = None) -> None:
        self.nmpc = NMPCSolver(ocp, settings)
        self.ocp = ocp
        self.settings = self.nmpc.settings
        self.nlp = self.nmpc.nlp
        self._nominal: Plan | None = None
        self._sens: np.ndarray | None = None
        self._x_pred: np.ndarray | None = None
        self.sensitivity_time = float("nan")

    def prepare(self, x_pred: np.ndarray, warm_start: Plan | None = None, t0: float = 0.0) -> Plan:
        """Solve at ``x_pred (nx,)`` and form the sensitivity; returns the nominal plan (its
        ``solve_time`` is the IPOPT solve; :attr:`sensitivity_time` the KKT part)."""
        plan = self.nmpc.solve(x_pred, warm_start, t0)
        self._nominal, self._sens = None, None
        if not plan.success:
            return plan
        start = time.perf_counter()
        try:
            self._sens = self.nmpc.sensitivity()
        except np.linalg.LinAlgError as exc:
            self.sensitivity_time = time.perf_counter() - start
            msg = f"KKT sensitivity failed ({exc}); {plan.message}"
            nx, nu = self.ocp.model.nx, self.ocp.model.nu
            return failed_plan(nx, nu, self.ocp.horizon, self.name, msg, plan.solve_time)
        self.sensitivity_time = time.perf_counter() - start
        self._nominal = plan
        self._x_pred = np.asarray(x_pred, dtype=float).reshape(-1).copy()
        return plan

    def update(self, x: np.ndarray) -> Plan:
        """The prepared plan corrected to the measured ``x (nx,)``; its ``solve_time`` is the
        on-line part. Raises RuntimeError when nothing is prepared."""
        if self._nominal is None or self._sens is None or self.nmpc.last is None:
            raise RuntimeError("advanced_step.update needs a successful prepare first")
        start = time.perf_counter()
        dx = np.asarray(x, dtype=float).reshape(-1) - self._x_pred
        w = np.clip(self.nmpc.last.w + self._sens @ dx, self.nlp.lbw, self.nlp.ubw)
        nominal = self._nominal
        return plan_from(
            self.nlp,
            w,
            None,
            nominal.cost,
            SolveStatus.OPTIMAL,
            f"advanced step from |dx0| = {np.linalg.norm(dx):.3g}; {nominal.message}",
            time.perf_counter() - start,
            self.name,
            {"nominal_solve_time": nominal.solve_time, "sensitivity_time": self.sensitivity_time},
        )

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None, t0: float = 0.0) -> Plan:
        """Prepare and update at the same ``x0``: the NMPC plan (timing: both parts)."""
        start = time.perf_counter()
        plan = self.prepare(x0, warm_start, t0)
        if not plan.success:
            return plan
        out = self.update(x0)
        return Plan(
            t=out.t,
            x=out.x,
            u=out.u,
            lam=plan.lam,
            cost=plan.cost,
            status=out.status,
            message=out.message,
            solve_time=time.perf_counter() - start,
            solver=self.name,
            u_interp="zoh",
            multipliers=out.multipliers,
        )
