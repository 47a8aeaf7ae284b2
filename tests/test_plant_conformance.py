"""One conformance suite over every registered plant kind, and proof that it catches
broken plants (each toy plant below breaks exactly one rule of the contract)."""

from __future__ import annotations

import numpy as np
import pytest

from harness.plants import PLANTS, build_plant, params_type
from harness.plants.base import PlantFailure, PlantSegment, check_n_steps, stopped_segment
from harness.plants.conformance import (
    CheckSettings,
    PlantConformanceError,
    check_plant,
    plant_problems,
)
from harness.plants.disturbances import make_disturbance
from rhc.models import double_integrator_2d

NOMINAL = double_integrator_2d()
X0 = np.array([0.3, 0.1, -0.2, 0.05])


def _factory(kind: str, noisy: bool):
    """Plant ``kind`` with its default parameters; ``noisy``: plus a uniform random
    disturbance, which draws its realisation from the reset's generator."""

    def build():
        disturbance = make_disturbance("uniform_random", {"amp": 0.2}) if noisy else None
        return build_plant(kind, params_type(kind)(), NOMINAL, disturbance)

    return build


@pytest.mark.parametrize("noisy", [False, True], ids=["deterministic", "random"])
@pytest.mark.parametrize("kind", sorted(PLANTS))
def test_every_registered_plant_keeps_the_contract(kind: str, noisy: bool) -> None:
    # a plant of several rovers (nx = 4 N) gets X0 for each rover, 1.2 m apart in y
    nx = params_type(kind)().n_rovers * 4 if kind == "mujoco_formation" else X0.size
    x0 = np.concatenate([X0 + [0.0, 0.0, 1.2 * k, 0.0] for k in range(nx // X0.size)])
    check_plant(_factory(kind, noisy), x0, CheckSettings(random=noisy, n_steps=12))


# -- a correct toy plant and broken variants of it ------------------------------------------


class _Toy:
    """A correct plant: the 1D double integrator with input held over each step (exact
    zero-order-hold update), a random initial velocity offset when ``noise > 0``, and a
    failure on a non-finite input."""

    dt, nx, nu = 0.05, 2, 1

    def __init__(self, noise: float = 0.0) -> None:
        self.noise = noise
        self.reset(np.zeros(2), np.random.default_rng(0))

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        self.x = np.array(x0, dtype=float)
        self.x[1] += self.noise * rng.standard_normal()
        self.k = 0
        self.failure: PlantFailure | None = None

    @property
    def time(self) -> float:
        return self.k * self.dt

    def measure(self) -> np.ndarray:
        return self.x.copy()

    def _step(self, x: np.ndarray, u: float) -> np.ndarray:
        dt = self.dt
        return np.array([x[0] + dt * x[1] + 0.5 * dt * dt * u, x[1] + dt * u])

    def _u(self, schedule, i: int) -> float:
        return float(np.asarray(schedule(i * self.dt), dtype=float)[0])

    def advance(self, schedule, n_steps: int) -> PlantSegment:
        n = check_n_steps(n_steps)
        if self.failure is not None:
            return stopped_segment(self.time, self.x, 1, self.failure, {}, {})
        t, xs, us = [self.time], [self.x.copy()], []
        for i in range(n):
            u = self._u(schedule, i)
            if not np.isfinite(u):
                self.failure = PlantFailure(self.time, "input not finite")
                break
            self.x = self._step(self.x, u)
            self.k += 1
            t.append(self.time)
            xs.append(self.x.copy())
            us.append([u])
        return PlantSegment(
            t=np.array(t),
            x=np.array(xs),
            u=np.array(us).reshape(len(us), 1),
            failure=self.failure,
        )


class _SamplesMidStep(_Toy):
    """Evaluates the schedule in the middle of each step (input not held from i dt)."""

    def _u(self, schedule, i: int) -> float:
        return float(np.asarray(schedule((i + 0.5) * self.dt), dtype=float)[0])


class _DriftingClock(_Toy):
    """Reports a time grid that drifts by 1e-6 s per step."""

    @property
    def time(self) -> float:
        return self.k * (self.dt + 1e-6)


class _LeakyReset(_Toy):
    """Keeps the step counter across reset (state leaks from one run into the next)."""

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        k = getattr(self, "k", 0)
        super().reset(x0, rng)
        self.k = k


class _HiddenRandom(_Toy):
    """Draws its noise from a global generator, not from the reset's."""

    _global = np.random.default_rng(1234)

    def __init__(self) -> None:
        super().__init__(noise=0.1)

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        super().reset(x0, np.random.default_rng(int(self._global.integers(1 << 30))))


class _Forgetful(_Toy):
    """Runs on after a failure instead of staying stopped."""

    def advance(self, schedule, n_steps: int) -> PlantSegment:
        self.failure = None
        return super().advance(schedule, n_steps)


class _Raising(_Toy):
    """Raises on a non-finite input instead of reporting a PlantFailure."""

    def _u(self, schedule, i: int) -> float:
        u = super()._u(schedule, i)
        if not np.isfinite(u):
            raise FloatingPointError("input is NaN")
        return u


class _StaleMeasure(_Toy):
    """measure() returns the state one step old."""

    def advance(self, schedule, n_steps: int) -> PlantSegment:
        seg = super().advance(schedule, n_steps)
        self._old = seg.x[-2].copy() if len(seg.x) > 1 else self.x.copy()
        return seg

    def measure(self) -> np.ndarray:
        return getattr(self, "_old", self.x).copy()


class _AcceptsZeroSteps(_Toy):
    """Takes advance(schedule, 0) (and 1.5) without complaint."""

    def advance(self, schedule, n_steps) -> PlantSegment:
        if not n_steps or n_steps != int(n_steps):
            return PlantSegment(t=np.array([self.time]), x=self.x[None].copy(), u=np.zeros((0, 1)))
        return super().advance(schedule, n_steps)


class _Float32(_Toy):
    """Returns float32 states."""

    def advance(self, schedule, n_steps: int) -> PlantSegment:
        seg = super().advance(schedule, n_steps)
        return PlantSegment(t=seg.t, x=seg.x.astype(np.float32), u=seg.u, failure=seg.failure)


def test_a_correct_toy_plant_passes_and_its_steps_are_the_exact_zoh_solution() -> None:
    x0, settings = np.array([1.0, -0.5]), CheckSettings(random=False)
    assert plant_problems(_Toy, x0, settings) == []
    assert plant_problems(lambda: _Toy(noise=0.1), x0, CheckSettings(random=True)) == []
    # independent truth for the toy itself: x(t) = x0 + v0 t + u t^2 / 2 at constant u
    plant = _Toy()
    plant.reset(np.array([1.0, -0.5]), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([2.0]), 20)
    t = seg.t
    np.testing.assert_allclose(seg.x[:, 0], 1.0 - 0.5 * t + t**2, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("broken", "random", "expected"),
    [
        (_SamplesMidStep, False, "the schedule must be asked only at the step starts i dt"),
        (_DriftingClock, False, "t[1] must be t[0] + 1 dt"),
        (_LeakyReset, False, "time after reset must be 0.0 s"),
        (_HiddenRandom, True, "two fresh plants with seed 0 differ: segment 0 differs in x"),
        (_Forgetful, False, "advance 1 after the failure: must carry the same failure"),
        (_Raising, False, "raised FloatingPointError: input is NaN"),
        (_StaleMeasure, False, "measure() after advance must equal x[-1]"),
        (_AcceptsZeroSteps, False, "advance(schedule, 0) must raise ValueError"),
        (_Float32, False, "segment.x must be float64"),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else None,
)
def test_the_check_catches_a_broken_plant(broken: type, random: bool, expected: str) -> None:
    settings = CheckSettings(random=random)
    problems = plant_problems(broken, np.array([1.0, -0.5]), settings)
    assert any(expected in p for p in problems), problems
    with pytest.raises(PlantConformanceError, match="breaks the plant contract"):
        check_plant(broken, np.array([1.0, -0.5]), settings)


def test_a_deterministic_plant_claimed_random_is_caught() -> None:
    problems = plant_problems(_Toy, np.array([1.0, -0.5]), CheckSettings(random=True))
    assert problems == [
        "determinism: seeds 0 and 1 give identical segments, expected different ones (random=True)"
    ]


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="CheckSettings.n_steps must be an integer >= 1, got 0"):
        CheckSettings(n_steps=0)
    with pytest.raises(ValueError, match=r"seeds must be two different integers, got \(3, 3\)"):
        CheckSettings(seeds=(3, 3))
