"""External controllers in the harness: the protocol, the mode table, the do-mpc adapter.

Oracles:

* a constant LQR gain held over each period (``u = -K x_k`` on ``[t_k, t_k + h)``) run by the
  harness on the unperturbed double integrator must give ``x_{k+1} = (A_d - B_d K) x_k`` with
  ``A_d``, ``B_d`` from ``scipy.linalg.expm`` (RK4 is exact for the piecewise-quadratic
  trajectories of this model, so the agreement is to round-off);
* do-mpc's first plan against the project's exact LQ solver on the same OCP (same ``T``, ``Q``,
  ``R``, ``P``), and against an independent sampled-data LQ optimum (``expm`` / Van Loan's
  integral of the cost, a batch least-squares solve) over the same piecewise-constant inputs.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.linalg as sla

from harness import controllers
from harness.controllers import CONTROLLERS, ControllerEntry, make_external, register_controller
from harness.controllers.base import HeldInput
from harness.experiment import build_setup, compare_scenario, run_mode
from harness.metrics import summarize
from harness.runner import logs_equal
from harness.scenario import ScenarioError, load_scenario, parse_scenario
from rhc.controller import ControlDecision, Controller
from rhc.plan import Plan, SolveStatus
from tests.conftest import skip_or_fail_in_ci

A = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]], dtype=float)
B = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=float)
"""The double integrator ``x2' = u1``, ``x4' = u2`` (checked against the model below)."""


def _discretised(a: np.ndarray, b: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold ``A_d = e^{As}``, ``B_d = int_0^s e^{At} dt B`` by one expm."""
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = a, b
    e = sla.expm(big * s)
    return e[:n, :n], e[:n, n:]


# ----------------------------------------------------------------------------- the protocol
@dataclass(frozen=True)
class HoldSettings:
    """``[controller.lqr_hold]``: the gain is ``gain_scale * K_LQR``."""

    gain_scale: float = 1.0


class HeldGain:
    """A trivial external controller: ``u = -K x_k`` held over the period."""

    mode = "lqr_hold"

    def __init__(self, period: float, gain: np.ndarray) -> None:
        self.period = period
        self.gain = gain
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        u = -self.gain @ x
        return ControlDecision(lambda tau: u.copy(), "optimal", 0.0)


def _lqr_gain() -> np.ndarray:
    p = sla.solve_continuous_are(A, B, np.eye(4), np.eye(2))
    return B.T @ p  # R = I


def _hold_factory(setup, period: float, gain_scale: float = 1.0) -> Controller:
    return HeldGain(period, gain_scale * _lqr_gain())


@pytest.fixture
def lqr_hold():
    register_controller("lqr_hold", _hold_factory, settings=HoldSettings)
    yield "lqr_hold"
    CONTROLLERS.pop("lqr_hold", None)


def _undisturbed(modes: list[str], **controller_tables) -> dict:
    data = load_scenario("thesis_ch4_delay_v1").resolved()
    data["disturbance"] = []
    data["controller"]["modes"] = modes
    data["controller"].update(controller_tables)
    return data


