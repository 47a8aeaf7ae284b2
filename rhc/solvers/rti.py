"""Real-time iteration (Diehl, Bock & Schloeder 2005; the scheme of acados' ``SQP_RTI``).

One SQP step of the :class:`~rhc.solvers.shooting.ShootingNLP` per control period, split in two:

* :meth:`RTISolver.prepare` -- before the state is known (while the previous input runs):
  the linearisation point is the previous plan shifted by ``warm_start_shift`` (shift
  initialisation); the RK4 step is linearised (``A_k``, ``B_k``, defects ``c_k``), the stage
  cost's gradient taken by CasADi, the QP Hessian either the constant Gauss-Newton
  ``blockdiag(2Q, 2R) h`` (``hessian = "gauss_newton"``, the default, acados' default) or the
  stage cost's exact Hessian with each block projected onto the matrices with eigenvalues
  ``>= hessian_min_eig`` (``"exact"``, acados' ``PROJECT`` regularisation); constraint
  curvature is left out in both. The QP is condensed onto
  the input steps ``du (N nu,)``:
  ``dx = Phi d0 + Gam du + cc``, ``min 0.5 du'Hc du + (gc0 + Gc d0)'du`` subject to the box
  on ``U + du`` and the linear rows ``A_c du <= b0 - E d0``. The DAQP workspace is set up
  (``Hc`` factorised) here.
* :meth:`RTISolver.feedback` -- once the state ``x0`` is measured: ``d0 = x0 - X_0``, the
  QP's linear term and bounds updated (two matrix-vector products), DAQP solved, the new
  iterate ``(X + dx, U + du)`` returned as the plan.

Iterated from a fixed ``x0`` (``warm_start_shift = 0`` and the previous RTI plan as the warm
start) this is a full-step SQP whose fixed point is the KKT point of the NLP that
``"nmpc"`` solves with IPOPT (tests/test_nmpc.py). QP solver: DAQP (dense dual active set),
chosen by measurement over OSQP and qpOASES on this condensed QP (docs/results_nonlinear.md).
Not supported (refused at construction): the terminal set and the terminal equality.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import daqp
import numpy as np

from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.nmpc import check_shift
from rhc.solvers.qp_backends import BIG
from rhc.solvers.settings import check_choice, check_int, check_positive
from rhc.solvers.shooting import SHOOTING_MAX_INTERVALS, ShootingNLP

HESSIANS = ("exact", "gauss_newton")
"""Hessian choices of the RTI's QP (:class:`RTISettings`)."""
_DAQP_FLAGS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -4: "iteration limit"}


@dataclass(frozen=True)
class RTISettings:
    """Settings of ``"rti"`` (:class:`RTISolver`)."""

    n_intervals: int = 20
    """Control intervals ``N``, 1..SHOOTING_MAX_INTERVALS."""
    rk4_substeps: int = 4
    """RK4 steps per interval, 1..1000."""
    warm_start_shift: float = 0.0
    """Shift in s of the previous plan that gives the linearisation point (the control
    period for shift initialisation; 0 iterates SQP on a fixed problem)."""
    hessian_min_eig: float = 1e-6
    """Smallest eigenvalue of each projected stage Hessian block (> 0)."""
    hessian: str = "gauss_newton"
    """``"exact"``: the stage cost's own Hessian, projected; ``"gauss_newton"``: the constant
    ``blockdiag(2Q, 2R) h`` of the cost's rectangle rule (the fixed point is the same, the
    convergence slower, the preparation cheaper)."""
    qp_max_iter: int = 1000
    """DAQP iteration limit."""

    def __post_init__(self) -> None:
        check_int(self, "n_intervals", 1, SHOOTING_MAX_INTERVALS)
        check_int(self, "rk4_substeps", 1, 1000)
        check_int(self, "qp_max_iter", 1, 10**6)
        check_positive(self, "hessian_min_eig")
        check_choice(self, "hessian", HESSIANS)
        check_shift(self)


