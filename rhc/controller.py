"""Receding horizon controllers: a slow ``plan`` and a fast ``act``.

The runner calls :meth:`Controller.decide` once per control period ``h`` at
``t_k = k h`` with the state measured at ``t_k`` and applies the returned
schedule on ``[t_k, t_k + h)``. Everything about *when* a plan is computed and
from which state lives inside the controller (see the mode classes below);
the runner owns only time.

Modes (thesis ch. 4, Algorithm 1; ``docs/methods.md`` has the timing diagram):

* ``ideal``: zero computation time. At ``t_k`` solve from ``x_k``, apply ``u*(0..h)`` at once.
* ``delayed``: solve from ``x_k`` during ``[t_k, t_{k+1}]``; the answer is applied on
  ``[t_{k+1}, t_{k+2})``. With ``delayed_alignment = "start"`` (default) the plan is applied
  from its beginning, ``u*(tau; x_k)`` for ``tau`` in ``[0, h)``: the input computed for a state
  one period old -- the naive implementation that ignores the delay. With ``"time_aligned"``
  the part meant for that time, ``u*(h + tau; x_k)``, is applied. First period: ``u = 0``.
* ``unmodified`` (predict-ahead): at ``t_k`` predict ``x(t_{k+1})`` with the nominal model under
  the input being applied on ``[t_k, t_{k+1})``, solve from the prediction, apply ``u*(0..h)``
  on ``[t_{k+1}, t_{k+2})``. First period: ``u = 0``.
* ``corrected``: as ``unmodified``; right after the solve the neighbouring-extremal sweep is
  computed (:func:`rhc.extremal.prepare`); at ``t_{k+1}`` only the forward part runs with
  ``dx0 = x_{k+1} - x_predicted`` (:func:`rhc.extremal.correct`) and ``u* + du`` is applied.
  ``correction_enabled = False`` applies ``u*`` itself: exactly ``unmodified``.

Delay source: ``"simulated"`` -- the answer is ready exactly at the deadline; ``"measured"`` --
the wall time of the solve (plus the sweep for ``corrected``) is compared with ``h``; an
overrun is a missed deadline: the late plan is abandoned, the previous plan's tail is applied,
and the decision at the period the plan was meant for reports ``deadline_missed``. A failed
solve likewise falls back to the previous plan's tail (``u = 0`` when there is none). ``ideal``
has no deadline by definition.
"""

from __future__ import annotations

import bisect
import functools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, cast, runtime_checkable

import casadi as ca
import numpy as np

from rhc import extremal
from rhc.plan import Plan
from rhc.solvers.base import OCPSolver, TimedOCPSolver
from rhc.solvers.settings import check_choice, check_int

InputSchedule = Callable[[float], np.ndarray]
"""``u(tau)`` ``(nu,)`` for ``tau`` in s since the period start, ``0 <= tau < h``."""


