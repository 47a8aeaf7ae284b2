"""The MuJoCo rover plant: signs, effective parameters, the ideal-rover oracle, determinism,
disturbance forces and failure detection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from harness.plants.base import Plant
from harness.plants.mujoco_rover import MujocoRoverPlant, Params, build
from rhc.models import double_integrator_2d, dynamic_unicycle

X0 = np.array([1.5, 0.5, 1.25, -1.0])


def _plant(**kw: object) -> MujocoRoverPlant:
    return build(Params(**kw), double_integrator_2d())


def _u_smooth(t: float) -> np.ndarray:
    """A bounded smooth input (|u_i| <= 0.5 m/s^2), well inside traction and torque limits."""
    return np.array([0.5 * math.sin(1.3 * t), 0.4 * math.cos(0.7 * t)])


def _run(plant: MujocoRoverPlant, u, periods: int, n: int = 250) -> dict[str, np.ndarray]:
    h = n * plant.dt
    segs = [plant.advance(lambda tau, k=k: u(k * h + tau), n) for k in range(periods)]
    out = {
        "t": np.concatenate([segs[0].t[:1]] + [s.t[1:] for s in segs]),
        "x": np.concatenate([segs[0].x[:1]] + [s.x[1:] for s in segs]),
        "u": np.concatenate([s.u for s in segs]),
    }
    for key in segs[0].extra:
        out[key] = np.concatenate([s.extra[key] for s in segs])
    return out


def _push(plant: MujocoRoverPlant, ctrl_right: float, ctrl_left: float, steps: int) -> None:
    """Raw MuJoCo: hold the two motor commands (N m at gear 1) for ``steps`` steps."""
    import mujoco

    m, d = plant.model, plant.data
    d.ctrl[m.actuator("rover/right_motor").id] = ctrl_right
    d.ctrl[m.actuator("rover/left_motor").id] = ctrl_left
    for _ in range(steps):
        mujoco.mj_step(m, d)
    plant.physics.fresh = False  # raw stepping bypassed the plant's step bookkeeping


def test_plant_satisfies_the_protocol_and_places_x0_exactly() -> None:
    plant = _plant()
    assert isinstance(plant, Plant)
    plant.reset(X0, np.random.default_rng(0))
    # placement is kinematic: the measured state is x0 up to the settled contact height
    np.testing.assert_allclose(plant.measure(), X0, atol=1e-9)
    assert plant.time == 0.0
    assert plant.heading == pytest.approx(math.atan2(-1.0, 0.5))  # from_velocity policy
    plant.reset(np.array([1.0, 0.0, 1.0, 0.0]), np.random.default_rng(0))
    assert plant.heading == pytest.approx(math.atan2(-1.0, -1.0))  # at rest: toward the target


def test_sign_straight_push_and_spin() -> None:
    """Positive torque on both wheels rolls forward; right > left turns counter-clockwise."""
    plant = _plant()
    plant.reset(np.array([0.2, 0.0, 0.0, 0.0]), np.random.default_rng(0))  # heading 0 (+x)
    assert plant.heading == pytest.approx(math.pi)  # toward the origin from (0.2, 0)
    plant = _plant(heading_policy="given", initial_heading=0.0)
    plant.reset(np.array([0.2, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    _push(plant, 0.2, 0.2, 250)
    x = plant.measure()
    assert x[1] > 0.3 and abs(x[3]) < 1e-6 and abs(plant.heading) < 1e-6
    plant.reset(np.array([0.2, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    _push(plant, 0.1, -0.1, 250)  # w' = 2 (0.1) b / (r J_eff) ~ 7 rad/s^2 for 0.5 s
    assert plant.heading > 0.5  # counter-clockwise: tau = (tau_r - tau_l) b / r > 0
    assert plant.measure()[3] > 0.0  # the off-axis point swings to +y


def test_effective_parameters_from_free_rolling_and_spinning() -> None:
    """F = M_eff a and tau = J_eff w' measured on the rolling rover (not read from the model).

    Tolerance 1 %: the soft contact lets the wheels creep a little under load, and the
    chassis pitches slightly while the torque is on.
    """
    plant = _plant(heading_policy="given", initial_heading=0.0)
    c = plant.constants
    tq = 0.15  # N m per wheel, far below the traction limit
    plant.reset(np.array([0.2, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    _push(plant, tq, tq, 50)  # let contacts and pitch settle under torque
    v0, t0 = plant.measure()[1], plant.data.time
    _push(plant, tq, tq, 250)
    a = (plant.measure()[1] - v0) / (plant.data.time - t0)
    assert 2 * tq / c.wheel_radius / a == pytest.approx(c.m_eff, rel=0.01)
    plant.reset(np.array([0.2, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    _push(plant, tq, -tq, 50)
    plant.measure()  # mj_step1: the yaw rate read below is current, not one step stale
    w0, t0 = plant._read()[3], plant.data.time
    _push(plant, tq, -tq, 100)
    plant.measure()
    w_dot = (plant._read()[3] - w0) / (plant.data.time - t0)
    tau = 2 * tq * c.half_track / c.wheel_radius
    assert tau / w_dot == pytest.approx(c.j_eff, rel=0.01)


def test_ideal_rover_is_the_double_integrator() -> None:
    """No unmodelled effects: measured p'' equals the commanded u, and the off-axis point
    follows the ODE double integrator driven by the same u(t).

    mean |g| < 0.01 m/s^2 after the first step: the residual is the soft contacts' creep and
    the chassis roll/pitch under acceleration (measured 0.0035 mean); the very first step
    carries the contact transient of setting the initial velocity (0.02 m/s^2). Over 4 s a
    mismatch of that size integrates to at most ~0.02 m/s and ~0.04 m, hence the bounds.
    """
    plant = _plant()
    plant.reset(X0, np.random.default_rng(0))
    log = _run(plant, _u_smooth, periods=8)
    assert all(np.isfinite(v).all() for v in log.values())
    g = np.linalg.norm(log["g"], axis=1)
    assert g[1:].mean() < 0.01
    assert np.percentile(g[1:], 95) < 0.02
    np.testing.assert_allclose(log["accel"] - log["u"], log["g"], atol=1e-12)
    sol = solve_ivp(
        lambda t, x: [x[1], _u_smooth(t)[0], x[3], _u_smooth(t)[1]],
        (0.0, log["t"][-1]), X0, rtol=1e-10, atol=1e-12, dense_output=True,
    )  # fmt: skip
    err = np.abs(log["x"] - sol.sol(log["t"]).T).max(axis=0)
    assert err[[0, 2]].max() < 0.03  # m
    assert err[[1, 3]].max() < 0.02  # m/s
    # the torque needed stays far from the 0.6 N m limit: no clipping happened
    assert np.abs(log["wheel_torque"]).max() < 0.2


def test_a_lagging_motor_is_seen_in_g() -> None:
    """A 100 ms actuator lag must show up as a mismatch an order above the ideal rover's."""
    ideal, lag = _plant(), _plant(actuator_lag=0.1)
    stats = []
    for plant in (ideal, lag):
        plant.reset(X0, np.random.default_rng(0))
        g = np.linalg.norm(_run(plant, _u_smooth, periods=4)["g"], axis=1)
        stats.append(g[250:].mean())
    assert stats[1] > 5 * stats[0]
    assert stats[1] > 0.02  # lag 0.1 s x |u'| ~ 0.65 m/s^3 gives ~0.04 m/s^2


