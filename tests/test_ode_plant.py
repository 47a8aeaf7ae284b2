"""ODE plant against closed-form solutions and a second integrator."""

from __future__ import annotations

import numpy as np
import pytest

from harness.plants.base import Plant
from harness.plants.disturbances import make_disturbance
from harness.plants.ode import OdePlant, Params, build
from rhc.models import double_integrator_2d, van_der_pol

DI = double_integrator_2d()


def _held(u: np.ndarray):
    return lambda tau: u


def _piecewise_exact(x: np.ndarray, a: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """Double integrator with constant input u and constant additive a over tau (closed form)."""
    x1, x2, x3, x4 = x
    return np.array(
        [
            x1 + (x2 + a[0]) * tau + (u[0] + a[1]) * tau**2 / 2,
            x2 + (u[0] + a[1]) * tau,
            x3 + (x4 + a[2]) * tau + (u[1] + a[3]) * tau**2 / 2,
            x4 + (u[1] + a[3]) * tau,
        ]
    )


def test_protocol_and_time_bookkeeping() -> None:
    plant = build(Params(dt=0.02), DI, None)
    assert isinstance(plant, Plant)
    plant.reset(np.array([1.0, 0, 0, 0]), np.random.default_rng(0))
    seg = plant.advance(_held(np.zeros(2)), 5)
    assert seg.t.shape == (6,) and seg.x.shape == (6, 4) and seg.u.shape == (5, 2)
    assert seg.extra["g"].shape == (5, 4)
    assert plant.time == pytest.approx(0.1, abs=1e-15)
    assert np.array_equal(seg.t, np.arange(6) * 0.02)  # step counter times dt: no drift


def test_constant_disturbance_matches_closed_form() -> None:
    c = np.array([0.3, -0.2, 0.1, 0.5])
    plant = build(Params(), DI, make_disturbance("constant", {"value": tuple(c)}))
    x0 = np.array([1.0, -1.0, 2.0, 0.5])
    u = np.array([0.7, -0.4])
    plant.reset(x0, np.random.default_rng(0))
    seg = plant.advance(_held(u), 300)
    expected = np.array([_piecewise_exact(x0, c, u, t) for t in seg.t])
    # RK4 is exact for this polynomial solution; 1e-12 covers rounding over 300 steps
    assert np.allclose(seg.x, expected, rtol=0, atol=1e-12)
    assert np.allclose(seg.extra["g"], c, rtol=0, atol=1e-15)


def test_uniform_random_integrated_exactly_across_switches() -> None:
    # period 0.037 s is not a multiple of dt = 0.01 s: switches fall inside physics steps
    d = make_disturbance("uniform_random", {"period": 0.037})
    plant = build(Params(), DI, d)
    x0 = np.array([5.0, -1.0, -6.0, 0.0])
    u = np.array([0.2, -0.3])
    plant.reset(x0, np.random.default_rng(11))
    seg = plant.advance(_held(u), 200)
    # independent truth: closed form piece by piece over the same realisation
    ref = make_disturbance("uniform_random", {"period": 0.037})
    ref.reset(np.random.default_rng(11))
    x, t = x0.copy(), 0.0
    switches = [k * 0.037 for k in range(1, 60) if k * 0.037 < 2.0] + [2.0]
    for s in switches:
        x = _piecewise_exact(x, ref(t, x, u), u, s - t)
        t = s
    # exact integration on both sides: agreement to rounding (1e-12 over 200 steps)
    assert np.allclose(seg.x[-1], x, rtol=0, atol=1e-12)
    # recorded g is the mean over each step: its integral is the velocity gained beyond u
    assert np.sum(seg.extra["g"][:, 1]) * 0.01 == pytest.approx(
        seg.x[-1, 1] - x0[1] - u[0] * 2.0, abs=1e-12
    )


def test_step_mean_g_over_a_split_physics_step() -> None:
    d = make_disturbance("step", {"value": (0.0, 1.0, 0.0, 0.0), "t0": 0.0125})
    plant = build(Params(dt=0.01), DI, d)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(_held(np.zeros(2)), 3)
    # step 1 covers [0.01, 0.02): g = 1 on 3/4 of it
    assert np.allclose(seg.extra["g"][:, 1], [0.0, 0.75, 1.0], rtol=0, atol=1e-14)
    assert seg.x[-1, 1] == pytest.approx(0.03 - 0.0125, abs=1e-15)


def test_impulse_gives_velocity_jump_equal_to_area() -> None:
    d = make_disturbance("impulse", {"area": (0.0, 0.0, 0.0, 0.4), "t0": 0.1234, "width": 0.03})
    plant = build(Params(), DI, d)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(_held(np.zeros(2)), 50)
    assert seg.x[-1, 3] == pytest.approx(0.4, abs=1e-14)  # jump = area, exact integration
    # position gained after the pulse: area * (T - centre of the pulse)
    assert seg.x[-1, 2] == pytest.approx(0.4 * (0.5 - 0.1234 - 0.015), abs=1e-13)


def test_input_is_sampled_at_step_start_and_held() -> None:
    plant = build(Params(dt=0.1), DI, None)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([tau, 1.0]), 4)
    assert np.allclose(seg.u[:, 0], [0.0, 0.1, 0.2, 0.3], rtol=0, atol=1e-15)
    # x2 = sum of held inputs times dt
    assert seg.x[-1, 1] == pytest.approx(0.1 * (0.0 + 0.1 + 0.2 + 0.3), abs=1e-15)


