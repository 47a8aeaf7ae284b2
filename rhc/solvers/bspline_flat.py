"""Differential flatness + cubic B-splines (after Milam's NTG), the thesis's method.

The flat outputs ``y(t)`` (``n_out`` of them) are clamped cubic B-splines on ``[0, T]`` with
``N`` uniform intervals: C2 at the interior knots, ``N + 3`` control points per output. A
:class:`FlatParametrization` says how the state and the input follow from
``z = [y, y', y'']``; the optimisation variables are the ``n_out (N + 3)`` control points.

Linear flat map (the 2D double integrator): states and inputs are linear in the control
points, the cost is a quadratic form integrated *exactly* (Gauss-Legendre, 4 points per piece,
exact for the degree-6 integrand) and the problem is a QP:

* no input bounds: the solution is linear in ``x0``; the map (from a KKT factorisation) is
  precomputed, so a solve is a few matrix-vector products;
* input box: a QP built once with fixed structure (``qp_backend``: ``"daqp"``, ``"osqp"`` or
  ``"qpoases"`` through CasADi ``conic``); ``x0`` enters only the equality right-hand side.
  The inputs are second derivatives of cubics, so piecewise linear, and the box imposed at the
  ``N + 1`` knots holds on the whole horizon;
* terminal set ``x(T)'P x(T) <= alpha``: not a QP constraint. The QP is solved first; if its
  optimum satisfies the set it is the optimum of the constrained problem, otherwise the
  quadratically constrained problem is solved by IPOPT (built once), warm-started from the QP;
* terminal equality ``psi(x(T)) = 0``: solved by IPOPT.

Nonlinear flat map (Van der Pol): IPOPT through CasADi on the same parametrisation, cost by
Gauss-Legendre quadrature (``n_quad`` points per piece), input box at the knots and at the
quadrature points.

Costates come from the backward adjoint equation along the spline trajectory: for a linear
model it is linear in the control points and precomputed once; otherwise
:func:`rhc.costates.costates_by_adjoint` integrates it per solve.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np
import numpy.typing as npt
import scipy.linalg as sla
from scipy.integrate import solve_ivp
from scipy.interpolate import BSpline

from rhc.costates import ADJOINT_ATOL, ADJOINT_RTOL, costates_by_adjoint, terminal_costate
from rhc.models import NominalModel
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.ipopt_common import ipopt_options, ipopt_status
from rhc.solvers.qp_backends import QP_BACKENDS, QPBackend, make_qp_backend
from rhc.solvers.settings import (
    SettingsError,
    check_bool,
    check_choice,
    check_int,
    check_positive,
)

DEGREE = 3
"""Polynomial degree of the flat-output splines (cubic)."""
GAUSS_POINTS_LINEAR = 4
"""Gauss-Legendre points per piece for the linear case: exact up to degree 7 (integrand: 6)."""
_OPTIMAL = SolveStatus.OPTIMAL


@dataclass(frozen=True)
class FlatParametrization:
    """How a model's state and input follow from its flat outputs and their derivatives.

    With ``n_out`` flat outputs, ``z = [y, y', y'']`` ``(3 n_out,)`` (all outputs, then all
    first derivatives, then all second derivatives).

    Attributes:
        n_outputs: Number of flat outputs ``n_out``.
        state_map: CasADi function ``z -> x`` ``(nx,)``.
        input_map: CasADi function ``z -> u`` ``(nu,)``.
        output_map: CasADi function ``x -> y`` ``(n_out,)`` (used to fit a warm start).
    """

    n_outputs: int
    state_map: ca.Function
    input_map: ca.Function
    output_map: ca.Function

    @property
    def nz(self) -> int:
        """Length of ``z``."""
        return 3 * self.n_outputs


def double_integrator_flat() -> FlatParametrization:
    """Flat outputs ``(x1, x3)``: ``x = [y1, y1', y2, y2']``, ``u = [y1'', y2'']``."""
    z = ca.SX.sym("z", 6)
    x = ca.SX.sym("x", 4)
    return FlatParametrization(
        n_outputs=2,
        state_map=ca.Function("di_state", [z], [ca.vertcat(z[0], z[2], z[1], z[3])]),
        input_map=ca.Function("di_input", [z], [ca.vertcat(z[4], z[5])]),
        output_map=ca.Function("di_output", [x], [ca.vertcat(x[0], x[2])]),
    )


def van_der_pol_flat() -> FlatParametrization:
    """Flat output ``x1``: ``x = [y, y']``, ``u = y'' + y - (1 - y^2) y'``."""
    z = ca.SX.sym("z", 3)
    x = ca.SX.sym("x", 2)
    y, yd, ydd = z[0], z[1], z[2]
    return FlatParametrization(
        n_outputs=1,
        state_map=ca.Function("vdp_state", [z], [ca.vertcat(y, yd)]),
        input_map=ca.Function("vdp_input", [z], [ydd + y - (1 - y**2) * yd]),
        output_map=ca.Function("vdp_output", [x], [x[0]]),
    )


FLAT_PARAMETRIZATIONS: dict[str, Callable[[], FlatParametrization]] = {
    "double_integrator_2d": double_integrator_flat,
    "van_der_pol": van_der_pol_flat,
}
"""Known flat parametrisations by nominal-model name."""


def check_flat_parametrization(
    model: NominalModel, flat: FlatParametrization, n_points: int = 5, tol: float = 1e-9
) -> None:
    """Check ``d/dt x(z) = f(x(z), u(z))`` at random ``z`` and third derivatives.

    Raises ValueError naming the model when the parametrisation does not reproduce ``f``.
    """
    n = flat.n_outputs
    z = ca.SX.sym("z", flat.nz)
    y3 = ca.SX.sym("y3", n)
    x = flat.state_map(z)
    if x.shape[0] != model.nx or flat.input_map(z).shape[0] != model.nu:
        raise ValueError(
            f"flat parametrisation gives nx={x.shape[0]}, nu={flat.input_map(z).shape[0]}; "
            f"model {model.name!r} has nx={model.nx}, nu={model.nu}"
        )
    zdot = ca.vertcat(z[n:], y3)
    residual = ca.jtimes(x, z, zdot) - model.f(x, flat.input_map(z))
    fun = ca.Function("flat_residual", [z, y3], [residual])
    rng = np.random.default_rng(0)
    for _ in range(n_points):
        err = np.abs(np.asarray(fun(rng.normal(size=flat.nz), rng.normal(size=n)))).max()
        if err > tol:
            raise ValueError(
                f"flat parametrisation does not reproduce model {model.name!r}: "
                f"|d/dt x(z) - f(x(z), u(z))| = {err:.3g}"
            )


class _SplineBasis:
    """Clamped cubic B-spline basis on ``[0, T]`` with ``N`` uniform intervals."""

    def __init__(self, horizon: float, n_intervals: int) -> None:
        self.horizon = horizon
        self.n_intervals = n_intervals
        self.n_coef = n_intervals + DEGREE
        inner = np.linspace(0.0, horizon, n_intervals + 1)
        self.knots = inner
        self._t = np.concatenate([[0.0] * DEGREE, inner, [horizon] * DEGREE])
        self._spl = BSpline(self._t, np.eye(self.n_coef), DEGREE, extrapolate=True)

    def matrix(self, t: np.ndarray, deriv: int) -> np.ndarray:
        """Basis values ``(len(t), N + 3)`` of derivative order ``deriv`` at times ``t``."""
        return np.atleast_2d(self._spl(np.asarray(t, dtype=float), nu=deriv))

    def z_matrix(self, t: npt.ArrayLike, n_out: int) -> np.ndarray:
        """``Z (len(t), 3 n_out, n_out (N + 3))`` with ``z(t_i) = Z[i] @ c``.

        ``c`` stacks the control points output by output.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        nc = self.n_coef
        out = np.zeros((t.size, 3 * n_out, n_out * nc))
        for d in range(3):
            m = self.matrix(t, d)
            for o in range(n_out):
                out[:, d * n_out + o, o * nc : (o + 1) * nc] = m
        return out

    def gauss(self, n_points: int) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Legendre nodes and weights ``(N n_points,)`` over ``[0, T]``, per piece."""
        xi, wi = np.polynomial.legendre.leggauss(n_points)
        a, b = self.knots[:-1, None], self.knots[1:, None]
        nodes = 0.5 * (b - a) * xi[None, :] + 0.5 * (a + b)
        weights = 0.5 * (b - a) * wi[None, :]
        return nodes.reshape(-1), weights.reshape(-1)


def _linear_map(fun: ca.Function, n_in: int) -> np.ndarray | None:
    """Constant Jacobian of ``fun`` when it is linear (no offset) in its input, else None."""
    z = ca.SX.sym("z", n_in)
    expr = fun(z)
    if not ca.is_linear(expr, z) or np.any(np.asarray(ca.Function("o", [z], [expr])(0))):
        return None
    return np.asarray(ca.Function("j", [z], [ca.jacobian(expr, z)])(0), dtype=float)


BSPLINE_MAX_INTERVALS = 500
"""Largest ``n_intervals``: the plan-grid basis holds ``K x 3 n_out x n_out (N + 3)`` floats."""
BSPLINE_MAX_PLAN_POINTS = 10_001
"""Largest plan grid, ``n_intervals * samples_per_interval + 1`` points (about 0.5 GB of
basis values at the caps for two flat outputs)."""


@dataclass(frozen=True)
class BSplineFlatSettings:
    """Settings of ``"bspline_flat"`` (:class:`BSplineFlatSolver`); checked at construction."""

    n_intervals: int = 10
    """Uniform spline intervals ``N`` on ``[0, T]`` (thesis: 10), 1..BSPLINE_MAX_INTERVALS."""
    qp_backend: str = "daqp"
    """QP solver for the input-bounded linear case: ``"daqp"``, ``"osqp"``, ``"qpoases"``."""
    samples_per_interval: int = 8
    """Plan grid points per spline interval, knots included (>= 1)."""
    precompute_unconstrained: bool = True
    """Without input bounds, solve by the precomputed linear map ``c = G x0`` (False forces
    the QP path, for checks)."""
    n_quad: int = 10
    """Gauss-Legendre points per interval for the nonlinear cost and input box (1..64)."""
    max_iter: int = 200
    """IPOPT iteration limit (nonlinear / terminal-set cases; the QP backend gets >= 1000)."""
    tol: float = 1e-9
    """IPOPT convergence tolerance (> 0)."""

    def __post_init__(self) -> None:
        check_int(self, "n_intervals", 1, BSPLINE_MAX_INTERVALS)
        check_int(self, "samples_per_interval", 1, BSPLINE_MAX_PLAN_POINTS - 1)
        if self.n_intervals * self.samples_per_interval + 1 > BSPLINE_MAX_PLAN_POINTS:
            raise SettingsError(
                type(self).__name__,
                "samples_per_interval",
                self.samples_per_interval,
                f"n_intervals * samples_per_interval + 1 <= {BSPLINE_MAX_PLAN_POINTS} plan "
                f"points (n_intervals = {self.n_intervals})",
            )
        check_int(self, "n_quad", 1, 64)
        check_int(self, "max_iter", 1, 10**6)
        check_positive(self, "tol")
        check_choice(self, "qp_backend", sorted(QP_BACKENDS))
        check_bool(self, "precompute_unconstrained")


class BSplineFlatSolver:
    """Flat-output B-spline solver (QP for linear flat maps, IPOPT otherwise).

    Args:
        ocp: The problem; its model must have a known flat parametrisation (or pass ``flat``).
        settings: :class:`BSplineFlatSettings` (None: the defaults).
        flat: Flat parametrisation; by default looked up by model name.
    """

    name = "bspline_flat"

    def __init__(
        self,
        ocp: OCP,
        settings: BSplineFlatSettings | None = None,
        flat: FlatParametrization | None = None,
    ) -> None:
        settings = BSplineFlatSettings() if settings is None else settings
        if not isinstance(settings, BSplineFlatSettings):
            raise TypeError(f"settings must be BSplineFlatSettings, got {type(settings).__name__}")
        self.settings = settings
        n_intervals, samples_per_interval = settings.n_intervals, settings.samples_per_interval
        model = ocp.model
        if flat is None:
            if model.name not in FLAT_PARAMETRIZATIONS:
                raise ValueError(
                    f"no flat parametrisation known for model {model.name!r}; known: "
                    f"{sorted(FLAT_PARAMETRIZATIONS)} (or pass flat=FlatParametrization(...))"
                )
            flat = FLAT_PARAMETRIZATIONS[model.name]()
        check_flat_parametrization(model, flat)
        self.ocp = ocp
        self._nx, self._nu = model.nx, model.nu  # CasADi size queries cost microseconds
        self.flat = flat
        self.n_intervals = n_intervals
        self.qp_backend_name = settings.qp_backend
        self.max_iter = settings.max_iter
        self.tol = settings.tol
        self.basis = _SplineBasis(ocp.horizon, n_intervals)
        n_out = flat.n_outputs
        self.n_var = n_out * self.basis.n_coef

        k = n_intervals * samples_per_interval + 1
        self.t_grid = np.linspace(0.0, ocp.horizon, k)
        # shared by every plan: a view of a read-only copy, so it can never be made writable
        self._t_plan = _read_only(self.t_grid.copy())[:]
        self._z_grid = self.basis.z_matrix(self.t_grid, n_out)  # (K, nz, n_var)

        sx = _linear_map(flat.state_map, flat.nz)
        su = _linear_map(flat.input_map, flat.nz)
        self._sx, self._su = sx, su
        self.is_qp = sx is not None and su is not None and model.is_linear
        self._lb, self._ub = ocp.lower_bound(), ocp.upper_bound()
        self._box_rows = np.flatnonzero(np.isfinite(self._lb) | np.isfinite(self._ub))

        if sx is not None and su is not None and self.is_qp:
            self._build_linear(sx, su, samples_per_interval)
            self._mode = (
                "nlp"
                if ocp.terminal_constraint is not None
                else "map"
                if (not ocp.has_input_bounds and settings.precompute_unconstrained)
                else "qp"
            )
            if self._mode == "qp" or ocp.terminal_alpha is not None:
                self._qp = self._make_qp()
        else:
            self._mode = "nlp"
        self._nlp: ca.Function | None = None
        if self._mode == "nlp" or ocp.terminal_alpha is not None:
            self._build_nlp(settings.n_quad)

    # ------------------------------------------------------------------ construction
    def _build_linear(self, sx: np.ndarray, su: np.ndarray, samples_per_interval: int) -> None:
        """The QP data, the unconstrained map and the costate maps.

        Args:
            sx: Constant state map ``x = sx @ z``, ``(nx, nz)``.
            su: Constant input map ``u = su @ z``, ``(nu, nz)``.
            samples_per_interval: Plan grid points per spline interval.
        """
        ocp, basis = self.ocp, self.basis
        n_out = self.flat.n_outputs
        q, r, p = np.array(ocp.Q), np.array(ocp.R), np.array(ocp.P)
        tq, wq = basis.gauss(GAUSS_POINTS_LINEAR)
        xq = sx @ basis.z_matrix(tq, n_out)  # (nq, nx, n_var)
        uq = su @ basis.z_matrix(tq, n_out)
        hess = np.einsum("k,kia,ij,kjb->ab", wq, xq, q, xq)
        hess += np.einsum("k,kia,ij,kjb->ab", wq, uq, r, uq)
        x_end = sx @ basis.z_matrix([ocp.horizon], n_out)[0]
        hess += x_end.T @ p @ x_end
        self._hess = 0.5 * (hess + hess.T)  # J = c' H c
        self._x_end = x_end
        self._a_eq = sx @ basis.z_matrix([0.0], n_out)[0]  # x(0) = A_eq c
        self._x_grid_map = sx @ self._z_grid  # (K, nx, n_var)
        self._u_grid_map = su @ self._z_grid
        # Input box: u is piecewise linear when it depends only on second derivatives.
        second_only = np.all(su[:, : 2 * n_out] == 0)
        box_t = basis.knots if second_only else np.union1d(basis.knots, tq)
        self.box_times = box_t
        u_box = su @ basis.z_matrix(box_t, n_out)  # (nb, nu, n_var)
        rows = self._box_rows
        self._a_in = u_box[:, rows, :].reshape(-1, self.n_var)
        self._in_lb = np.tile(self._lb[rows], box_t.size)
        self._in_ub = np.tile(self._ub[rows], box_t.size)
        # Unconstrained map c = G x0 from the KKT system.
        nx = ocp.model.nx
        kkt = np.block([[2.0 * self._hess, self._a_eq.T], [self._a_eq, np.zeros((nx, nx))]])
        rhs = np.vstack([np.zeros((self.n_var, nx)), np.eye(nx)])
        self._gain = sla.lu_solve(sla.lu_factor(kkt), rhs)[: self.n_var]  # (n_var, nx)
        self._x_from_x0 = np.einsum("kia,aj->kij", self._x_grid_map, self._gain)
        self._u_from_x0 = np.einsum("kia,aj->kij", self._u_grid_map, self._gain)
        self._cost_from_x0 = self._gain.T @ self._hess @ self._gain
        # Costates lam(t) = Lam(t) c: Lam' = -(2 Q X(t) + A' Lam), Lam(T) = 2 P X(T).
        a = ocp.model.linearize_origin()[0]
        nv = self.n_var
        x_of = lambda s: sx @ basis.z_matrix([s], n_out)[0]  # noqa: E731

        def rhs_lam(s: float, lam_flat: np.ndarray) -> np.ndarray:
            return (-(2.0 * q @ x_of(s) + a.T @ lam_flat.reshape(nx, nv))).reshape(-1)

        lam_end = 2.0 * p @ x_end
        grid = self.t_grid
        lam_map = np.empty((grid.size, nx, nv))
        lam_map[-1] = lam_end
        # Integrate piece by piece: X(t) is a polynomial on each spline interval.
        per = samples_per_interval
        for i in range(self.n_intervals, 0, -1):
            seg = grid[(i - 1) * per : i * per + 1]
            sol = solve_ivp(
                rhs_lam,
                (seg[-1], seg[0]),
                lam_map[i * per].reshape(-1),
                method="DOP853",
                t_eval=seg[::-1],
                rtol=ADJOINT_RTOL,
                atol=ADJOINT_ATOL,
            )
            lam_map[(i - 1) * per : i * per + 1] = sol.y.T[::-1].reshape(-1, nx, nv)
        self._lam_map = lam_map
        self._lam_from_x0 = np.einsum("kia,aj->kij", lam_map, self._gain)
        # Propagation of a terminal costate increment: lam(t) += expm(A'(T - t)) dlam_T.
        self._adj_transition = np.stack([sla.expm(a.T * (ocp.horizon - s)) for s in grid])
        # The plan arrays stacked, [x; u; lam] on the grid = stack @ c, so a plan is one
        # matrix-vector product (without bounds: stack_from_x0 @ x0, the map folded in).
        nu = ocp.model.nu
        k = grid.size
        self._stack = np.concatenate(
            [
                self._x_grid_map.reshape(k * nx, nv),
                self._u_grid_map.reshape(k * nu, nv),
                lam_map.reshape(k * nx, nv),
            ]
        )
        self._stack_from_x0 = self._stack @ self._gain
        self._split = (k * nx, k * (nx + nu))

    def _make_qp(self) -> QPBackend:
        nx = self.ocp.model.nx
        a_mat = np.vstack([self._a_eq, self._a_in])
        n_eq = nx
        return make_qp_backend(
            self.qp_backend_name,
            2.0 * self._hess,
            a_mat,
            n_eq,
            self._in_lb,
            self._in_ub,
            max_iter=max(self.max_iter, 1000),
        )

    def _build_nlp(self, n_quad: int) -> None:
        ocp, basis, flat = self.ocp, self.basis, self.flat
        n_out, nx = flat.n_outputs, ocp.model.nx
        c = ca.MX.sym("c", self.n_var)
        x0 = ca.MX.sym("x0", nx)
        state_map, input_map = flat.state_map, flat.input_map

        def z_at(times: np.ndarray) -> ca.MX:
            """``z`` at ``times`` as columns ``(nz, len(times))``."""
            zm = ca.DM(basis.z_matrix(times, n_out).reshape(-1, self.n_var))
            return ca.reshape(zm @ c, flat.nz, len(times))

        x_end = state_map(z_at(np.array([ocp.horizon])))
        if self.is_qp:
            cost = ca.bilin(ca.DM(self._hess), c, c)
        else:
            tq, wq = basis.gauss(n_quad)
            zq = z_at(tq)
            xq = state_map.map(tq.size)(zq)
            uq = input_map.map(tq.size)(zq)
            stage = ca.sum1(xq * (ca.DM(ocp.Q) @ xq)) + ca.sum1(uq * (ca.DM(ocp.R) @ uq))
            cost = ca.dot(ca.DM(wq), stage.T) + ca.bilin(ca.DM(ocp.P), x_end, x_end)
        g = [state_map(z_at(np.array([0.0]))) - x0]
        lbg, ubg = [np.zeros(nx)], [np.zeros(nx)]
        rows = self._box_rows
        if rows.size:
            box_t = (
                self.box_times if self.is_qp else np.union1d(basis.knots, basis.gauss(n_quad)[0])
            )
            self.box_times = box_t
            u_box = input_map.map(box_t.size)(z_at(box_t))
            g.append(ca.vec(u_box[rows.tolist(), :]))
            lbg.append(np.tile(self._lb[rows], box_t.size))
            ubg.append(np.tile(self._ub[rows], box_t.size))
        n_g = sum(np.size(v) for v in lbg)
        self._nlp_alpha_row: int | None = None
        if ocp.terminal_alpha is not None:
            g.append(ca.bilin(ca.DM(ocp.P), x_end, x_end))
            lbg.append(np.array([-np.inf]))
            ubg.append(np.array([float(ocp.terminal_alpha)]))
            self._nlp_alpha_row = n_g
            n_g += 1
        self._nlp_psi_rows: np.ndarray | None = None
        if ocp.terminal_constraint is not None:
            psi = ocp.terminal_constraint(x_end)
            g.append(psi)
            lbg.append(np.zeros(psi.shape[0]))
            ubg.append(np.zeros(psi.shape[0]))
            self._nlp_psi_rows = np.arange(n_g, n_g + psi.shape[0])
        nlp = {"x": c, "p": x0, "f": cost, "g": ca.vertcat(*g)}
        self._nlp = ca.nlpsol(
            f"{self.name}_nlp", "ipopt", nlp, ipopt_options(self.max_iter, self.tol)
        )
        self._lbg = np.concatenate([np.ravel(v) for v in lbg]).astype(float)
        self._ubg = np.concatenate([np.ravel(v) for v in ubg]).astype(float)

    # ------------------------------------------------------------------ helpers
    def _warm_coefficients(self, warm_start: Plan | None) -> np.ndarray | None:
        """Control points from a previous plan: its own, or a least-squares fit of its outputs."""
        if warm_start is None:
            return None
        mult = warm_start.multipliers or {}
        coef = mult.get("spline_coefficients")
        if (
            coef is not None
            and np.shape(coef) == (self.n_var,)
            and abs(warm_start.horizon - self.ocp.horizon) < 1e-9
        ):
            # The plan's states are linear (or smooth) in its coefficients: finite together.
            coef = np.asarray(coef, dtype=float)
            # a finite sum has finite terms; only a non-finite sum needs the elementwise test
            return coef if math.isfinite(sum(coef.tolist())) or np.isfinite(coef).all() else None
        if not np.isfinite(warm_start.x).all():
            return None
        n_out, nc = self.flat.n_outputs, self.basis.n_coef
        t_fit = np.linspace(0.0, self.ocp.horizon, 3 * nc)
        y = np.stack(
            [np.asarray(self.flat.output_map(warm_start.x_at(s))).reshape(-1) for s in t_fit]
        )
        b0 = self.basis.matrix(t_fit, 0)
        coef = np.linalg.lstsq(b0, y, rcond=None)[0]  # (nc, n_out)
        return coef.T.reshape(n_out * nc)

    def _trajectory(self, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.is_qp:
            return self._x_grid_map @ coef, self._u_grid_map @ coef
        z = self._z_grid @ coef  # (K, nz)
        x = np.asarray(self.flat.state_map.map(z.shape[0])(z.T), dtype=float).T
        u = np.asarray(self.flat.input_map.map(z.shape[0])(z.T), dtype=float).T
        return x, u

    def _costates(
        self, coef: np.ndarray, x: np.ndarray, u: np.ndarray, dlam_end: np.ndarray | None
    ) -> np.ndarray:
        if self.is_qp:
            lam = self._lam_map @ coef
            if dlam_end is not None:
                lam = lam + self._adj_transition @ dlam_end
            return lam
        nu = None if dlam_end is None else dlam_end
        return _adjoint_with_terminal_increment(self.ocp, self.t_grid, x, u, nu)

    def _linear_arrays(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Split ``y = stack @ c`` into ``x (K, nx)``, ``u (K, nu)``, ``lam (K, nx)`` (views)."""
        i, j = self._split
        k = self.t_grid.size
        return y[:i].reshape(k, -1), y[i:j].reshape(k, -1), y[j:].reshape(k, -1)

    def _plan(
        self,
        coef: np.ndarray,
        cost: float,
        status: SolveStatus,
        message: str,
        start: float,
        dlam_end: np.ndarray | None = None,
        extra: dict | None = None,
        stacked: np.ndarray | None = None,
    ) -> Plan:
        mult = {"spline_coefficients": np.array(coef)}
        if extra:
            mult.update(extra)
        if self.is_qp:
            # one fresh array, made read-only before its views are taken: no copies needed
            y = _read_only(self._stack @ coef if stacked is None else stacked)
            x, u, lam = self._linear_arrays(y)
            if dlam_end is not None:
                lam = _read_only(lam + self._adj_transition @ dlam_end)[:]
            return Plan._trusted(
                self._t_plan,
                x,
                u,
                lam,
                float(cost),
                status,
                message,
                time.perf_counter() - start,
                self.name,
                "linear",
                mult,
            )
        x, u = self._trajectory(coef)
        lam = self._costates(coef, x, u, dlam_end)
        return Plan(
            t=self.t_grid,
            x=x,
            u=u,
            lam=lam,
            cost=float(cost),
            status=status,
            message=message,
            solve_time=time.perf_counter() - start,
            solver=self.name,
            u_interp="linear",
            multipliers=mult,
        )

    # ------------------------------------------------------------------ solve
    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)``; ``warm_start`` is a previous plan (any solver)."""
        start = time.perf_counter()
        nx, nu = self._nx, self._nu
        if not (type(x0) is np.ndarray and x0.shape == (nx,) and x0.dtype == np.float64):
            x0 = np.asarray(x0, dtype=float).reshape(-1)
            if x0.shape != (nx,):
                raise ValueError(f"x0 must have shape ({nx},), got {x0.shape}")
        # a finite sum has finite terms; only a non-finite sum needs the elementwise test
        if not math.isfinite(sum(x0.tolist())) and not np.all(np.isfinite(x0)):
            return failed_plan(
                nx,
                nu,
                self.ocp.horizon,
                self.name,
                f"non-finite initial state {x0}",
                time.perf_counter() - start,
            )
        try:
            if self._mode == "map":
                return self._solve_map(x0, start)
            if self._mode == "qp":
                return self._solve_qp(x0, warm_start, start)
            return self._solve_nlp(x0, self._warm_coefficients(warm_start), start)
        except Exception as exc:  # a solve never raises: report the cause
            return failed_plan(
                nx,
                nu,
                self.ocp.horizon,
                self.name,
                f"{type(exc).__name__}: {exc}",
                time.perf_counter() - start,
            )

    def _solve_map(self, x0: np.ndarray, start: float) -> Plan:
        """The unconstrained optimum ``c = G x0``: three matrix-vector products."""
        y = self._stack_from_x0 @ x0
        y.flags.writeable = False
        i, j = self._split
        k = self._t_plan.size
        return Plan._trusted(
            self._t_plan,
            y[:i].reshape(k, -1),
            y[i:j].reshape(k, -1),
            y[j:].reshape(k, -1),
            float(x0 @ self._cost_from_x0 @ x0),
            _OPTIMAL,
            "precomputed unconstrained map",
            time.perf_counter() - start,
            self.name,
            "linear",
            {"spline_coefficients": self._gain @ x0},
        )

    def _solve_qp(self, x0: np.ndarray, warm_start: Plan | None, start: float) -> Plan:
        warm = self._warm_coefficients(warm_start)
        res = self._qp.solve(x0, warm)
        if res.status is not SolveStatus.OPTIMAL:
            return failed_plan(
                self.ocp.model.nx,
                self.ocp.model.nu,
                self.ocp.horizon,
                self.name,
                f"QP ({self.qp_backend_name}): {res.message}",
                time.perf_counter() - start,
                status=res.status,
            )
        coef = res.x
        alpha = self.ocp.terminal_alpha
        if alpha is not None:
            x_end = self._x_end @ coef
            if x_end @ self.ocp.P @ x_end > alpha * (1.0 + 1e-9):
                return self._solve_nlp(x0, coef, start, note="terminal set active; ")
        return self._plan(
            coef,
            coef @ self._hess @ coef,
            SolveStatus.OPTIMAL,
            f"QP ({self.qp_backend_name}): {res.message}",
            start,
        )

    def _solve_nlp(
        self, x0: np.ndarray, warm: np.ndarray | None, start: float, note: str = ""
    ) -> Plan:
        args = {"p": x0, "lbg": self._lbg, "ubg": self._ubg}
        if warm is not None:
            args["x0"] = warm
        nlp = self._nlp
        if nlp is None:  # only reachable if a mode is added without building the NLP
            raise RuntimeError(f"{self.name}: no NLP was built (mode {self._mode!r})")
        sol = nlp(**args)
        stats = nlp.stats()
        status, text = ipopt_status(stats)
        nx, nu = self.ocp.model.nx, self.ocp.model.nu
        if status is not SolveStatus.OPTIMAL:
            return failed_plan(
                nx,
                nu,
                self.ocp.horizon,
                self.name,
                f"{note}IPOPT: {text}",
                time.perf_counter() - start,
                status=status,
            )
        coef = np.asarray(sol["x"], dtype=float).reshape(-1)
        lam_g = np.asarray(sol["lam_g"], dtype=float).reshape(-1)
        dlam = None
        extra: dict = {}
        x_end_fun = self._trajectory(coef)[0][-1]
        if self._nlp_alpha_row is not None:
            mu = lam_g[self._nlp_alpha_row]
            extra["terminal_set"] = float(mu)
            dlam = 2.0 * mu * (self.ocp.P @ x_end_fun)
        if self._nlp_psi_rows is not None:
            nu_val = lam_g[self._nlp_psi_rows]
            extra["nu"] = nu_val
            d_psi = terminal_costate(self.ocp, x_end_fun, nu_val) - 2.0 * self.ocp.P @ x_end_fun
            dlam = d_psi if dlam is None else dlam + d_psi
        return self._plan(
            coef,
            float(sol["f"]),
            SolveStatus.OPTIMAL,
            f"{note}IPOPT: {text}",
            start,
            dlam_end=dlam,
            extra=extra,
        )


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a`` itself, marked read-only (for arrays nothing else references); views taken
    from it afterwards can never be made writable."""
    a.flags.writeable = False
    return a


