"""The optimal control problem, described apart from any solver.

``min_u  int_0^T (x'Qx + u'Ru) dt + x(T)'P x(T)``  (no factor 1/2)
subject to ``x' = f(x, u)``, ``u_lb <= u <= u_ub`` (optional box), optionally the
terminal set ``x(T)'P x(T) <= alpha`` and a terminal equality ``psi(x(T)) = 0``.

Two optional extensions, honoured only by the solvers of :mod:`rhc.solvers.nmpc` and
:mod:`rhc.solvers.rti` (the others refuse an OCP that has them, see
:func:`rhc.solvers.make_solver`):

* general linear constraints ``G [x; u] <= g`` (e.g. wheel torques and wheel speeds of a
  differential drive written through its geometry); where they are imposed is the solver's
  statement (the shooting solvers: at both ends of every control interval);
* a time-varying reference :class:`Reference`: the cost becomes
  ``int (x - x_r(t))'Q(x - x_r(t)) + (u - u_r(t))'R(u - u_r(t)) dt`` plus
  ``(x(T) - x_r(T))'P(x(T) - x_r(T))``, with ``t`` the absolute time (the plan start ``t0`` is
  given to each solve).

A third, :class:`FlatDrive`, is honoured only by :mod:`rhc.solvers.bspline_flat_torque`: the
dynamic unicycle behind a double integrator of its off-axis point (the flat map's ``M``, ``J``,
``La``) and its wheel rows, written on the unicycle state and wrench the flat map gives, so
the wheel torques are nonlinear constraints on the flat outputs.

A solver is built once from an :class:`OCP` and then solved many times from
different initial states.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from rhc.arrays import readonly_copy
from rhc.flat import FlatParams
from rhc.models import NominalModel


@dataclass(frozen=True)
class Reference:
    """A time-parametrised reference ``t -> (x_r(t), u_r(t))``.

    Attributes:
        fn: CasADi function of one scalar input ``t`` (absolute time in s) with two outputs,
            ``x_r (nx,)`` and ``u_r (nu,)`` in the model's units; smooth in ``t`` (it is
            evaluated inside the RK4 steps of the cost).
        name: What the reference is, for messages and logs.
    """

    fn: ca.Function = field(compare=False)
    name: str = "reference"

    def __post_init__(self) -> None:
        if not isinstance(self.fn, ca.Function):
            raise TypeError(f"Reference.fn must be a casadi.Function, got {type(self.fn).__name__}")
        if self.fn.n_in() != 1 or self.fn.size_in(0) != (1, 1) or self.fn.n_out() != 2:
            raise ValueError(
                f"Reference.fn must map a scalar t to (x_r, u_r), got {self.fn.n_in()} inputs "
                f"and {self.fn.n_out()} outputs"
            )

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(x_r(t) (nx,), u_r(t) (nu,))`` at absolute time ``t`` in s."""
        xr, ur = self.fn(float(t))
        return np.asarray(xr, dtype=float).reshape(-1), np.asarray(ur, dtype=float).reshape(-1)


