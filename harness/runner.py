"""The closed loop and its timing contract (the one place time moves forward).

Timing contract:

* The plant integrates with its physics step ``dt`` (s, ``plant.dt``).
* The control period (execution horizon) is ``h = n dt`` with ``n >= 1`` a whole number,
  checked before the run starts; otherwise ``ValueError`` ("h = 0.15 s is not a whole multiple
  of the plant step dt = 0.1 s").
* At ``t_k = k h`` the runner measures ``x_k = plant.measure()``, calls
  ``decision = controller.decide(k, t_k, x_k)`` and then ``plant.advance(decision.schedule, n)``;
  the plant samples ``u(tau)``, ``0 <= tau < h``, at the start of every physics step and holds it.
* The run covers ``[0, duration]``; ``duration`` must be a whole multiple of ``dt``. When it is
  not a whole multiple of ``h`` the last period is cut short (fewer physics steps).
* When and from which state a plan is computed is the controller's business (its mode).

Robustness: a controller that raises, a plant that raises or a plant that reports a
:class:`~harness.plants.base.PlantFailure` ends the run; the log so far is returned with
``RunLog.failure`` set. Nothing is raised through except ``KeyboardInterrupt`` (and other
non-``Exception`` signals).

Failure policy (:class:`FailurePolicy`, ``docs/architecture.md``): a controller that never
succeeds also fails the run, with a cause starting ``"controller failed: "``: when the
fallback plan runs out (no fresh plan for the plan horizon ``T``; the run stops there), or when
more than :data:`MAX_STALE_SHARE` of the periods applied no fresh plan.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from harness.plants.base import Plant, PlantFailure, PlantSegment
from rhc.controller import Controller, applies_no_fresh_plan

__all__ = [
    "MAX_STALE_SHARE",
    "FailurePolicy",
    "RunLog",
    "StepTable",
    "check_timing",
    "logs_equal",
    "whole_multiple",
    "run_closed_loop",
]

MAX_STALE_SHARE = 0.5
"""Default largest share of a run's periods that may apply no fresh plan (a failed solve or a
missed deadline) before the run counts as failed."""

_REL_TOL = 1e-9  # relative slack for "whole multiple" checks on float times


def whole_multiple(span: float, step: float) -> int | None:
    """``n`` when ``span = n step`` for a whole ``n >= 1`` (relative slack 1e-9), else None.

    The one check of the timing contract's "whole multiple" rules (``h = n dt``, a scenario's
    ``duration = m h``); both arguments in s, positive and finite.
    """
    n = round(span / step)
    if n < 1 or abs(n * step - span) > _REL_TOL * span:
        return None
    return int(n)


def check_timing(period: float, dt: float) -> int:
    """Number of physics steps ``n`` per control period ``h = n dt``.

    Raises:
        ValueError: ``h`` or ``dt`` not positive, or ``h`` not a whole multiple of ``dt``.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"plant step dt must be a positive number of seconds, got {dt}")
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"control period h must be a positive number of seconds, got {period}")
    n = whole_multiple(period, dt)
    if n is None:
        raise ValueError(
            f"h = {period:g} s is not a whole multiple of the plant step dt = {dt:g} s"
        )
    return n


def _steps_in(duration: float, dt: float) -> int:
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration}")
    n = whole_multiple(duration, dt)
    if n is None:
        raise ValueError(
            f"duration = {duration:g} s is not a whole multiple of the plant step dt = {dt:g} s"
        )
    return n


def _ro(a: Any, dtype: Any = None) -> np.ndarray:
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class StepTable:
    """Per-period rows for CSV output: ``columns`` names, ``rows`` one tuple per period."""

    columns: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]

    def to_csv(self, path: str | Path) -> None:
        """Write the table as CSV (header row first; floats in ``repr`` precision)."""
        with open(path, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.columns)
            for row in self.rows:
                writer.writerow([repr(v) if isinstance(v, float) else v for v in row])