@dataclass(frozen=True)
class ControlDecision:
    """What a controller decided at ``t_k``.

    Attributes:
        schedule: Input to apply on ``[t_k, t_k + h)``.
        solve_status: Status of the solve started at this step (``"none"`` if no solve).
        solve_time: Wall time of that solve in s (``nan`` if none).
        fallback: Why the applied input is not a fresh plan's (``None`` if it is), e.g.
            ``"first period: u = 0"``, ``"solve failed: ..."``, ``"deadline missed"``.
        deadline_missed: True when a measured solve overran ``h``.
        info: Further scalar diagnostics logged per period (e.g. ``"dx0_norm"``,
            ``"correction_time"``, ``"sweep_time"``), all floats.
    """

    schedule: InputSchedule
    solve_status: str = "none"
    solve_time: float = float("nan")
    fallback: str | None = None
    deadline_missed: bool = False
    info: Mapping[str, float] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """A receding horizon controller in one mode: the one protocol the runner drives.

    The thesis modes below and any external controller (``harness.controllers``,
    ``docs/controllers.md``) implement it. Per run: ``reset()`` once, then at every
    ``t_k = k h`` one ``decide(k, t_k, x_k)`` -- the slow *plan*, which may solve, predict or
    correct, and reports the wall time of its solve -- whose ``schedule`` is the fast *act*:
    the plant calls ``schedule(tau)`` (or its optional vectorised ``sample(taus)``) at each
    physics step start ``tau = i dt``, ``0 <= tau < h``, and holds the value over the step.
    A schedule must be cheap, depend on ``tau`` only, and return ``(nu,)`` floats. Randomness
    belongs to the plant (its Generator), so equal runs give equal logs; an exception from
    ``decide`` ends the run as a controller failure with the data kept.
    """

    mode: str
    """The mode's name; the run log is labelled with it."""
    period: float
    """Control / execution period ``h`` in s."""

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        ...

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Decide the input for ``[t, t + h)`` given the state ``x`` ``(nx,)`` measured at ``t``."""
        ...


MODES = ("ideal", "delayed", "unmodified", "corrected")
"""Controller modes, see the module docstring."""
OBSERVER_MODES = tuple(f"{m}+observer" for m in MODES)
"""Each mode with disturbance estimation in its target and prediction (:mod:`rhc.offset_free`);
their decisions report ``estimation_time`` and ``g_hat_<state>`` beside :data:`INFO_KEYS`."""
NMPC_MODES = ("rti", "advanced_step")
"""Nonlinear-MPC modes (real-time iteration, advanced-step NMPC), :mod:`rhc.nmpc_modes`."""
ALL_MODES = MODES + OBSERVER_MODES + NMPC_MODES
"""Every mode :func:`make_controller` builds."""
DELAY_SOURCES = ("simulated", "measured")
"""Where the computation delay comes from."""
CORRECTIONS = extremal.VARIANTS
"""Neighbouring-extremal correction variants (``corrected`` mode)."""
DELAYED_ALIGNMENTS = ("start", "time_aligned")
"""Which part of a one-period-old plan the ``delayed`` mode applies."""
INFO_KEYS = ("dx0_norm", "sweep_time", "correction_time", "prediction_time", "du_max")
"""Per-period diagnostics every mode reports (``nan`` where a mode has no such step)."""

PREDICTION_MAX_STEPS = 100_000
"""Largest ``prediction_steps``: the RK4 steps of one period's prediction run at every period."""


