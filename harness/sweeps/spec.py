"""The sweep file format: parsing, validation, grid expansion, overrides and run ids.

A sweep file is a scenario file with one more table, ``[sweep]`` (see ``docs/sweeps.md``)::

    [sweep]
    name = "delay_friction_sweep_v1"      # optional; default: the scenario's name
    scenario = "thesis_ch4_delay_v1"      # optional base scenario (library name or path);
                                          # without it the rest of this file is the base
    seeds = 20                            # 0..19; or a list [3, 5, 8]; or {start = 100, count = 20}
    modes = ["unmodified", "corrected"]   # optional; default: the scenario's modes
    samples = 0                           # draws from [sweep.random] per grid point
    random_seed = 0                       # seeds the parameter draws (not the runs)
    save_logs = false                     # also keep every run's RunLog as .npz

    [sweep.grid]                          # cartesian product of the lists
    "controller.period" = [0.25, 0.5]
    "disturbance.0.amp" = [0.25, 0.5]

    [sweep.random]                        # one value per draw
    "plant.params.wheel_friction" = { dist = "uniform", low = 0.4, high = 1.0 }

Dotted field paths address the scenario as written in files: ``plant.params.X`` (or
``plant.X``) is a plant parameter, ``solver.settings.X`` (or ``solver.X``) a solver setting,
``disturbance.N.X`` field ``X`` of the N-th ``[[disturbance]]`` table, ``run.x0`` etc.

Parsing goes through the same typed-TOML machinery as scenario files
(:mod:`harness.typed_toml`): the ``[sweep]`` table is the frozen :class:`SweepTable`, a
``seeds`` table a :class:`SeedRange`, each ``[sweep.random]`` entry one distribution
dataclass (:data:`DISTRIBUTIONS`); each checks its own fields, :func:`parse_sweep` the rules
that need the base scenario (``x0_box`` length, override paths, the :data:`MAX_RUNS` cap, every
expanded scenario in every sweep mode). Messages read ``FILE: FIELD: found ...; expected ...``.

Every run (one parameter point, one seed, one mode) has a stable id derived from those three
(:func:`run_id`). Executing a sweep is :mod:`harness.sweeps.run`.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harness.scenario import (
    LIBRARY_DIR,
    Scenario,
    ScenarioError,
    apply_set_options,
    check_modes,
    load_scenario,
    parse_scenario,
    scenario_path,
)
from harness.scenario import apply_overrides as scenario_overrides
from harness.typed_toml import (
    FieldError,
    InvalidField,
    build_dataclass,
    check_choice,
    describe,
    join_path,
    library_names,
    library_path,
    read_config,
)

SWEEP_DIR = LIBRARY_DIR / "sweeps"
"""The library of sweep files; ``load_sweep("NAME")`` finds ``SWEEP_DIR / "NAME.toml"``."""

MAX_RUNS = 100_000
"""Most runs one sweep may expand to (points x seeds x modes; the library's largest has
1026): a larger count, e.g. ``seeds = 1e9``, is refused before anything is expanded."""

_X0_STREAM = 0x5EED_0F_0
"""First entropy word of the initial-state draws, so they never share a stream with a run."""


class SweepError(ValueError):
    """A sweep file or sweep folder is malformed; the message names the file and field."""


# --------------------------------------------------------------------------------------
# The [sweep] table, its seeds and its distributions (typed, checked where they are defined)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SeedRange:
    """``seeds = {start = S, count = N}``: the seeds ``S, S+1, ..., S+N-1``."""

    count: int
    start: int = 0

    def __post_init__(self) -> None:
        if self.count < 1:
            raise InvalidField("count", repr(self.count), "count >= 1")
        if self.start < 0:
            raise InvalidField("start", repr(self.start), "start >= 0")


@dataclass(frozen=True)
class Uniform:
    """``{dist = "uniform", low, high}``: a float uniform on ``[low, high)``."""

    low: float
    high: float

    def __post_init__(self) -> None:
        if not self.low < self.high:
            raise InvalidField("high", f"low = {self.low!r}, high = {self.high!r}", "low < high")

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class LogUniform:
    """``{dist = "loguniform", low, high}``: ``exp`` of a uniform on ``[log low, log high)``."""

    low: float
    high: float

    def __post_init__(self) -> None:
        if not self.low > 0:
            raise InvalidField("low", repr(self.low), "low > 0 for a log-uniform draw")
        if not self.low < self.high:
            raise InvalidField("high", f"low = {self.low!r}, high = {self.high!r}", "low < high")

    def draw(self, rng: np.random.Generator) -> float:
        return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))


@dataclass(frozen=True)
class Normal:
    """``{dist = "normal", mean, std}``: a normal float."""

    mean: float
    std: float

    def __post_init__(self) -> None:
        if not self.std >= 0:
            raise InvalidField("std", repr(self.std), "std >= 0")

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.normal(self.mean, self.std))


@dataclass(frozen=True)
class Integers:
    """``{dist = "integers", low, high}``: an int in ``[low, high]`` (both included)."""

    low: int
    high: int

    def __post_init__(self) -> None:
        if not self.low < self.high:
            raise InvalidField("high", f"low = {self.low!r}, high = {self.high!r}", "low < high")

    def draw(self, rng: np.random.Generator) -> int:
        return int(rng.integers(self.low, self.high, endpoint=True))


@dataclass(frozen=True)
class Choice:
    """``{dist = "choice", values = [...]}``: one of the values, equally likely."""

    values: tuple[Any, ...]

    def __post_init__(self) -> None:
        if not self.values:
            raise InvalidField("values", "an empty array", "a non-empty array of values")

    def draw(self, rng: np.random.Generator) -> Any:
        return copy.deepcopy(self.values[int(rng.integers(len(self.values)))])


Draw = Uniform | LogUniform | Normal | Integers | Choice

DISTRIBUTIONS: dict[str, type] = {
    "uniform": Uniform,
    "loguniform": LogUniform,
    "normal": Normal,
    "choice": Choice,
    "integers": Integers,
}
"""Distributions allowed in ``[sweep.random]``: ``dist`` name -> its parameter dataclass."""

_SEEDS_EXPECTED = "a count (int >= 1), an array of ints >= 0, or a table {start = int, count = int}"


@dataclass(frozen=True)
class SweepTable:
    """The ``[sweep]`` table as written (see the module docstring); checked per field here,
    against the base scenario in :func:`parse_sweep`."""

    name: str | None = None
    """Sweep name; default: the base scenario's."""
    scenario: str | None = None
    """Base scenario (library name, or a path relative to the sweep file's folder)."""
    seeds: int | tuple[int, ...] | SeedRange | None = field(
        default=None, metadata={"expected": _SEEDS_EXPECTED}
    )
    """A count ``N`` (seeds ``0..N-1``), a list of seeds, or a :class:`SeedRange`; default:
    the base scenario's ``run.seeds``."""
    modes: tuple[str, ...] | None = None
    """Controller modes of every (point, seed); default: the base scenario's."""
    samples: int | None = None
    """Random draws per grid point; default 1 with ``[sweep.random]``, else 0."""
    random_seed: int = 0
    """Seed of the parameter draws (not of the runs)."""
    save_logs: bool = False
    """Also keep every run's ``RunLog`` as ``.npz``."""
    x0_box: tuple[float, ...] | None = None
    """Half-widths (state units, each >= 0) of the per-seed initial-state box."""
    grid: Mapping[str, Any] = field(default_factory=dict)
    """``"dotted.path" = [values]`` (or linked ``"a, b" = [[va, vb], ...]``)."""
    random: Mapping[str, Any] = field(default_factory=dict)
    """``"dotted.path" = {dist = ..., ...}``, parsed by :func:`_parse_draw`."""

    def __post_init__(self) -> None:
        if self.name is not None and not self.name:
            raise InvalidField("name", "an empty string", "a non-empty string")
        if isinstance(self.seeds, int) and self.seeds < 1:
            raise InvalidField("seeds", repr(self.seeds), _SEEDS_EXPECTED)
        if isinstance(self.seeds, tuple):
            if not self.seeds or any(s < 0 for s in self.seeds):
                raise InvalidField("seeds", repr(list(self.seeds)), _SEEDS_EXPECTED)
            if len(set(self.seeds)) != len(self.seeds):
                raise InvalidField("seeds", f"duplicates in {list(self.seeds)}", "each seed once")
        if self.samples is not None and self.samples < 0:
            raise InvalidField("samples", repr(self.samples), "an int >= 0")
        if self.random and self.samples == 0:
            raise InvalidField("samples", "0 with [sweep.random] given", "samples >= 1")
        if self.random_seed < 0:
            raise InvalidField("random_seed", repr(self.random_seed), "an int >= 0")
        if self.x0_box is not None:
            bad = [v for v in self.x0_box if not v >= 0]
            if bad:
                raise InvalidField("x0_box", repr(list(self.x0_box)), "half-widths >= 0")

    @property
    def seed_count(self) -> int | None:
        """How many seeds ``seeds`` names (None: the base scenario's), without expanding."""
        if self.seeds is None:
            return None
        if isinstance(self.seeds, int):
            return self.seeds
        if isinstance(self.seeds, SeedRange):
            return self.seeds.count
        return len(self.seeds)

    def seed_list(self, default: tuple[int, ...]) -> tuple[int, ...]:
        """The seeds, expanded (``default``: the base scenario's ``run.seeds``)."""
        if self.seeds is None:
            return default
        if isinstance(self.seeds, int):
            return tuple(range(self.seeds))
        if isinstance(self.seeds, SeedRange):
            return tuple(range(self.seeds.start, self.seeds.start + self.seeds.count))
        return self.seeds


