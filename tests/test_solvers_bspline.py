"""The flat B-spline solver against the LQ oracle, direct transcription and the adjoint."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla

from rhc.costates import costates_by_adjoint, terminal_costate
from rhc.models import double_integrator_2d, dynamic_unicycle, van_der_pol
from rhc.ocp import OCP
from rhc.plan import SolveStatus
from rhc.solvers import make_solver
from rhc.solvers.bspline_flat import BSplineFlatSolver, FlatParametrization

X0 = np.array([5.0, -1.0, -6.0, 0.0])
BOX = {"u_lb": -np.ones(2), "u_ub": np.ones(2)}


@pytest.fixture(scope="module")
def p_are() -> np.ndarray:
    a, b = double_integrator_2d().linearize_origin()
    return sla.solve_continuous_are(a, b, np.eye(4), np.eye(2))


def _di(p: np.ndarray, **kw) -> OCP:
    return OCP(double_integrator_2d(), 5.0, np.eye(4), np.eye(2), p, **kw)


def test_unconstrained_gap_to_the_oracle_shrinks_with_n(p_are):
    ocp = _di(p_are)
    ref = make_solver("lq_exact", ocp).solve(X0)
    gaps = []
    for n in (5, 10, 20):
        plan = make_solver("bspline_flat", ocp, {"n_intervals": n}).solve(X0)
        assert plan.success
        # The spline inputs are admissible and the cost integral exact, so the spline
        # optimum cannot beat the true optimum (1e-9: rounding).
        assert plan.cost >= ref.cost - 1e-9
        gaps.append((plan.cost - ref.cost, np.abs(plan.u[0] - ref.u[0]).max()))
    cost_gaps, u_gaps = zip(*gaps, strict=True)
    # Cubic splines: the cost gap falls roughly as N^-4 and u(0) as N^-2; ask for a
    # factor 8 (cost) and 2.5 (u) per halving of the interval length.
    assert cost_gaps[0] > 8 * cost_gaps[1] > 64 * cost_gaps[2]
    assert u_gaps[0] > 2.5 * u_gaps[1] > 6.25 * u_gaps[2]
    # N = 20: within 1e-5 relative of the optimum (measured 6e-6).
    assert cost_gaps[2] < 1e-5 * ref.cost


@pytest.mark.parametrize("backend", ["daqp", "osqp", "qpoases"])
def test_precomputed_map_equals_the_qp_path(p_are, backend):
    ocp = _di(p_are)
    fast = make_solver("bspline_flat", ocp).solve(X0)
    qp = make_solver(
        "bspline_flat", ocp, {"precompute_unconstrained": False, "qp_backend": backend}
    ).solve(X0)
    assert qp.success, qp.message
    assert backend in qp.message.lower()
    # 1e-6: QP solver tolerances (OSQP eps 1e-9 with polishing; active-set ones exact).
    np.testing.assert_allclose(qp.x, fast.x, atol=1e-6)
    np.testing.assert_allclose(qp.u, fast.u, atol=1e-6)
    assert qp.cost == pytest.approx(fast.cost, rel=1e-9)


@pytest.fixture(scope="module")
def boxed_reference(p_are):
    """Direct collocation on a fine grid for the boxed thesis problem."""
    ocp = _di(p_are, **BOX)
    return make_solver("transcription", ocp, {"n_intervals": 200, "method": "collocation"}).solve(
        X0
    )


def test_boxed_problem_agrees_with_direct_transcription(p_are, boxed_reference):
    ocp = _di(p_are, **BOX)
    ref = boxed_reference
    assert ref.success
    fine = np.linspace(0.0, 5.0, 5001)
    for backend in ("daqp", "osqp", "qpoases"):
        plan = make_solver("bspline_flat", ocp, {"n_intervals": 40, "qp_backend": backend}).solve(
            X0
        )
        assert plan.success, plan.message
        # Feasibility tolerance: exact for the active-set solvers, OSQP's ADMM 1e-7.
        feas = 1e-7 if backend == "osqp" else 1e-9
        # The optimum saturates: the box is active somewhere.
        assert np.abs(plan.u).max() == pytest.approx(1.0, abs=feas)
        # The bound holds on a fine grid, not only at the knots.
        u_fine = np.array([plan.u_at(t) for t in fine])
        assert np.abs(u_fine).max() <= 1.0 + feas
        # Both are restrictions of the continuous problem (N = 40 linear pieces vs 200 held
        # pieces); measured gap 2e-4 on 117.3, so 1e-3 absolute leaves room for both errors.
        assert plan.cost == pytest.approx(ref.cost, abs=1e-3)
        dx = max(np.abs(plan.x_at(t) - ref.x_at(t)).max() for t in fine[::10])
        # Trajectories: the held input of the 0.025 s grid gives O(1e-3) state error; 1e-2.
        assert dx < 1e-2
    # With N = 10 (thesis) the spline is coarser: gap 0.086 measured, bounded by 0.2.
    coarse = make_solver("bspline_flat", ocp).solve(X0)
    assert 0.0 < coarse.cost - ref.cost < 0.2


def test_backends_agree_and_warm_start_is_harmless(p_are):
    ocp = _di(p_are, **BOX)
    plans = {
        b: make_solver("bspline_flat", ocp, {"qp_backend": b}).solve(X0)
        for b in ("daqp", "osqp", "qpoases")
    }
    for b in ("osqp", "qpoases"):
        # 1e-6: OSQP's polished solution vs the exact active-set solution.
        np.testing.assert_allclose(plans[b].u, plans["daqp"].u, atol=1e-6)
    solver = make_solver("bspline_flat", ocp)
    cold = solver.solve(X0 + 0.1)
    warm = solver.solve(X0 + 0.1, warm_start=plans["daqp"])
    np.testing.assert_allclose(warm.u, cold.u, atol=1e-9)  # same QP, same optimum


def test_costates_equal_the_backward_adjoint(p_are):
    ocp = _di(p_are, **BOX)
    plan = make_solver("bspline_flat", ocp).solve(X0)
    lam = costates_by_adjoint(ocp, plan.t, plan.x, plan.u, plan.u_interp)
    # 1e-7: the Hermite interpolation is exact for the cubic states; what is left is the
    # adjoint integration tolerance (rtol 1e-10 on |lam| ~ 40).
    np.testing.assert_allclose(plan.lam, lam, atol=1e-7)


def test_terminal_set_is_imposed_through_ipopt(p_are):
    alpha = 0.01
    ocp = _di(p_are, terminal_alpha=alpha, **BOX)
    plan = make_solver("bspline_flat", ocp, {"n_intervals": 40}).solve(X0)
    assert plan.success, plan.message
    assert "terminal set active" in plan.message
    # 1e-6 relative: IPOPT's constraint tolerance.
    assert plan.x[-1] @ p_are @ plan.x[-1] <= alpha * (1 + 1e-6)
    free = make_solver("bspline_flat", _di(p_are, **BOX), {"n_intervals": 40}).solve(X0)
    assert plan.cost > free.cost  # the set is active, so it costs something
    ref = make_solver("transcription", ocp, {"n_intervals": 200, "method": "collocation"}).solve(X0)
    # Same discretisation argument as for the boxed problem (measured gap 4e-4).
    assert plan.cost == pytest.approx(ref.cost, abs=2e-3)
    # Multiplier of x'Px <= alpha: two methods agree within 0.2 % (measured 0.06 %).
    mu = plan.multipliers["terminal_set"]
    assert mu == pytest.approx(ref.multipliers["terminal_set"], rel=2e-3)
    # Costate at T includes the active terminal-set term: 2 P x(T) (1 + mu).
    np.testing.assert_allclose(plan.lam[-1], 2 * (1 + mu) * p_are @ plan.x[-1], atol=1e-9)
    # A looser set that the free optimum already meets leaves the QP answer untouched.
    loose = make_solver("bspline_flat", _di(p_are, terminal_alpha=10.0, **BOX)).solve(X0)
    assert "QP" in loose.message
    assert loose.cost == pytest.approx(
        make_solver("bspline_flat", _di(p_are, **BOX)).solve(X0).cost, rel=1e-12
    )


def test_costates_with_the_terminal_set_active_solve_the_adjoint(p_are):
    """With x'Px <= alpha active, lam(T) = 2 (1 + mu) P x(T); along [0, T] the costates must
    solve lam' = -(2 Q x + A' lam) backward from it. Truth: the backward adjoint of the same
    trajectory with terminal weight (1 + mu) P (the adjoint sees P only at T)."""
    ocp = _di(p_are, terminal_alpha=0.01, **BOX)
    plan = make_solver("bspline_flat", ocp, {"n_intervals": 40}).solve(X0)
    assert plan.success and "terminal set active" in plan.message, plan.message
    mu = plan.multipliers["terminal_set"]
    assert mu > 0.1  # the increment 2 mu P x(T) is not negligible
    ref = costates_by_adjoint(_di((1 + mu) * p_are, **BOX), plan.t, plan.x, plan.u, plan.u_interp)
    # As for the free problem: the adjoint integration tolerance (rtol 1e-10 on |lam| ~ 40).
    np.testing.assert_allclose(plan.lam, ref, atol=1e-7)
    # The terminal increment matters away from T: without it lam(0) is off by more than 0.1.
    free = costates_by_adjoint(_di(p_are, **BOX), plan.t, plan.x, plan.u, plan.u_interp)
    assert np.abs(free[0] - ref[0]).max() > 0.1


def test_unreachable_terminal_set_is_reported_not_raised(p_are):
    ocp = _di(p_are, terminal_alpha=1e-6, **BOX)
    plan = make_solver("bspline_flat", ocp).solve(np.array([50.0, 0.0, 0.0, 0.0]))
    assert plan.status in (SolveStatus.INFEASIBLE, SolveStatus.FAILED)
    assert "IPOPT" in plan.message
    assert np.isinf(plan.cost)


def _vdp_tpbvp() -> OCP:
    xs = ca.SX.sym("x", 2)
    psi = ca.Function("psi", [xs], [xs[1] - xs[0] - 1])
    return OCP(
        van_der_pol(),
        5.0,
        0.5 * np.eye(2),
        0.5 * np.eye(1),
        np.zeros((2, 2)),
        terminal_constraint=psi,
    )


def test_van_der_pol_through_its_flat_output_matches_direct_transcription():
    ocp = _vdp_tpbvp()
    x0 = np.array([1.0, 0.0])
    plan = make_solver("bspline_flat", ocp, {"n_intervals": 20}).solve(x0)
    ref = make_solver("transcription", ocp, {"n_intervals": 200}).solve(x0)
    assert plan.success and ref.success, (plan.message, ref.message)
    # Terminal equality met to IPOPT's tolerance.
    assert abs(plan.x[-1, 1] - plan.x[-1, 0] - 1) < 1e-8
    # Both discretise the same problem (20 cubic pieces / 200 held inputs): measured cost
    # gap 2e-4 on 1.686, multiplier gap 1e-4; 1e-3 bounds both.
    assert plan.cost == pytest.approx(ref.cost, abs=1e-3)
    assert plan.multipliers["nu"][0] == pytest.approx(ref.multipliers["nu"][0], abs=1e-3)
    # lam(T) = nu psi_x = nu [-1, 1] (P = 0).
    lam_t = terminal_costate(ocp, plan.x[-1], plan.multipliers["nu"])
    np.testing.assert_allclose(plan.lam[-1], lam_t, atol=1e-9)
    np.testing.assert_allclose(plan.lam[-1], plan.multipliers["nu"][0] * np.array([-1, 1]))
    # Pontryagin with R = 1/2: u = -lam2 along the optimum (0.02: spline approximation).
    assert np.abs(plan.u[:, 0] + plan.lam[:, 1]).max() < 0.02


def test_van_der_pol_input_box_holds_at_the_constraint_points():
    ocp = OCP(
        van_der_pol(),
        5.0,
        np.eye(2),
        np.eye(1),
        np.eye(2),
        u_lb=np.array([-1.0]),
        u_ub=np.array([1.0]),
    )
    solver = make_solver("bspline_flat", ocp, {"n_intervals": 20})
    plan = solver.solve(np.array([1.0, 0.0]))
    assert plan.success, plan.message
    z = solver.basis.z_matrix(solver.box_times, 1) @ plan.multipliers["spline_coefficients"]
    u_box = np.array([float(solver.flat.input_map(zi)) for zi in z])
    assert np.abs(u_box).max() <= 1.0 + 1e-7  # IPOPT constraint tolerance
    assert np.abs(u_box).max() == pytest.approx(1.0, abs=1e-6)  # active
    # Same problem by direct transcription (held inputs, N = 100): costs within 1 %.
    ref = make_solver("transcription", ocp, {"n_intervals": 100}).solve(np.array([1.0, 0.0]))
    assert plan.cost == pytest.approx(ref.cost, rel=1e-2)


def test_flat_parametrisation_is_checked_against_the_model():
    z = ca.SX.sym("z", 6)
    x = ca.SX.sym("x", 4)
    wrong = FlatParametrization(
        n_outputs=2,
        state_map=ca.Function("s", [z], [ca.vertcat(z[0], z[2], z[1], z[3])]),
        input_map=ca.Function("u", [z], [ca.vertcat(2 * z[4], z[5])]),  # wrong gain
        output_map=ca.Function("y", [x], [ca.vertcat(x[0], x[2])]),
    )
    with pytest.raises(ValueError, match="does not reproduce"):
        BSplineFlatSolver(_di(np.eye(4)), flat=wrong)
    unicycle = dynamic_unicycle()
    ocp = OCP(unicycle, 5.0, np.eye(5), np.eye(2), np.eye(5))
    with pytest.raises(ValueError, match="no flat parametrisation"):
        make_solver("bspline_flat", ocp)
    with pytest.raises(ValueError, match="qp_backend"):
        make_solver("bspline_flat", _di(np.eye(4)), {"qp_backend": "gurobi"})


@pytest.mark.parametrize("boxed", [False, True])
def test_plans_are_immutable_and_equal_to_the_public_constructor(p_are, boxed):
    """The solver builds its plans without the defensive copies (read-only views of one fresh
    array): they must be indistinguishable from ``Plan(...)`` with the same fields, read-only
    for good, and not alias each other or the solver."""
    from dataclasses import fields

    from rhc.plan import Plan

    solver = make_solver("bspline_flat", _di(p_are, **(BOX if boxed else {})))
    first = solver.solve(X0)
    kept = {name: np.array(getattr(first, name)) for name in ("t", "x", "u", "lam")}
    public = Plan(**{f.name: getattr(first, f.name) for f in fields(Plan)})
    for f in fields(Plan):
        a, b = getattr(first, f.name), getattr(public, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
            assert a.dtype == np.float64 and a.flags.c_contiguous
            assert not a.flags.writeable
            with pytest.raises(ValueError):
                a.flags.writeable = True  # its memory is read-only at the source
        elif f.name != "multipliers":
            assert a == b
    second = solver.solve(-0.5 * X0)  # a second solve leaves the first plan as it was
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(first, name), value)
    assert not np.array_equal(second.x, first.x)
    # the unconstrained map: c = G x0 is the KKT solution of min c'Hc s.t. A_eq c = x0
    coef = first.multipliers["spline_coefficients"]
    np.testing.assert_allclose(solver._a_eq @ coef, X0, atol=1e-9)  # 1e-9: LU round-off
    assert first.cost == pytest.approx(coef @ solver._hess @ coef, rel=1e-9)


def test_daqp_warm_active_set_is_the_rows_at_a_bound(p_are):
    """DAQP's initial active set from a warm start: rows within ACTIVE_TOL of a bound
    (upper 1, lower 3, equality 5), against the plain definition, on warm starts with and
    without active rows; the cold-start array is never modified."""
    from rhc.solvers.qp_backends import ACTIVE_TOL

    solver = make_solver("bspline_flat", _di(p_are, **BOX))
    qp = solver._qp
    cold = qp._cold.copy()
    a_in, n_eq = qp._a[qp._n_eq :], qp._n_eq
    lo, hi = qp._lb[n_eq:], qp._ub[n_eq:]
    rng = np.random.default_rng(5)
    warms = [solver.solve(X0 * s).multipliers["spline_coefficients"] for s in (0.2, 1.0, 2.0)]
    warms += [rng.normal(size=solver.n_var) for _ in range(20)]
    n_active = 0
    for warm in warms:
        ax = a_in @ warm
        expect = cold.copy()
        at_hi = np.abs(ax - hi) <= ACTIVE_TOL
        at_lo = (np.abs(ax - lo) <= ACTIVE_TOL) & ~at_hi
        expect[n_eq:][at_hi] = 1
        expect[n_eq:][at_lo] = 3
        np.testing.assert_array_equal(qp._sense_from(warm), expect)
        n_active += int(np.count_nonzero(expect[n_eq:]))
    np.testing.assert_array_equal(qp._cold, cold)
    assert n_active > 0  # the boxed optima from 1x and 2x X0 saturate the input


@pytest.mark.parametrize("boxed", [False, True])
def test_a_solve_does_not_depend_on_what_the_solver_solved_before(p_are, boxed):
    """One solver object may serve many closed-loop runs (a sweep worker keeps it): the plan
    for (x0, warm start) must be bit-for-bit that of a fresh solver, after any history."""
    ocp = _di(p_are, **(BOX if boxed else {}))
    used = make_solver("bspline_flat", ocp)
    rng = np.random.default_rng(11)
    states = [X0 * rng.uniform(0.2, 2.0) + rng.normal(size=4) for _ in range(6)]
    plans, prev = [], None
    for x0 in states:
        prev = used.solve(x0, prev)
        plans.append(prev)
    if boxed:  # warm starts with active bounds (DAQP's initial active set not empty)
        assert sum(int(np.any(np.abs(p.u) >= 1.0 - 1e-9)) for p in plans) > 2
    for k in (1, 3, 5):
        fresh = make_solver("bspline_flat", ocp).solve(states[k], plans[k - 1])
        again = used.solve(states[k], plans[k - 1])
        for plan in (fresh, again):
            for name in ("x", "u", "lam"):
                np.testing.assert_array_equal(getattr(plan, name), getattr(plans[k], name))
            assert plan.cost == plans[k].cost
