"""Offset-free RHC for a nonlinear model or an OCP with an input box.

The shifted coordinates of :mod:`rhc.offset_free` need a linear model (superposition) and no
box (the box would move with ``u_s``). Here the disturbance is an input disturbance of the
model itself, ``x' = f(x, u + d)`` (``B_d = B``: for the double integrator exactly the linear
case), and it enters every part as such:

* **estimate**: an extended Kalman filter on ``z = [x; d]`` (:class:`ExtendedObserver`): the
  prior is the nominal RK4 prediction of ``f(x, u + d)`` from the filtered state under the
  applied schedule, the covariance follows that discrete map linearised at the current
  estimate (its exact Jacobians ``dF/dx``, ``dF/dd``); process noise ``q_state``,
  ``q_disturbance``, measurement noise ``r_measurement`` of the ``[estimator]`` table, per
  period. The offset-free conditions are
  checked at the operating point (the origin with its equilibrium input) when designed.
* **target** (:class:`InputDisturbanceTarget`): ``x_s = 0``, ``u_s = u_0 - d`` with
  ``f(0, u_0) = 0`` (``u_0`` by a Newton solve, once): the exact steady state at the origin.
  When ``u_s`` leaves the box no steady state holds the origin; the target is then the
  least-squares one, ``u_s`` clipped to the box, ``x_s = 0``, and its residual
  ``|f(0, u_s + d)|`` is logged (``target_residual``): the loop cannot remove that offset.
* **prediction** (:class:`DisturbanceShootingSolver`): a multiple-shooting NLP of
  ``f(x, u + d)`` with the box on ``u`` itself (it does not move) and the cost of
  ``x - x_s``, ``u - u_s``, with ``(x0, d, x_s, u_s)`` as parameters: built once, solved by
  IPOPT each period. The predict-ahead modes predict ``x(t_{k+1})`` with ``f(x, u + d_k)``
  (:class:`DisturbedPredictor`) and, as the linear modes do, move the plan applied on
  ``[t_k, t_{k+1})`` (solved for the target of ``t_{k-1}``) at once by
  ``u_s(d_k) - u_s(d_{k-1})``, clipped to the box, the prediction with it.

``corrected+observer`` is refused here: the neighbouring-extremal correction needs the
costates of the scenario's own solver and the Hamiltonian of the nominal OCP.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import casadi as ca
import numpy as np

from rhc import estimation
from rhc.controller import (
    ControlDecision,
    Controller,
    ControllerSettings,
    InputSchedule,
    PeriodPredictor,
)
from rhc.ocp import OCP
from rhc.offset_free import ShiftedInput
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.base import OCPSolver
from rhc.solvers.ipopt_common import ipopt_options, ipopt_status

Jacobian = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``(A, B) = (df/dx, df/du)`` at ``(x, u)`` (``NominalModel.linearize``)."""

NEWTON_TOL = 1e-12
"""Residual ``|f(0, u_0)|`` at which the equilibrium-input Newton solve stops."""


def equilibrium_input(f: ca.Function, nx: int, nu: int, iterations: int = 50) -> np.ndarray:
    """``u_0`` ``(nu,)`` with ``f(0, u_0) = 0`` by Gauss-Newton from ``u = 0`` (least squares when
    ``nu < nx``).

    Raises:
        ValueError: no input holds the origin (residual above :data:`NEWTON_TOL` at the end).
    """
    u = ca.SX.sym("u", nu)
    r = f(np.zeros(nx), u)
    fun = ca.Function("r", [u], [r, ca.jacobian(r, u)])
    u0 = np.zeros(nu)
    res = np.inf
    for _ in range(iterations):
        rv, jv = (np.asarray(v, dtype=float) for v in fun(u0))
        rv = rv.reshape(-1)
        res = float(np.linalg.norm(rv))
        if res <= NEWTON_TOL:
            return u0
        u0 = u0 - np.linalg.lstsq(jv, rv, rcond=None)[0]
    raise ValueError(f"no input holds the origin of the model: |f(0, u)| = {res:.3g} at u = {u0}")


