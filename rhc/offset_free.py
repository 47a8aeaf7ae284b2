"""Offset-free controller modes: ``<mode>+observer`` for every thesis mode.

Each period the disturbance estimate ``d_k`` (:mod:`rhc.estimation`) enters

* the **target**: ``(x_s, u_s)`` with ``A x_s + B u_s + B_d d_k = 0`` (least weighted);
* the **prediction**: the OCP is ``x' = A x + B u + B_d d_k``; for the linear model it is the
  unchanged OCP in the coordinates ``dx = x - x_s``, ``du = u - u_s``, so every existing solver
  solves it unchanged (:class:`ShiftedSolver`), and the predict-ahead modes' one-period
  prediction is ``F(x_k, u) + Gamma_d d_k`` (:class:`AugmentedPredictor`), which the
  neighbouring-extremal correction of ``corrected+observer`` then measures its ``dx0`` against.

A nonlinear model or an OCP with an input box takes :mod:`rhc.offset_free_nl` instead (an
extended Kalman filter, the box-aware target and an NLP of ``f(x, u + d)``).

The inner controller is the thesis mode itself (:func:`rhc.controller.make_controller`), so
timing, deadlines and fallbacks are exactly the thesis's. ``docs/methods.md`` ("Offset-free
RHC") states how this composes with Algorithm 1.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from rhc import estimation
from rhc.controller import (
    ControlDecision,
    Controller,
    ControllerSettings,
    InputSchedule,
    PeriodPredictor,
    PlanInput,
)
from rhc.models import NominalModel
from rhc.ocp import OCP
from rhc.plan import Plan
from rhc.solvers.base import OCPSolver

_FLOAT64 = np.dtype(np.float64)

SUFFIX = "+observer"
"""Appended to a thesis mode's name for its offset-free variant."""


class ShiftedSolver:
    """An :class:`~rhc.solvers.base.OCPSolver` around ``base`` that solves the OCP in the
    coordinates ``x - x_s``, ``u - u_s`` of the current target and returns the plan in the
    original coordinates (its ``cost`` and costates are those of the shifted problem).

    With a zero target it is ``base`` itself, bit for bit.
    """

    def __init__(self, base: OCPSolver) -> None:
        self.base = base
        self.ocp = base.ocp
        self.name = base.name
        self.x_s = np.zeros(base.ocp.model.nx)
        self.u_s = np.zeros(base.ocp.model.nu)
        self._shift_warm_start = getattr(base, "uses_warm_start", True)

    def set_target(self, x_s: np.ndarray, u_s: np.ndarray) -> None:
        """The target ``x_s`` ``(nx,)``, ``u_s`` ``(nu,)`` (float64) of the next solves; kept
        by reference (the controller hands fresh arrays each period and never writes them)."""
        self.x_s = x_s
        self.u_s = u_s

    def _shift(self, plan: Plan, sign: float, shift_x: bool) -> Plan:
        # a zero x_s (the double integrator's target) leaves the states as they are
        x = plan.x + sign * self.x_s if shift_x else plan.x
        u = plan.u + sign * self.u_s
        x.setflags(write=False)
        u.setflags(write=False)
        return Plan._trusted(
            plan.t,
            x,
            u,
            plan.lam,
            plan.cost,
            plan.status,
            plan.message,
            plan.solve_time,
            plan.solver,
            plan.u_interp,
            plan.multipliers,
        )

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)`` (original coordinates)."""
        shift_x = bool(self.x_s.any())
        if not (shift_x or self.u_s.any()):
            return self.base.solve(x0, warm_start=warm_start)
        warm = None
        if warm_start is not None and self._shift_warm_start:
            warm = self._shift(warm_start, -1.0, shift_x)
        x0 = np.asarray(x0, dtype=float) - self.x_s if shift_x else x0
        return self._shift(self.base.solve(x0, warm_start=warm), 1.0, shift_x)


class AugmentedPredictor:
    """``F(x_k, u) + Gamma_d d``: the nominal one-period prediction plus the estimate's
    contribution (exact for a linear model); keeps the nominal part of the last call."""

    def __init__(self, nominal: PeriodPredictor, gamma_d: np.ndarray, gamma_u: np.ndarray) -> None:
        self.nominal = nominal
        self.gamma_d = np.asarray(gamma_d, dtype=float)
        self.gamma_u = np.asarray(gamma_u, dtype=float)
        self.d = np.zeros(self.gamma_d.shape[1])
        self.du_s = np.zeros(self.gamma_u.shape[1])
        self.last_nominal: np.ndarray | None = None

    def __call__(self, x0: np.ndarray, schedule: InputSchedule) -> np.ndarray:
        """Predicted ``x(h)`` ``(nx,)`` from ``x0`` under ``schedule`` plus the target shift
        ``du_s`` (held over the period) and the estimate."""
        self.last_nominal = self.nominal(x0, schedule) + self.gamma_u @ self.du_s
        return self.last_nominal + self.gamma_d @ self.d


class ShiftedInput:
    """``u(tau) + du`` of a schedule, ``du`` ``(nu,)`` constant."""

    def __init__(self, schedule: InputSchedule, du: np.ndarray) -> None:
        self.schedule = schedule
        self.du = np.asarray(du, dtype=float)

    def __call__(self, tau: float) -> np.ndarray:
        return self.schedule(tau) + self.du

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``u(taus[i]) + du`` ``(n, nu)``."""
        sample = getattr(self.schedule, "sample", None)
        if sample is not None:
            return sample(taus) + self.du
        return np.array([self.schedule(t) for t in np.asarray(taus, dtype=float)]) + self.du


