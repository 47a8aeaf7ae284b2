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

Every run (one parameter point, one seed, one mode) has a stable id derived from those three
(:func:`run_id`). Executing a sweep is :mod:`harness.sweeps.run`.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.scenario import (
    LIBRARY_DIR,
    ScenarioError,
    load_scenario,
    parse_scenario,
    scenario_path,
)
from harness.typed_toml import library_path

SWEEP_KEYS = (
    "name",
    "scenario",
    "seeds",
    "modes",
    "samples",
    "random_seed",
    "save_logs",
    "x0_box",
)
"""Keys of the ``[sweep]`` table besides the ``grid`` and ``random`` sub-tables."""

DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice", "integers")
"""Distributions allowed in ``[sweep.random]``."""

SWEEP_DIR = LIBRARY_DIR / "sweeps"
"""The library of sweep files; ``load_sweep("NAME")`` finds ``SWEEP_DIR / "NAME.toml"``."""

_X0_STREAM = 0x5EED_0F_0
"""First entropy word of the initial-state draws, so they never share a stream with a run."""


class SweepError(ValueError):
    """A sweep file or sweep folder is malformed; the message names the file and field."""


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


def _split_path(path: str) -> list[str]:
    parts = path.split(".")
    if not path or any(not p for p in parts):
        raise SweepError(f"bad field path {path!r}; expected dotted names like 'plant.params.dt'")
    if parts[0] == "plant" and len(parts) > 2 and parts[1] == "params":
        parts = ["plant", *parts[2:]]
    elif parts[0] == "solver" and len(parts) > 2 and parts[1] == "settings":
        parts = ["solver", *parts[2:]]
    return parts


