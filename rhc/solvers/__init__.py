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
  unconstrained-input problems, :mod:`rhc.solvers.tpbvp`;
* ``"nmpc"`` / ``"advanced_step"`` — IPOPT on the multiple-shooting NLP warm-started from the
  shifted plan, and advanced-step NMPC (KKT sensitivity), :mod:`rhc.solvers.nmpc`;
* ``"rti"`` — real-time iteration (one SQP step, condensed QP, DAQP), :mod:`rhc.solvers.rti`;
* ``"bspline_flat_torque"`` — the flat B-splines of the double integrator with the rover's wheel
  torque limits through the flat map (an NLP, IPOPT), :mod:`rhc.solvers.bspline_flat_torque`.

Only ``nmpc``, ``advanced_step`` and ``rti`` honour an OCP's linear constraints
``G [x; u] <= g`` and time-varying reference, only ``bspline_flat_torque`` an OCP's
:class:`~rhc.ocp.FlatDrive`; :func:`make_solver` refuses them for the others with one line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from rhc.ocp import OCP
from rhc.solvers.base import OCPSolver
from rhc.solvers.bspline_flat import (
    BSPLINE_MAX_INTERVALS,
    BSPLINE_MAX_PLAN_POINTS,
    BSplineFlatSettings,
    BSplineFlatSolver,
)
from rhc.solvers.bspline_flat_torque import BSplineFlatTorqueSettings, BSplineFlatTorqueSolver
from rhc.solvers.lq_exact import LQ_MAX_GRID, FiniteHorizonLQ, LQExactSettings
from rhc.solvers.nmpc import AdvancedStepNMPC, NMPCSettings, NMPCSolver
from rhc.solvers.rti import RTISettings, RTISolver
from rhc.solvers.settings import SettingsError
from rhc.solvers.tpbvp import (
    TPBVP_MAX_GRID,
    CollocationSettings,
    CollocationTPBVPSolver,
    ShootingSettings,
    ShootingTPBVPSolver,
)
from rhc.solvers.transcription import (
    TRANSCRIPTION_MAX_INTERVALS,
    DirectTranscriptionSolver,
    TranscriptionSettings,
)

SOLVERS: dict[str, tuple[type, type]] = {
    "bspline_flat": (BSplineFlatSettings, BSplineFlatSolver),
    "transcription": (TranscriptionSettings, DirectTranscriptionSolver),
    "lq_exact": (LQExactSettings, FiniteHorizonLQ),
    "tpbvp_shooting": (ShootingSettings, ShootingTPBVPSolver),
    "tpbvp_collocation": (CollocationSettings, CollocationTPBVPSolver),
    "nmpc": (NMPCSettings, NMPCSolver),
    "advanced_step": (NMPCSettings, AdvancedStepNMPC),
    "rti": (RTISettings, RTISolver),
    "bspline_flat_torque": (BSplineFlatTorqueSettings, BSplineFlatTorqueSolver),
}
"""Solver name -> (settings dataclass, solver class ``cls(ocp, settings)``).

Each settings dataclass lives next to its solver and holds the defaults, limits and checks;
the solver constructors take an instance and restate none of them."""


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
    for what, present, attr in (
        (
            "linear constraints G [x; u] <= g",
            ocp.has_linear_constraints,
            "honours_linear_constraints",
        ),
        ("a time-varying reference", ocp.reference is not None, "honours_reference"),
        (
            "wheel limits through the flat map (OCP.flat_drive)",
            ocp.flat_drive is not None,
            "honours_flat_drive",
        ),
    ):
        if present and not getattr(ctor, attr, False):
            able = sorted(n for n, (_, c) in SOLVERS.items() if getattr(c, attr, False))
            raise ValueError(f"solver {name!r} cannot honour {what}; use one of {', '.join(able)}")
    return ctor(ocp, settings)


__all__ = [
    "BSPLINE_MAX_INTERVALS",
    "BSPLINE_MAX_PLAN_POINTS",
    "LQ_MAX_GRID",
    "SOLVERS",
    "TPBVP_MAX_GRID",
    "TRANSCRIPTION_MAX_INTERVALS",
    "AdvancedStepNMPC",
    "NMPCSettings",
    "NMPCSolver",
    "RTISettings",
    "RTISolver",
    "BSplineFlatSettings",
    "BSplineFlatSolver",
    "BSplineFlatTorqueSettings",
    "BSplineFlatTorqueSolver",
    "CollocationSettings",
    "CollocationTPBVPSolver",
    "DirectTranscriptionSolver",
    "FiniteHorizonLQ",
    "LQExactSettings",
    "SettingsError",
    "ShootingSettings",
    "ShootingTPBVPSolver",
    "TranscriptionSettings",
    "make_solver",
    "solver_settings",
]
