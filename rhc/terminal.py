"""Quasi-infinite horizon terminal ingredients (Chen & Allgoewer 1998).

For ``x' = f(x, u)`` with ``f(0, 0) = 0``, stage cost ``x'Qx + u'Ru`` (no factor 1/2)
and an input box ``u_lb <= u <= u_ub`` containing the origin in its interior:

1. ``A, B`` = Jacobians of ``f`` at the origin; ``S`` solves the Riccati equation
   ``A'S + SA - S B R^-1 B'S + Q = 0`` and ``K = -R^-1 B'S`` (law ``u = K x``);
   ``A_K = A + B K``.
2. ``kappa`` in ``[0, kappa_max)`` with ``kappa_max = -max Re eig(A_K)``.
3. ``P`` solves ``(A_K + kappa I)'P + P(A_K + kappa I) = -(Q + K'RK)``.
   With ``kappa = 0`` this is the Riccati equation itself, so ``P = S``.
4. ``alpha_input`` = the largest level with ``K x`` inside the box on
   ``{x'Px <= alpha}``: ``min_i b_i^2 / (k_i P^-1 k_i')``, ``b_i = min(u_ub_i, -u_lb_i)``.
5. For nonlinear ``f``, ``alpha <= alpha_input`` is further reduced until the
   linearisation error ``phi(x) = f(x, Kx) - A_K x`` satisfies ``x'P phi <= kappa x'Px``
   on the set (their Lemma 1). The maximum of ``x'P phi - kappa x'Px`` over the
   ellipsoid is found by dense seeded sampling (half the points on the boundary, half
   inside), the largest admissible level by bisection on ``alpha`` with those samples,
   and the result is then checked by IPOPT started from the worst samples (over the set
   and over its boundary); the direction of a violation IPOPT finds joins the samples and
   the bisection is repeated below the level, until IPOPT finds none.

A linear ``f`` with no input box gives ``alpha = inf`` (the whole space).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov

from rhc.models import NominalModel

DEFAULT_KAPPA_FRACTION = 0.5
"""Default ``kappa = 0.5 kappa_max``: the middle of the admissible range. ``kappa -> 0``
makes ``P`` the Riccati matrix (best cost-to-go estimate) but leaves no room for the
linearisation error of a nonlinear ``f`` (Lemma 1 then gives ``alpha -> 0``);
``kappa -> kappa_max`` makes ``P`` blow up. The midpoint balances the two."""


_IPOPT_BOUND_RELAX = 1e-8
"""IPOPT's ``bound_relax_factor`` in the Lemma-1 check (its default, stated): a constraint
bound ``b`` is relaxed by this times ``max(1, |b|)``."""

_WITNESS_SLACK = 10.0
"""How many bound relaxations outside the set an IPOPT answer may end and still count as a
witness (after scaling onto the boundary); farther out it did not converge."""

_IPOPT_ROUNDS = 20
"""Most IPOPT checks of one level search (each violation found joins the samples)."""


@dataclass(frozen=True)
class TerminalIngredients:
    """Terminal cost and set of the quasi-infinite horizon scheme.

    Attributes:
        K: Linear feedback ``(nu, nx)``, ``u = K x`` (LQR gain of the linearisation).
        A_K: Closed-loop matrix ``A + B K`` ``(nx, nx)``.
        kappa: The chosen ``kappa`` (1/s).
        kappa_max: ``-max Re eig(A_K)`` (1/s); ``kappa`` lies in ``[0, kappa_max)``.
        P: Terminal weight ``(nx, nx)``, symmetric positive definite.
        alpha: Terminal set level, ``{x'Px <= alpha}``; ``inf`` for the whole space.
        alpha_input: Level allowed by the input box alone (``inf`` without a box).
        alpha_method: How ``alpha`` was found.
        riccati: Riccati solution ``S`` ``(nx, nx)`` of ``(A, B, Q, R)``.
    """

    K: np.ndarray
    A_K: np.ndarray
    kappa: float
    kappa_max: float
    P: np.ndarray
    alpha: float
    alpha_input: float
    alpha_method: str
    riccati: np.ndarray


def _square(name: str, a: np.ndarray, n: int) -> np.ndarray:
    mat = np.asarray(a, dtype=float)
    if mat.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n}, {n}), got {mat.shape}")
    if not np.allclose(mat, mat.T, atol=1e-12):
        raise ValueError(f"{name} must be symmetric, got {mat.tolist()}")
    return mat


def _bound_radii(u_lb: np.ndarray | None, u_ub: np.ndarray | None, nu: int) -> np.ndarray:
    """Per-input symmetric bound ``b_i = min(u_ub_i, -u_lb_i)`` (``inf`` if unbounded)."""
    lb = np.full(nu, -np.inf) if u_lb is None else np.asarray(u_lb, dtype=float).reshape(-1)
    ub = np.full(nu, np.inf) if u_ub is None else np.asarray(u_ub, dtype=float).reshape(-1)
    for name, b in (("u_lb", lb), ("u_ub", ub)):
        if b.shape != (nu,):
            raise ValueError(f"{name} must have shape ({nu},), got {b.shape}")
    if np.any(lb >= 0) or np.any(ub <= 0):
        raise ValueError(
            f"the input box must contain u = 0 in its interior (u_lb < 0 < u_ub); "
            f"got u_lb={lb.tolist()}, u_ub={ub.tolist()}"
        )
    return np.minimum(ub, -lb)


def input_box_level(K: np.ndarray, P: np.ndarray, radii: np.ndarray) -> float:
    """Largest ``alpha`` with ``|k_i x| <= radii_i`` for all ``x'Px <= alpha``.

    ``max_{x'Px <= alpha} k_i x = sqrt(alpha k_i P^-1 k_i')``, hence
    ``alpha = min_i radii_i^2 / (k_i P^-1 k_i')``; rows with ``k_i = 0`` or an
    infinite radius impose nothing.
    """
    p_inv = np.linalg.inv(P)
    levels = [np.inf]
    for k_i, b_i in zip(K, radii, strict=True):
        q = float(k_i @ p_inv @ k_i)
        if np.isfinite(b_i) and q > 0:
            levels.append(b_i**2 / q)
    return float(min(levels))


class _Lemma1Check:
    """Evaluates ``g(x) = x'P phi(x) - kappa x'Px`` on batches and polishes maxima by IPOPT."""

    def __init__(
        self, model: NominalModel, K: np.ndarray, A_K: np.ndarray, P: np.ndarray, kappa: float
    ) -> None:
        x = ca.SX.sym("x", model.nx)
        phi = model.f(x, ca.mtimes(ca.DM(K), x)) - ca.mtimes(ca.DM(A_K), x)
        pdm = ca.DM(P)
        quad = ca.dot(x, ca.mtimes(pdm, x))
        g = ca.dot(x, ca.mtimes(pdm, phi)) - kappa * quad
        self._g = ca.Function("lemma1_margin", [x], [g], ["x"], ["g"])
        self._quad = ca.Function("level", [x], [quad], ["x"], ["xPx"])
        self._alpha = ca.SX.sym("alpha")
        nlp = {"x": x, "p": self._alpha, "f": -g, "g": quad}
        self._ipopt = ca.nlpsol(
            "lemma1_max",
            "ipopt",
            nlp,
            {
                "ipopt.print_level": 0,
                "print_time": False,
                "ipopt.sb": "yes",
                "ipopt.max_iter": 200,
                "ipopt.tol": 1e-12,
                "ipopt.bound_relax_factor": _IPOPT_BOUND_RELAX,
            },
        )
        self._batch: dict[int, ca.Function] = {}

    def margins(self, xs: np.ndarray) -> np.ndarray:
        """``g`` on ``xs`` ``(N, nx)``; returns ``(N,)``."""
        n = xs.shape[0]
        if n not in self._batch:
            self._batch[n] = self._g.map(n)
        return np.asarray(self._batch[n](xs.T), dtype=float).reshape(n)

    def polish(
        self, alpha: float, starts: np.ndarray, regions: Sequence[str] = ("set", "boundary")
    ) -> tuple[float, np.ndarray]:
        """Local maxima of ``g`` on ``{x'Px <= alpha}`` from ``starts`` ``(k, nx)``.

        From each start IPOPT maximises ``g`` over each of ``regions``: ``"set"``
        (``x'Px <= alpha``) and ``"boundary"`` (``x'Px = alpha``; the origin, where
        ``g = 0`` is a local maximum, cannot attract that one). IPOPT relaxes inequality
        bounds by ``_IPOPT_BOUND_RELAX max(1, alpha)``, so an answer up to
        ``_WITNESS_SLACK`` times that outside is scaled onto the boundary and ``g``
        evaluated there: every witness lies in the set. An answer farther out (IPOPT did
        not converge) is dropped.

        Returns:
            ``(g_max, x_max)``: the largest ``g`` found (``-inf`` when every answer was
            dropped) and its point ``(nx,)``.
        """
        lower = {"set": -np.inf, "boundary": alpha}
        best_g, best_x = -np.inf, starts[0]
        slack = _WITNESS_SLACK * _IPOPT_BOUND_RELAX * max(1.0, alpha)
        for x0 in starts:
            for region in regions:
                sol = self._ipopt(x0=x0, p=alpha, lbg=lower[region], ubg=alpha)
                xs = np.asarray(sol["x"], dtype=float).reshape(-1)
                level = float(self._quad(xs))
                if level > alpha + slack:
                    continue  # IPOPT ended outside the set: not a valid witness
                if level > alpha:
                    xs = xs * np.sqrt(alpha / level)
                gx = float(self._g(xs))
                if gx > best_g:
                    best_g, best_x = gx, xs
        return best_g, best_x


def _unit_ellipsoid_samples(P: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points with ``y'Py <= 1``: half on the boundary, half uniform inside. ``(n, nx)``."""
    nx = P.shape[0]
    d = rng.normal(size=(n, nx))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rho = np.ones(n)
    rho[n // 2 :] = rng.uniform(size=n - n // 2) ** (1.0 / nx)
    chol = np.linalg.cholesky(P)  # P = L L'; y = L^-T z has y'Py = |z|^2
    return np.linalg.solve(chol.T, (d * rho[:, None]).T).T


def _lemma1_level(
    check: _Lemma1Check,
    P: np.ndarray,
    alpha_hi: float,
    n_samples: int,
    rng: np.random.Generator,
    alpha_cap: float,
    rel_tol: float,
) -> tuple[float, str]:
    """Largest level ``<= alpha_hi`` on which the Lemma-1 margin is ``<= 0``."""
    unit = _unit_ellipsoid_samples(P, n_samples, rng)
    scale = float(np.max(np.abs(P)))

    def worst(alpha: float) -> tuple[float, np.ndarray]:
        xs = np.sqrt(alpha) * unit
        g = check.margins(xs)
        return float(g.max()), xs[np.argsort(g)[-5:]]

    def violated(g: float, alpha: float) -> bool:
        return g > 1e-12 * scale * alpha

    note = ""
    if not np.isfinite(alpha_hi):  # no input box: grow until a violation appears
        alpha_hi = 1.0
        while not violated(worst(alpha_hi)[0], alpha_hi) and alpha_hi < alpha_cap:
            alpha_hi *= 4.0
        if alpha_hi >= alpha_cap:
            alpha_hi, note = alpha_cap, f"; no violation found up to the cap {alpha_cap:g}"
    for _ in range(_IPOPT_ROUNDS):
        lo, hi = 0.0, alpha_hi
        if violated(worst(hi)[0], hi):
            while hi - lo > rel_tol * hi:
                mid = 0.5 * (lo + hi)
                if violated(worst(mid)[0], mid):
                    hi = mid
                else:
                    lo = mid
        else:
            lo = hi
        if lo <= 0.0:
            return 0.0, "Lemma 1 fails arbitrarily close to the origin (try kappa > 0)"
        g_opt, x_opt = check.polish(lo, worst(lo)[1])
        if not violated(g_opt, lo):
            return lo, note if lo >= alpha_cap else ""
        # IPOPT found a violation x_opt inside {x'Px <= lo}: it joins the (unit-level)
        # samples as x_opt / sqrt(lo), so the next bisection, below lo, puts the level under
        # it and every later level is checked against it too.
        unit = np.vstack([unit, x_opt / np.sqrt(lo)])
        alpha_hi = lo
    raise RuntimeError(
        f"the Lemma-1 level search did not settle: IPOPT still found violations after "
        f"{_IPOPT_ROUNDS} rounds (last level {lo:.6g}); raise n_samples"
    )


def terminal_ingredients(
    model: NominalModel,
    Q: np.ndarray,
    R: np.ndarray,
    u_lb: np.ndarray | None = None,
    u_ub: np.ndarray | None = None,
    kappa: float | None = None,
    *,
    n_samples: int = 4000,
    rng: np.random.Generator | None = None,
    alpha_cap: float = 1e8,
    rel_tol: float = 1e-6,
) -> TerminalIngredients:
    """Compute ``K``, ``kappa``, ``P``, ``alpha`` for the quasi-infinite horizon scheme.

    Args:
        model: Nominal model with ``f(0, 0) = 0``.
        Q: State weight ``(nx, nx)``, symmetric positive semidefinite.
        R: Input weight ``(nu, nu)``, symmetric positive definite.
        u_lb, u_ub: Input box ``(nu,)`` (``-inf`` / ``inf`` entries allowed) or None.
        kappa: In ``[0, kappa_max)`` (1/s); None picks
            ``DEFAULT_KAPPA_FRACTION * kappa_max``.
        n_samples: Points of the Lemma-1 sampling (nonlinear ``f`` only).
        rng: Generator for those samples; None uses ``default_rng(0)`` (deterministic).
        alpha_cap: Largest level searched for a nonlinear ``f`` without an input box.
        rel_tol: Relative tolerance of the bisection on ``alpha``.

    Returns:
        The ingredients; ``alpha_method`` says how ``alpha`` was found.

    Raises:
        ValueError: bad shapes, ``f(0, 0) != 0``, a box not containing ``0`` in its
            interior, an unstabilisable linearisation or ``kappa`` out of range.
        RuntimeError: the Lemma-1 search did not settle (IPOPT still found violations
            after ``_IPOPT_ROUNDS`` rounds); no unverified level is returned.
    """
    nx, nu = model.nx, model.nu
    Q = _square("Q", Q, nx)
    R = _square("R", R, nu)
    if np.linalg.eigvalsh(R).min() <= 0:
        raise ValueError(f"R must be positive definite, got {R.tolist()}")
    if np.linalg.eigvalsh(Q).min() < -1e-12:
        raise ValueError(f"Q must be positive semidefinite, got {Q.tolist()}")
    f00 = model.rhs(np.zeros(nx), np.zeros(nu))
    if np.max(np.abs(f00)) > 1e-12:
        raise ValueError(f"the origin must be an equilibrium, f(0, 0) = {f00.tolist()}")
    radii = _bound_radii(u_lb, u_ub, nu)

    A, B = model.linearize_origin()
    try:
        S = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(
            f"no stabilising Riccati solution for the linearisation of {model.name!r} at the "
            f"origin ((A, B) must be stabilisable and (Q, A) detectable): {exc}"
        ) from None
    K = -np.linalg.solve(R, B.T @ S)
    A_K = A + B @ K
    kappa_max = float(-np.max(np.linalg.eigvals(A_K).real))
    if kappa is None:
        kappa = DEFAULT_KAPPA_FRACTION * kappa_max
    kappa = float(kappa)
    if not 0.0 <= kappa < kappa_max:
        raise ValueError(
            f"kappa must lie in [0, kappa_max) = [0, {kappa_max:.6g}) for {model.name!r}, "
            f"got {kappa}"
        )
    a_shift = A_K + kappa * np.eye(nx)
    P = solve_continuous_lyapunov(a_shift.T, -(Q + K.T @ R @ K))
    P = 0.5 * (P + P.T)
    if np.linalg.eigvalsh(P).min() <= 0:
        raise ValueError(
            f"P is not positive definite (eigenvalues {np.linalg.eigvalsh(P).tolist()}); "
            "Q + K'RK must be positive definite on the unobservable modes"
        )
    alpha_input = input_box_level(K, P, radii)

    if model.is_linear:
        alpha = alpha_input
        method = (
            "input box, closed form min_i b_i^2/(k_i P^-1 k_i')"
            if np.isfinite(alpha)
            else "linear f and no input box: the whole state space"
        )
    else:
        check = _Lemma1Check(model, K, A_K, P, kappa)
        gen = np.random.default_rng(0) if rng is None else rng
        alpha, note = _lemma1_level(check, P, alpha_input, n_samples, gen, alpha_cap, rel_tol)
        method = (
            f"Lemma 1 below the input-box level {alpha_input:.6g}: bisection on alpha "
            f"(rel. tol {rel_tol:g}) with {n_samples} sampled points, maxima checked by "
            f"IPOPT{note}"
        )
    for a in (K, A_K, P, S):
        a.setflags(write=False)
    return TerminalIngredients(
        K=K,
        A_K=A_K,
        kappa=kappa,
        kappa_max=kappa_max,
        P=P,
        alpha=float(alpha),
        alpha_input=alpha_input,
        alpha_method=method,
        riccati=S,
    )
