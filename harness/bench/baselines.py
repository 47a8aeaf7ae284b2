"""Exact cost evaluation and the external baselines the benchmark compares against.

* :func:`exact_cost` evaluates ``int (x'Qx + u'Ru) dt + x(T)'Px(T)`` of an input signal applied
  to a *linear* model exactly (matrix exponentials of the augmented system per input piece), so
  every solver's result, the project's or a baseline's, is judged on the same functional without
  quadrature error;
* :class:`IpoptKnotBaseline` is CasADi + IPOPT on the same B-spline problem as the flat QP
  (identical optimum, different solver);
* :func:`python_control_flat` / :func:`python_control_ocp` are python-control's flat-system and
  optimal-trajectory solvers set up on the same problem.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg as sla

from rhc.ocp import OCP

U0_MARGIN = 1e-9
"""How far inside the box python-control's fixed initial input is put (input units)."""


# ------------------------------------------------------------------------------ exact cost
def _interval_maps(
    a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, h: float, ramp: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition and cost of one interval of ``x' = Ax + Bu`` with ``u`` linear in time.

    The augmented state ``z = [x, u, u']`` (``ramp``) or ``z = [x, u]`` (held input) obeys
    ``z' = F z``; over ``[0, h]``: ``x(h) = (e^{Fh})[:nx] z(0)`` and
    ``int_0^h (x'Qx + u'Ru) dt = z(0)' W z(0)`` with ``W = int_0^h e^{F's} C e^{Fs} ds`` by Van
    Loan's block exponential. Returns ``(phi (nx, nz), W (nz, nz))``.
    """
    nx, nu = b.shape
    nz = nx + (2 if ramp else 1) * nu
    f = np.zeros((nz, nz))
    f[:nx, :nx] = a
    f[:nx, nx : nx + nu] = b
    if ramp:
        f[nx : nx + nu, nx + nu :] = np.eye(nu)
    c = np.zeros((nz, nz))
    c[:nx, :nx] = q
    c[nx : nx + nu, nx : nx + nu] = r
    big = np.block([[-f.T, c], [np.zeros((nz, nz)), f]])
    e = sla.expm(big * h)
    e_f = e[nz:, nz:]
    w = e_f.T @ e[:nz, nz:]
    return e_f[:nx], 0.5 * (w + w.T)


def _linear_model(ocp: OCP) -> tuple[np.ndarray, np.ndarray]:
    if not ocp.model.is_linear:
        raise ValueError(f"exact cost needs a linear model, got {ocp.model.name!r}")
    return ocp.model.linearize_origin()


def exact_cost(ocp: OCP, x0: np.ndarray, t: np.ndarray, u: np.ndarray, interp: str) -> float:
    """Cost ``int (x'Qx + u'Ru) dt + x(T)'Px`` of the input ``u`` applied from ``x0``, exactly.

    The state is propagated exactly (matrix exponential) under the input -- the trajectory a
    solver reports is not used, so this is an independent evaluation of any solver's answer.

    Args:
        ocp: Problem with a linear model; the cost runs over ``[t[0], t[-1]]``.
        x0: Initial state ``(nx,)``.
        t: Input grid ``(K,)`` in s, strictly increasing.
        u: Inputs ``(K, nu)`` on ``t``.
        interp: ``"linear"`` (piecewise linear between grid points) or ``"zoh"`` (``u[i]`` held
            on ``[t[i], t[i+1])``).
    """
    if interp not in ("linear", "zoh"):
        raise ValueError(f"interp must be 'linear' or 'zoh', got {interp!r}")
    a, b = _linear_model(ocp)
    q, r, p = np.asarray(ocp.Q), np.asarray(ocp.R), np.asarray(ocp.P)
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    if u.shape != (t.size, b.shape[1]):
        raise ValueError(f"u must have shape ({t.size}, {b.shape[1]}), got {u.shape}")
    ramp = interp == "linear"
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    x = np.asarray(x0, dtype=float).reshape(-1)
    cost = 0.0
    for i in range(t.size - 1):
        h = float(t[i + 1] - t[i])
        key = round(h, 12)
        if key not in cache:
            cache[key] = _interval_maps(a, b, q, r, h, ramp)
        phi, w = cache[key]
        parts = [x, u[i]] + ([(u[i + 1] - u[i]) / h] if ramp else [])
        z = np.concatenate(parts)
        cost += float(z @ w @ z)
        x = phi @ z
    return cost + float(x @ p @ x)


def knot_cost_matrix(ocp: OCP, knots: np.ndarray) -> np.ndarray:
    """``M`` with ``J = v' M v``, ``v = [x0, u(knots[0]), ..., u(knots[-1])]``, ``u`` linear.

    The inputs of a C2 cubic flat-output spline of the double integrator are exactly the
    piecewise-linear functions on its knots, and with ``x(0) = x0`` fixed every such input is
    one spline: this is the flat B-spline problem written in the knot values of ``u``.
    Shape ``(nx + K nu, nx + K nu)``.
    """
    a, b = _linear_model(ocp)
    nx, nu = b.shape
    k = len(knots)
    nv = nx + k * nu
    xmap = np.zeros((nx, nv))
    xmap[:, :nx] = np.eye(nx)

    def sel(i: int) -> np.ndarray:
        s = np.zeros((nu, nv))
        s[:, nx + i * nu : nx + (i + 1) * nu] = np.eye(nu)
        return s

    m = np.zeros((nv, nv))
    for i in range(k - 1):
        h = float(knots[i + 1] - knots[i])
        phi, w = _interval_maps(a, b, np.asarray(ocp.Q), np.asarray(ocp.R), h, True)
        z = np.vstack([xmap, sel(i), (sel(i + 1) - sel(i)) / h])
        m += z.T @ w @ z
        xmap = phi @ z
    m += xmap.T @ np.asarray(ocp.P) @ xmap
    return 0.5 * (m + m.T)


# ------------------------------------------------------------------------------ baselines
class IpoptKnotBaseline:
    """CasADi + IPOPT on the flat B-spline problem written in the knot values of ``u``.

    Decision ``U = [u(knots)]`` (``K nu``), parameter ``x0``; objective ``v'Mv`` from
    :func:`knot_cost_matrix` (the exact cost), the box as variable bounds. Same feasible set and
    objective as the project's QP, so the same optimum. Built once; a solve sets ``x0``.
    """

    def __init__(self, ocp: OCP, knots: np.ndarray, tol: float = 1e-10) -> None:
        from rhc.solvers.ipopt_common import ipopt_options

        nx, nu = ocp.model.nx, ocp.model.nu
        self.knots = np.asarray(knots, dtype=float)
        self.nu = nu
        n_u = self.knots.size * nu
        m = knot_cost_matrix(ocp, self.knots)
        uvar = ca.SX.sym("U", n_u)
        x0 = ca.SX.sym("x0", nx)
        v = ca.vertcat(x0, uvar)
        nlp = {"x": uvar, "p": x0, "f": ca.bilin(ca.DM(m), v, v)}
        self._solver = ca.nlpsol("bench_knot_ipopt", "ipopt", nlp, ipopt_options(200, tol))
        self._lbx = np.tile(ocp.lower_bound(), self.knots.size)
        self._ubx = np.tile(ocp.upper_bound(), self.knots.size)

    def solve(self, x0: np.ndarray, warm: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """Knot inputs ``(K, nu)`` and IPOPT's success flag."""
        args: dict[str, Any] = {"p": x0, "lbx": self._lbx, "ubx": self._ubx}
        if warm is not None:
            args["x0"] = warm.reshape(-1)
        sol = self._solver(**args)
        ok = bool(self._solver.stats().get("success", False))
        return np.asarray(sol["x"], dtype=float).reshape(-1, self.nu), ok


def _flat_double_integrator() -> Any:
    import control.flatsys as fs

    def forward(x: np.ndarray, u: np.ndarray, params: Any = None) -> list[np.ndarray]:
        return [np.array([x[0], x[1], u[0]]), np.array([x[2], x[3], u[1]])]

    def reverse(z: Sequence[np.ndarray], params: Any = None) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.array([z[0][0], z[0][1], z[1][0], z[1][1]]),
            np.array([z[0][2], z[1][2]]),
        )

    return fs.FlatSystem(forward, reverse, inputs=2, states=4, name="double_integrator_flat")