def test_same_seed_same_arrays_other_seed_other_heading() -> None:
    logs = []
    for seed in (7, 7, 8):
        plant = _plant(heading_noise=0.2, actuator_lag=0.02, wheel_frictionloss=0.005)
        plant.reset(X0, np.random.default_rng(seed))
        logs.append(_run(plant, _u_smooth, periods=2))
    for key in logs[0]:
        np.testing.assert_array_equal(logs[0][key], logs[1][key], err_msg=key)
    assert logs[0]["heading"][0] != logs[2]["heading"][0]


class _ConstantAccel:
    """A Disturbance adding a constant ``d`` to x2' and x4'."""

    def __init__(self, d2: float, d4: float) -> None:
        self.d = np.array([0.0, d2, 0.0, d4])

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.d


def test_disturbance_force_at_the_offaxis_point() -> None:
    """A disturbance d becomes the force M_eff d at the off-axis point: along the heading it
    accelerates p by d; across it turns the rover about the axle, p'' = M_eff La^2 / J_eff d.
    Tolerance 5 %: the ideal rover's own mismatch (~0.004 m/s^2) on a 0.2 m/s^2 signal."""
    p = Params(heading_policy="given", initial_heading=0.0)
    for d2, d4 in ((0.2, 0.0), (0.0, 0.2)):
        plant = build(p, double_integrator_2d(), _ConstantAccel(d2, d4))
        plant.reset(np.zeros(4), np.random.default_rng(0))
        log = _run(plant, lambda t: np.zeros(2), periods=1, n=50)
        g = log["g"][5:].mean(axis=0)  # heading stays ~0 over 0.1 s
        c = plant.constants
        expect = np.array([d2, d4 * c.m_eff * c.la**2 / c.j_eff])
        np.testing.assert_allclose(g, expect, rtol=0.05, atol=0.005)
        np.testing.assert_allclose(log["external_force"][0], [c.m_eff * d2, c.m_eff * d4])


