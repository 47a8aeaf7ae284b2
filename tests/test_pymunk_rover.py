"""The pymunk rover against closed-form truth: exact flat map, damping, lag, limits, failures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness.plants import pymunk_rover as pr
from harness.plants.base import Plant
from rhc.models import double_integrator_2d, van_der_pol

NOMINAL = double_integrator_2d()


def _plant(params: pr.Params, x0=(0.0, 1.0, 0.0, 0.0), disturbance=None, seed: int = 0):
    plant = pr.build(params, NOMINAL, disturbance)
    plant.reset(np.array(x0, dtype=float), np.random.default_rng(seed))
    return plant


def _const(u1: float, u2: float):
    u = np.array([u1, u2])
    return lambda tau: u


def test_is_a_plant_and_reports_nominal_coordinates():
    plant = _plant(pr.Params.ideal())
    assert isinstance(plant, Plant)
    np.testing.assert_allclose(plant.measure(), [0.0, 1.0, 0.0, 0.0], atol=1e-12)


def test_ideal_rover_measured_acceleration_equals_command():
    plant = _plant(pr.Params.ideal(dt=0.001))

    def sched(tau: float) -> np.ndarray:
        return np.array([0.4 * math.cos(1.3 * tau), 0.3 * math.sin(2.0 * tau)])

    seg = plant.advance(sched, 3000)
    assert seg.failure is None
    g = seg.extra["g"]
    assert g.shape == (3000, 2)
    # Explicit time stepping: p'' over one step differs from u by O(dt) (jerk, w^2 and v w terms
    # of order 1 here), i.e. ~1e-3 m/s^2 at dt = 1 ms; a real model error is >= 1e-2.
    assert np.max(np.abs(g)) < 2e-3
    np.testing.assert_allclose(seg.extra["accel"], seg.u + g, atol=1e-12)


def test_ideal_closed_loop_follows_double_integrator():
    """A feedback loop on the rover, replayed open loop on the exact double integrator."""
    dt = 0.0005
    plant = _plant(pr.Params.ideal(dt=dt), x0=(1.0, 0.3, -0.8, 0.2))
    k_p, k_d = 1.0, 1.7
    n_per, periods = 100, 80  # h = 0.05 s, 4 s of closed loop
    xs, us = [plant.measure()], []
    for _ in range(periods):
        xk = plant.measure()
        u = np.array([-k_p * xk[0] - k_d * xk[1], -k_p * xk[2] - k_d * xk[3]])
        seg = plant.advance(_const(*u), n_per)
        assert seg.failure is None
        xs.append(seg.x[-1])
        us.append(u)
    # Exact ZOH solution of x1' = x2, x2' = u over each period (closed form).
    z = np.array(xs[0])
    h = n_per * dt
    replay = [z.copy()]
    for u in us:
        z = np.array(
            [
                z[0] + h * z[1] + 0.5 * h * h * u[0],
                z[1] + h * u[0],
                z[2] + h * z[3] + 0.5 * h * h * u[1],
                z[3] + h * u[1],
            ]
        )
        replay.append(z.copy())
    # The state converges (the PD loop works on the rover) ...
    assert np.linalg.norm(xs[-1]) < 0.1 * np.linalg.norm(xs[0])
    # ... and the rover's trajectory is the double integrator's up to the first-order time
    # stepping of the physics engine: explicit position update lags by |u| dt / 2 per second
    # (|u| <= 1.5 m/s^2 -> <= 4e-4 m/s, <= 1.5e-3 m over 4 s), velocity error ~1e-3 m/s.
    np.testing.assert_allclose(np.array(xs), np.array(replay), atol=2e-3)


def test_linear_damping_gives_drag_along_motion():
    c = 0.6  # N s/m
    params = pr.Params.ideal(linear_damping=c)
    plant = _plant(params, x0=(0.0, 1.0, 0.0, 0.0))
    seg = plant.advance(_const(0.0, 0.0), 500)
    g = seg.extra["g"]
    v = seg.x[:-1, 1]
    # Straight line, u = 0: p'' = -(c/M) v exactly in continuous time; Euler step -> rel 1e-3.
    np.testing.assert_allclose(g[:, 0], -(c / params.mass) * v, rtol=2e-3)
    np.testing.assert_allclose(g[:, 1], 0.0, atol=1e-9)
    assert np.all(g[:, 0] < 0)


def test_wheel_damping_and_rolling_resistance_closed_form():
    cw, crr = 0.05, 0.02
    params = pr.Params.ideal(wheel_damping=cw, rolling_resistance=crr)
    plant = _plant(params, x0=(0.0, 0.0, 0.0, 0.8), seed=1)  # heading +y
    seg = plant.advance(_const(0.0, 0.0), 400)
    g = seg.extra["g"]
    v = seg.x[:-1, 3]
    load = params.wheel_load_fraction * params.mass * params.gravity
    tanh = np.tanh(v / params.rolling_speed_scale)
    expected = -(2 * cw * v + crr * load * tanh) / params.mass
    # Each wheel: -c_w v - c_rr (N/2) tanh(v/eps); Euler step error -> rel 1e-3.
    np.testing.assert_allclose(g[:, 1], expected, rtol=2e-3)
    np.testing.assert_allclose(g[:, 0], 0.0, atol=1e-9)


def test_angular_damping_gives_lateral_error_closed_form():
    c = 0.02  # N m s/rad
    params = pr.Params.ideal(angular_damping=c, initial_heading=0.0)
    plant = _plant(params, x0=(0.0, 0.0, 0.0, 0.2))  # heading 0, p moving sideways: w = 1 rad/s
    seg = plant.advance(_const(0.0, 0.0), 300)
    th = seg.extra["pose"][:-1, 2]
    cth, sth = np.cos(th), np.sin(th)
    w = (-sth * seg.x[:-1, 1] + cth * seg.x[:-1, 3]) / params.la
    # u = 0: the flat map asks tau = J(-v w)/La, damping adds -c w, so in the body frame
    # p'' - u = [0, -La c w / J]. Euler step error -> rel 1e-2 at dt = 2 ms, w ~ 1 rad/s.
    lateral = -params.la * c * w / params.inertia
    expected = np.column_stack([-sth * lateral, cth * lateral])
    np.testing.assert_allclose(seg.extra["g"], expected, atol=1e-2 * np.abs(lateral).max())
    assert np.all(lateral < 0)


def test_actuator_lag_step_response():
    lag = 0.05  # s
    params = pr.Params.ideal(actuator_lag=lag, dt=0.001)
    plant = _plant(params, x0=(0.0, 0.0, 0.0, 0.0))  # at rest, heading 0
    seg = plant.advance(_const(1.0, 0.0), 200)
    t = seg.t[:-1] - seg.t[0]
    # Discrete first-order lag: a_i = u (1 - exp(-(i+1) dt / T)) exactly per step.
    expected = 1.0 - np.exp(-(np.arange(200) + 1) * params.dt / lag)
    np.testing.assert_allclose(seg.extra["accel"][:, 0], expected, atol=1e-9)
    assert t[-1] > 3 * lag


def test_torque_limit_caps_acceleration():
    lim = 0.1  # N m per wheel
    params = pr.Params.ideal(torque_limit=lim)
    plant = _plant(params, x0=(0.0, 0.0, 0.0, 0.0))
    seg = plant.advance(_const(5.0, 0.0), 100)
    # Two wheels at the limit: a = 2 lim / (r_w M).
    cap = 2 * lim / (params.wheel_radius * params.mass)
    np.testing.assert_allclose(seg.extra["accel"][:, 0], cap, rtol=1e-9)
    np.testing.assert_allclose(seg.extra["wheel_torque"], lim, rtol=1e-12)


def test_traction_limit_caps_acceleration():
    mu = 0.3
    params = pr.Params.ideal(wheel_friction=mu)
    plant = _plant(params, x0=(0.0, 0.0, 0.0, 0.0))
    seg = plant.advance(_const(10.0, 0.0), 100)
    # Coulomb traction on the driven wheels: a = mu * load_fraction * g0.
    np.testing.assert_allclose(
        seg.extra["accel"][:, 0], mu * params.wheel_load_fraction * params.gravity, rtol=1e-9
    )


def test_nominal_mass_mismatch_scales_acceleration():
    params = pr.Params.ideal(nominal_mass_scale=1.25)
    plant = _plant(params, x0=(0.0, 0.5, 0.0, 0.0))
    seg = plant.advance(_const(0.4, 0.0), 100)
    # Straight line: F = M_nom u, so p'' = (M_nom / M) u; g = 0.25 u.
    np.testing.assert_allclose(seg.extra["g"][:, 0], 0.25 * 0.4, rtol=1e-9)


def test_sideslip_when_lateral_friction_is_exceeded():
    mu = 0.1
    params = pr.Params.ideal(wheel_friction=mu)
    plant = _plant(params, x0=(0.0, 2.0, 0.0, 0.0))
    # Ask for a tight left turn: centripetal need v w far above mu * g0 * load fraction.
    plant.advance(_const(0.0, 3.0), 300)
    th, v, w = plant._heading_speed_rate()
    body = plant._body
    c, s = math.cos(th), math.sin(th)
    vx, vy = body.velocity
    lateral = -s * vx + c * vy  # axle on the centre of mass here
    assert abs(lateral) > 0.05  # the axle moves sideways: it skids
    ideal = _plant(pr.Params.ideal(), x0=(0.0, 2.0, 0.0, 0.0))
    ideal.advance(_const(0.0, 3.0), 300)
    th_i = ideal.unicycle_state()[2]
    bx, by = ideal._body.velocity
    assert abs(-math.sin(th_i) * bx + math.cos(th_i) * by) < 1e-9  # no-sideslip holds


def test_initial_heading_policy():
    plant = _plant(pr.Params.ideal(), x0=(1.0, 0.0, 2.0, 0.7))
    np.testing.assert_allclose(plant.unicycle_state()[2:], [math.pi / 2, 0.7, 0.0], atol=1e-12)
    np.testing.assert_allclose(plant.measure(), [1.0, 0.0, 2.0, 0.7], atol=1e-12)
    given = _plant(pr.Params(initial_heading=0.3, com_offset=0.03), x0=(1.0, 0.4, 2.0, -0.2))
    assert given.pose()[2] == pytest.approx(0.3)
    # Velocity of p is met with the given heading (by a yaw rate), CoM off the axle too.
    np.testing.assert_allclose(given.measure(), [1.0, 0.4, 2.0, -0.2], atol=1e-12)
    at_rest = _plant(pr.Params.ideal(), x0=(0.0, 0.0, 0.0, 0.0))
    assert at_rest.pose()[2] == 0.0
    np.testing.assert_allclose(at_rest.pose()[:2], [-at_rest.params.la, 0.0], atol=1e-12)


class _RandomPush:
    def __init__(self) -> None:
        self.a = np.zeros(4)

    def reset(self, rng: np.random.Generator) -> None:
        self.a = rng.uniform(-0.3, 0.3, size=4)

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.a * math.sin(3.0 * t)


def test_determinism_same_seed_same_log():
    def run(seed: int):
        plant = _plant(pr.Params(), x0=(2.0, 0.0, -1.0, 0.5), disturbance=_RandomPush(), seed=seed)
        return plant.advance(lambda tau: np.array([-0.5, 0.3 * math.cos(tau)]), 800)

    a, b, c = run(7), run(7), run(8)
    for key in ("t", "x", "u"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    for key in a.extra:
        np.testing.assert_array_equal(a.extra[key], b.extra[key])
    assert not np.array_equal(a.x, c.x)  # the seed matters


def test_disturbance_acceleration_adds_to_p_ddot():
    class Const:
        def reset(self, rng):
            pass

        def __call__(self, t, x, u):
            return np.array([0.0, 0.2, 0.0, -0.1])

    plant = _plant(pr.Params.ideal(dt=0.001), x0=(0.0, 0.5, 0.0, 0.3), disturbance=Const())
    seg = plant.advance(_const(0.1, 0.1), 500)
    # Ideal rover: g equals the disturbance's acceleration part to the O(dt) step error.
    np.testing.assert_allclose(seg.extra["g"], np.tile([0.2, -0.1], (500, 1)), atol=2e-3)


def test_default_mix_gives_model_error_of_realistic_size():
    plant = _plant(pr.Params(), x0=(0.0, 0.5, 0.0, 0.0))
    seg = plant.advance(lambda tau: np.array([0.3 * math.cos(tau), 0.3 * math.sin(tau)]), 2000)
    gn = np.linalg.norm(seg.extra["g"][500:], axis=1)
    # The MuJoCo rover's realistic mix measured ~0.14 m/s^2 mean; this mix must be of that order
    # (between a tenth and ten times), i.e. a real, non-negligible g.
    assert 0.014 < gn.mean() < 1.4


def test_non_finite_input_fails_and_keeps_data():
    plant = _plant(pr.Params.ideal())

    def sched(tau: float) -> np.ndarray:
        return np.array([0.1, np.nan]) if tau >= 10 * plant.dt - 1e-12 else np.array([0.1, 0.0])

    seg = plant.advance(sched, 50)
    assert seg.failure is not None
    assert seg.failure.cause == "input not finite at t = 0.02 s: u = [0.1, nan]"
    assert seg.failure.time == pytest.approx(10 * plant.dt)
    assert seg.x.shape == (11, 4) and seg.u.shape == (10, 2) and seg.extra["g"].shape == (10, 2)
    again = plant.advance(sched, 50)  # a failed plant stays failed and steps nothing
    assert again.failure == seg.failure and again.u.shape == (0, 2)
    assert again.extra["pose"].shape == (1, 3) and again.extra["g"].shape == (0, 2)
    np.testing.assert_array_equal(again.x, seg.x[-1:])


def test_spin_in_place_is_a_failure():
    params = pr.Params.ideal(spin_rate_limit=2.0, spin_time_limit=0.2)
    plant = _plant(params, x0=(0.0, 0.0, 0.0, 0.0))
    # A pure sideways push at rest turns the axle about the tracked point's direction.
    seg = plant.advance(_const(0.0, 4.0), 2000)
    assert seg.failure is not None
    assert "spinning in place" in seg.failure.cause
    assert seg.t[-1] < plant.dt * 2000
    # time and measure() stay at the last good state (the failing step is not kept)
    assert plant.time == seg.t[-1] and np.array_equal(plant.measure(), seg.x[-1])
    assert seg.failure.time == pytest.approx(seg.t[-1] + plant.dt)


def test_validation_messages():
    with pytest.raises(ValueError, match="dt must be > 0"):
        pr.Params(dt=0.0)
    with pytest.raises(ValueError, match="wheel_load_fraction"):
        pr.Params(wheel_load_fraction=1.5)
    with pytest.raises(TypeError, match="mass must be a number"):
        pr.Params(mass="heavy")
    with pytest.raises(ValueError, match="nx = 2, nu = 1"):
        pr.build(pr.Params(), van_der_pol())
    plant = pr.build(pr.Params(), NOMINAL)
    with pytest.raises(RuntimeError, match="reset"):
        plant.measure()
    with pytest.raises(ValueError, match="shape"):
        plant.reset(np.zeros(3), np.random.default_rng(0))


def test_like_mujoco_rover_converts_the_bearing_losses_to_the_ground():
    p = pr.Params.like_mujoco_rover(
        actuator_lag=0.03, bearing_damping=2e-3, bearing_frictionloss=0.01
    )
    # Viscous: torque c w = c v / r_w at the wheel is the force c v / r_w^2 at the ground.
    assert p.wheel_damping == pytest.approx(2e-3 / 0.06**2, rel=1e-12)
    # Coulomb: torque f is the force f / r_w = c_rr N_wheel, N_wheel = M g 0.85 / 2.
    assert p.rolling_resistance * 4.817 * 9.81 * 0.85 / 2 == pytest.approx(0.01 / 0.06, rel=1e-12)
    assert (p.actuator_lag, p.nominal_mass, p.nominal_inertia) == (0.03, 4.817, 0.0804)
    assert pr.Params.like_mujoco_rover(torque_limit=1.0).torque_limit == 1.0
    with pytest.raises(ValueError, match="bearing_damping must be a number >= 0, got -1"):
        pr.Params.like_mujoco_rover(bearing_damping=-1.0)


@pytest.mark.parametrize(
    ("cw", "crr", "v0", "w0"), [(0.5, 0.0, 0.3, 1.0), (0.1, 0.05, 0.05, -2.0)], ids=["arc", "spin"]
)
def test_turning_wheel_losses_follow_each_wheels_ground_speed(cw, crr, v0, w0):
    """Turning, the right wheel (local y = -b) rolls at v_r = v + w b and the left at
    v_l = v - w b; each loses f_k = -c_w v_k - c_rr N tanh(v_k / eps). In the body frame
    p'' - u = [(f_r + f_l) / M, La b (f_r - f_l) / J]: the sum slows p along the heading, the
    difference is a yaw torque that resists the turn (swapping the two speeds reverses it).
    "arc": damping only, both wheels forward; "spin": the right wheel starts backward, so the
    rolling resistance (eps = 0.2 m/s, smooth) adds to the torque."""
    params = pr.Params.ideal(
        wheel_damping=cw, rolling_resistance=crr, rolling_speed_scale=0.2, initial_heading=0.0
    )
    plant = _plant(params, x0=(0.0, v0, 0.0, params.la * w0))  # heading 0: v = v0, w = w0
    seg = plant.advance(_const(0.0, 0.0), 300)
    assert seg.failure is None
    th = seg.extra["pose"][:-1, 2]
    cth, sth = np.cos(th), np.sin(th)
    vx, vy = seg.x[:-1, 1], seg.x[:-1, 3]
    v = cth * vx + sth * vy  # p' = v e + La w e_perp (centre of mass on the axle)
    w = (-sth * vx + cth * vy) / params.la
    assert (v[0], w[0]) == pytest.approx((v0, w0), rel=1e-12)
    b = params.half_track
    n_wheel = 0.5 * params.wheel_load_fraction * params.mass * params.gravity

    def wheel(vk: np.ndarray) -> np.ndarray:
        return -cw * vk - crr * n_wheel * np.tanh(vk / params.rolling_speed_scale)

    f_r, f_l = wheel(v + w * b), wheel(v - w * b)
    along = (f_r + f_l) / params.mass
    lateral = params.la * b * (f_r - f_l) / params.inertia
    g = seg.extra["g"]
    g_along = cth * g[:, 0] + sth * g[:, 1]
    g_lateral = -sth * g[:, 0] + cth * g[:, 1]
    # Explicit Euler steps of 2 ms while v, w change by up to 80 %: measured error 0.3 % of
    # the lateral term and 1.4 % of the largest longitudinal one.
    np.testing.assert_allclose(g_lateral, lateral, rtol=1e-2)
    np.testing.assert_allclose(g_along, along, atol=2e-2 * np.abs(along).max())
    assert np.all(np.sign(lateral) == -np.sign(w0))  # the losses resist the turn
    assert np.abs(lateral).min() > 2e-2  # and are not negligible (m/s^2)