@dataclass(frozen=True)
class ControllerSettings:
    """Configuration of one controller.

    Attributes:
        mode: One of :data:`MODES`.
        period: Control / execution period ``h`` in s (> 0, shorter than the OCP horizon).
        delay_source: ``"simulated"`` (answer ready exactly at the deadline) or ``"measured"``
            (real wall-clock solve time; an overrun of ``h`` is a missed deadline).
        correction: Variant of the ``corrected`` mode: ``"unconstrained"`` (the thesis),
            ``"saturate"`` or ``"active_set"`` (see :mod:`rhc.extremal`).
        correction_enabled: ``False`` computes the sweep but applies the nominal ``u*``:
            ``corrected`` then reduces exactly to ``unmodified``.
        prediction_steps: RK4 steps over ``[0, h]`` of the nominal prediction; the input is
            sampled at each step start and held over the step, like the runner's plants do
            (choose ``h / dt`` to match a plant's physics step ``dt``).
        sweep_max_step: Longest substep in s of the sweep and of the on-line forward part.
        sweep_method: Integrator of the sweep, ``"rk4"`` (explicit; the step must resolve the
            Riccati equation's fastest rate) or ``"magnus"`` (transition-matrix form, stable
            at any step), see :mod:`rhc.extremal`.
        active_tol: Distance to a bound (input units) under which a nominal input counts as
            active (``"active_set"``).
        delayed_alignment: ``"start"`` or ``"time_aligned"`` (``delayed`` mode only).
        warm_start: Pass the previous plan to the solver as a warm start.
    """

    mode: str
    period: float
    delay_source: str = "simulated"
    correction: str = "unconstrained"
    correction_enabled: bool = True
    prediction_steps: int = 50
    sweep_max_step: float = 0.02
    active_tol: float = 1e-6
    delayed_alignment: str = "start"
    warm_start: bool = True
    sweep_method: str = "rk4"

    def __post_init__(self) -> None:
        for name, value, allowed in (
            ("mode", self.mode, ALL_MODES),
            ("delay_source", self.delay_source, DELAY_SOURCES),
            ("correction", self.correction, CORRECTIONS),
            ("delayed_alignment", self.delayed_alignment, DELAYED_ALIGNMENTS),
        ):
            if value not in allowed:
                raise ValueError(
                    f"ControllerSettings.{name} must be one of {allowed}, got {value!r}"
                )
        if not (isinstance(self.period, int | float) and math.isfinite(self.period)):
            raise TypeError(
                f"ControllerSettings.period must be a finite number, got {self.period!r}"
            )
        if not self.period > 0:
            raise ValueError(f"ControllerSettings.period must be > 0 s, got {self.period}")
        check_int(self, "prediction_steps", 1, PREDICTION_MAX_STEPS)
        check_choice(self, "sweep_method", extremal.METHODS)
        for name in ("correction_enabled", "warm_start"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(
                    f"ControllerSettings.{name} must be a bool, got {getattr(self, name)!r}"
                )
        # Validates sweep_max_step and active_tol with their own messages.
        self.sweep_settings()

    @property
    def horizon_floor(self) -> float:
        """The OCP horizon ``T`` must exceed this, in s: ``h``, or ``2h`` for a time-aligned
        ``delayed`` controller (it applies the plan one period late, up to ``2h``)."""
        delayed = self.mode in ("delayed", "delayed+observer")
        aligned = delayed and self.delayed_alignment == "time_aligned"
        return 2 * self.period if aligned else self.period

    def sweep_settings(self) -> extremal.SweepSettings:
        """The :class:`rhc.extremal.SweepSettings` these settings imply."""
        return extremal.SweepSettings(
            variant=self.correction,
            max_step=self.sweep_max_step,
            active_tol=self.active_tol,
            method=self.sweep_method,
        )


# ----------------------------------------------------------------------------- schedules
class ZeroInput:
    """``u(tau) = 0`` ``(nu,)``."""

    def __init__(self, nu: int) -> None:
        self._u = np.zeros(nu)

    def __call__(self, tau: float) -> np.ndarray:
        return self._u.copy()

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``u(taus[i])`` for every ``i``: zeros ``(n, nu)`` for ``taus`` ``(n,)`` in s."""
        return np.zeros((len(_as_taus(taus)), len(self._u)))


def _interp_rows(t: list[float], rows: list[list[float]], s: float) -> np.ndarray:
    """``numpy.interp(s, t, column)`` for every column of ``rows`` ``(K, n)``, on Python floats.

    The same arithmetic as NumPy's C loop (bisection, ``slope * (s - t_j) + y_j``, the end
    values outside ``[t_0, t_end]``, NaN for a NaN ``s``), so the results are bit for bit those
    of ``numpy.interp``, at a fraction of the cost of one call per column on a scalar.
    """
    if not t[0] < s < t[-1]:
        if s != s:
            return np.full(len(rows[0]), s)
        return np.array(rows[0] if s <= t[0] else rows[-1])
    j = bisect.bisect_right(t, s) - 1  # t[j] <= s < t[j + 1]
    if t[j] == s:
        return np.array(rows[j])
    t0, t1 = t[j], t[j + 1]
    return np.array(
        [(b - a) / (t1 - t0) * (s - t0) + a for a, b in zip(rows[j], rows[j + 1], strict=True)]
    )


def _as_taus(taus: np.ndarray) -> np.ndarray:
    """``taus`` as a float64 ``(n,)`` array; raises ValueError for any other shape."""
    arr = np.asarray(taus, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"taus must be a 1-D array of times in s, got shape {arr.shape}")
    return arr


def _interp_rows_many(t: np.ndarray, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """:func:`_interp_rows` at every ``s[i]``: ``(n, ncol)`` for ``s (n,)``, ``t (K,)``, ``rows
    (K, ncol)`` (``K >= 2``, ``t`` non-decreasing).

    Element by element the same IEEE operations in the same order (the bisection as
    ``searchsorted(side="right")``, the end values outside ``(t_0, t_end)``, exact grid hits,
    ``(b - a) / (t1 - t0) * (s - t0) + a`` between), so row ``i`` is bit for bit
    ``_interp_rows(t, rows, s[i])``.
    """
    if len(s) and t[0] <= s.min() and s.max() < t[-1]:  # (a NaN fails both)
        return _interp_rows_inside(t, rows, s)
    n = len(s)
    out = np.empty((n, rows.shape[1]))
    nan = s != s
    inside = (t[0] < s) & (s < t[-1])
    low = ~inside & (s <= t[0])
    high = ~(inside | low | nan)
    out[nan] = s[nan, None]  # the NaN itself, as _interp_rows returns it
    out[low] = rows[0]
    out[high] = rows[-1]
    idx = np.flatnonzero(inside)
    if idx.size:
        si = s[idx]
        j = np.searchsorted(t, si, side="right") - 1  # t[j] <= s < t[j + 1]
        t0 = t[j]
        hit = t0 == si
        out[idx[hit]] = rows[j[hit]]
        between = ~hit
        jb, sb, t0b = j[between], si[between], t0[between]
        a, b = rows[jb], rows[jb + 1]
        out[idx[between]] = (b - a) / (t[jb + 1] - t0b)[:, None] * (sb - t0b)[:, None] + a
    return out


def _interp_rows_inside(t: np.ndarray, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """:func:`_interp_rows_many` for ``s`` all in ``[t_0, t_end)`` (a period's step times
    inside its plan): the same bisection, grid hits and interpolation, without the masks of
    the points outside."""
    j = np.searchsorted(t, s, side="right") - 1  # t[j] <= s < t[j + 1], j <= K - 2
    t0 = t[j]
    a = rows[j]
    between = (rows[j + 1] - a) / (t[j + 1] - t0)[:, None] * (s - t0)[:, None] + a
    return np.where((t0 == s)[:, None], a, between)


_S = TypeVar("_S")


def _sample_memo(
    sample: Callable[[_S, np.ndarray], np.ndarray],
) -> Callable[[_S, np.ndarray], np.ndarray]:
    """One entry of memory for a schedule's ``sample``: the same step times again (the
    predict-ahead modes' prediction and then the plant sample the period's schedule at the
    same ``i dt``) give a copy of the rows computed the first time. A schedule never
    changes, so the rows cannot go stale; the times are compared bit for bit."""

    @functools.wraps(sample)
    def sample_once(self: _S, taus: np.ndarray) -> np.ndarray:
        key = _as_taus(taus).tobytes()
        memo = self.__dict__.get("_sample_memo")
        if memo is not None and memo[0] == key:
            return memo[1].copy()
        rows = sample(self, taus)
        self.__dict__["_sample_memo"] = (key, np.array(rows))
        return rows

    return sample_once


class PlanInput:
    """``u(tau) = u*(offset + tau)`` of a stored plan (the cheap ``act`` of a nominal plan).

    Called once per physics step: a linearly interpolated plan is evaluated by
    :func:`_interp_rows` (bit for bit :meth:`Plan.u_at`) on lists of the plan made at the
    first call (a plant that samples never needs them), other plans by ``Plan.u_at``.
    """

    def __init__(self, plan: Plan, offset: float = 0.0) -> None:
        self.plan = plan
        self.offset = float(offset)
        self._linear = plan.u_interp == "linear" and len(plan.t) >= 2
        self._t: list[float] | None = None
        self._u: list[list[float]] = []

    def __call__(self, tau: float) -> np.ndarray:
        if not self._linear:
            return self.plan.u_at(self.offset + tau)
        if self._t is None:
            self._t, self._u = self.plan.t.tolist(), self.plan.u.tolist()
        return _interp_rows(self._t, self._u, self.offset + tau)

    @_sample_memo
    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``u(taus[i])`` for every ``i``: ``(n, nu)`` for ``taus`` ``(n,)`` in s since the
        period start; row ``i`` is bit for bit ``self(taus[i])``."""
        s = self.offset + _as_taus(taus)
        plan = self.plan
        if self._linear:
            return _interp_rows_many(plan.t, plan.u, s)
        if plan.u_interp == "zoh":  # Plan.u_at's zero-order hold, elementwise
            k = len(plan.t)
            i = np.searchsorted(plan.t, np.clip(s, plan.t[0], plan.t[-1]), side="right") - 1
            return np.array(plan.u[np.minimum(np.maximum(i, 0), k - 1)], dtype=float)
        return np.array([plan.u_at(si) for si in s.tolist()], dtype=float).reshape(
            len(s), plan.u.shape[1]
        )


