"""Direct transcription with CasADi + IPOPT, for any nominal model.

The horizon ``[0, T]`` is split into ``N`` equal intervals; the input is piecewise constant
(``u_interp="zoh"``). Two transcriptions:

* ``"multiple_shooting"``: node states ``X_k`` and inputs ``U_k``; each interval is integrated
  by ``rk4_substeps`` fixed RK4 steps, the stage cost integrated alongside as an extra state;
  continuity ``X_{k+1} = F(X_k, U_k)``.
* ``"collocation"``: Legendre-Gauss-Radau collocation of degree ``collocation_degree`` on each
  interval (states polynomial, input constant), cost by the collocation quadrature;
  continuity of the polynomial's end value with the next node.

Constraints: ``X_0 = x0`` (a parameter, so the NLP is built once), input box, terminal set
``X_N'P X_N <= alpha``, terminal equality ``psi(X_N) = 0`` (its multiplier is reported as
``Plan.multipliers["nu"]``, convention ``lam(T) = 2 P x(T) + psi_x' nu``).

Costates: with IPOPT's Lagrangian ``f + lam_g' g``, the multiplier ``mu_k`` of the continuity
constraint ending at node ``k`` (and of ``X_0 = x0`` for ``k = 0``) is ``-dJ*/dX_k``, so
``lam(t_k) = -mu_k`` (no interval-length scaling, because the constraints are written as
differences of states).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.base import checked_initial_state
from rhc.solvers.ipopt_common import ipopt_options, ipopt_status
from rhc.solvers.settings import check_choice, check_int, check_positive

METHODS = ("multiple_shooting", "collocation")
"""Available transcriptions."""


def _radau_coefficients(degree: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Radau collocation points ``tau (d+1,)`` (with 0), derivative matrix ``C (d+1, d+1)``,
    end-value weights ``D (d+1,)`` and quadrature weights ``B (d+1,)`` on ``[0, 1]``."""
    tau = np.append(0.0, ca.collocation_points(degree, "radau"))
    c_mat = np.zeros((degree + 1, degree + 1))
    d_vec = np.zeros(degree + 1)
    b_vec = np.zeros(degree + 1)
    for j in range(degree + 1):
        p = np.poly1d([1.0])
        for r in range(degree + 1):
            if r != j:
                p *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        d_vec[j] = p(1.0)
        dp = np.polyder(p)
        for r in range(degree + 1):
            c_mat[j, r] = dp(tau[r])
        b_vec[j] = np.polyint(p)(1.0)
    return tau, c_mat, d_vec, b_vec


TRANSCRIPTION_MAX_INTERVALS = 10_000
"""Largest ``n_intervals``: the NLP has ``(nx + nu) N`` variables (times the collocation
degree), built symbolically once."""


@dataclass(frozen=True)
class TranscriptionSettings:
    """Settings of ``"transcription"`` (:class:`DirectTranscriptionSolver`)."""

    n_intervals: int = 50
    """Control intervals ``N`` (piecewise-constant input), 1..TRANSCRIPTION_MAX_INTERVALS."""
    method: str = "multiple_shooting"
    """``"multiple_shooting"`` (RK4) or ``"collocation"`` (Radau)."""
    rk4_substeps: int = 4
    """RK4 steps per interval (multiple shooting), 1..1000."""
    collocation_degree: int = 3
    """Radau polynomial degree (collocation), 1..9."""
    max_iter: int = 500
    """IPOPT iteration limit."""
    tol: float = 1e-9
    """IPOPT convergence tolerance (> 0)."""

    def __post_init__(self) -> None:
        check_int(self, "n_intervals", 1, TRANSCRIPTION_MAX_INTERVALS)
        check_int(self, "rk4_substeps", 1, 1000)
        check_int(self, "collocation_degree", 1, 9)
        check_int(self, "max_iter", 1, 10**6)
        check_positive(self, "tol")
        check_choice(self, "method", METHODS)


