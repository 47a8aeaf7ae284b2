"""Chapter-3 certificate: LMI, K_J, x_c, r, condition (49), Proposition 1."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from rhc import robustness as rb
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.solvers.lq_exact import FiniteHorizonLQ, LQExactSettings

A_DI, B_DI = double_integrator_2d().linearize_origin()


def test_lmi_known_answer_double_integrator():
    """Q = I: Q + (d/2)(A + A') has eigenvalues 1 +- d/2 (each twice), so the LMI holds
    exactly for d < 2."""
    q = np.eye(4)
    assert rb.max_execution_horizon(q, A_DI) == pytest.approx(2.0, abs=1e-12)
    for d in (0.1, 0.5, 1.7):
        eig = np.sort(np.linalg.eigvalsh(rb.lmi_matrix(q, A_DI, d)))
        np.testing.assert_allclose(eig, [1 - d / 2] * 2 + [1 + d / 2] * 2, atol=1e-14)
    assert rb.lmi_holds(q, A_DI, 1.999)
    assert not rb.lmi_holds(q, A_DI, 2.0)  # singular at the bound: not positive definite
    assert not rb.lmi_holds(q, A_DI, 2.001)


def test_max_execution_horizon_matches_bisection_for_general_q():
    rng = np.random.default_rng(3)
    m = rng.standard_normal((4, 4))
    q = m @ m.T + 0.5 * np.eye(4)
    a = rng.standard_normal((4, 4))
    d_star = rb.max_execution_horizon(q, a)
    lo, hi = 0.0, 10.0 * d_star  # independent: bisection on the smallest eigenvalue
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.linalg.eigvalsh(rb.lmi_matrix(q, a, mid)).min() > 0 else (lo, mid)
    assert d_star == pytest.approx(lo, rel=1e-10)
    # A stable symmetric A makes QA + A'Q <= 0 for Q = I... and a negative-definite one never
    # bounds d when it is positive semidefinite: A = +I gives inf.
    assert rb.max_execution_horizon(np.eye(2), np.eye(2)) == float("inf")
    with pytest.raises(ValueError, match="needs Q positive definite"):
        rb.max_execution_horizon(np.diag([1.0, 0.0]), np.eye(2))


def test_certificate_hand_checkable_scalar_case():
    """x' = u, Q = 1, d = 0.1, K_J = 2, b = 0.5, |u| <= 1:
    LMI = 1, Qt = 0.1, H = 1 / (2 K_J b) = 0.5, x_c = -(d^2/2)/Qt u = -0.05 u,
    R_c = 0.05, r = 0.05 + sqrt(2)."""
    c = rb.certificate(np.eye(1), np.zeros((1, 1)), np.eye(1), 0.1, 2.0, 0.5, ([-1.0], [1.0]))
    assert c.lmi_ok and c.lmi_min_eig == pytest.approx(1.0, abs=1e-15)
    assert c.Qt[0, 0] == pytest.approx(0.1, abs=1e-15)
    assert c.lambda_min_H == pytest.approx(0.5, abs=1e-15)
    np.testing.assert_allclose(np.sort(c.x_c[:, 0]), [-0.05, 0.05], atol=1e-15)
    assert c.R_c == pytest.approx(0.05, abs=1e-15)
    assert c.r == pytest.approx(0.05 + np.sqrt(2.0), abs=1e-14)
    # Keeping x_c'Qt x_c = 2.5e-4 next to 2 K_J b d = 0.2 scales the semi-axis by
    # sqrt(0.20025 / 0.2).
    assert c.r_with_offset == pytest.approx(0.05 + np.sqrt(2.0) * np.sqrt(0.20025 / 0.2), abs=1e-14)
    assert c.vacuous_for(1.0) and not c.vacuous_for(2.0)


def test_completing_the_square_identity():
    """x'Qt x + d^2 u'B'Q x = (x - x_c)'Qt (x - x_c) - x_c'Qt x_c for every x, u."""
    rng = np.random.default_rng(0)
    q, d = np.diag([1.0, 2.0, 0.5, 1.5]), 0.3
    c = rb.certificate(q, A_DI, B_DI, d, 3.0, 1.0, (-np.ones(2), np.ones(2)))
    for _ in range(20):
        x = rng.standard_normal(4)
        u = rng.uniform(-1, 1, size=2)
        x_c = -(d**2 / 2) * np.linalg.solve(c.Qt, q @ B_DI @ u)
        lhs = x @ c.Qt @ x + d**2 * u @ B_DI.T @ q @ x
        rhs = (x - x_c) @ c.Qt @ (x - x_c) - x_c @ c.Qt @ x_c
        assert lhs == pytest.approx(rhs, rel=1e-12, abs=1e-12)


def test_x_c_radius_against_brute_force_over_the_box():
    q = np.diag([1.0, 3.0, 2.0, 0.5])
    lb, ub = np.array([-1.0, -0.5]), np.array([2.0, 1.0])
    c = rb.certificate(q, A_DI, B_DI, 0.2, 5.0, 2.0, (lb, ub))
    g1, g2 = np.meshgrid(np.linspace(lb[0], ub[0], 41), np.linspace(lb[1], ub[1], 41))
    us = np.column_stack([g1.ravel(), g2.ravel()])
    x_c = -(0.2**2 / 2) * np.linalg.solve(c.Qt, q @ B_DI @ us.T).T
    brute = np.linalg.norm(x_c, axis=1).max()
    # The grid contains the vertices, where the convex |x_c(u)| is largest: equal to round-off.
    assert c.R_c == pytest.approx(brute, rel=1e-13)
    assert c.r == pytest.approx(c.R_c + 1.0 / np.sqrt(c.lambda_min_H), rel=1e-14)


@pytest.fixture(scope="module")
def lq_setup():
    q, r = np.eye(4), np.eye(2)
    p = sla.solve_continuous_are(A_DI, B_DI, q, r) * 1.5
    ocp = OCP(double_integrator_2d(), 5.0, q, r, p)
    return ocp, FiniteHorizonLQ(ocp, LQExactSettings(n_grid=101))


def test_lq_value_matrix_matches_the_riccati_integration(lq_setup):
    ocp, solver = lq_setup
    pi = rb.lq_value_matrix(A_DI, B_DI, ocp.Q, ocp.R, ocp.P, ocp.horizon)
    # lq_exact integrates the Riccati ODE with DOP853 at rtol 1e-11: agree to 1e-9.
    np.testing.assert_allclose(pi, solver.riccati_at(0.0), rtol=1e-9, atol=1e-10)


def test_lipschitz_lq_ball_is_two_norm_times_radius_and_bounds_samples(lq_setup):
    ocp, solver = lq_setup
    pi = solver.riccati_at(0.0)
    rho = 10.0
    est = rb.lipschitz_lq(rb.lq_value_matrix(A_DI, B_DI, ocp.Q, ocp.R, ocp.P, 5.0), rho)
    assert est.K_J == pytest.approx(2 * np.linalg.norm(pi, 2) * rho, rel=1e-9)
    # The closed form is attained: the gradient at argmax has norm K_J.
    assert np.linalg.norm(2 * pi @ est.argmax) == pytest.approx(est.K_J, rel=1e-9)
    samp = rb.lipschitz_sampled(solver.solve, 4, rho, np.random.default_rng(1), n_samples=200)
    # Sampling never exceeds the supremum, and with 100 boundary points in 4-D it comes
    # within 3 % of it (the top eigenspace is 2-D: the squared projection is uniform on [0,1]).
    assert samp.K_J <= est.K_J * (1 + 1e-9)
    assert samp.K_J >= 0.97 * est.K_J
    fd = rb.lipschitz_sampled(
        solver.solve, 4, rho, np.random.default_rng(2), n_samples=6, method="finite_difference"
    )
    co = rb.lipschitz_sampled(solver.solve, 4, rho, np.random.default_rng(2), n_samples=6)
    # J* is quadratic: central differences are exact up to round-off of costs ~1e2 / 1e-5.
    assert fd.K_J == pytest.approx(co.K_J, rel=1e-6)


def test_lipschitz_lq_box_against_brute_force(lq_setup):
    ocp, solver = lq_setup
    pi = solver.riccati_at(0.0)
    rho = 2.0
    est = rb.lipschitz_lq(pi, rho, shape="box")
    pts = rb.sample_region(rho, 4, 4000, np.random.default_rng(5), shape="box")
    brute = np.linalg.norm(2 * pts @ pi, axis=1).max()
    assert brute <= est.K_J * (1 + 1e-12)
    assert np.all(np.abs(est.argmax) == rho)  # a vertex
    assert np.linalg.norm(2 * pi @ est.argmax) == pytest.approx(est.K_J, rel=1e-12)


def test_decrease_region_scalar_closed_form():
    """x' = -x, Q = 1: x^2 + d f x = (1 - d) x^2 >= 2 K_J b  <=>  |x| >= sqrt(2 K_J b/(1-d))."""
    d, kj, b = 0.1, 1.5, 0.3
    pts = rb.grid_points([np.linspace(-3, 3, 6001)])
    reg = rb.decrease_region(lambda x: -x, np.eye(1), d, kj, b, pts)
    edge = np.sqrt(2 * kj * b / (1 - d))
    assert reg.r_fail == pytest.approx(edge, abs=1e-3)  # grid spacing 1e-3
    assert np.all(reg.holds == (np.abs(pts[:, 0]) >= edge - 1e-12))


def test_proposition1_thesis_value():
    """Thesis 4.5: |g| <= 0.5 sqrt(2), h = 0.5 -> (b h)^2 = 0.125."""
    chk = rb.proposition1(0.5 * np.sqrt(2), 0.5, threshold=0.2)
    assert chk.bh_squared == pytest.approx(0.125, rel=1e-12)
    assert chk.holds and chk.dx0_bound == pytest.approx(0.5 * np.sqrt(2) * 0.5)
    assert not rb.proposition1(0.5 * np.sqrt(2), 0.5, threshold=0.1).holds


def test_validation_messages():
    with pytest.raises(ValueError, match="certificate needs K_J > 0"):
        rb.certificate(np.eye(1), np.zeros((1, 1)), np.eye(1), 0.1, 0.0, 1.0, ([-1], [1]))
    with pytest.raises(ValueError, match=r"u_box must be \(lower, upper\)"):
        rb.certificate(np.eye(1), np.zeros((1, 1)), np.eye(1), 0.1, 1.0, 1.0, [1, 2, 3])
    with pytest.raises(ValueError, match="region shape must be one of"):
        rb.lipschitz_lq(np.eye(2), 1.0, shape="sphere")
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        rb.sample_region(1.0, 2, 4, 7)
    c = rb.certificate(np.eye(4), A_DI, B_DI, 2.5, 1.0, 1.0, (-np.ones(2), np.ones(2)))
    assert not c.lmi_ok and c.r == float("inf") and c.vacuous_for(1e9)


def test_certificate_report_verdicts_and_entry_time():
    from harness.certificate import certificate_report

    t = np.linspace(0.0, 10.0, 101)
    x = (3.0 * np.exp(-t))[:, None]  # |x| = 3 e^-t
    rep = certificate_report(
        t, x, Q=np.eye(1), A=np.zeros((1, 1)), B=np.eye(1), d=0.1, b=0.5,
        u_lb=np.array([-1.0]), u_ub=np.array([1.0]), region_radii=[1.0, 5.0],
        lipschitz=[2.0, 2.0],
    )  # fmt: skip
    r = 0.05 + np.sqrt(2.0)  # the hand-checked scalar case above
    e1, e5 = rep.entries
    assert e1.certificate.r == pytest.approx(r, abs=1e-14)
    assert e1.vacuous and not e5.vacuous
    assert "exceeds the K_J region radius 1: the certificate is vacuous here" in rep.text
    # 3 e^-t <= r from t = ln(3 / r) on; the first grid time at or after it.
    assert e1.enter_time == pytest.approx(np.ceil(np.log(3 / r) / 0.1) * 0.1, abs=1e-12)
    assert set(rep.figures) == {"norm_vs_r", "r_vs_region"}