class CorrectedInput:
    """``u(tau) = u*(tau) + du(tau)`` (clipped for the bound-aware variants, and held to the
    OCP's input-only rows by ``"active_set"``).

    Evaluates exactly :meth:`rhc.extremal.Correction.u_at` (the nominal input, plus the
    correction interpolated on its nodes, then the clip and the rows), through
    :func:`_interp_rows` when the plan is linearly interpolated.
    """

    def __init__(self, correction: extremal.Correction) -> None:
        self.correction = correction
        plan = correction.data.plan
        self._nominal = PlanInput(plan)
        self._fast = plan.u_interp == "linear" and len(plan.t) >= 2 and len(correction.t) >= 1
        if self._fast:
            self._zero = not correction.dx0.any()
            self._t = correction.t.tolist()
            self._du = correction.du.tolist()
            if len(self._t) == 1:  # a zero-length span: du is held at its one node
                self._t, self._du = self._t * 2, self._du * 2
            self._clip = correction.data.variant != "unconstrained"
        self._rows = correction.data.row_u.shape[0] > 0

    def __call__(self, tau: float) -> np.ndarray:
        if not self._fast:
            return self.correction.u_at(tau)
        u_nom = self._nominal(tau)
        if self._zero:
            return u_nom
        u = u_nom + _interp_rows(self._t, self._du, tau)
        if self._clip:
            u = np.clip(u, self.correction.data.u_lb, self.correction.data.u_ub)
        if self._rows:
            data = self.correction.data
            u = extremal.hold_rows(u_nom[None], u[None], data.row_u, data.row_g)[0]
        return u

    @_sample_memo
    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``u(taus[i])`` for every ``i``: ``(n, nu)`` for ``taus`` ``(n,)`` in s since the
        period start; row ``i`` is bit for bit ``self(taus[i])``."""
        s = _as_taus(taus)
        corr = self.correction
        if not self._fast:
            return np.array([corr.u_at(si) for si in s.tolist()], dtype=float).reshape(
                len(s), corr.data.plan.u.shape[1]
            )
        u = self._nominal.sample(s)
        if self._zero:
            return u
        t = corr.t if len(corr.t) >= 2 else np.repeat(corr.t, 2)
        du = corr.du if len(corr.t) >= 2 else np.repeat(corr.du, 2, axis=0)
        u_nom = u
        u = u + _interp_rows_many(t, du, s)
        if self._clip:
            u = np.clip(u, corr.data.u_lb, corr.data.u_ub)
        if self._rows:
            u = extremal.hold_rows(u_nom, u, corr.data.row_u, corr.data.row_g)
        return u


# ----------------------------------------------------------------------------- helpers
@dataclass(frozen=True)
class _Applied:
    """The plan whose input is on the plant, and the absolute time of its ``tau = 0``."""

    plan: Plan
    t_start: float


@dataclass(frozen=True)
class _Pending:
    """A plan computed during the last period, meant for the current one."""

    plan: Plan
    x_pred: np.ndarray | None
    data: extremal.CorrectionData | None
    missed: bool
    sweep_error: str | None = None


def _nan_info() -> dict[str, float]:
    return dict.fromkeys(INFO_KEYS, float("nan"))


class PeriodPredictor(Protocol):
    """A one-period prediction: ``x(h)`` ``(nx,)`` from ``x0`` ``(nx,)`` under a schedule."""

    def __call__(self, x0: np.ndarray, schedule: InputSchedule) -> np.ndarray: ...


class NominalPredictor:
    """RK4 prediction of the nominal model over one period, the input held per step.

    One CasADi function ``(x0, U) -> x(h)`` built once (``mapaccum`` of an RK4 step), called
    through a CasADi function buffer on arrays bound once (converting numpy arrays to CasADi
    matrices costs several times the evaluation itself); the buffer is made at the first
    call and not pickled.
    """

    def __init__(self, model_f: ca.Function, period: float, steps: int) -> None:
        nx, nu = int(model_f.size1_in(0)), int(model_f.size1_in(1))
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", nu)
        dt = period / steps
        k1 = model_f(x, u)
        k2 = model_f(x + 0.5 * dt * k1, u)
        k3 = model_f(x + 0.5 * dt * k2, u)
        k4 = model_f(x + dt * k3, u)
        step = ca.Function("rk4_step", [x, u], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
        self._run = step.mapaccum("rk4_period", steps)
        self.taus = np.arange(steps) * dt
        self.nx = nx
        # the buffer's arrays: x0 (nx,); U and the states column-major, i.e. (steps, n) rows
        self._x0, self._u = np.empty(nx), np.empty((steps, nu))
        self._xs = np.empty((steps, nx))
        self._eval: Callable[[], object] | None = None

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state["_eval"] = None  # CasADi's buffer does not pickle: made again at the next call
        state.pop("_buffer", None)
        return state

    def __call__(self, x0: np.ndarray, schedule: InputSchedule) -> np.ndarray:
        """Predicted ``x(h)`` ``(nx,)`` from ``x0 (nx,)`` under ``schedule``."""
        sample = getattr(schedule, "sample", None)  # vectorised, bit for bit the per-tau call
        if sample is not None:
            self._u[:] = sample(self.taus)
        else:
            self._u[:] = [schedule(tau) for tau in self.taus]
        self._x0[:] = np.asarray(x0, dtype=float).reshape(self.nx)
        if self._eval is None:
            made, self._eval = self._run.buffer()
            buffer = cast(Any, made)  # its stubs ask for a size argument the binding refuses
            buffer.set_arg(0, self._x0.data)
            buffer.set_arg(1, self._u.data)
            buffer.set_res(0, self._xs.data)
            self._buffer = buffer  # keeps the bound arrays' buffer alive with the evaluator
        self._eval()
        return self._xs[-1].copy()


class _BaseController:
    """Shared machinery: solving with timing, the fallback tail, the settings."""

    def __init__(self, settings: ControllerSettings, solver: OCPSolver) -> None:
        self.settings = settings
        self.solver = solver
        self.mode = settings.mode
        self.period = float(settings.period)
        self.nx = solver.ocp.model.nx
        self.nu = solver.ocp.model.nu
        self._applied: _Applied | None = None
        self._last_plan: Plan | None = None

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        self._applied = None
        self._last_plan = None

    def _solve(self, x0: np.ndarray, t0: float = 0.0) -> tuple[Plan, float]:
        """Solve from ``x0``; ``t0`` (s) is the plan's absolute start, given to the solver only
        when the OCP has a time-varying reference."""
        warm = self._last_plan if self.settings.warm_start else None
        start = time.perf_counter()
        if self.solver.ocp.reference is None:
            plan = self.solver.solve(np.asarray(x0, dtype=float), warm_start=warm)
        else:
            # make_solver builds only solvers that honour a reference for such an OCP, and
            # those take the absolute start time.
            timed = cast(TimedOCPSolver, self.solver)
            plan = timed.solve(np.asarray(x0, dtype=float), warm_start=warm, t0=t0)
        elapsed = time.perf_counter() - start
        if plan.success:
            self._last_plan = plan
        return plan, elapsed

    def _fallback(self, t: float) -> InputSchedule:
        """The previous applied plan's tail from ``t`` on, or zero input when there is none."""
        if self._applied is None:
            return ZeroInput(self.nu)
        offset = t - self._applied.t_start
        return PlanInput(self._applied.plan.tail(offset))


