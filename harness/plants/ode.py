"""The ODE plant: the nominal model plus an additive disturbance, integrated finely.

The "real" system is ``x' = f(x, u) + g(t, x, u)`` with ``f`` the nominal model (CasADi,
:mod:`rhc.models`) and ``g`` a :class:`~harness.plants.base.Disturbance`. The plant state is the
nominal state, so ``measure()`` is the true state.

Integration (between physics steps ``dt``, input held over each step):

* ``"rk4"`` (default): classical fixed-step Runge-Kutta 4 with ``substeps`` equal sub-steps per
  physics step. Each physics step is first split at the disturbance's announced jump times
  (``breakpoints``), so a piecewise-constant ``g`` is integrated exactly across its switches;
  stage evaluations at a piece's right end see the piece's own (left-limit) value.
  For the double integrator with a piecewise-constant ``g`` this is exact (``A^2 = 0``);
  with the thesis's ``0.5 sin(t x)`` term at ``dt = 0.01`` s it agrees with a DOP853
  reference (rtol 1e-12) to 6e-12 over 20 s of closed loop from ``[6, 2, 5, -4]``
  (measured: about 50 us per physics step for the linear double integrator, whose
  ``f = A x + B u`` is evaluated with numpy).
* ``"dop853"``: :func:`scipy.integrate.solve_ivp` (DOP853, ``rtol``/``atol``) on each piece,
  the high-accuracy reference for nonlinear models or stiff user disturbances; about 5x slower
  on the same problem.

``extra["g"]`` ``(n, nx)`` is the *mean* of ``g`` over each physics step,
``(1/dt) int g dt``, integrated alongside the state by the same method, so that
``x(t + dt) = x(t) + int (f + g) dt`` holds with the recorded ``g``.

Failure: a non-finite input, a non-finite state or ``max |x_i| > state_limit`` ends the segment
with a :class:`~harness.plants.base.PlantFailure` (time, cause); the arrays stop at the last good
step, and the plant stays failed until ``reset`` (:mod:`harness.plants.base`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from harness.plants.base import (
    Disturbance,
    InputSchedule,
    PlantFailure,
    PlantSegment,
    check_n_steps,
    input_at,
    input_failure,
    stopped_segment,
)
from harness.typed_toml import InvalidField
from rhc.models import NominalModel

INTEGRATORS = ("rk4", "dop853")


MAX_SUBSTEPS = 1000
"""Most RK4 sub-steps per physics step (a finer step wants a smaller ``dt``): with the run's
step cap it bounds a run's integration work."""