def test_rk4_agrees_with_dop853_on_thesis_chapter4_plant() -> None:
    x0 = np.array([6.0, 2.0, 5.0, -4.0])
    gain = np.array([[1.0, 1.7, 0.0, 0.0], [0.0, 0.0, 1.0, 1.7]])
    finals = []
    for params in (Params(), Params(integrator="dop853", rtol=1e-12, atol=1e-13)):
        plant = build(params, DI, make_disturbance("sinusoid_state"))
        plant.reset(x0, np.random.default_rng(0))
        for _ in range(20):  # 10 s, h = 0.5 s, fixed-gain feedback held per period
            u = -gain @ plant.measure()
            plant.advance(_held(u), 50)
        finals.append(plant.measure())
    # measured 6e-12 after 20 s; 1e-10 leaves margin for platform rounding
    assert np.allclose(finals[0], finals[1], rtol=0, atol=1e-10)


def test_nonlinear_model_rk4_agrees_with_dop853() -> None:
    vdp = van_der_pol()
    finals = []
    for params in (Params(substeps=2), Params(integrator="dop853", rtol=1e-12, atol=1e-13)):
        plant = build(params, vdp, None)
        plant.reset(np.array([1.0, 0.0]), np.random.default_rng(0))
        plant.advance(lambda tau: np.array([0.3 * np.sin(tau)]), 500)
        finals.append(plant.measure())
    # RK4 global error O(h^4) with h = 0.005 s on a unit-scale oscillator: ~1e-10
    assert np.allclose(finals[0], finals[1], rtol=0, atol=1e-8)


def test_divergence_is_reported_with_time_and_data_kept() -> None:
    d = make_disturbance("constant", {"value": (0.0, 100.0, 0.0, 0.0)})
    plant = build(Params(dt=0.01, state_limit=10.0), DI, d)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(_held(np.zeros(2)), 100)
    # x2 = 100 t exceeds 10 at t > 0.1 s: the step ending at 0.11 s is the first bad one
    assert seg.failure is not None
    assert seg.failure.time == pytest.approx(0.11, abs=1e-12)
    assert "state_limit 10" in seg.failure.cause
    assert len(seg.t) == 11 and seg.t[-1] == pytest.approx(0.1, abs=1e-15)
    assert np.all(np.abs(seg.x) <= 10.0)
    again = plant.advance(_held(np.zeros(2)), 5)  # a failed plant stays failed, steps nothing
    assert again.failure == seg.failure and again.u.shape == (0, 2)
    np.testing.assert_array_equal(again.t, seg.t[-1:])
    np.testing.assert_array_equal(again.x, seg.x[-1:])
    assert plant.time == seg.t[-1] and np.array_equal(plant.measure(), seg.x[-1])


def test_non_finite_state_is_a_failure() -> None:
    plant = build(Params(), DI, None)
    plant.reset(np.zeros(4), np.random.default_rng(0))
    seg = plant.advance(_held(np.array([np.inf, 0.0])), 3)
    assert seg.failure is not None and "input not finite" in seg.failure.cause
    assert seg.u.shape == (0, 2)


def test_validation_messages() -> None:
    with pytest.raises(ValueError, match=r"dt: found 0.0; expected a step > 0 s"):
        Params(dt=0.0)
    with pytest.raises(ValueError, match=r"integrator: found 'euler'; expected one of \['rk4'"):
        Params(integrator="euler")
    with pytest.raises(ValueError, match=r"substeps: found 1001; expected an int in \[1, 1000\]"):
        Params(substeps=1001)
    assert Params(substeps=1000).substeps == 1000
    with pytest.raises(ValueError, match=r"rtol: found nan; expected a finite number > 0"):
        Params(rtol=float("nan"))
    with pytest.raises(ValueError, match="nx = 2"):
        build(Params(), van_der_pol(), make_disturbance("sinusoid_state"))
    plant = build(Params(), DI, None)
    with pytest.raises(RuntimeError, match="before reset"):
        plant.advance(_held(np.zeros(2)), 1)
    with pytest.raises(ValueError, match=r"x0 must have shape \(4,\)"):
        plant.reset(np.zeros(3), np.random.default_rng(0))
    plant.reset(np.zeros(4), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"returned shape \(3,\) at tau = 0 s, expected \(2,\)"):
        plant.advance(_held(np.zeros(3)), 1)
    assert isinstance(plant, OdePlant)