def _adjoint_with_terminal_increment(
    ocp: OCP, t: np.ndarray, x: np.ndarray, u: np.ndarray, dlam_end: np.ndarray | None
) -> np.ndarray:
    """Adjoint along ``(t, x, u)`` with ``lam(T) = 2 P x(T) + dlam_end``."""
    if dlam_end is None:
        return costates_by_adjoint(ocp, t, x, u, "linear")
    # lam is affine in the terminal value: lam = lam_0 + Phi_adj(t) dlam_end, with Phi_adj the
    # adjoint transition along the trajectory; integrate it with the extra terminal term.
    base = costates_by_adjoint(ocp, t, x, u, "linear")
    nx = ocp.model.nx
    model = ocp.model

    def rhs(s: float, v: np.ndarray) -> np.ndarray:
        xs = np.array([np.interp(s, t, col) for col in x.T])
        us = np.array([np.interp(s, t, col) for col in u.T])
        return -(model.linearize(xs, us)[0].T @ v)

    sol = solve_ivp(
        rhs,
        (t[-1], t[0]),
        np.asarray(dlam_end).reshape(nx),
        method="DOP853",
        t_eval=t[::-1],
        rtol=ADJOINT_RTOL,
        atol=ADJOINT_ATOL,
    )
    return base + sol.y.T[::-1]
