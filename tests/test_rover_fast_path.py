"""The rover plants' fast path against the reference path.

A segment whose inputs are sampled up front runs its physics steps without per-state checks;
the checks then run on the whole segment's rows, and when they cannot rule out a failure the
segment is run again from its start with every state checked as it comes (the per-step loop
that made every rover log so far, ``fast_path = False``). The truth here is that reference:
segments, failures (time and cause), the failure timers and MuJoCo's data after each segment
must be equal byte for byte, for healthy runs and for every failure kind.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.plants.mujoco_rover import MujocoRoverPlant, Params, _FailureRules, build
from rhc.flat import flat_input_to_wrench_scalar
from rhc.models import double_integrator_2d, dynamic_unicycle


class Sampled:
    """A schedule with ``sample`` (the plants then take the fast path), from ``fn(tau)``."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def __call__(self, tau: float) -> np.ndarray:
        return np.asarray(self.fn(tau), dtype=float)

    def sample(self, taus: np.ndarray) -> np.ndarray:
        return np.array([self(tau) for tau in taus.tolist()], dtype=float).reshape(-1, 2)


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


def _data_bits(plant: MujocoRoverPlant) -> bytes:
    d = plant.data
    parts = [d.qpos, d.qvel, d.act, d.ctrl, d.qacc_warmstart, d.sensordata, [d.time]]
    return b"".join(_bits(p) for p in parts) + d.warning.number.tobytes()


def _record_paths(plant: MujocoRoverPlant) -> list[bool]:
    """Wrap the plant's loop so that each call records whether it ran checked."""
    calls: list[bool] = []
    loop = plant._run_steps

    def recorded(schedule, u_all, n, checked):
        calls.append(checked)
        return loop(schedule, u_all, n, checked)

    plant._run_steps = recorded  # type: ignore[method-assign]
    return calls


def _pair(nominal=None, **params) -> tuple[MujocoRoverPlant, MujocoRoverPlant]:
    nominal = nominal or double_integrator_2d()
    fast, checked = build(Params(**params), nominal), build(Params(**params), nominal)
    checked.fast_path = False
    return fast, checked


def _same(a, b) -> None:
    assert _bits(a.t) == _bits(b.t) and _bits(a.x) == _bits(b.x) and _bits(a.u) == _bits(b.u)
    assert set(a.extra) == set(b.extra)
    for key in a.extra:
        assert _bits(a.extra[key]) == _bits(b.extra[key]), key
    assert a.failure == b.failure


def _drive(fast, checked, fn, periods: int, n: int):
    """Both plants through ``periods`` segments of ``n`` steps of ``fn(t)``; the segments,
    the timers and MuJoCo's data compared after each one. Returns the fast plant's
    segments."""
    segs = []
    h = n * fast.dt
    for k in range(periods):
        schedule = Sampled(lambda tau, k=k: fn(k * h + tau))
        a, b = fast.advance(schedule, n), checked.advance(schedule, n)
        _same(a, b)
        assert _data_bits(fast) == _data_bits(checked)
        assert (fast._rules.slip_time, fast._rules.spin_time) == (
            checked._rules.slip_time,
            checked._rules.spin_time,
        )
        assert _bits(fast.measure()) == _bits(checked.measure())
        segs.append(a)
        if a.failure is not None:
            break
    return segs


def test_healthy_runs_take_the_fast_path_and_equal_the_reference() -> None:
    """Lag, bearing losses, a mass mismatch: 30 segments, all unchecked, equal to the checked
    loop."""
    fast, checked = _pair(
        actuator_lag=0.02, wheel_damping=1e-3, wheel_frictionloss=5e-3, mass_factor=1.2
    )
    x0 = np.array([1.0, 0.3, -0.8, 0.1])
    for plant in (fast, checked):
        plant.reset(x0, np.random.default_rng(4))
    paths = _record_paths(fast)

    def u(t: float) -> np.ndarray:
        return np.array([1.5 * math.sin(2.1 * t), 1.2 * math.cos(1.7 * t)])

    segs = _drive(fast, checked, u, 30, 50)
    assert all(s.failure is None for s in segs) and len(segs) == 30
    assert paths == [False] * 30  # never re-run


