"""Quasi-infinite terminal ingredients (SPEC section 2, Chen & Allgoewer 1998)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from rhc.models import NominalModel, double_integrator_2d, van_der_pol
from rhc.terminal import DEFAULT_KAPPA_FRACTION, _Lemma1Check, terminal_ingredients

DI = double_integrator_2d()
VDP = van_der_pol()
SQRT3 = np.sqrt(3.0)


def lyapunov_residual(ti, Q: np.ndarray, R: np.ndarray) -> float:
    a = ti.A_K + ti.kappa * np.eye(ti.P.shape[0])
    res = a.T @ ti.P + ti.P @ a + Q + ti.K.T @ R @ ti.K
    return float(np.max(np.abs(res)))


def test_double_integrator_lyapunov_and_definiteness() -> None:
    Q, R = np.eye(4), np.eye(2)
    ti = terminal_ingredients(DI, Q, R, -np.ones(2), np.ones(2))
    # Solved by Bartels-Stewart on O(1)-O(10) entries: 1e-10 is rounding level.
    assert lyapunov_residual(ti, Q, R) < 1e-10
    assert np.linalg.eigvalsh(ti.P).min() > 0.1
    # Closed-loop eigenvalues of the 1D block with K = -[1, sqrt3]: s^2 + sqrt3 s + 1,
    # real part -sqrt3/2 = kappa_max.
    assert ti.kappa_max == pytest.approx(SQRT3 / 2, rel=1e-12)
    assert ti.kappa == pytest.approx(DEFAULT_KAPPA_FRACTION * SQRT3 / 2, rel=1e-12)
    # The erratum: the printed matrix has a negative diagonal entry; ours has none.
    assert np.all(np.diag(ti.P) > 0)


def test_kappa_zero_gives_the_riccati_solution_in_closed_form() -> None:
    # 1D double integrator, q = r = 1: S = [[sqrt3, 1], [1, sqrt3]], K = -[1, sqrt3].
    ti = terminal_ingredients(DI, np.eye(4), np.eye(2), kappa=0.0)
    block = np.array([[SQRT3, 1.0], [1.0, SQRT3]])
    expected = np.zeros((4, 4))
    expected[:2, :2] = block
    expected[2:, 2:] = block
    # Two different algorithms (Lyapunov vs closed form): rounding, 1e-10.
    np.testing.assert_allclose(ti.P, expected, atol=1e-10)
    np.testing.assert_allclose(ti.riccati, expected, atol=1e-10)
    np.testing.assert_allclose(ti.K, [[-1, -SQRT3, 0, 0], [0, 0, -1, -SQRT3]], atol=1e-10)
    assert ti.alpha == np.inf
    assert "whole state space" in ti.alpha_method


def test_kappa_zero_equals_are_for_a_general_weighting() -> None:
    Q = np.diag([2.0, 0.5, 3.0, 1.0])
    R = np.diag([0.3, 2.0])
    ti = terminal_ingredients(DI, Q, R, kappa=0.0)
    A, B = DI.linearize_origin()
    np.testing.assert_allclose(ti.P, solve_continuous_are(A, B, Q, R), atol=1e-9)


def test_alpha_is_tight_for_the_input_box() -> None:
    ti = terminal_ingredients(
        DI, np.eye(4), np.eye(2), np.array([-1.0, -2.0]), np.array([1.5, 0.5])
    )
    radii = np.array([1.0, 0.5])  # min(u_ub, -u_lb) per input
    p_inv = np.linalg.inv(ti.P)
    binding = []
    for i, k in enumerate(ti.K):
        q = k @ p_inv @ k
        x_star = np.sqrt(ti.alpha / q) * p_inv @ k  # boundary point maximising k_i x
        assert x_star @ ti.P @ x_star == pytest.approx(ti.alpha, rel=1e-12)
        binding.append(abs(k @ x_star) / radii[i])
    # The binding input reaches its bound exactly (rounding), the other stays inside.
    assert max(binding) == pytest.approx(1.0, rel=1e-12)
    i = int(np.argmax(binding))
    k = ti.K[i]
    x_out = np.sqrt(1.001 * ti.alpha / (k @ p_inv @ k)) * p_inv @ k  # 0.1 % larger level
    assert abs(k @ x_out) > radii[i]
    # Random points inside the set all respect the box.
    rng = np.random.default_rng(5)
    z = rng.normal(size=(20000, 4))
    z *= (rng.uniform(size=(20000, 1)) ** 0.25) / np.linalg.norm(z, axis=1, keepdims=True)
    xs = np.sqrt(ti.alpha) * np.linalg.solve(np.linalg.cholesky(ti.P).T, z.T).T
    u = xs @ ti.K.T
    assert np.all(u <= np.array([1.5, 0.5]) + 1e-12) and np.all(u >= np.array([-1.0, -2.0]) - 1e-12)


def test_kappa_out_of_range_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"kappa must lie in \[0, kappa_max\) = \[0, 0.866025\)"):
        terminal_ingredients(DI, np.eye(4), np.eye(2), kappa=0.9)
    with pytest.raises(ValueError, match="got -0.1"):
        terminal_ingredients(DI, np.eye(4), np.eye(2), kappa=-0.1)


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="interior"):
        terminal_ingredients(DI, np.eye(4), np.eye(2), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match=r"Q must have shape \(4, 4\)"):
        terminal_ingredients(DI, np.eye(3), np.eye(2))
    # The unicycle is not stabilisable at the origin (its lateral position is unreachable
    # to first order): no Riccati solution.
    from rhc.models import dynamic_unicycle

    with pytest.raises(ValueError, match="stabilisable"):
        terminal_ingredients(dynamic_unicycle(), np.eye(5), np.eye(2))


def lemma1_margin(ti, model: NominalModel, xs: np.ndarray) -> np.ndarray:
    """x'P phi - kappa x'Px on rows of xs, phi = f(x, Kx) - A_K x, evaluated with numpy."""
    out = []
    for x in xs:
        phi = model.rhs(x, ti.K @ x) - ti.A_K @ x
        out.append(x @ ti.P @ phi - ti.kappa * x @ ti.P @ x)
    return np.array(out)


def ellipse_points(P: np.ndarray, level: float, n_angles: int, radii: np.ndarray) -> np.ndarray:
    """Polar grid of the 2D ellipsoid x'Px <= level (radii are fractions of the boundary)."""
    ang = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    z = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    zr = (z[None, :, :] * radii[:, None, None]).reshape(-1, 2)
    return np.sqrt(level) * np.linalg.solve(np.linalg.cholesky(P).T, zr.T).T


