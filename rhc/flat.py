"""Unicycle <-> off-axis double integrator: the flat state and input maps.

The dynamic unicycle (see :func:`rhc.models.dynamic_unicycle`) has state
``s = [x, y, th, v, w]`` (m, m, rad, m/s, rad/s) and input ``[F, tau]`` (N, N m):
``x' = v cos th, y' = v sin th, th' = w, M v' = F, J w' = tau``.

The point ``p = (x + La cos th, y + La sin th)`` a distance ``La`` (m) ahead of the
axle is a flat output. With ``R(th)`` the rotation by ``th``::

    p'  = R(th) [v, La w]
    p'' = R(th) [F/M - La w^2, La tau/J + v w]

so choosing ``[F/M, La tau/J] = [La w^2, -v w] + R(th)^T u`` gives ``p'' = u`` and the
rover is the 2D double integrator in ``z = [p_x, p_x', p_y, p_y']`` (m, m/s, m, m/s).
The heading ``th`` (and with it ``w``) is internal dynamics: the inverse state map
needs ``th``.

Every map accepts one state ``(n,)`` or a batch ``(K, n)`` and returns the matching
shape. :func:`casadi_flat_functions` gives the same maps as named CasADi functions.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from types import ModuleType
from typing import NamedTuple, TypeAlias

import casadi as ca
import numpy as np

from rhc.models import NominalModel


@dataclass(frozen=True)
class FlatParams:
    """Physical parameters of the flat map.

    Attributes:
        mass: ``M``, rover mass in kg.
        inertia: ``J``, yaw inertia about the axle midpoint in kg m^2.
        la: ``La``, distance of the tracked point ahead of the axle in m.
    """

    mass: float = 4.8
    inertia: float = 0.09
    la: float = 0.2

    def __post_init__(self) -> None:
        for name in ("mass", "inertia", "la"):
            value = getattr(self, name)
            if not (
                isinstance(value, numbers.Real) and math.isfinite(float(value)) and float(value) > 0
            ):
                raise ValueError(f"FlatParams.{name} must be a finite number > 0, got {value!r}")

    @classmethod
    def from_model(cls, model: NominalModel) -> FlatParams:
        """Read ``M``, ``J``, ``La`` from a :func:`~rhc.models.dynamic_unicycle` model."""
        missing = [k for k in ("M", "J", "La") if k not in model.params]
        if missing:
            raise ValueError(
                f"model {model.name!r} lacks flat-map parameters {missing}; expected a "
                "dynamic_unicycle model with params M, J, La"
            )
        return cls(
            mass=float(model.params["M"]),
            inertia=float(model.params["J"]),
            la=float(model.params["La"]),
        )


def _as_batch(a: np.ndarray, n: int, name: str) -> tuple[np.ndarray, bool]:
    """Return ``a`` as ``(K, n)`` and whether the input was a single vector."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1 and arr.shape[0] == n:
        return arr[None, :], True
    if arr.ndim == 2 and arr.shape[1] == n:
        return arr, False
    raise ValueError(f"{name} must have shape ({n},) or (K, {n}), got {arr.shape}")


def _out(a: np.ndarray, single: bool) -> np.ndarray:
    return a[0] if single else a


# The formulas, written once for numpy arrays and CasADi symbols alike (``xp`` is the
# module providing cos and sin). Each takes scalar-like columns (numpy ``(K,)`` arrays or
# CasADi ``SX`` scalars) and physical parameters (floats) and returns a tuple of columns.

_Col: TypeAlias = np.ndarray | ca.SX
"""One column of a batch: a numpy ``(K,)`` array or a CasADi ``SX`` scalar."""


def _state_to_flat(
    xp: ModuleType, x: _Col, y: _Col, th: _Col, v: _Col, w: _Col, la: float
) -> tuple[_Col, _Col, _Col, _Col]:
    c, s = xp.cos(th), xp.sin(th)
    return (x + la * c, c * v - s * la * w, y + la * s, s * v + c * la * w)


