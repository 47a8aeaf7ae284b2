"""The benchmark machinery computes correct numbers (no timing thresholds here).

Truths used: closed-form integrals of the double integrator under zero / constant input, the
project's QP optimum, a second solver (IPOPT) and python-control on the same problem, numpy's
percentile definition, and hand-written target rows.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import threading

import numpy as np
import pytest

from harness.bench import baselines, results
from harness.bench import cli as bench_cli
from harness.bench import suite as bench
from harness.bench.baselines import IpoptKnotBaseline, exact_cost, knot_cost_matrix
from harness.bench.results import (
    SAME_OPTIMUM_RTOL,
    Results,
    evaluate_targets,
    summarize_samples,
    time_calls,
)
from harness.bench.suite import BenchConfig, thesis_problem
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.solvers import make_solver


def _small_ocp(p_weight: float = 2.0, box: bool = False) -> OCP:
    model = double_integrator_2d()
    lim = np.ones(2) if box else None
    return OCP(
        model,
        2.0,
        np.diag([1.0, 0.5, 2.0, 0.25]),
        np.diag([1.0, 3.0]),
        p_weight * np.eye(4),
        u_lb=None if lim is None else -lim,
        u_ub=lim,
    )


def _closed_form_cost(ocp: OCP, x0: np.ndarray, a: np.ndarray) -> float:
    """Cost under the constant input ``a`` ``(2,)`` by exact polynomial integration."""
    from numpy.polynomial import polynomial as poly

    q, p, horizon = np.diag(ocp.Q), np.asarray(ocp.P), ocp.horizon
    total = float(a @ np.asarray(ocp.R) @ a) * horizon
    x_end = np.zeros(4)
    for axis in range(2):
        p0, v0 = x0[2 * axis], x0[2 * axis + 1]
        pos = np.array([p0, v0, 0.5 * a[axis]])  # p(t) coefficients, low order first
        vel = np.array([v0, a[axis]])
        for coef, weight in ((pos, q[2 * axis]), (vel, q[2 * axis + 1])):
            antider = poly.polyint(poly.polymul(coef, coef))
            total += weight * poly.polyval(horizon, antider)
        x_end[2 * axis] = poly.polyval(horizon, pos)
        x_end[2 * axis + 1] = poly.polyval(horizon, vel)
    return total + float(x_end @ p @ x_end)


def test_exact_cost_matches_closed_form_for_constant_inputs() -> None:
    ocp = _small_ocp()
    x0 = np.array([1.0, -0.5, 2.0, 0.3])
    a = np.array([0.7, -1.2])
    expected = _closed_form_cost(ocp, x0, a)
    t = np.linspace(0.0, ocp.horizon, 7)
    u = np.tile(a, (t.size, 1))
    # Matrix exponentials against polynomial integration: equal to round-off.
    assert exact_cost(ocp, x0, t, u, "zoh") == pytest.approx(expected, rel=1e-11)
    assert exact_cost(ocp, x0, t, u, "linear") == pytest.approx(expected, rel=1e-11)
    zero = exact_cost(ocp, x0, t, np.zeros_like(u), "linear")
    assert zero == pytest.approx(_closed_form_cost(ocp, x0, np.zeros(2)), rel=1e-11)


def test_exact_cost_zoh_differs_from_linear_for_a_ramp() -> None:
    ocp = _small_ocp()
    x0 = np.zeros(4)
    t = np.array([0.0, ocp.horizon])
    u = np.array([[0.0, 0.0], [1.0, 0.0]])
    # Linear: u1 = t / T on [0, T]; zoh holds u1 = 0 (cost 0 from rest).
    assert exact_cost(ocp, x0, t, u, "zoh") == 0.0
    horizon = ocp.horizon
    # p = t^3 / (6T), v = t^2 / (2T), u = t / T: polynomials integrated exactly.
    from numpy.polynomial import polynomial as poly

    pos = np.array([0, 0, 0, 1 / (6 * horizon)])
    vel = np.array([0, 0, 1 / (2 * horizon)])
    acc = np.array([0, 1 / horizon])
    expected = (
        1.0 * poly.polyval(horizon, poly.polyint(poly.polymul(pos, pos)))
        + 0.5 * poly.polyval(horizon, poly.polyint(poly.polymul(vel, vel)))
        + 1.0 * poly.polyval(horizon, poly.polyint(poly.polymul(acc, acc)))
    )
    x_end = np.array([poly.polyval(horizon, pos), poly.polyval(horizon, vel), 0.0, 0.0])
    expected += float(x_end @ np.asarray(ocp.P) @ x_end)
    assert exact_cost(ocp, x0, t, u, "linear") == pytest.approx(expected, rel=1e-11)


def test_exact_cost_rejects_bad_arguments() -> None:
    ocp = _small_ocp()
    with pytest.raises(ValueError, match="interp must be"):
        exact_cost(ocp, np.zeros(4), np.array([0.0, 1.0]), np.zeros((2, 2)), "cubic")
    with pytest.raises(ValueError, match=r"u must have shape \(2, 2\)"):
        exact_cost(ocp, np.zeros(4), np.array([0.0, 1.0]), np.zeros((3, 2)), "zoh")


def test_exact_cost_agrees_with_the_project_qp_cost() -> None:
    """The QP integrates its cost by Gauss-Legendre on spline pieces; exact_cost by expm."""
    prob = thesis_problem()
    solver = make_solver("bspline_flat", prob.constrained)
    for x0 in bench.initial_states(np.random.default_rng(3), 4):
        plan = solver.solve(x0)
        assert plan.success
        # Two exact methods in double precision on costs ~1e2: round-off only.
        assert exact_cost(prob.constrained, x0, plan.t, plan.u, plan.u_interp) == pytest.approx(
            plan.cost, rel=1e-9
        )


def test_knot_cost_matrix_is_the_exact_cost_of_knot_inputs() -> None:
    ocp = _small_ocp()
    knots = np.linspace(0.0, ocp.horizon, 5)
    m = knot_cost_matrix(ocp, knots)
    assert m.shape == (4 + 5 * 2, 4 + 5 * 2)
    assert np.allclose(m, m.T)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x0 = rng.normal(size=4)
        u = rng.normal(size=(5, 2))
        v = np.concatenate([x0, u.reshape(-1)])
        # Same Van Loan blocks, assembled as a matrix vs propagated numerically: round-off.
        assert float(v @ m @ v) == pytest.approx(exact_cost(ocp, x0, knots, u, "linear"), rel=1e-11)


def test_ipopt_baseline_reaches_the_qp_optimum() -> None:
    prob = thesis_problem()
    qp = make_solver("bspline_flat", prob.constrained)
    ipopt = IpoptKnotBaseline(prob.constrained, prob.knots)
    x0 = np.array(bench.THESIS_X0)
    plan = qp.solve(x0)
    u, ok = ipopt.solve(x0)
    assert ok
    # Same problem, IPOPT tol 1e-10: the optimal costs agree far inside the 1e-6 criterion.
    assert exact_cost(prob.constrained, x0, prob.knots, u, "linear") == pytest.approx(
        plan.cost, rel=1e-7
    )
    # And the inputs themselves (strictly convex QP: unique minimiser).
    knots_idx = np.searchsorted(plan.t, prob.knots)
    np.testing.assert_allclose(u, plan.u[knots_idx], atol=1e-5)


def test_python_control_flat_reaches_the_qp_optimum_on_a_small_problem() -> None:
    ocp = _small_ocp(box=True)
    knots = np.linspace(0.0, ocp.horizon, 4)
    qp = make_solver("bspline_flat", ocp, {"n_intervals": 3})
    x0 = np.array([1.5, 0.0, -1.0, 0.5])
    plan = qp.solve(x0)
    traj = baselines.python_control_flat(ocp, knots, x0, plan.u[0])
    u = np.asarray(traj.eval(knots)[1]).T
    # Same basis and exact quadrature: the criterion the benchmark itself uses.
    assert exact_cost(ocp, x0, knots, u, "linear") == pytest.approx(
        plan.cost, rel=SAME_OPTIMUM_RTOL
    )


def test_summarize_samples_percentiles_and_nan_filtering() -> None:
    s = summarize_samples([float(v) for v in range(1, 12)] + [math.nan])
    # numpy's linear percentile on 1..11: p10 = 2, median = 6, p90 = 10.
    assert (s.n, s.median, s.p10, s.p90, s.min, s.max) == (11, 6.0, 2.0, 10.0, 1.0, 11.0)
    empty = summarize_samples([math.nan])
    assert empty.n == 0 and math.isnan(empty.median)


def test_time_calls_calls_repeats_times_and_returns_the_last_result() -> None:
    calls = []

    def fn() -> int:
        calls.append(1)
        return len(calls)

    best, out = time_calls(fn, 4)
    assert len(calls) == 4 and out == 4
    assert best >= 0.0


def test_targets_pass_miss_and_nan() -> None:
    res = Results()
    res.target("a", 60.0, 50.0, ">=")
    res.target("b", 40.0, 50.0, ">=")
    res.target("c", 5.0, 10.0, "<=")
    res.target("d", math.nan, 10.0, "<=")
    assert [t["pass"] for t in res.targets] == [True, False, True, False]


def test_evaluate_targets_forms_ratios_of_the_rows() -> None:
    res = Results()
    s = results.Stats(10, 20e-6, 18e-6, 30e-6, 15e-6, 40e-6)
    res.add("solvers", "bspline_flat QP daqp (box, cold)", s)
    ipopt = results.Stats(10, 5e-3, 4e-3, 6e-3, 3e-3, 7e-3)
    res.add(
        "solvers", "CasADi+IPOPT same B-spline problem (box, cold)", ipopt, max_rel_cost_vs_qp=2e-9
    )
    res.add("closed_loop", "mujoco_rover closed loop (ideal, dt = 0.002 s)", None, rtf=42.0)
    results.evaluate_targets(res)
    by_name = {t["name"]: t for t in res.targets}
    speed = by_name["flat QP vs IPOPT same problem (speed-up)"]
    assert speed["value"] == pytest.approx(250.0) and speed["pass"]
    assert by_name["IPOPT same problem: cost rel. difference"]["pass"]
    assert by_name["constrained solve median (cold)"]["value"] == pytest.approx(20.0)
    rtf = by_name["MuJoCo closed loop real-time factor (ideal, no video)"]
    assert rtf["value"] == 42.0 and not rtf["pass"]
    text = results.format_results(res)
    assert "PASS  flat QP vs IPOPT same problem" in text
    assert "MISS  MuJoCo closed loop real-time factor" in text


def test_results_json_has_no_nan() -> None:
    res = Results(machine=results.machine_info())
    res.add("x", "row", summarize_samples([]), value=float("inf"))
    text = json.dumps(res.to_json(), allow_nan=False)
    back = json.loads(text)
    assert back["rows"]["x"][0]["median_s"] is None and back["rows"]["x"][0]["value"] is None
    assert back["machine"]["versions"]["numpy"] == np.__version__


def test_config_validation_messages() -> None:
    with pytest.raises(ValueError, match=r"BenchConfig.n_states must be an int >= 1, got 0"):
        BenchConfig(n_states=0)
    with pytest.raises(ValueError, match=r"unknown bench section\(s\) \['gpu'\]"):
        BenchConfig(sections=("gpu",))
    with pytest.raises(ValueError, match="loop_duration must be a number of seconds > 0"):
        BenchConfig(loop_duration=-1.0)
    quick = BenchConfig.quick(seed=7)
    assert quick.seed == 7 and quick.n_states < BenchConfig().n_states


def test_cli_registration_builds_the_config() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    bench_cli.add_command(sub)
    args = parser.parse_args(
        ["bench", "--quick", "--only", "solvers", "sweep", "--skip", "sweep", "--no-dask"]
    )
    assert args.handler is bench_cli.bench_main
    cfg = bench_cli._config_from_args(args)
    assert (
        cfg.sections == ("solvers",)
        and not cfg.dask
        and cfg == BenchConfig.quick(sections=("solvers",), dask=False, seed=0, profile=False)
    )


def test_closed_loop_states_follow_the_plans() -> None:
    prob = thesis_problem()
    solver = make_solver("bspline_flat", prob.unconstrained)
    rng = np.random.default_rng(1)
    states = bench.closed_loop_states(solver, bench.THESIS_X0, 4, 0.1, rng, noise=0.0)
    assert len(states) == 4
    for a, b in zip(states[:-1], states[1:], strict=True):
        np.testing.assert_allclose(b, solver.solve(a).x_at(0.1), rtol=0, atol=1e-12)


def test_markdown_table_lists_rows_and_targets() -> None:
    res = Results(machine={"date": "d", "cpu": "c", "cores": 2, "versions": {"numpy": "1"}})
    res.add("solvers", "qp", results.Stats(3, 2e-5, 1e-5, 3e-5, 1e-5, 3e-5))
    res.add("closed_loop", "loop", None, rtf=12.5)
    res.target("speed", 80.0, 50.0, ">=", "x")
    res.target("rtf", 12.5, 100.0, ">=", "x")
    text = results.markdown_table(res.to_json())
    assert "| solvers | qp | 20.0 us (p10 10.0 us, p90 30.0 us, n 3) |" in text
    assert "| closed_loop | loop | rtf 12.5 |" in text
    assert "| speed | 80 x | >= 50 x | PASS |" in text
    assert "| rtf | 12.5 x | >= 100 x | MISS |" in text


# ------------------------------------------------------------------ fast paths
def test_sweep_memo_reuses_only_identical_coefficients() -> None:
    """A memo hit gives the same arrays as a fresh sweep; another active set recomputes."""
    from rhc import extremal

    prob = thesis_problem()
    rng = np.random.default_rng(6)
    for ocp, variant in ((prob.unconstrained, "unconstrained"), (prob.constrained, "active_set")):
        solver = make_solver("bspline_flat", ocp)
        settings = extremal.SweepSettings(variant=variant)
        shared = extremal.Hamiltonian(ocp)
        for x0 in bench.initial_states(rng, 3):
            plan = solver.solve(x0)
            reused = extremal.prepare(plan, shared, settings)
            fresh = extremal.prepare(plan, extremal.Hamiltonian(ocp), settings)
            for name in ("S", "gain", "propagator", "transition", "gain_transition", "free"):
                assert np.array_equal(getattr(reused, name), getattr(fresh, name)), name


def test_correct_matches_the_rk4_recursion() -> None:
    """The on-line part (stacked products) equals stepping dx with the RK4 step matrices."""
    from rhc import extremal

    prob = thesis_problem()
    plan = make_solver("bspline_flat", prob.unconstrained).solve(np.array(bench.THESIS_X0))
    data = extremal.prepare(plan, extremal.Hamiltonian(prob.unconstrained))
    dx0 = np.array([0.1, -0.2, 0.05, 0.3])
    corr = extremal.correct(data, dx0, 0.5)
    dx = [dx0]
    for step in data.propagator[: len(corr.t) - 1]:
        dx.append(step @ dx[-1])
    dx = np.array(dx)
    # Products reassociated (Phi_j dx0 vs M_j (... M_0 dx0)): round-off on values ~0.3.
    np.testing.assert_allclose(corr.dx, dx, rtol=0, atol=1e-12)
    du = -np.einsum("kij,kj->ki", data.gain[: len(corr.t)], dx)
    np.testing.assert_allclose(corr.du, du, rtol=0, atol=1e-12)


def test_plan_input_fast_path_is_bitwise_numpy_interp() -> None:
    """PlanInput evaluates linear plans on floats; it must equal Plan.u_at bit for bit."""
    from rhc.controller import PlanInput

    prob = thesis_problem()
    rng = np.random.default_rng(5)
    solver = make_solver("bspline_flat", prob.constrained)
    for x0 in bench.initial_states(rng, 3):
        plan = solver.solve(x0)
        for offset in (0.0, 0.1, 4.95):
            schedule = PlanInput(plan, offset)
            taus = np.concatenate([rng.uniform(-0.2, 0.8, 40), plan.t - offset, [0.0, 9.0]])
            for tau in taus:
                assert np.array_equal(schedule(tau), plan.u_at(offset + tau))


def test_corrected_input_fast_path_is_bitwise_correction_u_at() -> None:
    from rhc import extremal
    from rhc.controller import CorrectedInput

    prob = thesis_problem()
    rng = np.random.default_rng(8)
    for ocp, variant in (
        (prob.unconstrained, "unconstrained"),
        (prob.constrained, "saturate"),
        (prob.constrained, "active_set"),
    ):
        plan = make_solver("bspline_flat", ocp).solve(np.array(bench.THESIS_X0))
        data = extremal.prepare(
            plan, extremal.Hamiltonian(ocp), extremal.SweepSettings(variant=variant)
        )
        for dx0, span in (
            (rng.normal(0.0, 0.5, 4), 0.5),
            (np.zeros(4), 0.5),
            (rng.normal(size=4), 0.0),
        ):
            corr = extremal.correct(data, dx0, span)
            schedule = CorrectedInput(corr)
            taus = np.concatenate([rng.uniform(-0.1, 0.7, 30), corr.t, [0.0, 6.0]])
            for tau in taus:
                assert np.array_equal(schedule(tau), corr.u_at(tau)), (variant, tau)


def test_sweep_constant_derivatives_match_the_evaluated_ones() -> None:
    """For a linear model H's derivatives are evaluated once; the same model declared
    nonlinear takes the general path (evaluated along the refined grid): same sweep."""
    from dataclasses import replace

    from rhc import extremal

    prob = thesis_problem()
    for ocp, variant in ((prob.unconstrained, "unconstrained"), (prob.constrained, "active_set")):
        general = replace(ocp, model=replace(ocp.model, is_linear=False))
        plan = make_solver("bspline_flat", ocp).solve(np.array(bench.THESIS_X0))
        settings = extremal.SweepSettings(variant=variant)
        fast = extremal.prepare(plan, extremal.Hamiltonian(ocp), settings)
        slow = extremal.prepare(plan, extremal.Hamiltonian(general), settings)
        for name in ("S", "gain", "transition", "gain_transition", "free"):
            # Constants evaluated at another point of the grid: equal to round-off (bitwise
            # in practice, since the derivatives do not depend on the point at all).
            np.testing.assert_allclose(
                getattr(fast, name), getattr(slow, name), rtol=1e-12, atol=1e-12
            )


def test_rhc_harness_has_the_bench_command() -> None:
    from harness.cli import build_parser

    args = build_parser().parse_args(["bench", "--quick", "--only", "correction", "--no-dask"])
    assert args.handler is bench_cli.bench_main
    assert bench_cli._config_from_args(args).sections == ("correction",)


def test_a_bench_run_emits_every_row_a_target_is_formed_from() -> None:
    """Renaming a benchmark row must fail here, not silently drop the target built on it."""
    from harness.bench.results import TARGET_ROW_PREFIXES, TARGET_ROWS
    from harness.bench.suite import run_bench

    sections = ("solvers", "correction", "closed_loop")
    cfg = BenchConfig(
        n_states=2,
        n_closed_loop=3,
        repeats=1,
        n_ipopt=1,
        n_python_control=1,
        loop_duration=0.5,
        dask=False,
        sections=sections,
    )
    res = run_bench(cfg)
    emitted = {(sec, row["name"]) for sec, rows in res.rows.items() for row in rows}
    missing = sorted(set(TARGET_ROWS.values()) - emitted)
    assert not missing, f"target rows the benchmark no longer emits: {missing}"
    for section, prefix in TARGET_ROW_PREFIXES.values():
        assert any(s == section and name.startswith(prefix) for s, name in emitted), prefix
    n_targets = 2 + 1 + 2 + 2 + 3 + 2 + len(TARGET_ROW_PREFIXES)
    assert len(res.targets) == n_targets, [t["name"] for t in res.targets]


def test_bench_without_python_control_marks_its_baselines_not_measured(monkeypatch) -> None:
    import importlib.util

    from harness.bench import suite

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "control" else real(name, *a)
    )
    cfg = BenchConfig(n_states=2, n_closed_loop=2, repeats=1, n_ipopt=1, dask=False)
    res = suite.run_bench(BenchConfig(**{**cfg.__dict__, "sections": ("solvers",)}))
    for name in suite.PYTHON_CONTROL_ROWS:
        row = res.row("solvers", name)
        assert row is not None and "median_s" not in row
        assert (
            'not measured: python-control is not installed (pip install -e ".[bench]"'
            in (row["error"])
        )
    names = [t["name"] for t in res.targets]
    assert "flat QP vs IPOPT same problem (speed-up)" in names
    assert not any("python-control" in n for n in names)
    assert "not measured" in results.format_results(res)


def test_python_control_mpc_step_is_the_discrete_lq_feedback_inside_the_box() -> None:
    """Independent truth: with the box inactive, the first input of the discrete-time problem
    (zero-order hold dt; python-control sums the stage cost dt (x'Qx + u'Ru) on all N + 1
    time points, the last input being 0 at the optimum, plus x_N'P x_N) is -K_0 x from the
    backward Riccati recursion over the N = T / dt steps from S_N = P + dt Q."""
    import scipy.linalg as sla

    from harness.bench import suite

    prob = suite.thesis_problem()
    ocp, dt = prob.constrained, suite.MPC_STEP_DT
    step = suite.python_control_mpc(ocp, dt)
    a, b = double_integrator_2d().linearize_origin()
    n, m = a.shape[0], b.shape[1]
    big = sla.expm(np.block([[a, b], [np.zeros((m, n + m))]]) * dt)
    ad, bd = big[:n, :n], big[:n, n:]
    q, r = dt * np.asarray(ocp.Q), dt * np.asarray(ocp.R)
    s_k = np.asarray(ocp.P) + q
    for _ in range(round(ocp.horizon / dt)):
        k = np.linalg.solve(r + bd.T @ s_k @ bd, bd.T @ s_k @ ad)
        s_k = q + ad.T @ s_k @ (ad - bd @ k)
    x = np.array([0.2, -0.1, 0.15, 0.05])  # small: |u| well inside the box
    want = -k @ x
    assert np.all(np.abs(want) < 0.5)
    np.testing.assert_allclose(step(x), want, atol=2e-4)  # SLSQP at its default tolerance
    far = step(np.array(suite.THESIS_X0))
    assert np.all(np.abs(far) <= 1.0 + 1e-9) and np.max(np.abs(far)) > 0.999  # on the box


def test_mpc_step_rows_without_their_packages_are_marked_not_measured(monkeypatch) -> None:
    import importlib.util

    from harness.bench import suite

    real = importlib.util.find_spec
    gone = {"control", "do_mpc"}
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name in gone else real(name, *a)
    )
    res = Results()
    suite._bench_mpc_steps(BenchConfig(), res, suite.thesis_problem(), [], None, [], {}, None)
    names = [row["name"] for row in res.rows["solvers"]]
    assert names == [name for rows in suite.MPC_STEP_ROWS.values() for name in rows]
    for row in res.rows["solvers"]:
        assert "median_s" not in row and row["error"].startswith("not measured: ")
    assert (
        'pip install -e ".[dompc]"' in res.row("solvers", suite.MPC_STEP_ROWS["do_mpc"][0])["error"]
    )


def test_the_sweep_section_compares_every_executor_with_in_process() -> None:
    from harness.bench import suite

    cfg = BenchConfig(
        sweep_runs=3, rover_sweep_runs=2, sweep_duration=0.5, sweep_repeats=2, dask=False
    )
    res = Results()
    alone = threading.active_count() == 1  # no earlier test's thread (Dask's) lives here
    suite.bench_sweep(cfg, res)
    assert multiprocessing.active_children() == []  # every pool of every round closed
    rows = {row["name"]: row for row in res.rows["sweep"]}
    want = [
        f"{problem}: {label}"
        for problem in suite.SWEEP_PROBLEMS
        for label in suite.SWEEP_EXECUTORS[:5]
    ]
    assert list(rows) == want
    for name, row in rows.items():
        assert row["differing_runs"] == 0 and row["failed"] == 0, name
        assert row["runs"] == (3 if name.startswith("ode") else 2)
        assert row["runs_per_s"] == pytest.approx(row["runs"] / row["median_s"], rel=1e-12)
    pool = rows["ode: local pool, 2 workers (started)"]
    assert pool["startup_s"] > 0 and pool["cpu_s_busiest_worker"] > 0
    base = rows["ode: in process (workers = 0)"]["median_s"]
    assert pool["speedup"] == pytest.approx(base / pool["median_s"], rel=1e-12)
    assert pool["pool_overhead_ms_per_run"] == pytest.approx(
        (2 * pool["median_s"] - base) / 3 * 1e3, rel=1e-9
    )
    assert all(row["n"] == 2 for row in rows.values())  # two rounds each
    for problem in suite.SWEEP_PROBLEMS:  # with no other thread here the local ones fork
        assert rows[f"{problem}: local, 2 workers"]["start_method"] == (
            "fork" if alone else "spawn"
        )
        assert rows[f"{problem}: local, 2 workers (spawned)"]["start_method"] == "spawn"
        assert "start_method" not in rows[f"{problem}: in process (workers = 0)"]
    evaluate_targets(res)
    names = [t["name"] for t in res.targets]
    assert "ode sweep: 2 workers vs in process (started pool)" in names
    assert "rover sweep: runs differing from in process (all executors)" in names


PROFILE_KEY = "distributed.worker.profile.enabled"

SWEEP_SECTION_WITH_DASK = f"""
import json, multiprocessing, threading
from harness.bench import suite
from harness.bench.results import Results

cfg = suite.BenchConfig(sweep_runs=3, rover_sweep_runs=2, sweep_duration=0.5, sweep_repeats=2)
res = Results()
suite.bench_sweep(cfg, res)
out = {{"rows": res.rows["sweep"], "threads_after": threading.active_count(),
        "children_after": len(multiprocessing.active_children())}}
start = suite._start_dask

def recording_start():
    client, cluster, startup = start()
    setting = client.run(lambda: __import__("dask").config.get("{PROFILE_KEY}"))
    out["profile"] = list(setting.values())
    out["children_during"] = len(multiprocessing.active_children())
    return client, cluster, startup

suite._start_dask = recording_start
specs = {{p: suite._sweep_spec(cfg, p) for p in suite.SWEEP_PROBLEMS}}
startup, outs = suite._dask_round(specs)
out["round"] = {{p: [o.complete, len(o.records), cpu[1]] for p, (o, cpu) in outs.items()}}
out["round_startup"] = startup
out["children_after_round"] = len(multiprocessing.active_children())
print(json.dumps(out))
"""


def test_the_sweep_section_keeps_dask_out_of_the_local_rows_process() -> None:
    """In a fresh process: with Dask measured in the rounds between them, every local row's
    workers are still forked (the cluster's client and its threads are in a child process,
    :func:`harness.bench.suite._dask_round`), the Dask rows are complete and identical, and a
    round starts its cluster with the bench's worker settings and closes it."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", SWEEP_SECTION_WITH_DASK],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "INFO" not in done.stderr + done.stdout  # the cluster's log lines stay out of it
    out = json.loads(done.stdout.splitlines()[-1])
    assert (out["threads_after"], out["children_after"]) == (1, 0)
    rows = {row["name"]: row for row in out["rows"]}
    for problem in bench.SWEEP_PROBLEMS:
        assert rows[f"{problem}: local, 2 workers"]["start_method"] == "fork"
        row = rows[f"{problem}: {bench.SWEEP_EXECUTORS[5]}"]
        assert row["n"] == 2 and row["differing_runs"] == 0 and row["failed"] == 0
        assert row["startup_s"] > 0 and row["cpu_s_busiest_worker"] > 0
    assert out["profile"] == [False, False] and out["children_during"] == 2
    assert [out["round"][p][:2] for p in ("ode", "rover")] == [[True, 3], [True, 2]]
    assert min(out["round"]["ode"][2], out["round"]["rover"][2]) > 0  # the workers' CPU
    assert out["round_startup"] > 0 and out["children_after_round"] == 0
