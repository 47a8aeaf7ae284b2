"""Disturbance estimation for offset-free receding horizon control.

The nominal model is augmented with a constant disturbance state ``d`` ``(nd,)``::

    x' = A x + B u + B_d d,    d' = 0,    y = C x + C_d d

and the disturbance is estimated from the measurements the controller already gets (the
state at every period start). Over one control period ``h`` the augmented model is
discretised exactly, the input's part coming from the nominal prediction of the schedule
actually applied::

    x_{k+1} = F(x_k, u[t_k, t_k + h)) + Gamma_d d_k,    d_{k+1} = d_k,
    Phi = e^{A h},    Gamma_d = int_0^h e^{A s} ds B_d

with ``F`` the nominal model's one-period prediction (exact for a linear model, by
superposition). Two estimators share one interface (:class:`DisturbanceEstimator`):

* :class:`AugmentedObserver` (``kind = "kalman"`` or ``"luenberger"``): the steady-state
  filter on the augmented pair ``(Phi_aug, C_aug)``; its gain is the steady-state Kalman
  gain of the discrete Riccati equation, or placed so that the estimation error's
  per-period poles are the designed ones. Pannocchia and Rawlings' offset-free conditions
  (*AIChE J.* 49(2), 2003, Lemma 1 and Corollary 1) are checked at design time
  (:func:`check_offset_free`): the augmented pair is detectable if and only if ``(C, Phi)``
  is detectable and ``rank [[I - Phi, -Gamma_d], [C, C_d]] = n + nd``.
* :class:`LowPassEstimator` (``kind = "lowpass"``): the period's measured mismatch
  ``Gamma_d^+ (x_{k+1} - F(x_k, u))`` -- for the double integrator with ``B_d = B`` exactly the
  mean of the plant's ``g`` over the period when ``g`` is constant on it -- through a first-order
  low-pass filter of time constant ``tau``: a simpler baseline.

:func:`steady_state_target` gives the target ``(x_s, u_s)`` of an estimate: the least-weighted
steady state of the augmented model, ``A x_s + B u_s + B_d d = 0``. This module knows nothing
of any plant; :mod:`rhc.offset_free` puts it in the controller modes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.linalg

ESTIMATOR_KINDS = ("kalman", "luenberger", "lowpass")
"""How the disturbance is estimated (see the module docstring)."""
DISTURBANCE_MODELS = ("input",)
"""Where ``d`` enters: ``"input"``, ``B_d = B`` (a disturbance acting like the inputs: the
mismatch in accelerations of a double integrator, ``nd = nu``)."""


class EstimatorError(ValueError):
    """An estimator setting or design is rejected.

    Attributes:
        field: The rejected setting's name (``""`` for the design as a whole).
        detail: ``"found ...; expected ..."``.
    """

    def __init__(self, field_name: str, found: str, expected: str) -> None:
        self.field = field_name
        self.detail = f"found {found}; expected {expected}"
        super().__init__(f"{field_name}: {self.detail}" if field_name else self.detail)


@dataclass(frozen=True)
class EstimatorSettings:
    """The ``[estimator]`` table of a scenario (used by the ``<mode>+observer`` modes).

    Attributes:
        kind: One of :data:`ESTIMATOR_KINDS`.
        disturbance: One of :data:`DISTURBANCE_MODELS`.
        q_state: Process noise variance per period on each state (``kalman``), >= 0, in
            squared state units.
        q_disturbance: Random-walk variance per period of each disturbance component
            (``kalman``), > 0, in squared disturbance units (m/s^2 squared for the double
            integrator).
        r_measurement: Measurement noise variance of each measured state (``kalman``), > 0.
        poles: The ``n + nd`` designed per-period poles of the estimation error
            (``luenberger``), each real in ``[0, 1)``, no value repeated more than ``ny`` times.
        tau: Time constant of the low-pass filter in s (``lowpass``), > 0.
    """

    kind: str = "kalman"
    disturbance: str = "input"
    q_state: float = 1e-8
    q_disturbance: float = 1e-3
    r_measurement: float = 1e-6
    poles: tuple[float, ...] = field(default=())
    tau: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ESTIMATOR_KINDS:
            raise EstimatorError("kind", repr(self.kind), f"one of {list(ESTIMATOR_KINDS)}")
        if self.disturbance not in DISTURBANCE_MODELS:
            raise EstimatorError(
                "disturbance", repr(self.disturbance), f"one of {list(DISTURBANCE_MODELS)}"
            )
        for name, low, strict in (
            ("q_state", 0.0, False),
            ("q_disturbance", 0.0, True),
            ("r_measurement", 0.0, True),
            ("tau", 0.0, True),
        ):
            value = getattr(self, name)
            ok = isinstance(value, int | float) and math.isfinite(value)
            ok = ok and (value > low if strict else value >= low)
            if not ok:
                raise EstimatorError(
                    name, repr(value), f"a finite number {'>' if strict else '>='} 0"
                )
        bad = [p for p in self.poles if not (isinstance(p, int | float) and 0.0 <= p < 1.0)]
        if bad:
            raise EstimatorError("poles", repr(list(self.poles)), "real poles in [0, 1)")
        if self.kind == "luenberger" and not self.poles:
            raise EstimatorError("poles", "none", "n + nd poles for kind = 'luenberger'")


# ----------------------------------------------------------------------------- the model
def disturbance_matrix(b: np.ndarray, settings: EstimatorSettings) -> np.ndarray:
    """``B_d`` ``(nx, nd)`` of ``settings.disturbance`` for the input matrix ``b`` ``(nx, nu)``."""
    return np.array(b, dtype=float, copy=True)


def discretize(a: np.ndarray, b_d: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``Phi = e^{A h}`` ``(nx, nx)`` and ``Gamma_d = int_0^h e^{A s} ds B_d`` ``(nx, nd)``.

    Exact (one matrix exponential of the block matrix ``[[A, B_d], [0, 0]] h``).
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b_d = np.asarray(b_d, dtype=float).reshape(a.shape[0], -1)
    n, nd = b_d.shape
    block = np.zeros((n + nd, n + nd))
    block[:n, :n] = a
    block[:n, n:] = b_d
    e = scipy.linalg.expm(block * float(h))
    return e[:n, :n], e[:n, n:]


class LinearPeriodMap:
    """``F(x, u) = Phi x + sum_i G_i u(tau_i)``: the exact one-period response of a linear model
    to an input sampled at ``tau_i = i h / steps`` and held over each step (what the plants do),
    as one matrix product; ``G_i = e^{A (h - tau_{i+1})} int_0^{h/steps} e^{A s} ds B``.

    For the double integrator it equals the RK4 predictor of :mod:`rhc.controller` to rounding
    (RK4 is exact for it), at a fraction of its cost.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, period: float, steps: int) -> None:
        a = np.atleast_2d(np.asarray(a, dtype=float))
        b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
        step = float(period) / int(steps)
        phi_step, gamma_step = discretize(a, b, step)
        blocks, power = [], np.eye(a.shape[0])
        for _ in range(int(steps)):
            blocks.append(power @ gamma_step)
            power = phi_step @ power
        self.phi = power  # e^{A h}
        self.g = np.hstack(blocks[::-1])  # (nx, steps * nu), step i's input in columns i*nu...
        self.taus = np.arange(int(steps)) * step
        self.nu = b.shape[1]

    def node_gain(self, t: np.ndarray, offset: float) -> tuple[np.ndarray, int, bool]:
        """The response to an input interpolated linearly between nodes: ``(H, m, whole)`` with
        ``F(x, u) = Phi x + H vec(U[:p])`` when ``u(tau) = interp(offset + tau, t, U)``
        (``U`` ``(K, nu)`` on the nodes ``t`` ``(K,)``, held at its end values outside them).

        ``H`` ``(nx, p nu)`` is ``sum_i G_i w_i'`` over the sample times, ``w_i`` the
        interpolation weights of ``offset + tau_i`` on ``t``, ``p`` the number of leading nodes
        with a weight; ``m`` (``p`` or ``p + 1``) is the length of the prefix of ``t`` the
        weights depend on (with the node right of the last sample, which bounds its bracket);
        ``whole``: a sample is at or past ``t[-1]`` (held at the end value), so the weights hold
        only for a grid of exactly ``m = K`` nodes. A sample on a node has the weight 1 there and
        0 elsewhere, so when every sample is on a node ``H``'s blocks are the ``G_i`` bit for bit.
        """
        t = np.asarray(t, dtype=float)
        s = float(offset) + self.taus
        k = len(t)
        w = np.zeros((len(s), k))
        for i, si in enumerate(s.tolist()):
            if not t[0] < si < t[-1]:
                w[i, 0 if si <= t[0] else k - 1] = 1.0
                continue
            j = int(np.searchsorted(t, si, side="right")) - 1  # t[j] <= si < t[j + 1]
            if t[j] == si:
                w[i, j] = 1.0
            else:
                r = (si - t[j]) / (t[j + 1] - t[j])
                w[i, j], w[i, j + 1] = 1.0 - r, r
        last = int(np.flatnonzero(w.any(axis=0))[-1])
        nx = self.phi.shape[0]
        g3 = self.g.reshape(nx, len(s), self.nu)
        h = np.einsum("xic,ij->xjc", g3, w[:, : last + 1]).reshape(nx, (last + 1) * self.nu)
        whole = bool(s[-1] >= t[-1])
        return np.ascontiguousarray(h), (k if whole else min(k, last + 2)), whole

    def __call__(self, x0: np.ndarray, schedule: Callable[[float], np.ndarray]) -> np.ndarray:
        """``F(x0, u)`` ``(nx,)`` for ``x0`` ``(nx,)`` and a schedule ``u(tau)`` (``sample`` used
        when it has one)."""
        sample = getattr(schedule, "sample", None)
        if sample is not None:
            u = np.asarray(sample(self.taus), dtype=float)
        else:
            u = np.array([schedule(t) for t in self.taus], dtype=float)
        return self.phi @ np.asarray(x0, dtype=float) + self.g @ u.reshape(-1)