def _flat_to_state(
    xp: ModuleType, px: _Col, dpx: _Col, py: _Col, dpy: _Col, th: _Col, la: float
) -> tuple[_Col, _Col, _Col, _Col, _Col]:
    c, s = xp.cos(th), xp.sin(th)
    # [v, La w] = R(th)^T p'
    v = c * dpx + s * dpy
    w = (-s * dpx + c * dpy) / la
    return (px - la * c, py - la * s, th, v, w)


def _input_to_wrench(
    xp: ModuleType, u1: _Col, u2: _Col, th: _Col, v: _Col, w: _Col, m: float, j: float, la: float
) -> tuple[_Col, _Col]:
    c, s = xp.cos(th), xp.sin(th)
    # [F/M, La tau/J] = [La w^2, -v w] + R(th)^T u
    a_long = la * w**2 + c * u1 + s * u2
    a_lat = -v * w - s * u1 + c * u2
    return (m * a_long, j * a_lat / la)


def _wrench_to_input(
    xp: ModuleType,
    force: _Col,
    torque: _Col,
    th: _Col,
    v: _Col,
    w: _Col,
    m: float,
    j: float,
    la: float,
) -> tuple[_Col, _Col]:
    c, s = xp.cos(th), xp.sin(th)
    # p'' = R(th) [F/M - La w^2, La tau/J + v w]
    b1 = force / m - la * w**2
    b2 = la * torque / j + v * w
    return (c * b1 - s * b2, s * b1 + c * b2)


def unicycle_to_flat(s: np.ndarray, params: FlatParams) -> np.ndarray:
    """Unicycle state ``[x, y, th, v, w]`` ``(5,)`` or ``(K, 5)`` -> ``[p_x, p_x', p_y, p_y']``.

    Returns ``(4,)`` or ``(K, 4)`` in m and m/s.
    """
    sb, single = _as_batch(s, 5, "unicycle state s")
    x, y, th, v, w = sb.T
    z = _state_to_flat(np, x, y, th, v, w, params.la)
    return _out(np.column_stack(z), single)


def flat_to_unicycle(z: np.ndarray, th: np.ndarray | float, params: FlatParams) -> np.ndarray:
    """Double-integrator state ``[p_x, p_x', p_y, p_y']`` and heading ``th`` -> unicycle state.

    Args:
        z: Flat state ``(4,)`` or ``(K, 4)`` (m, m/s).
        th: Heading in rad, a scalar or ``(K,)`` (the internal state the flat
            coordinates do not contain).
        params: Flat-map parameters (only ``la`` is used).

    Returns:
        ``[x, y, th, v, w]`` ``(5,)`` or ``(K, 5)``.
    """
    zb, single = _as_batch(z, 4, "flat state z")
    thb = np.broadcast_to(np.asarray(th, dtype=float).reshape(-1), (zb.shape[0],))
    px, dpx, py, dpy = zb.T
    s = _flat_to_state(np, px, dpx, py, dpy, thb, params.la)
    return _out(np.column_stack(s), single)


def flat_input_to_wrench(u: np.ndarray, s: np.ndarray, params: FlatParams) -> np.ndarray:
    """Double-integrator input ``u = p''`` (m/s^2) -> unicycle input ``[F, tau]`` (N, N m).

    Args:
        u: ``(2,)`` or ``(K, 2)``.
        s: Unicycle state ``[x, y, th, v, w]`` ``(5,)`` or ``(K, 5)``; only
            ``th, v, w`` are used.
        params: ``M``, ``J``, ``La``.

    Returns:
        ``(2,)`` or ``(K, 2)``.
    """
    ub, single_u = _as_batch(u, 2, "flat input u")
    sb, single_s = _as_batch(s, 5, "unicycle state s")
    if ub.shape[0] != sb.shape[0]:
        raise ValueError(f"u and s batch sizes differ: {ub.shape[0]} vs {sb.shape[0]}")
    u1, u2 = ub.T
    th, v, w = sb[:, 2:5].T
    out = _input_to_wrench(np, u1, u2, th, v, w, params.mass, params.inertia, params.la)
    return _out(np.column_stack(out), single_u and single_s)