def test_nan_state_is_a_failure_with_time_and_cause() -> None:
    plant = _plant()
    plant.reset(X0, np.random.default_rng(0))
    plant.advance(lambda tau: np.zeros(2), 10)
    plant.data.qvel[2] = np.nan
    plant.physics.fresh = False  # let MuJoCo's own check see it: it resets and warns
    seg = plant.advance(lambda tau: np.zeros(2), 10)
    assert seg.failure is not None
    assert seg.failure.time == pytest.approx(0.02)
    assert "mjWARN_BADQVEL" in seg.failure.cause
    assert seg.t.shape == (1,) and seg.u.shape == (0, 2)  # no data from after the failure
    again = plant.advance(lambda tau: np.zeros(2), 10)  # a failed plant stays failed
    assert again.failure == seg.failure and again.u.shape == (0, 2)
    assert again.extra["qpos"].shape == (1, 9) and again.extra["g"].shape == (0, 2)
    plant = _plant()
    plant.reset(X0, np.random.default_rng(0))
    plant.measure()
    plant.data.qvel[2] = np.nan  # after the step's reads: caught as a non-finite state
    seg = plant.advance(lambda tau: np.zeros(2), 10)
    assert seg.failure is not None and "non-finite" in seg.failure.cause


def test_absurd_torque_diverges_and_is_reported_never_a_silent_reset() -> None:
    plant = _plant(torque_limit=1e10)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([1e12, 1e12]), 100)
    assert seg.failure is not None and "mjWARN_BADQACC" in seg.failure.cause
    assert seg.failure.time == pytest.approx(plant.dt)
    assert len(seg.t) == 1  # the reset state is not reported as data


def test_flip_is_detected() -> None:
    """A 30 N m wheel torque rears the chassis over (the motors' reaction torque)."""
    plant = _plant(torque_limit=30.0)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([-60.0, 0.0]), 500)
    assert seg.failure is not None and "flipped" in seg.failure.cause
    assert 0.0 < seg.failure.time < 0.5
    assert seg.t[-1] == pytest.approx(seg.failure.time)  # data kept up to the failure


def test_wheels_spinning_in_place_are_detected() -> None:
    """On ice (wheel friction 0.02) full torque spins the wheels without moving the rover."""
    plant = _plant(wheel_friction=0.02, slip_duration=0.3)
    plant.reset(np.array([1.0, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([-5.0, 0.0]), 500)
    assert seg.failure is not None and "wheels spinning" in seg.failure.cause
    assert 0.3 < seg.failure.time < 1.0


def test_alignment_turns_on_the_spot_before_t0() -> None:
    """Start facing away (heading error 180 deg) and align for 2 s: at t = 0 the rover faces
    the target and the off-axis point is at x0 (1 cm: residual PD error of the turn)."""
    x0 = np.array([1.5, 0.0, 1.25, 0.0])
    goal = math.atan2(-1.25, -1.5)
    plant = _plant(heading_policy="given", initial_heading=goal + math.pi, align_time=2.0)
    plant.reset(x0, np.random.default_rng(0))
    assert plant.time == 0.0
    assert abs(math.remainder(plant.heading - goal, 2 * math.pi)) < 0.05
    np.testing.assert_allclose(plant.measure(), x0, atol=0.01)
    with pytest.raises(ValueError, match="align_time = 2.0 s needs a zero initial velocity"):
        plant.reset(X0, np.random.default_rng(0))


def test_invalid_params_and_models_are_rejected() -> None:
    with pytest.raises(ValueError, match="heading_policy must be one of"):
        Params(heading_policy="random")
    with pytest.raises(ValueError, match=r"Params.dt must be in \(0, 0.01\] s, got 0.05"):
        Params(dt=0.05)
    with pytest.raises(ValueError, match="nominal model 'dynamic_unicycle' has nx = 5"):
        build(Params(), dynamic_unicycle())
    with pytest.raises(ValueError, match=r"x0 must be a finite"):
        _plant().reset(np.array([0.0, np.nan, 0.0, 0.0]), np.random.default_rng(0))


def test_rover_scenario_runs_through_the_runner() -> None:
    """rover_ideal_v1 for 2 s in the ideal mode: the log is complete and the point moves
    as the controller asked (measured p'' - u is the logged g to rounding)."""
    import dataclasses

    from harness.experiment import run_scenario
    from harness.scenario import load_scenario

    sc = load_scenario("rover_ideal_v1")
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration=2.0))
    log = run_scenario(sc, "ideal", 0)
    assert log.failure is None
    assert log.extra["qpos"].shape == (log.t.shape[0], 9)
    assert log.extra["g"].shape == log.u.shape
    accel = np.diff(log.x[:, [1, 3]], axis=0) / log.dt
    np.testing.assert_allclose(accel - log.u, log.extra["g"], atol=1e-9)
    assert np.abs(log.extra["g"][1:]).mean() < 0.01  # ideal rover: see the oracle test
    assert np.linalg.norm(log.x[-1]) < np.linalg.norm(log.x[0])


