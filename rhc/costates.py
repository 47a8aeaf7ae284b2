"""Costates along a given trajectory by backward integration of the adjoint equation.

Convention (the one :class:`~rhc.plan.Plan` uses): ``H = x'Qx + u'Ru + lam'f(x, u)`` with
no factor 1/2, so along an optimum ``lam = dJ*/dx`` and

    lam' = -H_x = -(2 Q x + f_x(x, u)' lam),     lam(T) = 2 P x(T) + psi_x(x(T))' nu,

where ``psi(x(T)) = 0`` is the optional terminal equality with multiplier ``nu`` (the cost is
augmented by ``nu' psi``). ``f_x`` comes from the model's automatic-differentiation Jacobian.
With a tracking reference (``OCP.reference``) ``x`` is ``x - x_r(t0 + t)`` in both cost terms.

Solvers whose method yields no costates (B-spline parametrisation, the LQ oracle checks)
and the neighbouring-extremal correction use this function.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from rhc.ocp import OCP

ADJOINT_RTOL = 1e-10
"""Relative tolerance of the backward adjoint integration."""
ADJOINT_ATOL = 1e-12
"""Absolute tolerance of the backward adjoint integration."""


def terminal_costate(ocp: OCP, x_end: np.ndarray, nu: np.ndarray | None = None) -> np.ndarray:
    """``lam(T) = 2 P x(T) + psi_x(x(T))' nu`` ``(nx,)`` (second term only when ``nu`` given)."""
    x_end = np.asarray(x_end, dtype=float).reshape(-1)
    lam_t = 2.0 * ocp.P @ x_end
    if nu is not None:
        if ocp.terminal_constraint is None:
            raise ValueError(
                "a terminal multiplier nu was given but the OCP has no terminal_constraint"
            )
        psi = ocp.terminal_constraint
        xs = ca.SX.sym("x", ocp.model.nx)
        jac = ca.Function("psi_x", [xs], [ca.jacobian(psi(xs), xs)])
        psi_x = np.asarray(jac(x_end), dtype=float)
        nu = np.asarray(nu, dtype=float).reshape(-1)
        if nu.shape != (psi_x.shape[0],):
            raise ValueError(
                f"terminal multiplier nu must have shape ({psi_x.shape[0]},), got {nu.shape}"
            )
        lam_t = lam_t + psi_x.T @ nu
    return lam_t


