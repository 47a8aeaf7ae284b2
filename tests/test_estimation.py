"""Disturbance estimation and the offset-free modes (rhc.estimation, rhc.offset_free).

Oracles: hand-computed ranks of the offset-free condition, the closed-form steady state of a
constant disturbance (the origin, with the estimate equal to the disturbance), the designed
poles against the simulated error decay, the low-pass filter's closed-form step response.
"""

from __future__ import annotations

import numpy as np
import pytest

from harness.experiment import build_setup, run_mode
from harness.runner import logs_equal
from harness.scenario import ScenarioError, load_scenario, parse_scenario, scenario_path
from rhc import estimation as est
from rhc.offset_free import ShiftedSolver

H = 0.5
A_DI = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0.0]])
B_DI = np.array([[0, 0], [1, 0], [0, 0], [0, 1.0]])


# ------------------------------------------------------------------ offset-free conditions
def test_conditions_hand_checked_scalar_integrator():
    """x+ = x + d, y = x: [[I - A, -B_d], [C, C_d]] = [[0, -1], [1, 0]] has rank 2 = n + nd."""
    check = est.offset_free_conditions(np.eye(1), np.eye(1), np.eye(1), np.zeros((1, 1)))
    assert check.rank == 2 and check.required == 2 and check.ok


def test_conditions_fail_for_an_output_disturbance_on_an_integrator():
    """x+ = x, y = x + d: [[0, 0], [1, 1]] has rank 1 < 2 (the disturbance is a steady state of
    the integrator itself); the check names the rank."""
    check = est.offset_free_conditions(np.eye(1), np.zeros((1, 1)), np.eye(1), np.eye(1))
    assert check.rank == 1 and not check.ok and not check.augmented_detectable
    with pytest.raises(est.EstimatorError, match=r"rank .* = 1 .*expected n \+ nd = 2"):
        est.check_offset_free(np.eye(1), np.zeros((1, 1)), np.eye(1), np.eye(1))


def test_conditions_double_integrator():
    """Full state measured with B_d = B: rank 6 (by hand: [(I - Phi) x - Gamma_d d; x] = 0 forces
    x = 0, then Gamma_d d = 0 forces d = 0); one axis with its position measured and a
    disturbance on both states (nd = 2 > ny = 1) fails with rank 3 < 4."""
    phi, gamma_d = est.discretize(A_DI, B_DI, H)
    np.testing.assert_allclose(gamma_d[:, 0], [H**2 / 2, H, 0, 0], atol=1e-15)
    assert est.offset_free_conditions(phi, gamma_d, np.eye(4), np.zeros((4, 2))).ok
    # one axis, position measured, a disturbance on both states: nd = 2 > ny = 1
    phi1, gd1 = est.discretize(A_DI[:2, :2], np.eye(2), H)
    check = est.offset_free_conditions(phi1, gd1, np.array([[1.0, 0.0]]), np.zeros((1, 2)))
    assert check.rank == 3 and check.required == 4 and not check.ok


def test_estimator_table_round_trips_through_the_resolved_scenario():
    scenario = load_scenario("ode_offset_free_constant_v1")
    assert scenario.estimator == est.EstimatorSettings(
        "luenberger", poles=(0.3, 0.3, 0.3, 0.3, 0.5, 0.5)
    )
    assert parse_scenario(scenario.resolved(), "resolved") == scenario


def test_scenario_reports_a_failed_design_in_one_line():
    text = scenario_path("ode_offset_free_constant_v1").read_text()
    bad = text.replace("poles = [0.3, 0.3, 0.3, 0.3, 0.5, 0.5]", "poles = [0.3, 0.5]")
    with pytest.raises(ScenarioError, match=r"estimator\.poles: found 2 poles; expected n \+ nd"):
        parse_scenario(bad, "bad.toml")
    bad = text.replace('kind = "luenberger"', 'kind = "integral"')
    with pytest.raises(ScenarioError, match=r"estimator\.kind: found 'integral'; expected one of"):
        parse_scenario(bad, "bad.toml")
    boxed = text.replace(
        'terminal = "lyapunov"', 'terminal = "lyapunov"\nu_min = -1.0\nu_max = 1.0'
    )
    # with a box the observer modes take the extended Kalman filter (tests/test_offset_free_nl)
    with pytest.raises(ScenarioError, match=r"estimator\.kind: found 'luenberger'; expected"):
        parse_scenario(boxed, "bad.toml")


