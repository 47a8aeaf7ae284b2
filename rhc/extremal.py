"""Neighbouring extremal paths: correcting a precomputed optimal plan for a perturbed start.

Along a nominal optimum ``(x*, u*, lam*)`` of the OCP (cost ``int x'Qx + u'Ru + x(T)'Px``,
``H = x'Qx + u'Ru + lam'f``, ``lam = dJ/dx``) a small change ``dx0`` of the initial state
changes the optimum, to first order, by the solution of a linear-quadratic problem
(Bryson & Ho, ch. 6). With the Hamiltonian derivatives evaluated along the plan,

    A = f_x - f_u Huu^-1 Hux,   B = f_u Huu^-1 f_u',   C = Hxx - Hxu Huu^-1 Hux,

the backward sweep ``-S' = S A + A'S - S B S + C``, ``S(T) = 2P`` gives ``dlam = S dx``,
and then

    dx' = (A - B S) dx,  dx(0) = dx0,      du = -Huu^-1 (Hux + f_u' S) dx.

The work is split as the thesis's Algorithm 1 needs it:

* :func:`prepare` (off-line, while the solve's deadline runs): the Hamiltonian derivatives on a
  refined grid, the Riccati sweep, the closed-loop feedback gains and the one-step propagators
  of the variational equation.
* :func:`correct` (on-line, at the application time): the forward integration of
  ``dx`` over ``[0, h]`` from the measured ``dx0``. The variational equation is linear, so
  its RK4 steps are matrices ``M_j`` and their products ``Phi_j`` are formed off-line; on-line
  the integration is one batched matrix-vector product per node, ``dx_j = Phi_j dx0``,
  ``du_j = -(G_j Phi_j) dx0`` -- the same RK4 recursion, reassociated (equal to round-off).

Numerics: every plan interval is split into substeps no longer than
``SweepSettings.max_step``. States and costates inside an interval are interpolated by cubic
Hermite polynomials (their derivatives ``f`` and ``-H_x`` come from the model), inputs by the
plan's own rule (linear or zero-order hold). The sweep is classical RK4 on those substeps with
the coefficient matrices evaluated at substep ends and midpoints, global error ``O(max_step^4)``
for smooth coefficients (exact coefficients for linear models; for the double integrator with
``T = 5`` and ``max_step = 0.02`` the relative error of ``S(0)`` is below ``1e-9``). The forward
part uses the same RK4 scheme; because the variational equation is linear, the RK4 step is a
matrix ``M_j`` computed off-line, so on-line ``dx_j = Phi_j dx0`` reproduces RK4 (to
round-off).

Input bounds (beyond the thesis, whose Assumption 2 excludes them), ``SweepSettings.variant``:

* ``"unconstrained"``: the formulas above; the corrected input may leave the box.
* ``"saturate"``: the unconstrained ``du``, then ``u* + du`` clipped to the box.
* ``"active_set"``: where an input of the nominal plan is at a bound, it is held there
  (``du_j = 0``, its bound multiplier absorbs ``H_uj``); the sweep runs with those inputs
  removed, i.e. ``Huu^-1`` replaced by ``E (E' Huu E)^-1 E'`` with ``E`` selecting the free
  inputs at each time. This is the first-order sensitivity of the constrained optimum under
  strict complementarity (the active set does not change for small ``dx0``); the result is
  clipped to the box as a safeguard for free inputs pushed past a bound.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from rhc.costates import costates_by_adjoint
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus

VARIANTS = ("unconstrained", "saturate", "active_set")
"""Correction variants; see the module docstring."""


@dataclass(frozen=True)
class SweepSettings:
    """Numerics of the off-line part.

    Attributes:
        variant: One of :data:`VARIANTS`.
        max_step: Longest RK4 substep of the sweep and of the forward part, in s.
        active_tol: An input within this distance of a finite bound (input units) counts as
            active in the nominal plan (``"active_set"`` only).
    """

    variant: str = "unconstrained"
    max_step: float = 0.02
    active_tol: float = 1e-6

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(
                f"SweepSettings.variant must be one of {VARIANTS}, got {self.variant!r}"
            )
        if not self.max_step > 0:
            raise ValueError(f"SweepSettings.max_step must be > 0 s, got {self.max_step}")
        if not self.active_tol >= 0:
            raise ValueError(f"SweepSettings.active_tol must be >= 0, got {self.active_tol}")


DATA_MEMO_SIZE = 8
"""Constant-coefficient results :func:`prepare` keeps per :class:`Hamiltonian` (oldest dropped)."""


class Hamiltonian:
    """The Hamiltonian derivatives of one OCP as a CasADi function, built once.

    ``derivs(x, u, lam) -> (f, fx, fu, Hx, Hxx, Hxu, Huu)`` with ``H = x'Qx + u'Ru + lam'f``;
    shapes ``f (nx,)``, ``fx (nx, nx)``, ``fu (nx, nu)``, ``Hx (nx,)``, ``Hxx (nx, nx)``,
    ``Hxu (nx, nu)``, ``Huu (nu, nu)``. Evaluated along a grid through ``.map``.
    """

    def __init__(self, ocp: OCP) -> None:
        if not isinstance(ocp, OCP):
            raise TypeError(f"Hamiltonian needs an rhc.ocp.OCP, got {type(ocp).__name__}")
        self.ocp = ocp
        nx, nu = ocp.model.nx, ocp.model.nu
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", nu)
        lam = ca.SX.sym("lam", nx)
        f = ocp.model.f(x, u)
        q = ca.DM(np.asarray(ocp.Q))
        r = ca.DM(np.asarray(ocp.R))
        h = ca.mtimes([x.T, q, x]) + ca.mtimes([u.T, r, u]) + ca.dot(lam, f)
        hx = ca.gradient(h, x)
        hu = ca.gradient(h, u)
        outs = [
            f,
            ca.jacobian(f, x),
            ca.jacobian(f, u),
            hx,
            ca.jacobian(hx, x),
            ca.jacobian(hx, u),
            ca.jacobian(hu, u),
        ]
        names = ["f", "fx", "fu", "Hx", "Hxx", "Hxu", "Huu"]
        self.derivs = ca.Function(
            f"{ocp.model.name}_hamiltonian_derivs", [x, u, lam], outs, ["x", "u", "lam"], names
        )
        second = ca.vertcat(*[ca.vec(o) for o in outs[4:]])
        self.needs_costates = bool(ca.depends_on(second, lam))
        """True when the second derivatives depend on ``lam`` (nonlinear ``f``)."""
        self._mapped: dict[int, ca.Function] = {}
        self._sweep_memo: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]] | None = None
        """Last sweep's coefficients and results (see :func:`prepare`)."""
        self._data_memo: dict[tuple[Any, ...], dict[str, Any]] = {}
        """Constant-coefficient case: :func:`prepare`'s arrays by (plan grid, settings, free
        masks); see :func:`prepare`."""

    def evaluate(self, x: np.ndarray, u: np.ndarray, lam: np.ndarray) -> dict[str, np.ndarray]:
        """Evaluate at ``N`` points: ``x (N, nx)``, ``u (N, nu)``, ``lam (N, nx)``.

        Returns arrays ``f (N, nx)``, ``fx (N, nx, nx)``, ``fu (N, nx, nu)``, ``Hx (N, nx)``,
        ``Hxx (N, nx, nx)``, ``Hxu (N, nx, nu)``, ``Huu (N, nu, nu)``.
        """
        n = x.shape[0]
        fn = self._mapped.get(n)
        if fn is None:
            fn = self.derivs.map(n)
            self._mapped[n] = fn
        res = fn(x.T, u.T, lam.T)
        nx, nu = self.ocp.model.nx, self.ocp.model.nu
        shapes = {
            "f": (nx,),
            "fx": (nx, nx),
            "fu": (nx, nu),
            "Hx": (nx,),
            "Hxx": (nx, nx),
            "Hxu": (nx, nu),
            "Huu": (nu, nu),
        }
        out = {}
        for name, val in zip(shapes, res, strict=True):
            arr = np.asarray(val, dtype=float)
            shp = shapes[name]
            # CasADi stacks mapped matrix outputs horizontally: (rows, n * cols), column-major.
            cols = shp[1] if len(shp) == 2 else 1
            arr = arr.reshape(shp[0], n, cols).transpose(1, 0, 2)
            out[name] = arr[:, :, 0] if len(shp) == 1 else arr
        return out


