"""Offset-free controller modes: ``<mode>+observer`` for every thesis mode.

Each period the disturbance estimate ``d_k`` (:mod:`rhc.estimation`) enters

* the **target**: ``(x_s, u_s)`` with ``A x_s + B u_s + B_d d_k = 0`` (least weighted);
* the **prediction**: the OCP is ``x' = A x + B u + B_d d_k``; for the linear model it is the
  unchanged OCP in the coordinates ``dx = x - x_s``, ``du = u - u_s``, so every existing solver
  solves it unchanged (:class:`ShiftedSolver`), and the predict-ahead modes' one-period
  prediction is ``F(x_k, u) + Gamma_d d_k`` (:class:`AugmentedPredictor`), which the
  neighbouring-extremal correction of ``corrected+observer`` then measures its ``dx0`` against.

The inner controller is the thesis mode itself (:func:`rhc.controller.make_controller`), so
timing, deadlines and fallbacks are exactly the thesis's. ``docs/methods.md`` ("Offset-free
RHC") states how this composes with Algorithm 1.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from rhc import estimation
from rhc.controller import (
    ControlDecision,
    Controller,
    ControllerSettings,
    InputSchedule,
    PeriodPredictor,
)
from rhc.plan import Plan
from rhc.solvers.base import OCPSolver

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

    def set_target(self, x_s: np.ndarray, u_s: np.ndarray) -> None:
        """The target ``x_s`` ``(nx,)``, ``u_s`` ``(nu,)`` of the next solves."""
        self.x_s = np.asarray(x_s, dtype=float).copy()
        self.u_s = np.asarray(u_s, dtype=float).copy()

    def _shift(self, plan: Plan, sign: float) -> Plan:
        return dataclasses.replace(plan, x=plan.x + sign * self.x_s, u=plan.u + sign * self.u_s)

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)`` (original coordinates)."""
        if not (self.x_s.any() or self.u_s.any()):
            return self.base.solve(x0, warm_start=warm_start)
        warm = None if warm_start is None else self._shift(warm_start, -1.0)
        x0 = np.asarray(x0, dtype=float) - self.x_s
        return self._shift(self.base.solve(x0, warm_start=warm), 1.0)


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


class OffsetFreeController:
    """A thesis mode with the disturbance estimate in its target and prediction.

    Per period: the estimator's measurement update with ``x_k``, the target of the estimate,
    the inner mode's ``decide``, the estimator's time update with the schedule applied.
    Extra per-period diagnostics: ``estimation_time`` (s) and ``g_hat_<state>`` (the
    estimate's ``B_d d`` on each state it enters, in that state's derivative units).
    """

    def __init__(
        self,
        mode: str,
        inner: Controller,
        solver: ShiftedSolver,
        est_design: estimation.EstimatorDesign,
        predictor: estimation.LinearPeriodMap | AugmentedPredictor,
    ) -> None:
        self.mode = mode
        self.inner = inner
        self.period = inner.period
        self.solver = solver
        self.design = est_design
        self.estimator = est_design.make()
        self.predictor = predictor
        names = solver.ocp.model.state_names
        self._rows = [i for i in range(len(names)) if np.any(est_design.b_d[i] != 0.0)]
        self._keys = [f"g_hat_{names[i]}" for i in self._rows]

    def reset(self) -> None:
        """Forget all plans and the estimate (start of a run)."""
        self.inner.reset()
        self.estimator.reset()
        self.solver.set_target(
            np.zeros(self.solver.ocp.model.nx), np.zeros(self.solver.ocp.model.nu)
        )

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Estimate, retarget, decide with the inner mode, propagate the estimate."""
        x = np.asarray(x, dtype=float)
        start = time.perf_counter()
        d = self.estimator.update(x)
        x_s, u_s = self.design.target(d)
        du_s = u_s - self.solver.u_s
        self.solver.set_target(x_s, u_s)
        predictor = self.predictor
        augmented = predictor if isinstance(predictor, AugmentedPredictor) else None
        if augmented is not None:
            augmented.d = d
            augmented.du_s = du_s
            augmented.last_nominal = None
        busy = time.perf_counter() - start
        decision = self.inner.decide(k, t, x)
        start = time.perf_counter()
        if augmented is not None and du_s.any():
            decision = dataclasses.replace(decision, schedule=ShiftedInput(decision.schedule, du_s))
        x_nom = augmented.last_nominal if augmented is not None else None
        if x_nom is None:
            nominal: PeriodPredictor = augmented.nominal if augmented is not None else predictor
            x_nom = nominal(x, decision.schedule)
        self.estimator.propagate(x, x_nom)
        busy += time.perf_counter() - start
        info = dict(decision.info)
        info["estimation_time"] = busy
        g_hat = self.design.b_d @ d
        for key, i in zip(self._keys, self._rows, strict=True):
            info[key] = float(g_hat[i])
        return dataclasses.replace(decision, info=info)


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


def make_offset_free(
    settings: ControllerSettings,
    solver: OCPSolver,
    estimator: estimation.EstimatorSettings | None,
) -> OffsetFreeController:
    """The ``<mode>+observer`` controller of ``settings.mode`` (see the module docstring).

    Raises:
        ValueError: see :func:`design_for`.
    """
    from rhc.controller import PredictAheadController, make_controller

    base, observed = split_mode(settings.mode)
    if not observed:
        raise ValueError(f"mode {settings.mode!r} is not an observer mode (…{SUFFIX})")
    est_design = design_for(solver, settings.period, estimator or estimation.EstimatorSettings())
    shifted = ShiftedSolver(solver)
    inner = make_controller(dataclasses.replace(settings, mode=base), shifted)
    if isinstance(inner, PredictAheadController):
        a, b = solver.ocp.model.linearize_origin()
        gamma_u = estimation.discretize(a, b, settings.period)[1]
        predictor: estimation.LinearPeriodMap | AugmentedPredictor = AugmentedPredictor(
            inner.predictor, est_design.gamma_d, gamma_u
        )
        inner.predictor = predictor
    else:
        a, b = solver.ocp.model.linearize_origin()
        predictor = estimation.LinearPeriodMap(a, b, settings.period, settings.prediction_steps)
    return OffsetFreeController(settings.mode, inner, shifted, est_design, predictor)
