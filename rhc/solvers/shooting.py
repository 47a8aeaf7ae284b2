"""The multiple-shooting discretisation shared by the nonlinear MPC solvers.

One :class:`ShootingNLP` turns an :class:`~rhc.ocp.OCP` into the finite-dimensional problem that
:mod:`rhc.solvers.nmpc` (IPOPT, advanced step) and :mod:`rhc.solvers.rti` (real-time iteration)
all solve, so that "converged", "iterated" and "corrected" are statements about one NLP:

* ``N`` equal intervals of ``h = T / N``, the input held on each (``u_interp = "zoh"``);
* ``X_{k+1} = F(X_k, U_k, t_k)``: ``rk4_substeps`` RK4 steps of the model, the stage cost
  ``(x - x_r)'Q(x - x_r) + (u - u_r)'R(u - u_r)`` integrated alongside as an extra state
  (``x_r = 0, u_r = 0`` without a reference; ``t_k = t0 + k h`` absolute time). Without a
  reference this is exactly the ``"transcription"`` solver's multiple shooting;
* terminal cost ``(X_N - x_r(t0 + T))'P(X_N - x_r(t0 + T))``;
* the input box on every ``U_k``;
* the OCP's linear constraints ``G [x; u] <= g`` at both ends of every interval with that
  interval's input: rows without a state part at ``(., U_k)``, rows without an input part at
  every ``X_j``, ``j >= 1``, the mixed rows at ``(X_k, U_k)`` for ``k >= 1`` and at
  ``(X_{k+1}, U_k)`` for every ``k`` (never at the measured ``X_0``, which no input can
  change; each row once per node, so that active rows stay linearly independent). Where a
  row's value is affine in time on an interval (a wheel speed of the dynamic unicycle: ``v``
  and ``w`` are affine under a held force and torque; any input-only row) this holds it
  exactly between the nodes too.

Variables ``w = [X_0; ...; X_N; U_0; ...; U_{N-1}]`` (``(N + 1) nx + N nu``), parameters
``p = [x0; t0]``. Constraint rows ``c(w, p)``: ``X_0 - x0`` (``nx``), the ``N nx`` continuity
rows ``X_{k+1} - F(X_k, U_k, t_k)``, then the linear rows (upper bound ``g``), then the
terminal set ``X_N'P X_N <= alpha`` and the terminal equality ``psi(X_N) = 0`` when the OCP has
them.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from rhc.ocp import OCP
from rhc.plan import Plan

SHOOTING_MAX_INTERVALS = 2000
"""Largest ``n_intervals`` of the shooting solvers (the NLP and its derivatives are built as
one CasADi expression graph)."""


@dataclass(frozen=True)
class RowPlacement:
    """Where one copy of the linear rows is imposed.

    Attributes:
        rows: Indices into ``OCP.G`` (``(r,)``).
        x_node: Index of the state node ``X_j``.
        u_node: Index of the input ``U_k``.
    """

    rows: np.ndarray
    x_node: int
    u_node: int


def row_placements(ocp: OCP, n: int) -> list[RowPlacement]:
    """The placements of ``G [x; u] <= g`` on ``N = n`` intervals, see the module docstring."""
    if not ocp.has_linear_constraints:
        return []
    g_mat = ocp.G
    assert g_mat is not None  # has_linear_constraints
    nx = ocp.model.nx
    has_x = np.any(g_mat[:, :nx] != 0.0, axis=1)
    has_u = np.any(g_mat[:, nx:] != 0.0, axis=1)
    u_rows = np.flatnonzero(~has_x)
    x_rows = np.flatnonzero(has_x & ~has_u)
    mixed = np.flatnonzero(has_x & has_u)
    out: list[RowPlacement] = []
    for k in range(n):
        if u_rows.size:
            out.append(RowPlacement(u_rows, k, k))
        if x_rows.size:  # one copy per state node: the input part is zero
            out.append(RowPlacement(x_rows, k + 1, k))
        if mixed.size:
            if k >= 1:
                out.append(RowPlacement(mixed, k, k))
            out.append(RowPlacement(mixed, k + 1, k))
    return out


def sample_plan(plan: Plan, tx: np.ndarray, tu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Plan.x_at`` at every ``tx`` and ``Plan.u_at`` at every ``tu`` (s, plan time), as
    ``(len(tx), nx)`` and ``(len(tu), nu)``: times clamped to the plan, states interpolated
    linearly, inputs by the plan's own rule (zero-order hold or linear)."""
    t, x, u = plan.t, plan.x, plan.u
    tx = np.clip(tx, t[0], t[-1])
    tu = np.clip(tu, t[0], t[-1])
    xs = np.column_stack([np.interp(tx, t, col) for col in x.T])
    if plan.u_interp == "zoh":
        i = np.clip(np.searchsorted(t, tu, side="right") - 1, 0, len(t) - 1)
        us = np.array(u[i], dtype=float)
    else:
        us = np.column_stack([np.interp(tu, t, col) for col in u.T])
    return xs, us


