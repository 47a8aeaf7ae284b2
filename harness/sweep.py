"""Monte Carlo sweeps: many closed-loop runs over seeds, parameters and modes.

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

Every run (one parameter point, one seed, one mode) has a stable id derived from those three.
Its result is written atomically to ``<out>/runs/<id>.json`` the moment it arrives, so an
interrupted sweep (Ctrl-C, a killed worker, a lost cluster) keeps everything finished and
``resume=True`` runs only what is missing. A run that raises, or whose plant fails, is recorded
with ``status`` ``"error"`` / ``"failed"`` and its cause; the sweep goes on. At the end
``<out>/summary.csv`` has one row per run.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import signal
import socket
import sys
import threading
import time
import tomllib
import traceback
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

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

STATUSES = ("ok", "failed", "error")
"""``ok``: ran to the end; ``failed``: the plant failed (diverged, flipped, spun);
``error``: the run raised (bad parameters, a solver or controller exception)."""

_FORMAT = 1
"""Version of the on-disk record layout (``manifest.json`` and ``runs/*.json``)."""

SWEEP_DIR = Path(__file__).resolve().parent / "scenarios" / "sweeps"
"""The library of sweep files; ``load_sweep("NAME")`` finds ``SWEEP_DIR / "NAME.toml"``."""

_X0_STREAM = 0x5EED_0F_0
"""First entropy word of the initial-state draws, so they never share a stream with a run."""

Progress = Callable[[Mapping[str, Any], int, int], None]
"""``progress(record, finished, total)`` after each run's record is on disk."""


class SweepError(ValueError):
    """A sweep file or sweep folder is malformed; the message names the file and field."""


# --------------------------------------------------------------------------------------------
# the sweep description
# --------------------------------------------------------------------------------------------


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
            return _digest(self.base)
        return _digest({"base": self.base, "x0_box": list(self.x0_box)})


def _canonical(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, list | tuple):
        return [_canonical(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _digest(obj: Any) -> str:
    text = json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def run_id(params: Mapping[str, Any], seed: int, mode: str) -> str:
    """Stable id of one run from its parameter point, seed and mode (16 hex digits)."""
    return _digest({"params": dict(params), "seed": int(seed), "mode": str(mode)})[:16]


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
    from harness.scenario import ScenarioError, load_scenario, parse_scenario, scenario_path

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
    candidate = Path(path_or_name)
    if candidate.suffix == ".toml" or candidate.exists() or len(candidate.parts) > 1:
        return candidate
    return SWEEP_DIR / f"{path_or_name}.toml"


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


# --------------------------------------------------------------------------------------------
# one run (executed in a worker process)
# --------------------------------------------------------------------------------------------


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def core_metrics(log: Any, period: float, tail_fraction: float = 0.25) -> dict[str, float]:
    """The sweep's own columns from a ``RunLog`` (per-step arrays ``t``, ``x``, ``g``).

    * ``final_error``: ``|x(t_end)|`` (state units; the target is the origin);
    * ``ultimate_bound``: ``max |x(t)|`` over the last ``tail_fraction`` of the run;
    * ``g_max``: the largest measured ``|g|`` (the empirical ``b``; nan without a ``g`` channel);
    * ``bh``: ``g_max * h`` (Proposition 1's quantity; ``h`` = control period in s);
    * ``t_end``: simulated time reached in s.
    """
    t = np.asarray(log.t, dtype=float)
    x = np.asarray(log.x, dtype=float)
    out: dict[str, float] = {"t_end": float(t[-1]) if t.size else 0.0}
    norms = np.linalg.norm(x, axis=1) if x.size else np.array([math.nan])
    out["final_error"] = float(norms[-1])
    if t.size:
        start = t[0] + (1.0 - tail_fraction) * (t[-1] - t[0])
        out["ultimate_bound"] = float(np.max(norms[t >= start - 1e-12]))
    else:
        out["ultimate_bound"] = math.nan
    g = getattr(log, "extra", {}).get("g") if hasattr(log, "extra") else None
    if g is None:
        g = getattr(log, "g", None)
    if g is not None and np.size(g):
        g = np.asarray(g, dtype=float)
        out["g_max"] = float(np.max(np.linalg.norm(g.reshape(len(g), -1), axis=1)))
    else:
        out["g_max"] = math.nan
    out["bh"] = out["g_max"] * period
    return out


_RADIUS_CACHE: dict[str, float] = {}
"""Certificate radius per resolved scenario, kept per worker process (seeds share it)."""


def _certificate_radius(scenario: Any) -> float:
    """The chapter-3 radius ``r`` of ``B_r`` when the scenario has ``[robustness]``, else nan."""
    if scenario.robustness is None:
        return math.nan
    key = _digest(scenario.resolved())
    if key not in _RADIUS_CACHE:
        from harness.experiment import robustness_certificate

        cert = robustness_certificate(cached_setup(scenario))
        _RADIUS_CACHE[key] = math.nan if cert is None else float(cert.r)
    return _RADIUS_CACHE[key]


SETUP_CACHE_SIZE = 16
"""Setups kept per worker thread (least recently used dropped first)."""
_SETUP_SECTIONS = ("model", "ocp", "solver")
"""The sections of a resolved scenario that :func:`harness.experiment.build_setup` reads."""
_SETUPS = threading.local()


def history_free(scenario: Any) -> bool:
    """Whether the scenario's solver gives the same plan for the same ``(x0, warm start)``
    whatever it solved before, so that one solver object can serve many runs.

    Measured bit-for-bit (a solver after a sequence of warm-started solves against a fresh
    one on the same problem): ``lq_exact``, ``transcription`` (IPOPT) and ``bspline_flat``
    with DAQP (or its precomputed map). qpOASES through CasADi gave different plans after a
    history and OSQP keeps its adapted step size between solves, so those, and the methods
    not measured, are built per run.
    """
    name = scenario.solver.name
    if name == "bspline_flat":
        return getattr(scenario.solver.settings, "qp_backend", None) == "daqp"
    return name in ("lq_exact", "transcription")


def cached_setup(scenario: Any) -> Any:
    """``harness.experiment.build_setup(scenario)``, built once per worker thread and setup.

    The key is the digest of the resolved scenario's ``model``, ``ocp`` and ``solver``
    sections (what ``build_setup`` reads), so the seeds, modes and plant or disturbance
    variations of a sweep share one setup (the terminal ingredients, spline matrices and
    costate maps take 0.1-0.5 s; a 2 s run about 0.05 s). The returned setup carries
    ``scenario`` itself. Solvers that are not :func:`history_free` are built fresh.
    Per thread, because a solver's workspace is not safe to share between threads.
    """
    from harness.experiment import build_setup

    if not history_free(scenario):
        return build_setup(scenario)
    resolved = scenario.resolved()
    key = _digest({name: resolved[name] for name in _SETUP_SECTIONS})
    cache: OrderedDict[str, Any] | None = getattr(_SETUPS, "cache", None)
    if cache is None:
        cache = _SETUPS.cache = OrderedDict()
    setup = cache.get(key)
    if setup is None:
        setup = build_setup(scenario)
        cache[key] = setup
        while len(cache) > SETUP_CACHE_SIZE:
            cache.popitem(last=False)
    else:
        cache.move_to_end(key)
    return replace(setup, scenario=scenario)


def clear_setup_cache() -> None:
    """Forget this thread's cached setups."""
    _SETUPS.cache = OrderedDict()


def execute_run(task: RunTask, out_dir: str | None = None) -> dict[str, Any]:
    """Run one task and return its record; never raises for a failing run.

    ``status`` is ``"ok"``, ``"failed"`` (the plant failed; ``cause`` says why) or ``"error"``
    (an exception; ``cause`` is its message, ``traceback`` the last frames).
    """
    started = time.perf_counter()
    record: dict[str, Any] = {
        "format": _FORMAT,
        "run_id": task.run_id,
        "params": dict(task.params),
        "seed": task.seed,
        "mode": task.mode,
        "x0": [float(v) for v in task.scenario["run"]["x0"]],
        "status": "error",
        "cause": "",
        "metrics": {},
        "host": socket.gethostname(),
        "worker_pid": os.getpid(),
    }
    try:
        from harness.experiment import run_mode
        from harness.scenario import parse_scenario

        scenario = parse_scenario(task.scenario, source=f"sweep run {task.run_id}")
        log = run_mode(cached_setup(scenario), task.mode, task.seed)
        metrics = core_metrics(log, scenario.controller.period)
        radius = _certificate_radius(scenario)
        try:
            from harness.metrics import summarize

            q, r = scenario.ocp.Q_array, scenario.ocp.R_array
            extra = summarize(log, q, r, r=None if math.isnan(radius) else radius)
            metrics = {**extra, **metrics}
        except Exception as exc:  # a metric defect must not lose the run
            record["metrics_error"] = f"{type(exc).__name__}: {exc}"
        metrics["r_certificate"] = radius
        record["metrics"] = {k: _finite(float(v)) for k, v in metrics.items() if _is_number(v)}
        failure = getattr(log, "failure", None)
        if failure is not None:
            record["status"] = "failed"
            record["cause"] = f"t = {failure.time:.6g} s: {failure.cause}"
        else:
            record["status"] = "ok"
        if task.save_log and out_dir is not None:
            logs = Path(out_dir) / "logs"
            logs.mkdir(exist_ok=True)
            tmp = logs / f".{task.run_id}.{os.getpid()}.npz"
            log.save_npz(tmp)
            os.replace(tmp, logs / f"{task.run_id}.npz")
    except Exception as exc:
        record["status"] = "error"
        record["cause"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = "".join(traceback.format_exception(exc, limit=-6))
    record["wall_time"] = time.perf_counter() - started
    return record


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


# --------------------------------------------------------------------------------------------
# storage
# --------------------------------------------------------------------------------------------


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True, allow_nan=False)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_records(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Every finished run's record in a sweep folder, by run id (unreadable files skipped)."""
    runs = Path(out_dir) / "runs"
    out: dict[str, dict[str, Any]] = {}
    if not runs.is_dir():
        return out
    for path in sorted(runs.glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # a torn write cannot happen (atomic rename); be lenient anyway
        if isinstance(rec, dict) and rec.get("run_id") == path.stem:
            out[path.stem] = rec
    return out


def write_summary(out_dir: str | Path, spec: SweepSpec | None = None) -> Path:
    """Write ``summary.csv``: one row per finished run (parameters, seed, mode, status, metrics).

    Rows follow the sweep's task order when ``spec`` is given, else the run-id order.
    """
    out_dir = Path(out_dir)
    records = load_records(out_dir)
    order = [t.run_id for t in spec.tasks()] if spec is not None else sorted(records)
    rows = [records[r] for r in order if r in records]
    rows += [records[r] for r in sorted(set(records) - set(order))]
    params = sorted({k for rec in rows for k in rec.get("params", {})})
    metrics = sorted({k for rec in rows for k in rec.get("metrics", {})})
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(
        ["run_id", "mode", "seed", "x0", *params, "status", *metrics, "wall_time", "cause"]
    )
    for rec in rows:
        p, m = rec.get("params", {}), rec.get("metrics", {})
        writer.writerow(
            [
                rec["run_id"],
                rec.get("mode", ""),
                rec.get("seed", ""),
                json.dumps(rec["x0"]) if "x0" in rec else "",
                *[json.dumps(p[k]) if isinstance(p.get(k), list) else p.get(k, "") for k in params],
                rec.get("status", ""),
                *["" if m.get(k) is None else repr(float(m[k])) for k in metrics],
                repr(float(rec.get("wall_time", math.nan))),
                rec.get("cause", ""),
            ]
        )
    path = out_dir / "summary.csv"
    tmp = out_dir / ".summary.csv.tmp"
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
    return path


def _prepare_folder(spec: SweepSpec, out_dir: Path, resume: bool) -> None:
    manifest = out_dir / "manifest.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
        except json.JSONDecodeError as err:
            raise SweepError(f"{manifest}: unreadable manifest ({err})") from None
        if not resume:
            raise SweepError(
                f"{out_dir} already holds a sweep; pass resume=True (--resume) to continue it or "
                "choose another folder"
            )
        if old.get("fingerprint") != spec.fingerprint:
            raise SweepError(
                f"{out_dir} holds a sweep of another base scenario ({old.get('name')!r}); "
                "refusing to mix results"
            )
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    _write_json_atomic(
        manifest,
        {
            "format": _FORMAT,
            "name": spec.name,
            "source": spec.source,
            "fingerprint": spec.fingerprint,
            "base": _canonical(spec.base),
            "seeds": list(spec.seeds),
            "modes": list(spec.modes),
            "points": [_canonical(dict(p)) for p in spec.points],
        },
    )


# --------------------------------------------------------------------------------------------
# execution
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepResult:
    """What a :func:`run_sweep` call did.

    Attributes:
        out_dir: The sweep folder.
        total: Runs in the sweep.
        skipped: Runs already finished before this call (resume).
        finished: Runs finished by this call.
        failed: Runs (of all finished) whose status is not ``"ok"``.
        pending: Runs still missing (interrupted: run again with ``resume=True``).
        wall_time: Seconds this call took.
        interruption: Why the sweep stopped early (``""`` when complete).
        summary: Path of ``summary.csv``.
    """

    out_dir: Path
    total: int
    skipped: int
    finished: int
    failed: int
    pending: int
    wall_time: float
    interruption: str = ""
    summary: Path | None = None
    records: Mapping[str, Mapping[str, Any]] = field(default_factory=dict, repr=False)

    @property
    def complete(self) -> bool:
        """True when every run of the sweep has a record."""
        return self.pending == 0

    @property
    def throughput(self) -> float:
        """Runs finished per second of this call."""
        return self.finished / self.wall_time if self.wall_time > 0 else math.nan


def _ignore_sigint() -> None:
    """Pool worker initializer: Ctrl-C is the parent's to handle (it cancels and exits)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


WORKER_THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
"""Thread-count variables set to 1 for local worker processes (unless already set).

Each run does many small matrix operations; with a multi-threaded BLAS in every worker, N
workers on N cores oversubscribe them. Measured on 2 shared cores (108 ODE runs, 2 workers,
three interleaved pairs): 6.5, 8.9, 6.6 runs/s with two BLAS threads per worker against
11.8, 11.6, 7.1 runs/s with one. Dask's nanny sets the same variables for its workers.
"""


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Within the block, processes started inherit ``WORKER_THREAD_ENV`` = 1 (user values kept).

    The parent's own environment is restored on exit; its already loaded libraries are not
    affected.
    """
    saved = {name: os.environ.get(name) for name in WORKER_THREAD_ENV}
    for name in WORKER_THREAD_ENV:
        os.environ.setdefault(name, "1")
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _iter_local(tasks: Sequence[RunTask], workers: int, out_dir: str) -> Any:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_ignore_sigint)
    try:
        with single_threaded_children():  # spawn-context workers start during submit
            futures = {pool.submit(execute_run, task, out_dir): task for task in tasks}
        for fut in cf.as_completed(futures):
            yield fut.result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _iter_dask(tasks: Sequence[RunTask], scheduler: Any, out_dir: str) -> Any:
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        futures = [
            client.submit(execute_run, task, out_dir, key=f"rhc-run-{task.run_id}", pure=False)
            for task in tasks
        ]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            client.cancel([f for f in futures if not f.done()])
    finally:
        if own:
            client.close()


def run_sweep(
    spec: SweepSpec | str | Path,
    out_dir: str | Path,
    workers: int = 1,
    scheduler: Any = None,
    resume: bool = False,
    progress: Progress | None = None,
) -> SweepResult:
    """Run a sweep, writing each run's record to ``out_dir/runs/<id>.json`` as it finishes.

    Args:
        spec: A SweepSpec, or the path of a sweep file.
        out_dir: Sweep folder (created). An existing sweep folder is refused unless ``resume``.
        workers: Local worker processes (spawned, so safe with MuJoCo and threads); ignored
            with a scheduler. ``workers = 0`` runs in this process (for debugging).
        scheduler: None for local processes; a dask ``distributed.Client``, or the address of a
            dask scheduler (``"tcp://host:8786"``) whose workers can import this project.
        resume: Continue a sweep in ``out_dir``: finished runs are skipped, never repeated.
        progress: Called as ``progress(record, finished, total)`` after each record is written.

    Returns:
        A SweepResult; ``pending > 0`` (with ``interruption``) if a worker died or the cluster
        went away: call again with ``resume=True``. ``KeyboardInterrupt`` propagates after the
        finished runs are on disk and the summary is written.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_sweep(spec)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an int >= 0, got {workers!r}")
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _prepare_folder(spec, out, resume)
    tasks = spec.tasks()
    ids = [t.run_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise SweepError(f"{spec.source}: two runs of the sweep have the same parameters")
    done = load_records(out) if resume else {}
    todo = [t for t in tasks if t.run_id not in done]
    skipped = len(tasks) - len(todo)
    finished = 0
    interruption = ""
    if not todo:
        stream: Any = iter(())
    elif scheduler is not None:
        stream = _iter_dask(todo, scheduler, str(out))
    elif workers == 0:
        stream = (execute_run(t, str(out)) for t in todo)
    else:
        stream = _iter_local(todo, min(workers, len(todo)), str(out))
    try:
        for record in stream:
            _write_json_atomic(out / "runs" / f"{record['run_id']}.json", record)
            finished += 1
            if progress is not None:
                progress(record, skipped + finished, len(tasks))
    except KeyboardInterrupt:
        if hasattr(stream, "close"):
            stream.close()
        write_summary(out, spec)
        raise
    except (cf.BrokenExecutor, OSError) as exc:
        interruption = f"{type(exc).__name__}: {exc}"
    except Exception as exc:
        if type(exc).__module__.startswith("distributed"):
            interruption = f"{type(exc).__name__}: {exc}"
        else:
            raise
    finally:
        if hasattr(stream, "close"):
            stream.close()
    records = load_records(out)
    summary = write_summary(out, spec)
    mine = {i: records[i] for i in ids if i in records}
    return SweepResult(
        out_dir=out,
        total=len(tasks),
        skipped=skipped,
        finished=finished,
        failed=sum(1 for r in mine.values() if r.get("status") != "ok"),
        pending=len(tasks) - len(mine),
        wall_time=time.perf_counter() - started,
        interruption=interruption,
        summary=summary,
        records=mine,
    )


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def add_sweep_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``sweep SPEC [--workers N] [--scheduler ADDRESS] [--resume] [--out DIR]``."""
    parser = subparsers.add_parser(
        "sweep",
        help="run a Monte Carlo sweep (seeds x parameters x modes) from a sweep file",
        description="Run a sweep file's runs on local processes or a dask cluster; resumable.",
    )
    parser.add_argument(
        "spec",
        help="sweep file (a scenario with a [sweep] table), or the bare name of a library sweep "
        "in harness/scenarios/sweeps/",
    )
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="local workers")
    parser.add_argument(
        "--scheduler", default=None, help="dask scheduler address, e.g. tcp://10.0.0.5:8786"
    )
    parser.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    parser.add_argument("--out", default=None, help="sweep folder (default runs/sweeps/NAME)")
    parser.add_argument("--no-plots", action="store_true", help="skip the summary plots")
    parser.set_defaults(func=sweep_main, handler=sweep_main)
    return parser


def register_cli(subparsers: Any, parsers: Mapping[str, argparse.ArgumentParser]) -> None:
    """CLI extension hook (see :mod:`harness.cli`): adds the ``sweep`` command."""
    del parsers  # sweep adds no options to run/compare
    add_sweep_command(subparsers)


def sweep_main(args: argparse.Namespace) -> int:
    """Entry point of ``rhc-harness sweep``; returns the process exit code."""
    from tqdm import tqdm

    try:
        spec = load_sweep(args.spec)
    except SweepError as err:
        print(f"rhc-harness sweep: error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("runs") / "sweeps" / spec.name
    bar = tqdm(total=len(spec.points) * len(spec.seeds) * len(spec.modes), unit="run")

    def progress(record: Mapping[str, Any], finished: int, total: int) -> None:
        bar.n = finished
        bar.set_postfix_str(f"{record['mode']} seed {record['seed']}: {record['status']}")
        bar.refresh()

    try:
        result = run_sweep(
            spec,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            progress=progress,
        )
    except SweepError as err:
        bar.close()
        print(f"rhc-harness sweep: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted; finished runs are kept in {out}; continue with --resume")
        return 130
    bar.close()
    if not args.no_plots:
        from harness.sweep_plots import write_sweep_plots

        write_sweep_plots(out)
    print(
        f"{result.finished} runs done, {result.skipped} already there, {result.failed} not ok, "
        f"{result.pending} pending; {result.throughput:.3g} runs/s; summary {result.summary}"
    )
    if result.pending:
        print(f"sweep incomplete ({result.interruption}); continue with --resume")
        return 1
    return 0