@dataclass(frozen=True)
class RunLog:
    """Everything one closed-loop run produced. Arrays are read-only.

    Per control period (``K`` periods started):
        t_k: ``(K,)`` period start times in s.
        x_k: ``(K, nx)`` states measured at ``t_k``.
        u_k: ``(K, nu)`` input applied at the start of each period (``nan`` if none was).
        solve_time: ``(K,)`` wall time of the solve started at ``t_k`` in s (``nan``: none).
        solve_status: ``(K,)`` str, the decision's solve status (``"none"``: no solve).
        fallback: ``(K,)`` str, why the applied input is not a fresh plan's; ``""`` if it is.
        deadline_missed: ``(K,)`` bool.
        info: name -> ``(K,)`` float, the decisions' scalar diagnostics (``nan`` where a
            period did not report that name).

    Per physics step (``N`` steps done):
        t: ``(N+1,)`` times in s. x: ``(N+1, nx)`` measured states. u: ``(N, nu)`` inputs held
        on ``[t[i], t[i+1])``. extra: name -> the plant's per-step channels concatenated over
        periods, ``(N, ...)`` or ``(N+1, ...)``.

    Run:
        mode: Controller mode. period: ``h`` in s. dt: plant step in s. duration: requested
        length in s. failure: why the run ended early, or None. wall_time: run wall time in s.
        state_names, input_names: column names for tables and plots.
    """

    mode: str
    period: float
    dt: float
    duration: float
    t_k: np.ndarray
    x_k: np.ndarray
    u_k: np.ndarray
    solve_time: np.ndarray
    solve_status: np.ndarray
    fallback: np.ndarray
    deadline_missed: np.ndarray
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    info: Mapping[str, np.ndarray] = field(default_factory=dict)
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)
    failure: PlantFailure | None = None
    wall_time: float = float("nan")
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        float_fields = ("t_k", "x_k", "u_k", "solve_time", "t", "x", "u")
        for name in float_fields:
            object.__setattr__(self, name, _ro(getattr(self, name), float))
        object.__setattr__(self, "solve_status", _ro(self.solve_status, str))
        object.__setattr__(self, "fallback", _ro(self.fallback, str))
        object.__setattr__(self, "deadline_missed", _ro(self.deadline_missed, bool))
        object.__setattr__(self, "info", {k: _ro(v, float) for k, v in self.info.items()})
        object.__setattr__(self, "extra", {k: _ro(v) for k, v in self.extra.items()})
        nx = self.x.shape[1] if self.x.ndim == 2 else 0
        nu = self.u.shape[1] if self.u.ndim == 2 else 0
        if not self.state_names:
            object.__setattr__(self, "state_names", tuple(f"x{i + 1}" for i in range(nx)))
        if not self.input_names:
            object.__setattr__(self, "input_names", tuple(f"u{i + 1}" for i in range(nu)))
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "input_names", tuple(self.input_names))
        if len(self.state_names) != nx or len(self.input_names) != nu:
            raise ValueError(
                f"RunLog names {self.state_names} / {self.input_names} do not match "
                f"nx = {nx}, nu = {nu}"
            )

    # -- views ------------------------------------------------------------------------------

    @property
    def failed(self) -> bool:
        """True when the run ended early."""
        return self.failure is not None

    @property
    def t_end(self) -> float:
        """Last simulated time in s."""
        return float(self.t[-1])

    @property
    def n_periods(self) -> int:
        """Number of control periods started."""
        return int(len(self.t_k))

    def to_step_table(self) -> StepTable:
        """Per-period rows: ``t``, states, inputs at period start, timing, status, info."""
        columns = (
            ("t",)
            + self.state_names
            + self.input_names
            + ("solve_time", "solve_status", "fallback", "deadline_missed")
            + tuple(sorted(self.info))
        )
        rows = []
        for k in range(self.n_periods):
            row: list[Any] = [float(self.t_k[k])]
            row += [float(v) for v in self.x_k[k]]
            row += [float(v) for v in self.u_k[k]]
            row += [float(self.solve_time[k]), str(self.solve_status[k])]
            row += [str(self.fallback[k]), bool(self.deadline_missed[k])]
            row += [float(self.info[name][k]) for name in sorted(self.info)]
            rows.append(tuple(row))
        return StepTable(columns=columns, rows=tuple(rows))

    # -- persistence ------------------------------------------------------------------------

    def save_npz(self, path: str | Path) -> None:
        """Write the log to a compressed ``.npz`` (no pickles); :meth:`load_npz` inverts it."""
        arrays: dict[str, np.ndarray] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                arrays[f.name] = value
        for name, col in self.info.items():
            arrays[f"info/{name}"] = col
        for name, ch in self.extra.items():
            arrays[f"extra/{name}"] = ch
        arrays["meta/mode"] = np.array(self.mode)
        arrays["meta/scalars"] = np.array([self.period, self.dt, self.duration, self.wall_time])
        arrays["meta/state_names"] = np.array(self.state_names, dtype=str)
        arrays["meta/input_names"] = np.array(self.input_names, dtype=str)
        if self.failure is not None:
            arrays["meta/failure_time"] = np.array(self.failure.time)
            arrays["meta/failure_cause"] = np.array(self.failure.cause)
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    @classmethod
    def load_npz(cls, path: str | Path) -> RunLog:
        """Read a log written by :meth:`save_npz`."""
        with np.load(path, allow_pickle=False) as data:
            d = {k: data[k] for k in data.files}
        period, dt, duration, wall_time = (float(v) for v in d["meta/scalars"])
        failure = None
        if "meta/failure_time" in d:
            failure = PlantFailure(float(d["meta/failure_time"]), str(d["meta/failure_cause"]))
        array_names = [
            f.name for f in fields(cls) if f.name in d and not f.name.startswith("meta/")
        ]
        return cls(
            mode=str(d["meta/mode"]),
            period=period,
            dt=dt,
            duration=duration,
            wall_time=wall_time,
            failure=failure,
            state_names=tuple(str(s) for s in d["meta/state_names"]),
            input_names=tuple(str(s) for s in d["meta/input_names"]),
            info={k[len("info/") :]: v for k, v in d.items() if k.startswith("info/")},
            extra={k[len("extra/") :]: v for k, v in d.items() if k.startswith("extra/")},
            **{name: d[name] for name in array_names},
        )


