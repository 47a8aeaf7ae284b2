"""A scenario as a ``gymnasium.Env`` (the ``gym`` extra): see :mod:`harness.envs`.

Importing this module registers the environment id :data:`ENV_ID`, so
``gymnasium.make("rhc_testbed/Scenario-v0", scenario="thesis_ch4_delay_v1", seed=0)`` works
after ``import harness.gym_env``; :func:`harness.envs.make_gym` returns the unwrapped
environment.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from harness.envs import SEED_HIGH, PeriodStepper, ScenarioLike, check_seed

ENV_ID = "rhc_testbed/Scenario-v0"
"""Gymnasium registry id of :class:`ScenarioGymEnv` (keyword arguments as its constructor)."""


class ScenarioGymEnv(gymnasium.Env):
    """A scenario's plant and disturbances as a Gymnasium environment.

    One step is one control period; observation, action, reward, termination (plant failure)
    and truncation (``run.duration``) as in :mod:`harness.envs`. ``reset(seed=s)`` gives the
    plant ``numpy.random.default_rng(s)`` (the disturbance realisation of
    ``rhc-harness run NAME --seed s``); ``reset()`` without a seed draws the plant's seed from
    ``self.np_random``, except the first reset, which uses the constructor's ``seed``.

    Args:
        scenario: A Scenario, a library name, a ``.toml`` path or a resolved table.
        seed: Seed of the first ``reset()`` that passes none; None: fresh entropy.
        action: ``"schedule"`` (``(n, nu)``, one row per physics step) or ``"hold"``
            (``(nu,)`` held over the period).

    Attributes:
        stepper: The :class:`~harness.envs.PeriodStepper` it wraps (``dt``, ``period``,
            ``steps_per_period``, ``model``, ``scenario``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        scenario: ScenarioLike,
        seed: int | None = None,
        action: str = "schedule",
    ) -> None:
        self.stepper = PeriodStepper(scenario, action)
        self._first_seed = check_seed(seed)
        s = self.stepper
        nx = s.model.nx
        self.observation_space = spaces.Box(-np.inf, np.inf, (nx,), np.float64)
        self.action_space = spaces.Box(s.u_lb, s.u_ub, s.action_shape, np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode at ``run.x0``; ``info`` holds ``time`` (s) and the plant ``seed``."""
        if seed is None:
            seed, self._first_seed = self._first_seed, None
        else:
            self._first_seed = None
        seed = check_seed(seed)
        super().reset(seed=seed)
        plant_seed = seed if seed is not None else int(self.np_random.integers(0, SEED_HIGH))
        obs = self.stepper.reset(np.random.default_rng(plant_seed))
        return obs, {"time": self.stepper.time, "seed": plant_seed}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period; ``info`` as :meth:`harness.envs.PeriodStepper.step`."""
        obs, reward, failure, truncated, info = self.stepper.step(action)
        return obs, float(reward), failure is not None, bool(truncated), info


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="harness.gym_env:ScenarioGymEnv")
