"""Flat map of the dynamic unicycle: p'' = u under the inverse input map (SPEC section 1)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rhc.flat import (
    FlatParams,
    casadi_flat_functions,
    flat_input_to_wrench,
    flat_input_to_wrench_scalar,
    flat_to_unicycle,
    unicycle_to_flat,
    wrench_to_flat_input,
)
from rhc.models import double_integrator_2d, dynamic_unicycle

PARAMS = FlatParams(mass=4.8, inertia=0.09, la=0.2)
UNICYCLE = dynamic_unicycle(mass=PARAMS.mass, inertia=PARAMS.inertia, la=PARAMS.la)
DOUBLE_INT = double_integrator_2d()
S0 = np.array([0.3, -0.2, 0.7, 0.5, 1.1])  # moving and turning, so every drift term is active


def u_of_t(t: float) -> np.ndarray:
    """An arbitrary smooth flat input (m/s^2)."""
    return np.array([0.4 * np.sin(1.3 * t) + 0.2, 0.5 * np.cos(0.8 * t) - 0.1 * t])


def correct_wrench(u: np.ndarray, s: np.ndarray) -> np.ndarray:
    return flat_input_to_wrench(u, s, PARAMS)


def wrong_sign_wrench(u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The drift terms with flipped sign: [F/M, La tau/J] = [-La w^2, v w] + R^T u."""
    _, _, _, v, w = s
    drift = np.array([PARAMS.mass * PARAMS.la * w**2, -PARAMS.inertia * v * w / PARAMS.la])
    return correct_wrench(u, s) - 2.0 * drift


def flat_tracking_error(wrench_law, t_end: float = 4.0) -> float:
    """Integrate unicycle + double integrator (9 states) and return max |p(t) - z(t)|.

    The unicycle is driven by ``wrench_law(u(t), s)``, the double integrator by ``u(t)``
    from the flat image of the same initial state.
    """

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        s, z = y[:5], y[5:]
        u = u_of_t(t)
        return np.concatenate([UNICYCLE.rhs(s, wrench_law(u, s)), DOUBLE_INT.rhs(z, u)])

    y0 = np.concatenate([S0, unicycle_to_flat(S0, PARAMS)])
    sol = solve_ivp(
        rhs, (0.0, t_end), y0, method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True
    )
    assert sol.success, sol.message
    t = np.linspace(0.0, t_end, 201)
    y = sol.sol(t).T
    return float(np.max(np.abs(unicycle_to_flat(y[:, :5], PARAMS) - y[:, 5:])))


def test_inverse_input_map_makes_the_offaxis_point_a_double_integrator() -> None:
    # Integrator tolerance rtol 1e-10 over 4 s on O(1) states: 1e-7 leaves ample margin.
    assert flat_tracking_error(correct_wrench) < 1e-7


def test_wrong_sign_formula_is_detected_by_the_same_check() -> None:
    # The flipped-drift law must drift visibly (centimetres) within the same 4 s.
    assert flat_tracking_error(wrong_sign_wrench) > 1e-2


def test_acceleration_of_point_equals_u_pointwise() -> None:
    # p'' by central differences of p'(t) = R(th)[v, La w] along the unicycle flow.
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = rng.normal(size=5)
        u = rng.normal(size=2)
        wrench = flat_input_to_wrench(u, s, PARAMS)
        sdot = UNICYCLE.rhs(s, wrench)
        eps = 1e-6
        dp_plus = unicycle_to_flat(s + eps * sdot, PARAMS)[[1, 3]]
        dp_minus = unicycle_to_flat(s - eps * sdot, PARAMS)[[1, 3]]
        # central difference error O(eps^2) ~ 1e-12 plus rounding 1e-16/1e-6: 1e-8 is safe.
        np.testing.assert_allclose((dp_plus - dp_minus) / (2 * eps), u, atol=1e-8)
        # and the position part of the flat state moves with the velocity part
        dz = unicycle_to_flat(s + eps * sdot, PARAMS) - unicycle_to_flat(s - eps * sdot, PARAMS)
        z = unicycle_to_flat(s, PARAMS)
        np.testing.assert_allclose(dz[[0, 2]] / (2 * eps), z[[1, 3]], atol=1e-8)


def test_state_map_round_trips() -> None:
    rng = np.random.default_rng(0)
    s = rng.normal(size=(50, 5))
    s[:, 2] = rng.uniform(-np.pi, np.pi, size=50)
    z = unicycle_to_flat(s, PARAMS)
    assert z.shape == (50, 4)
    # Exact algebra up to rounding: 1e-12 on O(1) numbers.
    np.testing.assert_allclose(flat_to_unicycle(z, s[:, 2], PARAMS), s, atol=1e-12)
    np.testing.assert_allclose(flat_to_unicycle(z[7], s[7, 2], PARAMS), s[7], atol=1e-12)
    np.testing.assert_allclose(unicycle_to_flat(s[7], PARAMS), z[7], atol=0)