def test_van_der_pol_nonlinear_alpha_smaller_than_linear_and_lemma1_holds() -> None:
    Q, R = np.eye(2), np.eye(1)
    ti = terminal_ingredients(VDP, Q, R, -10 * np.ones(1), 10 * np.ones(1))
    assert lyapunov_residual(ti, Q, R) < 1e-10
    # With |u| <= 10 the box alone allows a level the linearisation error does not.
    assert ti.alpha < 0.95 * ti.alpha_input
    assert "Lemma 1" in ti.alpha_method
    # Independent truth: a fine polar grid (2000 angles, interior and boundary).
    inside = ellipse_points(ti.P, ti.alpha, 2000, np.linspace(0.05, 1.0, 20))
    # The margin is O(|x|^3); at the boundary it is of order alpha^1.5 ~ 500, so a maximum
    # below 1e-6 is zero up to the bisection tolerance (rel. 1e-6).
    assert lemma1_margin(ti, VDP, inside).max() <= 1e-6
    # Tightness: 1 % above alpha the inequality fails somewhere on the boundary.
    outside = ellipse_points(ti.P, 1.01 * ti.alpha, 4000, np.array([1.0]))
    assert lemma1_margin(ti, VDP, outside).max() > 0


def test_van_der_pol_smaller_kappa_gives_smaller_set() -> None:
    Q, R = np.eye(2), np.eye(1)
    small = terminal_ingredients(VDP, Q, R, kappa=0.1)
    large = terminal_ingredients(VDP, Q, R, kappa=0.6)
    # Less room for the linearisation error -> smaller set (strict, tens of percent).
    assert small.alpha < 0.8 * large.alpha
    assert np.isfinite(small.alpha) and small.alpha > 0


def test_nonlinear_model_with_linear_dynamics_keeps_the_box_level() -> None:
    # A model flagged nonlinear whose f is linear: phi = 0, Lemma 1 must not shrink alpha.
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.Function("lin", [x, u], [ca.vertcat(x[1], -x[0] + u[0])], ["x", "u"], ["xdot"])
    model = NominalModel(name="lin", f=f, state_names=("a", "b"), input_names=("u",))
    ti = terminal_ingredients(model, np.eye(2), np.eye(1), -np.ones(1), np.ones(1))
    # phi is identically zero, so the margin is -kappa x'Px < 0 everywhere: alpha = box level.
    assert ti.alpha == pytest.approx(ti.alpha_input, rel=1e-12)


