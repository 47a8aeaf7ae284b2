"""Nominal models, written once in CasADi symbolics.

Every model is a :class:`NominalModel` holding a named CasADi function
``f(x, u) -> xdot``. Jacobians (``A = df/dx``, ``B = df/du``) and, elsewhere, the
Hamiltonian derivatives are derived from it by automatic differentiation, never
by hand.

Shapes: ``x`` is ``(nx,)``, ``u`` is ``(nu,)``; times are in seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class NominalModel:
    """A continuous-time model ``x' = f(x, u)`` the controller designs on.

    Attributes:
        name: Registry name, e.g. ``"double_integrator_2d"``.
        f: CasADi function with inputs ``("x", "u")`` and output ``("xdot",)``.
        state_names: One name per state, in order (length ``nx``).
        input_names: One name per input, in order (length ``nu``).
        params: Physical parameters the model was built with (SI units).
        is_linear: True when ``f`` is linear in ``(x, u)`` (then ``A``, ``B`` are constant).
    """

    name: str
    f: ca.Function
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    params: Mapping[str, float] = field(default_factory=dict)
    is_linear: bool = False
    _jac: ca.Function = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        xdot = self.f(x, u)
        jac = ca.Function(
            f"{self.name}_jac",
            [x, u],
            [ca.jacobian(xdot, x), ca.jacobian(xdot, u)],
            ["x", "u"],
            ["A", "B"],
        )
        object.__setattr__(self, "_jac", jac)
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.f.size1_in(0))

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return int(self.f.size1_in(1))

    def rhs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Evaluate ``f(x, u)``; returns ``(nx,)``."""
        return np.asarray(self.f(x, u), dtype=float).reshape(self.nx)

    def linearize(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians ``A = df/dx`` ``(nx, nx)`` and ``B = df/du`` ``(nx, nu)`` at ``(x, u)``."""
        a, b = self._jac(x, u)
        return np.asarray(a, dtype=float), np.asarray(b, dtype=float)

    def linearize_origin(self) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians at the equilibrium ``x = 0, u = 0``."""
        return self.linearize(np.zeros(self.nx), np.zeros(self.nu))


def double_integrator_2d() -> NominalModel:
    """Planar point mass: ``x = [p_x, v_x, p_y, v_y]`` (m, m/s), ``u = [a_x, a_y]`` (m/s^2).

    ``x1' = x2, x2' = u1, x3' = x4, x4' = u2``.
    """
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    xdot = ca.vertcat(x[1], u[0], x[3], u[1])
    f = ca.Function("double_integrator_2d", [x, u], [xdot], ["x", "u"], ["xdot"])
    return NominalModel(
        name="double_integrator_2d",
        f=f,
        state_names=("x1", "x2", "x3", "x4"),
        input_names=("u1", "u2"),
        is_linear=True,
    )


def dynamic_unicycle(mass: float = 4.8, inertia: float = 0.09, la: float = 0.2) -> NominalModel:
    """Unicycle with force/torque inputs.

    State ``[x, y, th, v, w]`` (m, m, rad, m/s, rad/s), input ``[F, tau]`` (N, N m):
    ``x' = v cos th, y' = v sin th, th' = w, M v' = F, J w' = tau``.

    Args:
        mass: ``M`` in kg.
        inertia: ``J``, yaw inertia in kg m^2.
        la: ``La``, distance of the off-axis point ahead of the axle in m (used by the flat map).
    """
    if mass <= 0 or inertia <= 0 or la <= 0:
        raise ValueError(
            f"dynamic_unicycle needs mass, inertia, la > 0; got M={mass}, J={inertia}, La={la}"
        )
    s = ca.SX.sym("s", 5)
    u = ca.SX.sym("u", 2)
    th, v, w = s[2], s[3], s[4]
    sdot = ca.vertcat(v * ca.cos(th), v * ca.sin(th), w, u[0] / mass, u[1] / inertia)
    f = ca.Function("dynamic_unicycle", [s, u], [sdot], ["x", "u"], ["xdot"])
    return NominalModel(
        name="dynamic_unicycle",
        f=f,
        state_names=("x", "y", "th", "v", "w"),
        input_names=("F", "tau"),
        params={"M": mass, "J": inertia, "La": la},
    )


def van_der_pol() -> NominalModel:
    """Controlled Van der Pol oscillator: ``x1' = x2, x2' = -x1 + (1 - x1^2) x2 + u``."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    xdot = ca.vertcat(x[1], -x[0] + (1 - x[0] ** 2) * x[1] + u[0])
    f = ca.Function("van_der_pol", [x, u], [xdot], ["x", "u"], ["xdot"])
    return NominalModel(name="van_der_pol", f=f, state_names=("x1", "x2"), input_names=("u",))


MODELS = {
    "double_integrator_2d": double_integrator_2d,
    "dynamic_unicycle": dynamic_unicycle,
    "van_der_pol": van_der_pol,
}
"""Registry of model constructors by name (used by scenario files)."""


def make_model(name: str, **params: float) -> NominalModel:
    """Build a registered model by name, e.g. ``make_model("dynamic_unicycle", mass=5.0)``."""
    try:
        ctor = MODELS[name]
    except KeyError:
        raise ValueError(
            f"unknown nominal model {name!r}; known models: {', '.join(sorted(MODELS))}"
        ) from None
    return ctor(**params)