SWEEP_KEYS = tuple(f.name for f in SweepTable.__dataclass_fields__.values())
"""Keys of the ``[sweep]`` table (including the ``grid`` and ``random`` sub-tables)."""


@dataclass(frozen=True)
class RunTask:
    """One run: a resolved scenario (plain dict), its parameter overrides, seed and mode."""

    run_id: str
    scenario: Mapping[str, Any]
    params: Mapping[str, Any]
    seed: int
    mode: str
    save_log: bool = False


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: the base scenario (resolved dict) and the runs it expands to.

    Attributes:
        name: Sweep name (used in records and the summary).
        base: The base scenario's resolved dict (``Scenario.resolved()``).
        seeds: Seeds each parameter point runs with.
        modes: Controller modes each (point, seed) runs in.
        points: Parameter points, each a mapping dotted path -> value (``({},)`` if none).
        save_logs: Keep every run's ``RunLog`` as ``<out>/logs/<id>.npz``.
        source: Where the sweep was read from.
        x0_box: Half-widths of the per-seed initial-state box (state units), or None.
    """

    name: str
    base: Mapping[str, Any]
    seeds: tuple[int, ...]
    modes: tuple[str, ...]
    points: tuple[Mapping[str, Any], ...] = ({},)
    save_logs: bool = False
    source: str = "<string>"
    x0_box: tuple[float, ...] | None = None

    def initial_state(self, seed: int) -> tuple[float, ...]:
        """The initial state of every run with ``seed`` (state units, shape ``(nx,)``).

        Without ``x0_box`` it is the base scenario's ``run.x0``. With it, each component is
        ``run.x0[i] + U[-x0_box[i], x0_box[i]]`` from ``Generator(SeedSequence([_X0_STREAM,
        seed]))``: the same for every mode and every parameter point (paired comparisons),
        independent of the run's own ``Generator(seed)`` (disturbance realisations).
        """
        x0 = [float(v) for v in self.base["run"]["x0"]]
        if self.x0_box is None:
            return tuple(x0)
        rng = np.random.default_rng([_X0_STREAM, int(seed)])
        width = np.asarray(self.x0_box, dtype=float)
        offset = rng.uniform(-1.0, 1.0, size=width.shape) * width
        return tuple(float(v) for v in np.asarray(x0) + offset)

    def tasks(self) -> list[RunTask]:
        """Every run, in a stable order (point, seed, mode), with its resolved scenario."""
        out = []
        for point in self.points:
            scenario = apply_overrides(self.base, point)
            for seed in self.seeds:
                if self.x0_box is not None:
                    seeded = copy.deepcopy(scenario)
                    seeded["run"]["x0"] = list(self.initial_state(seed))
                else:
                    seeded = scenario
                for mode in self.modes:
                    out.append(
                        RunTask(
                            run_id=run_id(point, seed, mode),
                            scenario=seeded,
                            params=dict(point),
                            seed=seed,
                            mode=mode,
                            save_log=self.save_logs,
                        )
                    )
        return out

    @property
    def fingerprint(self) -> str:
        """Hash of the base scenario (and ``x0_box``): a sweep folder only resumes the same."""
        if self.x0_box is None:
            return digest(self.base)
        return digest({"base": self.base, "x0_box": list(self.x0_box)})


def canonical(value: Any) -> Any:
    """``value`` with mappings sorted and tuples as lists: equal data, equal JSON."""
    if isinstance(value, Mapping):
        return {str(k): canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, list | tuple):
        return [canonical(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def digest(obj: Any) -> str:
    """SHA-256 (64 hex digits) of the canonical JSON of ``obj``: a content hash of plain data."""
    text = json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def run_id(params: Mapping[str, Any], seed: int, mode: str) -> str:
    """Stable id of one run from its parameter point, seed and mode (16 hex digits)."""
    return digest({"params": dict(params), "seed": int(seed), "mode": str(mode)})[:16]


def apply_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`harness.scenario.apply_overrides`, its errors as :class:`SweepError`."""
    try:
        return scenario_overrides(base, overrides)
    except ScenarioError as err:
        raise SweepError(str(err)) from None


