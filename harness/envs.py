"""Reinforcement-learning environments over any scenario's plant and disturbances.

:func:`make_gym` gives a ``gymnasium.Env`` (:class:`harness.gym_env.ScenarioGymEnv`, needs
the ``gym`` extra) and :func:`make_dm_env` a ``dm_env.Environment`` (:class:`ScenarioDmEnv`;
dm-env comes with dm-control). Both wrap one :class:`PeriodStepper`, so they step the same
plant the same way:

* **One environment step is one control period** ``h = n dt`` of the scenario
  (``controller.period``), ``n`` physics steps of the plant (``plant.dt``).
* **Action** = the nominal model's input ``(nu,)`` in its units. With ``action="schedule"``
  (the default) an action is the period's input schedule at physics-step resolution, an array
  ``(n, nu)`` whose row ``i`` is held over physics step ``i`` of the period (the runner's
  plants sample a schedule at each step start and hold it, so every schedule a controller can
  give is one such array: :func:`action_from_schedule`). With ``action="hold"`` an action is
  one input ``(nu,)`` held over the whole period. The action space's bounds are the
  scenario's input box (``ocp.u_min`` / ``ocp.u_max``; unbounded without one); the
  environment does not clip: the plant gets the action as given.
* **Observation** = the measured state ``plant.measure()`` ``(nx,)`` in the nominal model's
  coordinates (for the rovers: the off-axis point ``[p_x, v_x, p_y, v_y]``).
* **Reward** = minus the stage cost integrated over the period actually simulated,
  ``-int (x'Qx + u'Ru) dt`` with the OCP's ``Q`` and ``R``, by
  :func:`harness.metrics.integrated_cost` on the period's physics steps (trapezoid for the
  state term, exact for the held input): the rewards of an episode add up to minus the run's
  ``integrated_cost`` metric.
* **Termination** = a plant failure (divergence, a non-finite input, a plant that raised):
  the runner's :class:`~harness.plants.base.PlantFailure`, whose cause is in the info.
  **Truncation** = the scenario's ``run.duration`` reached (the last period is cut short
  when the duration is not a whole multiple of ``h``).
* **Seeds**: an episode reset with seed ``s`` gives the plant ``numpy.random.default_rng(s)``,
  as ``rhc-harness run NAME --seed s`` does, so the disturbance realisation is the same; the initial
  state is the scenario's ``run.x0``.

The plant is built once per environment through :func:`harness.experiment.build_plant_for`
and reset for each episode.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from harness.experiment import build_model, build_plant_for
from harness.metrics import integrated_cost
from harness.plants.base import InputSchedule, PlantFailure, PlantSegment, sample_schedule
from harness.runner import check_timing
from harness.scenario import Scenario, load_scenario, parse_scenario

__all__ = [
    "ACTIONS",
    "PeriodStepper",
    "ScenarioLike",
    "ScenarioDmEnv",
    "StepInputs",
    "action_from_schedule",
    "as_scenario",
    "check_seed",
    "make_dm_env",
    "make_gym",
]

ACTIONS = ("schedule", "hold")
"""Action forms: ``"schedule"`` ``(n, nu)`` one row per physics step of the period, ``"hold"``
``(nu,)`` one input held over the period."""

SEED_HIGH = 2**63 - 1
"""Exclusive upper end of the plant seeds drawn for unseeded resets."""


ScenarioLike = Scenario | str | Path | Mapping[str, Any]
"""A :class:`~harness.scenario.Scenario`, a library name, a ``.toml`` path, or a scenario's
resolved table (``Scenario.resolved()``, which parses back to an equal scenario)."""


def as_scenario(scenario: ScenarioLike) -> Scenario:
    """The :class:`~harness.scenario.Scenario` a :data:`ScenarioLike` names or holds."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str | Path):
        return load_scenario(scenario)
    if isinstance(scenario, Mapping):
        return parse_scenario(scenario, source=f"{scenario.get('name', '<table>')} (resolved)")
    raise TypeError(
        f"scenario must be a Scenario, a library name, a .toml path or a resolved table, got "
        f"{type(scenario).__name__}"
    )


