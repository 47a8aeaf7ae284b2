"""The solver contract shared by every OCP method.

A solver is constructed once from an :class:`~rhc.ocp.OCP` (building its CasADi
functions / QP structure at that point) and then :meth:`OCPSolver.solve` is
called many times; a solve only sets the initial state and warm start. A solve
never raises on non-convergence: it returns a :class:`~rhc.plan.Plan` whose
``status`` tells what happened.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from rhc.ocp import OCP
from rhc.plan import Plan


@runtime_checkable
class OCPSolver(Protocol):
    """Solves one fixed OCP from varying initial states."""

    ocp: OCP
    name: str

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from initial state ``x0`` ``(nx,)``; ``warm_start`` is a previous plan."""
        ...
