"""Disturbance library: seeding, distribution, closed-form values, bounds, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness import plugins
from harness.plants.base import Disturbance
from harness.plants.disturbances import (
    DISTURBANCES,
    CallableParams,
    DisturbanceSum,
    UniformRandomParams,
    make_disturbance,
)

X0 = np.zeros(4)
U0 = np.zeros(2)


def user_g(t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A user disturbance importable as ``tests.test_disturbances:user_g``."""
    return np.array([0.0, math.cos(t), 0.0, -x[0]])


def user_g_bad_shape(t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.zeros(3)


@pytest.fixture(autouse=True)
def _allow_this_module(monkeypatch: pytest.MonkeyPatch) -> None:
    """This module's functions are allowed as targets (as ``--plugin`` would), for each test."""
    monkeypatch.setattr(plugins, "_ALLOWED", {"tests.test_disturbances"})


def test_every_kind_builds_with_defaults_and_satisfies_protocol() -> None:
    for kind, (params_cls, _cls) in DISTURBANCES.items():
        if kind == "callable":
            d = make_disturbance(kind, {"target": "tests.test_disturbances:user_g"})
        else:
            d = make_disturbance(kind)
            assert isinstance(d.params, params_cls)
        assert isinstance(d, Disturbance)
        d.reset(np.random.default_rng(0))
        assert d(0.3, X0, U0).shape == (4,)


def test_uniform_random_same_seed_same_realisation_any_query_order() -> None:
    times = np.linspace(0.0, 7.0, 301)
    a = make_disturbance("uniform_random")
    b = make_disturbance("uniform_random")
    a.reset(np.random.default_rng(42))
    b.reset(np.random.default_rng(42))
    forward = np.array([a(t, X0, U0) for t in times])
    backward = np.array([b(t, X0, U0) for t in times[::-1]])[::-1]
    assert np.array_equal(forward, backward)
    c = make_disturbance("uniform_random")
    c.reset(np.random.default_rng(43))
    assert not np.array_equal(forward, np.array([c(t, X0, U0) for t in times]))


def test_uniform_random_is_piecewise_constant_on_the_resample_grid() -> None:
    d = make_disturbance("uniform_random", {"period": 0.25})
    d.reset(np.random.default_rng(1))
    for k in range(8):
        inside = [d(k * 0.25 + s, X0, U0) for s in (0.0, 0.1, 0.2, 0.2499)]
        assert all(np.array_equal(inside[0], v) for v in inside)
        assert not np.array_equal(inside[0], d((k + 1) * 0.25, X0, U0))
    assert d.breakpoints(0.2, 0.8) == (0.25, 0.5, 0.75)
    assert d.breakpoints(0.25, 0.5) == ()  # ends are not strictly inside


def test_uniform_random_moments_and_support() -> None:
    d = make_disturbance("uniform_random", {"amp": 1.5, "components": (1, 3), "period": 1.0})
    d.reset(np.random.default_rng(7))
    n = 20000
    vals = np.array([d(k + 0.5, X0, U0) for k in range(n)])
    assert np.all(vals[:, [0, 2]] == 0.0)  # unselected components untouched
    sel = vals[:, [1, 3]]
    assert np.all(np.abs(sel) <= 1.5)
    # U[-a, a]: mean 0, variance a^2/3 = 0.75. Standard errors: sqrt(0.75/n) = 0.0061 for the
    # mean, and the sample variance's std ~ a^2 sqrt(4/45/n) = 0.0047; 5 sigma each.
    assert np.all(np.abs(sel.mean(axis=0)) < 5 * math.sqrt(0.75 / n))
    assert np.all(np.abs(sel.var(axis=0) - 0.75) < 5 * 1.5**2 * math.sqrt(4 / 45 / n))
    # independent components: sample correlation within 5 / sqrt(n)
    assert abs(np.corrcoef(sel.T)[0, 1]) < 5 / math.sqrt(n)


def test_uniform_random_bound_is_the_thesis_b() -> None:
    d = make_disturbance("uniform_random")  # a_i in [-1, 1] on four components
    assert d.bound == pytest.approx(2.0, rel=1e-15)  # thesis 3.4: b = 2


def test_sinusoid_state_matches_formula_and_thesis_bound() -> None:
    d = make_disturbance("sinusoid_state")
    d.reset(np.random.default_rng(0))
    x = np.array([0.7, -1.0, 2.0, 3.0])
    t = 1.3
    expected = np.array([0.0, 0.5 * math.sin(t * 0.7), 0.0, 0.5 * math.sin(t * 2.0)])
    assert np.allclose(d(t, x, U0), expected, rtol=0, atol=1e-15)
    # thesis 4.5: (b h)^2 = 0.125 at h = 0.5 s
    assert (d.bound * 0.5) ** 2 == pytest.approx(0.125, rel=1e-12)
    two_on_one = make_disturbance("sinusoid_state", {"pairs": ((1, 0), (1, 2)), "amp": 1.0})
    assert two_on_one.bound == pytest.approx(2.0, rel=1e-15)  # both pairs act on x2


def test_constant_step_impulse_values_and_bounds() -> None:
    c = make_disturbance("constant", {"value": (3.0, 0.0, -4.0, 0.0)})
    assert np.array_equal(c(9.0, X0, U0), [3.0, 0.0, -4.0, 0.0])
    assert c.bound == pytest.approx(5.0, rel=1e-15)

    s = make_disturbance("step", {"value": (0.0, 2.0, 0.0, 0.0), "t0": 1.5})
    assert np.array_equal(s(1.4999, X0, U0), np.zeros(4))
    assert np.array_equal(s(1.5, X0, U0), [0.0, 2.0, 0.0, 0.0])  # right-continuous
    assert s.breakpoints(1.0, 2.0) == (1.5,)
    assert s.breakpoints(1.5, 2.0) == ()

    imp = make_disturbance("impulse", {"area": (0.0, 0.3, 0.0, 0.0), "t0": 2.0, "width": 0.1})
    # integral over time of a rectangle = area: midpoint rule on a grid aligned with the pulse
    ts = np.arange(1.0, 3.0, 1e-3) + 0.5e-3
    integral = sum(imp(t, X0, U0) for t in ts) * 1e-3
    assert integral == pytest.approx([0.0, 0.3, 0.0, 0.0], abs=1e-12)
    assert imp.bound == pytest.approx(3.0, rel=1e-12)
    assert imp.breakpoints(1.0, 3.0) == (2.0, 2.1)


def test_callable_imports_and_checks_shape() -> None:
    d = make_disturbance("callable", CallableParams(target="tests.test_disturbances:user_g"))
    x = np.array([2.0, 0.0, 0.0, 0.0])
    assert np.allclose(d(0.5, x, U0), [0.0, math.cos(0.5), 0.0, -2.0], atol=1e-15)
    assert d.bound is None
    bad = make_disturbance("callable", {"target": "tests.test_disturbances:user_g_bad_shape"})
    with pytest.raises(ValueError, match=r"returned shape \(3,\) at t = 0 s, expected \(4,\)"):
        bad(0.0, X0, U0)


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("no_such_package_xyz.mod:f", "module 'no_such_package_xyz.mod', which is not allowed"),
        ("tests.test_disturbances:missing_fn", "has no attribute 'missing_fn'"),
        ("tests.test_disturbances", "must be 'package.module:function'"),
    ],
)
def test_callable_import_errors_are_clear(target: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_disturbance("callable", {"target": target})


def test_sum_adds_values_bounds_and_breakpoints() -> None:
    a = make_disturbance("constant", {"value": (1.0, 0.0, 0.0, 0.0)})
    b = make_disturbance("step", {"value": (0.0, 0.0, 0.0, 2.0), "t0": 0.4})
    u = make_disturbance("uniform_random", {"period": 0.3})
    total = DisturbanceSum([a, b, u])
    total.reset(np.random.default_rng(5))
    u_alone = make_disturbance("uniform_random", {"period": 0.3})
    u_alone.reset(np.random.default_rng(5))  # constant and step draw nothing first
    expected = np.array([1.0, 0.0, 0.0, 2.0]) + u_alone(0.5, X0, U0)
    assert np.array_equal(total(0.5, X0, U0), expected)
    assert total.bound == pytest.approx(1.0 + 2.0 + 2.0, rel=1e-15)
    assert total.breakpoints(0.0, 1.0) == pytest.approx((0.3, 0.4, 0.6, 0.9), abs=1e-15)
    user = make_disturbance("callable", {"target": "tests.test_disturbances:user_g"})
    assert DisturbanceSum([a, user]).bound is None


def test_registry_errors_name_the_bad_value() -> None:
    with pytest.raises(ValueError, match="unknown disturbance kind 'gaussian'; known kinds"):
        make_disturbance("gaussian")
    with pytest.raises(ValueError, match="has no field.*ampl"):
        make_disturbance("uniform_random", {"ampl": 1.0})
    with pytest.raises(TypeError, match="needs UniformRandomParams or a mapping"):
        make_disturbance("uniform_random", 1.0)
    with pytest.raises(ValueError, match="period must be > 0 s, got 0.0"):
        UniformRandomParams(period=0.0)
    with pytest.raises(ValueError, match="amp must be a finite number >= 0, got -1"):
        make_disturbance("sinusoid_state", {"amp": -1.0})


def test_check_dimension_rejects_mismatched_state() -> None:
    with pytest.raises(ValueError, match="refers to state index 2, but the state has nx = 2"):
        make_disturbance("uniform_random").check_dimension(2)
    with pytest.raises(ValueError, match="value has 4 entries, the state has nx = 5"):
        make_disturbance("constant").check_dimension(5)
    make_disturbance("uniform_random", {"components": (1,)}).check_dimension(2)


def test_uniform_random_before_reset_is_an_error() -> None:
    with pytest.raises(RuntimeError, match="before reset"):
        make_disturbance("uniform_random")(0.0, X0, U0)
