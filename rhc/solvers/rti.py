"""Real-time iteration (Diehl, Bock & Schloeder 2005; the scheme of acados' ``SQP_RTI``).

One SQP step of the :class:`~rhc.solvers.shooting.ShootingNLP` per control period, split in two:

* :meth:`RTISolver.prepare` -- before the state is known (while the previous input runs):
  the linearisation point is the previous plan shifted by ``warm_start_shift`` (shift
  initialisation). One CasADi SX function, evaluated once per period into preallocated
  arrays (``Function.buffer``, no conversions), linearises the RK4 step of every interval
  (``A_k``, ``B_k``, defects ``c_k``), takes the stage costs' gradients (and, for
  ``hessian = "exact"``, their Hessians) and runs the condensing recursion
  ``[Phi | Gam | cc]_{k+1} = A_k [Phi | Gam | cc]_k + [0 | B_k e_k | c_k]`` on the Jacobians'
  sparsity, and forms the linear rows and bounds of the condensed QP (each pair of rows
  ``G_j = -G_i``, as the wheel limits come, merged into one two-sided row, :func:`paired_rows`:
  the same feasible set, half the rows for DAQP). The QP Hessian is either the constant
  Gauss-Newton ``blockdiag(2Q, 2R) h``
  (``"gauss_newton"``, the default, acados' default) or the stage cost's exact Hessian with
  each block projected onto the matrices with eigenvalues ``>= hessian_min_eig``
  (``"exact"``, acados' ``PROJECT`` regularisation); constraint curvature is left out in
  both. NumPy then forms the condensed QP on the input steps ``du (N nu,)`` with a few dense
  products (no loop over the stages):
  ``dx = Phi d0 + Gam du + cc``, ``min 0.5 du'Hc du + (gc0 + Gc d0)'du`` subject to the box
  on ``U + du`` and the linear rows ``lower - E d0 <= A_c du <= upper - E d0``, and loads it
  into the one DAQP workspace of the solver (``Hc`` factorised; the workspace is allocated
  once, at the first preparation, and updated in place after that, from an empty active set
  as a fresh one would start). A plan of the solver's own grid shifted by a whole number of
  intervals (the RTI's own plans at ``shift = h = T / N``) is shifted by index, without
  sampling. No C compiler is needed: CasADi's SX virtual machine evaluates the function
  (JIT-compiling it measured 75 -> 17 us per evaluation for 26 s of gcc at construction,
  docs/results_nonlinear.md).
* :meth:`RTISolver.feedback` -- once the state ``x0`` is measured: ``d0 = x0 - X_0``, the
  QP's linear term and bounds ``[f; upper; lower] = qp0 + qp_d0 d0`` (one matrix-vector
  product), DAQP solved, the new iterate ``(X + dx, U + du)``, ``dx = [Phi | Gam | cc]
  [d0; du; 1]``, returned as the plan.

**Status.** A feedback plan is one SQP step, not a converged solve: its status is
``"iterate"`` (:attr:`~rhc.plan.SolveStatus.ITERATE`, a usable plan) unless the step itself,
``max |[dx; du]|`` with ``dx_0 = d0``, is at most ``converged_tol``: then the linearisation
point satisfies the NLP's KKT conditions to first order (a zero step of the QP means zero
continuity defects, the linear rows held and the Lagrangian's gradient zero whatever the QP
Hessian) and the status is ``"optimal"``. ``multipliers["step_norm"]`` holds that norm,
``multipliers["defect_norm"]`` the largest continuity defect at the linearisation point.

Iterated from a fixed ``x0`` (``warm_start_shift = 0`` and the previous RTI plan as the warm
start) this is a full-step SQP whose fixed point is the KKT point of the NLP that
``"nmpc"`` solves with IPOPT (tests/test_nmpc.py, tests/test_rti.py). QP solver: DAQP (dense
dual active set), chosen by measurement over OSQP and qpOASES on this condensed QP
(docs/results_nonlinear.md). Not supported (refused at construction): the terminal set and
the terminal equality.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import daqp
import numpy as np

from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.nmpc import check_shift
from rhc.solvers.qp_backends import BIG
from rhc.solvers.settings import check_choice, check_int, check_positive
from rhc.solvers.shooting import ShootingNLP

RTI_MAX_INTERVALS = 400
"""Largest ``n_intervals`` of ``"rti"``: the condensed QP is dense in ``N nu`` and the
preparation function grows as ``N^2`` (400 intervals of the unicycle: 4.5 million SX
instructions, 2.8 s and 0.5 GB to build; the shooting NLP itself allows
``SHOOTING_MAX_INTERVALS``)."""
HESSIANS = ("exact", "gauss_newton")
"""Hessian choices of the RTI's QP (:class:`RTISettings`)."""
_DAQP_FLAGS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -4: "iteration limit"}