@pytest.mark.parametrize("n_samples", [5, 50])
def test_van_der_pol_few_samples_are_completed_by_the_ipopt_check(n_samples) -> None:
    """With 5 or 50 samples the bisection alone keeps the box level (73.84), where Lemma 1
    fails by up to 4.9 on the boundary; the IPOPT check must find that and lower alpha to the
    level the dense default (4000 samples) finds."""
    Q, R, box = np.eye(2), np.eye(1), 10 * np.ones(1)
    dense = terminal_ingredients(VDP, Q, R, -box, box)
    few = terminal_ingredients(VDP, Q, R, -box, box, n_samples=n_samples)
    assert few.alpha < 0.9 * few.alpha_input
    # Both end within the bisection tolerance (rel. 1e-6, a few steps of it) of each other.
    assert few.alpha == pytest.approx(dense.alpha, rel=1e-5)
    inside = ellipse_points(few.P, few.alpha, 2000, np.linspace(0.05, 1.0, 20))
    assert lemma1_margin(few, VDP, inside).max() <= 1e-6  # see the dense test above
    outside = ellipse_points(few.P, 1.01 * few.alpha, 4000, np.array([1.0]))
    assert lemma1_margin(few, VDP, outside).max() > 0


def test_ipopt_witness_lies_in_the_set_despite_bound_relaxation() -> None:
    """Maximising over the set, IPOPT ends on the relaxed bound x'Px = alpha (1 + 1e-8); the
    check must still return that maximum (scaled onto the set), not discard it as outside."""
    ti = terminal_ingredients(VDP, np.eye(2), np.eye(1), kappa=0.5)
    check = _Lemma1Check(VDP, np.asarray(ti.K), np.asarray(ti.A_K), np.asarray(ti.P), 0.5)
    level = 1.2 * ti.alpha  # Lemma 1 fails on part of this boundary
    ring = ellipse_points(ti.P, level, 400, np.array([1.0]))
    margins = lemma1_margin(ti, VDP, ring)
    assert margins.max() > 0
    g_max, x_max = check.polish(level, ring[np.argsort(margins)[-3:]], regions=("set",))
    assert x_max @ ti.P @ x_max <= level * (1 + 1e-14)
    # A local maximum: at least the best grid point, and g re-evaluated by numpy agrees.
    assert g_max >= margins.max() - 1e-9
    assert lemma1_margin(ti, VDP, x_max[None, :])[0] == pytest.approx(g_max, rel=1e-9)


def test_ipopt_check_finds_a_violation_inside_the_set() -> None:
    """phi = x w(|x|^2), w(r) = 4 r (1 - r), P = I, kappa = 0.5: g = r (w(r) - 0.5) with
    r = |x|^2 is -0.5 on the boundary r = 1 but positive inside, maximal at
    r* = (8 + sqrt(40)) / 24 (dg/dr = 8 r - 12 r^2 - 0.5 = 0). The boundary search alone
    misses it; the search over the set finds the closed-form maximum."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    r = ca.dot(x, x)
    f = ca.Function("island", [x, u], [ca.vertcat(x[1], u[0]) + x * 4 * r * (1 - r)])
    model = NominalModel(name="island", f=f, state_names=("a", "b"), input_names=("u",))
    K = np.array([[-1.0, -1.0]])
    A_K = np.array([[0.0, 1.0], [-1.0, -1.0]])  # A + B K of the linearisation
    check = _Lemma1Check(model, K, A_K, np.eye(2), 0.5)
    starts = np.array([[0.4, 0.0], [0.0, -0.5]])
    r_star = (8 + np.sqrt(40.0)) / 24
    g_star = r_star * (4 * r_star * (1 - r_star) - 0.5)
    g_set, x_set = check.polish(1.0, starts)
    assert g_set == pytest.approx(g_star, rel=1e-9)
    assert x_set @ x_set == pytest.approx(r_star, rel=1e-6)
    g_boundary, _ = check.polish(1.0, starts, regions=("boundary",))
    assert g_boundary == pytest.approx(-0.5, rel=1e-9)