@dataclass(frozen=True)
class OCP:
    """A finite-horizon optimal control problem.

    Attributes:
        model: Nominal model ``f``.
        horizon: Prediction horizon ``T`` in s.
        Q: State weight ``(nx, nx)``, symmetric positive semidefinite.
        R: Input weight ``(nu, nu)``, symmetric positive definite.
        P: Terminal weight ``(nx, nx)``; zero matrix for none.
        u_lb: Lower input bound ``(nu,)`` or None (unbounded). Entries may be ``-inf``.
        u_ub: Upper input bound ``(nu,)`` or None.
        terminal_alpha: Level of the terminal set ``x'Px <= alpha``, or None.
        terminal_constraint: CasADi function ``psi(x) -> (m,)`` with ``psi(x(T)) = 0``, or None.
        G: Linear constraint matrix ``(m, nx + nu)`` of ``G [x; u] <= g``, or None.
        g: Its right-hand side ``(m,)`` (finite), or None (exactly when ``G`` is None).
        reference: Time-varying reference of the cost, or None (regulation to the origin).
        flat_drive: The differential drive behind a double-integrator model and its wheel
            limits (:class:`FlatDrive`), or None.
    """

    model: NominalModel
    horizon: float
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    u_lb: np.ndarray | None = None
    u_ub: np.ndarray | None = None
    terminal_alpha: float | None = None
    terminal_constraint: ca.Function | None = field(default=None, compare=False)
    G: np.ndarray | None = None
    g: np.ndarray | None = None
    reference: Reference | None = field(default=None, compare=False)
    flat_drive: FlatDrive | None = None

    def __post_init__(self) -> None:
        nx, nu = self.model.nx, self.model.nu
        if self.flat_drive is not None:
            if not isinstance(self.flat_drive, FlatDrive):
                raise TypeError(
                    f"OCP.flat_drive must be a FlatDrive, got {type(self.flat_drive).__name__}"
                )
            if (nx, nu) != (4, 2):
                raise ValueError(
                    f"OCP.flat_drive needs the double integrator of the off-axis point "
                    f"(nx = 4, nu = 2); model {self.model.name!r} has nx = {nx}, nu = {nu}"
                )
        for name, shape in (("Q", (nx, nx)), ("R", (nu, nu)), ("P", (nx, nx))):
            mat = np.asarray(getattr(self, name), dtype=float)
            if mat.shape != shape:
                raise ValueError(f"OCP.{name} must have shape {shape}, got {mat.shape}")
            if not np.allclose(mat, mat.T, atol=1e-12):
                raise ValueError(f"OCP.{name} must be symmetric, got {mat.tolist()}")
            object.__setattr__(self, name, readonly_copy(mat))
        if np.linalg.eigvalsh(self.R).min() <= 0:
            raise ValueError(f"OCP.R must be positive definite, got {self.R.tolist()}")
        if np.linalg.eigvalsh(self.Q).min() < -1e-12:
            raise ValueError(f"OCP.Q must be positive semidefinite, got {self.Q.tolist()}")
        if not self.horizon > 0:
            raise ValueError(f"OCP.horizon must be > 0 s, got {self.horizon}")
        for name in ("u_lb", "u_ub"):
            b = getattr(self, name)
            if b is not None:
                b = np.asarray(b, dtype=float).reshape(-1)
                if b.shape != (nu,):
                    raise ValueError(f"OCP.{name} must have shape ({nu},), got {b.shape}")
                object.__setattr__(self, name, readonly_copy(b))
        if self.u_lb is not None and self.u_ub is not None and np.any(self.u_lb > self.u_ub):
            raise ValueError(f"OCP input box is empty: u_lb={self.u_lb} > u_ub={self.u_ub}")
        self._check_linear_constraints()
        if self.reference is not None:
            xr, ur = self.reference.at(0.0)
            if xr.shape != (nx,) or ur.shape != (nu,):
                raise ValueError(
                    f"OCP.reference must give x_r ({nx},) and u_r ({nu},), got {xr.shape} "
                    f"and {ur.shape}"
                )

    def _check_linear_constraints(self) -> None:
        """``G (m, nx + nu)`` and finite ``g (m,)`` together, or neither."""
        if (self.G is None) != (self.g is None):
            raise ValueError("OCP.G and OCP.g must be given together (G [x; u] <= g)")
        if self.G is None:
            return
        n = self.model.nx + self.model.nu
        gm = np.atleast_2d(np.asarray(self.G, dtype=float))
        gv = np.asarray(self.g, dtype=float).reshape(-1)
        if gm.ndim != 2 or gm.shape[1] != n or gv.shape != (gm.shape[0],):
            raise ValueError(
                f"OCP.G must have shape (m, {n}) and OCP.g shape (m,), "
                f"got {gm.shape} and {gv.shape}"
            )
        if not (np.all(np.isfinite(gm)) and np.all(np.isfinite(gv))):
            raise ValueError(
                f"OCP.G and OCP.g must be finite, got G={gm.tolist()}, g={gv.tolist()}"
            )
        object.__setattr__(self, "G", readonly_copy(gm))
        object.__setattr__(self, "g", readonly_copy(gv))

    @property
    def has_linear_constraints(self) -> bool:
        """True when the OCP carries ``G [x; u] <= g``."""
        return self.G is not None and self.G.shape[0] > 0

    @property
    def has_input_bounds(self) -> bool:
        """True when at least one input bound is finite."""
        lb_finite = self.u_lb is not None and bool(np.any(np.isfinite(self.u_lb)))
        ub_finite = self.u_ub is not None and bool(np.any(np.isfinite(self.u_ub)))
        return lb_finite or ub_finite

    def lower_bound(self) -> np.ndarray:
        """Input lower bound ``(nu,)`` with ``-inf`` where unbounded."""
        return np.full(self.model.nu, -np.inf) if self.u_lb is None else np.array(self.u_lb)

    def upper_bound(self) -> np.ndarray:
        """Input upper bound ``(nu,)`` with ``+inf`` where unbounded."""
        return np.full(self.model.nu, np.inf) if self.u_ub is None else np.array(self.u_ub)

    def stage_cost(self, x: np.ndarray, u: np.ndarray) -> float:
        """``x'Qx + u'Ru`` for one ``x (nx,)``, ``u (nu,)``."""
        return float(x @ self.Q @ x + u @ self.R @ u)

    def terminal_cost(self, x: np.ndarray) -> float:
        """``x'Px``."""
        return float(x @ self.P @ x)