def check_seed(seed: Any) -> int | None:
    """``seed`` as an int >= 0, or None (ValueError otherwise)."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 or None, got {seed!r}")
    return int(seed)


class StepInputs:
    """One period's inputs, one row per physics step, as an input schedule.

    ``schedule(i dt)`` is row ``i``; ``sample`` gives the rows of many step times at once
    (:class:`~harness.plants.base.SampledSchedule`), bit for bit the same values.

    Args:
        rows: ``(n, nu)`` inputs; row ``i`` is held over physics step ``i``.
        dt: Physics step in s.
    """

    def __init__(self, rows: np.ndarray, dt: float) -> None:
        self._rows = np.array(rows, dtype=float)
        self._rows.setflags(write=False)
        self._dt = float(dt)

    def _index(self, taus: np.ndarray) -> np.ndarray:
        idx = np.rint(np.asarray(taus, dtype=float) / self._dt).astype(int)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self._rows)):
            raise ValueError(
                f"step inputs cover tau in [0, {len(self._rows) * self._dt:g}) s, "
                f"asked for tau = {np.asarray(taus).tolist()}"
            )
        return idx

    def __call__(self, tau: float) -> np.ndarray:
        """Input ``(nu,)`` of the physics step that starts at ``tau`` s."""
        return self._rows[int(self._index(np.array([tau]))[0])].copy()

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """Inputs ``(len(taus), nu)`` of the physics steps starting at ``taus`` s."""
        return self._rows[self._index(taus)].copy()


class PeriodStepper:
    """A scenario's plant advanced one control period at a time (the environments' core).

    Args:
        scenario: A :data:`ScenarioLike` (Scenario, library name, ``.toml`` path, resolved table).
        action: One of :data:`ACTIONS`.

    Attributes:
        scenario: The scenario.
        model: Its nominal model (``nx``, ``nu``, state and input names).
        dt: Physics step in s. period: Control period ``h`` in s.
        steps_per_period: ``n = h / dt``. total_steps: ``duration / dt``.
        action_shape: ``(n, nu)`` or ``(nu,)``.
        u_lb, u_ub: Bounds of the action space, the scenario's input box broadcast to
            ``action_shape`` (``-inf`` / ``inf`` without one).
        Q, R: Stage-cost weights ``(nx, nx)``, ``(nu, nu)``.
    """

    def __init__(self, scenario: ScenarioLike, action: str = "schedule") -> None:
        if action not in ACTIONS:
            raise ValueError(f"action must be one of {ACTIONS}, got {action!r}")
        self.scenario = as_scenario(scenario)
        sc = self.scenario
        self.action = action
        self.model = build_model(sc)
        self.plant = build_plant_for(sc, self.model)
        self.dt = float(self.plant.dt)
        self.period = float(sc.controller.period)
        self.steps_per_period = check_timing(self.period, self.dt)
        self.total_steps = round(sc.run.duration / self.dt)
        nu = self.model.nu
        self.action_shape: tuple[int, ...] = (
            (self.steps_per_period, nu) if action == "schedule" else (nu,)
        )
        lb = np.full(nu, -np.inf) if sc.ocp.u_lb is None else np.asarray(sc.ocp.u_lb, float)
        ub = np.full(nu, np.inf) if sc.ocp.u_ub is None else np.asarray(sc.ocp.u_ub, float)
        self.u_lb = np.broadcast_to(lb, self.action_shape).copy()
        self.u_ub = np.broadcast_to(ub, self.action_shape).copy()
        self.Q = np.asarray(sc.ocp.Q_array, dtype=float)
        self.R = np.asarray(sc.ocp.R_array, dtype=float)
        self.x0 = np.array(sc.run.x0, dtype=float)
        self._done_steps = 0
        self._over = True

    @property
    def time(self) -> float:
        """Simulated time of the plant in s."""
        return float(self.plant.time)

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start an episode at ``run.x0``; the plant draws its realisation from ``rng``.

        Returns:
            The first observation ``(nx,)``.
        """
        self.plant.reset(self.x0.copy(), rng)
        self._done_steps = 0
        self._over = False
        return self.plant.measure()

    def schedule(self, action: Any) -> StepInputs:
        """The input schedule of an action (checked against :attr:`action_shape`)."""
        a = np.asarray(action, dtype=float)
        if a.shape != self.action_shape:
            form = (
                "one input row per physics step of the period"
                if self.action == "schedule"
                else "one input held over the period"
            )
            raise ValueError(
                f"{self.scenario.name}: action must have shape {self.action_shape} ({form}), "
                f"got {a.shape}"
            )
        rows = (
            a
            if self.action == "schedule"
            else np.broadcast_to(a, (self.steps_per_period,) + a.shape)
        )
        return StepInputs(rows, self.dt)

    def step(self, action: Any) -> tuple[np.ndarray, float, PlantFailure | None, bool, dict]:
        """Advance one control period with ``action``.

        Returns:
            ``(observation (nx,), reward, failure or None, duration reached, info)``; ``info``
            holds ``time`` (s) and the period's physics steps ``t`` ``(m+1,)``, ``x``
            ``(m+1, nx)``, ``u`` ``(m, nu)``, the plant's ``extra`` channels, and on a failure
            its ``failure`` cause and ``failure_time``.

        Raises:
            RuntimeError: no episode running (call reset).
            ValueError: an action of the wrong shape.
        """
        if self._over:
            raise RuntimeError(
                f"{self.scenario.name}: the episode is over or not started; reset it first"
            )
        schedule = self.schedule(action)
        n = min(self.steps_per_period, self.total_steps - self._done_steps)
        t0 = self.time
        try:
            seg = self.plant.advance(schedule, n)
            failure = seg.failure
        except Exception as exc:  # a broken plant ends the episode, as it ends a run
            failure = PlantFailure(self.time, f"plant raised {type(exc).__name__}: {exc}")
            seg = None
        self._done_steps += n
        truncated = failure is None and self._done_steps >= self.total_steps
        self._over = failure is not None or truncated
        obs = self.plant.measure()
        info = _segment_info(seg, t0, obs, self.model.nu)
        info["time"] = self.time
        if failure is not None:
            info["failure"] = failure.cause
            info["failure_time"] = float(failure.time)
        reward = 0.0
        if len(info["t"]) >= 2:
            reward = -integrated_cost(info["t"], info["x"], info["u"], self.Q, self.R)
        return obs, reward, failure, truncated, info