# --------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------


def _parse_draw(spec: Any, path: str) -> Draw:
    """One ``[sweep.random]`` entry: a table with ``dist`` and that distribution's fields."""
    if not isinstance(spec, Mapping):
        raise FieldError(path, f"found {describe(spec)}; expected a table {{dist = ..., ...}}")
    if "dist" not in spec:
        raise FieldError(
            join_path(path, "dist"),
            f"missing required field; expected one of {', '.join(DISTRIBUTIONS)}",
        )
    dist = spec["dist"]
    check_choice(dist, join_path(path, "dist"), list(DISTRIBUTIONS), "distribution")
    rest = {k: v for k, v in spec.items() if k != "dist"}
    return build_dataclass(DISTRIBUTIONS[dist], rest, path)


def _grid_axis(key: str, values: Any, path: str) -> list[dict[str, Any]]:
    """One grid axis: ``"a" = [v, ...]``, or linked paths ``"a, b" = [[va, vb], ...]``.

    Linked paths vary together (one axis, not a product): e.g. a disturbance amplitude and
    the certificate's bound ``b`` that must follow it.
    """
    if not isinstance(values, list) or not values:
        raise FieldError(path, f"found {describe(values)}; expected a non-empty array")
    paths = [p.strip() for p in key.split(",")]
    if len(paths) == 1:
        return [{paths[0]: v} for v in values]
    if any(not p for p in paths) or len(set(paths)) != len(paths):
        raise FieldError(path, f"found key {key!r}; expected distinct comma-separated paths")
    out = []
    for i, v in enumerate(values):
        if not isinstance(v, list) or len(v) != len(paths):
            raise FieldError(
                f"{path}[{i}]",
                f"found {describe(v)}; expected a list of {len(paths)} values, one per linked path",
            )
        out.append(dict(zip(paths, v, strict=True)))
    return out