class ShootingNLP:
    """The multiple-shooting NLP of one OCP (see the module docstring).

    Args:
        ocp: The problem.
        n_intervals: ``N`` (1..SHOOTING_MAX_INTERVALS).
        rk4_substeps: RK4 steps per interval (1..1000).

    Attributes:
        step: CasADi ``(x (nx,), u (nu,), t) -> (x_next (nx,), cost)`` over one interval from
            absolute time ``t``.
        t_grid: Node times ``(N + 1,)`` relative to the plan start, in s.
        placements: The copies of the linear rows (:func:`row_placements`).
        w, p: The SX variables ``(n_w,)`` and parameters ``(nx + 1,)``.
        cost, constraints: SX objective and constraint rows ``c(w, p)``.
        lbc, ubc: Bounds ``(n_c,)`` of the constraint rows.
        lbw, ubw: Bounds ``(n_w,)`` of the variables (the input box).
    """

    def __init__(self, ocp: OCP, n_intervals: int, rk4_substeps: int) -> None:
        for label, val, high in (
            ("n_intervals", n_intervals, SHOOTING_MAX_INTERVALS),
            ("rk4_substeps", rk4_substeps, 1000),
        ):
            if not isinstance(val, int) or isinstance(val, bool) or not 1 <= val <= high:
                raise ValueError(f"{label} must be an int in [1, {high}], got {val!r}")
        self.ocp = ocp
        self.n = n_intervals
        self.substeps = rk4_substeps
        self.nx, self.nu = ocp.model.nx, ocp.model.nu
        self.t_grid = np.linspace(0.0, ocp.horizon, n_intervals + 1)
        self.interval = ocp.horizon / n_intervals
        self.step = self._step()
        self.placements = row_placements(ocp, n_intervals)
        self._build()

    def reference_at(self, t: ca.SX | float) -> tuple[ca.SX, ca.SX]:
        """``(x_r(t), u_r(t))`` as SX (zeros without a reference)."""
        if self.ocp.reference is None:
            return ca.SX.zeros(self.nx), ca.SX.zeros(self.nu)
        xr, ur = self.ocp.reference.fn(t)
        return ca.SX(xr), ca.SX(ur)

    def _step(self) -> ca.Function:
        nx, nu, model = self.nx, self.nu, self.ocp.model
        x0, u, t = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("t")
        q, r = ca.DM(self.ocp.Q), ca.DM(self.ocp.R)
        h = self.interval / self.substeps

        def aug(xx: ca.SX, tt: ca.SX) -> ca.SX:
            xs = xx[:nx]
            if self.ocp.reference is None:
                cost = ca.bilin(q, xs, xs) + ca.bilin(r, u, u)
            else:
                xr, ur = self.ocp.reference.fn(tt)
                ex, eu = xs - xr, u - ur
                cost = ca.bilin(q, ex, ex) + ca.bilin(r, eu, eu)
            return ca.vertcat(model.f(xs, u), cost)

        xa = ca.vertcat(x0, 0)
        for i in range(self.substeps):
            ti = t + i * h
            k1 = aug(xa, ti)
            k2 = aug(xa + 0.5 * h * k1, ti + 0.5 * h)
            k3 = aug(xa + 0.5 * h * k2, ti + 0.5 * h)
            k4 = aug(xa + h * k3, ti + h)
            xa = xa + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("shoot", [x0, u, t], [xa[:nx], xa[nx]], ["x", "u", "t"], ["xf", "l"])

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(X (N + 1, nx), U (N, nu))`` from ``w (n_w,)``."""
        nxs = (self.n + 1) * self.nx
        return w[:nxs].reshape(self.n + 1, self.nx), w[nxs:].reshape(self.n, self.nu)

    def _build(self) -> None:
        ocp, nx, nu, n = self.ocp, self.nx, self.nu, self.n
        xs = ca.SX.sym("X", nx, n + 1)
        us = ca.SX.sym("U", nu, n)
        p = ca.SX.sym("p", nx + 1)
        x0, t0 = p[:nx], p[nx]
        self.w = ca.vertcat(ca.vec(xs), ca.vec(us))
        self.p = p
        rows: list[ca.SX] = [xs[:, 0] - x0]
        lb, ub = [np.zeros(nx)], [np.zeros(nx)]
        cost = ca.SX(0)
        for k in range(n):
            xf, lk = self.step(xs[:, k], us[:, k], t0 + float(self.t_grid[k]))
            cost = cost + lk
            rows.append(xs[:, k + 1] - xf)
            lb.append(np.zeros(nx))
            ub.append(np.zeros(nx))
        self.n_equality_rows = (n + 1) * nx
        if self.placements:
            gm, gv = np.asarray(ocp.G), np.asarray(ocp.g)
            for pl in self.placements:
                zk = ca.vertcat(xs[:, pl.x_node], us[:, pl.u_node])
                rows.append(ca.mtimes(ca.DM(gm[pl.rows]), zk))
                lb.append(np.full(pl.rows.size, -np.inf))
                ub.append(gv[pl.rows])
        x_ref_end, _ = self.reference_at(t0 + ocp.horizon)
        e_n = xs[:, n] - x_ref_end
        cost = cost + ca.bilin(ca.DM(ocp.P), e_n, e_n)
        if ocp.terminal_alpha is not None:
            rows.append(ca.bilin(ca.DM(ocp.P), xs[:, n], xs[:, n]))
            lb.append(np.array([-np.inf]))
            ub.append(np.array([float(ocp.terminal_alpha)]))
        if ocp.terminal_constraint is not None:
            psi = ocp.terminal_constraint(xs[:, n])
            m = psi.shape[0]
            rows.append(psi)
            lb.append(np.zeros(m))
            ub.append(np.zeros(m))
        self.cost = cost
        self.constraints = ca.vertcat(*rows)
        self.lbc, self.ubc = np.concatenate(lb), np.concatenate(ub)
        lo, hi = ocp.lower_bound(), ocp.upper_bound()
        self.lbw = np.concatenate([np.full((n + 1) * nx, -np.inf), np.tile(lo, n)])
        self.ubw = np.concatenate([np.full((n + 1) * nx, np.inf), np.tile(hi, n)])
        self.n_w = int(self.w.shape[0])

    def guess(self, x0: np.ndarray, warm_start: Plan | None, shift: float) -> np.ndarray:
        """Primal guess ``(n_w,)``: a previous plan sampled at ``t_k + shift`` (the shifted
        plan; beyond its end the last values are held), else ``x0`` held and ``u = 0``; inputs
        clipped to the box, ``X_0 = x0``. Sampled as ``Plan.x_at`` / ``Plan.u_at`` do, all
        nodes at once."""
        n = self.n
        lo, hi = self.ocp.lower_bound(), self.ocp.upper_bound()
        plan = warm_start
        if plan is not None and bool(np.all(np.isfinite(plan.x))):
            xg, ug = sample_plan(
                plan, self.t_grid + shift, self.t_grid[:-1] + 0.5 * self.interval + shift
            )
        else:
            xg, ug = np.tile(np.asarray(x0, dtype=float), (n + 1, 1)), np.zeros((n, self.nu))
        xg[0] = x0
        return np.concatenate([xg.reshape(-1), np.clip(ug, lo, hi).reshape(-1)])

    def max_violation(self, w: np.ndarray, x0: np.ndarray, t0: float = 0.0) -> float:
        """Largest violation of the box and the linear rows by ``w`` (continuity excluded)."""
        if not hasattr(self, "_c_fn"):
            self._c_fn = ca.Function("c", [self.w, self.p], [self.constraints])
        c = np.asarray(self._c_fn(w, np.append(x0, t0)), dtype=float).reshape(-1)
        e = self.n_equality_rows
        viol = [0.0, float(np.max(np.maximum(c[e:] - self.ubc[e:], 0.0), initial=0.0))]
        viol.append(float(np.max(np.maximum(self.lbw - w, 0.0))))
        viol.append(float(np.max(np.maximum(w - self.ubw, 0.0))))
        return max(viol)
