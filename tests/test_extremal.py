"""Neighbouring-extremal correction: exactness (LQ), second order (Van der Pol), bounds."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_bvp

from rhc import extremal as ex
from rhc.models import double_integrator_2d, van_der_pol
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus
from rhc.solvers.bspline_flat import BSplineFlatSettings, BSplineFlatSolver
from rhc.solvers.lq_exact import FiniteHorizonLQ, LQExactSettings

A_DI, B_DI = double_integrator_2d().linearize_origin()
P_ARE = sla.solve_continuous_are(A_DI, B_DI, np.eye(4), np.eye(2))
X0 = np.array([5.0, -1.0, -6.0, 0.0])


def _on(t, plan, field="u"):
    vals = getattr(plan, field)
    return np.column_stack([np.interp(t, plan.t, c) for c in vals.T])


@pytest.fixture(scope="module")
def lq():
    ocp = OCP(double_integrator_2d(), 5.0, np.eye(4), np.eye(2), P_ARE)
    return ocp, FiniteHorizonLQ(ocp, LQExactSettings(n_grid=501)), ex.Hamiltonian(ocp)


def test_sweep_equals_twice_the_riccati_solution(lq):
    ocp, solver, ham = lq
    data = ex.prepare(solver.solve(X0), ham)
    assert not ham.needs_costates  # linear model: H's second derivatives are constant
    for i in (0, 100, 250, 500):
        # RK4 on 0.01 s steps of a smooth Riccati equation vs DOP853 at rtol 1e-11.
        np.testing.assert_allclose(
            data.S[i], 2 * solver.riccati_at(data.t[i]), rtol=1e-9, atol=1e-10
        )


def test_lq_correction_equals_the_resolve(lq):
    ocp, solver, ham = lq
    dx0 = np.array([0.3, -0.2, 0.1, 0.5])
    data = ex.prepare(solver.solve(X0), ham)
    cp = ex.corrected_plan(data, dx0)
    ref = solver.solve(X0 + dx0)
    # Exact in theory; sweep RK4 error ~1e-12 and the oracle's own tolerance ~1e-10.
    np.testing.assert_allclose(cp.u, _on(cp.t, ref), atol=1e-8)
    np.testing.assert_allclose(cp.x, _on(cp.t, ref, "x"), atol=1e-8)
    np.testing.assert_allclose(cp.lam, _on(cp.t, ref, "lam"), atol=1e-8)
    # The uncorrected plan is off by O(|dx0|): the check above is not vacuous.
    assert np.abs(_on(cp.t, solver.solve(X0)) - _on(cp.t, ref)).max() > 0.1


@pytest.mark.parametrize("variant", ex.VARIANTS)
def test_zero_mismatch_gives_exactly_zero_correction(lq, variant):
    ocp, solver, ham = lq
    plan = solver.solve(X0)
    data = ex.prepare(plan, ham, ex.SweepSettings(variant=variant))
    corr = ex.correct(data, np.zeros(4), 0.5)
    assert np.all(corr.du == 0.0) and np.all(corr.dx == 0.0)
    for tau in (0.0, 0.123, 0.5):
        assert np.array_equal(corr.u_at(tau), plan.u_at(tau))


def test_online_part_covers_the_period_and_validates(lq):
    ocp, solver, ham = lq
    data = ex.prepare(solver.solve(X0), ham)
    corr = ex.correct(data, np.ones(4), 0.5)
    assert corr.t[0] == 0.0 and corr.t[-1] == pytest.approx(0.5)
    assert corr.compute_time > 0 and data.sweep_time > 0
    with pytest.raises(ValueError, match=r"dx0 must have shape \(4,\), got \(3,\)"):
        ex.correct(data, np.ones(3), 0.5)
    with pytest.raises(ValueError, match="variant must be one of"):
        ex.SweepSettings(variant="clip")


# ------------------------------------------------------------------ Van der Pol, order
T_VDP = 5.0


def _vdp_rhs(t, y):
    x1, x2, l1, l2 = y
    u = -0.5 * l2  # H_u = 2u + lam2 = 0
    return np.vstack(
        [
            x2,
            -x1 + (1 - x1**2) * x2 + u,
            -(2 * x1 + l2 * (-1 - 2 * x1 * x2)),
            -(2 * x2 + l1 + l2 * (1 - x1**2)),
        ]
    )


def _vdp_solve(x0, guess=None):
    """Independent re-solve: the Pontryagin TPBVP by collocation at tol 1e-10 (terminal cost
    x(T)'x(T), so lam(T) = 2 x(T))."""
    tm = np.linspace(0, T_VDP, 201)
    y0 = np.zeros((4, tm.size)) if guess is None else guess.sol(tm)

    def bc(ya, yb):
        return np.array([ya[0] - x0[0], ya[1] - x0[1], yb[2] - 2 * yb[0], yb[3] - 2 * yb[1]])

    sol = solve_bvp(_vdp_rhs, bc, tm, y0, tol=1e-10, max_nodes=100000)
    assert sol.success, sol.message
    return sol


def test_correction_error_is_second_order_for_van_der_pol():
    ocp = OCP(van_der_pol(), T_VDP, np.eye(2), np.eye(1), np.eye(2))
    x0 = np.array([1.0, 0.0])
    nominal = _vdp_solve(x0)
    tg = np.linspace(0, T_VDP, 1001)
    y = nominal.sol(tg)
    plan = Plan(
        t=tg, x=y[:2].T, u=(-0.5 * y[3])[:, None], lam=y[2:].T, cost=float("nan"),
        status=SolveStatus.OPTIMAL, message="", solve_time=0.0, solver="tpbvp-fixture",
    )  # fmt: skip
    ham = ex.Hamiltonian(ocp)
    assert ham.needs_costates
    data = ex.prepare(plan, ham, ex.SweepSettings(max_step=0.005))
    direction = np.array([0.6, -0.8])
    eps = np.logspace(-3, -1, 5)  # two decades of |dx0|
    err_c, err_u = [], []
    for e in eps:
        ref = _vdp_solve(x0 + e * direction, nominal)
        cp = ex.corrected_plan(data, e * direction)
        u_ref = -0.5 * ref.sol(cp.t)[3]
        err_c.append(np.abs(cp.u[:, 0] - u_ref).max())
        err_u.append(np.abs(_on(cp.t, plan)[:, 0] - u_ref).max())
    slope_c = np.polyfit(np.log(eps), np.log(err_c), 1)[0]
    slope_u = np.polyfit(np.log(eps), np.log(err_u), 1)[0]
    # Measured 2.00 and 0.99; +-0.15 allows for the sweep / collocation errors (~1e-9) that
    # enter at the smallest |dx0| where the corrected error is ~5e-7.
    assert slope_c == pytest.approx(2.0, abs=0.15)
    assert slope_u == pytest.approx(1.0, abs=0.15)
    assert err_c[0] < 1e-3 * err_u[0]


# ------------------------------------------------------------------ input bounds
def test_bound_aware_variants_against_the_constrained_resolve():
    """|u_i| <= 1 with the bound active at the start: both bound-aware variants respect the
    box and the active-set one is closer to the re-solve than saturation."""
    ocp = OCP(
        double_integrator_2d(), 5.0, np.eye(4), np.eye(2), P_ARE,
        u_lb=-np.ones(2), u_ub=np.ones(2),
    )  # fmt: skip
    solver = BSplineFlatSolver(ocp, BSplineFlatSettings(n_intervals=40, samples_per_interval=4))
    plan = solver.solve(X0)
    assert plan.success and np.isclose(np.abs(plan.u[0]).max(), 1.0)  # active at t = 0
    dx0 = np.array([0.1, -0.1, 0.05, 0.1])
    ref = solver.solve(X0 + dx0)
    ham = ex.Hamiltonian(ocp)
    h = 0.5
    err = {}
    for variant in ("saturate", "active_set"):
        data = ex.prepare(plan, ham, ex.SweepSettings(variant=variant))
        corr = ex.correct(data, dx0, h)
        taus = np.linspace(0, h, 51)
        u = np.array([corr.u_at(tau) for tau in taus])
        assert np.all(np.abs(u) <= 1.0)
        err[variant] = np.abs(u - np.array([ref.u_at(tau) for tau in taus])).max()
    # Measured: active_set 1e-12 (the active inputs stay at the bound, the free ones follow
    # the reduced sweep), saturate 0.22 (the unconstrained sweep moves an active input
    # inward). A factor 100 leaves room for QP tolerances.
    assert err["active_set"] < 1e-2 * err["saturate"]
    assert err["saturate"] > 0.05


def test_constant_coefficients_reuse_the_whole_offline_part_only_on_the_same_grid():
    """Linear model, quadratic cost: prepare's arrays depend on the plan grid, the settings and
    the free masks alone; a second plan on the same grid gets the first call's arrays (the
    same objects), equal bit for bit to a fresh Hamiltonian's; another grid recomputes."""
    ocp = OCP(double_integrator_2d(), 5.0, np.eye(4), np.eye(2), P_ARE)
    ham = ex.Hamiltonian(ocp)
    coarse = BSplineFlatSolver(ocp, BSplineFlatSettings(n_intervals=10))
    fine = BSplineFlatSolver(ocp, BSplineFlatSettings(n_intervals=12))
    first = ex.prepare(coarse.solve(X0), ham)
    second = ex.prepare(coarse.solve(-2.0 * X0), ham)
    fresh = ex.prepare(coarse.solve(-2.0 * X0), ex.Hamiltonian(ocp))
    names = ("t", "S", "gain", "propagator", "free", "transition", "gain_transition")
    for name in names:
        assert getattr(second, name) is getattr(first, name), name
        assert np.array_equal(getattr(second, name), getattr(fresh, name)), name
        assert not getattr(second, name).flags.writeable
    assert second.plan is not first.plan and not second.u_lb.flags.writeable
    other = ex.prepare(fine.solve(X0), ham)  # another grid: computed, not reused
    assert other.t.shape != first.t.shape
    alone = ex.prepare(fine.solve(X0), ex.Hamiltonian(ocp))
    for name in names:
        assert np.array_equal(getattr(other, name), getattr(alone, name)), name
    coarser = ex.SweepSettings(max_step=0.05)  # other settings: computed, not reused
    assert ex.prepare(coarse.solve(X0), ham, coarser).t.size < first.t.size
    saturating = ex.prepare(coarse.solve(X0), ham, ex.SweepSettings(variant="saturate"))
    assert saturating.variant == "saturate" and saturating.gain is not first.gain
    for n in range(2 * ex.DATA_MEMO_SIZE):  # the memo stays bounded
        solver = BSplineFlatSolver(ocp, BSplineFlatSettings(n_intervals=4 + n))
        ex.prepare(solver.solve(X0), ham)
    assert len(ham._data_memo) == ex.DATA_MEMO_SIZE
