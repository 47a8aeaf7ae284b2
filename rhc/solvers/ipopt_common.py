"""IPOPT settings and return-status mapping shared by the CasADi-based solvers."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from rhc.plan import SolveStatus

_OPTIMAL = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_INFEASIBLE = {"Infeasible_Problem_Detected", "Restoration_Failed", "Not_Enough_Degrees_Of_Freedom"}
_MAX_ITER = {"Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded"}


def ipopt_options(max_iter: int, tol: float) -> dict[str, Any]:
    """``nlpsol`` options: silent IPOPT (no banner, no timing print), given limits."""
    return {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": int(max_iter),
        "ipopt.tol": float(tol),
        "error_on_fail": False,
        "expand": True,
    }


def ipopt_status(stats: Mapping) -> tuple[SolveStatus, str]:
    """Map ``nlpsol.stats()`` to a :class:`SolveStatus` and a message with IPOPT's own words."""
    ret = str(stats.get("return_status", "unknown"))
    iters = stats.get("iter_count", "?")
    text = f"{ret} after {iters} iterations"
    if ret in _OPTIMAL and bool(stats.get("success", True)):
        return SolveStatus.OPTIMAL, text
    if ret in _INFEASIBLE:
        return SolveStatus.INFEASIBLE, text
    if ret in _MAX_ITER:
        return SolveStatus.MAX_ITER, text
    return SolveStatus.FAILED, text
