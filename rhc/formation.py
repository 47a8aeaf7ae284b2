"""Formation control of ``N`` double-integrator rovers: centralised and distributed RHC.

Each rover ``i`` is the flat map of a differential-drive rover, the 2D double integrator
``x_i = [p_x, v_x, p_y, v_y]``, ``u_i = p_i''`` (m, m/s, m/s^2), sampled with a zero-order
hold at the control period ``h`` (the input is held over each period, as the plant holds it):
``x_i(k+1) = A x_i(k) + B u_i(k)``. Rover ``i``'s slot is ``centre + offsets[i]`` at rest, and
its error state ``e_i = x_i - [c_x + d_ix, 0, c_y + d_iy, 0]`` obeys the same dynamics.

Cost (a *virtual centre* formation; all terms times ``h``)::

    J = sum_k [ sum_i e_i'Q e_i + w_rel sum_{(i,j) in E} |p_i - p_j - (d_i - d_j)|^2
                + sum_i u_i'R u_i + collision terms ] + terminal

with ``Q = diag(q_pos, q_vel, q_pos, q_vel)``, ``R = r I``, ``E`` the edges of the neighbour
graph (:data:`GRAPHS`) and the collision term ``w_col (s - n'(p_i - p_j))^2`` for every pair
whose *assumed* positions (the last plans) come closer than ``s = safe_distance``, ``n`` the
unit vector between the assumed positions: a convex (quadratic) penalty linearised at the
last plans, kept only where it is active.

* :class:`CentralisedFormationRHC` solves the stacked OCP (``4 N`` states, ``2 N`` inputs) in
  one dense condensed QP; its terminal weight is the stacked discrete Riccati solution, so
  without collision terms its first move is the infinite-horizon LQ feedback exactly.
* :class:`DistributedFormationRHC` follows Dunbar and Murray (Automatica 42, 2006): rover
  ``i`` optimises its own inputs only, against its neighbours' *assumed* plans (the last ones
  it received, shifted to now and extended with their terminal feedback), with the coupling
  split evenly between the two ends of each edge (``w_rel / 2`` each, so the rovers' costs
  add up to the centralised one) and a compatibility constraint
  ``|p_i(k) - p^_i(k)|_inf <= compat`` on its deviation from its own previous plan. The
  rovers of one degree share one Hessian, so all unconstrained solves are one batched
  matrix product per control period; a rover with active collision terms or a violated
  compatibility bound is solved on its own (DAQP for the compatibility box).
* :class:`Network` carries the broadcast plans over the graph's links with a per-link
  delay (whole control periods) and loss probability, and counts the messages.

Only numpy, scipy and DAQP are used; nothing here knows a physics engine.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import casadi as ca
import daqp
import numpy as np
import scipy.linalg as sla

from rhc import extremal
from rhc.controller import NominalPredictor, ZeroInput
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus
from rhc.references import lemniscate

GRAPHS = ("line", "ring", "star", "complete", "none")
"""Neighbour graphs: ``line`` (i -- i+1), ``ring`` (line plus N-1 -- 0), ``star`` (0 -- i),
``complete`` (every pair) and ``none`` (no coupling)."""

_P = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
"""Position selector ``p = P x`` of one rover, ``(2, 4)``."""


def neighbour_graph(kind: str, n: int) -> np.ndarray:
    """The symmetric adjacency ``(n, n)`` bool of graph ``kind`` (:data:`GRAPHS`) on ``n``
    rovers (no self loops)."""
    if kind not in GRAPHS:
        raise ValueError(f"graph must be one of {GRAPHS}, got {kind!r}")
    a = np.zeros((n, n), dtype=bool)
    idx = np.arange(n)
    if kind in ("line", "ring"):
        a[idx[:-1], idx[1:]] = True
        if kind == "ring" and n > 2:
            a[n - 1, 0] = True
    elif kind == "star":
        a[0, 1:] = True
    elif kind == "complete":
        a[:] = True
    a = a | a.T
    np.fill_diagonal(a, False)
    return a


def double_integrator_zoh(h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A (4, 4), B (4, 2))`` of one rover's double integrator held over ``h`` s."""
    a1 = np.array([[1.0, h], [0.0, 1.0]])
    b1 = np.array([[0.5 * h * h], [h]])
    return np.kron(np.eye(2), a1), np.kron(np.eye(2), b1)


