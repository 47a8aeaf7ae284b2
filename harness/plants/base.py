"""The one plant interface every "real" system implements.

A plant knows the truth; the controller only knows its nominal model. The
runner moves time forward by calling :meth:`Plant.advance` once per control
period with the input schedule the controller chose for that period.

Coordinates: ``measure()`` returns the state in the *nominal model's*
coordinates (for the rovers: the off-axis point's ``[p_x, v_x, p_y, v_y]``), so
the controller never sees plant internals.

The contract every plant keeps (checked for any plant by
:func:`harness.plants.conformance.check_plant`, and by the test suite for every
registered kind):

* ``advance(schedule, n)`` takes an integer ``n >= 1`` (anything else: ``ValueError``) and
  evaluates the schedule only at the step starts ``tau = i * dt``, ``i = 0..n-1``; the input
  is held over each step and ``segment.u[i]`` is ``schedule(i * dt)``.
* The segment's ``t`` is float64, ``t[0]`` the ``time`` before the call and ``t[k]`` that
  plus ``k * dt`` (to rounding); ``x`` is ``(m+1, nx)``, ``u`` is ``(m, nu)`` and every
  ``extra`` channel has ``m`` or ``m+1`` rows, with ``m = n`` unless the plant failed.
  Afterwards ``time`` is ``t[-1]`` and ``measure()`` is ``x[-1]``, exactly.
* A plant failure (diverged, flipped, a non-finite input, ...) is never raised (a schedule
  value of the wrong shape is a programming error and raises ``ValueError``): the segment
  carries a :class:`PlantFailure` whose time lies in ``[t[-1], t[0] + n dt]``, its arrays end
  at the last good step. **A failure sticks:** every later ``advance`` steps nothing and
  returns :func:`stopped_segment` (one node at the unchanged ``time`` and ``measure()``, no
  steps) with the same failure, until ``reset``. A failure found during ``reset`` is
  reported this way by the first ``advance``.
* ``reset(x0, rng)`` restores everything: a reset plant and a freshly built one give
  bit-identical segments for the same seed and inputs, and all randomness comes from ``rng``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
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


def check_n_steps(n_steps: object) -> int:
    """The step count of :meth:`Plant.advance` as an ``int``.

    Raises:
        ValueError: ``n_steps`` is not an integer >= 1 (bools are refused).
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    return int(n_steps)


def input_at(schedule: InputSchedule, tau: float, nu: int) -> np.ndarray:
    """``schedule(tau)`` as a float64 ``(nu,)`` array (the schedule's own array when it is
    one already, else converted).

    Args:
        schedule: The period's input schedule.
        tau: Time in s since the period's start.
        nu: Input dimension.

    Raises:
        ValueError: The value does not have ``nu`` entries.
    """
    u = schedule(tau)
    if type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != (nu,):
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (nu,):
            raise ValueError(
                f"input schedule returned shape {u.shape} at tau = {tau:.6g} s, expected ({nu},)"
            )
    return u


def input_failure(t: float, u: tuple[float, ...] | np.ndarray) -> PlantFailure | None:
    """The failure for an input with a non-finite entry at time ``t`` s, else None."""
    if all(map(math.isfinite, u)):
        return None
    return PlantFailure(t, f"input not finite at t = {t:.6g} s: u = {list(map(float, u))}")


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


def stopped_segment(
    time: float,
    x: np.ndarray,
    nu: int,
    failure: PlantFailure | None,
    node: Mapping[str, np.ndarray],
    step_rows: Mapping[str, tuple[int, ...]],
) -> PlantSegment:
    """The segment of an :meth:`Plant.advance` that steps nothing (a failed plant).

    Args:
        time: The plant's (unchanged) time in s.
        x: Its last good state ``(nx,)``.
        nu: Input dimension.
        failure: The failure that stopped it.
        node: The ``(m+1)``-row channels' values at the last good state (one row each).
        step_rows: The ``m``-row channels and the shape of one row (they get no row).

    Returns:
        ``t (1,)``, ``x (1, nx)``, ``u (0, nu)`` and the channels with 0 and 1 rows.
    """
    extra = {key: np.zeros((0, *shape)) for key, shape in step_rows.items()}
    extra.update({key: np.array(value)[None, ...] for key, value in node.items()})
    return PlantSegment(
        t=np.array([float(time)]),
        x=np.array(x, dtype=float).reshape(1, -1),
        u=np.zeros((0, nu)),
        extra=extra,
        failure=failure,
    )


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
        """Run ``n_steps`` physics steps applying ``schedule(tau)`` sampled at each step
        (see the contract in the module docstring)."""
        ...


@runtime_checkable
class Disturbance(Protocol):
    """An additive perturbation ``g(t, x, u)`` on the nominal state derivative.

    ``g`` returns ``(nx,)`` in the nominal model's coordinates. Randomness is drawn only
    in :meth:`reset` or from the generator given there, so one seed gives one realisation.
    """

    def reset(self, rng: np.random.Generator) -> None: ...

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...