class _WeightedStageCost:
    """Stage cost reweighted so python-control's left Riemann sum is a Gauss-Legendre rule.

    ``solve_flat_optimal`` sums ``cost(x(t_i), u(t_i)) (t_{i+1} - t_i)`` over its ``timepts``
    in order; calling it with ``weight_i / (t_{i+1} - t_i)`` applied makes the sum exact for the
    piecewise-polynomial integrand (4 Gauss points per piece; weight 0 at the knots, which are
    in ``timepts`` for the input box).
    """

    def __init__(self, q: np.ndarray, r: np.ndarray, scale: np.ndarray) -> None:
        self.q, self.r, self.scale = q, r, scale
        self.i = 0

    def __call__(self, x: np.ndarray, u: np.ndarray) -> float:
        value = float(x @ self.q @ x + u @ self.r @ u) * self.scale[self.i]
        self.i = (self.i + 1) % self.scale.size
        return value


def python_control_flat(ocp: OCP, knots: np.ndarray, x0: np.ndarray, u0: np.ndarray) -> Any:
    """``control.flatsys.solve_flat_optimal`` on the project's B-spline basis, exact quadrature.

    python-control fixes the initial input; ``u0`` is the project optimum's ``u*(0)`` so the
    feasible set contains that optimum. Returns the ``SystemTrajectory``.
    """
    import control.flatsys as fs
    import scipy.optimize as so

    xi, wi = np.polynomial.legendre.leggauss(4)
    lo, hi = knots[:-1, None], knots[1:, None]
    nodes = (0.5 * (hi - lo) * xi + 0.5 * (lo + hi)).reshape(-1)
    weights = (0.5 * (hi - lo) * wi).reshape(-1)
    timepts = np.union1d(knots, nodes)
    w = np.zeros(timepts.size)
    w[np.searchsorted(timepts, nodes)] = weights
    cost = _WeightedStageCost(np.asarray(ocp.Q), np.asarray(ocp.R), w[:-1] / np.diff(timepts))
    basis = fs.BSplineFamily(knots, 3, smoothness=2, vars=2)
    sel = np.hstack([np.zeros((2, 4)), np.eye(2)])
    cons = [(so.LinearConstraint, sel, ocp.lower_bound(), ocp.upper_bound())]
    p = np.asarray(ocp.P)
    # An input exactly at a bound at t = 0 (fixed by u0, so the box row there has a zero
    # gradient) makes SLSQP report "incompatible constraints"; keep u0 a hair inside the box.
    lb, ub = ocp.lower_bound(), ocp.upper_bound()
    u0 = np.clip(np.asarray(u0, dtype=float), lb + U0_MARGIN, ub - U0_MARGIN)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fs.solve_flat_optimal(
            _flat_double_integrator(),
            timepts,
            x0,
            u0,
            cost,
            basis=basis,
            terminal_cost=lambda x, u: float(x @ p @ x),
            trajectory_constraints=cons,
            minimize_method="SLSQP",
            minimize_options={"ftol": 1e-12, "maxiter": 500},
        )


def python_control_ocp(ocp: OCP, knots: np.ndarray, x0: np.ndarray) -> Any:
    """``control.optimal.solve_optimal_trajectory`` (shooting; inputs on ``knots``, linear)."""
    import control
    import control.optimal as opt

    a, b = _linear_model(ocp)
    sys_ = control.ss(a, b, np.eye(a.shape[0]), 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return opt.solve_optimal_trajectory(
            sys_,
            knots,
            x0,
            opt.quadratic_cost(sys_, np.asarray(ocp.Q), np.asarray(ocp.R)),
            trajectory_constraints=[
                opt.input_range_constraint(sys_, ocp.lower_bound(), ocp.upper_bound())
            ],
            terminal_cost=opt.quadratic_cost(sys_, np.asarray(ocp.P), None),
            print_summary=False,
        )
