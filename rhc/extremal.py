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
Hermite polynomials (their derivatives ``f`` and ``-H_x`` come from the model, ``H_x`` with the
reference term ``-2 Q x_r`` of a tracking OCP), inputs by the plan's own rule (linear or
zero-order hold; a held input's interval uses its own input at both ends). The coefficient
matrices are evaluated at substep starts, midpoints and ends. Two methods,
``SweepSettings.method``:

* ``"rk4"`` (default): classical RK4 of the Riccati equation on the substeps, global error
  ``O(max_step^4)`` for smooth coefficients (exact coefficients for linear models; for the
  double integrator with ``T = 5`` and ``max_step = 0.02`` the relative error of ``S(0)`` is
  below ``1e-9``). The forward part uses the same RK4 scheme; because the variational
  equation is linear, the RK4 step is a matrix ``M_j`` computed off-line, so on-line
  ``dx_j = Phi_j dx0`` reproduces RK4 (to round-off). Explicit: the step must resolve the
  Riccati equation's fastest rate (``2 |B S|`` near ``T``), or the sweep overflows.
* ``"magnus"``: the sweep done on the transition matrix of the linear Hamiltonian system
  ``d/dt [dx; dlam] = [[A, -B], [-C, -A']] [dx; dlam]`` (``dlam = S dx``). Each substep's
  backward transition is ``exp(-Omega)`` with the fourth-order Magnus exponent
  ``Omega = h/6 (H_0 + 4 H_m + H_1) - h^2/12 [H_0, H_1]`` (batched Taylor exponential with
  scaling and squaring); ``S`` follows by the Moebius map
  ``S_j = (Psi_21 + Psi_22 S_e)(Psi_11 + Psi_12 S_e)^-1`` from a later node ``e`` with
  ``Psi`` the product of the substep transitions in between (Davison-Maki, restarted every
  ``k`` substeps so that the blocks stay well conditioned, :data:`MOBIUS_MAX_COND`; the
  sequential part is then a few dozen small steps), and the forward transition from the same
  blocks: ``dx_j = X_j dx_e`` with ``X_j = Psi_11 + Psi_12 S_e``. Exact for piecewise-constant
  coefficients at any step length, fourth order otherwise, and stable however stiff the
  Riccati equation is: the step is chosen for the accuracy of the coefficients and of the
  nodes the correction is interpolated on, not for stability.

Input bounds (beyond the thesis, whose Assumption 2 excludes them), ``SweepSettings.variant``:

* ``"unconstrained"``: the formulas above; the corrected input may leave the box.
* ``"saturate"``: the unconstrained ``du``, then ``u* + du`` clipped to the box.
* ``"active_set"``: where an input of the nominal plan is at a bound, it is held there
  (``du_j = 0``, its bound multiplier absorbs ``H_uj``); the sweep runs with those inputs
  removed, i.e. ``Huu^-1`` replaced by ``E (E' Huu E)^-1 E'`` with ``E`` selecting the free
  inputs at each time. This is the first-order sensitivity of the constrained optimum under
  strict complementarity (the active set does not change for small ``dx0``); the result is
  clipped to the box as a safeguard for free inputs pushed past a bound.
  The OCP's input-only linear rows ``G_u u <= g`` (``OCP.G`` rows without a state part, e.g.
  the wheel torques of :func:`rhc.ocp.differential_drive_rows`) are treated the same way: a
  row active in the nominal plan (within ``active_tol``) is an equality of the correction,
  ``G_A du = 0``, so with the active bounds ``C_A du = 0`` and ``Huu^-1`` becomes
  ``Z (Z' Huu Z)^-1 Z'`` with ``Z`` a null-space basis of ``C_A``. The safeguard then also holds
  the rows: the step from ``u*`` to the clipped input is shortened until no row is exceeded
  (``u*`` itself satisfies them). Rows with a state part (wheel speeds) are state constraints
  and are not part of the correction.
"""

from __future__ import annotations

import math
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
METHODS = ("rk4", "magnus")
"""Integrators of the sweep; see the module docstring."""
MOBIUS_MAX_COND = 1e5
"""``"magnus"``: the Moebius map restarts from the current ``S`` every ``k`` substeps,
``k = isqrt(M)`` first, divided by 4 while a block ``X_j`` has a 1-norm condition number
above this (the map then loses at most about 5 of its 16 digits)."""


@dataclass(frozen=True)
class SweepSettings:
    """Numerics of the off-line part.

    Attributes:
        variant: One of :data:`VARIANTS`.
        max_step: Longest substep of the sweep and of the forward part, in s (the correction's
            nodes are the substep ends).
        active_tol: An input within this distance of a finite bound (input units) counts as
            active in the nominal plan (``"active_set"`` only).
        method: Integrator of the sweep, one of :data:`METHODS`.
    """

    variant: str = "unconstrained"
    max_step: float = 0.02
    active_tol: float = 1e-6
    method: str = "rk4"

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(
                f"SweepSettings.variant must be one of {VARIANTS}, got {self.variant!r}"
            )
        if self.method not in METHODS:
            raise ValueError(f"SweepSettings.method must be one of {METHODS}, got {self.method!r}")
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
        self._mapped: dict[int, tuple[ca.Function, list[tuple[tuple[int, int], np.ndarray]]]] = {}
        self._sweep_memo: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], str] | None = None
        """Last sweep's coefficients, results and method (see :func:`prepare`)."""
        self._reference_map: dict[int, ca.Function] = {}
        self._data_memo: dict[tuple[Any, ...], dict[str, Any]] = {}
        """Constant-coefficient case: :func:`prepare`'s arrays by (plan grid, settings, free
        masks); see :func:`prepare`."""

    def evaluate(self, x: np.ndarray, u: np.ndarray, lam: np.ndarray) -> dict[str, np.ndarray]:
        """Evaluate at ``N`` points: ``x (N, nx)``, ``u (N, nu)``, ``lam (N, nx)``.

        Returns arrays ``f (N, nx)``, ``fx (N, nx, nx)``, ``fu (N, nx, nu)``, ``Hx (N, nx)``,
        ``Hxx (N, nx, nx)``, ``Hxu (N, nx, nu)``, ``Huu (N, nu, nu)``.
        """
        n = x.shape[0]
        mapped = self._mapped.get(n)
        if mapped is None:
            fn = self.derivs.map(n)
            # Where each output's structural nonzeros go in its dense column-major array: the
            # DM -> NumPy conversion then copies only the nonzeros (the same values, and exact
            # zeros elsewhere, as a dense conversion; several times faster on a long grid).
            places = []
            for i in range(fn.n_out()):
                sp = fn.sparsity_out(i)
                nz_rows, nz_cols = sp.get_triplet()
                flat = np.ravel_multi_index(
                    (np.asarray(nz_rows, dtype=np.intp), np.asarray(nz_cols, dtype=np.intp)),
                    sp.shape,
                    order="F",
                )
                places.append((sp.shape, flat))
            mapped = (fn, places)
            self._mapped[n] = mapped
        fn, places = mapped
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
        for name, val, (shape, flat) in zip(shapes, res, places, strict=True):
            dense = np.zeros(shape[0] * shape[1])
            dense[flat] = val.nonzeros()
            shp = shapes[name]
            # CasADi stacks mapped matrix outputs horizontally: (rows, n * cols), column-major.
            cols = shp[1] if len(shp) == 2 else 1
            arr = dense.reshape(shape, order="F").reshape(shp[0], n, cols).transpose(1, 0, 2)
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
        row_u: Input-only rows ``G_u (r, nu)`` the corrected input is held to (``"active_set"``
            on an OCP with such rows; ``(0, nu)`` otherwise).
        row_g: Their bounds ``g (r,)``.
        active_rows: Masks ``(M+1, r)`` at ``t`` of the rows active in the nominal plan.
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
    row_u: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    row_g: np.ndarray = field(default_factory=lambda: np.zeros(0))
    active_rows: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))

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
        if self.data.row_u.shape[0]:
            u = hold_rows(u_nom[None], u[None], self.data.row_u, self.data.row_g)[0]
        return u


def input_rows(ocp: OCP) -> tuple[np.ndarray, np.ndarray]:
    """The OCP's input-only linear rows: ``(G_u (r, nu), g (r,))`` of the rows of ``OCP.G``
    without a state part (``r = 0`` when there are none)."""
    nx, nu = ocp.model.nx, ocp.model.nu
    if ocp.G is None or ocp.g is None:
        return np.zeros((0, nu)), np.zeros(0)
    sel = ~np.any(ocp.G[:, :nx] != 0, axis=1) & np.any(ocp.G[:, nx:] != 0, axis=1)
    return np.array(ocp.G[sel, nx:]), np.array(ocp.g[sel])


def hold_rows(u_nom: np.ndarray, u: np.ndarray, row_u: np.ndarray, row_g: np.ndarray) -> np.ndarray:
    """``u* + s (u - u*)`` with the largest ``s`` in ``[0, 1]`` that keeps ``G_u u <= g``,
    row by row of ``u_nom, u (n, nu)`` (``row_u (r, nu)``, ``row_g (r,)``). A convex
    combination of ``u*`` and ``u``: a box both satisfy still holds. Elementwise arithmetic
    only, so one row gives bit for bit what it gives inside a stack."""
    step = u - u_nom
    slack = row_g[None, :] - (u_nom[:, None, :] * row_u[None]).sum(axis=-1)  # (n, r)
    rise = (step[:, None, :] * row_u[None]).sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(rise > 0, np.maximum(slack, 0.0) / rise, np.inf)
    scale = np.minimum(1.0, ratio.min(axis=1, initial=np.inf))
    return np.where((scale < 1.0)[:, None], u_nom + scale[:, None] * step, u)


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


def _plan_costates(plan: Plan, ham: Hamiltonian, t0: float) -> np.ndarray:
    if plan.lam is not None:
        return np.asarray(plan.lam, dtype=float)
    if not ham.needs_costates:
        # Linear model: the second derivatives of H do not depend on lam.
        return np.zeros_like(plan.x)
    return costates_by_adjoint(ham.ocp, plan.t, plan.x, plan.u, plan.u_interp, t0=t0)


def _slopes(
    ham: Hamiltonian, t: np.ndarray, x: np.ndarray, u: np.ndarray, lam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(x', lam')`` ``(N, nx)`` each at ``N`` points of absolute times ``t (N,)`` in s:
    ``f`` and ``-H_x``, the latter with ``+ 2 Q x_r(t)`` of a tracking OCP (``H`` of
    :class:`Hamiltonian` is the regulation one; the reference shifts only ``H_x``, ``H_u``)."""
    ev = ham.evaluate(x, u, lam)
    lamdot = -ev["Hx"]
    reference = ham.ocp.reference
    if reference is not None:
        n = len(t)
        fn = ham._reference_map.get(n)
        if fn is None:
            fn = reference.fn.map(n)
            ham._reference_map[n] = fn
        x_ref = np.asarray(fn(np.asarray(t, dtype=float).reshape(1, -1))[0], dtype=float).T
        lamdot = lamdot + 2.0 * x_ref @ np.asarray(ham.ocp.Q)
    return ev["f"], lamdot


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


def _projected_inverse(
    huu: np.ndarray, free: np.ndarray, active_rows: np.ndarray, row_u: np.ndarray
) -> np.ndarray:
    """``Z (Z' Huu Z)^-1 Z'`` per point, ``Z`` a null-space basis of the active constraints
    (the unit rows of the inputs not ``free`` and the rows ``row_u (r, nu)`` marked in
    ``active_rows (N, r)``); ``huu (N, nu, nu)``, ``free (N, nu)``. Without an active row it is
    :func:`_masked_inverse`."""
    if not active_rows.any():
        return _masked_inverse(huu, free)
    nu = huu.shape[1]
    out = np.zeros_like(huu)
    patterns, inverse = np.unique(
        np.concatenate([free, active_rows], axis=1), axis=0, return_inverse=True
    )
    for k, pat in enumerate(patterns):
        rows = np.flatnonzero(inverse.reshape(-1) == k)
        held = np.concatenate([np.eye(nu)[~pat[:nu]], row_u[pat[nu:]]])
        if held.shape[0] == 0:
            out[rows] = np.linalg.inv(huu[rows])
            continue
        _, sing, vt = np.linalg.svd(held)
        rank = int(np.sum(sing > 1e-12 * sing.max()))
        z = vt[rank:].T  # (nu, nu - rank)
        if z.shape[1] == 0:
            continue  # every input held: du = 0
        reduced = np.linalg.inv(z.T @ huu[rows] @ z)
        out[rows] = z @ reduced @ z.T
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


EXPM_THETA = 0.25
"""Batched exponential: matrices are scaled by ``2^-s`` to a 1-norm of at most this."""
EXPM_DEGREE = 10
"""Degree of the Taylor polynomial of the scaled exponential (truncation below ``1e-14``)."""


def _expm_batch(a: np.ndarray) -> np.ndarray:
    """``exp(a_i)`` for a stack ``a (n, k, k)``: Taylor polynomial of degree
    :data:`EXPM_DEGREE` (Horner) of ``a / 2^s``, then ``s`` squarings, one ``s`` for the stack
    (the largest 1-norm scaled to :data:`EXPM_THETA`); only matrix products, no solves."""
    norm = float(np.abs(a).sum(axis=-2).max()) if a.size else 0.0
    s = int(np.ceil(np.log2(norm / EXPM_THETA))) if norm > EXPM_THETA else 0
    scaled = a / 2.0**s
    eye = np.eye(a.shape[-1])
    r = eye + scaled / EXPM_DEGREE
    for d in range(EXPM_DEGREE - 1, 0, -1):
        r = eye + (scaled @ r) / d
    for _ in range(s):
        r = r @ r
    return r


def _hamiltonian_matrix(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``[[A, -B], [-C, -A']]`` ``(n, 2nx, 2nx)`` from stacks ``(n, nx, nx)``."""
    n, nx = a.shape[0], a.shape[1]
    out = np.empty((n, 2 * nx, 2 * nx))
    out[:, :nx, :nx] = a
    np.negative(b, out=out[:, :nx, nx:])
    np.negative(c, out=out[:, nx:, :nx])
    np.negative(np.transpose(a, (0, 2, 1)), out=out[:, nx:, nx:])
    return out


def _sweep_magnus(
    coefficients: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    p: np.ndarray,
    nx: int,
    m: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``"magnus"`` sweep (module docstring): same arguments and results as :func:`_sweep`
    (``S (m+1, nx, nx)``, one-substep transitions ``(m, nx, nx)`` of ``dx``, their products
    ``Phi (m+1, nx, nx)``), from the Hamiltonian system's transition matrices."""
    a_mat, b_mat, c_mat, hsub = coefficients
    ham = _hamiltonian_matrix(a_mat, b_mat, c_mat)
    h0, hm, h1 = ham[:m], ham[m : 2 * m], ham[2 * m :]
    hs = hsub[:, None, None]
    omega = hs / 6.0 * (h0 + 4.0 * hm + h1) - hs**2 / 12.0 * (h0 @ h1 - h1 @ h0)
    # psi[i]: [dx; dlam](t_i) = psi[i] [dx; dlam](t_{i+1}), the backward substep transition.
    psi = _expm_batch(-omega)
    k = max(1, math.isqrt(m))
    while True:
        out, cond = _mobius_groups(psi, p, nx, m, k)
        if cond <= MOBIUS_MAX_COND or k == 1:
            return out
        k = max(1, k // 4)


def _mobius_groups(
    psi: np.ndarray, p: np.ndarray, nx: int, m: int, k: int
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], float]:
    """:func:`_sweep_magnus`'s results from the substep transitions ``psi (m, 2nx, 2nx)``,
    the Moebius map restarted every ``k`` substeps; also the largest 1-norm condition number
    of the blocks ``X`` at the group starts (the farthest from their group's end)."""
    n_groups = -(-m // k)
    eye2 = np.eye(2 * nx)
    # Groups of k substeps, the last one padded with identities (its extra nodes repeat t_M).
    pad = np.broadcast_to(eye2, (n_groups * k - m, 2 * nx, 2 * nx))
    grouped = np.concatenate([psi, pad]).reshape(n_groups, k, 2 * nx, 2 * nx)
    # prod[g, r]: from the group's end node (g + 1) k back to its node g k + r.
    prod = np.empty((n_groups, k + 1, 2 * nx, 2 * nx))
    prod[:, k] = eye2
    for r in range(k - 1, -1, -1):
        prod[:, r] = grouped[:, r] @ prod[:, r + 1]
    p11, p12 = prod[:, :, :nx, :nx], prod[:, :, :nx, nx:]
    p21, p22 = prod[:, :, nx:, :nx], prod[:, :, nx:, nx:]
    # Sequential part: S at the group ends, S(T) = 2P.
    s_end = np.empty((n_groups, nx, nx))
    s_next = 2.0 * p
    for g in range(n_groups - 1, -1, -1):
        s_end[g] = s_next
        x0 = p11[g, 0] + p12[g, 0] @ s_next
        s0 = (p21[g, 0] + p22[g, 0] @ s_next) @ np.linalg.inv(x0)
        s_next = 0.5 * (s0 + s0.T)
    # Every node at once: X = dx(node) / dx(group end), S = Y X^-1.
    x_blk = p11 + p12 @ s_end[:, None]
    x_inv = np.linalg.inv(x_blk)
    cond = float(
        np.max(np.abs(x_blk[:, 0]).sum(axis=-2).max(-1) * np.abs(x_inv[:, 0]).sum(axis=-2).max(-1))
    )
    s_blk = (p21 + p22 @ s_end[:, None]) @ x_inv
    s_blk = 0.5 * (s_blk + np.transpose(s_blk, (0, 1, 3, 2)))
    # Forward: dx(g k + r) = X[g, r] X[g, 0]^-1 dx(g k); across a group X[g, k] = I.
    phi_start = np.empty((n_groups, nx, nx))
    phi_start[0] = np.eye(nx)
    for g in range(n_groups - 1):
        phi_start[g + 1] = x_inv[g, 0] @ phi_start[g]
    phi_blk = x_blk @ (x_inv[:, :1] @ phi_start[:, None])
    step_blk = x_blk[:, 1:] @ x_inv[:, :-1]

    def nodes(blk: np.ndarray) -> np.ndarray:  # (groups, k + 1, ...) -> nodes 0..m
        return np.concatenate([blk[:, :k].reshape(-1, nx, nx), blk[-1, k:]])[: m + 1]

    s_nodes = nodes(s_blk)
    s_nodes[m] = 2.0 * p
    return (s_nodes, step_blk.reshape(-1, nx, nx)[:m].copy(), nodes(phi_blk)), cond


def prepare(
    plan: Plan, ham: Hamiltonian, settings: SweepSettings | None = None, t0: float = 0.0
) -> CorrectionData:
    """Off-line part: Hamiltonian derivatives along ``plan``, backward sweep, gains, propagators.

    Args:
        plan: Nominal optimal plan of ``ham.ocp`` (its ``t`` starts at 0). Costates are taken
            from ``plan.lam``; for a linear model they are not needed.
        ham: Hamiltonian derivatives of the plan's OCP (build once, reuse).
        settings: Variant and numerics.
        t0: Absolute time in s of the plan's start, the reference's clock (used only when
            ``ham.ocp`` has a reference: the costates' slope ``-H_x`` has the term
            ``2 Q x_r(t0 + t)``).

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
    # Without the active set every input is free and no row is active, so with constant
    # coefficients the grid and the settings alone decide the result: look it up before the
    # substep arrays are built (the full key below covers the active set's masks).
    grid_key = (t.tobytes(), settings) if constant and settings.variant != "active_set" else None
    kept = ham._data_memo.get(grid_key) if grid_key is not None else None
    if kept is not None:
        return CorrectionData(plan=plan, **kept, sweep_time=time.perf_counter() - start)
    if not constant:
        lam = _plan_costates(plan, ham, t0)
        # Node derivatives for the Hermite interpolation of x and lam: at the start and the end
        # of each interval (a held input is the interval's own at both ends).
        xdot0, lamdot0 = _slopes(ham, t0 + t[:-1], x[:-1], u[:-1], lam[:-1])
        u_right = u[:-1] if plan.u_interp == "zoh" else u[1:]
        xdot1, lamdot1 = _slopes(ham, t0 + t[1:], x[1:], u_right, lam[1:])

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
    row_u, row_g = input_rows(ocp)
    if settings.variant == "active_set":
        at_bound = (ue <= lb + settings.active_tol) | (ue >= ub - settings.active_tol)
        free = ~at_bound
        active = ue @ row_u.T >= row_g - settings.active_tol  # (3m, r)
    else:
        free = np.ones_like(ue, dtype=bool)
        row_u, row_g = row_u[:0], row_g[:0]
        active = np.zeros((ue.shape[0], 0), dtype=bool)
    # Constant coefficients: everything below is a function of the plan grid, the settings and
    # the free and active-row masks alone (the bounds, rows, P and the derivatives are fixed on
    # ``ham``), so equal inputs give the arrays of the earlier call, bit for bit.
    if grid_key is not None:
        memo_key: tuple[Any, ...] | None = grid_key
    elif constant:
        memo_key = (t.tobytes(), settings, free.tobytes(), active.tobytes())
    else:
        memo_key = None
    kept = ham._data_memo.get(memo_key) if memo_key is not None else None
    if kept is not None:
        return CorrectionData(plan=plan, **kept, sweep_time=time.perf_counter() - start)

    if constant:
        one = ham.evaluate(np.zeros((1, nx)), np.zeros((1, nu)), np.zeros((1, nx)))
        ev = {k: np.broadcast_to(v, (iv.size, *v.shape[1:])) for k, v in one.items()}
    else:
        xe = _hermite(x[iv], x[iv + 1], xdot0[iv], xdot1[iv], dts[iv], fr)
        le = _hermite(lam[iv], lam[iv + 1], lamdot0[iv], lamdot1[iv], dts[iv], fr)
        ev = ham.evaluate(xe, ue, le)
    w = _projected_inverse(ev["Huu"], free, active, row_u)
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
    if (
        memo is not None
        and memo[2] == settings.method
        and all(
            k.shape == m_.shape and np.array_equal(k, m_)
            for k, m_ in zip(key, memo[0], strict=True)
        )
    ):
        s_nodes, propagator, transition = memo[1]
    else:
        sweep = _sweep if settings.method == "rk4" else _sweep_magnus
        s_nodes, propagator, transition = sweep(key, np.asarray(ocp.P, dtype=float), nx, m)
        for arr in (s_nodes, propagator, transition):
            arr.setflags(write=False)
        ham._sweep_memo = (
            tuple(np.array(k) for k in key),
            (s_nodes, propagator, transition),
            settings.method,
        )

    # Gains at the nodes: node j < M uses the substep-start coefficients, node M the end.
    w_n = np.concatenate([w[:m], w[2 * m + m - 1 : 2 * m + m]])
    fu_n = np.concatenate([fu[:m], fu[3 * m - 1 : 3 * m]])
    hux_n = np.concatenate([hux[:m], hux[3 * m - 1 : 3 * m]])
    gain = w_n @ (hux_n + np.transpose(fu_n, (0, 2, 1)) @ s_nodes)
    free_n = np.concatenate([free[:m], free[3 * m - 1 : 3 * m]])
    active_n = np.concatenate([active[:m], active[3 * m - 1 : 3 * m]])
    t_nodes = np.concatenate([t[interval] + frac0 * dts[interval], [t[-1]]])

    gain_transition = gain @ transition
    if not np.all(np.isfinite(gain_transition)):  # e.g. a conjugate point: S escapes
        raise RuntimeError(
            "the Riccati sweep diverged along the plan (C = Hxx - Hxu Huu^-1 Hux is not "
            "positive enough there); no neighbouring-extremal correction exists"
        )

    for arr in (t_nodes, gain, free_n, gain_transition, lb, ub, row_u, row_g, active_n):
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
        "row_u": row_u,
        "row_g": row_g,
        "active_rows": active_n,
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