@dataclass(frozen=True)
class Params:
    """ODE plant settings.

    Attributes:
        dt: Physics / output step in s: the input is sampled and held once per step and the
            state is recorded at every step.
        integrator: ``"rk4"`` (fixed-step Runge-Kutta 4) or ``"dop853"`` (scipy solve_ivp).
        substeps: RK4 sub-steps per physics step (ignored by DOP853), in [1, MAX_SUBSTEPS].
        rtol: Relative tolerance of DOP853 (dimensionless).
        atol: Absolute tolerance of DOP853 (state units).
        state_limit: A state with ``max |x_i|`` above this (state units) counts as diverged.
    """

    dt: float = 0.01
    integrator: str = "rk4"
    substeps: int = 1
    rtol: float = 1e-9
    atol: float = 1e-11
    state_limit: float = 1e6

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise InvalidField("dt", repr(self.dt), "a step > 0 s")
        if self.integrator not in INTEGRATORS:
            raise InvalidField("integrator", repr(self.integrator), f"one of {list(INTEGRATORS)}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int):
            raise InvalidField("substeps", repr(self.substeps), "an int")
        if not 1 <= self.substeps <= MAX_SUBSTEPS:
            raise InvalidField(
                "substeps", repr(self.substeps), f"an int in [1, {MAX_SUBSTEPS}] (MAX_SUBSTEPS)"
            )
        for name in ("rtol", "atol", "state_limit"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InvalidField(name, repr(value), "a finite number > 0")


class OdePlant:
    """Nominal model + disturbance as a :class:`~harness.plants.base.Plant`.

    Attributes:
        dt: Physics step in s.
        nx, nu: State and input dimensions of the nominal model.
        state_names, input_names: From the nominal model.
    """

    def __init__(
        self, params: Params, nominal: NominalModel, disturbance: Disturbance | None
    ) -> None:
        self.params = params
        self.nominal = nominal
        self.disturbance = disturbance
        self.dt = params.dt
        self.nx = nominal.nx
        self.nu = nominal.nu
        self.state_names = tuple(nominal.state_names)
        self.input_names = tuple(nominal.input_names)
        if disturbance is not None:
            check = getattr(disturbance, "check_dimension", None)
            if check is not None:
                check(self.nx)
        self._breakpoints = getattr(disturbance, "breakpoints", None)
        self._f = self._linear_rhs() if nominal.is_linear else nominal.rhs
        self._step = 0
        self._x = np.zeros(self.nx)
        self._failure: PlantFailure | None = None
        self._ready = False

    # -- protocol ---------------------------------------------------------------------------

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Restart at ``x0`` ``(nx,)``, time 0; the disturbance draws its realisation from rng."""
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (self.nx,):
            raise ValueError(f"ode plant x0 must have shape ({self.nx},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"ode plant x0 must be finite, got {x0}")
        if self.disturbance is not None:
            self.disturbance.reset(rng)
        self._x = x0.copy()
        self._step = 0
        self._failure = None
        self._ready = True

    @property
    def time(self) -> float:
        """Current simulated time in s (step counter times ``dt``, no drift)."""
        return self._step * self.dt

    @property
    def failure(self) -> PlantFailure | None:
        """The failure that stopped the plant, if any."""
        return self._failure

    def measure(self) -> np.ndarray:
        """The true (= nominal-coordinate) state ``(nx,)``."""
        return self._x.copy()

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps; ``u = schedule(i dt)`` is held over step ``i``.

        Returns a segment with ``t (m+1,)``, ``x (m+1, nx)``, ``u (m, nu)`` and
        ``extra["g"] (m, nx)``; ``m = n_steps`` unless the plant failed. A failed plant returns
        :func:`~harness.plants.base.stopped_segment`.

        Raises:
            RuntimeError: Before reset.
            ValueError: ``n_steps`` not an integer >= 1 or a schedule value of the wrong shape.
        """
        n_steps = check_n_steps(n_steps)
        if not self._ready:
            raise RuntimeError("ode plant advanced before reset(x0, rng)")
        if self._failure is not None:
            return stopped_segment(
                self.time, self._x, self.nu, self._failure, {}, {"g": (self.nx,)}
            )
        dt = self.dt
        ts = [self.time]
        xs = [self._x.copy()]
        us: list[np.ndarray] = []
        gs: list[np.ndarray] = []
        failure = None
        for i in range(n_steps):
            u = input_at(schedule, i * dt, self.nu)
            t0 = self.time
            t1 = (self._step + 1) * dt
            failure = input_failure(t0, u)
            if failure is not None:
                break
            x1, g_mean = self._step_once(self._x, u, t0, t1)
            cause = self._divergence(x1)
            if cause is not None:
                failure = PlantFailure(t1, f"{cause} at t = {t1:.6g} s")
                break
            self._x = x1
            self._step += 1
            ts.append(self.time)
            xs.append(x1)
            us.append(u)
            gs.append(g_mean)
        self._failure = failure
        return PlantSegment(
            t=np.array(ts),
            x=np.array(xs),
            u=np.array(us).reshape(len(us), self.nu),
            extra={"g": np.array(gs).reshape(len(gs), self.nx)},
            failure=failure,
        )

    # -- integration ------------------------------------------------------------------------

    def _divergence(self, x: np.ndarray) -> str | None:
        if not np.all(np.isfinite(x)):
            return f"state not finite (x = {x})"
        peak = float(np.max(np.abs(x)))
        limit = self.params.state_limit
        if peak > limit:
            return f"state diverged: max |x_i| = {peak:.3g} > state_limit {limit:g}"
        return None

    def _pieces(self, t0: float, t1: float) -> list[float]:
        cuts = [t0]
        if self._breakpoints is not None:
            cuts.extend(s for s in self._breakpoints(t0, t1) if t0 < s < t1)
        cuts.append(t1)
        return cuts

    def _linear_rhs(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """For a linear model, ``f = A x + B u + c`` with numpy (same values, ~10x cheaper)."""
        a, b = self.nominal.linearize_origin()
        c = self.nominal.rhs(np.zeros(self.nx), np.zeros(self.nu))
        return lambda x, u: a @ x + b @ u + c

    def _rhs(self, t: float, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f = self._f(x, u)
        if self.disturbance is None:
            return f, np.zeros(self.nx)
        g = np.asarray(self.disturbance(t, x, u), dtype=float)
        if g.shape != (self.nx,):
            raise ValueError(f"disturbance returned shape {g.shape}, expected ({self.nx},)")
        return f + g, g

    def _step_once(
        self, x: np.ndarray, u: np.ndarray, t0: float, t1: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Integrate one physics step; returns ``x(t1)`` and the mean of ``g`` over it."""
        cuts = self._pieces(t0, t1)
        g_int = np.zeros(self.nx)
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            b_left = math.nextafter(b, -math.inf)  # stay on this piece's side of a jump at b
            if self.params.integrator == "rk4":
                x, gi = self._rk4(x, u, a, b, b_left)
            else:
                x, gi = self._dop853(x, u, a, b, b_left)
            g_int += gi
        return x, g_int / (t1 - t0)

    def _rk4(
        self, x: np.ndarray, u: np.ndarray, a: float, b: float, b_left: float
    ) -> tuple[np.ndarray, np.ndarray]:
        m = self.params.substeps
        h = (b - a) / m
        g_int = np.zeros(self.nx)
        for j in range(m):
            ta = a + j * h
            tb = b_left if j == m - 1 else a + (j + 1) * h
            tm = ta + 0.5 * h
            k1, g1 = self._rhs(ta, x, u)
            k2, g2 = self._rhs(tm, x + 0.5 * h * k1, u)
            k3, g3 = self._rhs(tm, x + 0.5 * h * k2, u)
            k4, g4 = self._rhs(tb, x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            g_int += (h / 6.0) * (g1 + 2.0 * g2 + 2.0 * g3 + g4)
        return x, g_int

    def _dop853(
        self, x: np.ndarray, u: np.ndarray, a: float, b: float, b_left: float
    ) -> tuple[np.ndarray, np.ndarray]:
        nx = self.nx

        def fun(t: float, y: np.ndarray) -> np.ndarray:
            xdot, g = self._rhs(min(t, b_left), y[:nx], u)
            return np.concatenate([xdot, g])

        y0 = np.concatenate([x, np.zeros(nx)])
        sol = solve_ivp(
            fun, (a, b), y0, method="DOP853", rtol=self.params.rtol, atol=self.params.atol
        )
        if not sol.success:
            bad = np.full(nx, np.nan)
            return bad, bad
        return sol.y[:nx, -1], sol.y[nx:, -1]


def build(
    params: Params, nominal: NominalModel, disturbance: Disturbance | None = None
) -> OdePlant:
    """Build the ODE plant ``x' = f(x, u) + g(t, x, u)``.

    Raises:
        ValueError: The disturbance cannot act on the model's state dimension.
        TypeError: ``params`` is not :class:`Params` or ``nominal`` is not a NominalModel.
    """
    if not isinstance(params, Params):
        raise TypeError(f"ode plant needs harness.plants.ode.Params, got {type(params).__name__}")
    if not isinstance(nominal, NominalModel):
        raise TypeError(f"ode plant needs a rhc.models.NominalModel, got {type(nominal).__name__}")
    return OdePlant(params, nominal, disturbance)