def flat_input_to_wrench_scalar(
    u1: float, u2: float, th: float, v: float, w: float, mass: float, inertia: float, la: float
) -> tuple[float, float]:
    """:func:`flat_input_to_wrench` for one state on Python floats (a plant's physics step).

    The same arithmetic in the same order as the vectorised map, so the result is
    bit-identical to it; about 20 times cheaper than the numpy call on ``(2,)`` arrays.

    Args:
        u1, u2: ``u = p''`` in m/s^2.
        th, v, w: Heading (rad), forward speed (m/s), yaw rate (rad/s).
        mass, inertia, la: ``M`` (kg), ``J`` (kg m^2), ``La`` (m), e.g. from :class:`FlatParams`.

    Returns:
        ``(F, tau)`` in N and N m.
    """
    c, s = math.cos(th), math.sin(th)
    a_long = la * (w * w) + c * u1 + s * u2
    a_lat = -v * w - s * u1 + c * u2
    return mass * a_long, inertia * a_lat / la


def wrench_to_flat_input(wrench: np.ndarray, s: np.ndarray, params: FlatParams) -> np.ndarray:
    """Unicycle input ``[F, tau]`` (N, N m) -> the acceleration ``p''`` (m/s^2) it produces.

    The inverse of :func:`flat_input_to_wrench`; used to measure the model mismatch
    ``g = p''_measured - u`` of a real plant from its applied wrench.

    Args:
        wrench: ``(2,)`` or ``(K, 2)``.
        s: Unicycle state ``(5,)`` or ``(K, 5)``; only ``th, v, w`` are used.
        params: ``M``, ``J``, ``La``.

    Returns:
        ``(2,)`` or ``(K, 2)``.
    """
    fb, single_f = _as_batch(wrench, 2, "wrench [F, tau]")
    sb, single_s = _as_batch(s, 5, "unicycle state s")
    if fb.shape[0] != sb.shape[0]:
        raise ValueError(f"wrench and s batch sizes differ: {fb.shape[0]} vs {sb.shape[0]}")
    force, torque = fb.T
    th, v, w = sb[:, 2:5].T
    out = _wrench_to_input(np, force, torque, th, v, w, params.mass, params.inertia, params.la)
    return _out(np.column_stack(out), single_f and single_s)


class FlatFunctions(NamedTuple):
    """The flat maps as CasADi functions (inputs and outputs named).

    Attributes:
        state_to_flat: ``(s[5]) -> (z[4])``.
        flat_to_state: ``(z[4], th) -> (s[5])``.
        input_to_wrench: ``(u[2], s[5]) -> (wrench[2])``.
        wrench_to_input: ``(wrench[2], s[5]) -> (u[2])``.
    """

    state_to_flat: ca.Function
    flat_to_state: ca.Function
    input_to_wrench: ca.Function
    wrench_to_input: ca.Function


def casadi_flat_functions(params: FlatParams) -> FlatFunctions:
    """Build the four maps as CasADi ``SX`` functions for symbolic use (e.g. inside an OCP)."""
    s = ca.SX.sym("s", 5)
    z = ca.SX.sym("z", 4)
    th = ca.SX.sym("th")
    u = ca.SX.sym("u", 2)
    wr = ca.SX.sym("wrench", 2)
    m, j, la = params.mass, params.inertia, params.la
    return FlatFunctions(
        state_to_flat=ca.Function(
            "state_to_flat",
            [s],
            [ca.vertcat(*_state_to_flat(ca, s[0], s[1], s[2], s[3], s[4], la))],
            ["s"],
            ["z"],
        ),
        flat_to_state=ca.Function(
            "flat_to_state",
            [z, th],
            [ca.vertcat(*_flat_to_state(ca, z[0], z[1], z[2], z[3], th, la))],
            ["z", "th"],
            ["s"],
        ),
        input_to_wrench=ca.Function(
            "input_to_wrench",
            [u, s],
            [ca.vertcat(*_input_to_wrench(ca, u[0], u[1], s[2], s[3], s[4], m, j, la))],
            ["u", "s"],
            ["wrench"],
        ),
        wrench_to_input=ca.Function(
            "wrench_to_input",
            [wr, s],
            [ca.vertcat(*_wrench_to_input(ca, wr[0], wr[1], s[2], s[3], s[4], m, j, la))],
            ["wrench", "s"],
            ["u"],
        ),
    )