def costates_by_adjoint(
    ocp: OCP,
    t: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    u_interp: str,
    nu: np.ndarray | None = None,
    t0: float = 0.0,
) -> np.ndarray:
    """Integrate the adjoint equation backward along a trajectory.

    Args:
        ocp: The problem (gives ``Q``, ``P``, the model's ``f_x`` and ``psi``).
        t: Strictly increasing times ``(K,)`` in s, ``t[0] = 0``, ``t[-1]`` the horizon end.
        x: States ``(K, nx)`` on ``t``; in between, the piecewise cubic Hermite interpolant
            whose end slopes are ``f(x, u)`` (one-sided at the grid points for ``"zoh"``), so
            the interpolation error is fourth order in the grid spacing.
        u: Inputs ``(K, nu)`` on ``t``; interpolated as ``u_interp`` says.
        u_interp: ``"linear"`` or ``"zoh"`` (``u[i]`` held on ``[t[i], t[i+1])``).
        nu: Terminal-equality multiplier ``(m,)`` or None.
        t0: Absolute time in s of ``t = 0`` on the reference's clock (only with a reference).

    Returns:
        Costates ``lam`` ``(K, nx)`` on ``t`` (units: cost per state unit).
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    nx, nu_dim = ocp.model.nx, ocp.model.nu
    if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError(f"t must be strictly increasing with at least 2 entries, got {t}")
    if x.shape != (t.size, nx):
        raise ValueError(f"x must have shape ({t.size}, {nx}), got {x.shape}")
    if u.shape != (t.size, nu_dim):
        raise ValueError(f"u must have shape ({t.size}, {nu_dim}), got {u.shape}")
    if u_interp not in ("linear", "zoh"):
        raise ValueError(f"u_interp must be 'linear' or 'zoh', got {u_interp!r}")

    x_of = _hermite_states(ocp, t, x, u, u_interp)
    reference = ocp.reference

    def error(s: float, xs: np.ndarray) -> np.ndarray:
        """The state in the cost terms at plan time ``s``: ``x``, or ``x - x_r(t0 + s)``."""
        return xs if reference is None else xs - reference.at(t0 + s)[0]

    def u_of(s: float) -> np.ndarray:
        if u_interp == "zoh":
            i = int(np.searchsorted(t, s, side="right")) - 1
            return u[min(max(i, 0), t.size - 1)]
        return np.array([np.interp(s, t, col) for col in u.T])

    q2 = 2.0 * ocp.Q
    model = ocp.model
    a_const = model.linearize_origin()[0] if model.is_linear else None

    def rhs(s: float, lam: np.ndarray) -> np.ndarray:
        xs = x_of(s)
        a = a_const if a_const is not None else model.linearize(xs, u_of(s))[0]
        return -(q2 @ error(s, xs) + a.T @ lam)

    lam_end = terminal_costate(ocp, x[-1], nu)
    if reference is not None:
        lam_end = lam_end - 2.0 * ocp.P @ reference.at(t0 + t[-1])[0]
    # Piecewise-constant inputs put a kink at every grid point: in the state interpolant (its
    # slope f(x, u) jumps with u), so in the adjoint's forcing, and, for input-dependent
    # Jacobians, in f_x. One adaptive integration across the kinks can accept a step over one
    # with an error it does not see, depending on rounding: 7e-5 on a box-saturated double
    # integrator with one BLAS kernel, 3e-8 with another. Integrating interval by interval
    # keeps every step smooth and the tolerance honest.
    if u_interp == "zoh":
        lam = np.empty((t.size, nx))
        lam[-1] = lam_end
        for i in range(t.size - 1, 0, -1):
            u_i = u[i - 1]

            def rhs_i(s: float, lam: np.ndarray, u_i: np.ndarray = u_i) -> np.ndarray:
                xs = x_of(s)
                a = a_const if a_const is not None else model.linearize(xs, u_i)[0]
                return -(q2 @ error(s, xs) + a.T @ lam)

            sol = solve_ivp(
                rhs_i,
                (t[i], t[i - 1]),
                lam[i],
                method="DOP853",
                rtol=ADJOINT_RTOL,
                atol=ADJOINT_ATOL,
            )
            if not sol.success:
                raise RuntimeError(
                    f"adjoint integration failed on [{t[i - 1]}, {t[i]}]: {sol.message}"
                )
            lam[i - 1] = sol.y[:, -1]
        return lam
    sol = solve_ivp(
        rhs,
        (t[-1], t[0]),
        lam_end,
        method="DOP853",
        t_eval=t[::-1],
        rtol=ADJOINT_RTOL,
        atol=ADJOINT_ATOL,
    )
    if not sol.success:
        raise RuntimeError(f"adjoint integration failed: {sol.message}")
    return sol.y.T[::-1].copy()


def _hermite_states(ocp: OCP, t: np.ndarray, x: np.ndarray, u: np.ndarray, u_interp: str):
    """State interpolant ``s -> x(s)`` ``(nx,)``: cubic Hermite with model slopes."""
    k = t.size
    f_map = ocp.model.f.map(k - 1)
    u_right = u[:-1] if u_interp == "zoh" else u[1:]
    d0 = np.asarray(f_map(x[:-1].T, u[:-1].T), dtype=float).T  # slope at t_i+ (K-1, nx)
    d1 = np.asarray(f_map(x[1:].T, u_right.T), dtype=float).T  # slope at t_{i+1}-
    h = np.diff(t)

    def x_of(s: float) -> np.ndarray:
        i = min(max(int(np.searchsorted(t, s, side="right")) - 1, 0), k - 2)
        r = (s - t[i]) / h[i]
        r2, r3 = r * r, r * r * r
        return (
            (2 * r3 - 3 * r2 + 1) * x[i]
            + (r3 - 2 * r2 + r) * h[i] * d0[i]
            + (-2 * r3 + 3 * r2) * x[i + 1]
            + (r3 - r2) * h[i] * d1[i]
        )

    return x_of