def differential_drive_rows(
    wheel_radius: float,
    half_track: float,
    torque_limit: float,
    wheel_speed_limit: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``G [x; u] <= g`` of a differential drive's wheel limits on the dynamic unicycle.

    State ``[x, y, th, v, w]``, input ``[F, tau]`` (:func:`rhc.models.dynamic_unicycle`). The
    wheel torques are ``tau_r,l = r/2 (F +- tau/b)`` and the wheel speeds
    ``omega_r,l = (v +- b w)/r`` (``r`` wheel radius, ``b`` half track), so
    ``|tau_r|, |tau_l| <= torque_limit`` and ``|omega_r|, |omega_l| <= wheel_speed_limit`` are
    four linear rows each.

    Args:
        wheel_radius: ``r`` in m (> 0).
        half_track: ``b``, half the distance between the wheels, in m (> 0).
        torque_limit: Largest wheel torque in N m (> 0).
        wheel_speed_limit: Largest wheel speed in rad/s (> 0), or None for no speed rows.

    Returns:
        ``(G (m, 7), g (m,))`` with ``m = 4`` or ``8``: torque rows first, then speed rows.
    """
    values = {"wheel_radius": wheel_radius, "half_track": half_track, "torque_limit": torque_limit}
    if wheel_speed_limit is not None:
        values["wheel_speed_limit"] = wheel_speed_limit
    for name, v in values.items():
        if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
            raise ValueError(
                f"differential_drive_rows: {name} must be a finite number > 0, got {v!r}"
            )
    r, b = float(wheel_radius), float(half_track)
    rows, rhs = [], []
    for sign in (1.0, -1.0):  # right, left wheel
        torque = np.array([0, 0, 0, 0, 0, r / 2, sign * r / (2 * b)])
        rows += [torque, -torque]
        rhs += [torque_limit, torque_limit]
    if wheel_speed_limit is not None:
        for sign in (1.0, -1.0):
            speed = np.array([0, 0, 0, 1 / r, sign * b / r, 0, 0])
            rows += [speed, -speed]
            rhs += [wheel_speed_limit, wheel_speed_limit]
    return np.array(rows, dtype=float), np.array(rhs, dtype=float)


@dataclass(frozen=True)
class FlatDrive:
    """A differential drive behind the double integrator ``[p_x, p_x', p_y, p_y']`` of its
    off-axis point, with its wheel limits (:func:`differential_drive_rows`).

    Through the flat map (:mod:`rhc.flat`) the outputs ``p``, ``p'``, ``p''`` and the heading
    ``th`` give the unicycle state ``[x, y, th, v, w]`` and the wrench ``[F, tau]``; the wheel
    rows ``G [s; wrench] <= g`` on them are nonlinear in the flat outputs.

    Attributes:
        flat: ``M`` (kg), ``J`` (kg m^2), ``La`` (m) of the flat map, as the plant's input
            path uses them.
        wheel_radius: ``r`` in m. half_track: ``b`` in m.
        torque_limit: Largest wheel torque in N m.
        speed_limit: Largest wheel speed in rad/s, or None for no speed rows.
    """

    flat: FlatParams
    wheel_radius: float
    half_track: float
    torque_limit: float
    speed_limit: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.flat, FlatParams):
            raise TypeError(f"FlatDrive.flat must be FlatParams, got {type(self.flat).__name__}")
        self.rows()  # the geometry and limits are checked there

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``(G (m, 7), g (m,))`` of :func:`differential_drive_rows`: torque rows first
        (right ``+``, right ``-``, left ``+``, left ``-``), then the speed rows."""
        return differential_drive_rows(
            self.wheel_radius, self.half_track, self.torque_limit, self.speed_limit
        )