# ------------------------------------------------------------------ the target
def test_target_balances_an_input_disturbance():
    """Double integrator, B_d = B: u_s = -d, x_s = 0 (the least-weighted steady state)."""
    target = est.steady_state_target(A_DI, B_DI, B_DI, np.eye(4), np.eye(2))
    x_s, u_s = target(np.array([0.3, -0.2]))
    np.testing.assert_allclose(x_s, 0.0, atol=1e-14)
    np.testing.assert_allclose(u_s, [-0.3, 0.2], atol=1e-14)
    with pytest.raises(est.EstimatorError, match="cannot balance"):
        est.steady_state_target(A_DI, B_DI[:, :1], B_DI, np.eye(4), np.eye(1))


def test_shifted_solver_is_the_base_solver_in_shifted_coordinates():
    setup = build_setup(load_scenario("ode_offset_free_constant_v1"))
    shifted = ShiftedSolver(setup.solver)
    x0 = np.array([2.0, 0.0, -1.0, 0.5])
    base = setup.solver.solve(x0)
    same = shifted.solve(x0)
    np.testing.assert_array_equal(same.u, base.u)
    x_s, u_s = np.array([0.5, 0.0, -0.25, 0.0]), np.array([-0.3, 0.2])
    shifted.set_target(x_s, u_s)
    moved = shifted.solve(x0 + x_s)
    np.testing.assert_allclose(moved.x, base.x + x_s, atol=1e-12)
    np.testing.assert_allclose(moved.u, base.u + u_s, atol=1e-12)


def test_shifted_solver_shifts_a_warm_start_only_for_a_solver_that_uses_one():
    """The warm start reaches the base in target coordinates; a base declaring
    ``uses_warm_start = False`` (lq_exact) gets None and the same plan."""
    setup = build_setup(load_scenario("ode_offset_free_constant_v1"))
    seen = []

    class Recording:
        ocp, name = setup.solver.ocp, "recording"

        def solve(self, x0, warm_start=None):
            seen.append(warm_start)
            return setup.solver.solve(x0)

    x0, x_s, u_s = np.array([2.0, 0.0, -1.0, 0.5]), np.array([0.5, 0.0, -0.25, 0.0]), np.ones(2)
    warm = setup.solver.solve(x0)
    plans = []
    for uses in (True, False):
        Recording.uses_warm_start = uses
        shifted = ShiftedSolver(Recording())
        shifted.set_target(x_s, u_s)
        plans.append(shifted.solve(x0, warm_start=warm))
    assert seen[1] is None and setup.solver.uses_warm_start is False
    np.testing.assert_array_equal(seen[0].x, warm.x - x_s)
    np.testing.assert_array_equal(seen[0].u, warm.u - u_s)
    np.testing.assert_array_equal(plans[0].u, plans[1].u)


# ------------------------------------------------------------------ convergence rate
def _observer_errors(design: est.EstimatorDesign, d_true: np.ndarray, periods: int) -> np.ndarray:
    """|d_k - d| of the design's estimator on the exact discrete plant x+ = Phi x + Gamma_d d
    with zero input (the nominal prediction F(x, 0) = Phi x)."""
    obs = design.make()
    x = np.array([0.2, -0.1, 0.3, 0.05])
    errs = []
    for _ in range(periods):
        d = obs.update(x)
        errs.append(np.linalg.norm(d - d_true))
        obs.propagate(x, design.phi @ x)
        x = design.phi @ x + design.gamma_d @ d_true
    return np.array(errs)


def test_luenberger_error_decays_at_its_designed_poles():
    poles = [0.1, 0.1, 0.2, 0.2, 0.5, 0.5]
    design = est.design(
        A_DI, B_DI, np.eye(4), np.eye(2), H, est.EstimatorSettings("luenberger", poles=poles)
    )
    np.testing.assert_allclose(np.sort(design.poles.real), np.sort(poles), atol=1e-8)
    errs = _observer_errors(design, np.array([0.3, -0.2]), 30)
    ratios = errs[11:25] / errs[10:24]
    np.testing.assert_allclose(ratios, 0.5, rtol=1e-6)  # the slowest designed pole


def test_kalman_error_decays_at_the_slowest_error_pole():
    design = est.design(A_DI, B_DI, np.eye(4), np.eye(2), H, est.EstimatorSettings())
    slowest = float(np.max(np.abs(design.poles)))
    assert 0.0 < slowest < 1.0
    errs = _observer_errors(design, np.array([0.3, -0.2]), 25)
    # after the fast poles have died out, before the error reaches rounding (~1e-9 of d)
    np.testing.assert_allclose(errs[11:21] / errs[10:20], slowest, rtol=1e-4)