def _array_equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
        return False
    if a.dtype.kind in "fc":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def logs_equal(a: RunLog, b: RunLog, *, ignore_timing: bool = False) -> bool:
    """Exact equality of two logs (NaN equals NaN).

    ``ignore_timing=True`` skips the wall-clock quantities (``wall_time``, ``solve_time`` and
    info columns whose name ends in ``"_time"``), which differ between identical runs.
    """
    for f in fields(RunLog):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if ignore_timing and f.name in ("wall_time", "solve_time"):
            continue
        if isinstance(va, np.ndarray):
            if not _array_equal(va, vb):
                return False
        elif isinstance(va, Mapping):
            if set(va) != set(vb):
                return False
            for k in va:
                if ignore_timing and f.name == "info" and k.endswith("_time"):
                    continue
                if not _array_equal(np.asarray(va[k]), np.asarray(vb[k])):
                    return False
        elif isinstance(va, float) and math.isnan(va):
            if not (isinstance(vb, float) and math.isnan(vb)):
                return False
        elif va != vb:
            return False
    return True


class _Recorder:
    """Accumulates periods and segments; builds the RunLog at the end."""

    def __init__(self, nx: int, nu: int, x0: np.ndarray, t0: float) -> None:
        self.nx, self.nu = nx, nu
        self.t_k: list[float] = []
        self.x_k: list[np.ndarray] = []
        self.u_k: list[np.ndarray] = []
        self.solve_time: list[float] = []
        self.status: list[str] = []
        self.fallback: list[str] = []
        self.missed: list[bool] = []
        self.info: list[Mapping[str, float]] = []
        self.t: list[np.ndarray] = [np.array([t0])]
        self.x: list[np.ndarray] = [np.asarray(x0, dtype=float).reshape(1, nx)]
        self.u: list[np.ndarray] = [np.zeros((0, nu))]
        self.extra: dict[str, list[np.ndarray]] = {}
        self.extra_kind: dict[str, str] = {}  # "step" (n rows) or "node" (n+1 rows)

    def start_period(self, t: float, x: np.ndarray) -> None:
        self.t_k.append(t)
        self.x_k.append(np.array(x, dtype=float))
        self.u_k.append(np.full(self.nu, np.nan))
        self.solve_time.append(float("nan"))
        self.status.append("none")
        self.fallback.append("")
        self.missed.append(False)
        self.info.append({})

    def record_decision(self, d: Any) -> None:
        self.solve_time[-1] = float(d.solve_time)
        self.status[-1] = str(d.solve_status)
        self.fallback[-1] = "" if d.fallback is None else str(d.fallback)
        self.missed[-1] = bool(d.deadline_missed)
        self.info[-1] = {str(k): float(v) for k, v in dict(d.info).items()}

    def record_segment(self, seg: PlantSegment) -> None:
        n = len(seg.t) - 1
        if n < 0 or seg.x.shape[0] != n + 1 or seg.u.shape[0] != n:
            raise ValueError(
                f"plant segment is inconsistent: t {np.shape(seg.t)}, x {np.shape(seg.x)}, "
                f"u {np.shape(seg.u)}"
            )
        if self.extra_kind and set(seg.extra) != set(self.extra_kind):
            raise ValueError(
                f"plant extra channels changed from {sorted(self.extra_kind)} to "
                f"{sorted(seg.extra)}; every segment must carry the same channels"
            )
        for name, ch in seg.extra.items():
            ch = np.asarray(ch)
            rows = ch.shape[0] if ch.ndim else -1
            kind = "step" if rows == n else "node" if rows == n + 1 else None
            if kind is None:
                raise ValueError(
                    f"plant extra channel {name!r} has {rows} rows for a segment of {n} steps "
                    f"(expected {n} or {n + 1})"
                )
            if n == 0 and name in self.extra_kind:
                kind = self.extra_kind[name]
            known = self.extra_kind.setdefault(name, kind)
            if known != kind:
                raise ValueError(f"plant extra channel {name!r} changed its row convention")
            first = kind == "node" and name in self.extra
            self.extra.setdefault(name, []).append(ch[1:] if first else ch)
        if n > 0:
            self.u_k[-1] = np.array(seg.u[0], dtype=float)
        self.t.append(np.asarray(seg.t[1:], dtype=float))
        self.x.append(np.asarray(seg.x[1:], dtype=float).reshape(n, self.nx))
        self.u.append(np.asarray(seg.u, dtype=float).reshape(n, self.nu))

    def build(self, **run: Any) -> RunLog:
        names = sorted({k for row in self.info for k in row})
        info = {k: np.array([row.get(k, np.nan) for row in self.info]) for k in names}
        return RunLog(
            t_k=np.array(self.t_k, dtype=float),
            x_k=np.array(self.x_k, dtype=float).reshape(len(self.x_k), self.nx),
            u_k=np.array(self.u_k, dtype=float).reshape(len(self.u_k), self.nu),
            solve_time=np.array(self.solve_time, dtype=float),
            solve_status=np.array(self.status, dtype=str),
            fallback=np.array(self.fallback, dtype=str),
            deadline_missed=np.array(self.missed, dtype=bool),
            t=np.concatenate(self.t),
            x=np.concatenate(self.x),
            u=np.concatenate(self.u),
            info=info,
            extra={k: np.concatenate(v) for k, v in self.extra.items()},
            **run,
        )


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