class DirectTranscriptionSolver:
    """CasADi + IPOPT direct method (multiple shooting or Radau collocation).

    Args:
        ocp: Any problem (model, box, terminal set, terminal equality).
        settings: :class:`TranscriptionSettings` (None: the defaults).
    """

    name = "transcription"

    def __init__(self, ocp: OCP, settings: TranscriptionSettings | None = None) -> None:
        settings = TranscriptionSettings() if settings is None else settings
        if not isinstance(settings, TranscriptionSettings):
            raise TypeError(
                f"settings must be TranscriptionSettings, got {type(settings).__name__}"
            )
        self.settings = settings
        self.ocp = ocp
        self.n_intervals = settings.n_intervals
        self.method = settings.method
        self.rk4_substeps = settings.rk4_substeps
        self.collocation_degree = settings.collocation_degree
        self.t_grid = np.linspace(0.0, ocp.horizon, self.n_intervals + 1)
        self._build(settings.max_iter, settings.tol)

    # ------------------------------------------------------------------ construction
    def _stage(self) -> ca.Function:
        nx, nu = self.ocp.model.nx, self.ocp.model.nu
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        q, r = ca.DM(self.ocp.Q), ca.DM(self.ocp.R)
        return ca.Function("stage", [x, u], [ca.bilin(q, x, x) + ca.bilin(r, u, u)])

    def _shooting_step(self) -> ca.Function:
        """``(x, u) -> (x_next, cost)`` by ``rk4_substeps`` RK4 steps over one interval."""
        model, nx, nu = self.ocp.model, self.ocp.model.nx, self.ocp.model.nu
        x0, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        stage = self._stage()
        h = self.ocp.horizon / self.n_intervals / self.rk4_substeps

        def aug(xx: ca.SX) -> ca.SX:
            return ca.vertcat(model.f(xx[:nx], u), stage(xx[:nx], u))

        xa = ca.vertcat(x0, 0)
        for _ in range(self.rk4_substeps):
            k1 = aug(xa)
            k2 = aug(xa + 0.5 * h * k1)
            k3 = aug(xa + 0.5 * h * k2)
            k4 = aug(xa + h * k3)
            xa = xa + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("shoot", [x0, u], [xa[:nx], xa[nx]], ["x", "u"], ["xf", "cost"])

    def _build(self, max_iter: int, tol: float) -> None:
        ocp = self.ocp
        model, nx, nu, n = ocp.model, ocp.model.nx, ocp.model.nu, self.n_intervals
        p = ca.MX.sym("x0", nx)
        xs = [ca.MX.sym(f"X_{k}", nx) for k in range(n + 1)]
        us = [ca.MX.sym(f"U_{k}", nu) for k in range(n)]
        w, g, lbg, ubg = [], [xs[0] - p], [np.zeros(nx)], [np.zeros(nx)]
        lbw, ubw = [], []
        lb, ub = ocp.lower_bound(), ocp.upper_bound()
        self._x_idx, self._u_idx, self._cont_rows = [], [], [np.arange(nx)]
        cost: ca.MX = ca.MX(0)
        offset_w, offset_g = 0, nx

        def add_w(v: ca.MX, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
            nonlocal offset_w
            w.append(v)
            lbw.append(lo)
            ubw.append(hi)
            idx = np.arange(offset_w, offset_w + v.shape[0])
            offset_w += v.shape[0]
            return idx

        def add_g(expr: ca.MX, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
            nonlocal offset_g
            g.append(expr)
            lbg.append(lo)
            ubg.append(hi)
            idx = np.arange(offset_g, offset_g + expr.shape[0])
            offset_g += expr.shape[0]
            return idx

        inf = np.full(nx, np.inf)
        self._x_idx.append(add_w(xs[0], -inf, inf))
        if self.method == "multiple_shooting":
            step = self._shooting_step()
            for k in range(n):
                self._u_idx.append(add_w(us[k], lb, ub))
                self._x_idx.append(add_w(xs[k + 1], -inf, inf))
                xf, ck = step(xs[k], us[k])
                cost = cost + ck
                self._cont_rows.append(add_g(xs[k + 1] - xf, np.zeros(nx), np.zeros(nx)))
        else:
            d = self.collocation_degree
            _, c_mat, d_vec, b_vec = _radau_coefficients(d)
            h = ocp.horizon / n
            stage = self._stage()
            self._colloc_idx = []
            for k in range(n):
                self._u_idx.append(add_w(us[k], lb, ub))
                xc = [ca.MX.sym(f"Xc_{k}_{j}", nx) for j in range(1, d + 1)]
                self._colloc_idx.append([add_w(v, -inf, inf) for v in xc])
                pts = [xs[k], *xc]
                x_end = d_vec[0] * xs[k]
                for j in range(1, d + 1):
                    xp = sum(c_mat[r, j] * pts[r] for r in range(d + 1))
                    add_g(h * model.f(pts[j], us[k]) - xp, np.zeros(nx), np.zeros(nx))
                    x_end = x_end + d_vec[j] * pts[j]
                    cost = cost + b_vec[j] * h * stage(pts[j], us[k])
                self._x_idx.append(add_w(xs[k + 1], -inf, inf))
                self._cont_rows.append(add_g(xs[k + 1] - x_end, np.zeros(nx), np.zeros(nx)))
        x_n = xs[-1]
        cost = cost + ca.bilin(ca.DM(ocp.P), x_n, x_n)
        self._alpha_row = None
        if ocp.terminal_alpha is not None:
            self._alpha_row = add_g(
                ca.bilin(ca.DM(ocp.P), x_n, x_n),
                np.array([-np.inf]),
                np.array([float(ocp.terminal_alpha)]),
            )[0]
        self._psi_rows = None
        if ocp.terminal_constraint is not None:
            psi = ocp.terminal_constraint(x_n)
            m = psi.shape[0]
            self._psi_rows = add_g(psi, np.zeros(m), np.zeros(m))
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol(
            f"{self.name}_{self.method}", "ipopt", nlp, ipopt_options(max_iter, tol)
        )
        self._lbw = np.concatenate(lbw)
        self._ubw = np.concatenate(ubw)
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        self._n_w = offset_w
        del model

    # ------------------------------------------------------------------ solve
    def _initial_guess(self, x0: np.ndarray, warm_start: Plan | None) -> np.ndarray:
        """Primal guess: the previous plan sampled on this grid, else ``x0`` held, ``u = 0``."""
        w0 = np.zeros(self._n_w)
        guess = warm_start if warm_start is not None and np.all(np.isfinite(warm_start.x)) else None
        lb, ub = self.ocp.lower_bound(), self.ocp.upper_bound()
        for k, idx in enumerate(self._x_idx):
            w0[idx] = guess.x_at(self.t_grid[k]) if guess is not None else x0
        h = self.ocp.horizon / self.n_intervals
        for k, idx in enumerate(self._u_idx):
            u = guess.u_at(self.t_grid[k] + 0.5 * h) if guess is not None else np.zeros(idx.size)
            w0[idx] = np.clip(u, lb, ub)
        if self.method == "collocation":
            tau = _radau_coefficients(self.collocation_degree)[0]
            for k, group in enumerate(self._colloc_idx):
                for j, idx in enumerate(group, start=1):
                    tk = self.t_grid[k] + tau[j] * h
                    w0[idx] = guess.x_at(tk) if guess is not None else x0
        return w0

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        """Solve from ``x0`` ``(nx,)``; ``warm_start`` is a previous plan (any solver)."""
        nx, nu = self.ocp.model.nx, self.ocp.model.nu
        start = time.perf_counter()
        x0, failure = checked_initial_state(x0, self.ocp, self.name, start)
        if failure is not None:
            return failure
        try:
            sol = self._solver(
                x0=self._initial_guess(x0, warm_start),
                p=x0,
                lbx=self._lbw,
                ubx=self._ubw,
                lbg=self._lbg,
                ubg=self._ubg,
            )
            status, text = ipopt_status(self._solver.stats())
        except Exception as exc:  # a solve never raises: report the cause
            return failed_plan(
                nx,
                nu,
                self.ocp.horizon,
                self.name,
                f"{type(exc).__name__}: {exc}",
                time.perf_counter() - start,
            )
        label = f"IPOPT ({self.method}): {text}"
        if status is not SolveStatus.OPTIMAL:
            return failed_plan(
                nx,
                nu,
                self.ocp.horizon,
                self.name,
                label,
                time.perf_counter() - start,
                status=status,
            )
        w = np.asarray(sol["x"], dtype=float).reshape(-1)
        lam_g = np.asarray(sol["lam_g"], dtype=float).reshape(-1)
        x = np.stack([w[idx] for idx in self._x_idx])
        u_int = np.stack([w[idx] for idx in self._u_idx])
        u = np.vstack([u_int, u_int[-1:]])
        lam = -np.stack([lam_g[rows] for rows in self._cont_rows])
        mult: dict = {}
        if self._psi_rows is not None:
            mult["nu"] = lam_g[self._psi_rows].copy()
        if self._alpha_row is not None:
            mult["terminal_set"] = float(lam_g[self._alpha_row])
        return Plan(
            t=self.t_grid,
            x=x,
            u=u,
            lam=lam,
            cost=float(sol["f"]),
            status=status,
            message=label,
            solve_time=time.perf_counter() - start,
            solver=self.name,
            u_interp="zoh",
            multipliers=mult or None,
        )
