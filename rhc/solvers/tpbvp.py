"""Indirect methods: the Pontryagin two-point boundary value problem (SPEC section 2.3).

For ``min int_0^T (x'Qx + u'Ru) dt + x(T)'P x(T)`` subject to ``x' = f(x, u)``,
``x(0) = x0`` and an optional terminal equality ``psi(x(T)) = 0`` (``m`` rows), with
``H = x'Qx + u'Ru + lam'f`` the necessary conditions are::

    x'   =  f(x, u*),            x(0) = x0
    lam' = -H_x(x, u*, lam),     lam(T) = 2 P x(T) + psi_x(x(T))' nu
    u*   = argmin_u H = -(1/2) R^-1 f_u' lam     (f control-affine, no input box)
    psi(x(T)) = 0

``H_x`` and ``f_u`` come from CasADi automatic differentiation of the model. Two
solvers of the same conditions:

* :class:`ShootingTPBVPSolver` -- single or multiple shooting on the unknown
  ``lam(0)`` (and interior node values) and ``nu``: ``scipy.optimize.root`` with the
  exact Jacobian from the variational equations, ``solve_ivp`` (DOP853) integrations.
* :class:`CollocationTPBVPSolver` -- ``scipy.integrate.solve_bvp`` (4th-order Lobatto
  collocation with mesh refinement) with ``nu`` as unknown parameters and the analytic
  Jacobians of the right-hand side and the boundary conditions.

Both return :class:`~rhc.plan.Plan` with ``lam`` and ``multipliers["nu"]`` ``(m,)``, and
never raise on non-convergence.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.integrate import solve_bvp, solve_ivp
from scipy.optimize import root

from rhc.models import van_der_pol
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.settings import check_choice, check_int, check_positive

BLOWUP_NORM = 1e8
"""``|(x, lam)|`` above which a shooting integration is stopped as diverged."""


class _Pontryagin:
    """The canonical system ``y = (x, lam)`` and boundary conditions as CasADi functions."""

    def __init__(self, ocp: OCP, solver_name: str) -> None:
        if ocp.has_input_bounds:
            raise ValueError(
                f"{solver_name} handles unconstrained inputs only (u* = -R^-1 f_u' lam / 2 "
                f"is the minimiser of H only without a box); the OCP has u_lb={ocp.u_lb}, "
                f"u_ub={ocp.u_ub}. Use a direct method for input constraints"
            )
        if ocp.terminal_alpha is not None:
            raise ValueError(
                f"{solver_name} cannot impose the terminal inequality x'Px <= "
                f"{ocp.terminal_alpha}; use terminal_constraint (an equality) or a direct method"
            )
        model = ocp.model
        nx, nu = model.nx, model.nu
        x = ca.SX.sym("x", nx)
        lam = ca.SX.sym("lam", nx)
        u = ca.SX.sym("u", nu)
        f = model.f(x, u)
        f_u = ca.jacobian(f, u)
        if ca.depends_on(f_u, u):
            raise ValueError(
                f"{solver_name} needs a control-affine model (f_u independent of u); "
                f"{model.name!r} is not"
            )
        q, r, p = ca.DM(ocp.Q), ca.DM(ocp.R), ca.DM(ocp.P)
        u_star = -0.5 * ca.solve(r, ca.mtimes(f_u.T, lam))
        u_star = ca.substitute(u_star, u, ca.DM.zeros(nu))
        stage = ca.dot(x, ca.mtimes(q, x)) + ca.dot(u, ca.mtimes(r, u))
        ham = stage + ca.dot(lam, f)
        h_x = ca.substitute(ca.gradient(ham, x), u, u_star)
        f_star = ca.substitute(f, u, u_star)
        y = ca.vertcat(x, lam)
        ydot = ca.vertcat(f_star, -h_x)
        self.nx, self.nu = nx, nu
        self.canonical = ca.Function("canonical", [y], [ydot], ["y"], ["ydot"])
        dydot_dy = ca.jacobian(ydot, y)
        self.canonical_jac = ca.Function("canonical_jac", [y], [dydot_dy], ["y"], ["dydot_dy"])
        phi = ca.SX.sym("phi", 2 * nx, 2 * nx)
        self.variational = ca.Function(
            "variational",
            [ca.vertcat(y, ca.vec(phi))],
            [ca.vertcat(ydot, ca.vec(ca.mtimes(dydot_dy, phi)))],
            ["y_phi"],
            ["ydot_phidot"],
        )
        self.u_star = ca.Function("u_star", [y], [u_star], ["y"], ["u"])
        self.stage = ca.Function("stage_cost", [y], [ca.substitute(stage, u, u_star)], ["y"], ["L"])
        if ocp.terminal_constraint is not None:
            psi = ocp.terminal_constraint(x)
            if psi.size2() != 1:
                raise ValueError(f"terminal_constraint must return a column, got {psi.shape}")
        else:
            psi = ca.SX(0, 1)
        self.m = int(psi.size1())
        nu_mult = ca.SX.sym("nu", self.m)
        psi_x = ca.jacobian(psi, x)
        lam_res = lam - 2 * ca.mtimes(p, x) - ca.mtimes(psi_x.T, nu_mult)
        res = ca.vertcat(lam_res, psi)
        self.terminal = ca.Function(
            "terminal_residual",
            [y, nu_mult],
            [res, ca.jacobian(res, y), ca.jacobian(res, nu_mult)],
            ["yT", "nu"],
            ["res", "dres_dyT", "dres_dnu"],
        )
        self.ocp = ocp

    def rhs(self, _t: float, y: np.ndarray) -> np.ndarray:
        return np.asarray(self.canonical(y), dtype=float).reshape(-1)

    def rhs_batch(self, ys: np.ndarray) -> np.ndarray:
        """``ydot`` for ``ys`` ``(2nx, M)``; CasADi evaluates column by column."""
        return np.asarray(self.canonical(ys), dtype=float)

    def jac_batch(self, ys: np.ndarray) -> np.ndarray:
        """``d ydot / dy`` ``(2nx, 2nx, M)`` for ``ys`` ``(2nx, M)``."""
        n, m = ys.shape
        blocks = np.asarray(self.canonical_jac(ys), dtype=float)  # (n, n*M), horzcat
        return blocks.reshape(n, m, n).transpose(0, 2, 1)

    def plan(
        self,
        t: np.ndarray,
        ys: np.ndarray,
        cost: float,
        nu: np.ndarray,
        status: SolveStatus,
        message: str,
        solve_time: float,
        solver: str,
    ) -> Plan:
        """A plan from ``ys`` ``(K, 2nx)`` on ``t`` ``(K,)``."""
        nx = self.nx
        u = np.asarray(self.u_star(ys.T), dtype=float).reshape(self.nu, -1).T
        return Plan(
            t=t,
            x=ys[:, :nx],
            u=u,
            lam=ys[:, nx:],
            cost=cost,
            status=status,
            message=message,
            solve_time=solve_time,
            solver=solver,
            u_interp="linear",
            multipliers={"nu": np.array(nu, dtype=float)},
        )

    def warm_guess(self, warm_start: Plan | None) -> tuple[Plan | None, np.ndarray]:
        """The usable part of a warm start: the plan (if it has costates) and ``nu``."""
        nu = np.zeros(self.m)
        if warm_start is None or warm_start.lam is None:
            return None, nu
        if warm_start.multipliers and "nu" in warm_start.multipliers:
            cand = np.asarray(warm_start.multipliers["nu"], dtype=float).reshape(-1)
            if cand.shape == (self.m,):
                nu = cand
        return warm_start, nu


TPBVP_MAX_GRID = 100_001
"""Largest point count of any TPBVP grid setting (``n_output``, ``n_nodes``, ``max_nodes``,
``n_segments``): each point holds a ``2 nx`` state-costate vector and its Jacobian blocks."""


@dataclass(frozen=True)
class ShootingSettings:
    """Settings of :class:`ShootingTPBVPSolver`.

    Attributes:
        n_segments: Shooting segments on ``[0, T]``; 1 is single shooting. The default
            is multiple shooting: the canonical system of the Van der Pol example is
            unstable enough that single shooting from ``lam(0) = 0`` escapes to infinity
            within 5 s (single shooting converges from a warm start).
        rtol: Relative tolerance of the ``solve_ivp`` integrations.
        atol: Absolute tolerance of the integrations.
        root_method: ``scipy.optimize.root`` method, ``"hybr"`` or ``"lm"``.
        max_fev: Limit on residual evaluations of the root finder.
        xtol: Relative step tolerance of the root finder.
        residual_tol: Largest residual entry accepted as converged.
        n_output: Points of the returned plan's uniform time grid.
    """

    n_segments: int = 5
    rtol: float = 1e-10
    atol: float = 1e-12
    root_method: str = "hybr"
    max_fev: int = 200
    xtol: float = 1e-12
    residual_tol: float = 1e-8
    n_output: int = 201

    def __post_init__(self) -> None:
        check_int(self, "n_segments", 1, TPBVP_MAX_GRID)
        check_int(self, "max_fev", 1, 10**7)
        check_int(self, "n_output", 2, TPBVP_MAX_GRID)
        for name in ("rtol", "atol", "xtol", "residual_tol"):
            check_positive(self, name)
        check_choice(self, "root_method", ("hybr", "lm"))


class _Diverged(RuntimeError):
    """A shooting integration left the region where it can be trusted."""


class ShootingTPBVPSolver:
    """Single / multiple shooting on the Pontryagin conditions.

    Unknowns: ``lam(0)`` ``(nx,)``, the node values ``y_i = (x, lam)`` at the interior
    segment boundaries ``(n_segments - 1, 2nx)`` and ``nu`` ``(m,)``. Residuals:
    continuity at the nodes and the terminal conditions. The Jacobian is exact: each
    segment integrates its state transition matrix alongside (variational equations).
    """

    name = "tpbvp_shooting"

    def __init__(self, ocp: OCP, settings: ShootingSettings | None = None) -> None:
        self.settings = ShootingSettings() if settings is None else settings
        if not isinstance(self.settings, ShootingSettings):
            raise TypeError(f"settings must be ShootingSettings, got {type(settings).__name__}")
        self.ocp = ocp
        self._pmp = _Pontryagin(ocp, self.name)
        self._nodes = np.linspace(0.0, ocp.horizon, self.settings.n_segments + 1)

    def _flow(self, y0: np.ndarray, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """``y(t1)`` and ``dy(t1)/dy(t0)`` from ``y(t0) = y0``.

        A trajectory that grows beyond :data:`BLOWUP_NORM` is stopped there and its
        (large, finite) end value returned, so the root finder sees a large residual
        and shortens its step instead of failing; non-finite values raise.
        """
        n = y0.size
        var_rhs = self._pmp.variational

        def rhs(_t: float, z: np.ndarray) -> np.ndarray:
            return np.asarray(var_rhs(z), dtype=float).reshape(-1)

        def blowup(_t: float, z: np.ndarray) -> float:
            return BLOWUP_NORM - float(np.max(np.abs(z[:n])))

        blowup.terminal = True  # type: ignore[attr-defined]
        z0 = np.concatenate([y0, np.eye(n).reshape(-1, order="F")])
        with np.errstate(all="ignore"):
            sol = solve_ivp(
                rhs,
                (t0, t1),
                z0,
                method="DOP853",
                rtol=self.settings.rtol,
                atol=self.settings.atol,
                events=blowup,
            )
        zt = sol.y[:, -1]
        if sol.status < 0 or not np.all(np.isfinite(zt)):
            raise _Diverged(
                f"integration diverged on [{t0:g}, {t1:g}] s near t = {sol.t[-1]:.4g} s "
                f"({sol.message})"
            )
        return zt[:n], zt[n:].reshape(n, n, order="F")

    def _split(self, z: np.ndarray, x0: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        nx, m = self._pmp.nx, self._pmp.m
        ys = [np.concatenate([x0, z[:nx]])]
        rest = z[nx : z.size - m]
        ys += list(rest.reshape(-1, 2 * nx))
        return ys, z[z.size - m :]

    def _residual(self, z: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nx, m = self._pmp.nx, self._pmp.m
        n = 2 * nx
        ys, nu = self._split(z, x0)
        nseg = len(ys)
        nz = z.size
        res = np.zeros(nz)
        jac = np.zeros((nz, nz))
        # column offset of each node's unknowns: node 0 owns only lam(0)
        col = [0] + [nx + n * (i - 1) for i in range(1, nseg)]
        for i in range(nseg):
            y_end, phi = self._flow(ys[i], self._nodes[i], self._nodes[i + 1])
            dcols = phi[:, nx:] if i == 0 else phi  # d y_end / d unknowns of node i
            width = dcols.shape[1]
            if i < nseg - 1:
                rows = slice(n * i, n * (i + 1))
                res[rows] = y_end - ys[i + 1]
                jac[rows, col[i] : col[i] + width] = dcols
                jac[rows, col[i + 1] : col[i + 1] + n] = -np.eye(n)
            else:
                rows = slice(n * i, nz)
                r_t, dr_dy, dr_dnu = self._pmp.terminal(y_end, nu)
                res[rows] = np.asarray(r_t, dtype=float).reshape(-1)
                jac[rows, col[i] : col[i] + width] = np.asarray(dr_dy, dtype=float) @ dcols
                if m:
                    jac[rows, nz - m :] = np.asarray(dr_dnu, dtype=float)
        return res, jac

    def _initial_unknowns(self, x0: np.ndarray, warm_start: Plan | None) -> np.ndarray:
        nx = self._pmp.nx
        warm, nu = self._pmp.warm_guess(warm_start)
        horizon = self.ocp.horizon
        if warm is not None:

            def at(t: float) -> np.ndarray:
                s = t * warm.horizon / horizon
                return np.concatenate([warm.x_at(s), warm.lam_at(s)])
        else:

            def at(t: float) -> np.ndarray:
                return np.concatenate([x0, np.zeros(nx)])

        parts = [at(0.0)[nx:]] + [at(t) for t in self._nodes[1:-1]] + [nu]
        return np.concatenate(parts)

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)``; ``warm_start`` with costates seeds ``lam(0)``, ``nu``."""
        start = time.perf_counter()
        pmp, s = self._pmp, self.settings
        horizon = self.ocp.horizon
        try:
            x0 = np.asarray(x0, dtype=float).reshape(pmp.nx)
            z0 = self._initial_unknowns(x0, warm_start)
            options = (
                {"maxfev": s.max_fev, "xtol": s.xtol}
                if s.root_method == "hybr"
                else {"maxiter": s.max_fev, "xtol": s.xtol, "ftol": 1e-14}
            )
            sol = root(
                self._residual, z0, args=(x0,), jac=True, method=s.root_method, options=options
            )
            ys, nu = self._split(sol.x, x0)
            resid = float(np.max(np.abs(self._residual(sol.x, x0)[0])))
        except (_Diverged, np.linalg.LinAlgError, ValueError, RuntimeError) as exc:
            return failed_plan(
                pmp.nx,
                pmp.nu,
                horizon,
                self.name,
                f"shooting failed: {exc}",
                time.perf_counter() - start,
            )
        nfev = int(getattr(sol, "nfev", 0))
        if resid <= s.residual_tol:
            status = SolveStatus.OPTIMAL
        elif nfev >= s.max_fev:
            status = SolveStatus.MAX_ITER
        else:
            status = SolveStatus.FAILED
        message = (
            f"root ({s.root_method}): {sol.message.strip()}; max residual {resid:.3g}, "
            f"{nfev} evaluations, {s.n_segments} segment(s)"
        )
        try:
            t, y_grid, cost = self._dense(ys)
        except _Diverged as exc:
            return failed_plan(
                pmp.nx,
                pmp.nu,
                horizon,
                self.name,
                f"{message}; last iterate: {exc}",
                time.perf_counter() - start,
                status=status,
            )
        return pmp.plan(
            t, y_grid, cost, nu, status, message, time.perf_counter() - start, self.name
        )

    def _dense(self, ys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
        """Integrate the converged segments with the running cost; sample a uniform grid."""
        pmp, s = self._pmp, self.settings
        n = 2 * pmp.nx
        t = np.linspace(0.0, self.ocp.horizon, s.n_output)
        y_grid = np.empty((t.size, n))
        cost = 0.0
        for i, y0 in enumerate(ys):
            t0, t1 = self._nodes[i], self._nodes[i + 1]

            def rhs(_t: float, z: np.ndarray) -> np.ndarray:
                return np.concatenate([pmp.rhs(_t, z[:n]), [float(pmp.stage(z[:n]))]])

            with np.errstate(all="ignore"):
                sol = solve_ivp(
                    rhs,
                    (t0, t1),
                    np.concatenate([y0, [0.0]]),
                    method="DOP853",
                    rtol=s.rtol,
                    atol=s.atol,
                    dense_output=True,
                )
            if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
                raise _Diverged(f"final integration failed on [{t0:g}, {t1:g}] s: {sol.message}")
            last = i == len(ys) - 1
            mask = (t >= t0) & ((t <= t1) if last else (t < t1))
            y_grid[mask] = sol.sol(t[mask]).T[:, :n]
            cost += float(sol.y[n, -1])
            if last:
                x_t = sol.y[: pmp.nx, -1]
                y_grid[-1] = sol.y[:n, -1]
        cost += float(x_t @ self.ocp.P @ x_t)
        return t, y_grid, cost


@dataclass(frozen=True)
class CollocationSettings:
    """Settings of :class:`CollocationTPBVPSolver` (``scipy.integrate.solve_bvp``).

    Attributes:
        n_nodes: Points of the initial uniform mesh.
        tol: ``solve_bvp`` tolerance on the relative collocation residual.
        bc_tol: Tolerance on the boundary-condition residual.
        max_nodes: Mesh size at which ``solve_bvp`` gives up.
        n_output: Points of the returned plan's uniform time grid.
        n_gauss: Gauss-Legendre points per mesh interval for the cost integral.
    """

    n_nodes: int = 51
    tol: float = 1e-8
    bc_tol: float = 1e-10
    max_nodes: int = 20000
    n_output: int = 201
    n_gauss: int = 5

    def __post_init__(self) -> None:
        check_int(self, "n_nodes", 2, TPBVP_MAX_GRID)
        check_int(self, "max_nodes", 2, TPBVP_MAX_GRID)
        check_int(self, "n_output", 2, TPBVP_MAX_GRID)
        check_int(self, "n_gauss", 1, 64)
        check_positive(self, "tol")
        check_positive(self, "bc_tol")


class CollocationTPBVPSolver:
    """The Pontryagin conditions by ``solve_bvp``, ``nu`` as the unknown parameters."""

    name = "tpbvp_collocation"

    def __init__(self, ocp: OCP, settings: CollocationSettings | None = None) -> None:
        self.settings = CollocationSettings() if settings is None else settings
        if not isinstance(self.settings, CollocationSettings):
            raise TypeError(f"settings must be CollocationSettings, got {type(settings).__name__}")
        self.ocp = ocp
        self._pmp = _Pontryagin(ocp, self.name)

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)``; a warm start with costates gives the initial mesh."""
        start = time.perf_counter()
        pmp, s = self._pmp, self.settings
        nx, m, n = pmp.nx, pmp.m, 2 * pmp.nx
        horizon = self.ocp.horizon
        try:
            x0 = np.asarray(x0, dtype=float).reshape(nx)
            warm, nu0 = pmp.warm_guess(warm_start)
            mesh = np.linspace(0.0, horizon, s.n_nodes)
            if warm is not None:
                scaled = mesh * warm.horizon / horizon
                guess = np.array([np.concatenate([warm.x_at(t), warm.lam_at(t)]) for t in scaled])
                guess[0, :nx] = x0
            else:
                guess = np.tile(np.concatenate([x0, np.zeros(nx)]), (mesh.size, 1))

            def fun(_t, y, _p=None):
                return pmp.rhs_batch(y)

            def fun_jac(_t, y, _p=None):
                jac = pmp.jac_batch(y)
                if m:
                    return jac, np.zeros((n, m, y.shape[1]))
                return jac

            def bc(ya, yb, p=None):
                r_t = pmp.terminal(yb, np.zeros(0) if p is None else p)[0]
                return np.concatenate([ya[:nx] - x0, np.asarray(r_t, dtype=float).reshape(-1)])

            def bc_jac(ya, yb, p=None):
                _, dr_dy, dr_dnu = pmp.terminal(yb, np.zeros(0) if p is None else p)
                dya = np.zeros((n + m, n))
                dya[:nx, :nx] = np.eye(nx)
                dyb = np.zeros((n + m, n))
                dyb[nx:] = np.asarray(dr_dy, dtype=float)
                if m:
                    dp = np.zeros((n + m, m))
                    dp[nx:] = np.asarray(dr_dnu, dtype=float)
                    return dya, dyb, dp
                return dya, dyb

            with np.errstate(all="ignore"):
                sol = solve_bvp(
                    fun,
                    bc,
                    mesh,
                    guess.T,
                    p=nu0 if m else None,
                    fun_jac=fun_jac,
                    bc_jac=bc_jac,
                    tol=s.tol,
                    bc_tol=s.bc_tol,
                    max_nodes=s.max_nodes,
                )
            nu = sol.p if m else np.zeros(0)
            t = np.linspace(0.0, horizon, s.n_output)
            y_grid = sol.sol(t).T
            cost = self._cost(sol)
        except (np.linalg.LinAlgError, ValueError, RuntimeError) as exc:
            return failed_plan(
                nx,
                pmp.nu,
                horizon,
                self.name,
                f"collocation failed: {exc}",
                time.perf_counter() - start,
            )
        finite = np.all(np.isfinite(y_grid)) and np.isfinite(cost)
        if sol.status == 0 and finite:
            status = SolveStatus.OPTIMAL
        elif sol.status == 1:
            status = SolveStatus.MAX_ITER
        else:
            status = SolveStatus.FAILED
        message = (
            f"solve_bvp status {sol.status}: {sol.message}; {sol.x.size} mesh nodes, "
            f"max relative residual {float(np.max(sol.rms_residuals)):.3g}"
        )
        if not finite:
            message += "; non-finite solution"
        return pmp.plan(
            t, y_grid, cost, nu, status, message, time.perf_counter() - start, self.name
        )

    def _cost(self, sol) -> float:
        """Running cost by Gauss-Legendre on every mesh interval of the C1 interpolant."""
        pmp = self._pmp
        g, w = np.polynomial.legendre.leggauss(self.settings.n_gauss)
        a, b = sol.x[:-1], sol.x[1:]
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        tq = (mid[:, None] + half[:, None] * g[None, :]).reshape(-1)
        lq = np.asarray(pmp.stage(sol.sol(tq)), dtype=float).reshape(-1)
        running = float(np.sum((half[:, None] * w[None, :]).reshape(-1) * lq))
        x_t = sol.y[: pmp.nx, -1]
        return running + float(x_t @ self.ocp.P @ x_t)


def van_der_pol_problem(horizon: float = 5.0) -> OCP:
    """The reference problem of the indirect solvers.

    ``x1' = x2, x2' = -x1 + (1 - x1^2) x2 + u``, ``J = 1/2 int_0^T (x1^2 + x2^2 + u^2) dt``
    (so ``Q = I/2``, ``R = 1/2``, ``P = 0`` in this project's convention without the 1/2),
    terminal constraint ``psi(x) = x2 - x1 - 1 = 0`` at ``T`` (default 5 s); solve it from
    ``x0 = [1, 0]``. Then ``u = -lam2`` and ``lam(T) = nu [-1, 1]``.
    """
    x = ca.SX.sym("x", 2)
    psi = ca.Function("psi", [x], [x[1] - x[0] - 1.0], ["x"], ["psi"])
    return OCP(
        model=van_der_pol(),
        horizon=horizon,
        Q=0.5 * np.eye(2),
        R=0.5 * np.eye(1),
        P=np.zeros((2, 2)),
        terminal_constraint=psi,
    )