def _failure_reason(plan: Plan) -> str:
    return f"solve failed: {plan.status.value}: {plan.message}"


def applies_no_fresh_plan(fallback: str | None) -> bool:
    """Whether a decision with this ``fallback`` reason applies no fresh plan's input: a failed
    solve or a missed deadline (the previous plan's tail, or ``u = 0`` without one). The
    deferred modes' designed first period and a failed correction sweep (the fresh nominal
    plan is applied) are not such periods."""
    return bool(fallback) and (
        str(fallback).startswith("solve failed") or fallback == "deadline missed"
    )


class IdealController(_BaseController):
    """``ideal``: solve from ``x_k`` at ``t_k`` and apply at once (zero computation time)."""

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Solve from the measured ``x (nx,)`` and apply ``u*(0..h)``."""
        plan, elapsed = self._solve(x, t)
        if plan.success:
            self._applied = _Applied(plan, t)
            return ControlDecision(
                PlanInput(plan), plan.status.value, elapsed, None, False, _nan_info()
            )
        return ControlDecision(
            self._fallback(t), plan.status.value, elapsed, _failure_reason(plan), False, _nan_info()
        )


class _DeferredController(_BaseController):
    """A plan computed during one period is applied on the next one."""

    def __init__(self, settings: ControllerSettings, solver: OCPSolver) -> None:
        super().__init__(settings, solver)
        self._pending: _Pending | None = None

    def reset(self) -> None:
        """Forget all plans (start of a run)."""
        super().reset()
        self._pending = None

    def _take_pending(self, t: float) -> tuple[_Pending | None, InputSchedule, str | None]:
        """Check the plan meant for this period: ``(pending, schedule, reason)``.

        A usable pending plan is returned with its nominal schedule and no reason; otherwise
        ``None``, the fallback schedule and the reason for it.
        """
        pending = self._pending
        if pending is None:
            return None, ZeroInput(self.nu), "first period: u = 0"
        if pending.missed:
            return None, self._fallback(t), "deadline missed"
        if not pending.plan.success:
            return None, self._fallback(t), _failure_reason(pending.plan)
        return pending, PlanInput(pending.plan), None

    def _missed(self, busy_time: float) -> bool:
        return self.settings.delay_source == "measured" and busy_time > self.period


class DelayedController(_DeferredController):
    """``delayed``: the plan solved from ``x_k`` is only applied on ``[t_{k+1}, t_{k+2})``."""

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Apply last period's answer, then solve from the measured ``x (nx,)``."""
        pending, schedule, reason = self._take_pending(t)
        missed = reason == "deadline missed"
        if pending is not None:
            if self.settings.delayed_alignment == "start":
                self._applied = _Applied(pending.plan, t)
                schedule = PlanInput(pending.plan)
            else:
                self._applied = _Applied(pending.plan, t - self.period)
                schedule = PlanInput(pending.plan, self.period)
        plan, elapsed = self._solve(x, t)
        self._pending = _Pending(plan, None, None, self._missed(elapsed))
        return ControlDecision(schedule, plan.status.value, elapsed, reason, missed, _nan_info())