def test_input_map_and_inverse_round_trip() -> None:
    rng = np.random.default_rng(1)
    s = rng.normal(size=(50, 5))
    u = rng.normal(size=(50, 2))
    wrench = flat_input_to_wrench(u, s, PARAMS)
    # Rounding only; F ~ M = 4.8 scales the numbers, 1e-12 absolute is still safe.
    np.testing.assert_allclose(wrench_to_flat_input(wrench, s, PARAMS), u, atol=1e-12)
    np.testing.assert_allclose(
        flat_input_to_wrench(wrench_to_flat_input(wrench, s, PARAMS), s, PARAMS), wrench, atol=1e-12
    )
    np.testing.assert_allclose(flat_input_to_wrench(u[4], s[4], PARAMS), wrench[4], atol=0)


def test_input_map_closed_form_at_rest_heading_zero() -> None:
    # th = 0, v = w = 0: F = M u1, tau = J u2 / La.
    s = np.zeros(5)
    np.testing.assert_allclose(
        flat_input_to_wrench(np.array([1.0, 2.0]), s, PARAMS),
        [PARAMS.mass * 1.0, PARAMS.inertia * 2.0 / PARAMS.la],
        rtol=1e-15,
    )


def test_casadi_functions_match_numpy() -> None:
    fns = casadi_flat_functions(PARAMS)
    rng = np.random.default_rng(2)
    for _ in range(5):
        s = rng.normal(size=5)
        u = rng.normal(size=2)
        z = unicycle_to_flat(s, PARAMS)
        # Same formulas evaluated by two engines: rounding-level agreement.
        np.testing.assert_allclose(fns.state_to_flat(s).full().ravel(), z, atol=1e-13)
        np.testing.assert_allclose(fns.flat_to_state(z, s[2]).full().ravel(), s, atol=1e-13)
        w = flat_input_to_wrench(u, s, PARAMS)
        np.testing.assert_allclose(fns.input_to_wrench(u, s).full().ravel(), w, atol=1e-13)
        np.testing.assert_allclose(fns.wrench_to_input(w, s).full().ravel(), u, atol=1e-13)


def test_params_from_model_and_validation() -> None:
    assert FlatParams.from_model(dynamic_unicycle(mass=2.0, inertia=0.5, la=0.1)) == FlatParams(
        2.0, 0.5, 0.1
    )
    with pytest.raises(ValueError, match="lacks flat-map parameters"):
        FlatParams.from_model(DOUBLE_INT)
    with pytest.raises(ValueError, match=r"FlatParams.la must be a finite number > 0, got -1"):
        FlatParams(la=-1.0)
    with pytest.raises(ValueError, match=r"unicycle state s must have shape \(5,\)"):
        unicycle_to_flat(np.zeros(4), PARAMS)
    with pytest.raises(ValueError, match="batch sizes differ"):
        flat_input_to_wrench(np.zeros((3, 2)), np.zeros((2, 5)), PARAMS)


def test_scalar_input_map_is_bit_identical_to_the_vectorised_map() -> None:
    """The per-physics-step scalar map must give exactly the numpy map's numbers (a plant
    switching between them must not change a single logged value): equality, no tolerance."""
    rng = np.random.default_rng(7)
    n = 5000
    u = rng.normal(scale=[2.0, 2.0], size=(n, 2))
    s = np.column_stack(
        [
            np.zeros((n, 2)),
            np.concatenate([rng.uniform(-4, 4, n // 2), rng.uniform(-300, 300, n - n // 2)]),
            rng.normal(scale=1.5, size=n),
            rng.normal(scale=3.0, size=n),
        ]
    )
    m, j, la = PARAMS.mass, PARAMS.inertia, PARAMS.la
    scalar = np.array(
        [
            flat_input_to_wrench_scalar(float(a), float(b), float(th), float(v), float(w), m, j, la)
            for (a, b), (th, v, w) in zip(u, s[:, 2:], strict=True)
        ]
    )
    single = np.array([flat_input_to_wrench(u[i], s[i], PARAMS) for i in range(200)])
    np.testing.assert_array_equal(scalar[:200], single)  # the (2,) call a plant used to make
    np.testing.assert_array_equal(scalar, flat_input_to_wrench(u, s, PARAMS))
    # and it is the right map: p'' = u through the forward map (round-off only)
    back = wrench_to_flat_input(scalar, s, PARAMS)
    np.testing.assert_allclose(back, u, rtol=0, atol=1e-9)
