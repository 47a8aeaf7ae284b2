"""The solver contract shared by every OCP method.

A solver is constructed once from an :class:`~rhc.ocp.OCP` (building its CasADi
functions / QP structure at that point) and then :meth:`OCPSolver.solve` is
called many times; a solve only sets the initial state and warm start. A solve
never raises on non-convergence: it returns a :class:`~rhc.plan.Plan` whose
``status`` tells what happened.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

import numpy as np

from rhc.ocp import OCP
from rhc.plan import Plan, failed_plan


@runtime_checkable
class OCPSolver(Protocol):
    """Solves one fixed OCP from varying initial states.

    A solver may also set ``uses_warm_start = False`` (a class attribute) when its solve
    ignores ``warm_start``: wrappers then skip preparing one (absent means True).
    """

    ocp: OCP
    name: str

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from initial state ``x0`` ``(nx,)``; ``warm_start`` is a previous plan."""
        ...


class TimedOCPSolver(OCPSolver, Protocol):
    """An :class:`OCPSolver` of OCPs with a time-varying reference (``honours_reference``):
    its solve also takes the plan's absolute start time ``t0`` (s, the reference's clock)."""

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None, t0: float = 0.0) -> Plan:
        """Solve from ``x0`` ``(nx,)`` at absolute time ``t0``; ``warm_start`` as above."""
        ...


def checked_initial_state(
    x0: np.ndarray, ocp: OCP, solver: str, start: float
) -> tuple[np.ndarray, Plan | None]:
    """Validate a solve's initial state.

    Args:
        x0: Initial state, any array-like of ``nx`` numbers.
        ocp: The solver's problem (for ``nx``, ``nu`` and the horizon).
        solver: Solver name, for the failure message.
        start: ``time.perf_counter()`` at the start of the solve (the failure's wall time).

    Returns:
        ``(x0 as a float (nx,) array, None)``, or ``(x0, failed plan)`` when ``x0`` is not finite
        (a solve never raises on a bad numerical input).

    Raises:
        ValueError: ``x0`` has the wrong shape (a programming error, not a numerical failure).
    """
    nx, nu = ocp.model.nx, ocp.model.nu
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    if x0.shape != (nx,):
        raise ValueError(f"x0 must have shape ({nx},), got {x0.shape}")
    if not np.all(np.isfinite(x0)):
        elapsed = time.perf_counter() - start
        message = f"non-finite initial state {x0}"
        return x0, failed_plan(nx, nu, ocp.horizon, solver, message, elapsed)
    return x0, None