def test_lowpass_step_response_is_closed_form():
    """A constant mismatch d: d_k = d (1 - p^k) with p = exp(-h/tau)."""
    design = est.design(
        A_DI, B_DI, np.eye(4), np.eye(2), H, est.EstimatorSettings("lowpass", tau=1.5)
    )
    p = np.exp(-H / 1.5)
    d_true = np.array([0.3, -0.2])
    errs = _observer_errors(design, d_true, 12)
    np.testing.assert_allclose(errs, np.linalg.norm(d_true) * p ** np.arange(12), rtol=1e-9)


# ------------------------------------------------------------------ closed loop
@pytest.fixture(scope="module")
def constant_runs():
    setup = build_setup(load_scenario("ode_offset_free_constant_v1"))
    modes = (*setup.scenario.modes, "unmodified", "unmodified+observer")
    return setup, {m: run_mode(setup, m, 0) for m in modes}


@pytest.mark.parametrize("mode", ["ideal+observer", "unmodified+observer", "corrected+observer"])
def test_zero_offset_under_a_constant_disturbance(constant_runs, mode):
    """Closed form: with d = (0.3, -0.2) constant the only steady state of the offset-free loop
    is x = 0 with the estimate g_hat = d; without the observer the loop stops off the origin."""
    _, logs = constant_runs
    log = logs[mode]
    assert log.failure is None
    np.testing.assert_allclose(log.x[-1], 0.0, atol=1e-7)
    np.testing.assert_allclose(log.info["g_hat_x2"][-1], 0.3, atol=1e-7)
    np.testing.assert_allclose(log.info["g_hat_x4"][-1], -0.2, atol=1e-7)
    base = logs[mode.split("+")[0]]
    assert np.linalg.norm(base.x[-1]) > 0.4  # the offset the observer removes
    if mode == "corrected+observer":
        # the predictor sees F + Gamma_d d: at rest it predicts exactly, while the plain
        # predictor misses by |Gamma_d d| = |d| sqrt(h^4/4 + h^2) every period
        assert log.info["dx0_norm"][-1] < 1e-7
        miss = np.hypot(0.3, 0.2) * np.sqrt(H**4 / 4 + H**2)
        np.testing.assert_allclose(base.info["dx0_norm"][-1], miss, rtol=1e-6)


def test_offset_free_runs_are_deterministic(constant_runs):
    setup, logs = constant_runs
    again = run_mode(setup, "corrected+observer", 0)
    assert logs_equal(logs["corrected+observer"], again, ignore_timing=True)


def test_linear_period_map_is_the_rk4_prediction_for_the_double_integrator():
    """RK4 with the input held per step is exact for the double integrator, so the matrix
    form of the exact discretisation must agree with the controller's predictor to rounding."""
    from rhc.controller import NominalPredictor
    from rhc.models import make_model

    model = make_model("double_integrator_2d")
    rk4 = NominalPredictor(model.f, H, 50)
    exact = est.LinearPeriodMap(A_DI, B_DI, H, 50)

    def schedule(tau: float) -> np.ndarray:
        return np.array([np.sin(3.0 * tau) + 0.2, tau**2 - 0.1])

    x0 = np.array([0.4, -0.3, 1.2, 0.7])
    np.testing.assert_allclose(exact(x0, schedule), rk4(x0, schedule), rtol=0, atol=1e-13)