@dataclass(frozen=True)
class RTISettings:
    """Settings of ``"rti"`` (:class:`RTISolver`)."""

    n_intervals: int = 20
    """Control intervals ``N``, 1..RTI_MAX_INTERVALS."""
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
    converged_tol: float = 1e-8
    """Largest SQP step ``max |[dx; du]|`` (model units) of a plan reported ``"optimal"``;
    a larger step is reported ``"iterate"`` (> 0)."""

    def __post_init__(self) -> None:
        check_int(self, "n_intervals", 1, RTI_MAX_INTERVALS)
        check_int(self, "rk4_substeps", 1, 1000)
        check_int(self, "qp_max_iter", 1, 10**6)
        check_positive(self, "hessian_min_eig")
        check_positive(self, "converged_tol")
        check_choice(self, "hessian", HESSIANS)
        check_shift(self)


@dataclass
class _Prepared:
    """The condensed QP of one linearisation point (see the module docstring)."""

    x_lin: np.ndarray  # (N + 1, nx)
    u_plan: np.ndarray  # (N + 1, nu): U with its last row repeated (the plan's end node)
    r: np.ndarray  # ((N + 1) nx + N nu, nx + N nu + 1): [Phi | Gam | cc] over [0 | I | 0]
    qp0: np.ndarray  # (n_qp + 1 + nx,): [gc0; upper; lower] at d0 = 0 (+-BIG: none), then 0
    qp_d0: np.ndarray  # (n_qp + 1 + nx, nx): their d0 part [Gc; D], then [c1'; C2 / 2]
    cost_lin: float  # objective at the linearisation point plus c0 (its d0-free constant)
    hc: np.ndarray  # condensed Hessian (N nu, N nu)
    a_c: np.ndarray  # condensed linear rows (m, N nu)
    defect_norm: float  # largest continuity defect |c_k| at the linearisation point
    time: float