def test_held_gain_runs_as_a_mode_and_matches_the_closed_form(lqr_hold):
    scenario = parse_scenario(_undisturbed(["ideal", lqr_hold], lqr_hold={"gain_scale": 0.5}))
    assert scenario.controller.params(lqr_hold) == {"gain_scale": 0.5}
    logs = compare_scenario(scenario)
    log = logs[lqr_hold]
    assert log.mode == lqr_hold and log.failure is None
    h = scenario.controller.period
    ad, bd = _discretised(A, B, h)
    k_gain = 0.5 * _lqr_gain()
    x = np.array(scenario.run.x0)
    expected = [x]
    for _ in range(len(log.t_k) - 1):
        x = (ad - bd @ k_gain) @ x
        expected.append(x)
    # RK4 integrates this piecewise-quadratic motion exactly: round-off only
    np.testing.assert_allclose(log.x_k, np.array(expected), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(log.u_k, -log.x_k @ k_gain.T, rtol=1e-12, atol=1e-12)
    # the same metrics as the thesis modes
    m = summarize(log, scenario.ocp.Q_array, scenario.ocp.R_array)
    assert set(m) <= set(summarize(logs["ideal"], scenario.ocp.Q_array, scenario.ocp.R_array))
    final = (ad - bd @ k_gain) @ expected[-1]
    np.testing.assert_allclose(log.x[-1], final, rtol=1e-11, atol=1e-11)
    assert m["final_state_error"] == pytest.approx(np.linalg.norm(final), rel=1e-9)
    assert m["solve_time_max"] == 0.0
    # deterministic: a second run gives the same log
    again = run_mode(build_setup(scenario), lqr_hold, scenario.seed)
    assert logs_equal(log, again, ignore_timing=True)


def test_the_scenarios_model_is_this_double_integrator():
    a, b = build_setup(load_scenario("thesis_ch4_delay_v1")).model.linearize_origin()
    np.testing.assert_array_equal(a, A)
    np.testing.assert_array_equal(b, B)


def test_external_mode_names_and_tables_are_validated(lqr_hold):
    with pytest.raises(
        ScenarioError,
        match=r"controller\.modes\[1\]: unknown controller mode "
        r"'lqr_hld'; did you mean 'lqr_hold'\?.*dompc",
    ):
        parse_scenario(_undisturbed(["ideal", "lqr_hld"]))
    with pytest.raises(ScenarioError, match=r"controller\.lqr_hold\.gain: unknown key 'gain'"):
        parse_scenario(_undisturbed([lqr_hold], lqr_hold={"gain": 2.0}))
    with pytest.raises(
        ScenarioError,
        match=r"controller\.lqr_hold\.gain_scale: found string 'big'; expected a number",
    ):
        parse_scenario(_undisturbed([lqr_hold], lqr_hold={"gain_scale": "big"}))
    with pytest.raises(
        ScenarioError,
        match=r"controller\.dompc: rejected by DompcSettings: "
        r"DompcSettings\.t_step must be",
    ):
        parse_scenario(_undisturbed(["ideal"], dompc={"t_step": -0.1}))
    # an external mode alone still gets the thesis options validated and written back
    scenario = parse_scenario(_undisturbed([lqr_hold]))
    assert parse_scenario(scenario.resolved()) == scenario
    assert scenario.resolved()["controller"]["delay_source"] == "simulated"


def test_registry_refuses_bad_names_and_bad_controllers(lqr_hold):
    with pytest.raises(ValueError, match="'ideal' is a built-in mode"):
        register_controller("ideal", _hold_factory)
    with pytest.raises(ValueError, match="already registered"):
        register_controller(lqr_hold, _hold_factory)
    with pytest.raises(ValueError, match="must be an identifier"):
        register_controller("my mode", _hold_factory)
    setup = build_setup(parse_scenario(_undisturbed(["ideal"])))
    CONTROLLERS["wrong_label"] = ControllerEntry(factory=_hold_factory)
    CONTROLLERS["not_a_controller"] = ControllerEntry(factory=lambda setup, period: object())
    CONTROLLERS["needs_pkg"] = ControllerEntry(
        factory=_hold_factory, requires=("no_such_module_for_rhc",), extra="nothing"
    )
    try:
        with pytest.raises(TypeError, match="reports mode 'lqr_hold'; it must be the registered"):
            make_external("wrong_label", setup, 0.5)
        with pytest.raises(TypeError, match="returned object, which lacks the Controller"):
            make_external("not_a_controller", setup, 0.5)
        with pytest.raises(
            ValueError,
            match=r"no_such_module_for_rhc, not installed; install "
            r'it with: pip install -e "\.\[nothing\]"',
        ):
            make_external("needs_pkg", setup, 0.5)
        scenario = parse_scenario(_undisturbed(["ideal", "needs_pkg"]))
        with pytest.raises(ScenarioError, match=r"controller\.modes: mode 'needs_pkg' needs"):
            compare_scenario(scenario)  # refused before any mode runs
    finally:
        for name in ("wrong_label", "not_a_controller", "needs_pkg"):
            CONTROLLERS.pop(name, None)
    assert controllers.known_modes()[:4] == ("ideal", "delayed", "unmodified", "corrected")


def test_held_input_takes_the_piece_of_each_step_despite_round_off():
    t = np.arange(6) * 0.1  # 0.30000000000000004 > 30 * 0.01
    u = np.arange(6, dtype=float).reshape(6, 1)
    plan = Plan(t, np.zeros((6, 1)), u, None, 0.0, SolveStatus.OPTIMAL, "", 0.0, "x", "zoh")
    taus = np.arange(50) * 0.01
    expected = np.floor(np.round(taus / 0.1, 9)).reshape(-1, 1)
    np.testing.assert_array_equal(HeldInput(plan).sample(taus), expected)
    np.testing.assert_array_equal(HeldInput(plan)(0.3), [3.0])
    np.testing.assert_array_equal(HeldInput(plan, 0.2)(0.1), [3.0])
    np.testing.assert_array_equal(HeldInput(plan)(9.0), [5.0])  # past the end: the last input


# ----------------------------------------------------------------------------- do-mpc
@pytest.fixture(scope="module")
def do_mpc_available() -> None:
    if importlib.util.find_spec("do_mpc") is None:
        skip_or_fail_in_ci('do-mpc is not installed (pip install -e ".[dompc]")')


def _sampled_data_lq(ocp, x0: np.ndarray, s: float, quadrature: bool) -> tuple[float, np.ndarray]:
    """The optimum over inputs held on ``N = T / s`` intervals: ``(cost, u (N, nu))``.

    ``quadrature``: the exact integral of ``x'Qx + u'Ru`` over each interval (Van Loan: the
    block ``expm`` of ``[[-F', W], [0, F]] s``, ``F = [[A, B], [0, 0]]``); otherwise the left
    rectangle ``s (x_k'Q x_k + u_k'R u_k)``. Dynamics: exact zero-order hold.
    """
    nx, nu = B.shape
    n = round(ocp.horizon / s)
    f = np.zeros((nx + nu, nx + nu))
    f[:nx, :nx], f[:nx, nx:] = A, B
    w = sla.block_diag(ocp.Q, ocp.R)
    if quadrature:
        m = nx + nu
        big = np.zeros((2 * m, 2 * m))
        big[:m, :m], big[:m, m:], big[m:, m:] = -f.T, w, f
        e = sla.expm(big * s)
        phi = e[m:, m:]
        wd = phi.T @ e[:m, m:]
        wd = 0.5 * (wd + wd.T)
    else:
        phi = sla.expm(f * s)
        wd = s * w
    ad, bd = phi[:nx, :nx], phi[:nx, nx:]
    # z_k = [x_k; u_k] = G0 x0 + Gu U, k < N; x_N = SN x0 + TN U
    g0 = np.zeros((n * (nx + nu), nx))
    gu = np.zeros((n * (nx + nu), n * nu))
    xa, xb = np.eye(nx), np.zeros((nx, n * nu))
    for k in range(n):
        r = k * (nx + nu)
        g0[r : r + nx], gu[r : r + nx] = xa, xb
        gu[r + nx : r + nx + nu, k * nu : (k + 1) * nu] = np.eye(nu)
        xb = ad @ xb
        xb[:, k * nu : (k + 1) * nu] += bd
        xa = ad @ xa
    wbig = np.kron(np.eye(n), wd)
    hess = gu.T @ wbig @ gu + xb.T @ ocp.P @ xb
    grad = gu.T @ wbig @ g0 @ x0 + xb.T @ ocp.P @ xa @ x0
    u = -np.linalg.solve(hess, grad)
    z = g0 @ x0 + gu @ u
    xn = xa @ x0 + xb @ u
    return float(z @ wbig @ z + xn @ ocp.P @ xn), u.reshape(n, nu)


@pytest.fixture(scope="module")
def thesis_setup():
    return build_setup(load_scenario("thesis_ch4_delay_v1"))


@pytest.mark.parametrize("name", ["thesis_ch4_delay_v1", "rover_ch4_delay_v1"])
def test_dompc_first_plan_against_the_project_solver(do_mpc_available, name):
    from harness.controllers.dompc import DompcSettings, DompcSolver

    scenario = load_scenario(name)
    setup = build_setup(scenario)
    x0 = np.array(scenario.run.x0)
    exact = setup.solver.solve(x0)  # lq_exact: the continuous optimum
    settings = DompcSettings()  # t_step 0.1 s, Radau degree 3, exact quadrature of the cost
    plan = DompcSolver(setup.ocp, settings).solve(x0)
    assert plan.success, plan.message
    oracle, u_oracle = _sampled_data_lq(setup.ocp, x0, settings.t_step, quadrature=True)
    # Radau degree 3 integrates the quartic integrand exactly: do-mpc's objective is the true
    # cost, so its optimum is the sampled-data optimum to IPOPT's tolerance (1e-9) ...
    assert plan.cost == pytest.approx(oracle, rel=1e-8)
    np.testing.assert_allclose(plan.u[:-1], u_oracle, atol=1e-6 * np.abs(u_oracle).max())
    # ... and above the continuous optimum (held inputs are a subset of all inputs), by the
    # O(t_step^2) price of holding: 5.8e-4 of J* measured on both scenarios (the rover's x0 is
    # the thesis's scaled by 1/4, so the relative gap is the same).
    gap = (plan.cost - exact.cost) / exact.cost
    assert 4e-4 < gap < 7e-4


def test_dompc_gap_is_second_order_in_t_step(do_mpc_available, thesis_setup):
    from harness.controllers.dompc import DompcSettings, DompcSolver

    x0 = np.array(thesis_setup.scenario.run.x0)
    exact = thesis_setup.solver.solve(x0).cost
    gaps = [
        DompcSolver(thesis_setup.ocp, DompcSettings(t_step=s)).solve(x0).cost - exact
        for s in (0.1, 0.05)
    ]
    assert 3.5 < gaps[0] / gaps[1] < 4.5  # halving t_step quarters the gap


def test_dompc_stage_sum_is_the_left_rectangle_problem(do_mpc_available, thesis_setup):
    from harness.controllers.dompc import DompcSettings, DompcSolver

    x0 = np.array(thesis_setup.scenario.run.x0)
    settings = DompcSettings(cost="stage_sum", collocation_deg=2)
    plan = DompcSolver(thesis_setup.ocp, settings).solve(x0)
    oracle, u_oracle = _sampled_data_lq(thesis_setup.ocp, x0, settings.t_step, quadrature=False)
    # degree-2 collocation is exact for the quadratic-in-t states; the cost is do-mpc's sum
    assert plan.cost == pytest.approx(oracle, rel=1e-8)
    np.testing.assert_allclose(plan.u[:-1], u_oracle, atol=1e-6 * np.abs(u_oracle).max())
    exact = thesis_setup.solver.solve(x0).cost
    assert (plan.cost - exact) / exact > 0.03  # a first-order rule: 3.4 % off J*


def test_dompc_solves_depend_only_on_their_arguments(do_mpc_available, thesis_setup):
    from harness.controllers.dompc import DompcSolver

    solver = DompcSolver(thesis_setup.ocp)
    x0 = np.array(thesis_setup.scenario.run.x0)
    first = solver.solve(x0)
    solver.solve(-2 * x0)  # another problem in between leaves no trace
    cold = solver.solve(x0)
    np.testing.assert_array_equal(cold.u, first.u)
    warm = solver.solve(x0, warm_start=first)  # already optimal: IPOPT stops at once
    assert warm.multipliers["nlp_iterations"] < first.multipliers["nlp_iterations"]
    assert warm.cost == pytest.approx(first.cost, rel=1e-9)
    assert solver.solve(np.array([np.nan, 0, 0, 0])).status is SolveStatus.FAILED
    with pytest.raises(ValueError, match="not a whole multiple of t_step"):
        DompcSolver(thesis_setup.ocp, dataclasses.replace(solver.settings, t_step=0.3))
    with pytest.raises(ValueError, match="no terminal set"):
        DompcSolver(dataclasses.replace(thesis_setup.ocp, terminal_alpha=1.0))


def test_dompc_mode_closed_loop_matches_ideal(do_mpc_available):
    scenario = load_scenario("thesis_ch4_delay_v1").with_overrides(modes=["ideal", "dompc"])
    logs = compare_scenario(scenario)
    q, r = scenario.ocp.Q_array, scenario.ocp.R_array
    ideal, dompc = (summarize(logs[m], q, r) for m in ("ideal", "dompc"))
    assert logs["dompc"].failure is None and dompc["fallback_count"] == 0
    # every do-mpc plan is within 6e-4 of the continuous optimum (test above): the closed-loop
    # costs agree to about that (1e-5 measured)
    assert dompc["integrated_cost"] == pytest.approx(ideal["integrated_cost"], rel=1e-3)
    assert math.isfinite(dompc["solve_time_p95"]) and dompc["solve_time_median"] > 0
    assert np.all(np.isfinite(logs["dompc"].info["nlp_iterations"]))


def test_cli_compare_runs_an_external_mode_and_refuses_a_missing_package(
    lqr_hold, tmp_path, capsys
):
    import json

    from harness.cli import EXIT_OK, EXIT_USAGE, main

    out = tmp_path / "cmp"
    code = main(
        ["compare", "thesis_ch4_delay_v1", "--modes", f"ideal,{lqr_hold}", "--out", str(out)]
    )
    assert code == EXIT_OK
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"ideal", lqr_hold}
    assert metrics[lqr_hold]["solve_time_median"] == 0.0
    assert (out / f"trajectories_{lqr_hold}.npz").is_file()
    capsys.readouterr()
    CONTROLLERS["needs_pkg"] = ControllerEntry(
        factory=_hold_factory, requires=("no_such_module_for_rhc",), extra="nothing"
    )
    try:
        code = main(
            [
                "compare",
                "thesis_ch4_delay_v1",
                "--modes",
                "ideal,needs_pkg",
                "--out",
                str(tmp_path / "refused"),
            ]
        )
    finally:
        CONTROLLERS.pop("needs_pkg", None)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert "mode 'needs_pkg' needs the package(s) no_such_module_for_rhc" in err
    assert "Traceback" not in err and not (tmp_path / "refused").exists()


