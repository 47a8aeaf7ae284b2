"""The nonlinear-MPC controller modes: ``rti`` and ``advanced_step``.

Both are built around the scenario's OCP with the shooting discretisation of its solver (the
``"nmpc"`` solver's ``n_intervals`` and ``rk4_substeps`` when that is the scenario's solver,
so that every mode solves the same NLP), and follow the timing contract of
:mod:`rhc.controller`:

* ``rti`` (real-time iteration): the preparation phase for the period starting at ``t_k`` runs
  during the previous period (linearisation at the previous plan shifted by ``h``,
  condensing, QP set-up); at ``t_k`` only the feedback phase runs with the measured ``x_k``
  and its input is applied at once. Its ``solve_time`` is the feedback phase (the only
  computation between measuring and applying), ``info["preparation_time"]`` the
  preparation; with ``delay_source = "measured"`` a preparation longer than ``h`` is a
  missed deadline (the previous plan's tail is applied at the next period). The first
  period starts from RTI iterated to convergence at the measured state (its time is that
  period's ``preparation_time``), the converged initial guess RTI schemes assume.
* ``advanced_step``: like ``unmodified``, at ``t_k`` the state ``x_{k+1}`` is predicted and the
  NLP solved from the prediction (with its KKT sensitivity) during ``[t_k, t_{k+1}]``; at
  ``t_{k+1}`` the plan is corrected to the measured state by the sensitivity
  (:class:`rhc.solvers.nmpc.AdvancedStepNMPC`) and applied. ``solve_time`` is the IPOPT solve;
  ``info["correction_time"]`` the on-line update, ``info["sweep_time"]`` the sensitivity.
  First period: ``u = 0``.

A time-varying reference of the OCP is evaluated at the absolute plan start (``t_k`` for
``rti``, ``t_{k+1}`` for the predicted plans).
"""

from __future__ import annotations

import time

import numpy as np

from rhc.controller import (
    NMPC_MODES,
    ControlDecision,
    ControllerSettings,
    InputSchedule,
    NominalPredictor,
    PlanInput,
    ZeroInput,
    _Applied,
    _BaseController,
    _failure_reason,
    _nan_info,
)
from rhc.plan import Plan
from rhc.solvers.base import OCPSolver
from rhc.solvers.nmpc import AdvancedStepNMPC, NMPCSettings
from rhc.solvers.rti import RTISettings, RTISolver

__all__ = ["NMPC_MODES", "AdvancedStepController", "RTIController"]

INIT_ITERATIONS = 50
"""Most RTI steps of the first period's initialisation (``rti``)."""
INIT_TOL = 1e-8
"""Input change (model units) below which the initialisation counts as converged."""


def _discretisation(solver: OCPSolver) -> tuple[int, int]:
    """``(n_intervals, rk4_substeps)`` of the scenario's solver when it is a shooting solver,
    else the defaults of :class:`NMPCSettings`."""
    settings = getattr(solver, "settings", None)
    if isinstance(settings, NMPCSettings | RTISettings):
        return settings.n_intervals, settings.rk4_substeps
    default = NMPCSettings()
    return default.n_intervals, default.rk4_substeps


