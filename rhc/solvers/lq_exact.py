"""Finite-horizon LQ oracle: the exact solution of the unconstrained linear problem.

For ``x' = A x + B u`` and ``J = int_0^T (x'Qx + u'Ru) dt + x(T)'P x(T)`` (no factor 1/2) the
optimum is ``u = -R^-1 B' S(t) x`` with the Riccati differential equation

    -S' = Q + A'S + S A - S B R^-1 B' S,      S(T) = P,

``J* = x0' S(0) x0`` and the costate ``lam = 2 S x`` (convention ``H = L + lam'f``).
The Riccati equation is integrated once backward at construction (DOP853, rtol 1e-11,
atol 1e-13) and kept as a dense solution; the closed-loop state-transition matrix
``Phi(t)`` (``x(t) = Phi(t) x0``) is integrated once forward on the plan grid, so a solve is
a matrix-vector product.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from rhc.models import nonlinearity
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus
from rhc.solvers.base import checked_initial_state
from rhc.solvers.settings import check_int

RICCATI_RTOL = 1e-11
"""Relative tolerance of the Riccati and closed-loop integrations."""
RICCATI_ATOL = 1e-13
"""Absolute tolerance of the Riccati and closed-loop integrations."""


def solvers_accepting(ocp: OCP, exclude: tuple[str, ...] = ("lq_exact",)) -> list[str]:
    """The registered solvers whose construction accepts ``ocp``, in registry order.

    Each solver of :data:`rhc.solvers.SOLVERS` (except ``exclude``) is built with its default
    settings and kept when it raises no ValueError (the solvers' way of refusing a problem),
    so the list follows the solvers' own checks (flat parametrisation, control affinity,
    input box, terminal set) and never a copy of them. Any other exception is a fault and
    propagates. Building the IPOPT-based solvers takes up to about a second.
    """
    from rhc.solvers import SOLVERS, make_solver  # the registry imports this module

    names = []
    for name in SOLVERS:
        if name in exclude:
            continue
        try:
            make_solver(name, ocp)
        except ValueError:
            continue
        names.append(name)
    return names


def _not_linear_message(ocp: OCP) -> str:
    """Why lq_exact refuses ``ocp``'s model, and the solvers that take this OCP."""
    model = ocp.model
    defect = nonlinearity(model.f, model.state_names, model.input_names)
    others = solvers_accepting(ocp)
    use = (
        f"solvers that take this OCP: {', '.join(others)}" if others else "no other solver takes it"
    )
    if defect is None:
        return (
            f"lq_exact needs a model flagged linear; {model.name!r} is linear in (x, u) but has "
            f"is_linear=False (build it with is_linear=True); {use}"
        )
    return f"lq_exact needs a linear model; {model.name!r}: {defect}; {use}"


LQ_MAX_GRID = 100_001
"""Largest ``n_grid``: the plan and the state-transition matrices on it take
``n_grid (nx^2 + 3 nx + nu)`` floats (about 20 MB at the cap for ``nx = 4``)."""


@dataclass(frozen=True)
class LQExactSettings:
    """Settings of ``"lq_exact"`` (:class:`FiniteHorizonLQ`)."""

    n_grid: int = 501
    """Plan grid points on ``[0, T]``, 2..LQ_MAX_GRID."""

    def __post_init__(self) -> None:
        check_int(self, "n_grid", 2, LQ_MAX_GRID)


