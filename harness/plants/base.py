"""The one plant interface every "real" system implements.

A plant knows the truth; the controller only knows its nominal model. The
runner moves time forward by calling :meth:`Plant.advance` once per control
period with the input schedule the controller chose for that period.

Coordinates: ``measure()`` returns the state in the *nominal model's*
coordinates (for the rovers: the off-axis point's ``[p_x, v_x, p_y, v_y]``), so
the controller never sees plant internals.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

InputSchedule = Callable[[float], np.ndarray]
"""``u(tau)``: the nominal input ``(nu,)`` at time ``tau`` s since the period's start.

A schedule may also offer the optional vectorised form of :class:`SampledSchedule`,
``sample(taus) -> (n, nu)``, with ``sample(taus)[i]`` bit for bit equal to ``schedule(taus[i])``.
A period's schedule is open loop (it does not depend on the plant state), so a plant may
sample all ``n`` physics steps of :meth:`Plant.advance` at the start of the segment; for a
plain callable it calls ``schedule(tau)`` once per step. The controller's schedules
(``rhc.controller.ZeroInput``, ``PlanInput``, ``CorrectedInput``) implement ``sample``.
"""


@runtime_checkable
class SampledSchedule(Protocol):
    """An :data:`InputSchedule` that can also be evaluated at many times in one call."""

    def __call__(self, tau: float) -> np.ndarray: ...

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """Inputs ``(n, nu)`` at ``taus`` ``(n,)`` (s since the period's start); row ``i`` is
        bit for bit ``self(taus[i])``."""
        ...


def sample_schedule(schedule: InputSchedule, n_steps: int, dt: float, nu: int) -> np.ndarray | None:
    """The inputs of physics steps ``0..n_steps-1``, ``schedule.sample(np.arange(n_steps) * dt)``.

    The step times are the per-step loop's ``i * dt`` (the same float product), so the rows
    are the values ``schedule(i * dt)`` would give.

    Args:
        schedule: The period's input schedule.
        n_steps: Number of physics steps (>= 0).
        dt: Physics step in s.
        nu: Input dimension.

    Returns:
        A float64 ``(n_steps, nu)`` array, or None when ``schedule`` has no ``sample`` method
        (the caller then evaluates ``schedule(tau)`` per step).

    Raises:
        ValueError: ``sample`` returned an array of another shape.
    """
    sample = getattr(schedule, "sample", None)
    if not callable(sample):
        return None
    u = np.asarray(sample(np.arange(n_steps) * dt), dtype=float)
    if u.shape != (n_steps, nu):
        raise ValueError(
            f"schedule.sample returned shape {u.shape} for {n_steps} step times, "
            f"expected ({n_steps}, {nu})"
        )
    return u


@dataclass(frozen=True)
class PlantFailure:
    """Why a plant stopped: simulated time in s and a cause a user can act on."""

    time: float
    cause: str


@dataclass(frozen=True)
class PlantSegment:
    """What happened during one :meth:`Plant.advance` call.

    Attributes:
        t: Physics-step times ``(n+1,)`` in s (absolute), ``t[0]`` the period start.
        x: Measured nominal-coordinate states ``(n+1, nx)`` at ``t``.
        u: Nominal inputs ``(n, nu)`` applied on ``[t[i], t[i+1])``.
        extra: Plant-specific per-step channels, each ``(n, ...)`` or ``(n+1, ...)``
            (e.g. ``"accel"`` measured ``p''``, ``"g"`` = ``|p'' - u|``, ``"qpos"``).
        failure: Set when the plant diverged/flipped/... during this segment; the arrays
            then end at the last good step.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    failure: PlantFailure | None = None


@runtime_checkable
class Plant(Protocol):
    """A simulated real system driven by nominal-model inputs."""

    dt: float
    """Physics (integration/output) step in s; the control period is a whole multiple."""

    nx: int
    nu: int

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Restart at nominal-coordinate state ``x0`` (nx,), time 0; draw all randomness
        from ``rng``."""
        ...

    @property
    def time(self) -> float:
        """Current simulated time in s."""
        ...

    def measure(self) -> np.ndarray:
        """Current nominal-coordinate state ``(nx,)``."""
        ...

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps applying ``schedule(tau)`` sampled at each step."""
        ...


@runtime_checkable
class Disturbance(Protocol):
    """An additive perturbation ``g(t, x, u)`` on the nominal state derivative.

    ``g`` returns ``(nx,)`` in the nominal model's coordinates. Randomness is drawn only
    in :meth:`reset` or from the generator given there, so one seed gives one realisation.
    """

    def reset(self, rng: np.random.Generator) -> None: ...

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...