class PlanPeriodMap:
    """:class:`rhc.estimation.LinearPeriodMap` with a fast path for the schedules the ideal
    and delayed modes apply: a linearly interpolated plan (:class:`rhc.controller.PlanInput`).

    ``F(x, u) = Phi x + H vec(U[:p])`` with ``H`` of the plan's node grid and offset
    (:meth:`~rhc.estimation.LinearPeriodMap.node_gain`), cached for the last grid: the solvers
    return their plans on one fixed grid, so each period costs one comparison of the grid's
    prefix (its raw bytes), or none when the plan's read-only ``t`` is the very array of the
    last hit, and one matrix-vector product instead of sampling the schedule.
    When every sample is on a node (``lq_exact``'s grid with the default ``prediction_steps``)
    ``H``'s blocks are the sampled form's, bit for bit; between nodes the interpolation
    weights are applied to ``H`` instead of to the samples (equal to rounding).
    """

    def __init__(self, exact: estimation.LinearPeriodMap) -> None:
        self.exact = exact
        self.phi = exact.phi
        self._offset = float("nan")
        self._prefix = b""  # the raw bytes of the grid's prefix: equal bytes, equal weights
        self._grid: np.ndarray | None = None  # the last read-only grid seen (same object: hit)
        self._m = 0
        self._whole = False
        self._h = np.zeros((exact.phi.shape[0], 0))
        self._p = 0

    def __call__(self, x0: np.ndarray, schedule: InputSchedule) -> np.ndarray:
        """``F(x0, u)`` ``(nx,)`` for ``x0`` (float64 ``(nx,)``) and a schedule."""
        forced = self.forced(schedule)
        if forced is None:
            return self.exact(x0, schedule)
        return self.phi @ x0 + forced

    def forced(self, schedule: InputSchedule) -> np.ndarray | None:
        """The input's part ``F(x, u) - Phi x = H vec(U[:p])`` ``(nx,)`` of a linearly
        interpolated plan's schedule, else None."""
        nodes = self.nodes(schedule)
        return None if nodes is None else nodes[0] @ nodes[1]

    def nodes(self, schedule: InputSchedule) -> tuple[np.ndarray, np.ndarray] | None:
        """``(H, vec(U[:p]))`` of a linearly interpolated plan's schedule (``H`` the same
        array while the grid is the same), else None."""
        if type(schedule) is not PlanInput or schedule.plan.u_interp != "linear":
            return None
        plan = schedule.plan
        t = plan.t
        if t is not self._grid or schedule.offset != self._offset:  # else lq_exact's one grid
            m = self._m
            hit = (
                schedule.offset == self._offset
                and (len(t) == m if self._whole else len(t) >= m)
                and t[:m].tobytes() == self._prefix
            )
            if not hit:
                self._h, m, self._whole = self.exact.node_gain(t, schedule.offset)
                self._prefix, self._m, self._offset = t[:m].tobytes(), m, schedule.offset
                self._p = self._h.shape[1] // self.exact.nu
            self._grid = None if t.flags.writeable else t
        return self._h, plan.u[: self._p].reshape(-1)


