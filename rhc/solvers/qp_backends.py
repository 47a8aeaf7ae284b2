"""Dense QP backends with a fixed structure, built once and solved with new right-hand sides.

The problem is ``min 0.5 c'Hc`` s.t. ``A_eq c = b`` (the first ``n_eq`` rows of ``A``, the
right-hand side changes per solve) and ``lb <= A_in c <= ub`` (the remaining rows, fixed
bounds; ``+-inf`` allowed). Each backend returns a :class:`QPResult`; a solve never raises.

* ``"daqp"``: DAQP dual active-set solver, one workspace set up once; a warm start gives the
  initial active set (the rows a previous solution has at a bound).
* ``"osqp"``: OSQP (ADMM) with solution polishing, set up once; warm-started primally.
* ``"qpoases"``: qpOASES through CasADi ``conic``; warm-started primally.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import casadi as ca
import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from rhc.plan import SolveStatus

BIG = 1e30
"""Finite stand-in for an infinite bound (DAQP's own infinity)."""
ACTIVE_TOL = 1e-7
"""A warm-start row counts as active when within this distance of its bound."""


@dataclass(frozen=True)
class QPResult:
    """Solution ``x`` ``(n,)`` (NaN on failure), outcome and the backend's own words."""

    x: np.ndarray
    status: SolveStatus
    message: str
    iterations: int


class QPBackend(Protocol):
    """A QP with fixed matrices; ``solve`` sets the equality right-hand side."""

    def solve(self, b_eq: np.ndarray, warm: np.ndarray | None = None) -> QPResult:
        """Solve with ``A_eq c = b_eq``; ``warm`` is a primal guess ``(n,)`` or None."""
        ...


class DaqpBackend:
    """DAQP workspace built once (dense)."""

    _FLAGS = {
        1: "optimal",
        2: "soft optimal",
        -1: "infeasible",
        -2: "cycling",
        -3: "unbounded",
        -4: "iteration limit",
        -5: "nonconvex",
        -6: "overdetermined initial active set",
    }

    def __init__(
        self,
        hess: np.ndarray,
        a: np.ndarray,
        n_eq: int,
        lb: np.ndarray,
        ub: np.ndarray,
        max_iter: int,
    ) -> None:
        self._a = np.ascontiguousarray(a, dtype=float)
        self._n_eq = n_eq
        self._lb = np.concatenate([np.zeros(n_eq), np.clip(lb, -BIG, BIG)])
        self._ub = np.concatenate([np.zeros(n_eq), np.clip(ub, -BIG, BIG)])
        self._cold = np.concatenate([np.full(n_eq, 5), np.zeros(a.shape[0] - n_eq)]).astype(np.intc)
        # the inequality rows and their (fixed) bounds, for the warm start's active set
        self._a_in = self._a[n_eq:]
        self._in_bounds = np.stack([self._lb[n_eq:], self._ub[n_eq:]])  # (2, n_in)
        self._model = daqp.Model()
        flag, _ = self._model.setup(
            np.ascontiguousarray(hess, dtype=float),
            np.zeros(a.shape[1]),
            self._a,
            self._ub.copy(),
            self._lb.copy(),
            self._cold.copy(),
        )
        if flag < 0:
            raise ValueError(f"DAQP setup failed with exit flag {flag}")
        self._model.settings = {"iter_limit": int(max_iter)}

    def _sense_from(self, warm: np.ndarray) -> np.ndarray:
        """DAQP's initial active set: the inequality rows ``warm`` has at a bound.

        Upper bound: 1, lower bound: 3 (upper wins when both hold), equalities 5, others 0.
        Returns the cold-start array itself (never modified) when no row is active.
        """
        near = np.abs(self._a_in @ warm - self._in_bounds) <= ACTIVE_TOL  # (2, n_in)
        if not near.any():
            return self._cold
        at_lo, at_hi = near
        sense = self._cold.copy()
        sense[self._n_eq :][at_hi] = 1
        sense[self._n_eq :][at_lo & ~at_hi] = 3  # active at the lower bound
        return sense

    def solve(self, b_eq: np.ndarray, warm: np.ndarray | None = None) -> QPResult:
        lb, ub = self._lb.copy(), self._ub.copy()
        lb[: self._n_eq] = b_eq
        ub[: self._n_eq] = b_eq
        sense = self._cold if warm is None else self._sense_from(warm)
        self._model.update(bupper=ub, blower=lb, sense=sense.copy())
        x, _, flag, info = self._model.solve()
        if flag < 0 and warm is not None:  # a bad initial active set: start cold
            self._model.update(bupper=ub, blower=lb, sense=self._cold.copy())
            x, _, flag, info = self._model.solve()
        text = f"DAQP {self._FLAGS.get(int(flag), f'exit flag {flag}')}"
        iters = int(info.get("iterations", -1))
        if flag in (1, 2):
            return QPResult(np.asarray(x, dtype=float), SolveStatus.OPTIMAL, text, iters)
        status = {-1: SolveStatus.INFEASIBLE, -4: SolveStatus.MAX_ITER}.get(
            int(flag), SolveStatus.FAILED
        )
        return QPResult(np.full(self._a.shape[1], np.nan), status, text, iters)


class OsqpBackend:
    """OSQP problem set up once (sparse), tight tolerances and polishing."""

    def __init__(
        self,
        hess: np.ndarray,
        a: np.ndarray,
        n_eq: int,
        lb: np.ndarray,
        ub: np.ndarray,
        max_iter: int,
    ) -> None:
        self._n, self._n_eq = a.shape[1], n_eq
        self._lb = np.concatenate([np.zeros(n_eq), lb])
        self._ub = np.concatenate([np.zeros(n_eq), ub])
        self._prob = osqp.OSQP()
        self._prob.setup(
            P=sp.triu(sp.csc_matrix(hess), format="csc"),
            q=np.zeros(self._n),
            A=sp.csc_matrix(a),
            l=self._lb,
            u=self._ub,
            verbose=False,
            polishing=True,
            eps_abs=1e-9,
            eps_rel=1e-9,
            max_iter=int(max_iter) * 50,
            warm_starting=True,
        )

    def solve(self, b_eq: np.ndarray, warm: np.ndarray | None = None) -> QPResult:
        lb, ub = self._lb.copy(), self._ub.copy()
        lb[: self._n_eq] = b_eq
        ub[: self._n_eq] = b_eq
        self._prob.update(l=lb, u=ub)
        self._prob.warm_start(x=np.zeros(self._n) if warm is None else warm, y=np.zeros(lb.size))
        res = self._prob.solve(raise_error=False)
        text = f"OSQP {res.info.status} (polish {res.info.status_polish})"
        iters = int(res.info.iter)
        val = res.info.status_val
        if val == osqp.SolverStatus.OSQP_SOLVED:
            return QPResult(np.asarray(res.x, dtype=float), SolveStatus.OPTIMAL, text, iters)
        infeasible = (
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
        )
        status = (
            SolveStatus.INFEASIBLE
            if val in infeasible
            else SolveStatus.MAX_ITER
            if val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED
            else SolveStatus.FAILED
        )
        return QPResult(np.full(self._n, np.nan), status, text, iters)


class QpoasesBackend:
    """qpOASES through CasADi ``conic`` (structure fixed at construction)."""

    def __init__(
        self,
        hess: np.ndarray,
        a: np.ndarray,
        n_eq: int,
        lb: np.ndarray,
        ub: np.ndarray,
        max_iter: int,
    ) -> None:
        self._n, self._n_eq = a.shape[1], n_eq
        self._h, self._a = ca.DM(hess), ca.DM(a)
        self._lb = np.concatenate([np.zeros(n_eq), lb])
        self._ub = np.concatenate([np.zeros(n_eq), ub])
        self._solver = ca.conic(
            "bspline_qp",
            "qpoases",
            {"h": self._h.sparsity(), "a": self._a.sparsity()},
            {"printLevel": "none", "error_on_fail": False, "nWSR": int(max_iter) * 10},
        )

    def solve(self, b_eq: np.ndarray, warm: np.ndarray | None = None) -> QPResult:
        lb, ub = self._lb.copy(), self._ub.copy()
        lb[: self._n_eq] = b_eq
        ub[: self._n_eq] = b_eq
        args: dict[str, ca.DM | np.ndarray] = {
            "h": self._h,
            "a": self._a,
            "lba": lb,
            "uba": ub,
            "g": np.zeros(self._n),
        }
        if warm is not None:
            args["x0"] = warm
        sol = self._solver(**args)
        stats = self._solver.stats()
        ret = str(stats.get("return_status", "unknown"))
        iters = int(stats.get("iter_count", -1)) if "iter_count" in stats else -1
        text = f"qpOASES {ret}"
        if stats.get("success", False):
            return QPResult(
                np.asarray(sol["x"], dtype=float).reshape(-1), SolveStatus.OPTIMAL, text, iters
            )
        status = SolveStatus.INFEASIBLE if "INFEAS" in ret.upper() else SolveStatus.FAILED
        return QPResult(np.full(self._n, np.nan), status, text, iters)


QP_BACKENDS: dict[str, type[DaqpBackend] | type[OsqpBackend] | type[QpoasesBackend]] = {
    "daqp": DaqpBackend,
    "osqp": OsqpBackend,
    "qpoases": QpoasesBackend,
}
"""QP backends by name."""


def make_qp_backend(
    name: str,
    hess: np.ndarray,
    a: np.ndarray,
    n_eq: int,
    lb: np.ndarray,
    ub: np.ndarray,
    max_iter: int = 1000,
) -> QPBackend:
    """Build a named backend for ``min 0.5 c'Hc, A[:n_eq] c = b, lb <= A[n_eq:] c <= ub``."""
    try:
        cls = QP_BACKENDS[name]
    except KeyError:
        raise ValueError(
            f"unknown QP backend {name!r}; expected one of {sorted(QP_BACKENDS)}"
        ) from None
    return cls(hess, a, n_eq, np.asarray(lb, dtype=float), np.asarray(ub, dtype=float), max_iter)
