"""Offset-free modes with an input box and with a nonlinear model (rhc.offset_free_nl).

Oracles: the analytic steady state of the boxed double integrator under a constant disturbance
(x = 0, u = -d, and the residual |u_max - d| when -d leaves the box), the Van der Pol plant's
steady state solved independently by scipy.optimize.fsolve, the steady-state Kalman gain of
the discrete Riccati equation (the extended filter on a linear model must converge to it), and
a model whose equilibrium input is known in closed form.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.optimize

from harness.experiment import build_setup, run_mode
from harness.scenario import ScenarioError, load_scenario, parse_scenario, scenario_path
from rhc import estimation as est
from rhc import offset_free_nl as nl
from rhc.models import make_model
from rhc.offset_free import ShiftedInput

H = 0.5


@pytest.fixture(scope="module")
def box_runs():
    setup = build_setup(load_scenario("ode_offset_free_box_v1"))
    return {m: run_mode(setup, m, 0) for m in setup.scenario.modes}


@pytest.mark.parametrize("mode", ["ideal+observer", "unmodified+observer"])
def test_boxed_zero_offset_is_the_analytic_steady_state(box_runs, mode):
    """|u| <= 1 and d = (0.3, -0.2): the only steady state is x = 0 with u = -d, inside the box;
    the box holds on every logged input (the plan's inputs are clipped to it)."""
    log = box_runs[mode]
    assert log.failure is None
    np.testing.assert_allclose(log.x[-1], 0.0, atol=1e-7)
    np.testing.assert_allclose(log.u[-1], [-0.3, 0.2], atol=1e-7)
    np.testing.assert_allclose(log.info["g_hat_x2"][-1], 0.3, atol=1e-8)
    np.testing.assert_allclose(log.info["g_hat_x4"][-1], -0.2, atol=1e-8)
    assert np.max(np.abs(log.u)) <= 1.0
    assert np.max(log.info["target_residual"]) == 0.0
    assert np.linalg.norm(box_runs["ideal"].x[-1]) > 0.4  # the plain QP's offset


def test_boxed_observer_runs_are_deterministic(box_runs):
    """The NLP's warm start and the filter are reset per run: a second run logs the same."""
    from harness.runner import logs_equal

    setup = build_setup(load_scenario("ode_offset_free_box_v1"))
    again = run_mode(setup, "ideal+observer", 0)
    assert logs_equal(box_runs["ideal+observer"], again, ignore_timing=True)


def test_a_disturbance_beyond_the_box_gets_the_least_squares_target():
    """d = 1.5 on x2' against |u| <= 1: no input holds the origin; the target is u_s = -1 (the
    box) with the residual |f(0, u_s + d)| = 0.5 m/s^2, logged every period once estimated, and
    the rover drifts."""
    text = scenario_path("ode_offset_free_box_v1").read_text()
    text = text.replace("value = [0.0, 0.3, 0.0, -0.2]", "value = [0.0, 1.5, 0.0, 0.0]")
    text = text.replace("duration = 30.0", "duration = 10.0")
    setup = build_setup(parse_scenario(text, "beyond.toml"))
    log = run_mode(setup, "ideal+observer", 0)
    np.testing.assert_allclose(log.info["target_residual"][-1], 0.5, atol=1e-6)
    np.testing.assert_allclose(log.u[-1, 0], -1.0, atol=1e-12)
    assert log.x[-1, 1] > 1.0  # accelerating at 0.5 m/s^2: no steady state
    target = nl.InputDisturbanceTarget(
        make_model("double_integrator_2d").f, np.zeros(2), -np.ones(2), np.ones(2)
    )
    x_s, u_s, residual = target(np.array([1.5, 0.2]))
    np.testing.assert_array_equal(u_s, [-1.0, -0.2])
    assert residual == pytest.approx(0.5, abs=1e-15) and not x_s.any()


@pytest.fixture(scope="module")
def vdp_runs():
    setup = build_setup(load_scenario("vdp_offset_free_constant_v1"))
    return setup, {m: run_mode(setup, m, 0) for m in setup.scenario.modes}


@pytest.mark.parametrize("mode", ["ideal+observer", "unmodified+observer"])
def test_van_der_pol_reaches_the_steady_state_fsolve_finds(vdp_runs, mode):
    """The plant's steady state with x1 = 0 (the regulated state), solved by fsolve on the
    plant's own right-hand side f(x, u) + g: (x2, u) = (0, -0.4); the loop ends there and the
    estimate equals g."""
    setup, logs = vdp_runs
    g = np.array([0.0, 0.4])
    model = setup.model

    def residual(v: np.ndarray) -> np.ndarray:
        return model.rhs(np.array([0.0, v[0]]), np.array([v[1]])) + g

    x2, u = scipy.optimize.fsolve(residual, [0.3, 0.3], xtol=1e-13)
    log = logs[mode]
    assert log.failure is None
    np.testing.assert_allclose(log.x[-1], [0.0, x2], atol=1e-5)
    np.testing.assert_allclose(log.u[-1], [u], atol=1e-5)
    np.testing.assert_allclose(log.info["g_hat_x2"][-1], g[1], atol=1e-8)
    assert np.linalg.norm(logs["ideal"].x[-1]) > 0.3  # without the observer: an offset


def test_extended_filter_on_a_linear_model_converges_to_the_steady_state_kalman_gain():
    """On the double integrator the linearisation is constant, so the EKF's gain must converge to
    the steady-state gain of the discrete Riccati equation (rhc.estimation.kalman_gain)."""
    model = make_model("double_integrator_2d")
    settings = est.EstimatorSettings(q_state=1e-6, q_disturbance=1e-3, r_measurement=1e-6)
    observer = nl.ExtendedObserver(model.f, H, 50, settings)
    zero = ShiftedInput(lambda tau: np.zeros(2), np.zeros(2))
    x = np.zeros(4)
    for _ in range(200):
        observer.update(x)
        observer.propagate_schedule(zero)
    phi_aug = observer.linearised(np.zeros(4), np.zeros((50, 2)), np.zeros(2))[1]
    p_prior = phi_aug @ observer.p @ phi_aug.T + observer.q_w
    s = observer.c @ p_prior @ observer.c.T + observer.r_v
    gain = np.linalg.solve(s.T, (p_prior @ observer.c.T).T).T
    a, b = model.linearize_origin()
    design = est.design(a, b, np.eye(4), np.eye(2), H, settings)
    np.testing.assert_allclose(gain, design.gain, rtol=1e-6, atol=1e-9)


def test_equilibrium_input_is_the_closed_form_one():
    """x' = -x + u - 1 holds the origin with u_0 = 1; x' = x^2 + 1 + 0 u cannot."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [-x + u - 1])
    np.testing.assert_allclose(nl.equilibrium_input(f, 1, 1), [1.0], atol=1e-12)
    g = ca.Function("g", [x, u], [x**2 + 1 + 0 * u])
    with pytest.raises(ValueError, match="no input holds the origin"):
        nl.equilibrium_input(g, 1, 1)


def test_scenario_refuses_what_the_nonlinear_path_cannot_do_in_one_line():
    text = scenario_path("ode_offset_free_box_v1").read_text()
    bad = text.replace('"unmodified+observer"]', '"corrected+observer"]')
    with pytest.raises(ScenarioError, match=r"controller\.modes: found corrected\+observer"):
        parse_scenario(bad, "bad.toml")
    bad = text.replace('kind = "kalman"', 'kind = "lowpass"')
    with pytest.raises(ScenarioError, match=r"estimator\.kind: found 'lowpass'; expected 'kalman'"):
        parse_scenario(bad, "bad.toml")


def test_predict_ahead_moves_the_applied_plan_by_the_target_change_within_the_box():
    """Closed form on the double integrator: a held input u = (0.8, -0.2), the target change
    du_s = (0.5, 0.1) and |u| <= 1 apply clip(u + du_s) = (1.0, -0.1); with d = (0.3, -0.2) the
    prediction is x(h) = x0 + v0 h + (u_applied + d) h^2 / 2 (RK4 is exact here)."""
    from rhc.controller import NominalPredictor

    model = make_model("double_integrator_2d")
    predictor = nl.DisturbedPredictor(NominalPredictor(model.f, H, 50), -np.ones(2), np.ones(2))
    predictor.d = np.array([0.3, -0.2])
    predictor.du_s = np.array([0.5, 0.1])
    applied = predictor.applied(lambda tau: np.array([0.8, -0.2]))
    np.testing.assert_array_equal(applied(0.1), [1.0, -0.1])
    np.testing.assert_array_equal(applied.sample(np.array([0.0, 0.2])), [[1.0, -0.1]] * 2)
    x0 = np.array([1.0, 0.5, -2.0, 0.25])
    acc = np.array([1.0, -0.1]) + predictor.d
    want = (
        x0
        + np.array([x0[1] * H, 0, x0[3] * H, 0])
        + np.repeat(acc, 2) * np.array([H**2 / 2, H, H**2 / 2, H])
    )
    np.testing.assert_allclose(
        predictor(x0, lambda tau: np.array([0.8, -0.2])), want, rtol=0, atol=1e-13
    )
    predictor.du_s = np.zeros(2)
    schedule = lambda tau: np.zeros(2)  # noqa: E731
    assert predictor.applied(schedule) is schedule