@dataclasses.dataclass(frozen=True)
class InputDisturbanceTarget:
    """The steady-state target of an input disturbance ``d``: ``x_s = 0``, ``u_s = u_0 - d``,
    clipped to the box ``[u_lb, u_ub]`` (then the least-squares target; see the module
    docstring).

    Attributes:
        f: The model's right-hand side. u0: ``(nu,)`` with ``f(0, u0) = 0``.
        u_lb, u_ub: The box ``(nu,)`` (``+-inf`` where unbounded).
    """

    f: ca.Function
    u0: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray

    def __call__(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """``(x_s (nx,), u_s (nu,), residual)``; ``residual = |f(0, u_s + d)|`` (0 when the
        origin is held; state-derivative units)."""
        nx = int(self.f.size1_in(0))
        want = self.u0 - d
        u_s = np.clip(want, self.u_lb, self.u_ub)
        if np.array_equal(u_s, want):
            return np.zeros(nx), u_s, 0.0
        r = np.asarray(self.f(np.zeros(nx), u_s + d), dtype=float).reshape(-1)
        return np.zeros(nx), u_s, float(np.linalg.norm(r))


class DisturbanceShootingSolver:
    """The OCP of ``x' = f(x, u + d)`` regulating to ``(x_s, u_s)`` under the OCP's box, as a
    multiple-shooting NLP built once (IPOPT), with ``[x0; d; x_s; u_s]`` as its parameters.

    ``N = n_intervals`` equal intervals of ``T / N``, the input held on each
    (``u_interp = "zoh"``), ``rk4_substeps`` RK4 steps per interval with the stage cost
    ``(x - x_s)'Q(x - x_s) + (u - u_s)'R(u - u_s)`` integrated alongside, terminal cost
    ``(x_N - x_s)'P(x_N - x_s)`` and, when the OCP has one, the terminal set
    ``(x_N - x_s)'P(x_N - x_s) <= alpha`` (the OCP's, moved to the target). Warm-started from
    its own last solution. Implements :class:`rhc.solvers.base.OCPSolver` (``ocp``, ``name``,
    ``solve``) for the current target (:meth:`set_target`).
    """

    name = "disturbance_shooting"

    def __init__(
        self,
        ocp: OCP,
        n_intervals: int = 50,
        rk4_substeps: int = 2,
        max_iter: int = 200,
        tol: float = 1e-9,
    ) -> None:
        self.ocp = ocp
        model = ocp.model
        nx, nu = model.nx, model.nu
        self.nx, self.nu, self.n = nx, nu, int(n_intervals)
        n, dt = self.n, float(ocp.horizon) / int(n_intervals) / int(rk4_substeps)
        q, r, p_mat = (ca.DM(np.asarray(m, dtype=float)) for m in (ocp.Q, ocp.R, ocp.P))
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        d, xs, us = ca.SX.sym("d", nu), ca.SX.sym("xs", nx), ca.SX.sym("us", nu)

        def rhs(xc: ca.SX) -> ca.SX:
            ex, eu = xc[:nx] - xs, u - us
            return ca.vertcat(model.f(xc[:nx], u + d), ca.bilin(q, ex, ex) + ca.bilin(r, eu, eu))

        xc = ca.vertcat(x, 0)
        for _ in range(int(rk4_substeps)):
            k1 = rhs(xc)
            k2 = rhs(xc + 0.5 * dt * k1)
            k3 = rhs(xc + 0.5 * dt * k2)
            k4 = rhs(xc + dt * k3)
            xc = xc + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        step = ca.Function("step", [x, u, d, xs, us], [xc[:nx], xc[nx]])
        big_x = ca.SX.sym("X", nx, n + 1)
        big_u = ca.SX.sym("U", nu, n)
        par = ca.SX.sym("p", 2 * nx + 2 * nu)
        x0, dp = par[:nx], par[nx : nx + nu]
        xsp, usp = par[nx + nu : 2 * nx + nu], par[2 * nx + nu :]
        cons: list[ca.SX] = [big_x[:, 0] - x0]
        cost = ca.SX(0)
        for k in range(n):
            xn, ck = step(big_x[:, k], big_u[:, k], dp, xsp, usp)
            cons.append(big_x[:, k + 1] - xn)
            cost += ck
        e_end = big_x[:, n] - xsp
        cost += ca.bilin(p_mat, e_end, e_end)
        lbg, ubg = [0.0] * ((n + 1) * nx), [0.0] * ((n + 1) * nx)
        if ocp.terminal_alpha is not None:
            cons.append(ca.bilin(p_mat, e_end, e_end))
            lbg.append(-np.inf)
            ubg.append(float(ocp.terminal_alpha))
        w = ca.vertcat(ca.vec(big_x), ca.vec(big_u))
        nlp = {"x": w, "p": par, "f": cost, "g": ca.vertcat(*cons)}
        self._solver = ca.nlpsol("offset_free_ms", "ipopt", nlp, ipopt_options(max_iter, tol))
        u_lb, u_ub = ocp.lower_bound(), ocp.upper_bound()
        self._lbw = np.concatenate([np.full((n + 1) * nx, -np.inf), np.tile(u_lb, n)])
        self._ubw = np.concatenate([np.full((n + 1) * nx, np.inf), np.tile(u_ub, n)])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._t = np.linspace(0.0, float(ocp.horizon), n + 1)
        self._t.setflags(write=False)
        self._warm: np.ndarray | None = None
        self.d = np.zeros(nu)
        self.x_s = np.zeros(nx)
        self.u_s = np.zeros(nu)

    def set_target(self, x_s: np.ndarray, u_s: np.ndarray, d: np.ndarray) -> None:
        """The target ``x_s`` ``(nx,)``, ``u_s`` ``(nu,)`` and the estimate ``d`` ``(nu,)`` of
        the next solves."""
        self.x_s, self.u_s, self.d = x_s, u_s, d

    def reset(self) -> None:
        """Forget the warm start (start of a run)."""
        self._warm = None

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)``; warm-started from the last solution (``warm_start``
        is not used: the NLP's own variables are)."""
        start = time.perf_counter()
        nx, nu, n = self.nx, self.nu, self.n
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (nx,) or not np.all(np.isfinite(x0)):
            return failed_plan(nx, nu, self.ocp.horizon, self.name, f"bad initial state {x0}")
        par = np.concatenate([x0, self.d, self.x_s, self.u_s])
        w0 = self._warm
        if w0 is None:
            w0 = np.concatenate([np.tile(x0, n + 1), np.tile(np.clip(self.u_s, *self._box()), n)])
        try:
            sol = self._solver(
                x0=w0, p=par, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg
            )
        except RuntimeError as err:  # a solve never raises
            return failed_plan(nx, nu, self.ocp.horizon, self.name, f"IPOPT: {err}")
        status, message = ipopt_status(self._solver.stats())
        w = np.asarray(sol["x"], dtype=float).reshape(-1)
        elapsed = time.perf_counter() - start
        if status is not SolveStatus.OPTIMAL:
            return failed_plan(nx, nu, self.ocp.horizon, self.name, message, elapsed, status)
        self._warm = w
        xs = w[: (n + 1) * nx].reshape(n + 1, nx)
        # IPOPT relaxes bounds by ~1e-8: the plan's inputs are put back into the box
        us = np.clip(w[(n + 1) * nx :].reshape(n, nu), *self._box())
        return Plan(
            t=self._t,
            x=xs,
            u=np.vstack([us, us[-1:]]),
            lam=None,
            cost=float(sol["f"]),
            status=status,
            message=message,
            solve_time=elapsed,
            solver=self.name,
            u_interp="zoh",
        )

    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.ocp.lower_bound(), self.ocp.upper_bound()


class ShiftedBoxedInput:
    """``clip(u(tau) + du, u_lb, u_ub)`` of a schedule: the plan solved for the last target
    moved at once by the change ``du`` ``(nu,)`` of the target input, kept in the box."""

    def __init__(
        self, schedule: InputSchedule, du: np.ndarray, u_lb: np.ndarray, u_ub: np.ndarray
    ) -> None:
        self.schedule, self.du, self.u_lb, self.u_ub = schedule, du, u_lb, u_ub

    def __call__(self, tau: float) -> np.ndarray:
        return np.clip(self.schedule(tau) + self.du, self.u_lb, self.u_ub)

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """The input at every ``taus[i]`` ``(n, nu)``."""
        sample = getattr(self.schedule, "sample", None)
        if sample is not None:
            u = sample(taus)
        else:
            u = np.array([self.schedule(t) for t in np.asarray(taus, dtype=float)])
        return np.clip(u + self.du, self.u_lb, self.u_ub)


class DisturbedPredictor:
    """``x(h)`` of ``f(x, u + d)`` from ``x0`` under a schedule: the nominal RK4 predictor with
    the estimate ``d`` added to the input, the schedule first moved by the target change
    ``du_s`` within the box (:class:`ShiftedBoxedInput`; both set per period)."""

    def __init__(self, nominal: PeriodPredictor, u_lb: np.ndarray, u_ub: np.ndarray) -> None:
        self.nominal = nominal
        self.u_lb, self.u_ub = u_lb, u_ub
        self.d = np.zeros(len(u_lb))
        self.du_s = np.zeros(len(u_lb))

    def applied(self, schedule: InputSchedule) -> InputSchedule:
        """The schedule as applied: moved by ``du_s`` within the box (itself when ``du_s = 0``)."""
        if not self.du_s.any():
            return schedule
        return ShiftedBoxedInput(schedule, self.du_s, self.u_lb, self.u_ub)

    def __call__(self, x0: np.ndarray, schedule: InputSchedule) -> np.ndarray:
        """Predicted ``x(h)`` ``(nx,)``."""
        return self.nominal(x0, ShiftedInput(self.applied(schedule), self.d))


class ExtendedObserver:
    """Extended Kalman filter on ``z = [x; d]`` of ``x' = f(x, u + d)``, ``d' = 0``, the state
    measured (``C = [I, 0]``); see the module docstring.

    The prior is the one-period RK4 prediction ``x^- = F(x_hat, u + d_hat)`` (``steps`` RK4
    steps, the input sampled at each step start and held, as the plants do), and the
    covariance follows the exact Jacobians of that same discrete map at the estimate,
    ``Phi = dF/dx``, ``Gamma_d = dF/dd``: one CasADi call per period gives all three.

    Per period: :meth:`update` with ``x_k`` (the measurement update of the prior formed from
    the last :meth:`propagate_schedule`), returning ``d_k``; :meth:`propagate_schedule` with
    the schedule applied on ``[t_k, t_k + h)``.
    """

    def __init__(
        self,
        model_f: ca.Function,
        period: float,
        steps: int,
        settings: estimation.EstimatorSettings,
    ) -> None:
        self.nx, self.nu = int(model_f.size1_in(0)), int(model_f.size1_in(1))
        self.nd = self.nu
        self.period = float(period)
        n, nu, steps = self.nx, self.nu, int(steps)
        dt = self.period / steps
        x, u = ca.SX.sym("x", n), ca.SX.sym("u", nu)
        k1 = model_f(x, u)
        k2 = model_f(x + 0.5 * dt * k1, u)
        k3 = model_f(x + 0.5 * dt * k2, u)
        k4 = model_f(x + dt * k3, u)
        step = ca.Function("rk4_step", [x, u], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
        run = step.mapaccum("rk4_period", steps)
        xm, um, dm = ca.MX.sym("x", n), ca.MX.sym("U", nu, steps), ca.MX.sym("d", nu)
        x_end = run(xm, um + ca.repmat(dm, 1, steps))[:, -1]
        self._map = ca.Function(
            "ekf_period", [xm, um, dm], [x_end, ca.jacobian(x_end, xm), ca.jacobian(x_end, dm)]
        )
        self.taus = np.arange(steps) * dt
        self.q_w = np.diag([settings.q_state] * n + [settings.q_disturbance] * self.nd)
        self.r_v = settings.r_measurement * np.eye(n)
        self.c = np.hstack([np.eye(n), np.zeros((n, self.nd))])
        self.reset()

    def reset(self) -> None:
        """Forget everything (start of a run): ``d = 0``, the covariance at ``Q_w``."""
        self.x_hat: np.ndarray | None = None
        self.d_hat = np.zeros(self.nd)
        self.p = self.q_w.copy()
        self._pending: InputSchedule | None = None

    def linearised(
        self, x: np.ndarray, u: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(F(x, u + d) (nx,), Phi_aug (nx+nd, nx+nd))`` for the input samples ``u``
        ``(steps, nu)`` at :attr:`taus` and the estimate ``d`` ``(nd,)``."""
        x_end, phi, gamma = self._map(x, np.ascontiguousarray(np.asarray(u, dtype=float).T), d)
        c, c_d = np.eye(self.nx), np.zeros((self.nx, self.nd))
        phi_aug = estimation.augmented(np.asarray(phi), np.asarray(gamma), c, c_d)[0]
        return np.asarray(x_end, dtype=float).reshape(self.nx), phi_aug

    def update(self, x: np.ndarray) -> np.ndarray:
        """Measurement update with ``x_k`` ``(nx,)``; returns ``d_k`` ``(nd,)``."""
        x = np.asarray(x, dtype=float)
        schedule = self._pending
        if schedule is None or self.x_hat is None:
            self.x_hat = x.copy()
            return self.d_hat
        self._pending = None
        sample = getattr(schedule, "sample", None)
        u = sample(self.taus) if sample is not None else [schedule(t) for t in self.taus]
        x_prior, phi_aug = self.linearised(self.x_hat, np.asarray(u, dtype=float), self.d_hat)
        p_prior = phi_aug @ self.p @ phi_aug.T + self.q_w
        s = self.c @ p_prior @ self.c.T + self.r_v
        gain = np.linalg.solve(s.T, (p_prior @ self.c.T).T).T
        z = np.concatenate([x_prior, self.d_hat]) + gain @ (x - x_prior)
        self.p = (np.eye(len(z)) - gain @ self.c) @ p_prior
        self.x_hat, self.d_hat = z[: self.nx], z[self.nx :]
        return self.d_hat

    def propagate_schedule(self, schedule: InputSchedule) -> None:
        """Keep the schedule applied on ``[t_k, t_k + h)`` for the next prior."""
        self._pending = schedule


def check_operating_point(model_f: ca.Function, jacobian: Jacobian, period: float) -> np.ndarray:
    """The offset-free conditions of the input-disturbance model linearised at the origin and
    its equilibrium input ``u_0`` (:func:`rhc.estimation.check_offset_free`); returns ``u_0``.

    Raises:
        EstimatorError: a condition fails, or no input holds the origin.
    """
    nx, nu = int(model_f.size1_in(0)), int(model_f.size1_in(1))
    try:
        u0 = equilibrium_input(model_f, nx, nu)
    except ValueError as err:
        raise estimation.EstimatorError(
            "disturbance", str(err), "an equilibrium at the origin"
        ) from None
    a, b = jacobian(np.zeros(nx), u0)
    phi, gamma = estimation.discretize(np.asarray(a), np.asarray(b), period)
    estimation.check_offset_free(phi, gamma, np.eye(nx), np.zeros((nx, nu)))
    return u0


class NonlinearOffsetFreeController:
    """A thesis mode (``ideal``, ``delayed``, ``unmodified``) with the estimate of
    :class:`ExtendedObserver` in the target and in the OCP of a
    :class:`DisturbanceShootingSolver`. Per-period diagnostics: ``estimation_time`` (s),
    ``g_hat_<state>`` (``B d`` with ``B = df/du`` at the origin), ``target_residual``."""

    def __init__(
        self,
        mode: str,
        inner: Controller,
        solver: DisturbanceShootingSolver,
        observer: ExtendedObserver,
        target: InputDisturbanceTarget,
        predictor: DisturbedPredictor | None,
    ) -> None:
        self.mode = mode
        self.inner = inner
        self.period = inner.period
        self.solver = solver
        self.observer = observer
        self.target = target
        self.predictor = predictor
        model = solver.ocp.model
        b = model.linearize(np.zeros(model.nx), target.u0)[1]
        self._rows = [i for i in range(model.nx) if np.any(b[i] != 0.0)]
        self._keys = [f"g_hat_{model.state_names[i]}" for i in self._rows]
        self._b = b

    def reset(self) -> None:
        """Forget all plans and the estimate (start of a run)."""
        self.inner.reset()
        self.observer.reset()
        self.solver.reset()

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Estimate, retarget, decide with the inner mode, keep the schedule for the filter."""
        start = time.perf_counter()
        d = self.observer.update(x)
        x_s, u_s, residual = self.target(d)
        predictor = self.predictor
        if predictor is not None:  # the plan applied now was solved for the last target
            predictor.d = d
            predictor.du_s = u_s - self.solver.u_s
        self.solver.set_target(x_s, u_s, d)
        busy = time.perf_counter() - start
        decision = self.inner.decide(k, t, x)
        start = time.perf_counter()
        if predictor is not None:
            decision = dataclasses.replace(decision, schedule=predictor.applied(decision.schedule))
        self.observer.propagate_schedule(decision.schedule)
        info = dict(decision.info)
        g_hat = self._b @ d
        for key, i in zip(self._keys, self._rows, strict=True):
            info[key] = float(g_hat[i])
        info["target_residual"] = residual
        info["estimation_time"] = busy + (time.perf_counter() - start)
        return dataclasses.replace(decision, info=info)


def make_nonlinear_offset_free(
    settings: ControllerSettings,
    solver: OCPSolver,
    estimator: estimation.EstimatorSettings,
) -> NonlinearOffsetFreeController:
    """The ``<mode>+observer`` controller of a nonlinear model or a boxed OCP (module
    docstring): the scenario's ``solver`` gives the OCP; the NLP of
    :class:`DisturbanceShootingSolver` solves it.

    Raises:
        ValueError: ``corrected+observer``, an estimator other than ``kalman``, or a failed
            offset-free condition at the operating point.
    """
    from rhc.controller import PredictAheadController, make_controller
    from rhc.offset_free import split_mode

    base, _ = split_mode(settings.mode)
    check_nonlinear_settings(settings.mode, estimator)
    ocp = solver.ocp
    model = ocp.model
    u0 = check_operating_point(model.f, model.linearize, settings.period)
    nl_solver = DisturbanceShootingSolver(ocp)
    inner = make_controller(dataclasses.replace(settings, mode=base), nl_solver)
    predictor = None
    if isinstance(inner, PredictAheadController):
        predictor = DisturbedPredictor(inner.predictor, ocp.lower_bound(), ocp.upper_bound())
        inner.predictor = predictor
    observer = ExtendedObserver(model.f, settings.period, settings.prediction_steps, estimator)
    target = InputDisturbanceTarget(model.f, u0, ocp.lower_bound(), ocp.upper_bound())
    return NonlinearOffsetFreeController(
        settings.mode, inner, nl_solver, observer, target, predictor
    )


def check_nonlinear_settings(mode: str, estimator: estimation.EstimatorSettings) -> None:
    """The mode and estimator this module supports.

    Raises:
        EstimatorError: ``corrected+observer`` (field ``""``) or ``kind`` not ``"kalman"``.
    """
    if mode == "corrected+observer":
        raise estimation.EstimatorError(
            "",
            "corrected+observer with a nonlinear model or an input box",
            "ideal+observer, delayed+observer or unmodified+observer there (the correction "
            "needs the nominal OCP's costates)",
        )
    if estimator.kind != "kalman":
        raise estimation.EstimatorError(
            "kind",
            repr(estimator.kind),
            "'kalman' with a nonlinear model or an input box (the extended Kalman filter)",
        )