@pytest.mark.parametrize(
    ("params", "x0", "u", "n", "cause"),
    [
        ({"torque_limit": 30.0}, [0.0, 0.0, 0.0, 0.0], [-60.0, 0.0], 50, "flipped"),
        (
            {"wheel_friction": 0.02, "slip_duration": 0.3},
            [1.0, 0.0, 0.0, 0.0],
            [-5.0, 0.0],
            50,
            "wheels spinning",
        ),
        (
            {"heading_policy": "given", "spin_rate": 2.0, "spin_duration": 0.1},
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0],
            20,
            "chassis spinning",
        ),
        ({"torque_limit": 1e10}, [0.0, 0.0, 0.0, 0.0], [1e12, 1e12], 50, "mjWARN_BADQACC"),
        ({}, [0.0, 0.0, 0.0, 0.0], [math.nan, 0.0], 50, "mjWARN_BADCTRL"),
    ],
)
def test_every_failure_is_found_where_the_checked_loop_finds_it(params, x0, u, n, cause) -> None:
    """Flip, slip and spin (their timers carried over segments of ``n`` steps), MuJoCo's
    divergence and a NaN input: the failing segment is re-run checked and ends exactly as the
    reference does, with the same MuJoCo data afterwards."""
    fast, checked = _pair(**params)
    for plant in (fast, checked):
        plant.reset(np.array(x0), np.random.default_rng(0))
    paths = _record_paths(fast)
    segs = _drive(fast, checked, lambda t: np.array(u), 40, n)
    failure = segs[-1].failure
    assert failure is not None and cause in failure.cause
    assert paths[-2:] == [False, True]  # the failing segment: unchecked, then re-run checked
    assert set(paths[:-2]) <= {False}
    again = fast.advance(Sampled(lambda tau: np.array(u)), n)  # a failed plant stays failed
    assert again.failure == failure and again.u.shape == (0, 2)


@pytest.mark.parametrize("after_measure", [False, True])
def test_a_state_poked_non_finite_is_the_reference_failure(after_measure: bool) -> None:
    """``qvel`` set to NaN between segments: MuJoCo's own check (warning) when the state is
    stepped again, or the plant's non-finite check when the reads were already made."""
    fast, checked = _pair()
    for plant in (fast, checked):
        plant.reset(np.array([1.5, 0.5, 1.25, -1.0]), np.random.default_rng(0))
    schedule = Sampled(lambda tau: np.zeros(2))
    for plant in (fast, checked):
        plant.advance(schedule, 10)
        if after_measure:
            plant.measure()
        plant.data.qvel[2] = np.nan
        if not after_measure:
            plant.physics.fresh = False
    a, b = fast.advance(schedule, 10), checked.advance(schedule, 10)
    _same(a, b)
    assert a.failure is not None
    assert ("non-finite" if after_measure else "mjWARN_BADQVEL") in a.failure.cause
    assert _data_bits(fast) == _data_bits(checked)


def test_the_unicycle_plant_shares_the_loop() -> None:
    """The unicycle plant (wrench input, unwrapped heading) through the same loop: fast and
    checked equal while the heading passes +-pi, segment by segment."""
    fast, checked = _pair(dynamic_unicycle(), measurement="unicycle")
    x0 = np.array([-1.0, 0.5, 3.0, 0.2, 0.0])
    for plant in (fast, checked):
        plant.reset(x0, np.random.default_rng(0))
    paths = _record_paths(fast)
    segs = _drive(fast, checked, lambda t: np.array([2.0, 0.1 + 0.05 * math.sin(t)]), 10, 50)
    heading = np.concatenate([s.x[1:, 2] for s in segs])
    assert heading.max() > math.pi  # unwrapped across the fold
    assert paths == [False] * 10


