"""The finite-horizon LQ oracle against closed forms and the adjoint equation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import simpson

from rhc.costates import costates_by_adjoint
from rhc.models import double_integrator_2d, van_der_pol
from rhc.ocp import OCP
from rhc.solvers import make_solver
from rhc.solvers.lq_exact import FiniteHorizonLQ, LQExactSettings

X0 = np.array([5.0, -1.0, -6.0, 0.0])


def _di_ocp(p: np.ndarray | None = None, **kw) -> OCP:
    model = double_integrator_2d()
    p = np.eye(4) if p is None else p
    return OCP(model, 5.0, np.eye(4), np.eye(2), p, **kw)


def _are() -> np.ndarray:
    a, b = double_integrator_2d().linearize_origin()
    return sla.solve_continuous_are(a, b, np.eye(4), np.eye(2))


def test_riccati_stays_at_the_algebraic_solution_when_started_there():
    p_are = _are()
    lq = FiniteHorizonLQ(_di_ocp(p_are))
    for t in (0.0, 1.3, 5.0):
        # 1e-8: the integration tolerance is rtol 1e-11 on entries of size ~2.
        np.testing.assert_allclose(lq.riccati_at(t), p_are, atol=1e-8)


def test_riccati_matches_the_hamiltonian_matrix_exponential():
    ocp = _di_ocp(np.diag([2.0, 0.5, 1.0, 3.0]))
    lq = FiniteHorizonLQ(ocp)
    a, b = ocp.model.linearize_origin()
    q, r, p = np.array(ocp.Q), np.array(ocp.R), np.array(ocp.P)
    # z = [x; lam], x' = Ax - B R^-1 B' lam / 2, lam' = -2 Q x - A' lam, lam(T) = 2 P x(T).
    ham = np.block([[a, -0.5 * b @ np.linalg.solve(r, b.T)], [-2.0 * q, -a.T]])
    for t in (0.0, 2.0, 4.5):
        blocks = sla.expm(ham * (t - ocp.horizon)) @ np.vstack([np.eye(4), 2.0 * p])
        s_exact = 0.5 * blocks[4:] @ np.linalg.inv(blocks[:4])
        # 1e-7: Riccati integration tolerance; expm is exact to ~1e-12 here.
        np.testing.assert_allclose(lq.riccati_at(t), s_exact, atol=1e-7)


def test_plan_cost_equals_the_integrated_closed_loop_cost():
    ocp = _di_ocp()
    plan = FiniteHorizonLQ(ocp, LQExactSettings(n_grid=2001)).solve(X0)
    stage = np.einsum("ki,ij,kj->k", plan.x, ocp.Q, plan.x) + np.einsum(
        "ki,ij,kj->k", plan.u, ocp.R, plan.u
    )
    integrated = simpson(stage, x=plan.t) + ocp.terminal_cost(plan.x[-1])
    # 1e-8 relative: Simpson's rule on 2001 points of a smooth integrand plus the
    # integration tolerance of the closed-loop transition matrix.
    assert plan.cost == pytest.approx(integrated, rel=1e-8)
    assert plan.cost == pytest.approx(float(X0 @ FiniteHorizonLQ(ocp).riccati_at(0.0) @ X0))


def test_costates_and_gain_are_consistent():
    ocp = _di_ocp()
    lq = FiniteHorizonLQ(ocp)
    plan = lq.solve(X0)
    lam = costates_by_adjoint(ocp, plan.t, plan.x, plan.u, plan.u_interp)
    # 1e-6: adjoint tolerance (rtol 1e-10) plus the fourth-order state interpolation
    # on a grid of 0.01 s.
    np.testing.assert_allclose(plan.lam, lam, atol=1e-6)
    i = 137
    np.testing.assert_allclose(plan.u[i], lq.riccati_gain_at(plan.t[i]) @ plan.x[i], atol=1e-12)
    # Pontryagin: u = -R^-1 B' lam / 2.
    b = ocp.model.linearize_origin()[1]
    np.testing.assert_allclose(plan.u, -0.5 * plan.lam @ b, atol=1e-12)


def test_rejects_problems_it_cannot_solve_exactly():
    with pytest.raises(ValueError, match="input bounds"):
        FiniteHorizonLQ(_di_ocp(u_lb=-np.ones(2), u_ub=np.ones(2)))
    with pytest.raises(ValueError, match="terminal set"):
        FiniteHorizonLQ(_di_ocp(terminal_alpha=1.0))
    vdp = van_der_pol()
    with pytest.raises(ValueError, match="nonlinear"):
        FiniteHorizonLQ(OCP(vdp, 5.0, np.eye(2), np.eye(1), np.eye(2)))
    with pytest.raises(ValueError, match="n_grid"):
        make_solver("lq_exact", _di_ocp(), {"n_grid": 1})
    with pytest.raises(ValueError, match="t must lie"):
        FiniteHorizonLQ(_di_ocp()).riccati_at(6.0)


def test_non_finite_initial_state_is_a_failed_plan_not_an_exception():
    plan = FiniteHorizonLQ(_di_ocp()).solve(np.array([np.nan, 0.0, 0.0, 0.0]))
    assert not plan.success
    assert "non-finite" in plan.message
