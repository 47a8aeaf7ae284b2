"""Ideal timing around any planner: the building block of external controller modes.

:class:`PlanController` satisfies :class:`rhc.controller.Controller` for any object with the
:class:`rhc.solvers.base.OCPSolver` contract (``solve(x0, warm_start) -> Plan``, never raising):
at ``t_k`` it plans from the measured ``x_k`` and applies ``u*(0..h)`` at once (the ``ideal``
timing: zero computation time, no deadline), the wall time of the solve logged as the period's
``solve_time``. A failed solve falls back to the previous plan's tail (``u = 0`` before the
first plan), as the thesis modes do.

:class:`HeldInput` is the fast ``act`` of a plan whose inputs are held piecewise constant
(``u_interp = "zoh"``): the piece that starts within :data:`HOLD_TOLERANCE` of a physics step's
start time applies from that step on, so plan knots ``k * t_step`` and step times ``i * dt``
that are equal in exact arithmetic but differ in the last bit (``30 * 0.01 < 3 * 0.1``) agree.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import numpy as np

from rhc.controller import ControlDecision, InputSchedule, PlanInput, ZeroInput
from rhc.plan import Plan
from rhc.solvers.base import OCPSolver

HOLD_TOLERANCE = 1e-9
"""s: an input knot this close after a step's start time counts as at it."""

PlanInfo = Callable[[Plan], Mapping[str, float]]
"""Per-period diagnostics of a plan (floats), logged in the run's ``info`` columns."""


class HeldInput:
    """``u(tau) = u[i]`` of a zero-order-hold plan, ``t[i] <= offset + tau (+ tolerance)``.

    Args:
        plan: A plan with ``u_interp = "zoh"`` (``u[i]`` held on ``[t[i], t[i+1])``).
        offset: Plan time in s of this schedule's ``tau = 0``.
    """

    def __init__(self, plan: Plan, offset: float = 0.0) -> None:
        if plan.u_interp != "zoh":
            raise ValueError(f"HeldInput needs a zoh plan, got u_interp {plan.u_interp!r}")
        self.plan = plan
        self.offset = float(offset)

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``u(taus[i])`` ``(n, nu)`` for ``taus`` ``(n,)`` in s since the period start."""
        s = self.offset + np.asarray(taus, dtype=float).reshape(-1) + HOLD_TOLERANCE
        i = np.searchsorted(self.plan.t, s, side="right") - 1
        i = np.clip(i, 0, len(self.plan.t) - 1)
        return np.array(self.plan.u[i], dtype=float)

    def __call__(self, tau: float) -> np.ndarray:
        """``u(tau)`` ``(nu,)``."""
        return self.sample(np.array([tau]))[0]


def plan_schedule(plan: Plan, offset: float = 0.0) -> InputSchedule:
    """The schedule applying ``plan`` from plan time ``offset`` on."""
    if plan.u_interp == "zoh":
        return HeldInput(plan, offset)
    return PlanInput(plan, offset)


class PlanController:
    """``ideal`` timing around ``solver``, labelled ``mode`` (an external controller mode).

    Args:
        mode: The mode's name (the run logs carry it).
        period: Control period ``h`` in s (> 0, shorter than the solver's horizon).
        solver: Any object with the ``OCPSolver`` contract.
        warm_start: Pass the last successful plan to the solver as a warm start.
        info: Optional per-plan diagnostics for the period's ``info`` columns.
    """

    def __init__(
        self,
        mode: str,
        period: float,
        solver: OCPSolver,
        *,
        warm_start: bool = True,
        info: PlanInfo | None = None,
    ) -> None:
        horizon = float(solver.ocp.horizon)
        if not 0 < period < horizon:
            raise ValueError(
                f"period h = {period} s must be > 0 and shorter than the horizon T = {horizon} s"
            )
        self.mode = mode
        self.period = float(period)
        self.solver = solver
        self.warm_start = warm_start
        self._info = info
        self._nu = solver.ocp.model.nu
        self._applied: tuple[Plan, float] | None = None
        self._last: Plan | None = None

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        self._applied = None
        self._last = None

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Plan from the measured ``x (nx,)`` at ``t`` and apply ``u*(0..h)`` at once."""
        warm = self._last if self.warm_start else None
        start = time.perf_counter()
        plan = self.solver.solve(np.asarray(x, dtype=float), warm_start=warm)
        elapsed = time.perf_counter() - start
        info = {} if self._info is None else {k_: float(v) for k_, v in self._info(plan).items()}
        if plan.success:
            self._last = plan
            self._applied = (plan, t)
            return ControlDecision(plan_schedule(plan), plan.status.value, elapsed, None, info=info)
        if self._applied is None:
            fallback: InputSchedule = ZeroInput(self._nu)
        else:
            applied, t_start = self._applied
            fallback = plan_schedule(applied, t - t_start)
        reason = f"solve failed: {plan.status.value}: {plan.message}"
        return ControlDecision(fallback, plan.status.value, elapsed, reason, info=info)