class FiniteHorizonLQ:
    """Exact (to integration tolerance) solver of the unconstrained linear-quadratic OCP.

    Args:
        ocp: Problem with a *linear* model, no input bounds, no terminal set and no terminal
            equality (ValueError otherwise).
        settings: :class:`LQExactSettings` (None: the defaults).
    """

    name = "lq_exact"
    uses_warm_start = False  # closed form (see OCPSolver)

    def __init__(self, ocp: OCP, settings: LQExactSettings | None = None) -> None:
        settings = LQExactSettings() if settings is None else settings
        if not isinstance(settings, LQExactSettings):
            raise TypeError(f"settings must be LQExactSettings, got {type(settings).__name__}")
        self.settings = settings
        n_grid = settings.n_grid
        if not ocp.model.is_linear:
            raise ValueError(_not_linear_message(ocp))
        if ocp.has_input_bounds:
            raise ValueError(
                "lq_exact solves the unconstrained problem only; the OCP has input bounds "
                f"u_lb={ocp.u_lb}, u_ub={ocp.u_ub}"
            )
        if ocp.terminal_alpha is not None:
            raise ValueError(
                f"lq_exact cannot impose the terminal set x'Px <= {ocp.terminal_alpha}"
            )
        if ocp.terminal_constraint is not None:
            raise ValueError("lq_exact cannot impose a terminal equality constraint")
        self.ocp = ocp
        self.n_grid = n_grid
        nx = ocp.model.nx
        a, b = ocp.model.linearize_origin()
        self._a, self._b = a, b
        q, r, p = np.array(ocp.Q), np.array(ocp.R), np.array(ocp.P)
        r_inv_bt = np.linalg.solve(r, b.T)
        self._r_inv_bt = r_inv_bt
        horizon = ocp.horizon

        def riccati_rhs(_t: float, s_flat: np.ndarray) -> np.ndarray:
            s = s_flat.reshape(nx, nx)
            ds = -(q + a.T @ s + s @ a - s @ b @ r_inv_bt @ s)
            return ds.reshape(-1)

        sol = solve_ivp(
            riccati_rhs,
            (horizon, 0.0),
            p.reshape(-1),
            method="DOP853",
            rtol=RICCATI_RTOL,
            atol=RICCATI_ATOL,
            dense_output=True,
        )
        if not sol.success:
            raise ValueError(f"Riccati integration failed: {sol.message}")
        self._riccati = sol.sol

        self.t_grid = np.linspace(0.0, horizon, n_grid)
        self.t_grid.setflags(write=False)  # every plan's t: one array, never copied
        s_grid = np.stack([self.riccati_at(ti) for ti in self.t_grid])
        self._s_grid = s_grid
        self._k_grid = -np.einsum("ij,kjl->kil", r_inv_bt, s_grid)  # (K, nu, nx)

        def transition_rhs(t: float, phi_flat: np.ndarray) -> np.ndarray:
            a_cl = a - b @ r_inv_bt @ self.riccati_at(t)
            return (a_cl @ phi_flat.reshape(nx, nx)).reshape(-1)

        sol_phi = solve_ivp(
            transition_rhs,
            (0.0, horizon),
            np.eye(nx).reshape(-1),
            method="DOP853",
            t_eval=self.t_grid,
            rtol=RICCATI_RTOL,
            atol=RICCATI_ATOL,
        )
        if not sol_phi.success:
            raise ValueError(f"closed-loop transition integration failed: {sol_phi.message}")
        self._phi_grid = sol_phi.y.T.reshape(n_grid, nx, nx)

    def riccati_at(self, t: float) -> np.ndarray:
        """Riccati solution ``S(t)`` ``(nx, nx)`` at plan time ``t`` in s, ``0 <= t <= T``."""
        if not -1e-12 <= t <= self.ocp.horizon + 1e-12:
            raise ValueError(f"t must lie in [0, {self.ocp.horizon}] s, got {t}")
        nx = self.ocp.model.nx
        s = np.asarray(self._riccati(float(t)), dtype=float).reshape(nx, nx)
        return 0.5 * (s + s.T)

    def riccati_gain_at(self, t: float) -> np.ndarray:
        """Optimal feedback gain ``K(t) = -R^-1 B' S(t)`` ``(nu, nx)``, so ``u = K(t) x``."""
        return -self._r_inv_bt @ self.riccati_at(t)

    def value(self, x0: np.ndarray) -> float:
        """Optimal cost ``J* = x0' S(0) x0``."""
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        return float(x0 @ self._s_grid[0] @ x0)

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Optimal plan from ``x0`` ``(nx,)`` on the fixed grid (``warm_start`` is unused)."""
        del warm_start  # the solution is closed-form; nothing to warm-start
        start = time.perf_counter()
        x0, failure = checked_initial_state(x0, self.ocp, self.name, start)
        if failure is not None:
            return failure
        x = self._phi_grid @ x0
        u = np.einsum("kij,kj->ki", self._k_grid, x)
        lam = 2.0 * np.einsum("kij,kj->ki", self._s_grid, x)
        cost = float(x0 @ self._s_grid[0] @ x0)
        for fresh in (x, u, lam):
            fresh.setflags(write=False)
        elapsed = time.perf_counter() - start
        return Plan._trusted(
            self.t_grid,
            x,
            u,
            lam,
            cost,
            SolveStatus.OPTIMAL,
            "Riccati closed form",
            elapsed,
            self.name,
            "linear",
        )