@dataclass(frozen=True)
class CorrectionData:
    """The off-line part of a correction, for one nominal plan.

    Attributes:
        plan: The nominal plan.
        variant: Correction variant (see :data:`VARIANTS`).
        t: Substep nodes ``(M+1,)`` in s of plan time, containing every plan grid time.
        S: Sweep solution ``(M+1, nx, nx)`` at ``t`` (``dlam = S dx``).
        gain: Feedback gains ``(M+1, nu, nx)``, ``du = -gain @ dx``.
        propagator: RK4 step matrices ``(M, nx, nx)`` of ``dx' = (A - B S) dx``.
        free: Free-input masks ``(M+1, nu)`` at ``t`` (all True unless ``"active_set"``).
        transition: ``Phi_j = M_{j-1} ... M_0`` ``(M+1, nx, nx)``: ``dx(t_j) = Phi_j dx0``.
        gain_transition: ``gain_j @ Phi_j`` ``(M+1, nu, nx)``: ``du(t_j) = -(gain Phi)_j dx0``.
        u_lb: Lower input bound ``(nu,)`` (``-inf`` where none).
        u_ub: Upper input bound ``(nu,)``.
        sweep_time: Wall time of :func:`prepare` in s.
    """

    plan: Plan
    variant: str
    t: np.ndarray
    S: np.ndarray
    gain: np.ndarray
    propagator: np.ndarray
    free: np.ndarray
    transition: np.ndarray
    gain_transition: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray
    sweep_time: float

    def nodes_until(self, h: float) -> int:
        """Index of the first node at or after plan time ``h`` (clamped to the last node)."""
        i = int(self.t.searchsorted(h - 1e-12, side="left"))
        return min(i, len(self.t) - 1)