class PredictAheadController(_DeferredController):
    """``unmodified`` and ``corrected``: predict ``x_{k+1}``, solve from it, (correct,) apply."""

    def __init__(self, settings: ControllerSettings, solver: OCPSolver) -> None:
        super().__init__(settings, solver)
        self.predictor: PeriodPredictor = NominalPredictor(
            solver.ocp.model.f, self.period, settings.prediction_steps
        )
        self.corrects = settings.mode == "corrected"
        self.hamiltonian = extremal.Hamiltonian(solver.ocp) if self.corrects else None
        self._sweep_settings = settings.sweep_settings()

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        """Apply (and correct) last period's plan, predict ``x(t + h)``, solve from it."""
        x = np.asarray(x, dtype=float).reshape(self.nx)
        info = _nan_info()
        pending, schedule, reason = self._take_pending(t)
        missed = reason == "deadline missed"
        if self._pending is not None and self._pending.x_pred is not None:
            info["dx0_norm"] = float(np.linalg.norm(x - self._pending.x_pred))
        if pending is not None:
            self._applied = _Applied(pending.plan, t)
            schedule = PlanInput(pending.plan)
            if self.corrects and (pending.data is None or pending.x_pred is None):
                reason = f"sweep failed, nominal input applied: {pending.sweep_error}"
            elif self.corrects and pending.data is not None and pending.x_pred is not None:
                start = time.perf_counter()
                corr = extremal.correct(pending.data, x - pending.x_pred, self.period)
                info["correction_time"] = time.perf_counter() - start
                info["du_max"] = corr.du_max
                if not math.isfinite(corr.du_max):  # e.g. a sweep that overflowed
                    reason = "correction not finite, nominal input applied"
                elif self.settings.correction_enabled:
                    schedule = CorrectedInput(corr)

        start = time.perf_counter()
        x_pred = self.predictor(x, schedule)
        info["prediction_time"] = time.perf_counter() - start

        plan, elapsed = self._solve(x_pred, t + self.period)
        busy = elapsed
        data, sweep_error = None, None
        if self.hamiltonian is not None and plan.success:  # set exactly when correcting
            start = time.perf_counter()
            try:
                data = extremal.prepare(
                    plan, self.hamiltonian, self._sweep_settings, t0=t + self.period
                )
            except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
                sweep_error = f"{type(exc).__name__}: {exc}"
            info["sweep_time"] = time.perf_counter() - start
            busy += info["sweep_time"]
        self._pending = _Pending(plan, x_pred, data, self._missed(busy), sweep_error)
        return ControlDecision(schedule, plan.status.value, elapsed, reason, missed, info)


