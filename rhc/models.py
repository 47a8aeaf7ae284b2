"""Nominal models, written once in CasADi symbolics.

Every model is a :class:`NominalModel` holding a named CasADi function
``f(x, u) -> xdot``. Jacobians (``A = df/dx``, ``B = df/du``) and, elsewhere, the
Hamiltonian derivatives are derived from it by automatic differentiation, never
by hand.

Shapes: ``x`` is ``(nx,)``, ``u`` is ``(nu,)``; times are in seconds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import casadi as ca
import numpy as np


def _check_signature(name: str, f: object) -> None:
    """``f`` must be a CasADi function ``(x (nx, 1), u (nu, 1)) -> (xdot (nx, 1))``."""
    if not isinstance(f, ca.Function):
        raise TypeError(
            f"nominal model {name!r}: f must be a casadi.Function f(x, u) -> xdot, got "
            f"{type(f).__name__} (a plain Python function can drive a plant, not the controller)"
        )
    if f.n_in() != 2 or f.n_out() != 1:
        raise TypeError(
            f"nominal model {name!r}: f must take 2 inputs (x, u) and return 1 output (xdot), "
            f"got {f.n_in()} inputs and {f.n_out()} outputs"
        )
    nx = f.size1_in(0)
    shapes = (f.size_in(0), f.size_in(1), f.size_out(0))
    if shapes[0][1] != 1 or shapes[1][1] != 1 or shapes[2] != (nx, 1):
        raise TypeError(
            f"nominal model {name!r}: f must map x ({nx}, 1) and u (nu, 1) to xdot ({nx}, 1), "
            f"got x {shapes[0]}, u {shapes[1]}, xdot {shapes[2]}"
        )


def _check_names(name: str, field_name: str, names: object, n: int) -> None:
    """``names`` must be ``n`` distinct non-empty strings."""
    if isinstance(names, str) or not isinstance(names, tuple | list):
        raise ValueError(
            f"nominal model {name!r}: {field_name} must be a tuple of {n} strings, got {names!r}"
        )
    if len(names) != n:
        raise ValueError(
            f"nominal model {name!r}: {field_name} has {len(names)} entries {tuple(names)} for "
            f"{n} {'states' if field_name == 'state_names' else 'inputs'}"
        )
    if not all(isinstance(s, str) and s for s in names) or len(set(names)) != n:
        raise ValueError(
            f"nominal model {name!r}: {field_name} must be distinct non-empty strings, "
            f"got {tuple(names)!r}"
        )


def nonlinearity(
    f: ca.Function, state_names: Sequence[str], input_names: Sequence[str]
) -> str | None:
    """Why ``x' = f(x, u)`` is not linear in ``(x, u)``, or None when it is.

    Linear means ``f(x, u) = A x + B u`` with constant ``A``, ``B``: the Jacobian
    ``df/d(x, u)`` does not depend on ``(x, u)`` (checked symbolically by CasADi's automatic
    differentiation: the structural nonzeros of the second derivatives) and ``f(0, 0) = 0``
    (an affine offset is not linear). A structurally nonzero second derivative counts even
    where it vanishes numerically (a piecewise-linear ``f`` built with ``if_else`` is not
    linear).

    Args:
        f: CasADi function ``(x (nx,), u (nu,)) -> xdot (nx,)``.
        state_names, input_names: Names used in the description (``nx`` and ``nu`` of them).

    Returns:
        None, or a description such as ``"f is not linear in (x, u): x2' depends nonlinearly
        on x1, x2"``.
    """
    nx, nu = int(f.size1_in(0)), int(f.size1_in(1))
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    z = ca.vertcat(x, u)
    jac = ca.jacobian(f(x, u), z)  # (nx, nx + nu)
    if ca.depends_on(jac, z):
        # d vec(J) / dz: row i + nx k is d^2 f_i / dz_k dz (vec is column-major)
        second = ca.jacobian(ca.vec(jac), z).sparsity()
        rows, cols = second.get_triplet()
        names = [*state_names, *input_names]
        by_state: dict[int, set[int]] = {}
        for r, c in zip(rows, cols, strict=True):
            by_state.setdefault(r % nx, set()).add(c)
        parts = [
            f"{state_names[i]}' depends nonlinearly on {', '.join(names[c] for c in sorted(cs))}"
            for i, cs in sorted(by_state.items())
        ]
        return "f is not linear in (x, u): " + "; ".join(parts)
    offset = np.asarray(f(np.zeros(nx), np.zeros(nu)), dtype=float).reshape(nx)
    if np.any(offset != 0.0):
        return f"f(0, 0) = {offset.tolist()} is not zero (f is affine, not linear)"
    return None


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
            Verified at construction by :func:`nonlinearity`: a model flagged linear whose
            ``f`` is not raises ValueError. False is always admissible (the general code
            paths are valid for a linear ``f`` too, only slower).

    Raises:
        TypeError: ``f`` is not a ``casadi.Function`` of ``(x, u)`` returning one column.
        ValueError: ``state_names`` / ``input_names`` are not ``nx`` / ``nu`` distinct
            non-empty strings, or ``is_linear=True`` on a nonlinear ``f``.
    """

    name: str
    f: ca.Function
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    params: Mapping[str, float] = field(default_factory=dict)
    is_linear: bool = False
    _jac: ca.Function = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_signature(self.name, self.f)
        _check_names(self.name, "state_names", self.state_names, self.nx)
        _check_names(self.name, "input_names", self.input_names, self.nu)
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "input_names", tuple(self.input_names))
        if self.is_linear:
            defect = nonlinearity(self.f, self.state_names, self.input_names)
            if defect is not None:
                raise ValueError(
                    f"nominal model {self.name!r} is flagged is_linear=True but {defect}; "
                    "build it with is_linear=False"
                )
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


MODELS: dict[str, Callable[..., NominalModel]] = {
    "double_integrator_2d": double_integrator_2d,
    "dynamic_unicycle": dynamic_unicycle,
    "van_der_pol": van_der_pol,
}
"""Registry of model constructors by name (used by scenario files); extend it with
:func:`register_model`."""

BUILTIN_MODELS = frozenset(MODELS)
"""The names defined here (they cannot be replaced)."""


def register_model(
    name: str, factory: Callable[..., NominalModel], *, replace: bool = False
) -> None:
    """Register a model constructor under ``name``.

    Args:
        name: How scenario files name it (``[model] name = "..."``).
        factory: Called with the scenario's ``[model]`` parameters as keyword arguments;
            returns a :class:`NominalModel`.
        replace: Allow replacing an earlier registration (never a built-in model).

    Raises:
        ValueError: a built-in or already registered name, or a non-callable factory.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"model name must be an identifier, got {name!r}")
    if name in BUILTIN_MODELS:
        raise ValueError(f"model name {name!r} is built in; choose another name")
    if not callable(factory):
        raise ValueError(f"model {name!r}: factory must be callable, got {factory!r}")
    if name in MODELS and MODELS[name] is not factory and not replace:
        raise ValueError(f"model {name!r} is already registered; pass replace=True")
    MODELS[name] = factory


def unregister_model(name: str) -> None:
    """Forget a registered model (built-in models stay; no error when absent)."""
    if name not in BUILTIN_MODELS:
        MODELS.pop(name, None)


def make_model(name: str, **params: float) -> NominalModel:
    """Build a registered model by name, e.g. ``make_model("dynamic_unicycle", mass=5.0)``."""
    try:
        ctor = MODELS[name]
    except KeyError:
        raise ValueError(
            f"unknown nominal model {name!r}; known models: {', '.join(sorted(MODELS))}"
        ) from None
    return ctor(**params)