@dataclass(frozen=True)
class Correction:
    """The on-line part: ``du`` on ``[0, h]`` for one measured ``dx0``.

    Attributes:
        data: The off-line part it was computed from.
        dx0: Initial state mismatch ``(nx,)`` (actual minus predicted).
        t: Nodes ``(m+1,)`` in s of plan time covering ``[0, h]``.
        dx: State deviations ``(m+1, nx)`` at ``t``.
        du: Unclipped input corrections ``(m+1, nu)`` at ``t``.
        compute_time: Wall time of :func:`correct` in s.
    """

    data: CorrectionData
    dx0: np.ndarray
    t: np.ndarray
    dx: np.ndarray
    du: np.ndarray
    compute_time: float
    _zero: bool = field(default=False, repr=False)

    @property
    def du_max(self) -> float:
        """Largest ``|du_i|`` over the nodes (input units)."""
        return float(np.max(np.abs(self.du))) if self.du.size else 0.0

    def du_at(self, tau: float) -> np.ndarray:
        """Unclipped ``du (nu,)`` at plan time ``tau`` (linear between nodes, held after)."""
        return np.array([np.interp(tau, self.t, col) for col in self.du.T])

    def u_at(self, tau: float) -> np.ndarray:
        """Corrected input ``(nu,)`` at plan time ``tau``: ``u*(tau) + du(tau)``, clipped to
        the box for the bound-aware variants. Zero ``dx0`` gives exactly ``u*(tau)``."""
        u_nom = self.data.plan.u_at(tau)
        if self._zero:
            return u_nom
        u = u_nom + self.du_at(tau)
        if self.data.variant != "unconstrained":
            u = np.clip(u, self.data.u_lb, self.data.u_ub)
        return u