class OffsetFreeController:
    """A thesis mode with the disturbance estimate in its target and prediction.

    Per period: the estimator's measurement update with ``x_k``, the target of the estimate,
    the inner mode's ``decide``, the estimator's time update with the schedule applied.
    Extra per-period diagnostics: ``estimation_time`` (s: all of this wrapper's own work,
    the diagnostics included) and ``g_hat_<state>`` (the estimate's ``B_d d`` on each state
    it enters, in that state's derivative units).

    The per-period path is a handful of small matrix-vector products with matrices fixed at
    construction (the target map ``[x_s; u_s] = T d`` stacked, ``B_d``'s rows, the filter's
    gain); it allocates only their results and validates nothing it has not built itself.
    """

    def __init__(
        self,
        mode: str,
        inner: Controller,
        solver: ShiftedSolver,
        est_design: estimation.EstimatorDesign,
        predictor: PlanPeriodMap | AugmentedPredictor,
    ) -> None:
        self.mode = mode
        self.inner = inner
        self.period = inner.period
        self.solver = solver
        self.design = est_design
        self.predictor = predictor
        names = solver.ocp.model.state_names
        rows = [i for i in range(len(names)) if np.any(est_design.b_d[i] != 0.0)]
        self._keys = tuple(f"g_hat_{names[i]}" for i in rows)
        target = est_design.target
        # the estimator's update gives [x_s; u_s; g_hat rows] of the estimate in its product
        readout = np.vstack([target.x_of_d, target.u_of_d, est_design.b_d[rows]])
        self.estimator = est_design.make(readout)
        self._augmented = predictor if isinstance(predictor, AugmentedPredictor) else None
        # the ideal modes' filter takes the plan's forced response H vec(U) itself
        self._plan_map: PlanPeriodMap | None = None
        self._observer: estimation.AugmentedObserver | None = None
        if isinstance(predictor, PlanPeriodMap) and isinstance(
            self.estimator, estimation.AugmentedObserver
        ):
            self._plan_map, self._observer = predictor, self.estimator
        nx, nu, nd = solver.ocp.model.nx, solver.ocp.model.nu, self.estimator.nd
        first = self.estimator.estimate_start  # where step()'s d, x_s, u_s, g_hat rows are
        self._d = slice(first, first + nd)
        self._x_s = slice(first + nd, first + nd + nx)
        self._u_s = slice(first + nd + nx, first + nd + nx + nu)
        g_hat_start = first + nd + nx + nu
        self._g_hat_places = tuple((key, g_hat_start + i) for i, key in enumerate(self._keys))

    def reset(self) -> None:
        """Forget all plans and the estimate (start of a run)."""
        self.inner.reset()
        self.estimator.reset()
        self.solver.set_target(
            np.zeros(self.solver.ocp.model.nx), np.zeros(self.solver.ocp.model.nu)
        )

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Estimate, retarget, decide with the inner mode, propagate the estimate."""
        start = time.perf_counter()
        # a float64 array (the runner's state) is used as it is: no conversion call
        if type(x) is not np.ndarray or x.dtype is not _FLOAT64:
            x = np.asarray(x, dtype=float)
        out = self.estimator.step(x)  # [...; d; x_s; u_s; g_hat rows]
        u_s = out[self._u_s]
        augmented = self._augmented
        if augmented is not None:
            du_s = u_s - self.solver.u_s
            augmented.d = out[self._d]
            augmented.du_s = du_s
            augmented.last_nominal = None
        self.solver.set_target(out[self._x_s], u_s)
        busy = time.perf_counter() - start
        decision = self.inner.decide(k, t, x)
        start = time.perf_counter()
        schedule = decision.schedule
        x_nom = None
        if augmented is not None:
            if du_s.any():
                schedule = ShiftedInput(schedule, du_s)
            x_nom = augmented.last_nominal
            if x_nom is None:
                x_nom = augmented.nominal(x, schedule)
        else:
            plan_map, observer = self._plan_map, self._observer
            nodes = None
            if plan_map is not None and observer is not None:
                nodes = plan_map.nodes(schedule)
                if nodes is not None:  # the filter takes H vec(U): no prediction of its own
                    observer.propagate_input(*nodes)
            if nodes is None:
                x_nom = self.predictor(x, schedule)
        if x_nom is not None:
            self.estimator.propagate(x, x_nom)
        info = decision.info
        if type(info) is not dict:  # the thesis modes hand a fresh dict per decision
            info = dict(info)
        for key, index in self._g_hat_places:
            info[key] = out.item(index)
        info["estimation_time"] = busy + (time.perf_counter() - start)
        if schedule is decision.schedule and info is decision.info:
            return decision
        return ControlDecision(
            schedule,
            decision.solve_status,
            decision.solve_time,
            decision.fallback,
            decision.deadline_missed,
            info,
        )


def split_mode(mode: str) -> tuple[str, bool]:
    """``("corrected", True)`` for ``"corrected+observer"``, ``(mode, False)`` otherwise."""
    if mode.endswith(SUFFIX):
        return mode[: -len(SUFFIX)], True
    return mode, False


def design_for(
    solver: OCPSolver, period: float, settings: estimation.EstimatorSettings
) -> estimation.EstimatorDesign:
    """The estimator design for a solver's OCP: its model linearised at the origin (exact for
    the linear models these modes accept) and its weights.

    Raises:
        ValueError: the model is not linear, the OCP has an input box (a shifted target would
            move the box), or the design fails (:class:`rhc.estimation.EstimatorError`).
    """
    ocp = solver.ocp
    if not ocp.model.is_linear:
        raise ValueError(
            f"the observer modes need a linear nominal model; {ocp.model.name!r} is nonlinear"
        )
    if ocp.has_input_bounds:
        raise ValueError(
            "the observer modes need an OCP without an input box (the target u_s would move it)"
        )
    a, b = ocp.model.linearize_origin()
    return estimation.design(a, b, ocp.Q, ocp.R, period, settings)


def needs_nonlinear_path(ocp: OCP) -> bool:
    """Whether the observer modes of ``ocp`` take :mod:`rhc.offset_free_nl` (a nonlinear model or
    an input box) rather than the shifted coordinates of this module."""
    return not ocp.model.is_linear or ocp.has_input_bounds


def check_design(
    model: NominalModel,
    boxed: bool,
    modes: Sequence[str],
    q: np.ndarray,
    r: np.ndarray,
    period: float,
    settings: estimation.EstimatorSettings,
) -> None:
    """Design-time check of the observer ``modes`` for ``model`` (with an input box when
    ``boxed``), weights ``q``, ``r`` and the period (what a scenario file is checked for).

    Raises:
        EstimatorError: the design fails (field of ``settings``), or a mode is not supported
            for this model (field ``""``, the mode named).
    """
    if model.is_linear and not boxed:
        a, b = model.linearize_origin()
        estimation.design(a, b, q, r, period, settings)
        return
    from rhc.offset_free_nl import check_nonlinear_settings, check_operating_point

    for mode in modes:
        check_nonlinear_settings(mode, settings)
    check_operating_point(model.f, model.linearize, period)


def make_offset_free(
    settings: ControllerSettings,
    solver: OCPSolver,
    estimator: estimation.EstimatorSettings | None,
) -> Controller:
    """The ``<mode>+observer`` controller of ``settings.mode`` (see the module docstring); for a
    nonlinear model or an OCP with an input box the one of
    :func:`rhc.offset_free_nl.make_nonlinear_offset_free`.

    Raises:
        ValueError: see :func:`design_for` and
            :func:`rhc.offset_free_nl.make_nonlinear_offset_free`.
    """
    from rhc.controller import PredictAheadController, make_controller

    base, observed = split_mode(settings.mode)
    if not observed:
        raise ValueError(f"mode {settings.mode!r} is not an observer mode (…{SUFFIX})")
    if needs_nonlinear_path(solver.ocp):
        from rhc.offset_free_nl import make_nonlinear_offset_free

        return make_nonlinear_offset_free(
            settings, solver, estimator or estimation.EstimatorSettings()
        )
    est_design = design_for(solver, settings.period, estimator or estimation.EstimatorSettings())
    shifted = ShiftedSolver(solver)
    inner = make_controller(dataclasses.replace(settings, mode=base), shifted)
    if isinstance(inner, PredictAheadController):
        a, b = solver.ocp.model.linearize_origin()
        gamma_u = estimation.discretize(a, b, settings.period)[1]
        predictor: PlanPeriodMap | AugmentedPredictor = AugmentedPredictor(
            inner.predictor, est_design.gamma_d, gamma_u
        )
        inner.predictor = predictor
    else:
        a, b = solver.ocp.model.linearize_origin()
        predictor = PlanPeriodMap(
            estimation.LinearPeriodMap(a, b, settings.period, settings.prediction_steps)
        )
    return OffsetFreeController(settings.mode, inner, shifted, est_design, predictor)
