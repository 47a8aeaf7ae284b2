"""A cart-pole as a testbed plugin: the controller's CasADi model and a numpy "true" plant.

Load it with ``--plugin examples/cartpole_plugin.py`` (any ``rhc-harness`` command that reads a
scenario) or import it from Python; importing it registers

* the nominal model ``cartpole`` (:func:`cartpole`): a frictionless cart of mass ``M`` with a
  point-mass pole of mass ``m`` at length ``l``, the angle measured from upright;
* the plant ``cartpole_true`` (:data:`TRUE_PLANT`): the same mechanics plus cart rolling
  friction and pole-joint damping the controller does not know (:func:`true_rhs`).

State ``x = [p, th, v, w]``: cart position (m), pole angle from upright (rad, positive tips the
pole toward +p), cart velocity (m/s), pole angular velocity (rad/s). Input ``u = [F]``, the
horizontal force on the cart (N). The upright equilibrium ``x = 0, u = 0`` is the target.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from harness.plugins import OdePlantFactory, register_plant
from rhc.models import NominalModel, register_model

GRAVITY = 9.81
"""m/s^2."""

CART_FRICTION = 0.3
"""Viscous cart friction of the true plant, N s/m (the nominal model has none)."""

POLE_DAMPING = 0.002
"""Viscous pole-joint damping of the true plant, N m s/rad (the nominal model has none)."""

NOMINAL = {"cart_mass": 1.0, "pole_mass": 0.1, "pole_length": 0.5}
"""The nominal parameters (kg, kg, m); the true plant uses the same masses and length."""


def _accelerations(lib, x, force, cart_mass, pole_mass, pole_length, cart_force, pole_torque):
    """Cart and pole accelerations ``(v', w')`` with ``lib`` = casadi or numpy.

    ``cart_force`` (N) and ``pole_torque`` (N m) are extra generalised forces (friction).
    """
    th, w = x[1], x[3]
    s, c = lib.sin(th), lib.cos(th)
    m, big_m, ell = pole_mass, cart_mass, pole_length
    f = force + cart_force
    tau = pole_torque / ell  # the torque as a force at the pole's mass
    den = big_m + m * s * s
    v_dot = (f + m * s * (ell * w * w - GRAVITY * c) - tau * c) / den
    w_dot = (
        -f * c - m * ell * w * w * s * c + (big_m + m) * GRAVITY * s + (big_m + m) * tau / m
    ) / (ell * den)
    return v_dot, w_dot


def cartpole(
    cart_mass: float = NOMINAL["cart_mass"],
    pole_mass: float = NOMINAL["pole_mass"],
    pole_length: float = NOMINAL["pole_length"],
) -> NominalModel:
    """The controller's model, in CasADi (so it can be differentiated).

    Args:
        cart_mass: ``M`` in kg (> 0).
        pole_mass: ``m`` in kg (> 0).
        pole_length: ``l`` in m (> 0), pivot to the pole's point mass.
    """
    if min(cart_mass, pole_mass, pole_length) <= 0:
        raise ValueError(
            f"cartpole needs cart_mass, pole_mass, pole_length > 0; got "
            f"{cart_mass}, {pole_mass}, {pole_length}"
        )
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    v_dot, w_dot = _accelerations(ca, x, u[0], cart_mass, pole_mass, pole_length, 0.0, 0.0)
    f = ca.Function(
        "cartpole", [x, u], [ca.vertcat(x[2], x[3], v_dot, w_dot)], ["x", "u"], ["xdot"]
    )
    return NominalModel(
        name="cartpole",
        f=f,
        state_names=("p", "th", "v", "w"),
        input_names=("F",),
        params={"M": cart_mass, "m": pole_mass, "l": pole_length},
    )


def true_rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The true system in numpy: the nominal mechanics plus cart friction and pole damping."""
    v_dot, w_dot = _accelerations(
        np,
        x,
        float(u[0]),
        NOMINAL["cart_mass"],
        NOMINAL["pole_mass"],
        NOMINAL["pole_length"],
        -CART_FRICTION * x[2],
        -POLE_DAMPING * x[3],
    )
    return np.array([x[2], x[3], v_dot, w_dot])


def linearization(
    cart_mass: float = NOMINAL["cart_mass"],
    pole_mass: float = NOMINAL["pole_mass"],
    pole_length: float = NOMINAL["pole_length"],
) -> tuple[np.ndarray, np.ndarray]:
    """``A`` (4, 4) and ``B`` (4, 1) of the nominal model at the upright equilibrium, by hand."""
    big_m, m, ell = cart_mass, pole_mass, pole_length
    a = np.array(
        [
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, -m * GRAVITY / big_m, 0.0, 0.0],
            [0.0, (big_m + m) * GRAVITY / (ell * big_m), 0.0, 0.0],
        ]
    )
    b = np.array([[0.0], [0.0], [1.0 / big_m], [-1.0 / (ell * big_m)]])
    return a, b


TRUE_PLANT = OdePlantFactory(true_rhs)
"""The plant plugin: the ODE plant's integrators on :func:`true_rhs`."""

register_model("cartpole", cartpole, replace=True)
register_plant("cartpole_true", TRUE_PLANT, replace=True)