def _hermite(
    y0: np.ndarray, y1: np.ndarray, d0: np.ndarray, d1: np.ndarray, dt: np.ndarray, s: np.ndarray
) -> np.ndarray:
    """Cubic Hermite interpolation on intervals: values ``y0, y1 (N, n)``, slopes ``d0, d1``,
    lengths ``dt (N,)``, fractions ``s (N,)`` in ``[0, 1]``; returns ``(N, n)``."""
    s = s[:, None]
    dt = dt[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * y0 + h10 * dt * d0 + h01 * y1 + h11 * dt * d1


def _plan_costates(plan: Plan, ham: Hamiltonian) -> np.ndarray:
    if plan.lam is not None:
        return np.asarray(plan.lam, dtype=float)
    if not ham.needs_costates:
        # Linear model: the second derivatives of H do not depend on lam.
        return np.zeros_like(plan.x)
    return costates_by_adjoint(ham.ocp, plan.t, plan.x, plan.u, plan.u_interp)


def _masked_inverse(huu: np.ndarray, free: np.ndarray) -> np.ndarray:
    """``E (E' Huu E)^-1 E'`` per point: ``huu (N, nu, nu)``, ``free (N, nu)`` bool."""
    if free.all():  # no input held at a bound: the plain inverse (np.unique is slow)
        return np.linalg.inv(huu)
    out = np.zeros_like(huu)
    patterns, inverse = np.unique(free, axis=0, return_inverse=True)
    for k, pat in enumerate(patterns):
        rows = np.flatnonzero(inverse.reshape(-1) == k)
        idx = np.flatnonzero(pat)
        if idx.size == 0:
            continue
        sub = huu[rows][:, idx][:, :, idx]
        inv = np.linalg.inv(sub)
        block = np.zeros((rows.size, huu.shape[1], huu.shape[2]))
        block[:, idx[:, None], idx[None, :]] = inv
        out[rows] = block
    return out


def _riccati_rhs(s: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``S' = -(S A + A'S - S B S + C)`` for one point."""
    return -(s @ a + a.T @ s - s @ b @ s + c)


def _sweep(
    coefficients: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    p: np.ndarray,
    nx: int,
    m: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Backward Riccati sweep and forward propagators on ``m`` substeps.

    ``coefficients = (A, B, C, hsub)``: ``A, B, C`` ``(3m, nx, nx)`` at substep starts, midpoints
    and ends (in that order), ``hsub (m,)`` substep lengths in s; ``p`` the terminal weight.
    Returns ``S (m+1, nx, nx)``, the RK4 step matrices ``M (m, nx, nx)`` of
    ``dx' = (A - B S) dx`` and their products ``Phi (m+1, nx, nx)``.
    """
    a_mat, b_mat, c_mat, hsub = coefficients
    a0, am, a1 = a_mat[:m], a_mat[m : 2 * m], a_mat[2 * m :]
    b0, bm, b1 = b_mat[:m], b_mat[m : 2 * m], b_mat[2 * m :]
    c0, cm, c1 = c_mat[:m], c_mat[m : 2 * m], c_mat[2 * m :]
    # Backward RK4 sweep, S(T) = 2P.
    s_nodes = np.empty((m + 1, nx, nx))
    s_nodes[m] = 2.0 * p
    for j in range(m - 1, -1, -1):
        hneg = -hsub[j]
        s1 = s_nodes[j + 1]
        k1 = _riccati_rhs(s1, a1[j], b1[j], c1[j])
        k2 = _riccati_rhs(s1 + 0.5 * hneg * k1, am[j], bm[j], cm[j])
        k3 = _riccati_rhs(s1 + 0.5 * hneg * k2, am[j], bm[j], cm[j])
        k4 = _riccati_rhs(s1 + hneg * k3, a0[j], b0[j], c0[j])
        s0 = s1 + hneg / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        s_nodes[j] = 0.5 * (s0 + s0.T)

    # S at substep starts, midpoints (Hermite with S' from the Riccati equation) and ends.
    sd0 = np.stack([_riccati_rhs(s_nodes[j], a0[j], b0[j], c0[j]) for j in range(m)])
    sd1 = np.stack([_riccati_rhs(s_nodes[j + 1], a1[j], b1[j], c1[j]) for j in range(m)])
    s_mid = 0.5 * (s_nodes[:m] + s_nodes[1:]) + hsub[:, None, None] / 8.0 * (sd0 - sd1)
    acl0 = a0 - b0 @ s_nodes[:m]
    aclm = am - bm @ s_mid
    acl1 = a1 - b1 @ s_nodes[1:]
    eye = np.eye(nx)
    hs = hsub[:, None, None]
    k1m = acl0
    k2m = aclm @ (eye + 0.5 * hs * k1m)
    k3m = aclm @ (eye + 0.5 * hs * k2m)
    k4m = acl1 @ (eye + hs * k3m)
    propagator = eye + hs / 6.0 * (k1m + 2 * k2m + 2 * k3m + k4m)

    # Products of the RK4 step matrices, Phi_j = M_{j-1} ... M_0, so the forward part is
    # dx_j = Phi_j dx0 (the same RK4 integration, batched).
    transition = np.empty((m + 1, nx, nx))
    transition[0] = eye
    for j in range(m):
        transition[j + 1] = propagator[j] @ transition[j]
    return s_nodes, propagator, transition


def prepare(plan: Plan, ham: Hamiltonian, settings: SweepSettings | None = None) -> CorrectionData:
    """Off-line part: Hamiltonian derivatives along ``plan``, backward sweep, gains, propagators.

    Args:
        plan: Nominal optimal plan of ``ham.ocp`` (its ``t`` starts at 0). Costates are taken
            from ``plan.lam``; for a linear model they are not needed.
        ham: Hamiltonian derivatives of the plan's OCP (build once, reuse).
        settings: Variant and numerics.

    Returns:
        The data :func:`correct` needs; ``sweep_time`` is this call's wall time in s.

    With constant coefficients (a linear model, quadratic cost) the result depends only on the
    plan's time grid, ``settings`` and the free-input masks: ``ham`` keeps the last
    :data:`DATA_MEMO_SIZE` results and a call with equal ones returns their (read-only)
    arrays, bit for bit what a fresh computation gives, without the sweep's arithmetic (the
    receding-horizon plans of one controller share their grid, so every period after the
    first costs about a tenth).
    """
    start = time.perf_counter()
    settings = settings or SweepSettings()
    ocp = ham.ocp
    nx, nu = ocp.model.nx, ocp.model.nu
    if ocp.terminal_constraint is not None:
        raise ValueError(
            "the neighbouring-extremal sweep assumes no terminal equality (S(T) = 2P); "
            "this OCP has a terminal_constraint"
        )
    if plan.x.shape[1] != nx or plan.u.shape[1] != nu:
        raise ValueError(
            f"plan has x {plan.x.shape}, u {plan.u.shape}; the OCP needs nx={nx}, nu={nu}"
        )
    t = np.asarray(plan.t, dtype=float)
    x = np.asarray(plan.x, dtype=float)
    u = np.asarray(plan.u, dtype=float)
    # A linear model with the quadratic cost: every second derivative of H is a constant, the
    # same at every point of every plan; it is evaluated once, not along the refined grid.
    constant = ocp.model.is_linear and not ham.needs_costates
    if not constant:
        lam = _plan_costates(plan, ham)
        # Node derivatives for the Hermite interpolation of x and lam.
        node = ham.evaluate(x, u, lam)
        xdot, lamdot = node["f"], -node["Hx"]

    # Substeps: plan interval i is split into n_i equal parts.
    dts = np.diff(t)
    if np.any(dts <= 0):
        raise ValueError(f"plan time grid must be strictly increasing, got {t.tolist()}")
    n_sub = np.maximum(1, np.ceil(dts / settings.max_step - 1e-9).astype(int))
    interval = np.repeat(np.arange(len(dts)), n_sub)
    j_in = np.arange(interval.size) - np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
    frac0 = j_in / n_sub[interval]
    frac1 = (j_in + 1) / n_sub[interval]
    m = interval.size
    # Evaluation points per substep: start, midpoint, end (interval-local, so a zero-order
    # hold input uses its left limit at the interval end).
    fr = np.concatenate([frac0, 0.5 * (frac0 + frac1), frac1])
    iv = np.tile(interval, 3)
    if plan.u_interp == "zoh":
        ue = u[iv]
    else:
        ue = u[iv] + fr[:, None] * (u[iv + 1] - u[iv])
    lb, ub = ocp.lower_bound(), ocp.upper_bound()
    if settings.variant == "active_set":
        at_bound = (ue <= lb + settings.active_tol) | (ue >= ub - settings.active_tol)
        free = ~at_bound
    else:
        free = np.ones_like(ue, dtype=bool)
    # Constant coefficients: everything below is a function of the plan grid, the settings and
    # the free masks alone (the bounds, P and the derivatives are fixed on ``ham``), so equal
    # inputs give the arrays of the earlier call, bit for bit.
    memo_key = (t.tobytes(), settings, free.tobytes()) if constant else None
    kept = ham._data_memo.get(memo_key) if memo_key is not None else None
    if kept is not None:
        return CorrectionData(plan=plan, **kept, sweep_time=time.perf_counter() - start)

    if constant:
        one = ham.evaluate(np.zeros((1, nx)), np.zeros((1, nu)), np.zeros((1, nx)))
        ev = {k: np.broadcast_to(v, (iv.size, *v.shape[1:])) for k, v in one.items()}
    else:
        xe = _hermite(x[iv], x[iv + 1], xdot[iv], xdot[iv + 1], dts[iv], fr)
        le = _hermite(lam[iv], lam[iv + 1], lamdot[iv], lamdot[iv + 1], dts[iv], fr)
        ev = ham.evaluate(xe, ue, le)
    w = _masked_inverse(ev["Huu"], free)
    fu, hxu = ev["fu"], ev["Hxu"]
    hux = np.transpose(hxu, (0, 2, 1))
    a_mat = ev["fx"] - fu @ w @ hux
    b_mat = fu @ w @ np.transpose(fu, (0, 2, 1))
    c_mat = ev["Hxx"] - hxu @ w @ hux
    c_mat = 0.5 * (c_mat + np.transpose(c_mat, (0, 2, 1)))
    hsub = dts[interval] / n_sub[interval]

    # The sweep and the propagators depend only on the coefficients along the substeps. For a
    # linear model (and an unchanged active set) they are the same for every plan, so the last
    # result is kept on ``ham`` and reused when the coefficients are bitwise equal.
    key = (a_mat, b_mat, c_mat, hsub)
    memo = ham._sweep_memo
    if memo is not None and all(
        k.shape == m_.shape and np.array_equal(k, m_) for k, m_ in zip(key, memo[0], strict=True)
    ):
        s_nodes, propagator, transition = memo[1]
    else:
        s_nodes, propagator, transition = _sweep(key, np.asarray(ocp.P, dtype=float), nx, m)
        for arr in (s_nodes, propagator, transition):
            arr.setflags(write=False)
        ham._sweep_memo = (tuple(np.array(k) for k in key), (s_nodes, propagator, transition))

    # Gains at the nodes: node j < M uses the substep-start coefficients, node M the end.
    w_n = np.concatenate([w[:m], w[2 * m + m - 1 : 2 * m + m]])
    fu_n = np.concatenate([fu[:m], fu[3 * m - 1 : 3 * m]])
    hux_n = np.concatenate([hux[:m], hux[3 * m - 1 : 3 * m]])
    gain = w_n @ (hux_n + np.transpose(fu_n, (0, 2, 1)) @ s_nodes)
    free_n = np.concatenate([free[:m], free[3 * m - 1 : 3 * m]])
    t_nodes = np.concatenate([t[interval] + frac0 * dts[interval], [t[-1]]])

    gain_transition = gain @ transition
    if not np.all(np.isfinite(gain_transition)):  # e.g. a conjugate point: S escapes
        raise RuntimeError(
            "the Riccati sweep diverged along the plan (C = Hxx - Hxu Huu^-1 Hux is not "
            "positive enough there); no neighbouring-extremal correction exists"
        )

    for arr in (t_nodes, gain, free_n, gain_transition, lb, ub):
        arr.setflags(write=False)
    fields = {
        "variant": settings.variant,
        "t": t_nodes,
        "S": s_nodes,
        "gain": gain,
        "propagator": propagator,
        "free": free_n,
        "transition": transition,
        "gain_transition": gain_transition,
        "u_lb": lb,
        "u_ub": ub,
    }
    if memo_key is not None:
        if len(ham._data_memo) >= DATA_MEMO_SIZE:
            ham._data_memo.pop(next(iter(ham._data_memo)))
        ham._data_memo[memo_key] = fields
    return CorrectionData(plan=plan, **fields, sweep_time=time.perf_counter() - start)


def correct(data: CorrectionData, dx0: np.ndarray, h: float) -> Correction:
    """On-line part: forward-integrate ``dx`` from ``dx0`` over ``[0, h]`` and form ``du``.

    Args:
        data: Output of :func:`prepare` for the plan being applied.
        dx0: Initial state mismatch ``(nx,)``: actual minus predicted state at plan time 0.
        h: Span in s of plan time to cover (the execution period; ``T`` for the whole plan).

    Returns:
        ``du`` on the nodes covering ``[0, h]``; ``Correction.u_at`` evaluates the input.
        A zero ``dx0`` gives exactly zero ``du`` and the nominal input.
    """
    start = time.perf_counter()
    dx0 = np.asarray(dx0, dtype=float).reshape(-1)
    nx = data.S.shape[1]
    if dx0.shape != (nx,):
        raise ValueError(f"dx0 must have shape ({nx},), got {dx0.shape}")
    if not np.isfinite(dx0).all():
        raise ValueError(f"dx0 must be finite, got {dx0.tolist()}")
    if not h >= 0:
        raise ValueError(f"correction span h must be >= 0 s, got {h}")
    m = data.nodes_until(h)
    # Stacked 2D products (one matrix-vector product each) instead of batched 3D matmuls.
    nu = data.gain.shape[1]
    dx = (data.transition[: m + 1].reshape(-1, nx) @ dx0).reshape(m + 1, nx)
    du = (data.gain_transition[: m + 1].reshape(-1, nx) @ -dx0).reshape(m + 1, nu)
    zero = not dx0.any()
    if zero:
        du = np.zeros_like(du)
    return Correction(
        data=data,
        dx0=dx0,
        t=data.t[: m + 1],
        dx=dx,
        du=du,
        compute_time=time.perf_counter() - start,
        _zero=zero,
    )


def corrected_plan(data: CorrectionData, dx0: np.ndarray) -> Plan:
    """The whole corrected plan on the sweep nodes: ``x* + dx``, ``u* + du`` (clipped for the
    bound-aware variants), ``lam* + S dx``. For inspection and tests; the controller only needs
    :func:`correct` over one period.
    """
    corr = correct(data, dx0, data.plan.horizon)
    plan = data.plan
    t = corr.t
    x_nom = np.column_stack([np.interp(t, plan.t, c) for c in plan.x.T])
    u_new = np.vstack([corr.u_at(tau) for tau in t])
    lam_new = None
    if plan.lam is not None:
        lam_nom = np.column_stack([np.interp(t, plan.t, c) for c in plan.lam.T])
        lam_new = lam_nom + np.einsum("kij,kj->ki", data.S[: len(t)], corr.dx)
    return Plan(
        t=t,
        x=x_nom + corr.dx,
        u=u_new,
        lam=lam_new,
        cost=float("nan"),
        status=SolveStatus.OPTIMAL,
        message=f"neighbouring-extremal correction ({data.variant}) of {plan.solver}",
        solve_time=corr.compute_time,
        solver=plan.solver + "+extremal",
        u_interp="linear",
    )