@dataclass(frozen=True)
class FailurePolicy:
    """When the controller, not the plant, has failed a run.

    A period is *stale* when its decision applies no fresh plan
    (:func:`rhc.controller.applies_no_fresh_plan`: a failed solve or a missed deadline).

    Attributes:
        max_stale_share: The run fails at its end when more than this share of its periods
            (dimensionless, in ``[0, 1]``) were stale.
        plan_horizon: The plans' horizon ``T`` in s. The run fails, and stops before the plant
            advances, at the first stale period that starts ``T`` or more after the last period
            with a fresh plan (or after the start): the fallback plan has run out. None: not
            checked.
    """

    max_stale_share: float = MAX_STALE_SHARE
    plan_horizon: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.max_stale_share, int | float) and 0 <= self.max_stale_share <= 1):
            raise ValueError(
                f"FailurePolicy.max_stale_share must be in [0, 1], got {self.max_stale_share!r}"
            )
        horizon = self.plan_horizon
        if horizon is not None and not (math.isfinite(horizon) and horizon > 0):
            raise ValueError(f"FailurePolicy.plan_horizon must be > 0 s or None, got {horizon!r}")


class _StaleWatch:
    """Applies a :class:`FailurePolicy` period by period."""

    def __init__(self, policy: FailurePolicy, t0: float) -> None:
        self.policy = policy
        self.fresh_since = t0
        self.stale = 0
        self.periods = 0
        self.last_reason = ""

    def period(self, t_k: float, fallback: str | None) -> PlantFailure | None:
        """Count one decided period; the failure when the fallback plan has run out."""
        self.periods += 1
        if not applies_no_fresh_plan(fallback):
            self.fresh_since = t_k
            return None
        self.stale += 1
        self.last_reason = str(fallback)
        horizon = self.policy.plan_horizon
        without = t_k - self.fresh_since
        if horizon is not None and without >= horizon * (1.0 - _REL_TOL):
            return PlantFailure(
                t_k,
                f"controller failed: no fresh plan for {without:.6g} s, the plan horizon "
                f"T = {horizon:.6g} s, so the fallback plan ran out; last: {self.last_reason}",
            )
        return None

    def at_end(self, t_end: float) -> PlantFailure | None:
        """The failure when too large a share of the periods was stale."""
        share = self.stale / self.periods if self.periods else 0.0
        if share <= self.policy.max_stale_share:
            return None
        return PlantFailure(
            t_end,
            f"controller failed: {self.stale} of {self.periods} periods ({share:.0%}) applied "
            f"no fresh plan, more than {self.policy.max_stale_share:.0%}; "
            f"last: {self.last_reason}",
        )


