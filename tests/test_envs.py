"""Gymnasium and dm_env environments over a scenario (harness.envs, harness.gym_env).

The oracle is the project's own closed loop: the ``ideal`` controller driving an environment
must reproduce ``harness.experiment.run_mode`` (what ``rhc-harness run`` runs), and the
rewards must add up to minus the run's ``integrated_cost`` metric.
"""

from __future__ import annotations

import unittest
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
from dm_env import StepType, test_utils  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from harness.envs import action_from_schedule, make_dm_env, make_gym  # noqa: E402
from harness.experiment import build_setup, run_mode  # noqa: E402
from harness.metrics import integrated_cost  # noqa: E402
from harness.scenario import load_scenario  # noqa: E402
from rhc.controller import make_controller  # noqa: E402

ODE = "thesis_ch3_bounded_perturbation_v1"  # seeded uniform random disturbance, input box
ROVER = "rover_ch4_delay_v1"  # MuJoCo rover, no input box

# check_env's advice on unbounded or unnormalised Box spaces: our state and (without an input
# box) input spaces are unbounded by nature, and inputs keep their physical units.
SPACE_ADVICE = ("infinity", "symmetric and normalized")


def _short(name: str, duration: float):
    return load_scenario(name).with_overrides(duration=duration)


def _drive_gym(scenario, seed: int):
    """The ideal controller through the Gymnasium env: per-step (t, x, u), rewards, flags."""
    setup = build_setup(scenario)
    controller = make_controller(scenario.controller.settings("ideal"), setup.solver)
    controller.reset()
    env = make_gym(scenario)
    obs, info = env.reset(seed=seed)
    t, x, u, rewards = [np.array([info["time"]])], [obs[None, :]], [], []
    k, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        decision = controller.decide(k, info["time"], obs.copy())
        action = action_from_schedule(env.stepper, decision.schedule)
        obs, reward, terminated, truncated, info = env.step(action)
        t.append(info["t"][1:])
        x.append(info["x"][1:])
        u.append(info["u"])
        rewards.append(reward)
        k += 1
    return np.concatenate(t), np.concatenate(x), np.concatenate(u), rewards, terminated


def _assert_same_as_run(scenario, seed: int) -> None:
    log = run_mode(build_setup(scenario), "ideal", seed)
    t, x, u, rewards, terminated = _drive_gym(scenario, seed)
    assert not log.failed and not terminated
    # Bit for bit, tolerance zero: the env hands the plant the very floats the controller's
    # schedule gives at each physics step (its sample(), as the plants call it), the plant is
    # the same code seeded with the same Generator(seed), and the controller sees the same
    # measured states; nothing is recomputed in another order.
    np.testing.assert_array_equal(t, log.t)
    np.testing.assert_array_equal(x, log.x)
    np.testing.assert_array_equal(u, log.u)
    assert len(rewards) == log.n_periods
    # The per-period rewards add up to minus the run's cost metric; only the summation order
    # differs (periods, then steps), so 1e-12 relative is round-off.
    cost = integrated_cost(log.t, log.x, log.u, scenario.ocp.Q_array, scenario.ocp.R_array)
    assert -sum(rewards) == pytest.approx(cost, rel=1e-12)


def test_ideal_controller_through_the_gym_env_reproduces_run_mode_on_the_ode_plant() -> None:
    scenario = _short(ODE, 3.0)
    _assert_same_as_run(scenario, seed=3)
    # The seed reaches the disturbance: another seed gives another trajectory.
    other = run_mode(build_setup(scenario), "ideal", 4)
    assert not np.array_equal(other.x, _drive_gym(scenario, 3)[1])


def test_ideal_controller_through_the_gym_env_reproduces_run_mode_on_the_mujoco_rover() -> None:
    _assert_same_as_run(_short(ROVER, 5.0), seed=0)


def test_dm_env_first_episode_is_the_run_of_its_seed() -> None:
    scenario = _short(ODE, 1.0)
    setup = build_setup(scenario)
    log = run_mode(setup, "ideal", 2)
    controller = make_controller(scenario.controller.settings("ideal"), setup.solver)
    controller.reset()
    env = make_dm_env(scenario, seed=2)
    ts = env.reset()
    xs, k = [ts.observation], 0
    while not ts.last():
        decision = controller.decide(k, env.last_info["time"], ts.observation.copy())
        ts = env.step(action_from_schedule(env.stepper, decision.schedule))
        xs.append(ts.observation)
        k += 1
    assert ts.step_type is StepType.LAST and ts.discount == 1.0  # truncation, not failure
    np.testing.assert_array_equal(np.array(xs), np.vstack([log.x_k, log.x[-1:]]))
    # The next step starts a new episode (dm_env's contract), with another seed.
    assert env.step(np.zeros(env.action_spec().shape)).first()
    assert env.last_info["seed"] != 2


def _checked(env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


@pytest.mark.parametrize(
    ("name", "action", "shape"), [(ODE, "schedule", (10, 2)), (ROVER, "hold", (2,))]
)
def test_gymnasium_env_checker_passes(name: str, action: str, shape: tuple) -> None:
    env = make_gym(_short(name, 2.0), seed=0, action=action)
    assert env.action_space.shape == shape
    assert env.observation_space.shape == (4,)
    others = [m for m in _checked(env) if not any(a in m for a in SPACE_ADVICE)]
    assert others == []
    if name == ODE:  # the scenario's input box |u_i| <= 1 bounds the action space
        np.testing.assert_array_equal(env.action_space.low, -np.ones(shape))
        np.testing.assert_array_equal(env.action_space.high, np.ones(shape))


def test_a_plant_failure_terminates_and_a_wrong_action_is_refused() -> None:
    env = make_gym(_short(ODE, 2.0), seed=0, action="hold")
    env.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(2,\) \(one input held"):
        env.step(np.zeros((10, 2)))
    _, reward, terminated, truncated, info = env.step(np.array([np.nan, 0.0]))
    assert terminated and not truncated
    assert info["failure"].startswith("input not finite at t = 0 s")
    assert reward == 0.0 and len(info["t"]) == 1  # no physics step was taken
    with pytest.raises(RuntimeError, match="reset it first"):
        env.step(np.zeros(2))
    dm = make_dm_env(_short(ODE, 2.0), seed=0, action="hold")
    dm.reset()
    ts = dm.step(np.array([np.nan, 0.0]))
    assert ts.last() and ts.discount == 0.0  # termination: no value beyond a failure


class ScenarioDmEnvContract(test_utils.EnvironmentTestMixin, unittest.TestCase):
    """dm_env's own conformance checks (specs of every step, FIRST / LAST sequencing)."""

    def make_object_under_test(self):
        return make_dm_env(_short(ODE, 0.3), seed=0)

    def make_action_sequence(self):
        for _ in range(8):  # 0.3 s of 0.1 s periods: crosses two episode ends
            yield np.zeros(self.environment.action_spec().shape)
