"""Robustness of RHC under a bounded perturbation (thesis ch. 3) and Proposition 1 (ch. 4).

Real plant ``y' = f(y, u) + g(t, y, u)`` with ``|g| <= b``, nominal ``x' = A x + B u``,
execution horizon ``d`` (the thesis's ``delta``). With ``J*_T`` Lipschitz with constant
``K_J`` on a region, the closed loop decreases ``J*_T`` wherever (second order in ``d``)

    x'Qt x + d^2 u0'B'Q x >= 2 K_J b d,      Qt = d Q + (d^2/2)(Q A + A'Q),

``u0`` the first input of the plan. Completing the square gives the ellipsoid
``(x - x_c)' H (x - x_c) = 1`` with

    x_c = -(d^2/2) Qt^-1 Q B u0,             H = (Q + (d/2)(QA + A'Q)) / (2 K_J b),

valid when the LMI ``Q + (d/2)(QA + A'Q) > 0`` holds. Over the input box ``x_c`` sweeps a
bounded set of radius ``R_c = max |x_c|`` (attained at a box vertex: ``|x_c|`` is convex in
``u0``), and the set where the decrease is not guaranteed lies in the ball of radius

    r = R_c + sqrt(1 / lambda_min(H)).

The thesis drops the term ``x_c'Qt x_c`` (order ``d^3``) when completing the square;
:class:`Certificate` also reports ``r_with_offset``, the radius with that term kept
(``H`` scaled by ``2 K_J b d / (2 K_J b d + max x_c'Qt x_c)``), which is never smaller.

The certificate only says something when ``r`` lies inside the region on which ``K_J`` was
estimated: ``Certificate.vacuous`` flags ``r >`` the region radius.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from rhc.plan import Plan

REGION_SHAPES = ("ball", "box")
"""Shapes of the region on which ``K_J`` is estimated: ``|x| <= rho`` or ``|x_i| <= rho``."""
LIPSCHITZ_METHODS = ("costate", "finite_difference")
"""Sampled gradient of ``J*``: ``lam(0)`` of the plan, or central differences of the cost."""


def _square(name: str, m: np.ndarray, n: int | None = None) -> np.ndarray:
    m = np.asarray(m, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or (n is not None and m.shape[0] != n):
        want = f"({n}, {n})" if n is not None else "square"
        raise ValueError(f"{name} must be {want}, got shape {m.shape}")
    return m


def lmi_matrix(Q: np.ndarray, A: np.ndarray, d: float) -> np.ndarray:
    """``Q + (d/2)(Q A + A'Q)`` ``(nx, nx)`` for weight ``Q``, system matrix ``A``, ``d`` in s."""
    q = _square("Q", Q)
    a = _square("A", A, q.shape[0])
    return q + 0.5 * d * (q @ a + a.T @ q)


def lmi_holds(Q: np.ndarray, A: np.ndarray, d: float) -> bool:
    """True when ``Q + (d/2)(QA + A'Q)`` is positive definite (thesis eq. 62)."""
    if not d >= 0:
        raise ValueError(f"execution horizon d must be >= 0 s, got {d}")
    return bool(np.linalg.eigvalsh(lmi_matrix(Q, A, d)).min() > 0.0)


def max_execution_horizon(Q: np.ndarray, A: np.ndarray) -> float:
    """Supremum of ``d >= 0`` with ``Q + (d/2)(QA + A'Q) > 0``, in s (``inf`` if unbounded).

    With ``N = QA + A'Q`` and ``mu_min`` the smallest generalised eigenvalue of ``(N, Q)``,
    the LMI holds exactly for ``d < -2 / mu_min`` (all ``d`` when ``mu_min >= 0``). The
    bound itself is excluded: there the matrix is singular. ``Q`` must be positive definite.
    """
    q = _square("Q", Q)
    a = _square("A", A, q.shape[0])
    if np.linalg.eigvalsh(q).min() <= 0:
        raise ValueError(f"max_execution_horizon needs Q positive definite, got {q.tolist()}")
    n = q @ a + a.T @ q
    mu = sla.eigh(n, q, eigvals_only=True)
    mu_min = float(mu.min())
    return float("inf") if mu_min >= 0 else -2.0 / mu_min


# ----------------------------------------------------------------------------- K_J
@dataclass(frozen=True)
class LipschitzEstimate:
    """A Lipschitz constant of ``J*_T`` on a stated region.

    Attributes:
        K_J: The constant (cost units per state unit).
        radius: Region radius ``rho`` (state units).
        shape: ``"ball"`` (``|x| <= rho``) or ``"box"`` (``|x_i| <= rho``).
        method: How it was obtained: ``"lq_exact"`` (the supremum of ``|2 Pi x|``, exact),
            ``"costate"`` or ``"finite_difference"`` (the largest sampled gradient norm: a
            lower estimate of the supremum).
        n_samples: Gradient evaluations (0 for the closed form).
        argmax: A point ``(nx,)`` where the largest gradient norm was found.
    """

    K_J: float
    radius: float
    shape: str
    method: str
    n_samples: int
    argmax: np.ndarray


def lq_value_matrix(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, horizon: float
) -> np.ndarray:
    """``Pi(0)`` ``(nx, nx)`` with ``J*_T(x0) = x0' Pi(0) x0`` for the unconstrained LQ problem.

    Solves ``-Pi' = A'Pi + Pi A - Pi B R^-1 B' Pi + Q``, ``Pi(T) = P`` in closed form through
    the Hamiltonian matrix ``Z = [[A, -B R^-1 B'], [-Q, -A']]``:
    ``[X; Y] = expm(-Z T) [I; P]``, ``Pi(0) = Y X^-1``.
    """
    a = _square("A", A)
    nx = a.shape[0]
    b = np.asarray(B, dtype=float).reshape(nx, -1)
    q, r, p = _square("Q", Q, nx), _square("R", R, b.shape[1]), _square("P", P, nx)
    if not horizon > 0:
        raise ValueError(f"horizon must be > 0 s, got {horizon}")
    z = np.block([[a, -b @ np.linalg.solve(r, b.T)], [-q, -a.T]])
    xy = sla.expm(-z * horizon) @ np.vstack([np.eye(nx), p])
    pi = np.linalg.solve(xy[:nx].T, xy[nx:].T).T
    return 0.5 * (pi + pi.T)


def _box_vertices(half_widths: np.ndarray) -> np.ndarray:
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=half_widths.size)))
    return signs * half_widths