def _check_path(base: Mapping[str, Any], path: str, where: str) -> None:
    """A dotted override path must lead into the base scenario."""
    try:
        apply_overrides(base, {path: None})
    except SweepError as err:
        raise FieldError(where, str(err)) from None


def _base_scenario(
    data: Mapping[str, Any], table: SweepTable, source: str, base_dir: Path | None
) -> Scenario:
    """The base scenario: the one ``sweep.scenario`` names, or the rest of the file."""
    if table.scenario is None:
        try:
            return parse_scenario(data, source=source)
        except ScenarioError as err:  # the file's own scenario part: its message as it is
            raise SweepError(str(err)) from None
    if data:
        raise FieldError(
            "sweep.scenario",
            f"found also {', '.join(sorted(data))} in the file; expected only [sweep] when "
            "sweep.scenario names the base scenario",
        )
    ref = Path(table.scenario)
    if base_dir is not None and not ref.is_absolute() and (base_dir / ref).exists():
        ref = base_dir / ref
    try:
        return load_scenario(scenario_path(ref))
    except ScenarioError as err:
        raise FieldError("sweep.scenario", str(err)) from None


def _parse(
    data: Mapping[str, Any],
    source: str,
    base_dir: Path | None,
    overrides: Mapping[str, Any] | None = None,
) -> SweepSpec:
    data = dict(data)
    raw = data.pop("sweep", None)
    if raw is None:
        raise FieldError("sweep", "missing required table; expected a [sweep] section")
    if not isinstance(raw, dict):
        raise FieldError("sweep", f"found {describe(raw)}; expected a table [sweep]")
    sweep_set = {k: v for k, v in (overrides or {}).items() if k.split(".")[0] == "sweep"}
    base_set = {k: v for k, v in (overrides or {}).items() if k not in sweep_set}
    try:
        raw = apply_set_options({"sweep": raw}, sweep_set, source)["sweep"]
        table = build_dataclass(SweepTable, raw, "sweep")
        base = _base_scenario(data, table, source, base_dir)
        if base_set:
            base_data = apply_set_options(base.resolved(), base_set, source)
            base = parse_scenario(base_data, source=source)
    except ScenarioError as err:
        raise SweepError(str(err)) from None
    base_dict = base.resolved()
    modes = check_modes(list(table.modes), "sweep.modes") if table.modes else base.modes
    if table.x0_box is not None and len(table.x0_box) != len(base.run.x0):
        raise FieldError(
            "sweep.x0_box",
            f"found {list(table.x0_box)}; expected {len(base.run.x0)} finite half-widths >= 0 "
            "(one per state component)",
        )
    axes = []
    for key, values in table.grid.items():
        where = join_path("sweep.grid", key)
        axis = _grid_axis(key, values, where)
        for path in axis[0]:
            _check_path(base_dict, path, where)
        axes.append(axis)
    draws = {}
    for path, spec in table.random.items():
        where = join_path("sweep.random", path)
        draws[path] = _parse_draw(spec, where)
        _check_path(base_dict, path, where)
    samples = table.samples if table.samples is not None else (1 if draws else 0)
    n_points = math.prod(len(axis) for axis in axes) * (samples if draws else 1)
    n_seeds = table.seed_count if table.seed_count is not None else len(base.run.seeds)
    n_runs = n_points * n_seeds * len(modes)
    if n_runs > MAX_RUNS:
        raise FieldError(
            "sweep",
            f"found {n_points} points x {n_seeds} seeds x {len(modes)} modes = {n_runs} runs; "
            f"expected at most {MAX_RUNS} runs (MAX_RUNS)",
        )
    seeds = table.seed_list(base.run.seeds)
    rng = np.random.default_rng(table.random_seed)
    points: list[dict[str, Any]] = []
    for combo in itertools.product(*axes):
        grid_point = {k: v for entry in combo for k, v in entry.items()}
        if not draws:
            points.append(grid_point)
            continue
        for _ in range(samples):
            points.append({**grid_point, **{p: d.draw(rng) for p, d in draws.items()}})
    for point in points:  # every run's scenario, in every sweep mode, before any run starts
        scenario = apply_overrides(base_dict, point)
        scenario["controller"]["modes"] = list(modes)
        try:
            parse_scenario(scenario, source=f"{source} at {point}" if point else source)
        except ScenarioError as err:
            raise SweepError(str(err)) from None
    return SweepSpec(
        name=table.name if table.name is not None else base.name,
        base=base_dict,
        seeds=seeds,
        modes=modes,
        points=tuple(points),
        save_logs=table.save_logs,
        source=source,
        x0_box=table.x0_box,
    )


