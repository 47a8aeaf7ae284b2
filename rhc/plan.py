"""The one result type every OCP solver returns.

A :class:`Plan` is immutable: a trajectory on a time grid relative to the
plan's own start (``t[0] = 0``), the solver's status and its wall time. Solvers
never raise on non-convergence; they return a plan whose ``status`` says why.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from rhc.arrays import readonly_copy


class SolveStatus(StrEnum):
    """Outcome of a solve. ``OPTIMAL`` and ``ITERATE`` count as success (a plan to apply)."""

    OPTIMAL = "optimal"
    """The solver's convergence test passed."""
    ITERATE = "iterate"
    """A usable iterate of a method that stops before convergence by design (one SQP step
    of real-time iteration): it holds the constraints the step keeps (for ``"rti"`` the box
    and the linear rows at the nodes) but is not shown optimal; the plan's ``multipliers``
    say how far it moved (``"rti"``: ``step_norm``)."""
    MAX_ITER = "max_iter"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


@dataclass(frozen=True)
class Plan:
    """An open-loop trajectory computed by a solver.

    Attributes:
        t: Times ``(K,)`` in s, relative to the plan start, ``t[0] = 0``, ``t[-1] = T``.
        x: States ``(K, nx)`` on ``t``.
        u: Inputs ``(K, nu)`` on ``t``.
        lam: Costates ``(K, nx)`` on ``t`` (``lambda = dJ/dx`` convention, ``H = L + lam'f``),
            or None when the method does not give them.
        cost: Objective value ``int (x'Qx + u'Ru) + x(T)'Px``.
        status: Solver outcome.
        message: Human-readable detail (solver's own return status, reason of failure).
        solve_time: Wall-clock time of the solve in s.
        solver: Name of the method that produced the plan.
        u_interp: ``"linear"`` (inputs piecewise linear between grid points) or ``"zoh"``
            (``u[i]`` held on ``[t[i], t[i+1])``).
        multipliers: Extra named values (e.g. terminal-constraint multiplier ``nu``).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    lam: np.ndarray | None
    cost: float
    status: SolveStatus
    message: str
    solve_time: float
    solver: str
    u_interp: str = "linear"
    multipliers: dict | None = None

    def __post_init__(self) -> None:
        for name in ("t", "x", "u", "lam"):
            object.__setattr__(self, name, readonly_copy(getattr(self, name)))
        if self.u_interp not in ("linear", "zoh"):
            raise ValueError(f"Plan.u_interp must be 'linear' or 'zoh', got {self.u_interp!r}")

    @classmethod
    def _trusted(
        cls,
        t: np.ndarray,
        x: np.ndarray,
        u: np.ndarray,
        lam: np.ndarray | None,
        cost: float,
        status: SolveStatus,
        message: str,
        solve_time: float,
        solver: str,
        u_interp: str = "linear",
        multipliers: dict | None = None,
    ) -> Plan:
        """A plan from arrays a solver guarantees to be float64 and read-only, with no
        writable alias anywhere (e.g. read-only views of one fresh, read-only array), and a
        valid ``u_interp``: the copies and checks of ``__post_init__`` are skipped.

        Internal to the solvers of this package; the result is indistinguishable from
        ``Plan(...)`` with the same arguments (same fields, same values, read-only arrays).
        """
        plan = object.__new__(cls)
        plan.__dict__.update(
            t=t,
            x=x,
            u=u,
            lam=lam,
            cost=cost,
            status=status,
            message=message,
            solve_time=solve_time,
            solver=solver,
            u_interp=u_interp,
            multipliers=multipliers,
        )
        return plan

    @property
    def success(self) -> bool:
        """True when the plan is to be applied: an optimum or a usable iterate."""
        return self.status is SolveStatus.OPTIMAL or self.status is SolveStatus.ITERATE

    @property
    def horizon(self) -> float:
        """Length of the plan in s."""
        return float(self.t[-1])

    def u_at(self, tau: float) -> np.ndarray:
        """Input ``(nu,)`` at plan time ``tau`` (clamped to ``[0, T]``)."""
        tau = float(np.clip(tau, self.t[0], self.t[-1]))
        if self.u_interp == "zoh":
            i = int(np.searchsorted(self.t, tau, side="right")) - 1
            return np.array(self.u[min(max(i, 0), len(self.t) - 1)])
        return np.array([np.interp(tau, self.t, col) for col in self.u.T])

    def x_at(self, tau: float) -> np.ndarray:
        """State ``(nx,)`` at plan time ``tau`` by linear interpolation (clamped)."""
        tau = float(np.clip(tau, self.t[0], self.t[-1]))
        return np.array([np.interp(tau, self.t, col) for col in self.x.T])

    def lam_at(self, tau: float) -> np.ndarray:
        """Costate ``(nx,)`` at plan time ``tau``; raises if the plan has none."""
        if self.lam is None:
            raise ValueError(f"plan from solver {self.solver!r} carries no costates")
        tau = float(np.clip(tau, self.t[0], self.t[-1]))
        return np.array([np.interp(tau, self.t, col) for col in self.lam.T])

    def tail(self, offset: float) -> Plan:
        """The remainder of this plan from plan time ``offset``, re-based so it starts at 0.

        Used as the fallback when a newer solve fails or misses its deadline. The tail
        beyond the end holds the last input.
        """
        keep = self.t > offset + 1e-12
        t_new = np.concatenate([[offset], self.t[keep]]) - offset
        u_new = np.vstack([self.u_at(offset), self.u[keep]])
        x_new = np.vstack([self.x_at(offset), self.x[keep]])
        lam_new = None if self.lam is None else np.vstack([self.lam_at(offset), self.lam[keep]])
        if len(t_new) == 1:  # offset past the end: hold the last sample
            t_new = np.array([0.0, 1e-9])
            u_new = np.vstack([u_new, u_new])
            x_new = np.vstack([x_new, x_new])
            lam_new = None if lam_new is None else np.vstack([lam_new, lam_new])
        return replace(self, t=t_new, x=x_new, u=u_new, lam=lam_new, solver=self.solver + "+tail")


def failed_plan(
    nx: int,
    nu: int,
    horizon: float,
    solver: str,
    message: str,
    solve_time: float = 0.0,
    status: SolveStatus = SolveStatus.FAILED,
) -> Plan:
    """A plan that carries only a failure: zero input, NaN states, infinite cost."""
    t = np.array([0.0, horizon])
    return Plan(
        t=t,
        x=np.full((2, nx), np.nan),
        u=np.zeros((2, nu)),
        lam=None,
        cost=float("inf"),
        status=status,
        message=message,
        solve_time=solve_time,
        solver=solver,
    )