def lipschitz_lq(value_matrix: np.ndarray, radius: float, shape: str = "ball") -> LipschitzEstimate:
    """``K_J = sup |grad J*| = sup |2 Pi x|`` over the region, exactly.

    Ball: ``2 |Pi|_2 rho``. Box: ``|2 Pi x|`` is convex, so its maximum over the box is at a
    vertex; all ``2^nx`` vertices are checked.
    """
    pi = _square("value_matrix", value_matrix)
    if not radius > 0:
        raise ValueError(f"region radius must be > 0, got {radius}")
    if shape not in REGION_SHAPES:
        raise ValueError(f"region shape must be one of {REGION_SHAPES}, got {shape!r}")
    if shape == "ball":
        w, v = np.linalg.eigh(pi)
        i = int(np.argmax(np.abs(w)))
        return LipschitzEstimate(
            2.0 * abs(w[i]) * radius, radius, shape, "lq_exact", 0, v[:, i] * radius
        )
    verts = _box_vertices(np.full(pi.shape[0], float(radius)))
    norms = np.linalg.norm(2.0 * verts @ pi, axis=1)
    i = int(np.argmax(norms))
    return LipschitzEstimate(float(norms[i]), radius, shape, "lq_exact", 0, verts[i])


def sample_region(
    radius: float, nx: int, n: int, rng: np.random.Generator, shape: str = "ball"
) -> np.ndarray:
    """``n`` points ``(n, nx)`` in the region: half on its boundary, half uniform inside."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if shape not in REGION_SHAPES:
        raise ValueError(f"region shape must be one of {REGION_SHAPES}, got {shape!r}")
    n_b = n // 2
    if shape == "ball":
        dirs = rng.standard_normal((n, nx))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        rad = np.concatenate([np.ones(n_b), rng.uniform(size=n - n_b) ** (1.0 / nx)])
        return radius * dirs * rad[:, None]
    pts = rng.uniform(-radius, radius, size=(n, nx))
    face = rng.integers(0, nx, size=n_b)
    pts[np.arange(n_b), face] = radius * rng.choice((-1.0, 1.0), size=n_b)
    return pts


def lipschitz_sampled(
    solve: Callable[[np.ndarray], Plan],
    nx: int,
    radius: float,
    rng: np.random.Generator,
    *,
    n_samples: int = 64,
    shape: str = "ball",
    method: str = "costate",
    fd_step: float = 1e-5,
) -> LipschitzEstimate:
    """Largest sampled ``|grad J*_T|`` over the region (a lower estimate of ``K_J``).

    Args:
        solve: ``x0 -> Plan`` (e.g. ``solver.solve``); failed solves are skipped.
        nx: State dimension.
        radius: Region radius ``rho``.
        rng: Source of the sample points.
        n_samples: Points (half on the boundary, where ``|grad J*|`` is largest for the convex
            ``J*`` of a linear model with a box).
        shape: ``"ball"`` or ``"box"``.
        method: ``"costate"``: ``grad J* = lam(0)`` of the plan (``lam = dJ/dx``), one solve
            per point; ``"finite_difference"``: central differences of ``Plan.cost`` with step
            ``fd_step`` per coordinate, ``2 nx`` solves per point.
        fd_step: Finite-difference step (state units).
    """
    if method not in LIPSCHITZ_METHODS:
        raise ValueError(f"method must be one of {LIPSCHITZ_METHODS}, got {method!r}")
    if not (isinstance(n_samples, int) and n_samples >= 1):
        raise ValueError(f"n_samples must be an int >= 1, got {n_samples!r}")
    pts = sample_region(radius, nx, n_samples, rng, shape)
    best, arg, used = -1.0, pts[0], 0
    for x in pts:
        if method == "costate":
            plan = solve(x)
            if not plan.success or plan.lam is None:
                continue
            grad = np.asarray(plan.lam[0], dtype=float)
        else:
            grad = np.empty(nx)
            ok = True
            for i in range(nx):
                e = np.zeros(nx)
                e[i] = fd_step
                hi, lo = solve(x + e), solve(x - e)
                ok = ok and hi.success and lo.success
                grad[i] = (hi.cost - lo.cost) / (2 * fd_step)
            if not ok:
                continue
        used += 1
        g = float(np.linalg.norm(grad))
        if g > best:
            best, arg = g, x
    if used == 0:
        raise ValueError("no sample point gave a successful solve; cannot estimate K_J")
    return LipschitzEstimate(best, float(radius), shape, method, used, np.array(arg))


# ----------------------------------------------------------------------------- certificate
@dataclass(frozen=True)
class Certificate:
    """Ultimate-bound numbers of Theorem 1 (thesis eqs. 62-72) for one ``(d, K_J, b)``.

    Attributes:
        d: Execution horizon in s.
        K_J: Lipschitz constant of ``J*_T`` used.
        b: Perturbation bound ``|g| <= b`` (state-derivative units).
        lmi: ``Q + (d/2)(QA + A'Q)`` ``(nx, nx)``.
        lmi_min_eig: Its smallest eigenvalue; the certificate needs it ``> 0``.
        lmi_ok: ``lmi_min_eig > 0``.
        Qt: ``d Q + (d^2/2)(QA + A'Q)`` ``(nx, nx)``.
        H: ``lmi / (2 K_J b)`` ``(nx, nx)``.
        lambda_min_H: Smallest eigenvalue of ``H``.
        ellipsoid_radius: ``sqrt(1 / lambda_min(H))``.
        x_c: Ellipsoid centres ``(2^nu, nx)`` at the input box vertices.
        R_c: ``max |x_c|``.
        r: ``R_c + sqrt(1 / lambda_min(H))`` (thesis eq. 72); ``inf`` if the LMI fails.
        r_with_offset: The same with the ``x_c'Qt x_c`` term kept (never smaller than ``r``).
        d_cubed: ``d^3``, the order of the neglected terms.
    """

    d: float
    K_J: float
    b: float
    lmi: np.ndarray
    lmi_min_eig: float
    lmi_ok: bool
    Qt: np.ndarray
    H: np.ndarray
    lambda_min_H: float
    ellipsoid_radius: float
    x_c: np.ndarray
    R_c: float
    r: float
    r_with_offset: float
    d_cubed: float

    def vacuous_for(self, region_radius: float) -> bool:
        """True when ``r`` exceeds the radius of the region ``K_J`` was estimated on: the
        ball ``B_r`` is not inside that region, so the certificate says nothing."""
        return not self.r <= region_radius


def _box(u_box: object, nu: int) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(u_box, dtype=float)
    if arr.shape != (2, nu):
        raise ValueError(
            f"u_box must be (lower, upper), each of shape ({nu},), i.e. shape (2, {nu}); "
            f"got shape {arr.shape}"
        )
    lb, ub = arr[0], arr[1]
    if not (np.all(np.isfinite(lb)) and np.all(np.isfinite(ub)) and np.all(lb <= ub)):
        raise ValueError(f"u_box must be a finite, non-empty box, got lb={lb}, ub={ub}")
    return lb, ub


def certificate(
    Q: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    d: float,
    K_J: float,
    b: float,
    u_box: object,
) -> Certificate:
    """Compute the Theorem 1 certificate.

    Args:
        Q: State weight ``(nx, nx)``, positive definite.
        A: Nominal system matrix ``(nx, nx)``.
        B: Nominal input matrix ``(nx, nu)``.
        d: Execution horizon in s (> 0).
        K_J: Lipschitz constant of ``J*_T`` on the region of interest (> 0).
        b: Perturbation bound (> 0).
        u_box: Input box as ``(lower (nu,), upper (nu,))``.
    """
    q = _square("Q", Q)
    nx = q.shape[0]
    a = _square("A", A, nx)
    bm = np.asarray(B, dtype=float)
    if bm.ndim != 2 or bm.shape[0] != nx:
        raise ValueError(f"B must have shape ({nx}, nu), got {bm.shape}")
    for name, val in (("d", d), ("K_J", K_J), ("b", b)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"certificate needs {name} > 0 and finite, got {val}")
    lb, ub = _box(u_box, bm.shape[1])
    n_mat = q @ a + a.T @ q
    lmi = q + 0.5 * d * n_mat
    lmi_min = float(np.linalg.eigvalsh(lmi).min())
    qt = d * q + 0.5 * d**2 * n_mat
    h = lmi / (2.0 * K_J * b)
    lam_h = float(np.linalg.eigvalsh(h).min())
    verts = lb + (ub - lb) * (_box_vertices(np.ones(lb.size)) + 1.0) / 2.0
    ok = lmi_min > 0
    if ok:
        x_c = -(0.5 * d**2) * np.linalg.solve(qt, q @ bm @ verts.T).T
        r_c = float(np.linalg.norm(x_c, axis=1).max())
        ell = float(np.sqrt(1.0 / lam_h))
        r = r_c + ell
        offset = float(np.max(np.einsum("ki,ij,kj->k", x_c, qt, x_c)))
        level = 2.0 * K_J * b * d
        r_off = r_c + ell * float(np.sqrt((level + offset) / level))
    else:
        x_c = np.full((verts.shape[0], nx), np.nan)
        r_c, ell, r, r_off = float("nan"), float("inf"), float("inf"), float("inf")
    return Certificate(
        d=float(d),
        K_J=float(K_J),
        b=float(b),
        lmi=lmi,
        lmi_min_eig=lmi_min,
        lmi_ok=ok,
        Qt=qt,
        H=h,
        lambda_min_H=lam_h,
        ellipsoid_radius=ell,
        x_c=x_c,
        R_c=r_c,
        r=r,
        r_with_offset=r_off,
        d_cubed=float(d) ** 3,
    )


# ----------------------------------------------------------------------------- nonlinear f
@dataclass(frozen=True)
class DecreaseRegion:
    """Condition (49), ``x'Qx + d f(x)'Qx >= 2 K_J b``, evaluated at grid points.

    Attributes:
        points: Grid points ``(N, nx)``.
        lhs: ``x'Qx + d f(x)'Qx`` ``(N,)``.
        threshold: ``2 K_J b``.
        holds: ``lhs >= threshold`` ``(N,)``.
        r_fail: Largest ``|x|`` of a point where the condition fails (0 if none): outside
            this radius the condition holds at every grid point.
    """

    points: np.ndarray
    lhs: np.ndarray
    threshold: float
    holds: np.ndarray
    r_fail: float


def decrease_region(
    f_closed: Callable[[np.ndarray], np.ndarray],
    Q: np.ndarray,
    d: float,
    K_J: float,
    b: float,
    points: np.ndarray,
) -> DecreaseRegion:
    """Evaluate condition (49) for the closed-loop field ``f_closed(x) -> (nx,)`` on ``points
    (N, nx)`` (e.g. from :func:`grid_points`)."""
    q = _square("Q", Q)
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    if pts.shape[1] != q.shape[0]:
        raise ValueError(f"points must have shape (N, {q.shape[0]}), got {pts.shape}")
    fx = np.array([np.asarray(f_closed(p), dtype=float).reshape(-1) for p in pts])
    lhs = np.einsum("ki,ij,kj->k", pts, q, pts) + d * np.einsum("ki,ij,kj->k", fx, q, pts)
    thr = 2.0 * K_J * b
    holds = lhs >= thr
    norms = np.linalg.norm(pts, axis=1)
    r_fail = float(norms[~holds].max()) if np.any(~holds) else 0.0
    return DecreaseRegion(pts, lhs, thr, holds, r_fail)


def grid_points(axes: list[np.ndarray]) -> np.ndarray:
    """Tensor grid ``(prod len(axes_i), nx)`` from one 1-D array of values per state."""
    mesh = np.meshgrid(*[np.asarray(a, dtype=float) for a in axes], indexing="ij")
    return np.column_stack([m.reshape(-1) for m in mesh])


# ----------------------------------------------------------------------------- Proposition 1
@dataclass(frozen=True)
class Proposition1Check:
    """Validity of the neighbouring-extremal correction (thesis Proposition 1).

    ``dx0 = int_{t_k}^{t_{k+1}} g`` so ``|dx0| <= b h``; the correction neglects terms of
    order ``|dx0|^2 <= (b h)^2``. ``threshold`` is the largest ``(b h)^2`` (state units
    squared) the user accepts as negligible against the squared state scale of interest;
    ``holds`` is ``(b h)^2 <= threshold``. The thesis accepts 0.125 for its 4.5 example.

    Attributes:
        b: Perturbation bound. h: Execution period in s. dx0_bound: ``b h``.
        bh_squared: ``(b h)^2``. threshold: The accepted value. holds: The verdict.
    """

    b: float
    h: float
    dx0_bound: float
    bh_squared: float
    threshold: float
    holds: bool


def proposition1(b: float, h: float, threshold: float = 0.125) -> Proposition1Check:
    """``(b h)^2`` against ``threshold`` (default: the value the thesis calls negligible)."""
    for name, val in (("b", b), ("h", h), ("threshold", threshold)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"proposition1 needs {name} > 0 and finite, got {val}")
    bh2 = float((b * h) ** 2)
    return Proposition1Check(
        float(b), float(h), float(b * h), bh2, float(threshold), bh2 <= threshold
    )