def paired_rows(g_mat: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``G`` in ``rows`` with each pair ``G_j = -G_i`` merged into one two-sided
    row: ``(kept, partner)``, ``partner[p]`` the index of the negated row of ``kept[p]``
    (``-1``: none), so that ``G_i z <= g_i`` and ``G_j z <= g_j`` become
    ``-g_j <= G_i z <= g_i`` (the same feasible set, half the rows for the QP solver)."""
    kept: list[int] = []
    partner: list[int] = []
    taken: set[int] = set()
    for i in rows.tolist():
        if i in taken:
            continue
        match = next(
            (
                j
                for j in rows.tolist()
                if j != i and j not in taken and np.array_equal(g_mat[j], -g_mat[i])
            ),
            -1,
        )
        kept.append(i)
        partner.append(match)
        taken.update((i, match))
    return np.array(kept, dtype=int), np.array(partner, dtype=int)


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
        self._t_readonly = np.array(self.t_grid, dtype=float)
        self._t_readonly.setflags(write=False)
        nx, nu, n = self.nlp.nx, self.nlp.nu, settings.n_intervals
        self._exact = settings.hessian == "exact"
        self._n_du = n * nu
        self._n_col = nx + n * nu + 1
        self._hxx, self._huu = self._gauss_newton_blocks()
        self._bind(self._preparation_function(self._exact))
        self._sense = np.zeros(self._n_du + self._m, dtype=np.intc)
        self._u_lo, self._u_hi = ocp.lower_bound(), ocp.upper_bound()
        self._shift_rows: dict[int, np.ndarray] = {}  # whole-interval shift -> node rows
        self._step_in = np.ones(self._n_col)  # [d0; du; 1], the feedback's work vector
        self._u_plan_rows = np.minimum(np.arange(n + 1), n - 1)
        self._u_plan_index = self._u_plan_rows[:, None] * nu + np.arange(nu)
        self._model: daqp.Model | None = None
        self._prepared: _Prepared | None = None

    # ------------------------------------------------------------------ construction
    def _preparation_function(self, exact_hessian: bool) -> ca.Function:
        """The whole preparation up to the dense products, as one SX function.

        ``(X (nx, N + 1), U (nu, N), t0) -> (R, gx, gu, scalars, A_c', b, D'[, hess])``,
        all dense: ``R ((N + 1) nx, nx + N nu + 1) = [Phi | Gam | cc]`` stacked over the
        nodes; ``gx (nx, N + 1)``, ``gu (nu, N)``: the objective's gradient (the stage costs',
        then the terminal ``2P (X_N - x_r(t0 + T))``); ``scalars``: the objective at
        ``(X, U)`` and the largest continuity defect; ``A_c' (N nu, m)``: the condensed
        linear rows ``A_c du + E d0`` (pairs ``G_j = -G_i`` as one two-sided row,
        :func:`paired_rows`); ``b = [upper; lower] (2 (N nu + m),)``: the box on ``du``, then
        the rows' bounds, at ``d0 = 0`` (``+-BIG``: none); ``D' (nx, 2 (N nu + m))``: their
        ``d0`` part, ``b(d0) = b + D d0`` (``-E`` on the rows, 0 on the box); ``hess (nz^2,
        N)`` (exact Hessian only): the stage costs' Hessians in ``z = [x; u]``.
        """
        ocp, nlp, nx, nu, n = self.ocp, self.nlp, self.nlp.nx, self.nlp.nu, self.nlp.n
        x, u, t = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("t")
        z = ca.vertcat(x, u)
        xf, cost = nlp.step(x, u, t)
        outs = [xf, ca.jacobian(xf, x), ca.jacobian(xf, u), cost, ca.gradient(cost, z)]
        if exact_hessian:
            outs.append(ca.hessian(cost, z)[0])
        stage = ca.Function("rti_stage", [x, u, t], outs, {"cse": True})
        xs, us, t0 = ca.SX.sym("X", nx, n + 1), ca.SX.sym("U", nu, n), ca.SX.sym("t0")
        n_col, n_du = self._n_col, self._n_du
        r = ca.horzcat(ca.SX.eye(nx), ca.SX(nx, n_col - nx))
        blocks, costs, gx, gu, defects, hessians = [r], [], [], [], [], []
        for k in range(n):
            xf_k, a, b, cost_k, grad_k, *hess = stage(
                xs[:, k], us[:, k], t0 + float(self.t_grid[k])
            )
            defect = xf_k - xs[:, k + 1]
            costs.append(cost_k)
            gx.append(grad_k[:nx])
            gu.append(grad_k[nx:])
            defects.append(defect)
            hessians += [ca.vec(h) for h in hess]
            step = ca.SX(nx, n_col)
            step[:, nx + k * nu : nx + (k + 1) * nu] = b
            step[:, n_col - 1] = defect
            r = ca.mtimes(a, r) + step
            blocks.append(r)
        x_ref_end, _ = nlp.reference_at(t0 + ocp.horizon)
        e_end = xs[:, n] - x_ref_end
        gx.append(ca.mtimes(ca.DM(2.0 * np.asarray(ocp.P)), e_end))
        total = ca.sum1(ca.vertcat(*costs)) + ca.bilin(ca.DM(ocp.P), e_end, e_end)
        scalars = ca.vertcat(total, ca.mmax(ca.fabs(ca.vertcat(*defects))))
        a_rows, e_rows, up, lo = self._rows(xs, us, blocks)
        u_flat = ca.vec(us)
        lo_box = np.tile(np.clip(ocp.lower_bound(), -BIG, BIG), n)
        hi_box = np.tile(np.clip(ocp.upper_bound(), -BIG, BIG), n)
        bu = ca.vertcat(ca.fmin(ca.fmax(ca.DM(hi_box) - u_flat, -BIG), BIG), up)
        bl = ca.vertcat(ca.fmin(ca.fmax(ca.DM(lo_box) - u_flat, -BIG), BIG), lo)
        minus_e = ca.vertcat(ca.SX(n_du, nx), -e_rows)  # the bounds' d0 part
        outputs = [
            ca.vertcat(*blocks),
            ca.horzcat(*gx),
            ca.horzcat(*gu),
            scalars,
            a_rows.T if a_rows.shape[0] else ca.SX(n_du, 0),
            ca.vertcat(bu, bl),
            ca.vertcat(minus_e, minus_e).T,
        ]
        if exact_hessian:
            outputs.append(ca.horzcat(*hessians))
        return ca.Function("rti_prepare", [xs, us, t0], [ca.densify(o) for o in outputs])

    def _rows(self, xs: ca.SX, us: ca.SX, blocks: list[ca.SX]) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """``(A_c (m, N nu), E (m, nx), upper (m,), lower (m,))`` of the linear rows at every
        placement: ``G_i [x_j; u_k] <= g_i`` in the QP's variables is
        ``g_x dx_j + g_u du_k <= g_i - G_i [X_j; U_k]`` with ``dx_j = Phi_j d0 + Gam_j du +
        cc_j``; a row's negated partner gives its lower bound (:func:`paired_rows`)."""
        nx, nu, n_du = self.nlp.nx, self.nlp.nu, self._n_du
        if not self.nlp.placements:
            self._m = 0
            return ca.SX(0, n_du), ca.SX(0, nx), ca.SX(0, 1), ca.SX(0, 1)
        gm, gv = np.asarray(self.ocp.G), np.asarray(self.ocp.g)
        pairs: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}
        a_rows, e_rows, up, lo = [], [], [], []
        for pl in self.nlp.placements:
            key = tuple(pl.rows.tolist())
            if key not in pairs:
                pairs[key] = paired_rows(gm, pl.rows)
            kept, partner = pairs[key]
            g_k = gm[kept]
            value = ca.mtimes(
                ca.sparsify(ca.DM(g_k)), ca.vertcat(xs[:, pl.x_node], us[:, pl.u_node])
            )
            g_x = ca.sparsify(ca.DM(g_k[:, :nx]))
            if g_x.nnz():
                gr = ca.mtimes(g_x, blocks[pl.x_node])  # g_x [Phi | Gam | cc]_j
                e_p, a_p, value = gr[:, :nx], gr[:, nx : nx + n_du], value + gr[:, -1]
            else:
                e_p, a_p = ca.SX(kept.size, nx), ca.SX(kept.size, n_du)
            cols = slice(pl.u_node * nu, (pl.u_node + 1) * nu)
            a_p[:, cols] = a_p[:, cols] + ca.sparsify(ca.DM(g_k[:, nx:]))
            a_rows.append(a_p)
            e_rows.append(e_p)
            up.append(ca.DM(gv[kept]) - value)
            low = [
                -float(gv[j]) - value[p] if j >= 0 else ca.SX(-BIG)
                for p, j in enumerate(partner.tolist())
            ]
            lo.append(ca.vertcat(*low))
        a_all = ca.vertcat(*a_rows)
        self._m = int(a_all.shape[0])
        return a_all, ca.vertcat(*e_rows), ca.vertcat(*up), ca.vertcat(*lo)

    def _bind(self, fn: ca.Function) -> None:
        """Preallocate the arguments and results of ``fn`` and bind them to its buffer: one
        evaluation writes every preparation quantity into these arrays (no conversions)."""
        nx, nu, n, m = self.nlp.nx, self.nlp.nu, self.nlp.n, self._m
        n_du = self._n_du
        n_qp = self._n_qp = n_du + 2 * (n_du + m)
        self._fn = fn
        self._arg_x = np.zeros((n + 1, nx))  # column-major (nx, N + 1)
        self._arg_u = np.zeros((n, nu))
        self._arg_t = np.zeros(1)
        # the feedback's data [f; upper; lower; c1'd0; C2 d0 / 2] = qp0 + qp_d0 d0: f's and
        # the objective's rows are NumPy's
        self._qp0 = np.zeros(n_qp + 1 + nx)
        self._qp_d0 = np.zeros((n_qp + 1 + nx, nx))
        # [Phi | Gam | cc] (NumPy's copy) over [0 | I | 0]: one product gives [dx; du]
        self._r_ext = np.zeros(((n + 1) * nx + n_du, self._n_col))
        self._r_ext[(n + 1) * nx :, nx : nx + n_du] = np.eye(n_du)
        self._out = {
            "r": np.zeros((self._n_col, (n + 1) * nx)),  # column-major R: its transpose
            "gx": np.zeros((n + 1) * nx),
            "gu": np.zeros(n * nu),
            "scalars": np.zeros(2),
            "a_c": np.zeros((m, n_du)),  # column-major A_c': A_c row-major
            "b": self._qp0[n_du:n_qp],
            "d": self._qp_d0[n_du:n_qp],  # column-major D': D row-major
        }
        if self._exact:
            self._out["hess"] = np.zeros((n, (nx + nu) ** 2))
        buf: Any  # casadi.FunctionBuffer; its stubs want a byte size the binding derives
        buf, self._evaluate = fn.buffer()
        for i, arr in enumerate((self._arg_x, self._arg_u, self._arg_t)):
            buf.set_arg(i, arr.data)
        for i, arr in enumerate(self._out.values()):
            buf.set_res(i, arr.data)
        self._buffer = buf  # keeps the bound memory's owner alive

    def _gauss_newton_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Hxx (N + 1, nx, nx), Huu (N nu, N nu))`` of the Gauss-Newton Hessian: each
        ``blockdiag(2Q, 2R) h`` with eigenvalues at least ``hessian_min_eig`` (the Q and R
        blocks decouple), the terminal ``2P``; ``Huu`` block diagonal."""
        nx, nu, n = self.nlp.nx, self.nlp.nu, self.nlp.n
        block = np.zeros((nx + nu, nx + nu))
        block[:nx, :nx] = 2.0 * np.asarray(self.ocp.Q) * self.nlp.interval
        block[nx:, nx:] = 2.0 * np.asarray(self.ocp.R) * self.nlp.interval
        ev, evec = np.linalg.eigh(block)
        block = (evec * np.maximum(ev, self.settings.hessian_min_eig)) @ evec.T
        hxx = np.empty((n + 1, nx, nx))
        hxx[:n] = block[:nx, :nx]
        hxx[n] = 2.0 * np.asarray(self.ocp.P)
        huu = np.zeros((n, nu, n, nu))
        huu[np.arange(n), :, np.arange(n), :] = block[nx:, nx:]
        return hxx, huu.reshape(n * nu, n * nu)

    # ------------------------------------------------------------------ preparation
    def _linearisation_point(
        self, warm_start: Plan | None, shift: float, x_guess: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(X (N + 1, nx), U (N, nu))``: ``warm_start`` shifted by ``shift`` s
        (:meth:`ShootingNLP.guess` with ``X_0 = warm_start.x_at(shift)``), else ``x_guess``
        (or 0) held with ``u = 0``.

        A zero-order-hold plan on this solver's own grid shifted by a whole number ``s`` of
        intervals (the RTI's own plans at ``shift = h = T / N``) is taken as the index shift
        ``X_{min(k + s, N)}``, ``U_{min(k + s, N)}``: what the sampling gives, up to the
        rounding of the node times ``t_k + shift`` (``tests/test_rti.py``), without it.
        """
        nlp = self.nlp
        if warm_start is None or not bool(np.isfinite(warm_start.x).all()):
            x_first = np.zeros(nlp.nx) if x_guess is None else np.asarray(x_guess, dtype=float)
            return nlp.split(nlp.guess(x_first.reshape(nlp.nx), None, shift))
        steps = shift / nlp.interval
        whole = round(steps)
        if (
            warm_start.u_interp == "zoh"
            and abs(steps - whole) <= 1e-9
            and (
                warm_start.t is self._t_readonly  # this solver's own plans
                or (
                    warm_start.t.shape == self.t_grid.shape
                    and np.array_equal(warm_start.t, self.t_grid)
                )
            )
        ):
            rows = self._shift_rows.get(whole)
            if rows is None:
                rows = self._shift_rows.setdefault(
                    whole, np.minimum(np.arange(nlp.n + 1) + whole, nlp.n)
                )
            u_lin = np.minimum(np.maximum(warm_start.u[rows[:-1]], self._u_lo), self._u_hi)
            return warm_start.x[rows], u_lin
        return nlp.split(nlp.guess(warm_start.x_at(shift), warm_start, shift))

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
        self._prepared = None
        nx, nu, n = self.nlp.nx, self.nlp.nu, self.nlp.n
        shift = self.settings.warm_start_shift if shift is None else float(shift)
        x_lin, u_lin = self._linearisation_point(warm_start, shift, x_guess)
        self._arg_x[...] = x_lin
        self._arg_u[...] = u_lin
        self._arg_t[0] = t0
        self._evaluate()
        out = self._out
        r_ext = self._r_ext.copy()
        r = r_ext[: (n + 1) * nx]  # ((N + 1) nx, n_col), row-major
        r[...] = out["r"].T
        r3 = r.reshape(n + 1, nx, self._n_col)
        n_du, c = self._n_du, self._n_col - 1
        p, g = slice(0, nx), slice(nx, nx + n_du)
        if self._exact:
            nz = nx + nu
            hess = out["hess"].reshape(n, nz, nz)
            ev, evec = np.linalg.eigh(0.5 * (hess + hess.transpose(0, 2, 1)))
            ev = np.maximum(ev, self.settings.hessian_min_eig)
            hess = (evec * ev[:, None, :]) @ evec.transpose(0, 2, 1)
            hxx = np.concatenate([hess[:, :nx, :nx], self._hxx[n:]])
        else:
            hxx = self._hxx
        # [Phi | Gam | cc]' Hxx [Phi | Gam | cc] and [Phi | Gam | cc]' gx: two products
        m = r.T @ (hxx @ r3).reshape(-1, self._n_col)
        rg = r.T @ out["gx"]
        gc = m[g, p]
        lin_u = out["gu"]
        if self._exact:
            hux_r = hess[:, nx:, :nx] @ r3[:n]  # (N, nu, n_col): Hux [Phi | Gam | cc]
            cross = hux_r[:, :, g].reshape(n_du, n_du)  # row block k: Hux_k Gam_k
            hc = m[g, g] + cross + cross.T
            blocks = np.arange(n)
            hc.reshape(n, nu, n, nu)[blocks, :, blocks, :] += hess[:, nx:, nx:]
            gc = gc + hux_r[:, :, p].reshape(n_du, nx)
            lin_u = lin_u + hux_r[:, :, c].reshape(-1)
        else:
            hc = m[g, g] + self._huu
        hc = 0.5 * (hc + hc.T)
        qp0, qp_d0, n_qp = self._qp0, self._qp_d0, self._n_qp
        np.add(m[g, c] + rg[g], lin_u, out=qp0[:n_du])  # gc0
        qp_d0[:n_du] = gc
        qp_d0[n_qp] = m[p, c] + rg[p]  # c1
        np.multiply(m[p, p], 0.5, out=qp_d0[n_qp + 1 :])  # C2 / 2
        qp0, qp_d0 = qp0.copy(), qp_d0.copy()
        f, n_b = qp0[:n_du], n_du + self._m
        upper, lower = qp0[n_du : n_du + n_b], qp0[n_du + n_b : n_qp]
        total, defect_norm = out["scalars"]
        a_c = out["a_c"].copy()
        if self._model is None:
            self._model = daqp.Model()
            self._model.setup(hc, f, a_c, upper, lower, self._sense)
            self._model.settings = {"iter_limit": int(self.settings.qp_max_iter)}
        else:  # same dimensions; the explicit sense restarts from an empty active set
            self._model.update(
                H=hc,
                f=f,
                A=a_c if self._m else None,  # DAQP refuses an empty update
                bupper=upper,
                blower=lower,
                sense=self._sense,
            )
        self._prepared = _Prepared(
            x_lin=x_lin,
            u_plan=u_lin[self._u_plan_rows],
            r=r_ext,
            qp0=qp0,
            qp_d0=qp_d0,
            cost_lin=float(total) + 0.5 * float(m[c, c]) + float(rg[c]),
            hc=hc,
            a_c=a_c,
            defect_norm=float(defect_norm),
            time=0.0,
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
        n_du, n_b = self._n_du, self._n_du + self._m
        qp = prep.qp0 + prep.qp_d0 @ d0
        a_full = np.vstack([np.eye(n_du), prep.a_c])
        f, upper, lower = qp[:n_du], qp[n_du : n_du + n_b], qp[n_du + n_b : self._n_qp]
        return prep.hc.copy(), f, a_full, lower, upper

    def qp_model(self) -> Any:
        """The DAQP workspace the next :meth:`feedback` solves (set up by :meth:`prepare`);
        for the bench, which times DAQP alone on it. Raises RuntimeError: nothing prepared."""
        if self._prepared is None or self._model is None:
            raise RuntimeError("rti.qp_model needs a prepare first")
        return self._model

    # ------------------------------------------------------------------ feedback
    def feedback(self, x0: np.ndarray) -> Plan:
        """The QP of the last :meth:`prepare` at the measured ``x0 (nx,)``: the new iterate.

        ``solve_time`` is this feedback phase alone; ``multipliers`` holds
        ``preparation_time`` and ``feedback_time`` (s), the QP's ``qp_iterations``, the
        SQP step's ``step_norm`` and the linearisation point's ``defect_norm`` (model units;
        the status is ``"optimal"`` only when ``step_norm <= converged_tol``, else
        ``"iterate"``, see the module docstring).

        Raises:
            RuntimeError: nothing prepared.
        """
        start = time.perf_counter()
        prep = self._prepared
        if prep is None or self._model is None:
            raise RuntimeError("rti.feedback needs a prepare first")
        nx, nu = self.nlp.nx, self.nlp.nu
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (nx,) or not np.all(np.isfinite(x0)):
            msg = f"initial state must be {nx} finite numbers, got {x0}"
            return failed_plan(
                nx, nu, self.ocp.horizon, self.name, msg, time.perf_counter() - start
            )
        d0 = x0 - prep.x_lin[0]
        n_du, n_b = self._n_du, self._n_du + self._m
        n_qp = self._n_qp
        qp = prep.qp0 + prep.qp_d0 @ d0  # [f; upper; lower; c1'd0; C2 d0 / 2], one product
        self._model.update(f=qp[:n_du], bupper=qp[n_du : n_du + n_b], blower=qp[n_du + n_b : n_qp])
        du, fval, flag, info = self._model.solve()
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
        step_in = self._step_in  # [d0; du; 1]
        step_in[:nx] = d0
        step_in[nx:-1] = du
        dxu = prep.r @ step_in  # [dx; du]
        n_xs = prep.x_lin.size
        x = prep.x_lin + dxu[:n_xs].reshape(prep.x_lin.shape)
        u = prep.u_plan + du[self._u_plan_index]  # the last input held on the end node
        cost = prep.cost_lin + float(qp[n_qp] + d0 @ qp[n_qp + 1 :]) + float(fval)
        step = float(np.abs(dxu).max())
        converged = step <= self.settings.converged_tol
        iters = int(info["iterations"])
        kind = "converged SQP" if converged else "one SQP step (RTI)"
        x.setflags(write=False)
        u.setflags(write=False)
        elapsed = time.perf_counter() - start
        return Plan._trusted(  # fresh float arrays, read-only, no alias
            t=self._t_readonly,
            x=x,
            u=u,
            lam=None,
            cost=cost,
            status=SolveStatus.OPTIMAL if converged else SolveStatus.ITERATE,
            message=(f"{kind}: step {step:.3g}, DAQP {_DAQP_FLAGS[flag]} in {iters} iterations"),
            solve_time=elapsed,
            solver=self.name,
            u_interp="zoh",
            multipliers={
                "preparation_time": prep.time,
                "feedback_time": elapsed,
                "qp_iterations": float(iters),
                "step_norm": step,
                "defect_norm": prep.defect_norm,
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
