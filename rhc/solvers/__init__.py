"""OCP solvers and their registry.

``SOLVERS`` maps a solver name (as scenario files write it) to its frozen settings dataclass
and its constructor; :func:`make_solver` builds one from an :class:`~rhc.ocp.OCP`:

* ``"bspline_flat"`` — flat outputs as cubic B-splines (QP for the double integrator, IPOPT for
  nonlinear flat models), :class:`~rhc.solvers.bspline_flat.BSplineFlatSolver`;
* ``"transcription"`` — CasADi + IPOPT multiple shooting or collocation, any model,
  :class:`~rhc.solvers.transcription.DirectTranscriptionSolver`;
* ``"lq_exact"`` — Riccati oracle for the unconstrained linear problem,
  :class:`~rhc.solvers.lq_exact.FiniteHorizonLQ`;
* ``"tpbvp_shooting"`` / ``"tpbvp_collocation"`` — indirect (Pontryagin) methods for
  unconstrained-input problems, :mod:`rhc.solvers.tpbvp`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from rhc.ocp import OCP
from rhc.solvers.base import OCPSolver
from rhc.solvers.bspline_flat import BSplineFlatSolver
from rhc.solvers.lq_exact import FiniteHorizonLQ
from rhc.solvers.qp_backends import QP_BACKENDS
from rhc.solvers.tpbvp import (
    CollocationSettings,
    CollocationTPBVPSolver,
    ShootingSettings,
    ShootingTPBVPSolver,
)
from rhc.solvers.transcription import METHODS, DirectTranscriptionSolver


def _check_int(owner: str, name: str, value: Any, low: int, high: int | None = None) -> None:
    if (
        not isinstance(value, int)
        or isinstance(value, bool)
        or value < low
        or (high is not None and value > high)
    ):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{owner}.{name} must be an int {bound}, got {value!r}")


def _check_tol(owner: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ValueError(f"{owner}.tol must be a number > 0, got {value!r}")


@dataclass(frozen=True)
class BSplineFlatSettings:
    """Settings of ``"bspline_flat"``."""

    n_intervals: int = 10
    """Uniform spline intervals ``N`` on ``[0, T]`` (thesis: 10)."""
    qp_backend: str = "daqp"
    """QP solver for the input-bounded linear case: ``"daqp"``, ``"osqp"``, ``"qpoases"``."""
    samples_per_interval: int = 8
    """Plan grid points per spline interval, knots included."""
    precompute_unconstrained: bool = True
    """Without input bounds, solve by the precomputed linear map ``c = G x0``."""
    n_quad: int = 10
    """Gauss-Legendre points per interval for the nonlinear cost and input box."""
    max_iter: int = 200
    """IPOPT iteration limit (nonlinear / terminal-set cases)."""
    tol: float = 1e-9
    """IPOPT convergence tolerance."""

    def __post_init__(self) -> None:
        owner = "BSplineFlatSettings"
        _check_int(owner, "n_intervals", self.n_intervals, 1)
        _check_int(owner, "samples_per_interval", self.samples_per_interval, 1)
        _check_int(owner, "n_quad", self.n_quad, 1)
        _check_int(owner, "max_iter", self.max_iter, 1)
        _check_tol(owner, self.tol)
        if self.qp_backend not in QP_BACKENDS:
            raise ValueError(
                f"{owner}.qp_backend must be one of {sorted(QP_BACKENDS)}, got {self.qp_backend!r}"
            )
        if not isinstance(self.precompute_unconstrained, bool):
            raise TypeError(
                f"{owner}.precompute_unconstrained must be a bool, "
                f"got {self.precompute_unconstrained!r}"
            )


@dataclass(frozen=True)
class TranscriptionSettings:
    """Settings of ``"transcription"``."""

    n_intervals: int = 50
    """Control intervals ``N`` (piecewise-constant input)."""
    method: str = "multiple_shooting"
    """``"multiple_shooting"`` (RK4) or ``"collocation"`` (Radau)."""
    rk4_substeps: int = 4
    """RK4 steps per interval (multiple shooting)."""
    collocation_degree: int = 3
    """Radau polynomial degree (collocation), 1..9."""
    max_iter: int = 500
    """IPOPT iteration limit."""
    tol: float = 1e-9
    """IPOPT convergence tolerance."""

    def __post_init__(self) -> None:
        owner = "TranscriptionSettings"
        _check_int(owner, "n_intervals", self.n_intervals, 1)
        _check_int(owner, "rk4_substeps", self.rk4_substeps, 1)
        _check_int(owner, "collocation_degree", self.collocation_degree, 1, 9)
        _check_int(owner, "max_iter", self.max_iter, 1)
        _check_tol(owner, self.tol)
        if self.method not in METHODS:
            raise ValueError(f"{owner}.method must be one of {METHODS}, got {self.method!r}")


@dataclass(frozen=True)
class LQExactSettings:
    """Settings of ``"lq_exact"``."""

    n_grid: int = 501
    """Plan grid points on ``[0, T]``."""

    def __post_init__(self) -> None:
        _check_int("LQExactSettings", "n_grid", self.n_grid, 2)


SOLVERS: dict[str, tuple[type, Callable[..., OCPSolver]]] = {
    "bspline_flat": (BSplineFlatSettings, BSplineFlatSolver),
    "transcription": (TranscriptionSettings, DirectTranscriptionSolver),
    "lq_exact": (LQExactSettings, FiniteHorizonLQ),
    "tpbvp_shooting": (
        ShootingSettings,
        lambda ocp, **values: ShootingTPBVPSolver(ocp, ShootingSettings(**values)),
    ),
    "tpbvp_collocation": (
        CollocationSettings,
        lambda ocp, **values: CollocationTPBVPSolver(ocp, CollocationSettings(**values)),
    ),
}
"""Solver name -> (settings dataclass, constructor ``ctor(ocp, **settings)``)."""


def solver_settings(name: str, values: Mapping[str, Any] | None = None) -> Any:
    """Settings object of solver ``name`` from a mapping of field values (defaults elsewhere).

    Unknown names or fields raise ValueError listing the valid ones.
    """
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; known solvers: {', '.join(sorted(SOLVERS))}")
    cls = SOLVERS[name][0]
    values = dict(values or {})
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - valid)
    if unknown:
        raise ValueError(
            f"unknown setting(s) {unknown} for solver {name!r}; valid: {sorted(valid)}"
        )
    return cls(**values)


def make_solver(name: str, ocp: OCP, settings: Any = None) -> OCPSolver:
    """Build solver ``name`` for ``ocp``.

    Args:
        name: A key of :data:`SOLVERS`.
        ocp: The problem.
        settings: None (defaults), the solver's settings dataclass, or a mapping of its fields.
    """
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; known solvers: {', '.join(sorted(SOLVERS))}")
    cls, ctor = SOLVERS[name]
    if settings is None or isinstance(settings, Mapping):
        settings = solver_settings(name, settings)
    elif not isinstance(settings, cls):
        raise TypeError(
            f"settings for solver {name!r} must be {cls.__name__}, a mapping or None, "
            f"got {type(settings).__name__}"
        )
    return ctor(ocp, **asdict(settings))


__all__ = [
    "SOLVERS",
    "BSplineFlatSettings",
    "BSplineFlatSolver",
    "DirectTranscriptionSolver",
    "FiniteHorizonLQ",
    "LQExactSettings",
    "TranscriptionSettings",
    "make_solver",
    "solver_settings",
]