def run_closed_loop(
    plant: Plant,
    controller: Controller,
    x0: np.ndarray,
    duration: float,
    rng: np.random.Generator,
    progress: Callable[[float, float], None] | None = None,
    *,
    state_names: Sequence[str] | None = None,
    input_names: Sequence[str] | None = None,
    failure_policy: FailurePolicy | None = None,
) -> RunLog:
    """Run ``controller`` on ``plant`` from ``x0`` for ``duration`` s.

    Args:
        plant: The "real" system (reset here with ``x0`` and ``rng``).
        controller: A controller in one mode (reset here); its ``period`` is ``h``.
        x0: Initial state ``(nx,)`` in nominal coordinates.
        duration: Simulated length in s, a whole multiple of ``plant.dt``.
        rng: The run's only source of randomness (passed to ``plant.reset``).
        progress: Called as ``progress(t, duration)`` after every period.
        state_names, input_names: Column names; default the plant's ``state_names`` /
            ``input_names`` attributes, else ``x1..``, ``u1..``.
        failure_policy: When the controller has failed the run (default
            ``FailurePolicy()``: the stale share only, no plan horizon).

    Returns:
        The :class:`RunLog`; ``failure`` is set when the controller or the plant stopped the
        run, or the failure policy failed it.

    Raises:
        ValueError: Bad timing (see the module docstring) or ``x0`` of the wrong shape, before
            anything runs.
        TypeError: ``rng`` is not a ``numpy.random.Generator``.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    dt = float(plant.dt)
    period = float(controller.period)
    n_per = check_timing(period, dt)
    n_total = _steps_in(float(duration), dt)
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    if x0.shape != (plant.nx,):
        raise ValueError(f"x0 must have shape ({plant.nx},), got {x0.shape}")
    names_x = tuple(state_names or getattr(plant, "state_names", ()) or ())
    names_u = tuple(input_names or getattr(plant, "input_names", ()) or ())

    wall0 = time.perf_counter()
    plant.reset(x0, rng)
    controller.reset()
    rec = _Recorder(plant.nx, plant.nu, plant.measure(), float(plant.time))
    watch = _StaleWatch(failure_policy or FailurePolicy(), float(plant.time))
    failure: PlantFailure | None = None
    done = 0
    k = 0
    while done < n_total:
        t_k = float(plant.time)
        x_k = plant.measure()
        rec.start_period(t_k, x_k)
        try:
            decision = controller.decide(k, t_k, x_k.copy())
            rec.record_decision(decision)
        except Exception as exc:  # a broken controller ends the run; the data is kept
            failure = PlantFailure(t_k, f"controller raised {_describe(exc)}")
            break
        failure = watch.period(t_k, decision.fallback)
        if failure is not None:
            break
        n = min(n_per, n_total - done)
        try:
            seg = plant.advance(decision.schedule, n)
            rec.record_segment(seg)
        except Exception as exc:  # a broken plant ends the run; the data is kept
            failure = PlantFailure(float(plant.time), f"plant raised {_describe(exc)}")
            break
        if seg.failure is not None:
            failure = seg.failure
            break
        done += n
        k += 1
        if progress is not None:
            progress(float(plant.time), float(duration))
    if failure is None:
        failure = watch.at_end(float(plant.time))
    return rec.build(
        mode=str(getattr(controller, "mode", "unknown")),
        period=period,
        dt=dt,
        duration=float(duration),
        failure=failure,
        wall_time=time.perf_counter() - wall0,
        state_names=names_x,
        input_names=names_u,
    )