def apply_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of the scenario dict ``base`` with dotted-path ``overrides`` set.

    ``plant.params.X`` sets ``X`` in ``[plant]``; ``disturbance.N.X`` indexes the list of
    ``[[disturbance]]`` tables. Intermediate tables must exist (a typo is an error, not a new
    table); the last key may be new (a field left at its default).

    Raises:
        SweepError: a path does not lead into the scenario.
    """
    data = copy.deepcopy(dict(base))
    for path, value in overrides.items():
        parts = _split_path(path)
        node: Any = data
        for depth, key in enumerate(parts[:-1]):
            where = ".".join(parts[: depth + 1])
            if isinstance(node, list):
                if not key.isdigit() or int(key) >= len(node):
                    raise SweepError(
                        f"field path {path!r}: {where!r} needs an index below {len(node)}"
                    )
                node = node[int(key)]
            elif isinstance(node, dict):
                if key not in node:
                    raise SweepError(
                        f"field path {path!r}: no table {where!r} in the scenario; known: "
                        f"{', '.join(sorted(node))}"
                    )
                node = node[key]
            else:
                raise SweepError(f"field path {path!r}: {where!r} is a value, not a table")
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise SweepError(f"field path {path!r}: index {last!r} out of range")
            node[int(last)] = copy.deepcopy(value)
        elif isinstance(node, dict):
            node[last] = copy.deepcopy(value)
        else:
            raise SweepError(f"field path {path!r}: cannot set a field inside a value")
    return data


def _seeds(value: Any, source: str) -> tuple[int, ...]:
    def bad() -> SweepError:
        return SweepError(
            f"{source}: sweep.seeds: found {value!r}; expected a count (int >= 1), a list of "
            "ints >= 0, or a table {start = int, count = int}"
        )

    if isinstance(value, bool):
        raise bad()
    if isinstance(value, int):
        if value < 1:
            raise bad()
        return tuple(range(value))
    if isinstance(value, list):
        if not value or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in value):
            raise bad()
        if len(set(value)) != len(value):
            raise SweepError(f"{source}: sweep.seeds: found duplicates in {value!r}")
        return tuple(value)
    if isinstance(value, Mapping):
        start, count = value.get("start", 0), value.get("count")
        if set(value) - {"start", "count"} or not isinstance(count, int) or count < 1:
            raise bad()
        if isinstance(start, bool) or not isinstance(start, int) or start < 0:
            raise bad()
        return tuple(range(start, start + count))
    raise bad()


def _draw(spec: Any, rng: np.random.Generator, where: str) -> Any:
    if not isinstance(spec, Mapping) or spec.get("dist") not in DISTRIBUTIONS:
        raise SweepError(
            f"{where}: found {spec!r}; expected a table with dist = one of "
            f"{', '.join(DISTRIBUTIONS)}"
        )
    dist = spec["dist"]
    needs = {
        "uniform": ("low", "high"),
        "loguniform": ("low", "high"),
        "normal": ("mean", "std"),
        "choice": ("values",),
        "integers": ("low", "high"),
    }[dist]
    extra = set(spec) - {"dist", *needs}
    missing = [k for k in needs if k not in spec]
    if missing or extra:
        raise SweepError(
            f"{where}: dist = {dist!r} takes exactly {', '.join(needs)}; "
            f"missing {missing}, unknown {sorted(extra)}"
        )
    if dist == "choice":
        values = spec["values"]
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}: values must be a non-empty list, got {values!r}")
        return copy.deepcopy(values[int(rng.integers(len(values)))])
    a, b = (spec[k] for k in needs)
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (a, b)):
        raise SweepError(f"{where}: {needs[0]} and {needs[1]} must be numbers, got {a!r}, {b!r}")
    if dist == "normal":
        if b < 0:
            raise SweepError(f"{where}: std must be >= 0, got {b!r}")
        return float(rng.normal(a, b))
    if not a < b:
        raise SweepError(f"{where}: needs low < high, got low = {a!r}, high = {b!r}")
    if dist == "uniform":
        return float(rng.uniform(a, b))
    if dist == "integers":
        return int(rng.integers(int(a), int(b), endpoint=True))
    if a <= 0:
        raise SweepError(f"{where}: loguniform needs low > 0, got {a!r}")
    return float(math.exp(rng.uniform(math.log(a), math.log(b))))


def _grid_axis(key: str, values: list[Any], source: str) -> list[dict[str, Any]]:
    """One grid axis: ``"a" = [v, ...]``, or linked paths ``"a, b" = [[va, vb], ...]``.

    Linked paths vary together (one axis, not a product): e.g. a disturbance amplitude and
    the certificate's bound ``b`` that must follow it.
    """
    paths = [p.strip() for p in key.split(",")]
    if len(paths) == 1:
        return [{paths[0]: v} for v in values]
    if any(not p for p in paths) or len(set(paths)) != len(paths):
        raise SweepError(f"{source}: sweep.grid.{key!r}: expected distinct comma-separated paths")
    out = []
    for v in values:
        if not isinstance(v, list) or len(v) != len(paths):
            raise SweepError(
                f"{source}: sweep.grid.{key!r}: found entry {v!r}; expected a list of "
                f"{len(paths)} values, one per linked path"
            )
        out.append(dict(zip(paths, v, strict=True)))
    return out


def _x0_box(value: Any, nx: int, source: str) -> tuple[float, ...] | None:
    """Validate ``sweep.x0_box``: ``nx`` half-widths >= 0 (state units), or absent."""
    if value is None:
        return None
    ok = (
        isinstance(value, list)
        and len(value) == nx
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        and all(math.isfinite(v) and v >= 0 for v in value)
    )
    if not ok:
        raise SweepError(
            f"{source}: sweep.x0_box: found {value!r}; expected {nx} finite half-widths >= 0 "
            "(one per state component)"
        )
    return tuple(float(v) for v in value)


def parse_sweep(
    data: Mapping[str, Any], source: str = "<string>", base_dir: Path | None = None
) -> SweepSpec:
    """Validate a parsed sweep file (TOML dict with a ``[sweep]`` table) into a SweepSpec.

    Every expanded scenario is validated up front, so a bad grid value is reported before any
    run starts.

    Raises:
        SweepError: the ``[sweep]`` table is malformed or an expanded scenario is invalid
            (the message names the file, the field and the parameter point).
    """
    data = dict(data)
    table = data.pop("sweep", None)
    if not isinstance(table, Mapping):
        raise SweepError(f"{source}: no [sweep] table; a sweep file needs one")
    unknown = set(table) - set(SWEEP_KEYS) - {"grid", "random"}
    if unknown:
        raise SweepError(
            f"{source}: sweep: unknown keys {sorted(unknown)}; known: "
            f"{', '.join((*SWEEP_KEYS, 'grid', 'random'))}"
        )
    try:
        if "scenario" in table:
            if set(data):
                raise SweepError(
                    f"{source}: sweep.scenario names a base scenario; the file must then hold "
                    f"only [sweep], found also {sorted(data)}"
                )
            ref = Path(str(table["scenario"]))
            if base_dir is not None and not ref.is_absolute() and (base_dir / ref).exists():
                ref = base_dir / ref
            base = load_scenario(scenario_path(ref))
        else:
            base = parse_scenario(data, source=source)
    except ScenarioError as err:
        raise SweepError(f"{source}: base scenario: {err}") from None
    base_dict = base.resolved()
    seeds = _seeds(table.get("seeds", list(base.run.seeds)), source)
    modes = table.get("modes", list(base.modes))
    if not isinstance(modes, list) or not modes or not all(isinstance(m, str) for m in modes):
        raise SweepError(f"{source}: sweep.modes: found {modes!r}; expected a list of mode names")
    grid = table.get("grid", {})
    random_table = table.get("random", {})
    for key, tab in (("grid", grid), ("random", random_table)):
        if not isinstance(tab, Mapping):
            raise SweepError(f"{source}: sweep.{key} must be a table, got {tab!r}")
    for path, values in grid.items():
        if not isinstance(values, list) or not values:
            raise SweepError(
                f"{source}: sweep.grid.{path!r}: found {values!r}; expected a non-empty list"
            )
    axes = [_grid_axis(path, values, source) for path, values in grid.items()]
    x0_box = _x0_box(table.get("x0_box"), len(base.run.x0), source)
    samples = table.get("samples", 1 if random_table else 0)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
        raise SweepError(f"{source}: sweep.samples: found {samples!r}; expected an int >= 0")
    if random_table and samples == 0:
        raise SweepError(f"{source}: sweep.random is given but sweep.samples = 0")
    random_seed = table.get("random_seed", 0)
    if isinstance(random_seed, bool) or not isinstance(random_seed, int) or random_seed < 0:
        raise SweepError(f"{source}: sweep.random_seed: found {random_seed!r}; expected int >= 0")
    save_logs = table.get("save_logs", False)
    if not isinstance(save_logs, bool):
        raise SweepError(f"{source}: sweep.save_logs: found {save_logs!r}; expected true/false")
    rng = np.random.default_rng(random_seed)
    grid_points = [
        {k: v for entry in combo for k, v in entry.items()} for combo in itertools.product(*axes)
    ]
    points: list[dict[str, Any]] = []
    for gp in grid_points:
        if not random_table:
            points.append(gp)
            continue
        for _ in range(samples):
            drawn = {
                path: _draw(spec, rng, f"{source}: sweep.random.{path!r}")
                for path, spec in random_table.items()
            }
            points.append({**gp, **drawn})
    for point in points:
        try:
            parse_scenario(apply_overrides(base_dict, point), source=f"{source} at {point}")
        except SweepError as err:
            raise SweepError(f"{source}: {err}") from None
        except ScenarioError as err:
            raise SweepError(str(err)) from None
    name = table.get("name", base.name)
    if not isinstance(name, str) or not name:
        raise SweepError(f"{source}: sweep.name: found {name!r}; expected a non-empty string")
    return SweepSpec(
        name=name,
        base=base_dict,
        seeds=seeds,
        modes=tuple(modes),
        points=tuple(points),
        save_logs=save_logs,
        source=source,
        x0_box=x0_box,
    )


def list_sweeps() -> list[str]:
    """Names of the sweep files in the library (:data:`SWEEP_DIR`), sorted."""
    return sorted(p.stem for p in SWEEP_DIR.glob("*.toml"))


def sweep_path(path_or_name: str | Path) -> Path:
    """A sweep file's path from a path, or from a bare library name (``sweep_..._v1``)."""
    return library_path(path_or_name, SWEEP_DIR)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file, given by path or by bare library name.

    Raises:
        SweepError: no such file (the message lists the library's sweeps), malformed TOML or
            an invalid sweep.
    """
    path = sweep_path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        import difflib

        known = list_sweeps()
        close = difflib.get_close_matches(path.stem, known, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise SweepError(
            f"{path}: no such sweep file{hint}; library sweeps ({SWEEP_DIR}): "
            f"{', '.join(known) or 'none'}"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{path}: malformed TOML: {err}") from None
    return parse_sweep(data, source=str(path), base_dir=path.parent)
