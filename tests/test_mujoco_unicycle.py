"""The MuJoCo rover measured as the dynamic unicycle (plant.measurement = "unicycle").

Truths: the nominal dynamic unicycle with the compiled rover's M_eff, J_eff (the rover without
losses or lag is that model up to its soft contacts), the wheel split of the input, and the
continuity of the heading across +-pi.
"""

from __future__ import annotations

import numpy as np
import pytest

from harness.plants.mujoco_rover import Params, build
from rhc.controller import NominalPredictor
from rhc.models import double_integrator_2d, dynamic_unicycle


@pytest.fixture(scope="module")
def plant():
    return build(Params(measurement="unicycle"), dynamic_unicycle())


def test_measurement_is_the_unicycle_state_at_reset(plant) -> None:
    x0 = np.array([-1.0, 0.5, 3.0, 0.2, -0.3])
    plant.reset(x0, np.random.default_rng(0))
    assert plant.nx == 5 and plant.nu == 2
    np.testing.assert_allclose(plant.measure(), x0, atol=2e-3)


def test_open_loop_follows_the_nominal_unicycle(plant) -> None:
    """1 s of a constant wrench from a moving start: the plant ends within 5 mm / 0.01 rad of
    the nominal model with M_eff, J_eff, and its heading goes past pi continuously."""
    c = plant.constants
    model = dynamic_unicycle(mass=c.m_eff, inertia=c.j_eff)
    x0 = np.array([-1.0, 0.5, 3.0, 0.2, 0.0])
    plant.reset(x0, np.random.default_rng(0))
    u = np.array([2.0, 0.1])
    seg = plant.advance(lambda tau: u, 500)
    want = NominalPredictor(model.f, 1.0, 500)(x0, lambda tau: u)
    assert seg.failure is None
    assert seg.x.shape == (501, 5)
    np.testing.assert_allclose(seg.x[-1, :2], want[:2], atol=5e-3)
    assert seg.x[-1, 2] == pytest.approx(want[2], abs=1e-2)
    assert seg.x[-1, 2] > np.pi  # unwrapped, not folded back to -pi
    assert np.max(np.abs(np.diff(seg.x[:, 2]))) < 0.01
    # the applied joint torques are the wheel split r/2 (F +- tau/b) of the held wrench
    r, b = c.wheel_radius, c.half_track
    np.testing.assert_allclose(
        seg.extra["wheel_torque"][-1], [r / 2 * (2.0 + 0.1 / b), r / 2 * (2.0 - 0.1 / b)], rtol=1e-9
    )


def test_wrench_beyond_the_torque_limit_saturates(plant) -> None:
    plant.reset(np.zeros(5), np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([100.0, 0.0]), 10)
    np.testing.assert_allclose(seg.extra["wheel_torque"], 0.6, rtol=1e-12)


def test_refusals() -> None:
    with pytest.raises(ValueError, match="measurement must be one of"):
        Params(measurement="axle")
    with pytest.raises(ValueError, match="drives the dynamic unicycle"):
        build(Params(measurement="unicycle"), double_integrator_2d())
    p = build(Params(measurement="unicycle"), dynamic_unicycle())
    with pytest.raises(ValueError, match=r"finite \[x, y, th, v, w\]"):
        p.reset(np.zeros(4), np.random.default_rng(0))