# ------------------------------------------------------------------ the fused on-line path
def test_fused_observer_is_the_two_step_filter():
    """The one-product update M_J [z; v; x] against the textbook two steps, written out here:
    z = z^- + L (x - x^-), z^-_next = [F(x, u) + Phi (x_hat - x) + Gamma_d d; d]; random
    measurements and predictions, both propagate forms, and the readout R d."""
    design = est.design(A_DI, B_DI, np.eye(4), np.eye(2), H, est.EstimatorSettings())
    readout = np.array([[1.0, -2.0], [0.5, 0.25], [0.0, 3.0]])
    obs = design.make(readout)
    assert isinstance(obs, est.AugmentedObserver)
    rng = np.random.default_rng(4)
    phi, gd, gain = design.phi, design.gamma_d, design.gain
    prior = None
    for k in range(40):
        x = rng.normal(size=4)
        d = obs.update(x)
        if prior is None:
            z = np.concatenate([x, np.zeros(2)])
        else:
            z = prior + gain @ (x - prior[:4])
        np.testing.assert_allclose(d, z[4:], rtol=0, atol=1e-13)
        np.testing.assert_allclose(obs.x_hat, z[:4], rtol=0, atol=1e-13)
        np.testing.assert_allclose(obs.readout_value, readout @ z[4:], rtol=0, atol=1e-13)
        x_nom = rng.normal(size=4)
        if k % 2:
            obs.propagate(x, x_nom)
        else:  # the forced response J v of the plan-node path, here J = 2 I, v = (F - Phi x) / 2
            obs.propagate_input(2.0 * np.eye(4), (x_nom - phi @ x) / 2.0)
        prior = np.concatenate([x_nom + phi @ (z[:4] - x) + gd @ z[4:], z[4:]])
        # the controller's path: step()'s vector is [x_hat; d; R d] at the documented places
        s = obs._state
        assert obs.estimate_start == 4 and s.shape == (4 + 2 + 3,)
        np.testing.assert_array_equal(s[4:6], d)
        np.testing.assert_array_equal(s[6:], obs.readout_value)


def test_step_vectors_of_both_estimators_hold_d_then_its_readout():
    """step(x)[estimate_start : estimate_start + nd] is update(x)'s d and the rest R d, for the
    observer and the low-pass filter, driven through the same measurements."""
    readout = np.array([[1.0, -2.0], [0.5, 0.25]])
    rng = np.random.default_rng(8)
    for kind in ("kalman", "lowpass"):
        settings = est.EstimatorSettings(kind=kind)
        design = est.design(A_DI, B_DI, np.eye(4), np.eye(2), H, settings)
        by_step, by_update = design.make(readout), design.make(readout)
        first = by_step.estimate_start
        for _ in range(12):
            x, x_nom = rng.normal(size=4), rng.normal(size=4)
            s = by_step.step(x)
            d = by_update.update(x)
            np.testing.assert_array_equal(s[first : first + 2], d)
            np.testing.assert_allclose(s[first + 2 :], readout @ d, rtol=0, atol=1e-14)
            by_step.propagate(x, x_nom)
            by_update.propagate(x, x_nom)


def test_plan_period_map_is_the_sampled_prediction():
    """F(x, u) from the plan's nodes against the sampled schedule (LinearPeriodMap): bit for bit
    when every sample is on a node, to rounding between nodes, and from a cached grid."""
    from rhc.controller import PlanInput
    from rhc.offset_free import PlanPeriodMap
    from rhc.plan import Plan, SolveStatus

    exact = est.LinearPeriodMap(A_DI, B_DI, H, 50)
    fast = PlanPeriodMap(exact)
    rng = np.random.default_rng(5)
    x0 = rng.normal(size=4)

    def plan_on(t: np.ndarray) -> Plan:
        u = np.column_stack([np.sin(3 * t), np.cos(2 * t) - t])
        return Plan(t, np.zeros((len(t), 4)), u, None, 0.0, SolveStatus.OPTIMAL, "", 0.0, "test")

    on_nodes = PlanInput(plan_on(np.linspace(0.0, 5.0, 501)))  # samples every 0.01 s: nodes
    sampled = exact.g @ on_nodes.sample(exact.taus).reshape(-1)
    np.testing.assert_array_equal(fast.forced(on_nodes), sampled)
    for t in (np.linspace(0.0, 5.0, 384), np.linspace(0.0, 0.3, 7)):  # between nodes; too short
        for offset in (0.0, 0.137):
            schedule = PlanInput(plan_on(t), offset)
            for _ in range(2):  # the second call takes the cached H
                np.testing.assert_allclose(
                    fast(x0, schedule), exact(x0, schedule), rtol=0, atol=1e-14
                )
    # one read-only grid object handed again (lq_exact's plans): the identity hit, which
    # still honours a changed offset and the next plan's inputs
    grid = np.linspace(0.0, 5.0, 384)
    grid.setflags(write=False)
    for offset in (0.0, 0.0, 0.137, 0.137, 0.0):
        plan = plan_on(grid)
        schedule = PlanInput(
            Plan._trusted(
                grid, plan.x, plan.u * (1.0 + offset), None, 0.0, plan.status, "", 0.0, "t"
            ),
            offset,
        )
        np.testing.assert_allclose(fast(x0, schedule), exact(x0, schedule), rtol=0, atol=1e-14)
