"""Time-parametrised references for the dynamic unicycle (:class:`rhc.ocp.Reference`).

:func:`lemniscate`: the lemniscate of Gerono ``p(t) = c + a (sin s, sin s cos s)``,
``s = 2 pi t / period``, with the full unicycle state and input along it: ``v_r = |p'|``,
the heading ``th_r`` of ``p'`` as one continuous function, ``w_r = th_r'``, ``F_r = M v_r'``,
``tau_r = J w_r'`` -- the wrench the nominal model needs to ride the path exactly. All in
closed form; the derivatives are CasADi's automatic differentiation of the expressions.

Heading: ``p' = a om (cos s, cos 2s)`` turns between ``-5 pi/4`` and ``pi/4`` (a figure eight
turns by zero in total), inside ``(-3 pi/2, pi/2)``, so
``th_r = atan2(cos s, -cos 2s) - pi/2`` (the direction of ``p'`` turned by ``+pi/2``, whose
``atan2`` branch cut lies outside that range) is continuous and periodic.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from rhc.ocp import Reference


def lemniscate(
    half_width: float,
    period: float,
    mass: float,
    inertia: float,
    center: tuple[float, float] = (0.0, 0.0),
) -> Reference:
    """The Gerono lemniscate reference (see the module docstring).

    Args:
        half_width: ``a`` in m (the figure spans ``2a`` by ``a``).
        period: Time in s of one loop of the figure eight.
        mass, inertia: ``M`` (kg) and ``J`` (kg m^2) of the nominal model, for ``F_r``, ``tau_r``.
        center: ``c`` in m.

    Raises:
        ValueError: a non-positive or non-finite size, period, mass or inertia.
    """
    for name, value in (
        ("half_width", half_width),
        ("period", period),
        ("mass", mass),
        ("inertia", inertia),
    ):
        if isinstance(value, bool) or not (
            isinstance(value, int | float) and np.isfinite(value) and value > 0
        ):
            raise ValueError(f"lemniscate: {name} must be a finite number > 0, got {value!r}")
    t = ca.SX.sym("t")
    s = 2 * np.pi / period * t
    px = center[0] + half_width * ca.sin(s)
    py = center[1] + half_width * ca.sin(s) * ca.cos(s)
    v = ca.norm_2(ca.vertcat(ca.jacobian(px, t), ca.jacobian(py, t)))
    th = ca.atan2(ca.cos(s), -ca.cos(2 * s)) - np.pi / 2
    w = ca.jacobian(th, t)
    force = mass * ca.jacobian(v, t)
    torque = inertia * ca.jacobian(w, t)
    fn = ca.Function(
        "lemniscate",
        [t],
        [ca.vertcat(px, py, th, v, w), ca.vertcat(force, torque)],
        ["t"],
        ["x_r", "u_r"],
    )
    return Reference(fn=fn, name=f"lemniscate a = {half_width} m, period {period} s")
