"""The optimal control problem, described apart from any solver.

``min_u  int_0^T (x'Qx + u'Ru) dt + x(T)'P x(T)``  (no factor 1/2)
subject to ``x' = f(x, u)``, ``u_lb <= u <= u_ub`` (optional box), optionally the
terminal set ``x(T)'P x(T) <= alpha`` and a terminal equality ``psi(x(T)) = 0``.

A solver is built once from an :class:`OCP` and then solved many times from
different initial states.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from rhc.arrays import readonly_copy
from rhc.models import NominalModel


@dataclass(frozen=True)
class OCP:
    """A finite-horizon optimal control problem.

    Attributes:
        model: Nominal model ``f``.
        horizon: Prediction horizon ``T`` in s.
        Q: State weight ``(nx, nx)``, symmetric positive semidefinite.
        R: Input weight ``(nu, nu)``, symmetric positive definite.
        P: Terminal weight ``(nx, nx)``; zero matrix for none.
        u_lb: Lower input bound ``(nu,)`` or None (unbounded). Entries may be ``-inf``.
        u_ub: Upper input bound ``(nu,)`` or None.
        terminal_alpha: Level of the terminal set ``x'Px <= alpha``, or None.
        terminal_constraint: CasADi function ``psi(x) -> (m,)`` with ``psi(x(T)) = 0``, or None.
    """

    model: NominalModel
    horizon: float
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    u_lb: np.ndarray | None = None
    u_ub: np.ndarray | None = None
    terminal_alpha: float | None = None
    terminal_constraint: ca.Function | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        nx, nu = self.model.nx, self.model.nu
        for name, shape in (("Q", (nx, nx)), ("R", (nu, nu)), ("P", (nx, nx))):
            mat = np.asarray(getattr(self, name), dtype=float)
            if mat.shape != shape:
                raise ValueError(f"OCP.{name} must have shape {shape}, got {mat.shape}")
            if not np.allclose(mat, mat.T, atol=1e-12):
                raise ValueError(f"OCP.{name} must be symmetric, got {mat.tolist()}")
            object.__setattr__(self, name, readonly_copy(mat))
        if np.linalg.eigvalsh(self.R).min() <= 0:
            raise ValueError(f"OCP.R must be positive definite, got {self.R.tolist()}")
        if np.linalg.eigvalsh(self.Q).min() < -1e-12:
            raise ValueError(f"OCP.Q must be positive semidefinite, got {self.Q.tolist()}")
        if not self.horizon > 0:
            raise ValueError(f"OCP.horizon must be > 0 s, got {self.horizon}")
        for name in ("u_lb", "u_ub"):
            b = getattr(self, name)
            if b is not None:
                b = np.asarray(b, dtype=float).reshape(-1)
                if b.shape != (nu,):
                    raise ValueError(f"OCP.{name} must have shape ({nu},), got {b.shape}")
                object.__setattr__(self, name, readonly_copy(b))
        if self.u_lb is not None and self.u_ub is not None and np.any(self.u_lb > self.u_ub):
            raise ValueError(f"OCP input box is empty: u_lb={self.u_lb} > u_ub={self.u_ub}")

    @property
    def has_input_bounds(self) -> bool:
        """True when at least one input bound is finite."""
        lb_finite = self.u_lb is not None and bool(np.any(np.isfinite(self.u_lb)))
        ub_finite = self.u_ub is not None and bool(np.any(np.isfinite(self.u_ub)))
        return lb_finite or ub_finite

    def lower_bound(self) -> np.ndarray:
        """Input lower bound ``(nu,)`` with ``-inf`` where unbounded."""
        return np.full(self.model.nu, -np.inf) if self.u_lb is None else np.array(self.u_lb)

    def upper_bound(self) -> np.ndarray:
        """Input upper bound ``(nu,)`` with ``+inf`` where unbounded."""
        return np.full(self.model.nu, np.inf) if self.u_ub is None else np.array(self.u_ub)

    def stage_cost(self, x: np.ndarray, u: np.ndarray) -> float:
        """``x'Qx + u'Ru`` for one ``x (nx,)``, ``u (nu,)``."""
        return float(x @ self.Q @ x + u @ self.R @ u)

    def terminal_cost(self, x: np.ndarray) -> float:
        """``x'Px``."""
        return float(x @ self.P @ x)