def test_logged_torques_and_commands_are_mujocos_own() -> None:
    """One-step segments on the fast path: ``wheel_torque`` is ``qfrc_actuator`` of the wheel
    joints read after the step, and the motor commands are the flat map of
    ``rhc.flat.flat_input_to_wrench_scalar`` with the logged heading and yaw rate (the loop
    inlines it), split over the wheels and clipped to the actuator range."""
    plant = build(Params(actuator_lag=0.03), double_integrator_2d())
    plant.reset(np.array([1.0, 0.4, -0.5, -0.2]), np.random.default_rng(1))
    c, f = plant.constants, plant.flat
    dofs = list(plant.index.wheel_dofs)
    lim = plant.params.torque_limit / plant.params.gear
    gear = plant.params.gear * plant.params.nominal_gear_factor
    for k in range(40):
        u = np.array([3.0 * math.sin(0.3 * k), 2.0 * math.cos(0.2 * k)])
        seg = plant.advance(Sampled(lambda tau, u=u: u), 1)
        assert seg.failure is None
        np.testing.assert_array_equal(seg.extra["wheel_torque"][0], plant.data.qfrc_actuator[dofs])
        th, w = float(seg.extra["heading"][0]), float(seg.extra["yaw_rate"][0])
        x = seg.x[0]
        v = math.cos(th) * x[1] + math.sin(th) * x[3]
        force, tq = flat_input_to_wrench_scalar(u[0], u[1], th, v, w, f.mass, f.inertia, f.la)
        half_r, b = 0.5 * c.wheel_radius, c.half_track
        want = [half_r * (force + tq / b) / gear, half_r * (force - tq / b) / gear]
        want = [min(lim, max(-lim, cmd)) for cmd in want]
        assert plant.data.ctrl[list(plant.index.actuators)].tolist() == want


def _check_all(rules: _FailureRules, tilt_cos, slip, w, t0: float = 0.0):
    """The reference: :meth:`_FailureRules.check` state by state (first state not elapsed)."""
    for i in range(len(w)):
        failure = rules.check(t0 + i, i > 0, tilt_cos[i], slip[i, 0], slip[i, 1], w[i])
        if failure is not None:
            return failure
    return None


def test_segment_clear_is_the_per_state_check() -> None:
    """Random segments whose slip and yaw rate cross their thresholds in runs, the timers
    carried from segment to segment: :meth:`_FailureRules.clear` is True exactly when the
    per-state check finds nothing, and then leaves the timers the check leaves (bit for
    bit); a tilt within 1e-9 of the limit is "maybe" (False), never a missed flip."""
    p = Params(slip_duration=0.05, spin_duration=0.08)
    rng = np.random.default_rng(7)
    cleared = failed = 0
    for _ in range(300):
        fast, ref = _FailureRules(p), _FailureRules(p)
        for _ in range(6):
            k = 26
            above = rng.random() < 0.5
            runs = np.repeat(rng.random(k // 2) < (0.8 if above else 0.1), 2)
            slip = np.where(runs[:, None], 0.7, 0.1) * rng.choice([-1.0, 1.0], (k, 2))
            w = np.where(np.roll(runs, 3), 11.0, 2.0) * rng.choice([-1.0, 1.0], k)
            tilt_cos = np.full(k, 0.99)
            ref_failure = _check_all(ref, tilt_cos, slip, w)
            ok = fast.clear(tilt_cos, slip, w)
            assert ok == (ref_failure is None)
            if not ok:
                failed += 1
                break
            cleared += 1
            assert (fast.slip_time, fast.spin_time) == (ref.slip_time, ref.spin_time)
    assert cleared > 100 and failed > 30  # both outcomes were exercised
    limit = math.cos(p.max_tilt)
    for c in (limit + 2e-9, 0.5 * (1.0 + limit), limit + 1e-10, limit, limit - 1e-12, math.nan):
        tilt = np.array([0.99, c, 0.99])
        flip = _check_all(_FailureRules(p), tilt, np.zeros((3, 2)), np.zeros(3))
        clear = _FailureRules(p).clear(tilt, np.zeros((3, 2)), np.zeros(3))
        assert not (clear and flip is not None)  # never a missed flip
        assert clear == (c >= limit + 1e-9)  # the margin: "maybe" within it


def test_fast_path_needs_a_sampled_schedule_and_no_disturbance() -> None:
    """A plain callable (called per step) and a disturbance (it may draw at each call, so no
    step may run twice) take the checked loop."""

    class Push:
        def reset(self, rng: np.random.Generator) -> None:
            pass

        def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
            return np.array([0.0, 0.1, 0.0, 0.0])

    plant = build(Params(), double_integrator_2d(), Push())
    plant.reset(np.zeros(4), np.random.default_rng(0))
    paths = _record_paths(plant)
    plant.advance(Sampled(lambda tau: np.zeros(2)), 5)
    bare = build(Params(), double_integrator_2d())
    bare.reset(np.zeros(4), np.random.default_rng(0))
    bare_paths = _record_paths(bare)
    bare.advance(lambda tau: np.zeros(2), 5)
    bare.advance(Sampled(lambda tau: np.zeros(2)), 5)
    assert paths == [True] and bare_paths == [True, False]