class RTIController(_BaseController):
    """``rti``: feedback at ``t_k``, preparation for ``t_{k+1}`` right after it."""

    def __init__(self, settings: ControllerSettings, solver: OCPSolver) -> None:
        super().__init__(settings, solver)
        n, substeps = _discretisation(solver)
        self.rti = RTISolver(
            solver.ocp,
            RTISettings(n_intervals=n, rk4_substeps=substeps, warm_start_shift=self.period),
        )
        self._prepared = False
        self._late = False

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        super().reset()
        self._prepared = False
        self._late = False

    def _initialise(self, x: np.ndarray, t: float) -> None:
        """First period: RTI iterated at the measured ``x`` (no shift) until the input step is
        below ``INIT_TOL`` or ``INIT_ITERATIONS`` steps, then prepared at that plan -- the
        converged start every RTI scheme assumes."""
        plan = None
        for _ in range(INIT_ITERATIONS):
            self.rti.prepare(plan, t, x_guess=x, shift=0.0)
            new = self.rti.feedback(x)
            if not new.success:
                break
            done = plan is not None and float(np.max(np.abs(new.u - plan.u))) < INIT_TOL
            plan = new
            if done:
                break
        self.rti.prepare(plan, t, x_guess=x, shift=0.0)

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Feedback at the measured ``x (nx,)``, then prepare the next period."""
        x = np.asarray(x, dtype=float).reshape(self.nx)
        info = _nan_info()
        first_prep = 0.0
        if not self._prepared:
            start = time.perf_counter()
            self._initialise(x, t)
            first_prep = time.perf_counter() - start
        if self._late:
            plan, schedule, reason, missed = None, self._fallback(t), "deadline missed", True
            elapsed = float("nan")
        else:
            plan = self.rti.feedback(x)
            elapsed = plan.solve_time
            missed = False
            if plan.success:
                self._applied = _Applied(plan, t)
                self._last_plan = plan
                schedule, reason = PlanInput(plan), None
            else:
                schedule, reason = self._fallback(t), _failure_reason(plan)
        info["feedback_time"] = elapsed
        start = time.perf_counter()
        self.rti.prepare(self._last_plan, t + self.period, x_guess=x)
        prep = time.perf_counter() - start
        self._prepared = True
        info["preparation_time"] = prep + first_prep
        self._late = self.settings.delay_source == "measured" and prep > self.period
        status = "none" if plan is None else plan.status.value
        return ControlDecision(schedule, status, elapsed, reason, missed, info)


class AdvancedStepController(_BaseController):
    """``advanced_step``: solve at the predicted next state, correct by the sensitivity."""

    def __init__(self, settings: ControllerSettings, solver: OCPSolver) -> None:
        super().__init__(settings, solver)
        base = getattr(solver, "settings", None)
        if isinstance(base, NMPCSettings):
            nmpc_settings = base
        else:
            n, substeps = _discretisation(solver)
            nmpc_settings = NMPCSettings(n_intervals=n, rk4_substeps=substeps)
        if nmpc_settings.warm_start_shift != self.period:
            nmpc_settings = NMPCSettings(
                **{**nmpc_settings.__dict__, "warm_start_shift": float(self.period)}
            )
        self.asn = AdvancedStepNMPC(solver.ocp, nmpc_settings)
        self.predictor = NominalPredictor(
            solver.ocp.model.f, self.period, settings.prediction_steps
        )
        self._pending: tuple[Plan, bool] | None = None

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        super().reset()
        self._pending = None

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Correct and apply last period's plan, predict ``x(t + h)``, solve from it."""
        x = np.asarray(x, dtype=float).reshape(self.nx)
        info = _nan_info()
        pending, missed = self._pending, False
        schedule: InputSchedule
        if pending is None:
            schedule, reason = ZeroInput(self.nu), "first period: u = 0"
        elif pending[1]:
            schedule, reason, missed = self._fallback(t), "deadline missed", True
        elif not pending[0].success:
            schedule, reason = self._fallback(t), _failure_reason(pending[0])
        else:
            corrected = self.asn.update(x)
            info["correction_time"] = corrected.solve_time
            info["dx0_norm"] = float(np.linalg.norm(x - pending[0].x[0]))
            info["du_max"] = float(np.max(np.abs(corrected.u - pending[0].u)))
            self._applied = _Applied(corrected, t)
            schedule, reason = PlanInput(corrected), None
        start = time.perf_counter()
        x_pred = self.predictor(x, schedule)
        info["prediction_time"] = time.perf_counter() - start
        warm = self._last_plan if self.settings.warm_start else None
        start = time.perf_counter()
        plan = self.asn.prepare(x_pred, warm, t + self.period)
        busy = time.perf_counter() - start
        info["sweep_time"] = self.asn.sensitivity_time if plan.success else float("nan")
        if plan.success:
            self._last_plan = plan
        late = self.settings.delay_source == "measured" and busy > self.period
        self._pending = (plan, late)
        return ControlDecision(schedule, plan.status.value, plan.solve_time, reason, missed, info)