@dataclass
class _Prepared:
    """The condensed QP of one linearisation point (see the module docstring)."""

    x_lin: np.ndarray  # (N + 1, nx)
    u_lin: np.ndarray  # (N, nu)
    phi: np.ndarray  # ((N + 1) nx, nx)
    gam: np.ndarray  # ((N + 1) nx, N nu)
    cc: np.ndarray  # ((N + 1) nx,)
    gc0: np.ndarray  # (N nu,)
    gc: np.ndarray  # (N nu, nx)
    b0: np.ndarray  # (m,)
    e: np.ndarray  # (m, nx)
    bu: np.ndarray  # (N nu + m,) upper bounds at d0 = 0
    bl: np.ndarray  # (N nu + m,)
    cost_lin: float  # objective at the linearisation point plus c0 (its d0-free constant)
    c1: np.ndarray  # (nx,) linear and
    c2: np.ndarray  # (nx, nx) quadratic d0 terms of the objective's constant
    hc: np.ndarray  # condensed Hessian (N nu, N nu)
    a_c: np.ndarray  # condensed linear rows (m, N nu)
    model: daqp.Model
    time: float


class RTISolver:
    """Real-time iteration with DAQP in the feedback phase.

    Args:
        ocp: An OCP with or without box, linear rows and reference; no terminal set or
            terminal equality.
        settings: :class:`RTISettings` (None: the defaults).

    Raises:
        ValueError: the OCP has a terminal set or a terminal equality.
    """

    name = "rti"
    honours_linear_constraints = True
    honours_reference = True

    def __init__(self, ocp: OCP, settings: RTISettings | None = None) -> None:
        settings = RTISettings() if settings is None else settings
        if not isinstance(settings, RTISettings):
            raise TypeError(f"settings must be RTISettings, got {type(settings).__name__}")
        if ocp.terminal_alpha is not None or ocp.terminal_constraint is not None:
            raise ValueError(
                "rti: the terminal set x'Px <= alpha and the terminal equality are not "
                'supported (use terminal = "explicit" or "lyapunov" without terminal_set, '
                'or the "nmpc" solver)'
            )
        self.ocp = ocp
        self.settings = settings
        self.nlp = ShootingNLP(ocp, settings.n_intervals, settings.rk4_substeps)
        self.t_grid = self.nlp.t_grid
        self._lin = self._linearisation(settings.hessian == "exact").map(settings.n_intervals)
        self._gn_hess = self._gauss_newton_hessian()
        self._placement_groups = self._group_placements()
        self._prepared: _Prepared | None = None
        nu, n = ocp.model.nu, settings.n_intervals
        self._lo = np.tile(np.clip(ocp.lower_bound(), -BIG, BIG), n)
        self._hi = np.tile(np.clip(ocp.upper_bound(), -BIG, BIG), n)
        self._n_du = n * nu

    def _group_placements(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The placements of the linear rows grouped by row set: ``(rows, x_nodes, u_nodes)``."""
        groups: dict[tuple[int, ...], list[tuple[int, int]]] = {}
        for pl in self.nlp.placements:
            groups.setdefault(tuple(pl.rows.tolist()), []).append((pl.x_node, pl.u_node))
        return [
            (np.array(rows), np.array([j for j, _ in nodes]), np.array([k for _, k in nodes]))
            for rows, nodes in groups.items()
        ]

    def _linearisation(self, exact_hessian: bool) -> ca.Function:
        """``(x, u, t) -> (x_next, A, B, cost, grad[, Hessian])`` of one interval."""
        nx, nu = self.nlp.nx, self.nlp.nu
        x, u, t = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("t")
        z = ca.vertcat(x, u)
        xf, cost = self.nlp.step(x, u, t)
        outs = [xf, ca.jacobian(xf, x), ca.jacobian(xf, u), cost, ca.gradient(cost, z)]
        if exact_hessian:
            outs.append(ca.hessian(cost, z)[0])
        return ca.Function("rti_lin", [x, u, t], outs)

    def _gauss_newton_hessian(self) -> np.ndarray:
        """``(N, nz, nz)`` copies of ``blockdiag(2Q, 2R) h``, eigenvalues at least
        ``hessian_min_eig``."""
        nx, nu, n = self.nlp.nx, self.nlp.nu, self.nlp.n
        block = np.zeros((nx + nu, nx + nu))
        block[:nx, :nx] = 2.0 * np.asarray(self.ocp.Q) * self.nlp.interval
        block[nx:, nx:] = 2.0 * np.asarray(self.ocp.R) * self.nlp.interval
        ev, evec = np.linalg.eigh(block)
        block = (evec * np.maximum(ev, self.settings.hessian_min_eig)) @ evec.T
        return np.broadcast_to(block, (n, nx + nu, nx + nu))

    # ------------------------------------------------------------------ preparation
    def prepare(
        self,
        warm_start: Plan | None,
        t0: float = 0.0,
        x_guess: np.ndarray | None = None,
        shift: float | None = None,
    ) -> None:
        """Linearise at the shifted ``warm_start`` (else at ``x_guess`` held, ``u = 0``) and
        condense; the next :meth:`feedback` uses it. ``t0``: absolute start time in s;
        ``shift``: in s, None for ``settings.warm_start_shift``."""
        start = time.perf_counter()
        nlp, nx, nu, n = self.nlp, self.nlp.nx, self.nlp.nu, self.nlp.n
        usable = warm_start is not None and bool(np.all(np.isfinite(warm_start.x)))
        shift = self.settings.warm_start_shift if shift is None else float(shift)
        if usable:
            assert warm_start is not None  # usable
            x_first = warm_start.x_at(shift)
        elif x_guess is not None:
            x_first = np.asarray(x_guess, dtype=float).reshape(nx)
        else:
            x_first = np.zeros(nx)
        w = nlp.guess(x_first, warm_start if usable else None, shift)
        x_lin, u_lin = nlp.split(w)
        times = t0 + nlp.t_grid[:-1]
        xf, a, b, cost, grad, *hess = self._lin(x_lin[:-1].T, u_lin.T, times[None, :])
        xf = np.asarray(xf).T  # (N, nx)
        a = np.asarray(a).reshape(nx, n, nx).transpose(1, 0, 2)
        b = np.asarray(b).reshape(nx, n, nu).transpose(1, 0, 2)
        grad = np.asarray(grad).T  # (N, nz)
        nz = nx + nu
        if hess:
            hess = np.asarray(hess[0]).reshape(nz, n, nz).transpose(1, 0, 2)
            ev, evec = np.linalg.eigh(0.5 * (hess + hess.transpose(0, 2, 1)))
            ev = np.maximum(ev, self.settings.hessian_min_eig)
            hess = (evec * ev[:, None, :]) @ evec.transpose(0, 2, 1)
        else:
            hess = self._gn_hess
        # condensing: dx_k = Phi_k d0 + Gam_k du + cc_k
        defects = xf - x_lin[1:]
        phi = np.empty((n + 1, nx, nx))
        gam = np.zeros((n + 1, nx, n * nu))
        cc = np.zeros((n + 1, nx))
        phi[0] = np.eye(nx)
        for k in range(n):
            phi[k + 1] = a[k] @ phi[k]
            gam[k + 1] = a[k] @ gam[k]
            gam[k + 1][:, k * nu : (k + 1) * nu] += b[k]
            cc[k + 1] = a[k] @ cc[k] + defects[k]
        # stage blocks; the terminal cost is stage N without an input
        p2 = 2.0 * np.asarray(self.ocp.P)
        x_ref_end = (
            np.zeros(nx)
            if self.ocp.reference is None
            else self.ocp.reference.at(t0 + self.ocp.horizon)[0]
        )
        e_end = x_lin[-1] - x_ref_end
        hxx = np.concatenate([hess[:, :nx, :nx], p2[None]])  # (N + 1, nx, nx)
        hxu, huu = hess[:, :nx, nx:], hess[:, nx:, nx:]  # (N, nx, nu), (N, nu, nu)
        gx = np.concatenate([grad[:, :nx], (p2 @ e_end)[None]])  # (N + 1, nx)
        gu = grad[:, nx:]  # (N, nu)
        cost_lin = float(np.sum(np.asarray(cost))) + float(e_end @ np.asarray(self.ocp.P) @ e_end)
        n_du = n * nu
        # Hc = sum Gam' Hxx Gam + Gam' Hxu S + S' Hux Gam + S' Huu S
        n_xs = (n + 1) * nx
        gam_s, phi_s = gam.reshape(n_xs, n_du), phi.reshape(n_xs, nx)
        hg = (hxx @ gam).reshape(n_xs, n_du)  # Hxx Gam, stacked
        hc = gam_s.T @ hg
        cross = (gam[:n].transpose(0, 2, 1) @ hxu).transpose(1, 0, 2).reshape(n_du, n_du)
        hc += cross + cross.T
        blocks = np.arange(n)
        hc.reshape(n, nu, n, nu)[blocks, :, blocks, :] += huu
        hc = 0.5 * (hc + hc.T)
        hcc = (hxx @ cc[:, :, None])[:, :, 0]  # Hxx cc (N + 1, nx)
        lin_x = (hcc + gx).reshape(-1)  # Hxx cc + gx, stacked
        lin_u = (hxu.transpose(0, 2, 1) @ cc[:n, :, None])[:, :, 0] + gu  # Hux cc + gu
        gc0 = gam_s.T @ lin_x + lin_u.reshape(-1)
        hp = (hxx @ phi).reshape(n_xs, nx)  # Hxx Phi, stacked
        gc = gam_s.T @ hp + (hxu.transpose(0, 2, 1) @ phi[:n]).reshape(n_du, nx)
        # the d0-dependent constant of the objective: c0 + c1'd0 + 0.5 d0'C2 d0
        c2 = phi_s.T @ hp
        c1 = phi_s.T @ lin_x
        c0 = float(cc.reshape(-1) @ (0.5 * hcc + gx).reshape(-1))
        a_rows, b0, e_rows = [], [], []
        if nlp.placements:
            gm, gv = np.asarray(self.ocp.G), np.asarray(self.ocp.g)
            for rows_idx, xj, uk in self._placement_groups:
                g_x, g_u = gm[rows_idx, :nx], gm[rows_idx, nx:]
                rows = np.einsum("ri,pia->pra", g_x, gam[xj])  # (P, r, n_du)
                cols = uk[:, None] * nu + np.arange(nu)  # (P, nu)
                p_idx = np.arange(len(xj))[:, None, None]
                rows[p_idx, np.arange(len(rows_idx))[None, :, None], cols[:, None, :]] += g_u
                a_rows.append(rows.reshape(-1, n_du))
                rhs = gv[rows_idx] - (x_lin[xj] + cc[xj]) @ g_x.T - u_lin[uk] @ g_u.T
                b0.append(rhs.reshape(-1))
                e_rows.append(np.einsum("ri,pil->prl", g_x, phi[xj]).reshape(-1, nx))
        a_c = np.vstack(a_rows) if a_rows else np.zeros((0, n_du))
        b0_v = np.concatenate(b0) if b0 else np.zeros(0)
        e_m = np.vstack(e_rows) if e_rows else np.zeros((0, nx))
        u_flat = u_lin.reshape(-1)
        bu = np.concatenate([np.clip(self._hi - u_flat, -BIG, BIG), b0_v])
        bl = np.concatenate([np.clip(self._lo - u_flat, -BIG, BIG), np.full(b0_v.size, -BIG)])
        model = daqp.Model()
        sense = np.zeros(bu.size, dtype=np.intc)
        model.setup(
            np.ascontiguousarray(hc),
            gc0.copy(),
            np.ascontiguousarray(a_c),
            bu.copy(),
            bl.copy(),
            sense,
        )
        model.settings = {"iter_limit": int(self.settings.qp_max_iter)}
        self._prepared = _Prepared(
            x_lin,
            u_lin,
            phi_s,
            gam_s,
            cc.reshape(-1),
            gc0,
            gc,
            b0_v,
            e_m,
            bu,
            bl,
            cost_lin + c0,
            c1,
            c2,
            hc,
            a_c,
            model,
            0.0,
        )
        self._prepared.time = time.perf_counter() - start

    def condensed_qp(
        self, x0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The feedback QP of the last :meth:`prepare` at ``x0 (nx,)``, for other QP solvers:
        ``min 0.5 du'H du + f'du`` s.t. ``lower <= A du <= upper`` with ``A = [I; A_c]``
        (the input box first, ``+-BIG`` for no bound). Raises RuntimeError: nothing prepared."""
        prep = self._prepared
        if prep is None:
            raise RuntimeError("rti.condensed_qp needs a prepare first")
        d0 = np.asarray(x0, dtype=float).reshape(-1) - prep.x_lin[0]
        upper = prep.bu.copy()
        if prep.b0.size:
            upper[self._n_du :] = prep.b0 - prep.e @ d0
        a_full = np.vstack([np.eye(self._n_du), prep.a_c])
        return prep.hc.copy(), prep.gc0 + prep.gc @ d0, a_full, prep.bl.copy(), upper

    # ------------------------------------------------------------------ feedback
    def feedback(self, x0: np.ndarray) -> Plan:
        """The QP of the last :meth:`prepare` at the measured ``x0 (nx,)``: the new iterate.

        ``solve_time`` is this feedback phase alone; ``multipliers`` holds
        ``preparation_time`` and ``feedback_time`` (s) and the QP's ``qp_iterations``.

        Raises:
            RuntimeError: nothing prepared.
        """
        start = time.perf_counter()
        prep = self._prepared
        if prep is None:
            raise RuntimeError("rti.feedback needs a prepare first")
        nx, nu = self.nlp.nx, self.nlp.nu
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (nx,) or not np.all(np.isfinite(x0)):
            msg = f"initial state must be {nx} finite numbers, got {x0}"
            return failed_plan(
                nx, nu, self.ocp.horizon, self.name, msg, time.perf_counter() - start
            )
        d0 = x0 - prep.x_lin[0]
        f = prep.gc0 + prep.gc @ d0
        bu = prep.bu.copy()
        if prep.b0.size:
            bu[self._n_du :] = prep.b0 - prep.e @ d0
        prep.model.update(f=f, bupper=bu, blower=prep.bl)
        du, fval, flag, info = prep.model.solve()
        flag = int(flag)
        if flag not in (1, 2):
            text = f"DAQP {_DAQP_FLAGS.get(flag, f'exit flag {flag}')}"
            status = {-1: SolveStatus.INFEASIBLE, -4: SolveStatus.MAX_ITER}.get(
                flag, SolveStatus.FAILED
            )
            return failed_plan(
                nx,
                nu,
                self.ocp.horizon,
                self.name,
                f"RTI QP: {text}",
                time.perf_counter() - start,
                status=status,
            )
        du = np.asarray(du, dtype=float)
        dx = prep.phi @ d0 + prep.gam @ du + prep.cc
        x = prep.x_lin + dx.reshape(prep.x_lin.shape)
        u = prep.u_lin + du.reshape(prep.u_lin.shape)
        cost = prep.cost_lin + float(prep.c1 @ d0 + 0.5 * d0 @ prep.c2 @ d0) + float(fval)
        elapsed = time.perf_counter() - start
        return Plan(
            t=self.t_grid,
            x=x,
            u=np.vstack([u, u[-1:]]),
            lam=None,
            cost=cost,
            status=SolveStatus.OPTIMAL,
            message=f"RTI step, DAQP {_DAQP_FLAGS[flag]} in {int(info['iterations'])} iterations",
            solve_time=elapsed,
            solver=self.name,
            u_interp="zoh",
            multipliers={
                "preparation_time": prep.time,
                "feedback_time": elapsed,
                "qp_iterations": float(info["iterations"]),
            },
        )

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None, t0: float = 0.0) -> Plan:
        """One RTI step at ``x0``: :meth:`prepare` on ``warm_start`` then :meth:`feedback`
        (``solve_time``: both phases)."""
        start = time.perf_counter()
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape == (self.nlp.nx,) and not np.all(np.isfinite(x0)):
            msg = f"non-finite initial state {x0}"
            return failed_plan(self.nlp.nx, self.nlp.nu, self.ocp.horizon, self.name, msg)
        self.prepare(warm_start, t0, x_guess=x0)
        plan = self.feedback(x0)
        if not plan.success:
            return plan
        from dataclasses import replace

        return replace(plan, solve_time=time.perf_counter() - start)
