"""Direct transcription against the LQ oracle, the adjoint equation and Pontryagin."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rhc.costates import costates_by_adjoint
from rhc.models import double_integrator_2d, van_der_pol
from rhc.ocp import OCP
from rhc.plan import SolveStatus
from rhc.solvers import SOLVERS, TranscriptionSettings, make_solver

X0 = np.array([5.0, -1.0, -6.0, 0.0])


def _di(**kw) -> OCP:
    return OCP(double_integrator_2d(), 5.0, np.eye(4), np.eye(2), np.eye(4), **kw)


@pytest.mark.parametrize("method", ["multiple_shooting", "collocation"])
def test_unconstrained_converges_to_the_oracle(method):
    ocp = _di()
    ref = make_solver("lq_exact", ocp).solve(X0)
    gaps = []
    for n in (25, 50, 100):
        plan = make_solver("transcription", ocp, {"n_intervals": n, "method": method}).solve(X0)
        assert plan.success, plan.message
        gaps.append(plan.cost - ref.cost)
    # Held inputs are admissible, so the cost is above the optimum up to the RK4 / Radau
    # quadrature error (far below 1e-6 here); the gap is O(h^2): at least 3x per halving.
    assert all(g > -1e-6 for g in gaps)
    assert gaps[0] > 3 * gaps[1] > 9 * gaps[2]
    assert gaps[1] < 1e-3 * ref.cost  # measured 5e-4 relative at N = 50


@pytest.mark.parametrize("method", ["multiple_shooting", "collocation"])
def test_multiplier_costates_equal_the_backward_adjoint(method):
    ocp = _di(u_lb=-np.ones(2), u_ub=np.ones(2))
    plan = make_solver("transcription", ocp, {"method": method}).solve(X0)
    assert plan.success and plan.u_interp == "zoh"
    lam = costates_by_adjoint(ocp, plan.t, plan.x, plan.u, plan.u_interp)
    # Sign and scaling: lam(t_k) = -(IPOPT multiplier). The double integrator's A is
    # nilpotent, so RK4 and Radau integrate it exactly and the discrete multipliers are the
    # continuous costates: measured 1e-14 (shooting) and 2e-12 (collocation). Integrated
    # across the held input's kinks in one adaptive solve, the adjoint had been off by up to
    # 7e-5 (3e-8 to 7e-5 depending on the BLAS kernel).
    np.testing.assert_allclose(plan.lam, lam, atol=1e-9)
    ref = make_solver("lq_exact", _di()).solve(X0)
    # Without the box the initial costate is the oracle's 2 S(0) x0 to O(h) (0.015 at
    # h = 0.1 measured); with the box it differs by far more.
    free = make_solver("transcription", _di(), {"method": method}).solve(X0)
    np.testing.assert_allclose(free.lam[0], ref.lam[0], atol=0.05)


def test_shooting_and_collocation_agree():
    ocp = _di(u_lb=-np.ones(2), u_ub=np.ones(2))
    a = make_solver("transcription", ocp, {"method": "multiple_shooting"}).solve(X0)
    b = make_solver("transcription", ocp, {"method": "collocation"}).solve(X0)
    # Same held-input problem, two exact-to-O(h^4) integrations: 1e-5 on a cost of 117.
    assert a.cost == pytest.approx(b.cost, abs=1e-5)
    np.testing.assert_allclose(a.u, b.u, atol=1e-4)
    assert np.abs(a.u).max() <= 1.0 + 1e-8  # box imposed as variable bounds


def test_van_der_pol_terminal_equality_and_pontryagin():
    xs = ca.SX.sym("x", 2)
    psi = ca.Function("psi", [xs], [xs[1] - xs[0] - 1])
    ocp = OCP(
        van_der_pol(),
        5.0,
        0.5 * np.eye(2),
        0.5 * np.eye(1),
        np.zeros((2, 2)),
        terminal_constraint=psi,
    )
    plan = make_solver("transcription", ocp, {"n_intervals": 100}).solve(np.array([1.0, 0.0]))
    assert plan.success, plan.message
    assert abs(plan.x[-1, 1] - plan.x[-1, 0] - 1) < 1e-8  # IPOPT feasibility
    nu = plan.multipliers["nu"]
    # lam(T) = nu psi_x = nu [-1, 1] (P = 0), from the multipliers (1e-9: KKT tolerance).
    np.testing.assert_allclose(plan.lam[-1], nu[0] * np.array([-1.0, 1.0]), atol=1e-9)
    # H = x'Qx + 0.5 u^2 + lam'f gives u = -lam2; held inputs vs node costates: O(h),
    # measured 0.06 at h = 0.05.
    assert np.abs(plan.u[:-1, 0] + plan.lam[:-1, 1]).max() < 0.1
    # Warm start from its own plan lands on the same optimum in fewer iterations.
    again = make_solver("transcription", ocp, {"n_intervals": 100}).solve(
        np.array([1.0, 0.0]), warm_start=plan
    )
    assert again.cost == pytest.approx(plan.cost, rel=1e-8)


def test_unreachable_terminal_equality_reports_infeasible():
    xs = ca.SX.sym("x", 4)
    psi = ca.Function("psi", [xs], [xs[0] - 100.0])  # |u| <= 1 cannot move 95 m in 5 s
    ocp = _di(u_lb=-np.ones(2), u_ub=np.ones(2), terminal_constraint=psi)
    plan = make_solver("transcription", ocp).solve(X0)
    assert plan.status is SolveStatus.INFEASIBLE
    assert "Infeasible_Problem_Detected" in plan.message
    assert np.isinf(plan.cost)


def test_registry_errors_name_the_bad_value():
    assert set(SOLVERS) == {
        "bspline_flat",
        "bspline_flat_torque",
        "transcription",
        "lq_exact",
        "tpbvp_shooting",
        "tpbvp_collocation",
        "nmpc",
        "advanced_step",
        "rti",
    }
    with pytest.raises(ValueError, match="unknown solver 'ntg'"):
        make_solver("ntg", _di())
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['intervals'\]"):
        make_solver("transcription", _di(), {"intervals": 10})
    with pytest.raises(
        ValueError, match=r"TranscriptionSettings.method: found 'pseudospectral'; expected one of"
    ):
        TranscriptionSettings(method="pseudospectral")
    with pytest.raises(ValueError, match=r"n_intervals: found 0; expected an int in \[1, 10000\]"):
        TranscriptionSettings(n_intervals=0)
    with pytest.raises(TypeError, match="must be TranscriptionSettings"):
        make_solver("transcription", _di(), 3)