def _segment_info(seg: PlantSegment | None, t0: float, x: np.ndarray, nu: int) -> dict:
    """The period's physics steps as fresh arrays (an empty period when the plant raised)."""
    if seg is None:
        return {"t": np.array([t0]), "x": x.reshape(1, -1).copy(), "u": np.zeros((0, nu))}
    return {
        "t": np.array(seg.t, dtype=float),
        "x": np.array(seg.x, dtype=float),
        "u": np.array(seg.u, dtype=float),
        "extra": {k: np.array(v) for k, v in seg.extra.items()},
    }


def action_from_schedule(stepper: PeriodStepper, schedule: InputSchedule) -> np.ndarray:
    """The ``"schedule"`` action ``(n, nu)`` of an input schedule ``u(tau)``.

    Row ``i`` is the schedule at ``tau = i dt``, evaluated as the plants do (its ``sample``
    when it has one), so the plant receives exactly the inputs it would get from the schedule
    itself.
    """
    n, nu, dt = stepper.steps_per_period, stepper.model.nu, stepper.dt
    rows = sample_schedule(schedule, n, dt, nu)
    if rows is None:
        rows = np.array([np.asarray(schedule(i * dt), dtype=float) for i in range(n)])
    return rows.reshape(n, nu)


class ScenarioDmEnv(dm_env.Environment):
    """A scenario as a ``dm_env.Environment`` (see the module docstring for the contract).

    A plant failure ends the episode with ``dm_env.termination`` (discount 0); reaching the
    duration ends it with ``dm_env.truncation`` (discount 1). A ``step`` after the last one
    starts a new episode, as dm_env prescribes.

    Args:
        scenario: A :data:`ScenarioLike`.
        seed: Seed of the first episode's plant (the same realisation as
            ``rhc-harness run --seed seed``); later episodes draw theirs from
            ``numpy.random.default_rng(seed)``. None: fresh entropy.
        action: One of :data:`ACTIONS`.

    Attributes:
        stepper: The :class:`PeriodStepper` it wraps.
        last_info: The info of the latest ``reset`` (``time``, ``seed``) or ``step`` (as
            :meth:`PeriodStepper.step` returns it); a ``TimeStep`` has no place for it.
    """

    def __init__(
        self, scenario: ScenarioLike, seed: int | None = None, action: str = "schedule"
    ) -> None:
        seed = check_seed(seed)
        self.stepper = PeriodStepper(scenario, action)
        self._next_seed = seed
        self._seeds = np.random.default_rng(seed)
        self._reset_next_step = True
        self.last_info: dict = {}

    def reset(self) -> dm_env.TimeStep:
        """Start an episode; returns the FIRST time step."""
        seed = self._next_seed
        if seed is None:
            seed = int(self._seeds.integers(0, SEED_HIGH))
        self._next_seed = None
        obs = self.stepper.reset(np.random.default_rng(seed))
        self._reset_next_step = False
        self.last_info = {"time": self.stepper.time, "seed": seed}
        return dm_env.restart(obs)

    def step(self, action: Any) -> dm_env.TimeStep:
        """Apply one period's action; after the last step, start a new episode instead."""
        if self._reset_next_step:
            return self.reset()
        obs, reward, failure, truncated, info = self.stepper.step(action)
        self.last_info = info
        if failure is not None:
            self._reset_next_step = True
            return dm_env.termination(reward, obs)
        if truncated:
            self._reset_next_step = True
            return dm_env.truncation(reward, obs)
        return dm_env.transition(reward, obs)

    def observation_spec(self) -> specs.Array:
        """The measured state ``(nx,)`` float64."""
        return specs.Array((self.stepper.model.nx,), np.float64, name="state")

    def action_spec(self) -> specs.Array:
        """The period's inputs, :attr:`PeriodStepper.action_shape`: a ``BoundedArray`` within
        the input box, a plain ``Array`` for a scenario without one."""
        s = self.stepper
        if not (np.isfinite(s.u_lb).any() or np.isfinite(s.u_ub).any()):
            return specs.Array(s.action_shape, np.float64, name="input")
        return specs.BoundedArray(s.action_shape, np.float64, s.u_lb, s.u_ub, name="input")

    def reward_spec(self) -> specs.Array:
        """A float64 scalar, minus the period's integrated stage cost."""
        return specs.Array((), np.float64, name="reward")