def test_chassis_spin_is_detected() -> None:
    """Moving sideways at 1 m/s with La = 0.2 m starts the rover turning at w = 5 rad/s, and
    u = 0 keeps it turning (the heading's zero dynamics: La w' = -v w with v = 0). With a
    2 rad/s threshold held for 0.1 s that is reported as a spin after 0.1 s."""
    plant = _plant(heading_policy="given", initial_heading=0.0, spin_rate=2.0, spin_duration=0.1)
    plant.reset(np.array([0.0, 0.0, 0.0, 1.0]), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.zeros(2), 250)
    assert seg.failure is not None and "chassis spinning" in seg.failure.cause
    assert seg.failure.time == pytest.approx(0.1, abs=2 * plant.dt)


def _reads_from_python(plant: MujocoRoverPlant) -> tuple[np.ndarray, float, float, np.ndarray]:
    """``x``, heading, yaw rate and wheel slip read with one MuJoCo call per quantity."""
    import mujoco

    m, d, idx = plant.model, plant.data, plant.index
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, idx.offaxis_site, vel, 0)
    p = d.site_xpos[idx.offaxis_site]
    x = np.array([p[0], vel[3], p[1], vel[4]])
    xm = d.xmat[idx.chassis_body]
    th = math.atan2(xm[3], xm[0])
    w = float(vel[2])
    e = np.array([math.cos(th), math.sin(th)])
    slip = np.empty(2)
    for k, (body, dof) in enumerate(zip(idx.wheel_bodies, idx.wheel_dofs, strict=True)):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
        slip[k] = d.qvel[dof] * plant.constants.wheel_radius - float(e @ vel[3:5])
    return x, th, w, slip


def test_per_step_reads_equal_direct_mujoco_queries_bit_for_bit() -> None:
    """The plant reads its state through frame sensors evaluated inside mj_step1; they must
    equal mj_objectVelocity / site_xpos / xmat queried from Python exactly (no tolerance),
    so that every logged channel is the one a direct read would give."""
    plant = _plant(actuator_lag=0.05, wheel_damping=1e-3, wheel_frictionloss=5e-3)
    plant.reset(X0, np.random.default_rng(3))
    for k in range(60):
        plant.measure()  # mj_step1 of this step (the advance reuses it)
        x, th, w, slip = _reads_from_python(plant)
        seg = plant.advance(lambda tau, k=k: _u_smooth(k * plant.dt + tau) * 4.0, 1)
        np.testing.assert_array_equal(seg.x[0], x)
        assert seg.extra["heading"][0] == th and seg.extra["yaw_rate"][0] == w
        np.testing.assert_array_equal(seg.extra["wheel_slip"][0], slip)
    # one long segment equals the same steps taken one at a time
    a, b = _plant(), _plant()
    a.reset(X0, np.random.default_rng(0))
    b.reset(X0, np.random.default_rng(0))
    long = a.advance(lambda tau: _u_smooth(tau), 40)
    short = [b.advance(lambda tau, k=k: _u_smooth(k * b.dt + tau), 1) for k in range(40)]
    np.testing.assert_array_equal(
        long.x, np.concatenate([short[0].x[:1]] + [s.x[1:] for s in short])
    )
    for key in ("wheel_slip", "qpos", "heading"):
        whole = np.concatenate([short[0].extra[key][:1]] + [s.extra[key][1:] for s in short])
        np.testing.assert_array_equal(long.extra[key], whole)
    np.testing.assert_array_equal(
        long.extra["wheel_torque"], np.concatenate([s.extra["wheel_torque"] for s in short])
    )