def make_controller(
    settings: ControllerSettings, solver: OCPSolver, estimator: object | None = None
) -> Controller:
    """Build the controller of ``settings.mode`` around a built ``solver``.

    An observer mode (:data:`OBSERVER_MODES`) is built by :func:`rhc.offset_free.make_offset_free`
    with ``estimator`` (``rhc.estimation.EstimatorSettings``; None: its defaults); the other
    modes ignore ``estimator``.

    Raises:
        TypeError: ``settings`` is not a :class:`ControllerSettings` or ``solver`` lacks
            ``ocp`` / ``solve``.
        ValueError: the period is not shorter than the OCP horizon (twice for a
            time-aligned ``delayed`` controller).
    """
    if not isinstance(settings, ControllerSettings):
        raise TypeError(f"settings must be ControllerSettings, got {type(settings).__name__}")
    if not (hasattr(solver, "ocp") and callable(getattr(solver, "solve", None))):
        raise TypeError(
            f"solver must implement OCPSolver (attributes ocp, solve), got {type(solver).__name__}"
        )
    horizon = float(solver.ocp.horizon)
    if settings.horizon_floor >= horizon:
        aligned = settings.horizon_floor != settings.period
        raise ValueError(
            f"period h = {settings.period} s is too long for the OCP horizon T = {horizon} s "
            f"(mode {settings.mode!r} needs {'2h' if aligned else 'h'} < T)"
        )
    if settings.mode in OBSERVER_MODES:
        from rhc.offset_free import make_offset_free

        return make_offset_free(settings, solver, estimator)  # type: ignore[arg-type]
    if settings.mode in NMPC_MODES:
        from rhc.nmpc_modes import AdvancedStepController, RTIController

        if settings.mode == "rti":
            return RTIController(settings, solver)
        return AdvancedStepController(settings, solver)
    if settings.mode == "ideal":
        return IdealController(settings, solver)
    if settings.mode == "delayed":
        return DelayedController(settings, solver)
    return PredictAheadController(settings, solver)