def make_dm_env(
    scenario: ScenarioLike, seed: int | None = None, action: str = "schedule"
) -> ScenarioDmEnv:
    """:class:`ScenarioDmEnv`: a ``dm_env.Environment`` over the scenario's plant."""
    return ScenarioDmEnv(scenario, seed, action)


def make_gym(scenario: ScenarioLike, seed: int | None = None, action: str = "schedule"):
    """A ``gymnasium.Env`` over the scenario's plant and disturbances.

    Returns:
        The unwrapped :class:`harness.gym_env.ScenarioGymEnv` (its ``spec`` set by the
        registry); its first ``reset()`` without a seed uses ``seed``.

    Raises:
        ImportError: gymnasium is not installed (``pip install 'rhc-testbed[gym]'``).
    """
    try:
        import gymnasium

        from harness.gym_env import ENV_ID
    except ImportError as err:
        if err.name != "gymnasium":
            raise
        raise ImportError(
            "harness.envs.make_gym needs gymnasium: pip install 'rhc-testbed[gym]'"
        ) from None
    # Through the registry, so that env.spec can build it again (gymnasium's checks do); the
    # spec deep-copies its arguments, so a Scenario object travels as its resolved table.
    if isinstance(scenario, Scenario):
        scenario = scenario.resolved()
    env = gymnasium.make(
        ENV_ID, disable_env_checker=True, scenario=scenario, seed=seed, action=action
    )
    return env.unwrapped