def augmented(
    phi: np.ndarray, gamma_d: np.ndarray, c: np.ndarray, c_d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The augmented discrete pair: ``Phi_aug = [[Phi, Gamma_d], [0, I]]`` ``(n+nd, n+nd)`` and
    ``C_aug = [C, C_d]`` ``(ny, n+nd)``."""
    n, nd = gamma_d.shape
    phi_aug = np.block([[phi, gamma_d], [np.zeros((nd, n)), np.eye(nd)]])
    return phi_aug, np.hstack([c, c_d])


@dataclass(frozen=True)
class OffsetFreeCheck:
    """Pannocchia and Rawlings' conditions on a discrete augmented model.

    Attributes:
        detectable: ``(C, Phi)`` is detectable (PBH test on every eigenvalue with ``|z| >= 1``).
        rank: ``rank [[I - Phi, -Gamma_d], [C, C_d]]``.
        required: ``n + nd``, the rank the condition needs.
        augmented_detectable: The augmented pair ``(C_aug, Phi_aug)`` is detectable (PBH).
    """

    detectable: bool
    rank: int
    required: int
    augmented_detectable: bool

    @property
    def ok(self) -> bool:
        """All conditions hold (then the augmented pair is detectable)."""
        return self.detectable and self.rank == self.required and self.augmented_detectable


def _pbh_detectable(a: np.ndarray, c: np.ndarray, tol: float) -> bool:
    n = a.shape[0]
    for z in np.linalg.eigvals(a):
        if abs(z) < 1.0 - tol:
            continue
        m = np.vstack([z * np.eye(n) - a, c.astype(complex)])
        if np.linalg.matrix_rank(m, tol=tol * max(1.0, float(np.linalg.norm(m)))) < n:
            return False
    return True


def offset_free_conditions(
    phi: np.ndarray,
    gamma_d: np.ndarray,
    c: np.ndarray,
    c_d: np.ndarray,
    tol: float = 1e-9,
) -> OffsetFreeCheck:
    """Check the offset-free conditions of the discrete augmented model.

    Args:
        phi: ``(n, n)``. gamma_d: ``(n, nd)``. c: ``(ny, n)``. c_d: ``(ny, nd)``.
        tol: Relative rank tolerance.
    """
    phi, gamma_d = np.atleast_2d(phi), np.atleast_2d(gamma_d)
    c, c_d = np.atleast_2d(c), np.atleast_2d(c_d)
    n, nd = gamma_d.shape
    m = np.block([[np.eye(n) - phi, -gamma_d], [c, c_d]])
    rank = int(np.linalg.matrix_rank(m, tol=tol * max(1.0, float(np.linalg.norm(m)))))
    phi_aug, c_aug = augmented(phi, gamma_d, c, c_d)
    return OffsetFreeCheck(
        detectable=_pbh_detectable(phi, c, tol),
        rank=rank,
        required=n + nd,
        augmented_detectable=_pbh_detectable(phi_aug, c_aug, tol),
    )


def check_offset_free(
    phi: np.ndarray, gamma_d: np.ndarray, c: np.ndarray, c_d: np.ndarray
) -> OffsetFreeCheck:
    """:func:`offset_free_conditions`, raising :class:`EstimatorError` when one fails."""
    check = offset_free_conditions(phi, gamma_d, c, c_d)
    n, nd = np.atleast_2d(gamma_d).shape
    ny = np.atleast_2d(c).shape[0]
    if not check.detectable:
        raise EstimatorError(
            "", "(C, Phi) not detectable", "a detectable measurement of the nominal model"
        )
    if check.rank != check.required:
        raise EstimatorError(
            "",
            f"rank [[I - Phi, -Gamma_d], [C, C_d]] = {check.rank} (n = {n}, nd = {nd}, ny = {ny})",
            f"n + nd = {check.required} (the disturbance must be distinguishable from the "
            "state's own steady states; it needs nd <= ny)",
        )
    if not check.augmented_detectable:
        raise EstimatorError("", "the augmented pair not detectable", "a detectable pair")
    return check


# ----------------------------------------------------------------------------- gains
def kalman_gain(
    phi_aug: np.ndarray, c_aug: np.ndarray, q_w: np.ndarray, r_v: np.ndarray
) -> np.ndarray:
    """Steady-state Kalman filter gain ``L`` ``(n+nd, ny)`` (filter form,
    ``z_k = z_k^- + L (y_k - C_aug z_k^-)``) from the discrete Riccati equation of the prior
    covariance ``P = Phi P Phi' - Phi P C'(C P C' + R)^-1 C P Phi' + Q_w``."""
    p = scipy.linalg.solve_discrete_are(phi_aug.T, c_aug.T, q_w, r_v)
    s = c_aug @ p @ c_aug.T + r_v
    return np.linalg.solve(s.T, (p @ c_aug.T).T).T


def placed_gain(phi_aug: np.ndarray, c_aug: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Filter gain ``L`` ``(n+nd, ny)`` whose error dynamics ``(I - L C_aug) Phi_aug`` have the
    eigenvalues ``poles``: ``M = Phi_aug L`` places ``Phi_aug - M C_aug`` (similar to it).

    ``scipy.signal`` is imported here, not with the module: it pulls in ``scipy.stats`` (0.3 s
    of CPU), which every scenario parse would pay, since parsing imports this module."""
    import scipy.signal

    res = scipy.signal.place_poles(phi_aug.T, c_aug.T, np.asarray(poles, dtype=float))
    m = res.gain_matrix.T
    return np.linalg.solve(phi_aug, m)


def error_poles(phi_aug: np.ndarray, c_aug: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Eigenvalues of the estimation error's per-period dynamics ``(I - L C_aug) Phi_aug``."""
    n = phi_aug.shape[0]
    return np.linalg.eigvals((np.eye(n) - gain @ c_aug) @ phi_aug)


# ----------------------------------------------------------------------------- target
@dataclass(frozen=True)
class TargetMap:
    """The steady-state target as a linear map of the estimate: ``[x_s; u_s] = T d``.

    ``(x_s, u_s)`` minimises ``x_s' Q x_s + u_s' R u_s`` subject to
    ``A x_s + B u_s + B_d d = 0`` (the regulated states as close to the origin as the
    disturbance allows; zero offset in every state the inputs can hold at the origin).

    Attributes:
        x_of_d: ``(nx, nd)``. u_of_d: ``(nu, nd)``.
    """

    x_of_d: np.ndarray
    u_of_d: np.ndarray

    def __call__(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x_s (nx,), u_s (nu,))`` for the estimate ``d`` ``(nd,)``."""
        return self.x_of_d @ d, self.u_of_d @ d


def steady_state_target(
    a: np.ndarray, b: np.ndarray, b_d: np.ndarray, q: np.ndarray, r: np.ndarray
) -> TargetMap:
    """The :class:`TargetMap` of the continuous-time model ``(A, B, B_d)`` and weights ``Q, R``.

    Raises:
        EstimatorError: some disturbance direction cannot be held at a steady state
            (``range B_d`` not inside ``range [A, B]``).
    """
    a, b, b_d = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (a, b, b_d))
    n, nu = b.shape
    nd = b_d.shape[1]
    w = scipy.linalg.block_diag(np.asarray(q, dtype=float), np.asarray(r, dtype=float))
    ab = np.hstack([a, b])
    kkt = np.block([[w, ab.T], [ab, np.zeros((n, n))]])
    rhs = np.vstack([np.zeros((n + nu, nd)), -b_d])
    sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
    xu = sol[: n + nu]
    residual = ab @ xu + b_d
    if np.max(np.abs(residual), initial=0.0) > 1e-9 * max(1.0, np.max(np.abs(b_d))):
        raise EstimatorError(
            "disturbance",
            f"a disturbance the inputs cannot balance (|A x_s + B u_s + B_d e_j| = "
            f"{np.max(np.abs(residual)):.3g})",
            "range B_d inside range [A, B]",
        )
    return TargetMap(x_of_d=xu[:n], u_of_d=xu[n:])


# ----------------------------------------------------------------------------- estimators
class DisturbanceEstimator(Protocol):
    """One period's estimation step, driven by the controller.

    At ``t_k``: :meth:`update` with the measured ``x_k`` gives ``d_k`` ``(nd,)``; after the
    decision, :meth:`propagate` with ``x_k`` and the nominal prediction ``F(x_k, u)`` of the
    schedule applied on ``[t_k, t_k + h)`` prepares the prior of ``t_{k+1}``.
    """

    nd: int
    gamma_d: np.ndarray

    @property
    def readout_value(self) -> np.ndarray:
        """``R d_k`` ``(r,)`` of the readout matrix ``R`` ``(r, nd)`` the estimator was made
        with, after the last :meth:`update` (``(0,)`` without one)."""
        ...

    estimate_start: int
    """Where ``d_k`` begins in :meth:`step`'s vector (``R d_k`` follows it)."""

    def reset(self) -> None:
        """Forget everything (start of a run): ``d = 0``, no prior."""
        ...

    def update(self, x: np.ndarray) -> np.ndarray:
        """The estimate ``d_k`` ``(nd,)`` after the measurement ``x_k`` ``(nx,)``."""
        ...

    def step(self, x: np.ndarray) -> np.ndarray:
        """:meth:`update`, returning the estimator's whole output ``s``: ``d_k`` at
        ``s[estimate_start : estimate_start + nd]``, then ``R d_k`` to the end (what comes
        before is the estimator's own state). The controller's per-period path: one array,
        replaced (never written to) by the next step."""
        ...

    def propagate(self, x: np.ndarray, x_nominal_next: np.ndarray) -> None:
        """Prepare the next prior from ``x_k`` and ``F(x_k, u)`` (both ``(nx,)``)."""
        ...


class AugmentedObserver:
    """Steady-state filter on the augmented model (Kalman or placed gain), full state measured
    (``C = I``, ``C_d = 0``).

    The filter keeps ``z_k = [x_hat_k; d_k]``; the prior of ``t_{k+1}`` is
    ``z_{k+1}^- = Phi_aug z_k + E f_k``, ``E = [I; 0]``, with ``f_k = F(x_k, u) - Phi x_k`` the
    input's part of the nominal one-period prediction (so the state part is
    ``F(x_hat_k, u) + Gamma_d d_k`` for the linear model), and the measurement update
    ``z = z^- + L (x - x^-)``. Both are folded into one product per period: with the forced
    response given as ``f_k = J v_k`` for a fixed matrix ``J``,

        z_{k+1} = M_J [z_k; v_k; x_{k+1}],    M_J = [(I - L C) Phi_aug, (I - L C) E J, L],

    ``M_J`` built once per ``J``. :meth:`propagate` is the general case
    (``v = [F(x_k, u); x_k]``, ``J = [I, -Phi]``); :meth:`propagate_input` takes ``J`` and ``v``
    directly (an input on a plan's nodes, ``J = H``, ``v = vec(U)``: no prediction at all).
    Both only keep their arguments; the next :meth:`update` forms the product. This equals the
    two-step form to rounding. An optional ``readout`` ``R`` ``(r, nd)`` (the controller's
    target map and ``B_d`` rows) is computed in the same product: ``readout_value = R d_k``.
    The product's result ``s_k = [z_k; R d_k]`` is the filter's whole state (what
    :meth:`step` returns); the next product takes it as it is, ``M_J`` having zero columns
    for ``R d_k``, so a period slices nothing it does not use.
    """

    def __init__(
        self,
        phi: np.ndarray,
        gamma_d: np.ndarray,
        gain: np.ndarray,
        readout: np.ndarray | None = None,
    ) -> None:
        self.phi = np.asarray(phi, dtype=float)
        self.gamma_d = np.asarray(gamma_d, dtype=float)
        self.gain = np.asarray(gain, dtype=float)
        self.n, self.nd = self.gamma_d.shape
        n, nd = self.n, self.nd
        phi_aug, c_aug = augmented(self.phi, self.gamma_d, np.eye(n), np.zeros((n, nd)))
        ilc = np.eye(n + nd) - self.gain @ c_aug
        self.readout = np.zeros((0, nd)) if readout is None else np.asarray(readout, dtype=float)
        # the readout's rows R [0, I] appended: one product gives z_{k+1} and R d_{k+1}
        rows = np.vstack([np.eye(n + nd), self.readout @ np.eye(n + nd)[n:]])
        self._ilc_phi = rows @ ilc @ phi_aug
        self._ilc_e = rows @ ilc[:, :n]  # (I - L C) E
        self._gain_rows = rows @ self.gain
        self._readout_columns = np.zeros((len(rows), len(self.readout)))  # s_k's R d_k
        self._general = np.hstack([np.eye(n), -self.phi])  # J of propagate
        self._j: np.ndarray | None = None
        self._m = np.zeros((n + nd, 0))
        self.estimate_start = n
        self.reset()

    def fused(self, j: np.ndarray) -> np.ndarray:
        """``M_J`` ``(n+nd+r, (n+nd+r) + len(v) + n)`` for ``J`` ``(n, len(v))`` (class
        docstring), with the ``r`` rows of the readout ``R d`` appended and zero columns
        for the ``R d`` part of the state it multiplies."""
        return np.ascontiguousarray(
            np.hstack([self._ilc_phi, self._readout_columns, self._ilc_e @ j, self._gain_rows])
        )

    def reset(self) -> None:
        """Forget everything (start of a run)."""
        self._state: np.ndarray | None = None
        self._pending: tuple[np.ndarray, tuple[np.ndarray, ...]] | None = None

    @property
    def z(self) -> np.ndarray | None:
        """``[x_hat; d]`` ``(nx+nd,)`` after the last update (None before the first)."""
        return None if self._state is None else self._state[: self.n + self.nd]

    @property
    def x_hat(self) -> np.ndarray | None:
        """The filtered state ``(nx,)`` after the last update (None before the first)."""
        return None if self._state is None else self._state[: self.n]

    @property
    def d_hat(self) -> np.ndarray:
        """The estimate ``d`` ``(nd,)`` after the last update (zero before the first)."""
        if self._state is None:
            return np.zeros(self.nd)
        return self._state[self.n : self.n + self.nd]

    @property
    def readout_value(self) -> np.ndarray:
        """``R d`` ``(r,)`` after the last update."""
        if self._state is None:
            return self.readout @ np.zeros(self.nd)
        return self._state[self.n + self.nd :]

    def update(self, x: np.ndarray) -> np.ndarray:
        """Measurement update with ``x_k`` (float64 ``(nx,)``); returns ``d_k`` ``(nd,)``.

        No conversion or shape check (the controller passes the runner's float64 state), and
        the returned estimate is a view of the filter's own array, replaced (never written
        to) by the next update: read it, do not modify it. Without a time update since the
        last one (the first measurement of a run) the filter starts at ``x_hat = x`` with
        the estimate it has (``d = 0`` after :meth:`reset`).
        """
        self.step(x)
        return self.d_hat

    def step(self, x: np.ndarray) -> np.ndarray:
        """:meth:`update`'s work, returning ``s_k = [x_hat_k; d_k; R d_k]`` (the hot path of
        every period: one concatenation and one product)."""
        pending = self._pending
        if self._state is None or pending is None:
            d = self.d_hat
            self._state = np.concatenate([x, d, self.readout @ d])
            return self._state
        self._pending = None
        j, parts = pending
        if j is not self._j:
            self._j, self._m = j, self.fused(j)
        self._state = state = self._m @ np.concatenate((self._state, *parts, x))
        return state

    def propagate(self, x: np.ndarray, x_nominal_next: np.ndarray) -> None:
        """Time update over the period from ``x_k`` and the nominal prediction ``F(x_k, u)``
        (float64 ``(nx,)`` each, not written to afterwards; kept for the next update)."""
        self._pending = (self._general, (x_nominal_next, x))

    def propagate_input(self, j: np.ndarray, v: np.ndarray) -> None:
        """Time update with the forced response ``F(x_k, u) - Phi x_k = J v`` (``J`` ``(n, m)``
        kept by reference: pass the same array while it is the same map; ``v`` ``(m,)``)."""
        self._pending = (j, (v,))


class LowPassEstimator:
    """``d_{k+1} = d_k + beta (Gamma_d^+ (x_{k+1} - F(x_k, u)) - d_k)``, ``beta = 1 - e^{-h/tau}``:
    the period's measured mismatch through a first-order low-pass (per-period pole
    ``e^{-h/tau}``); ``readout_value = R d_k`` as :class:`AugmentedObserver`'s."""

    def __init__(self, gamma_d: np.ndarray, pole: float, readout: np.ndarray | None = None) -> None:
        self.gamma_d = np.asarray(gamma_d, dtype=float)
        self.n, self.nd = self.gamma_d.shape
        self.readout = np.zeros((0, self.nd)) if readout is None else np.asarray(readout, float)
        self.pinv = np.linalg.pinv(self.gamma_d)
        self.pole = float(pole)
        self.estimate_start = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything (start of a run)."""
        self._set(np.zeros(self.nd))
        self._predicted: np.ndarray | None = None

    def _set(self, d: np.ndarray) -> None:
        self._state = np.concatenate([d, self.readout @ d])  # [d; R d], the one store

    @property
    def d_hat(self) -> np.ndarray:
        """The estimate ``d`` ``(nd,)`` after the last update (zero before the first)."""
        return self._state[: self.nd]

    @property
    def readout_value(self) -> np.ndarray:
        """``R d`` ``(r,)`` after the last update."""
        return self._state[self.nd :]

    def update(self, x: np.ndarray) -> np.ndarray:
        """Filter the mismatch of the period that ends at ``x_k`` (float64 ``(nx,)``); returns
        ``d_k`` ``(nd,)`` (a view of the filter's own array, as
        :meth:`AugmentedObserver.update`)."""
        if self._predicted is not None:
            raw = self.pinv @ (x - self._predicted)
            d = self.d_hat
            self._set(d + (1.0 - self.pole) * (raw - d))
        return self.d_hat

    def step(self, x: np.ndarray) -> np.ndarray:
        """:meth:`update`, returning ``[d_k; R d_k]``."""
        self.update(x)
        return self._state

    def propagate(self, x: np.ndarray, x_nominal_next: np.ndarray) -> None:
        """Keep ``F(x_k, u)`` (float64 ``(nx,)``, not written to afterwards) for the next
        period's mismatch."""
        self._predicted = x_nominal_next


@dataclass(frozen=True)
class EstimatorDesign:
    """An estimator designed for one linear model and period.

    Attributes:
        settings: The settings it was designed from.
        b_d: ``(nx, nd)``. phi: ``(nx, nx)``. gamma_d: ``(nx, nd)``.
        gain: The augmented filter gain ``(nx+nd, nx)`` (None for ``lowpass``).
        poles: Per-period poles of the estimation error (``(nx+nd,)`` for the observers,
            the ``nd`` filter poles for ``lowpass``).
        target: The steady-state target map.
        check: The offset-free conditions (all hold, or the design was refused).
    """

    settings: EstimatorSettings
    b_d: np.ndarray
    phi: np.ndarray
    gamma_d: np.ndarray
    gain: np.ndarray | None
    poles: np.ndarray
    target: TargetMap
    check: OffsetFreeCheck

    def make(self, readout: np.ndarray | None = None) -> DisturbanceEstimator:
        """A fresh estimator of this design, with the readout ``R d`` of ``readout`` ``(r, nd)``
        computed at each update (see :class:`AugmentedObserver`)."""
        if self.gain is None:
            return LowPassEstimator(self.gamma_d, float(self.poles[0]), readout)
        return AugmentedObserver(self.phi, self.gamma_d, self.gain, readout)


def design(
    a: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    r: np.ndarray,
    period: float,
    settings: EstimatorSettings,
) -> EstimatorDesign:
    """Design the estimator of ``settings`` for ``x' = A x + B u (+ B_d d)`` sampled every
    ``period`` s, with the state measured (``C = I``, ``C_d = 0``); ``Q, R`` are the OCP's
    weights (for the target).

    Raises:
        EstimatorError: the offset-free conditions fail, the poles are not ``n + nd`` or not
            placeable, or the target does not exist.
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
    b_d = disturbance_matrix(b, settings)
    n, nd = b_d.shape
    phi, gamma_d = discretize(a, b_d, period)
    c, c_d = np.eye(n), np.zeros((n, nd))
    check = check_offset_free(phi, gamma_d, c, c_d)
    target = steady_state_target(a, b, b_d, q, r)
    phi_aug, c_aug = augmented(phi, gamma_d, c, c_d)
    if settings.kind == "lowpass":
        pole = math.exp(-float(period) / settings.tau)
        gain, poles = None, np.full(nd, pole)
    elif settings.kind == "kalman":
        q_w = np.diag([settings.q_state] * n + [settings.q_disturbance] * nd)
        gain = kalman_gain(phi_aug, c_aug, q_w, settings.r_measurement * np.eye(n))
        poles = error_poles(phi_aug, c_aug, gain)
    else:
        if len(settings.poles) != n + nd:
            raise EstimatorError(
                "poles", f"{len(settings.poles)} poles", f"n + nd = {n + nd} (n = {n}, nd = {nd})"
            )
        try:
            gain = placed_gain(phi_aug, c_aug, np.asarray(settings.poles))
        except ValueError as err:
            raise EstimatorError(
                "poles", repr(list(settings.poles)), f"placeable poles ({err})"
            ) from None
        poles = error_poles(phi_aug, c_aug, gain)
    return EstimatorDesign(settings, b_d, phi, gamma_d, gain, poles, target, check)
