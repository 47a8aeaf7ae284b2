"""Receding horizon controllers: a slow ``plan`` and a fast ``act``.

The runner calls :meth:`Controller.decide` once per control period ``h`` at
``t_k = k h`` with the state measured at ``t_k`` and applies the returned
schedule on ``[t_k, t_k + h)``. Everything about *when* a plan is computed and
from which state lives inside the controller (see the mode classes below);
the runner owns only time.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

InputSchedule = Callable[[float], np.ndarray]
"""``u(tau)`` ``(nu,)`` for ``tau`` in s since the period start, ``0 <= tau < h``."""


@dataclass(frozen=True)
class ControlDecision:
    """What a controller decided at ``t_k``.

    Attributes:
        schedule: Input to apply on ``[t_k, t_k + h)``.
        solve_status: Status of the solve started at this step (``"none"`` if no solve).
        solve_time: Wall time of that solve in s (``nan`` if none).
        fallback: Why the applied input is not a fresh plan's (``None`` if it is), e.g.
            ``"first period: u = 0"``, ``"solve failed: ..."``, ``"deadline missed"``.
        deadline_missed: True when a measured solve overran ``h``.
        info: Further scalar diagnostics logged per period (e.g. ``"dx0_norm"``,
            ``"correction_time"``, ``"sweep_time"``), all floats.
    """

    schedule: InputSchedule
    solve_status: str = "none"
    solve_time: float = float("nan")
    fallback: str | None = None
    deadline_missed: bool = False
    info: Mapping[str, float] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """A receding horizon controller in one mode."""

    mode: str
    period: float
    """Control / execution period ``h`` in s."""

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        ...

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Decide the input for ``[t, t + h)`` given the state ``x`` ``(nx,)`` measured at ``t``."""
        ...