def parse_sweep(
    data: Mapping[str, Any],
    source: str = "<string>",
    base_dir: Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> SweepSpec:
    """Validate a parsed sweep file (TOML dict with a ``[sweep]`` table) into a SweepSpec.

    The ``[sweep]`` table goes through the same typed validation as scenario files
    (:func:`harness.typed_toml.build_dataclass` on :class:`SweepTable` and the
    distribution dataclasses); then every expanded scenario is validated in every sweep
    mode, so a bad grid value is reported before any run starts. ``overrides`` (dotted
    path -> value, the ``--set`` option) change the ``[sweep]`` table (``sweep.*`` paths) or
    the base scenario (every other path) before that.

    Raises:
        SweepError: one line ``FILE: FIELD: found ...; expected ...`` (an expanded scenario's
            message also names the parameter point).
    """
    try:
        return _parse(data, source, base_dir, overrides)
    except FieldError as err:
        raise SweepError(f"{source}: {err}") from None


def list_sweeps() -> list[str]:
    """Names of the sweep files in the library (:data:`SWEEP_DIR`), sorted."""
    return library_names(SWEEP_DIR)


def sweep_path(path_or_name: str | Path) -> Path:
    """A sweep file's path from a path, or from a bare library name (``sweep_..._v1``)."""
    return library_path(path_or_name, SWEEP_DIR)


def load_sweep(path: str | Path, overrides: Mapping[str, Any] | None = None) -> SweepSpec:
    """Read and validate a sweep file, given by path or by bare library name
    (``overrides``: see :func:`parse_sweep`).

    Raises:
        SweepError: no such file (the message names the closest library sweep and lists
            them all), malformed TOML or an invalid sweep.
    """
    resolved, data = read_config(path, SWEEP_DIR, "sweep", SweepError)
    return parse_sweep(data, source=str(resolved), base_dir=resolved.parent, overrides=overrides)