def test_a_refusing_external_controller_stops_compare_before_any_run(do_mpc_available):
    data = load_scenario("thesis_ch2_double_integrator_v1").resolved()
    data["ocp"]["terminal_set"] = True  # x(T)'P x(T) <= alpha: do-mpc's MPC cannot impose it
    data["controller"]["modes"] = ["ideal", "dompc"]
    started: list[str] = []
    with pytest.raises(ScenarioError, match=r"controller\.dompc: do-mpc's MPC has no terminal set"):
        compare_scenario(parse_scenario(data), progress=lambda mode: started.append(mode))
    assert started == []  # not even ideal ran


def test_dompc_keeps_the_input_box(do_mpc_available, thesis_setup):
    from harness.controllers.dompc import DompcSolver

    x0 = np.array(thesis_setup.scenario.run.x0)
    box = dataclasses.replace(thesis_setup.ocp, u_lb=-np.ones(2), u_ub=np.ones(2))
    plan = DompcSolver(box).solve(x0)
    free = DompcSolver(thesis_setup.ocp).solve(x0)
    assert plan.success, plan.message
    assert np.abs(plan.u).max() == pytest.approx(1.0, abs=1e-7)  # active, IPOPT's 1e-8 relax
    assert plan.cost > free.cost  # the unconstrained u(0) = (-8.8, 2.0) is outside the box