class CentrePath(Protocol):
    """A moving formation centre (virtual leader)."""

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(c (m, 2) m, c' (m, 2) m/s, c'' (m, 2) m/s^2)`` at the times ``t (m,)`` s."""
        ...


class LemniscatePath:
    """The centre on the figure eight of :func:`rhc.references.lemniscate` (Gerono's
    lemniscate ``c + a (sin s, sin s cos s)``, ``s = 2 pi t / period``).

    The position, speed ``v``, heading ``th``, turn rate ``w`` and ``v'`` come from the
    reference (built with unit mass, so its force is ``v'``); the velocity is
    ``v (cos th, sin th)`` and the acceleration ``v' (cos th, sin th) + v w (-sin th, cos th)``.

    Args:
        half_width: ``a`` in m.
        period: Time of one loop in s.
        center: ``c`` in m.
    """

    def __init__(
        self, half_width: float, period: float, center: tuple[float, float] = (0.0, 0.0)
    ) -> None:
        self.reference = lemniscate(half_width, period, 1.0, 1.0, center)
        self.half_width, self.period = float(half_width), float(period)
        self.center = (float(center[0]), float(center[1]))
        self._mapped: dict[int, ca.Function] = {}

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(c, c', c'')``, each ``(m, 2)``, at the times ``t (m,)`` s."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        fn = self._mapped.get(t.size)
        if fn is None:
            fn = self._mapped[t.size] = self.reference.fn.map(t.size)
        xr, ur = fn(t[None, :])
        xr, ur = np.asarray(xr, dtype=float), np.asarray(ur, dtype=float)
        th, v, w, dv = xr[2], xr[3], xr[4], ur[0]
        cos, sin = np.cos(th), np.sin(th)
        pos = xr[:2].T
        vel = np.column_stack([v * cos, v * sin])
        acc = np.column_stack([dv * cos - v * w * sin, dv * sin + v * w * cos])
        return pos, vel, acc


@dataclass(frozen=True)
class FormationProblem:
    """The formation OCP shared by every controller.

    Attributes:
        offsets: Slots relative to the centre, ``(N, 2)`` m.
        centre: Formation centre (the virtual leader) ``(2,)`` m.
        adjacency: Neighbour graph ``(N, N)`` bool, symmetric, no self loops (an empty
            ``(0, 0)`` array, the default: no edges).
        period: Control period ``h`` in s (the sampling of the discrete model).
        horizon: Prediction steps ``H`` (horizon ``H h`` s).
        q_pos, q_vel: Weights on the own slot error in position (1/s^2... per m^2) and
            velocity.
        w_rel: Weight on each edge's relative-position error.
        r: Input weight (per (m/s^2)^2).
        safe_distance: Separation ``s`` in m below which the collision penalty acts (0:
            none).
        w_col: Collision penalty weight.
        compat: Compatibility bound in m on a distributed rover's deviation from its own
            previous plan (inf: none).
        u_max: Input box ``|u_i| <= u_max`` per component in m/s^2 (inf: none); a plan
            whose unconstrained optimum leaves it is solved again with the box (DAQP).
        coupling_share: The share of every coupling term (an edge's relative-position
            error, a pair's collision penalty) a distributed rover carries in its own OCP:
            0.5 (Dunbar and Murray's even split: the rovers' costs add up to the centralised
            one) up to 1 (each rover holds the whole term: the gradient of its OCP in its own
            inputs is the centralised cost's, so plans that no longer change from one
            exchange to the next are the centralised optimum).
        path: The centre moving along a :class:`CentrePath` (None: at rest at ``centre``).
            The slots are then ``c(t) + offsets[i]`` moving with ``c'(t)``; the input weight
            acts on ``u - u_ff`` with the centre's feedforward ``u_ff`` (:meth:`reference`),
            and the centre's sampling defect enters every prediction.
    """

    offsets: np.ndarray
    centre: np.ndarray = field(default_factory=lambda: np.zeros(2))
    adjacency: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    period: float = 0.1
    horizon: int = 20
    q_pos: float = 1.0
    q_vel: float = 0.5
    w_rel: float = 1.0
    r: float = 0.5
    safe_distance: float = 0.0
    w_col: float = 2000.0
    compat: float = math.inf
    u_max: float = math.inf
    path: CentrePath | None = field(default=None, compare=False)
    coupling_share: float = 0.5

    def __post_init__(self) -> None:
        off = np.array(self.offsets, dtype=float)
        if off.ndim != 2 or off.shape[1] != 2 or off.shape[0] < 1 or not np.isfinite(off).all():
            raise ValueError(f"offsets must be a finite (N, 2) array in m, got shape {off.shape}")
        object.__setattr__(self, "offsets", off)
        centre = np.array(self.centre, dtype=float).reshape(-1)
        if centre.shape != (2,) or not np.isfinite(centre).all():
            raise ValueError(f"centre must be a finite (x, y) in m, got {self.centre!r}")
        object.__setattr__(self, "centre", centre)
        n = off.shape[0]
        adj = np.array(self.adjacency, dtype=bool)
        if adj.size == 0:
            adj = np.zeros((n, n), dtype=bool)
        if adj.shape != (n, n) or not (adj == adj.T).all() or adj.diagonal().any():
            raise ValueError(f"adjacency must be a symmetric ({n}, {n}) bool array, no self loops")
        object.__setattr__(self, "adjacency", adj.astype(bool))
        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"period must be a finite number > 0 s, got {self.period!r}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1 (steps), got {self.horizon!r}")
        for name in ("q_pos", "q_vel", "w_rel", "safe_distance", "w_col"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.r) and self.r > 0):
            raise ValueError(f"r must be a finite number > 0, got {self.r!r}")
        if not self.compat > 0:
            raise ValueError(f"compat must be > 0 m (inf: none), got {self.compat!r}")
        if not self.u_max > 0:
            raise ValueError(f"u_max must be > 0 m/s^2 (inf: none), got {self.u_max!r}")
        if not 0.5 <= self.coupling_share <= 1.0:
            raise ValueError(f"coupling_share must be in [0.5, 1], got {self.coupling_share!r}")
        if self.path is not None and not callable(getattr(self.path, "at", None)):
            raise ValueError(f"path must have a method at(t), got {type(self.path).__name__}")

    @property
    def n_rovers(self) -> int:
        """``N``."""
        return self.offsets.shape[0]

    @property
    def slots(self) -> np.ndarray:
        """The stacked rest states of the slots ``(4 N,)``: ``[c_x + d_x, 0, c_y + d_y, 0]``."""
        s = np.zeros((self.n_rovers, 4))
        s[:, 0] = self.centre[0] + self.offsets[:, 0]
        s[:, 2] = self.centre[1] + self.offsets[:, 1]
        return s.reshape(-1)

    def centre_states(self, t0: float, steps: int) -> np.ndarray:
        """The centre's state ``[c_x, c_x', c_y, c_y']`` at ``t0 + k h``, ``k = 0..steps``:
        ``(steps + 1, 4)`` (at rest at ``centre`` without a path)."""
        r = np.zeros((steps + 1, 4))
        if self.path is None:
            r[:, 0], r[:, 2] = self.centre
            return r
        pos, vel, _ = self.path.at(t0 + self.period * np.arange(steps + 1))
        r[:, 0], r[:, 1], r[:, 2], r[:, 3] = pos[:, 0], vel[:, 0], pos[:, 1], vel[:, 1]
        return r

    def reference(self, t0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The centre's feedforward ``u_ff (steps, 2)`` m/s^2 and sampling defect
        ``w (steps, 4)`` over ``steps`` periods from ``t0`` (zeros without a path).

        With ``r(k)`` the centre's state at ``t0 + k h`` and ``(A, B)`` one rover's sampled
        model, ``u_ff(k)`` is the least-squares solution of ``B u = r(k+1) - A r(k)`` (per
        axis) and ``w(k) = A r(k) + B u_ff(k) - r(k+1)`` what it leaves: every rover's error
        ``e_i = x_i - slot_i`` then obeys ``e(k+1) = A e(k) + B (u(k) - u_ff(k)) + w(k)``
        exactly (the offsets are at rest, and ``A`` leaves a position unchanged).
        """
        if self.path is None:
            return np.zeros((steps, 2)), np.zeros((steps, 4))
        a, b = double_integrator_zoh(self.period)
        r = self.centre_states(t0, steps)
        target = r[1:] - r[:-1] @ a.T  # (steps, 4)
        uff = target @ np.linalg.pinv(b).T
        return uff, r[:-1] @ a.T + uff @ b.T - r[1:]

    def slots_at(self, t: float) -> np.ndarray:
        """The stacked slot states at time ``t`` ``(4 N,)``: :attr:`slots` without a path,
        else ``[c_x + d_x, c_x', c_y + d_y, c_y']`` of the centre at ``t``."""
        if self.path is None:
            return self.slots
        r = self.centre_states(t, 0)[0]
        s = np.tile(r, (self.n_rovers, 1))
        s[:, 0] += self.offsets[:, 0]
        s[:, 2] += self.offsets[:, 1]
        return s.reshape(-1)

    def stage_q(self) -> np.ndarray:
        """One rover's own state weight ``Q`` ``(4, 4)``."""
        return np.diag([self.q_pos, self.q_vel, self.q_pos, self.q_vel])

    def stacked_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The centralised stage weights ``(Q_s (4N, 4N), R_s (2N, 2N))`` (without ``h``):
        ``I (x) Q + w_rel L (x) P'P`` with ``L`` the graph Laplacian, and ``I (x) r I``."""
        lap = np.diag(self.adjacency.sum(axis=1)) - self.adjacency.astype(float)
        n = self.n_rovers
        q = np.kron(np.eye(n), self.stage_q()) + self.w_rel * np.kron(lap, _P.T @ _P)
        return q, self.r * np.eye(2 * n)

    def stage_cost(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> float:
        """The stage cost ``e'Q_s e + v'R_s v`` (without ``h``, no collision terms) of the
        stacked state ``x (4N,)`` and input ``u (2N,)`` at the period starting at ``t`` s:
        ``e = x - slots``, ``v = u - u_ff`` (``v = u`` without a path)."""
        q, r = self.stacked_weights()
        if self.path is None:
            e = np.asarray(x, dtype=float) - self.slots
            return float(e @ q @ e + u @ r @ u)
        e = np.asarray(x, dtype=float) - self.slots_at(t)
        v = np.asarray(u, dtype=float) - np.tile(self.reference(t, 1)[0][0], self.n_rovers)
        return float(e @ q @ e + v @ r @ v)

    def defect_response(self, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """``(u_ff (H, 2), E_w (H+1, 4))``: the centre's feedforward over the horizon from
        ``t0`` and one rover's predicted error under zero ``e(0)`` and ``v`` (the defects
        alone, ``E_w(k+1) = A E_w(k) + w(k)``); the same for every rover."""
        uff, w = self.reference(t0, self.horizon)
        a, _ = double_integrator_zoh(self.period)
        ew = np.zeros((self.horizon + 1, 4))
        for k in range(self.horizon):
            ew[k + 1] = a @ ew[k] + w[k]
        return uff, ew


def _condensed(a: np.ndarray, b: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Prediction matrices: ``E = Phi e0 + Gamma U`` with ``E = [e(0); ...; e(H)]``
    ``((H+1) nx,)`` and ``U = [u(0); ...; u(H-1)]`` ``(H nu,)``."""
    nx, nu = b.shape
    phi = np.zeros(((horizon + 1) * nx, nx))
    gamma = np.zeros(((horizon + 1) * nx, horizon * nu))
    ak = np.eye(nx)
    powers = [ak]
    for _ in range(horizon):
        ak = a @ ak
        powers.append(ak)
    for k in range(horizon + 1):
        phi[k * nx : (k + 1) * nx] = powers[k]
        for m in range(k):
            gamma[k * nx : (k + 1) * nx, m * nu : (m + 1) * nu] = powers[k - 1 - m] @ b
    return phi, gamma


@dataclass
class FormationPlan:
    """A formation plan in error coordinates.

    Attributes:
        e: Predicted errors ``(H+1, 4N)`` (``e(0)`` the measured one).
        u: Inputs ``(H, 2N)`` in m/s^2 (``u[0]`` is applied over the period).
        solve_time: Wall time per rover in s ``(N,)``.
        relaxed: Rovers whose compatibility bound was infeasible and dropped ``(N,)`` bool.
    """

    e: np.ndarray
    u: np.ndarray
    solve_time: np.ndarray
    relaxed: np.ndarray


class CentralisedFormationRHC:
    """The stacked formation OCP as one condensed QP (the reference controller).

    Args:
        problem: The :class:`FormationProblem`.
    """

    name = "centralised"

    def __init__(self, problem: FormationProblem) -> None:
        self.problem = p = problem
        n, h, hz = p.n_rovers, p.period, p.horizon
        a1, b1 = double_integrator_zoh(h)
        self.a = np.kron(np.eye(n), a1)
        self.b = np.kron(np.eye(n), b1)
        q, r = p.stacked_weights()
        self.q, self.r = h * q, h * r
        self.p_terminal = sla.solve_discrete_are(self.a, self.b, self.q, self.r)
        self.phi, self.gamma = _condensed(self.a, self.b, hz)
        nx = 4 * n
        qbar = sla.block_diag(*([self.q] * hz + [self.p_terminal]))
        self._qbar = qbar
        self._hess = self.gamma.T @ qbar @ self.gamma + np.kron(np.eye(hz), self.r)
        self._chol = sla.cho_factor(self._hess)
        self._gq = self.gamma.T @ qbar  # the gradient's map of the free prediction
        self._gq_phi = self._gq @ self.phi
        self._gain = sla.cho_solve(self._chol, self.gamma.T @ qbar @ self.phi)  # U = -gain e0
        self._nx = nx
        self._last: np.ndarray | None = None  # last plan's e (H+1, 4N), shifted by one

    def reset(self) -> None:
        """Forget the last plan (a new run)."""
        self._last = None

    def solve(self, x: np.ndarray, t: float = 0.0) -> FormationPlan:
        """The plan from the stacked measured state ``x (4N,)`` at time ``t`` s (used only
        with a moving centre, :attr:`FormationProblem.path`)."""
        p = self.problem
        n, hz = p.n_rovers, p.horizon
        start = time.perf_counter()
        uff = ew = None
        if p.path is None:
            e0 = np.asarray(x, dtype=float) - p.slots
        else:
            e0 = np.asarray(x, dtype=float) - p.slots_at(t)
            uff_1, ew_1 = p.defect_response(t)
            uff, ew = np.tile(uff_1, (1, n)).reshape(-1), np.tile(ew_1, (1, n)).reshape(-1)

        def drive(mat: np.ndarray, mat_phi: np.ndarray | None = None) -> np.ndarray:
            """``mat`` times the prediction without inputs, ``Phi e0`` (+ the defects);
            ``mat_phi`` is ``mat @ Phi`` when it is at hand."""
            out = (mat @ self.phi if mat_phi is None else mat_phi) @ e0
            return out if ew is None else out + mat @ ew

        terms = self._collision_terms(e0) if p.safe_distance > 0 else None
        if terms is None:
            if ew is None:
                u = -self._gain @ e0
            else:
                u = -sla.cho_solve(self._chol, drive(self._gq, self._gq_phi))
        else:
            g_rows, g_rhs = terms  # penalty w |G E - g|^2
            wc = p.period * p.w_col
            gg = g_rows @ self.gamma
            hess = self._hess + wc * gg.T @ gg
            grad = drive(self._gq, self._gq_phi) + wc * gg.T @ (drive(g_rows) - g_rhs)
            u = -np.linalg.solve(hess, grad)
        # u is v = u - u_ff here: the box on u moves by u_ff
        if np.abs(u if uff is None else u + uff).max() > p.u_max:
            if terms is None:
                hess = self._hess
                grad = drive(self._gq, self._gq_phi)
            u = _box_qp(hess, grad, p.u_max, u, shift=uff)
        e = self.phi @ e0 + self.gamma @ u
        if ew is not None:
            e, u = e + ew, u + uff
        e = e.reshape(hz + 1, 4 * n)
        self._last = _shifted(e, self.a - self.b @ self._terminal_gain())
        elapsed = time.perf_counter() - start
        return FormationPlan(
            e=e,
            u=u.reshape(hz, 2 * n),
            solve_time=np.full(n, elapsed / n),
            relaxed=np.zeros(n, bool),
        )

    def _terminal_gain(self) -> np.ndarray:
        if not hasattr(self, "_k_terminal"):
            b, r, pt = self.b, self.r, self.p_terminal
            self._k_terminal = np.linalg.solve(r + b.T @ pt @ b, b.T @ pt @ self.a)
        return self._k_terminal

    def _collision_terms(self, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Rows ``G`` ``(m, (H+1) 4N)`` and targets ``g`` of the active collision penalties
        ``|G E - g|^2`` linearised at the last plan (or at ``e0`` held, for the first)."""
        p = self.problem
        n, hz = p.n_rovers, p.horizon
        assumed = self._last if self._last is not None else np.tile(e0, (hz + 1, 1))
        pos = (assumed + p.slots).reshape(hz + 1, n, 4)[1:, :, [0, 2]]  # steps 1..H
        i, j = np.triu_indices(n, 1)
        d = pos[:, i] - pos[:, j]  # (H, pairs, 2)
        dist = np.hypot(d[..., 0], d[..., 1])
        ks, pairs = np.nonzero(dist < p.safe_distance)
        if ks.size == 0:
            return None
        nrm = _unit(d[ks, pairs], dist[ks, pairs])  # (m, 2)
        rows = np.zeros((ks.size, (hz + 1) * n, 4))
        step = (ks + 1) * n
        m = np.arange(ks.size)
        rows[m, step + i[pairs]] = nrm @ _P
        rows[m, step + j[pairs]] = -(nrm @ _P)
        slot_pos = p.slots.reshape(n, 4)[:, [0, 2]]
        rel = slot_pos[i[pairs]] - slot_pos[j[pairs]]
        rhs = p.safe_distance - np.einsum("ma,ma->m", nrm, rel)
        return rows.reshape(ks.size, -1), rhs


def _box_qp(
    hess: np.ndarray,
    grad: np.ndarray,
    u_max: float,
    fallback: np.ndarray,
    rows: np.ndarray | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    shift: np.ndarray | None = None,
) -> np.ndarray:
    """``argmin 0.5 V'HV + grad'V`` s.t. ``|V + shift| <= u_max`` and
    ``lower <= rows V <= upper`` (DAQP); ``fallback`` clipped to the box when DAQP reports
    no solution. ``shift`` (the feedforward, ``(nv,)``; None: zero) moves the box."""
    nv = grad.size
    a = np.zeros((0, nv)) if rows is None else rows
    box_up, box_lo = np.full(nv, u_max), np.full(nv, -u_max)
    if shift is not None:
        box_up, box_lo = box_up - shift, box_lo - shift
    up = np.concatenate([box_up, [] if upper is None else upper])
    lo = np.concatenate([box_lo, [] if lower is None else lower])
    v, _, flag, _ = daqp.solve(hess, grad, a, up, lo, np.zeros(up.size, dtype=np.int32))
    if flag == 1:
        return np.asarray(v, dtype=float)
    return np.clip(fallback, box_lo, box_up)


def _unit(d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Rows of ``d (m, 2)`` divided by ``dist (m,)``; a fixed ``(1, 0)`` where they coincide."""
    out = np.tile([1.0, 0.0], (d.shape[0], 1))
    ok = dist > 1e-9
    out[ok] = d[ok] / dist[ok, None]
    return out


def _shifted(e: np.ndarray, a_cl: np.ndarray) -> np.ndarray:
    """A plan ``(H+1, nx)`` advanced one step: rows ``1..H`` then ``a_cl`` times the last."""
    return np.vstack([e[1:], (a_cl @ e[-1])[None, :]])


@dataclass(frozen=True)
class Link:
    """One directed link's communication: ``delay`` whole control periods beyond the next
    one (0: a plan broadcast at period ``k`` is used at ``k + 1``) and a loss probability."""

    delay: int = 0
    loss: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"link delay must be an integer >= 0 (periods), got {self.delay!r}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link loss must be a probability in [0, 1), got {self.loss!r}")


class Network:
    """The broadcast of plans over the neighbour graph's links.

    Args:
        adjacency: ``(N, N)`` bool; a message goes from ``j`` to every ``i`` with
            ``adjacency[i, j]``.
        links: Per directed link ``(receiver, sender) -> Link``; missing links get
            ``default``.
        default: The :class:`Link` of the links not in ``links``.
        rng: Draws the losses.
    """

    def __init__(
        self,
        adjacency: np.ndarray,
        links: dict[tuple[int, int], Link] | None = None,
        default: Link = Link(),
        rng: np.random.Generator | None = None,
    ) -> None:
        self.adjacency = np.asarray(adjacency, bool)
        n = self.adjacency.shape[0]
        self.delay = np.full((n, n), default.delay)
        self.loss = np.full((n, n), default.loss)
        for (i, j), link in (links or {}).items():
            if not self.adjacency[i, j]:
                raise ValueError(f"link ({i}, {j}) is not an edge of the neighbour graph")
            self.delay[i, j], self.loss[i, j] = link.delay, link.loss
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.reset()

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """No message in flight, counters to zero."""
        if rng is not None:
            self.rng = rng
        self._in_flight: list[tuple[int, int, int, int, np.ndarray]] = []
        self.sent = 0
        self.lost = 0

    def broadcast(self, period: int, plans: np.ndarray) -> None:
        """Every rover ``j`` sends its plan ``plans[j]`` (``(H+1, 4)``) made at ``period`` to
        its neighbours."""
        recv, send = np.nonzero(self.adjacency)
        drop = self.rng.random(recv.size) < self.loss[recv, send]
        self.sent += recv.size
        self.lost += int(drop.sum())
        for i, j, lost in zip(recv.tolist(), send.tolist(), drop.tolist(), strict=True):
            if not lost:
                arrive = period + 1 + int(self.delay[i, j])
                self._in_flight.append((arrive, i, j, period, plans[j]))

    def deliver(self, period: int) -> list[tuple[int, int, int, np.ndarray]]:
        """The messages arriving by ``period``: ``(receiver, sender, sent period, plan)``."""
        due = [m for m in self._in_flight if m[0] <= period]
        self._in_flight = [m for m in self._in_flight if m[0] > period]
        return [(i, j, s, plan) for _, i, j, s, plan in due]


ORDERS = ("synchronous", "sequential")
"""Update orders of the distributed rovers (:class:`DistributedFormationRHC`)."""


class DistributedFormationRHC:
    """Distributed RHC after Dunbar and Murray: one OCP per rover, neighbours' assumed plans.

    Args:
        problem: The :class:`FormationProblem`.
        network: The :class:`Network` carrying the plans (None: delay 0, no loss).
        executor: Solves the rovers' own QPs (those with active collision terms, a
            compatibility or input box) in ``chunks`` groups through its ``map``: a
            ``concurrent.futures`` executor (processes) or a Dask ``Client.get_executor()``;
            None: in this process. The results are the serial ones bit for bit.
        chunks: Groups of QPs per period given to ``executor`` (its workers).
        order: ``"synchronous"`` (Dunbar and Murray: every rover solves against the plans
            received by the start of the period) or ``"sequential"`` (after the synchronous
            solve, rovers ``1 .. N-1`` solve again in turn, each against the plans its
            communication neighbours earlier in the order made in this period; those reach
            it within the period, before the network's delay and loss apply to the
            broadcast: a priority order, as in sequential distributed MPC). Sequential
            solves are not mapped over ``executor``.
    """

    name = "distributed"

    def __init__(
        self,
        problem: FormationProblem,
        network: Network | None = None,
        executor: Any | None = None,
        chunks: int = 2,
        order: str = "synchronous",
    ) -> None:
        if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
            raise ValueError(f"chunks must be an integer >= 1, got {chunks!r}")
        if order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
        self.executor, self.chunks, self.order = executor, chunks, order
        self.own_qps = 0  # rovers that solved their own QP in the last synchronous solve
        self.problem = p = problem
        n, h, hz = p.n_rovers, p.period, p.horizon
        self.network = Network(p.adjacency) if network is None else network
        self.a, self.b = a, b = double_integrator_zoh(h)
        self.phi, self.gamma = phi, gamma = _condensed(a, b, hz)
        self.degree = deg = p.adjacency.sum(axis=1)
        ptp = _P.T @ _P
        q_own = p.stage_q()
        r = h * p.r * np.eye(2)
        rbar = np.kron(np.eye(hz), r)
        self.k_terminal = np.zeros((n, 2, 4))
        # per distinct degree: the Hessian, its factor and the two gains of the batched solve
        gain_e0 = np.zeros((n, 2 * hz, 4))
        gain_nb = np.zeros((n, 2 * hz, (hz + 1) * 4))
        gain_q = np.zeros((n, 2 * hz, (hz + 1) * 4))
        self.p_terminal: dict[int, np.ndarray] = {}
        """The terminal weight of the rovers of each degree ``(4, 4)``."""
        self._factor: dict[int, tuple] = {}
        self._qbar: dict[int, np.ndarray] = {}
        self._wbar = np.kron(np.eye(hz + 1), h * p.coupling_share * p.w_rel * ptp)
        self._wbar[-4:, -4:] = 0.0  # the terminal step carries the terminal weight only
        for d in np.unique(deg).tolist():
            qi = h * (q_own + p.coupling_share * p.w_rel * d * ptp)
            pt = sla.solve_discrete_are(a, b, qi, r)
            qbar = sla.block_diag(*([qi] * hz + [pt]))
            hess = gamma.T @ qbar @ gamma + rbar
            chol = sla.cho_factor(hess)
            self._factor[d] = (hess, chol)
            self._qbar[d] = qbar
            self.p_terminal[d] = pt
            k_t = np.linalg.solve(r + b.T @ pt @ b, b.T @ pt @ a)
            rovers = deg == d
            self.k_terminal[rovers] = k_t
            gain_e0[rovers] = sla.cho_solve(chol, gamma.T @ qbar @ phi)
            gain_nb[rovers] = sla.cho_solve(chol, gamma.T @ self._wbar)
            if p.path is not None:
                gain_q[rovers] = sla.cho_solve(chol, gamma.T @ qbar)
        self._gain_e0, self._gain_nb, self._gain_q = gain_e0, gain_nb, gain_q
        self._a_cl = a[None, :, :] - np.einsum("ij,njk->nik", b, self.k_terminal)
        self.reset()

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """A new run: no plans yet, the network emptied (``rng`` draws its losses)."""
        self.network.reset(rng)
        self._period = 0
        self._own: np.ndarray | None = None  # (N, H+1, 4): own last plans, shifted to now
        self._assumed: np.ndarray | None = None  # (N, N, H+1, 4): i's view of j's plan
        self._sent = np.full((self.problem.n_rovers,) * 2, -1)  # period of the plan held

    def _extend(self, plans: np.ndarray, rovers: np.ndarray, steps: int) -> np.ndarray:
        """Plans ``(m, H+1, 4)`` of ``rovers`` advanced ``steps`` periods (rows dropped at the
        front, the terminal feedback continuing the last state)."""
        out = plans
        for _ in range(steps):
            tail = np.einsum("mij,mj->mi", self._a_cl[rovers], out[:, -1])
            out = np.concatenate([out[:, 1:], tail[:, None, :]], axis=1)
        return out

    def solve(self, x: np.ndarray, t: float = 0.0) -> FormationPlan:
        """All rovers' plans from the stacked measured state ``x (4N,)`` at time ``t`` s (used
        only with a moving centre), then the broadcast."""
        p = self.problem
        n, hz = p.n_rovers, p.horizon
        if p.path is None:
            e0 = (np.asarray(x, dtype=float) - p.slots).reshape(n, 4)
            uff = ew = None
        else:
            e0 = (np.asarray(x, dtype=float) - p.slots_at(t)).reshape(n, 4)
            uff, ew = p.defect_response(t)  # (H, 2), (H+1, 4): the same for every rover
        if self._assumed is None:  # period 0: every rover's initial state under its feedback
            held = np.zeros((n, hz + 1, 4))
            held[:, 0] = e0
            for k in range(hz):
                held[:, k + 1] = np.einsum("nij,nj->ni", self._a_cl, held[:, k])
            self._assumed = np.broadcast_to(held, (n, n, hz + 1, 4)).copy()
        else:  # every assumed plan one period on: drop a row, extend with the feedback
            tail = np.einsum("jab,ijb->ija", self._a_cl, self._assumed[:, :, -1])
            self._assumed = np.concatenate([self._assumed[:, :, 1:], tail[:, :, None]], axis=2)
        for i, j, sent, plan in self.network.deliver(self._period):
            if sent > self._sent[i, j]:  # a newer plan (delays may reorder messages)
                age = self._period - sent
                self._assumed[i, j] = self._extend(plan[None], np.array([j]), age)[0]
                self._sent[i, j] = sent
        start = time.perf_counter()
        nb_sum = np.einsum("ij,ijkl->ikl", p.adjacency.astype(float), self._assumed)
        u = -np.einsum("nab,nb->na", self._gain_e0, e0) + np.einsum(
            "nab,nb->na", self._gain_nb, nb_sum.reshape(n, -1)
        )
        if ew is not None:  # u is v = u - u_ff here; the defects' response
            u = u - np.einsum("nab,b->na", self._gain_q, ew.reshape(-1))
        batch = (time.perf_counter() - start) / n
        solve_time = np.full(n, batch)
        relaxed = np.zeros(n, bool)
        e = self.phi[None] @ e0[:, :, None] + self.gamma[None] @ u[:, :, None]
        e = e.reshape(n, hz + 1, 4)
        uff_flat = None if uff is None else uff.reshape(-1)
        if ew is not None:
            e = e + ew[None]
        special = self._special_rovers(e, u if uff_flat is None else u + uff_flat)
        self.own_qps = len(special)
        qps = []
        for i in special:  # every QP is built from what the batched solve left, in any order
            t_i = time.perf_counter()
            qps.append(self._rover_qp(i, e0[i], nb_sum[i], e[i], ew, uff_flat))
            solve_time[i] += time.perf_counter() - t_i
        for i, (v, rel, seconds) in zip(special, self._solve_qps(qps), strict=True):
            t_i = time.perf_counter()
            u[i], relaxed[i] = v, rel
            e[i] = (self.phi @ e0[i] + self.gamma @ u[i]).reshape(hz + 1, 4)
            if ew is not None:
                e[i] += ew
            solve_time[i] += seconds + time.perf_counter() - t_i
        if self.order == "sequential":
            self._sequential(e0, e, u, nb_sum, ew, uff_flat, solve_time, relaxed)
        if uff_flat is not None:
            u = u + uff_flat
        self._own = self._extend(e, np.arange(n), 1)
        self.network.broadcast(self._period, e)
        self._period += 1
        return FormationPlan(
            e=e.transpose(1, 0, 2).reshape(hz + 1, 4 * n),
            u=u.reshape(n, hz, 2).transpose(1, 0, 2).reshape(hz, 2 * n),
            solve_time=solve_time,
            relaxed=relaxed,
        )

    def _solve_qps(self, qps: list[RoverQP]) -> list[tuple[np.ndarray, bool, float]]:
        """:func:`solve_rover_qp` of every QP: in this process, or in :attr:`chunks` groups
        mapped over :attr:`executor` (the same arithmetic on the same arrays, so the same
        results bit for bit)."""
        if self.executor is None or len(qps) < 2:
            return [solve_rover_qp(qp) for qp in qps]
        k = min(self.chunks, len(qps))
        groups = [qps[g::k] for g in range(k)]
        done = list(self.executor.map(solve_rover_qps, groups))
        out: list[tuple[np.ndarray, bool, float]] = [None] * len(qps)  # type: ignore[list-item]
        for g, results in enumerate(done):
            out[g::k] = results
        return out

    def _sequential(
        self,
        e0: np.ndarray,
        e: np.ndarray,
        u: np.ndarray,
        nb_sum: np.ndarray,
        ew: np.ndarray | None,
        uff: np.ndarray | None,
        solve_time: np.ndarray,
        relaxed: np.ndarray,
    ) -> None:
        """The sequential order: rovers ``1 .. N-1`` in turn solve again against this
        period's plans ``e (N, H+1, 4)`` of their communication neighbours before them;
        ``e``, ``u`` (``v`` with a moving centre), ``nb_sum``, ``solve_time`` and
        ``relaxed`` are updated in place."""
        p = self.problem
        hz = p.horizon
        comm, cost_adj = self.network.adjacency, p.adjacency.astype(float)
        assert self._assumed is not None  # set at the start of the solve
        for i in range(1, p.n_rovers):
            earlier = np.flatnonzero(comm[i, :i])
            if earlier.size == 0:
                continue
            t_i = time.perf_counter()
            self._assumed[i, earlier] = e[earlier]
            self._sent[i, earlier] = self._period
            nb_sum[i] = np.einsum("j,jkl->kl", cost_adj[i], self._assumed[i])
            ui = -self._gain_e0[i] @ e0[i] + self._gain_nb[i] @ nb_sum[i].reshape(-1)
            if ew is not None:
                ui = ui - self._gain_q[i] @ ew.reshape(-1)
            ei = (self.phi @ e0[i] + self.gamma @ ui).reshape(hz + 1, 4)
            if ew is not None:
                ei = ei + ew
            if self._is_special(i, ei, ui if uff is None else ui + uff):
                ui, relaxed[i], _ = solve_rover_qp(self._rover_qp(i, e0[i], nb_sum[i], ei, ew, uff))
                ei = (self.phi @ e0[i] + self.gamma @ ui).reshape(hz + 1, 4)
                if ew is not None:
                    ei = ei + ew
            u[i], e[i] = ui, ei
            solve_time[i] += time.perf_counter() - t_i

    def _is_special(self, i: int, e_i: np.ndarray, u_i: np.ndarray) -> bool:
        """:meth:`_special_rovers` for rover ``i`` alone: plan ``e_i (H+1, 4)``, ``u_i (2H,)``."""
        p = self.problem
        if math.isfinite(p.u_max) and np.abs(u_i).max() > p.u_max:
            return True
        if p.safe_distance > 0 and self._collision_rows(i, e_i) is not None:
            return True
        if self._own is not None and math.isfinite(p.compat):
            return bool(np.abs((e_i[1:] - self._own[i, 1:])[:, [0, 2]]).max() > p.compat)
        return False

    def _special_rovers(self, e: np.ndarray, u: np.ndarray) -> list[int]:
        """Rovers whose batched plan ``e (N, H+1, 4)``, ``u (N, 2H)`` has an active collision
        term or leaves the compatibility or input box (they are solved on their own)."""
        p = self.problem
        out = set()
        if math.isfinite(p.u_max):
            out |= set(np.flatnonzero(np.abs(u).max(axis=1) > p.u_max).tolist())
        if p.safe_distance > 0:
            out |= {i for i in range(p.n_rovers) if self._collision_rows(i, e[i]) is not None}
        if self._own is not None and math.isfinite(p.compat):
            dev = np.abs((e[:, 1:] - self._own[:, 1:])[:, :, [0, 2]]).max(axis=(1, 2))
            out |= set(np.flatnonzero(dev > p.compat).tolist())
        return sorted(out)

    def _collision_rows(self, i: int, e_i: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Rover ``i``'s active collision penalties ``|G E_i - g|^2`` against every rover's
        assumed plan (``G`` ``(m, (H+1) 4)``), linearised at its own last plan (or ``e_i``)."""
        p = self.problem
        n, hz, s = p.n_rovers, p.horizon, p.safe_distance
        slots = p.slots.reshape(n, 4)
        own = self._own[i] if self._own is not None else e_i
        mine = (own + slots[i])[:, [0, 2]]
        assert self._assumed is not None  # set by the first solve, before any collision test
        others = (self._assumed[i] + slots[:, None, :])[:, :, [0, 2]]  # (N, H+1, 2)
        others[~self.network.adjacency[i]] = np.inf  # rover i knows the plans it receives
        d = mine[None, 1:] - others[:, 1:]
        dist = np.hypot(d[..., 0], d[..., 1])  # (N, H)
        js, ks = np.nonzero(dist < s)
        if js.size == 0:
            return None
        rows = np.zeros((js.size, (hz + 1) * 4))
        rhs = np.zeros(js.size)
        for m, (j, k) in enumerate(zip(js.tolist(), (ks + 1).tolist(), strict=True)):
            nrm = d[j, k - 1] / dist[j, k - 1] if dist[j, k - 1] > 1e-9 else np.array([1.0, 0.0])
            rows[m, 4 * k : 4 * k + 4] = nrm @ _P
            rhs[m] = s + nrm @ others[j, k] - nrm @ slots[i, [0, 2]]
        return rows, rhs

    def _rover_qp(
        self,
        i: int,
        e0: np.ndarray,
        nb_sum: np.ndarray,
        batched: np.ndarray,
        ew: np.ndarray | None = None,
        uff: np.ndarray | None = None,
    ) -> RoverQP:
        """Rover ``i``'s OCP with its collision terms and compatibility box, as a
        :class:`RoverQP` for :func:`solve_rover_qp`.

        Args:
            i: Rover.
            e0: Its error state ``(4,)``.
            nb_sum: Sum of its neighbours' assumed plans ``(H+1, 4)``.
            batched: Its plan from the batched (unconstrained) solve ``(H+1, 4)``.
            ew: The centre's defect response ``(H+1, 4)`` (None: a centre at rest).
            uff: The centre's feedforward ``(2 H,)`` (None: a centre at rest).
        """
        p = self.problem
        d = int(self.degree[i])
        hess, _ = self._factor[d]
        phi, gamma = self.phi, self.gamma

        def drive(mat: np.ndarray) -> np.ndarray:
            """``mat`` times the prediction without inputs, ``Phi e0`` (+ the defects)."""
            out = mat @ phi @ e0
            return out if ew is None else out + mat @ ew.reshape(-1)

        if ew is None:
            grad = gamma.T @ (self._qbar[d] @ phi @ e0 - self._wbar @ nb_sum.reshape(-1))
        else:
            grad = gamma.T @ (drive(self._qbar[d]) - self._wbar @ nb_sum.reshape(-1))
        terms = self._collision_rows(i, batched) if p.safe_distance > 0 else None
        if terms is not None:
            rows, rhs = terms
            wc = p.coupling_share * p.period * p.w_col
            gg = rows @ gamma
            hess = hess + wc * gg.T @ gg
            grad = grad + wc * gg.T @ (drive(rows) - rhs)
        if self._own is None or not math.isfinite(p.compat):
            return RoverQP(hess, grad, p.u_max, uff)
        sel = np.zeros((2 * p.horizon, (p.horizon + 1) * 4))
        for k in range(1, p.horizon + 1):
            sel[2 * (k - 1) : 2 * k, 4 * k : 4 * k + 4] = _P
        centre = self._own[i, 1:][:, [0, 2]].reshape(-1) - drive(sel)
        return RoverQP(hess, grad, p.u_max, uff, sel @ gamma, centre + p.compat, centre - p.compat)


@dataclass(frozen=True)
class RoverQP:
    """One distributed rover's QP in ``v = u - u_ff`` ``(nv,)``: minimise
    ``0.5 v'Hv + grad'v`` subject to ``|v + shift| <= u_max`` and, with a compatibility
    box, ``lower <= a_in v <= upper``.

    Attributes:
        hess: ``H`` ``(nv, nv)``; grad: ``(nv,)``; u_max: m/s^2 (inf: no box).
        shift: The centre's feedforward ``(nv,)`` (None: zero).
        a_in, upper, lower: The compatibility rows ``(2H, nv)`` and bounds in m (None:
            no compatibility box).
    """

    hess: np.ndarray
    grad: np.ndarray
    u_max: float
    shift: np.ndarray | None = None
    a_in: np.ndarray | None = None
    upper: np.ndarray | None = None
    lower: np.ndarray | None = None


def solve_rover_qp(qp: RoverQP) -> tuple[np.ndarray, bool, float]:
    """``(v, relaxed, seconds)``: the QP's solution (DAQP where a box is active), whether
    the compatibility box was dropped because it made the QP infeasible, and the wall time.
    A pure function of ``qp``: any process gives the same result."""
    start = time.perf_counter()
    hess, grad, uff, u_max = qp.hess, qp.grad, qp.shift, qp.u_max
    free = -np.linalg.solve(hess, grad)
    if qp.a_in is None or qp.upper is None or qp.lower is None:
        if np.abs(free if uff is None else free + uff).max() <= u_max:
            return free, False, time.perf_counter() - start
        return _box_qp(hess, grad, u_max, free, shift=uff), False, time.perf_counter() - start
    if math.isfinite(u_max):
        nv = grad.size
        box_up, box_lo = np.full(nv, u_max), np.full(nv, -u_max)
        if uff is not None:
            box_up, box_lo = box_up - uff, box_lo - uff
        up = np.concatenate([box_up, qp.upper])
        lo = np.concatenate([box_lo, qp.lower])
    else:
        up, lo = qp.upper, qp.lower
    v, _, flag, _ = daqp.solve(hess, grad, qp.a_in, up, lo, np.zeros(up.size, dtype=np.int32))
    if flag == 1:
        return np.asarray(v, dtype=float), False, time.perf_counter() - start
    if math.isfinite(u_max):
        return _box_qp(hess, grad, u_max, free, shift=uff), True, time.perf_counter() - start
    return free, True, time.perf_counter() - start


def solve_rover_qps(qps: list[RoverQP]) -> list[tuple[np.ndarray, bool, float]]:
    """:func:`solve_rover_qp` of each QP (one task of a parallel map)."""
    return [solve_rover_qp(qp) for qp in qps]


DELAY_MODES = ("unmodified", "corrected")
"""Modes of the distributed controller whose own solve takes one period
(:class:`PredictAheadFormationRHC`)."""


def rover_ocp(problem: FormationProblem, degree: int, p_terminal: np.ndarray) -> OCP:
    """One distributed rover's OCP in continuous time, for the neighbouring-extremal sweep.

    The rover of ``degree`` cost neighbours minimises (error coordinates, neighbours'
    plans fixed) ``int e'Q_i e + v'R v dt + e(T)'P e(T)`` with ``Q_i = Q + (w_rel / 2) d P'P``,
    ``R = r I``, ``T = H h`` and ``P = p_terminal``: the sum ``h sum_k (...)`` of the sampled
    problem is its rectangle rule. The neighbours' plans and the centre's feedforward enter
    its optimum linearly, not its second derivatives, so the sweep of this OCP is the
    correction of every rover of that degree.
    """
    q = problem.stage_q() + problem.coupling_share * problem.w_rel * degree * (_P.T @ _P)
    box = None if not math.isfinite(problem.u_max) else np.full(2, problem.u_max)
    return OCP(
        model=double_integrator_2d(),
        horizon=problem.horizon * problem.period,
        Q=q,
        R=problem.r * np.eye(2),
        P=np.asarray(p_terminal, dtype=float),
        u_lb=None if box is None else -box,
        u_ub=box,
    )


def formation_plan_of_rover(problem: FormationProblem, e: np.ndarray, u: np.ndarray) -> Plan:
    """One rover's part of a formation plan as an :class:`rhc.plan.Plan` on the grid
    ``k h``: errors ``e (H+1, 4)``, inputs ``u (H, 2)`` held over each period (``zoh``; the
    last input repeated at ``T``)."""
    t = np.arange(problem.horizon + 1) * problem.period
    return Plan(
        t=t,
        x=np.asarray(e, dtype=float),
        u=np.vstack([u, u[-1:]]),
        lam=None,
        cost=math.nan,
        status=SolveStatus.OPTIMAL,
        message="formation rover plan",
        solve_time=0.0,
        solver="formation",
        u_interp="zoh",
    )


def stacked_double_integrators(n: int) -> ca.Function:
    """``f(x (4n,), u (2n,)) -> x'``: ``n`` rovers' double integrators stacked."""
    x = ca.SX.sym("x", 4 * n)
    u = ca.SX.sym("u", 2 * n)
    rows = []
    for i in range(n):
        rows += [x[4 * i + 1], u[2 * i], x[4 * i + 3], u[2 * i + 1]]
    return ca.Function(
        "formation_double_integrators", [x, u], [ca.vertcat(*rows)], ["x", "u"], ["xdot"]
    )


class FormationInput:
    """The stacked input of one period: ``u(tau) = u0 + du(tau)``, clipped to ``u_max``.

    ``du`` is linear between the nodes ``t`` and held after the last (as
    :meth:`rhc.extremal.Correction.du_at`); without nodes ``u = u0`` all period.

    Args:
        u0: The plan's first input ``(2N,)`` m/s^2.
        t: Correction nodes ``(m+1,)`` s, or None.
        du: Corrections at the nodes ``(m+1, 2N)``, or None.
        u_max: Clip per component (inf: none).
    """

    def __init__(
        self,
        u0: np.ndarray,
        t: np.ndarray | None = None,
        du: np.ndarray | None = None,
        u_max: float = math.inf,
    ) -> None:
        self.u0 = np.array(u0, dtype=float)
        self.t, self.du, self.u_max = t, du, u_max

    def __call__(self, tau: float) -> np.ndarray:
        return self.sample(np.array([tau]))[0]

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``u(taus[i])`` ``(n, 2N)`` for ``taus (n,)`` s since the period start."""
        taus = np.asarray(taus, dtype=float).reshape(-1)
        u = np.tile(self.u0, (taus.size, 1))
        if self.du is not None and self.t is not None:
            u = u + np.column_stack([np.interp(taus, self.t, col) for col in self.du.T])
        return np.clip(u, -self.u_max, self.u_max) if math.isfinite(self.u_max) else u


class PredictAheadFormationRHC:
    """The distributed controller with each rover's own solve taking one period (thesis
    ch. 4, Algorithm 1, per rover): ``unmodified`` and ``corrected``.

    At ``t_k`` every rover applies the plan it solved during the last period (from its
    predicted state; ``u = 0`` in the first period), predicts ``x(t_{k+1})`` with the
    nominal model under that input (:class:`rhc.controller.NominalPredictor`, the input
    held over ``prediction_steps`` steps as the plant holds it) and solves from the
    prediction for the period starting at ``t_{k+1}``; the plan is broadcast then, so it is
    one period newer than under :class:`DistributedFormationRHC` alone. ``corrected`` adds,
    at ``t_k``, the neighbouring-extremal correction of the rover's own plan to its
    measured state, ``du(tau) = -G(tau) Phi(tau) (x_k - x_pred)``
    (:func:`rhc.extremal.correct`, the sweep :func:`rhc.extremal.prepare` of
    :func:`rover_ocp` done once per degree: the coefficients are constant), exactly as the
    one-rover ``corrected`` mode of :mod:`rhc.controller` does. The applied input is clipped
    to ``u_max``.

    Args:
        inner: The distributed controller that solves.
        mode: One of :data:`DELAY_MODES`.
        prediction_steps: Steps of the one-period prediction (``h / dt`` of the plant).
        sweep: Numerics of the sweep (its variant is the one-rover ``correction``).
    """

    def __init__(
        self,
        inner: DistributedFormationRHC,
        mode: str,
        prediction_steps: int,
        sweep: extremal.SweepSettings | None = None,
    ) -> None:
        if mode not in DELAY_MODES:
            raise ValueError(f"mode must be one of {DELAY_MODES}, got {mode!r}")
        self.inner, self.mode = inner, mode
        self.problem = p = inner.problem
        self.network = inner.network
        n = p.n_rovers
        self.predictor = NominalPredictor(stacked_double_integrators(n), p.period, prediction_steps)
        self.sweep = sweep or extremal.SweepSettings()
        self._data: dict[int, extremal.CorrectionData] = {}
        if mode == "corrected":
            template = formation_plan_of_rover(
                p, np.zeros((p.horizon + 1, 4)), np.zeros((p.horizon, 2))
            )
            for d, pt in inner.p_terminal.items():
                ham = extremal.Hamiltonian(rover_ocp(p, d, pt))
                self._data[d] = extremal.prepare(template, ham, self.sweep)
        self.reset()

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """A new run: no plan pending, the inner controller reset."""
        self.inner.reset(rng)
        self._pending: tuple[FormationPlan, np.ndarray] | None = None

    def decide(self, x: np.ndarray, t: float) -> tuple[Any, FormationPlan]:
        """The input for ``[t, t + h)`` from the measured ``x (4N,)``, and the plan solved
        (for the next period) during it.

        Returns:
            ``(schedule, plan)``: a :class:`FormationInput` (``rhc.controller.ZeroInput`` in
            the first period) and the new plan.
        """
        p = self.problem
        n = p.n_rovers
        x = np.asarray(x, dtype=float).reshape(4 * n)
        schedule: Any = ZeroInput(2 * n)
        if self._pending is not None:
            plan, x_pred = self._pending
            t_nodes = du = None
            if self.mode == "corrected":
                dx0 = (x - x_pred).reshape(n, 4)
                cols = []
                for i in range(n):
                    corr = extremal.correct(self._data[int(self.inner.degree[i])], dx0[i], p.period)
                    cols.append(corr.du)
                    t_nodes = corr.t
                du = np.concatenate(cols, axis=1)
            schedule = FormationInput(plan.u[0], t_nodes, du, p.u_max)
        x_pred = self.predictor(x, schedule)
        plan = self.inner.solve(x_pred, t + p.period)
        self._pending = (plan, x_pred)
        return schedule, plan
