"""Check that a plant keeps the :class:`~harness.plants.base.Plant` contract.

The contract is written down in :mod:`harness.plants.base`; :func:`check_plant` runs it on
any plant, the way Gymnasium's ``env_checker`` runs an environment through its API, and
the test suite runs it on every registered plant kind. Use it on a plant of your own::

    from harness.plants.conformance import CheckSettings, check_plant

    check_plant(lambda: MyPlant(...), np.zeros(4), CheckSettings(random=False))

What is checked (each violation is one line of :class:`PlantConformanceError`):

* **reset / advance contract**: ``dt``, ``nx``, ``nu``; after ``reset`` the time is 0 and
  ``measure()`` a finite float64 ``(nx,)``; each segment has ``t (n+1,)``, ``x (n+1, nx)``,
  ``u (n, nu)`` in float64 and extra channels of ``n`` or ``n+1`` rows, ``x[0]`` is the
  state measured before the call, and afterwards ``time == t[-1]`` and
  ``measure() == x[-1]`` exactly;
* **segment timing**: ``t[0]`` is the time before the call and ``t[k] = t[0] + k dt`` (to a
  few units of rounding: plants count steps or add ``k dt``);
* **input held over each step**: the schedule is asked only at ``tau = i dt`` (``i < n``),
  ``u[i]`` is ``schedule(i dt)`` bit for bit, and a schedule offering ``sample`` gives the
  same segments as the plain callable;
* **determinism**: two fresh plants with one seed, and one plant reset and run again, give
  bit-identical segments; a second seed gives different ones when the plant is random
  (``random=True``) and identical ones when it is not (``random=False``);
* **failure stickiness**: a failing input (NaN by default) ends its segment with a
  :class:`~harness.plants.base.PlantFailure` (not an exception) timed within the segment;
  later ``advance`` calls step nothing and return the same failure at the unchanged time
  and state; ``reset`` clears it (the next run equals a fresh plant's);
* **bad step counts**: ``advance(schedule, n)`` with ``n`` = 0, 1.5 or True raises
  ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from harness.plants.base import Plant, PlantFailure, PlantSegment

PlantFactory = Callable[[], Plant]
"""Builds a fresh plant (with fresh disturbance objects) each time it is called."""

_ULPS = 8.0
"""Allowed rounding of the time grid, in units of ``eps * |t|`` (a plant may compute
``(k0 + k) dt`` where the contract writes ``t0 + k dt``)."""


class PlantConformanceError(AssertionError):
    """A plant broke the contract; ``problems`` holds one line per violation."""

    def __init__(self, name: str, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__(
            f"{name} breaks the plant contract in {len(self.problems)} place(s):\n  "
            + "\n  ".join(self.problems)
        )


@dataclass(frozen=True)
class _Recording:
    """A deterministic smooth input ``(nu,)`` that records the times it is asked for."""

    nu: int
    scale: float
    calls: list[float]

    def __call__(self, tau: float) -> np.ndarray:
        self.calls.append(tau)
        return self.value(tau)

    def value(self, tau: float) -> np.ndarray:
        k = np.arange(1, self.nu + 1, dtype=float)
        return self.scale * np.sin(3.0 * k * tau + k)


@dataclass(frozen=True)
class _SampledRecording(_Recording):
    """:class:`_Recording` that also offers ``sample(taus)`` (row ``i`` bit for bit
    ``self(taus[i])``)."""

    def sample(self, taus: np.ndarray) -> np.ndarray:
        self.calls.extend(np.asarray(taus, dtype=float).tolist())
        return np.array([self.value(float(tau)) for tau in taus]).reshape(len(taus), self.nu)


def _constant(value: np.ndarray) -> Callable[[float], np.ndarray]:
    return lambda tau: value.copy()


def _same(a: PlantSegment, b: PlantSegment) -> str | None:
    """None when two segments are bit-identical, else the first field that differs."""
    for name in ("t", "x", "u"):
        if not np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True):
            return name
    if set(a.extra) != set(b.extra):
        return "extra keys"
    for key in a.extra:
        if not np.array_equal(a.extra[key], b.extra[key], equal_nan=True):
            return f"extra[{key!r}]"
    if a.failure != b.failure:
        return "failure"
    return None


class _Checker:
    """Collects the violations of one :func:`check_plant` call."""

    def __init__(
        self, factory: PlantFactory, x0: np.ndarray | None, settings: CheckSettings
    ) -> None:
        self.factory = factory
        self.x0_given = x0
        self.settings = settings
        self.n = settings.n_steps
        self.segments = settings.segments
        self.seeds = (int(settings.seeds[0]), int(settings.seeds[1]))
        self.scale = settings.input_scale
        self.problems: list[str] = []

    def fail(self, message: str) -> None:
        self.problems.append(message)

    def compare(
        self, want: list[PlantSegment], got: list[PlantSegment] | None, message: str
    ) -> None:
        """``message`` and the first difference unless two runs are bit-identical (nothing
        when ``got`` did not complete: its problems are reported already)."""
        if got is None:
            return
        for j, (a, b) in enumerate(zip(want, got, strict=True)):
            diff = _same(a, b)
            if diff is not None:
                self.fail(f"{message}: segment {j} differs in {diff}")
                return

    def fresh(self, seed: int) -> Plant:
        plant = self.factory()
        plant.reset(self.x0(plant), np.random.default_rng(seed))
        return plant

    def x0(self, plant: Plant) -> np.ndarray:
        if self.x0_given is None:
            return np.zeros(int(plant.nx))
        return np.asarray(self.x0_given, dtype=float)

    # -- the checks ---------------------------------------------------------------------

    def attributes(self, plant: Plant) -> bool:
        ok = True
        dt = getattr(plant, "dt", None)
        if not (isinstance(dt, float | int) and math.isfinite(dt) and dt > 0):
            self.fail(f"dt must be a finite number > 0 (s), found {dt!r}")
            ok = False
        for name in ("nx", "nu"):
            v = getattr(plant, name, None)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                self.fail(f"{name} must be an integer >= 1, found {v!r}")
                ok = False
        for name in ("reset", "measure", "advance"):
            if not callable(getattr(plant, name, None)):
                self.fail(f"{name} must be a method, found {getattr(plant, name, None)!r}")
                ok = False
        return ok

    def after_reset(self, plant: Plant) -> None:
        if plant.time != 0.0:
            self.fail(f"time after reset must be 0.0 s, found {plant.time!r}")
        x = plant.measure()
        if not (isinstance(x, np.ndarray) and x.dtype == np.float64 and x.shape == (plant.nx,)):
            self.fail(
                f"measure() after reset must be a float64 array of shape ({plant.nx},), found "
                f"{type(x).__name__} {getattr(x, 'dtype', '')} {np.shape(x)}"
            )
        elif not np.all(np.isfinite(x)):
            self.fail(f"measure() after reset must be finite, found {x}")

    def segment(
        self, plant: Plant, seg: object, t_before: float, x_before: np.ndarray, label: str
    ) -> PlantSegment | None:
        """Shapes, dtypes, time grid and the state after ``seg``; the segment when usable."""
        if not isinstance(seg, PlantSegment):
            self.fail(f"{label}: advance must return a PlantSegment, found {type(seg).__name__}")
            return None
        nx, nu, dt = int(plant.nx), int(plant.nu), float(plant.dt)
        m = len(seg.u) if isinstance(seg.u, np.ndarray) and seg.u.ndim == 2 else -1
        for name, shape in (("t", (m + 1,)), ("x", (m + 1, nx)), ("u", (m, nu))):
            a = getattr(seg, name)
            if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.shape == shape):
                self.fail(
                    f"{label}: segment.{name} must be float64 of shape {shape} (m = {m} steps), "
                    f"found {getattr(a, 'dtype', type(a).__name__)} {np.shape(a)}"
                )
                return None
        for key, a in seg.extra.items():
            if not isinstance(a, np.ndarray) or a.ndim == 0 or len(a) not in (m, m + 1):
                self.fail(
                    f"{label}: extra[{key!r}] must have {m} or {m + 1} rows, found "
                    f"shape {np.shape(a)}"
                )
        if seg.t[0] != t_before:
            self.fail(
                f"{label}: t[0] must be the time before advance, {t_before!r} s, found {seg.t[0]!r}"
            )
        k = np.arange(m + 1)
        grid = t_before + k * dt
        tol = _ULPS * np.finfo(float).eps * np.maximum(np.abs(grid), dt)
        off = np.abs(seg.t - grid)
        if np.any(off > tol):
            j = int(np.argmax(off > tol))
            self.fail(f"{label}: t[{j}] must be t[0] + {j} dt = {grid[j]!r} s, found {seg.t[j]!r}")
        if not np.array_equal(seg.x[0], x_before):
            self.fail(
                f"{label}: x[0] must equal measure() before advance, {x_before}, found {seg.x[0]}"
            )
        if plant.time != seg.t[-1]:
            self.fail(
                f"{label}: time after advance must be t[-1] = {seg.t[-1]!r} s, found {plant.time!r}"
            )
        x_after = plant.measure()
        if not np.array_equal(x_after, seg.x[-1]):
            self.fail(
                f"{label}: measure() after advance must equal x[-1] = {seg.x[-1]}, found {x_after}"
            )
        return seg

    def run(self, plant: Plant, sampled: bool, label: str) -> list[PlantSegment] | None:
        """``segments`` benign segments of ``n`` steps; the checked segments, or None."""
        cls = _SampledRecording if sampled else _Recording
        out = []
        for j in range(self.segments):
            sched = cls(int(plant.nu), self.scale, [])
            t_before, x_before = plant.time, plant.measure()
            seg = self.segment(
                plant,
                plant.advance(sched, self.n),
                t_before,
                x_before,
                f"{label}, segment {j}",
            )
            if seg is None:
                return None
            if seg.failure is not None:
                self.fail(
                    f"{label}, segment {j}: failed on a benign input "
                    f"(scale {self.scale}): {seg.failure}"
                )
                return None
            if len(seg.u) != self.n:
                self.fail(f"{label}, segment {j}: {self.n} steps asked, {len(seg.u)} taken")
                return None
            self.held(plant, sched, seg, f"{label}, segment {j}")
            out.append(seg)
        return out

    def held(self, plant: Plant, sched: _Recording, seg: PlantSegment, label: str) -> None:
        dt = float(plant.dt)
        steps = {i * dt for i in range(self.n)}
        stray = sorted({tau for tau in sched.calls if tau not in steps})
        if stray:
            self.fail(
                f"{label}: the schedule must be asked only at the step starts i dt, "
                f"found tau = {stray[:3]}"
            )
        for i in range(self.n):
            want = sched.value(i * dt)
            if not np.array_equal(seg.u[i], want):
                self.fail(f"{label}: u[{i}] must be schedule({i} dt) = {want}, found {seg.u[i]}")
                break

    def determinism(self, first: list[PlantSegment]) -> None:
        s0, s1 = self.seeds
        random = self.settings.random
        again = self.run(self.fresh(s0), sampled=False, label=f"second fresh plant, seed {s0}")
        self.compare(first, again, f"determinism: two fresh plants with seed {s0} differ")
        plant = self.fresh(s0)
        self.run(plant, sampled=False, label="before a second reset")
        plant.reset(self.x0(plant), np.random.default_rng(s0))
        self.after_reset(plant)
        rerun = self.run(plant, sampled=False, label=f"after a second reset, seed {s0}")
        self.compare(
            first, rerun, f"determinism: a reset plant differs from a fresh one (seed {s0})"
        )
        if random is None:
            return
        other = self.run(self.fresh(s1), sampled=False, label=f"seed {s1}")
        if other is None:
            return
        differ = any(_same(a, b) is not None for a, b in zip(first, other, strict=True))
        if random and not differ:
            self.fail(
                f"determinism: seeds {s0} and {s1} give identical segments, expected "
                "different ones (random=True)"
            )
        if not random and differ:
            self.fail(
                f"determinism: seeds {s0} and {s1} give different segments, expected "
                "identical ones (random=False: randomness not from the reset's rng)"
            )

    def failure(self, reference: list[PlantSegment]) -> None:
        s0, given = self.seeds[0], self.settings.failing_input
        plant = self.fresh(s0)
        bad = np.full(int(plant.nu), np.nan) if given is None else np.array(given, dtype=float)
        t_before, x_before = plant.time, plant.measure()
        try:
            raw = plant.advance(_constant(bad), self.n)
        except Exception as exc:  # the contract: a failure is reported, never raised
            self.fail(
                f"failure: advance with input {bad} raised {type(exc).__name__}: {exc}; "
                "expected a segment with a PlantFailure"
            )
            return
        seg = self.segment(plant, raw, t_before, x_before, "failing segment")
        if seg is None:
            return
        f = seg.failure
        if not isinstance(f, PlantFailure):
            self.fail(
                f"failure: input {bad} for {self.n} steps must end in a PlantFailure, "
                f"found failure = {f!r}"
            )
            return
        end = t_before + self.n * float(plant.dt)
        slack = _ULPS * np.finfo(float).eps * max(abs(end), 1.0)
        if not (isinstance(f.cause, str) and f.cause.strip()):
            self.fail(f"failure: the cause must be a non-empty text, found {f.cause!r}")
        if not (seg.t[-1] - slack <= f.time <= end + slack):
            self.fail(
                f"failure: its time must lie in [t[-1], t[0] + n dt] = [{seg.t[-1]!r}, "
                f"{end!r}] s, found {f.time!r}"
            )
        t_fail, x_fail = plant.time, plant.measure()
        for j in range(2):
            label = f"advance {j + 1} after the failure"
            try:
                raw = plant.advance(_Recording(int(plant.nu), self.scale, []), self.n)
            except Exception as exc:
                self.fail(
                    f"{label} raised {type(exc).__name__}: {exc}; expected the stopped segment"
                )
                return
            again = self.segment(plant, raw, t_fail, x_fail, label)
            if again is None:
                return
            if again.failure != f:
                self.fail(f"{label}: must carry the same failure {f}, found {again.failure}")
            if len(again.u) != 0:
                self.fail(f"{label}: must step nothing, found {len(again.u)} steps")
        plant.reset(self.x0(plant), np.random.default_rng(s0))
        self.after_reset(plant)
        after = self.run(plant, sampled=False, label="after a reset that follows a failure")
        self.compare(reference, after, "failure: after reset the plant must run as a fresh one")

    def step_counts(self) -> None:
        plant = self.fresh(self.seeds[0])
        for bad in (0, 1.5, True):
            try:
                plant.advance(_Recording(int(plant.nu), self.scale, []), bad)  # type: ignore[arg-type]
            except ValueError:
                continue
            except Exception as exc:
                self.fail(
                    f"advance(schedule, {bad!r}) must raise ValueError, raised "
                    f"{type(exc).__name__}: {exc}"
                )
                continue
            self.fail(f"advance(schedule, {bad!r}) must raise ValueError, it returned")


@dataclass(frozen=True)
class CheckSettings:
    """How :func:`check_plant` exercises a plant.

    Attributes:
        random: Whether the plant draws randomness from the reset's generator (different
            seeds must then give different segments); False: seeds must not matter; None:
            not checked.
        n_steps: Physics steps per segment (>= 1).
        segments: Segments per run (>= 1).
        seeds: Two different seeds.
        input_scale: Amplitude of the benign test input ``scale * sin(3 k tau + k)`` in the
            plant's input units (small enough that the plant must not fail on it).
        failing_input: A constant input ``(nu,)`` that makes the plant fail within
            ``n_steps`` (None: NaN).
    """

    random: bool | None = None
    n_steps: int = 10
    segments: int = 3
    seeds: tuple[int, int] = (0, 1)
    input_scale: float = 0.1
    failing_input: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("n_steps", "segments"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"CheckSettings.{name} must be an integer >= 1, got {v!r}")
        if len(self.seeds) != 2 or self.seeds[0] == self.seeds[1]:
            raise ValueError(
                f"CheckSettings.seeds must be two different integers, got {self.seeds!r}"
            )
        if not (math.isfinite(self.input_scale) and self.input_scale >= 0):
            raise ValueError(
                f"CheckSettings.input_scale must be a finite number >= 0, got {self.input_scale!r}"
            )


def plant_problems(
    factory: PlantFactory,
    x0: np.ndarray | None = None,
    settings: CheckSettings | None = None,
) -> list[str]:
    """The violations of the plant contract by the plants ``factory`` builds (empty: none).

    Args:
        factory: Builds a fresh plant (and fresh disturbance objects) per call.
        x0: Initial state ``(nx,)`` for every reset (None: zeros).
        settings: How to exercise the plant (None: the :class:`CheckSettings` defaults).
    """
    c = _Checker(factory, x0, CheckSettings() if settings is None else settings)
    plant = factory()
    if not c.attributes(plant):
        return c.problems
    plant.reset(c.x0(plant), np.random.default_rng(c.seeds[0]))
    c.after_reset(plant)
    first = c.run(plant, sampled=False, label="per-step schedule")
    if first is None:
        return c.problems
    sampled = c.run(c.fresh(c.seeds[0]), sampled=True, label="sampled schedule")
    c.compare(first, sampled, "a schedule with sample() must give the per-step segments")
    c.determinism(first)
    c.failure(first)
    c.step_counts()
    return c.problems


def check_plant(
    factory: PlantFactory,
    x0: np.ndarray | None = None,
    settings: CheckSettings | None = None,
) -> None:
    """Run :func:`plant_problems` and raise if the plant breaks the contract.

    Raises:
        PlantConformanceError: One line per violation.
    """
    names: list[str] = []

    def build() -> Plant:
        plant = factory()
        names.append(type(plant).__name__)
        return plant

    problems = plant_problems(build, x0, settings)
    if problems:
        raise PlantConformanceError(names[0], problems)
