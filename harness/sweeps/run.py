"""Monte Carlo sweeps, executed: many closed-loop runs over seeds, parameters and modes.

The sweep file format (the ``[sweep]`` table, grids, random draws, dotted field paths, run
ids) is :mod:`harness.sweeps.spec`; the on-disk records are :mod:`harness.sweeps.records`.
This module runs the tasks: in this process, on local worker processes or on a dask cluster,
and resumes an interrupted sweep.

Every run (one parameter point, one seed, one mode) has a stable id derived from those three.
Its result is written atomically to ``<out>/runs/<id>.json`` the moment it is finished, by the
process that ran it (the parent writes only for dask workers that do not see the folder), so
an interrupted sweep (Ctrl-C, a killed worker, a lost cluster) keeps everything finished and
``resume=True`` runs only what is missing. A run that raises, or whose plant or controller
fails, is recorded with ``status`` ``"error"`` / ``"failed"`` and its cause; the sweep goes on.
At the end ``<out>/summary.csv`` has one row per run.

Workers get batches of runs (:func:`batches`: runs of one setup together, at most
:data:`BATCH_RUNS`, smaller towards the end); a batch restores the plugin state once, parses
each distinct scenario once and sets up each (model, OCP, solver) once per worker
(:func:`cached_setup`), and the parent only collects the records. :class:`LocalPool` keeps
started local workers for several sweeps.

Output safety: the folder is checked before any run starts (not a file, not under a file, not
a non-empty folder of something else, writable); temporaries of a killed process are removed;
an error while writing a record or the summary (disk full) stops the sweep with one
:class:`~harness.artifacts.OutputError` naming the file, every record already on disk kept.
Local workers exit by themselves when the parent process dies (:func:`_worker_init`).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import math
import os
import secrets
import signal
import socket
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from harness import plugins
from harness.artifacts import OutputError, OutputRefused, error_cause, tool_folder_kind
from harness.experiment import (
    build_setup,
    robustness_certificate,
    run_mode,
    tracking_run_metrics,
)
from harness.forking import fork_is_safe, frozen_heap
from harness.metrics import summarize
from harness.plugins import PluginState
from harness.scenario import parse_scenario
from harness.sweeps.records import (
    RECORD_FORMAT,
    clean_stale_temps,
    load_records,
    write_json_atomic,
    write_summary,
)
from harness.sweeps.spec import RunTask, SweepError, SweepSpec, canonical, digest, load_sweep

Progress = Callable[[Mapping[str, Any], int, int], None]
"""``progress(record, finished, total)`` after each run's record is on disk."""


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
    g = log.extra.get("g")
    if g is not None and np.size(g):
        g = np.asarray(g, dtype=float)
        out["g_max"] = float(np.max(np.linalg.norm(g.reshape(len(g), -1), axis=1)))
    else:
        out["g_max"] = math.nan
    out["bh"] = out["g_max"] * period
    return out


_RADIUS_CACHE: dict[str, float] = {}
"""Certificate radius per resolved scenario, kept per worker process (seeds share it)."""


def _certificate_radius(scenario: Any, keys: tuple[str, str] | None = None) -> float:
    """The chapter-3 radius ``r`` of ``B_r`` when the scenario has ``[robustness]``, else nan.

    ``keys``: the scenario's and its setup's digests when the caller has them (else computed).
    """
    if scenario.robustness is None:
        return math.nan
    key = digest(scenario.resolved()) if keys is None else keys[0]
    if key not in _RADIUS_CACHE:
        cert = robustness_certificate(cached_setup(scenario, None if keys is None else keys[1]))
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


def cached_setup(scenario: Any, key: str | None = None) -> Any:
    """``harness.experiment.build_setup(scenario)``, built once per worker thread and setup.

    The key is the digest of the resolved scenario's ``model``, ``ocp`` and ``solver``
    sections (what ``build_setup`` reads), so the seeds, modes and plant or disturbance
    variations of a sweep share one setup (the terminal ingredients, spline matrices and
    costate maps take 0.1-0.5 s; a 2 s run about 0.05 s). The returned setup carries
    ``scenario`` itself. Solvers that are not :func:`history_free` are built fresh.
    Per thread, because a solver's workspace is not safe to share between threads.
    ``key``: that digest when the caller has it (:func:`setup_key` of the task).
    """
    if not history_free(scenario):
        return build_setup(scenario)
    if key is None:
        resolved = scenario.resolved()
        key = digest({name: resolved[name] for name in _SETUP_SECTIONS})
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


def execute_run(
    task: RunTask, out_dir: str | None = None, plugin_state: PluginState | None = None
) -> dict[str, Any]:
    """Run one task and return its record; never raises for a failing run.

    ``status`` is ``"ok"``, ``"failed"`` (the plant failed, or the controller by the failure
    policy of ``docs/architecture.md``; ``cause`` says why) or ``"error"``
    (an exception; ``cause`` is its message, ``traceback`` the last frames).
    """
    return _run_record(task, out_dir, {}, _restore(plugin_state))


def _parsed(task: RunTask, cache: dict[Any, Any]) -> tuple[Any, tuple[str, str]]:
    """``parse_scenario(task.scenario)`` parsed once per distinct scenario in ``cache``, and
    the digests of the scenario and of its setup (:func:`setup_key`).

    The seeds and modes of one parameter point share their resolved scenario (one object,
    also after pickling a batch), and parsing (validation, registry look-ups) costs about as
    much as a short run. Only successful parses are kept, so each failing run reports its own
    ``sweep run <id>`` source; a kept scenario is handed out with the task's source.
    """
    source = f"sweep run {task.run_id}"
    same = cache.get(id(task.scenario))  # (the dict itself, its entry): kept alive here
    if same is not None and same[0] is task.scenario:
        entry = same[1]
    else:
        key = digest(task.scenario)
        entry = cache.get(key)
        if entry is None:
            scenario = parse_scenario(task.scenario, source=source)
            entry = cache[key] = (scenario, (key, setup_key(task)))
        cache[id(task.scenario)] = (task.scenario, entry)
    scenario, keys = entry
    if scenario.source != source:
        scenario = replace(scenario, source=source)
    return scenario, keys


def _restore(plugin_state: PluginState | None) -> Exception | None:
    """Allow and register in this process what the parent did (:func:`harness.plugins.restore`);
    the exception when that fails (each run then records it as its error)."""
    try:
        plugins.restore(plugin_state)
    except Exception as exc:
        return exc
    return None


def _run_record(
    task: RunTask,
    out_dir: str | None,
    parsed: dict[str, Any],
    setup_error: Exception | None = None,
) -> dict[str, Any]:
    """:func:`execute_run` after the plugin restore (``setup_error``: how it failed), parsing
    through the cache ``parsed`` (:func:`_parsed`)."""
    started = time.perf_counter()
    record: dict[str, Any] = {
        "format": RECORD_FORMAT,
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
        if setup_error is not None:
            raise setup_error
        scenario, keys = _parsed(task, parsed)
        setup = cached_setup(scenario, keys[1])
        log = run_mode(setup, task.mode, task.seed)
        metrics = core_metrics(log, scenario.controller.period)
        radius = _certificate_radius(scenario, keys)
        try:
            q, r = scenario.ocp.Q_array, scenario.ocp.R_array
            extra = summarize(log, q, r, r=None if math.isnan(radius) else radius)
            metrics = {**extra, **metrics, **(tracking_run_metrics(scenario, log, setup.ocp) or {})}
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
            try:
                log.save_npz(tmp)
                os.replace(tmp, logs / f"{task.run_id}.npz")
            finally:
                tmp.unlink(missing_ok=True)
    except Exception as exc:
        record["status"] = "error"
        record["cause"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = "".join(traceback.format_exception(exc, limit=-6))
    record["wall_time"] = time.perf_counter() - started
    return record


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


Done = tuple[dict[str, Any], bool]
"""What running one task gives back: its record, and whether it is already on disk."""


def iter_batch(
    tasks: Sequence[RunTask],
    out_dir: str | None,
    plugin_state: PluginState | None = None,
    write: bool = True,
) -> Iterator[Done]:
    """Run ``tasks`` in order in this process, yielding ``(record, written)`` after each.

    The plugin state is restored once, each distinct scenario parsed once (:func:`_parsed`)
    and each (model, OCP, solver) set up once (:func:`cached_setup`). With ``write`` (and an
    ``out_dir``) each record is written atomically to ``<out_dir>/runs/<id>.json`` before it is
    yielded, so the caller only collects; an :class:`~harness.artifacts.OutputError` (disk
    full) stops the batch with the records before it on disk.
    """
    setup_error = _restore(plugin_state)
    parsed: dict[str, Any] = {}
    runs = None if out_dir is None or not write else Path(out_dir) / "runs"
    for task in tasks:
        record = _run_record(task, out_dir, parsed, setup_error)
        if runs is not None:
            write_json_atomic(runs / f"{record['run_id']}.json", record)
        yield record, runs is not None


def execute_batch(
    tasks: Sequence[RunTask],
    out_dir: str | None,
    plugin_state: PluginState | None = None,
    session: str | None = None,
) -> list[Done]:
    """A worker's task: :func:`iter_batch` over ``tasks``, as a list.

    The records are written here when this process sees the sweep folder of this very call
    (``session`` is :func:`run_sweep`'s token in ``manifest.json``: always true for local
    workers, and for dask workers sharing the folder); otherwise they come back unwritten and
    the parent writes them (a cluster on other machines).
    """
    write = out_dir is not None and (session is None or _sees_session(Path(out_dir), session))
    return list(iter_batch(tasks, out_dir, plugin_state, write))


def _sees_session(out_dir: Path, session: str) -> bool:
    """Whether ``out_dir/manifest.json`` here is the one the parent wrote with ``session``."""
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and manifest.get("session") == session


BATCH_RUNS = 8
"""Most runs per task handed to a worker: each task pays one round trip and one plugin
restore, so batches amortise them."""
DASK_BATCH_RUNS = 32
"""The same bound on a dask cluster, whose round trip per task (scheduler, transfer, the
worker's bookkeeping) costs about 10 ms of CPU against 1 ms for a local pool: a 200-run ODE
sweep on 2 workers in 8 tasks instead of 31 cost the scheduler's process 0.13-0.17 s of CPU
instead of 0.23-0.25 s (``docs/performance.md``). A worker that does not see the sweep folder
hands its records over per batch, so an interrupted sweep loses at most a batch per worker
there."""
BATCH_SHARE = 2
"""Guided batch sizes: a batch takes at most ``1 / (BATCH_SHARE * workers)`` of the runs not
yet handed out, so the sweep's last batches are single runs and the workers finish together
(uniform batches of four left one of two workers idle for a whole batch of a 60-run rover
sweep, 10 % of its wall time)."""


def setup_key(task: RunTask) -> str:
    """Digest of the task's ``model``, ``ocp`` and ``solver`` sections (:func:`cached_setup`)."""
    return digest({name: task.scenario.get(name) for name in _SETUP_SECTIONS})


def batches(
    tasks: Sequence[RunTask], workers: int, max_runs: int = BATCH_RUNS
) -> list[list[RunTask]]:
    """``tasks`` cut into batches for ``workers`` workers, in the order they are handed out.

    Tasks that share a setup (:func:`setup_key`) are kept together (stable order within), so a
    worker builds few setups; a batch has at most ``max_runs`` runs and never more than
    ``ceil(left / (BATCH_SHARE * workers))`` of the ``left`` runs not yet in a batch
    (guided self-scheduling: large batches first, single runs at the end).
    """
    groups: dict[str, list[RunTask]] = {}
    for task in tasks:
        groups.setdefault(setup_key(task), []).append(task)
    share = BATCH_SHARE * max(workers, 1)
    left = len(tasks)
    out: list[list[RunTask]] = []
    for group in groups.values():
        start = 0
        while start < len(group):
            size = max(1, min(max_runs, math.ceil(left / share), len(group) - start))
            out.append(group[start : start + size])
            start += size
            left -= size
    return out


# --------------------------------------------------------------------------------------------
# storage
# --------------------------------------------------------------------------------------------


def _check_out(out_dir: Path) -> None:
    """Refuse a sweep folder that is a file, lies under a file or holds something else, and
    create it (OutputRefused / OutputError, before any run starts)."""
    ancestor = out_dir
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if ancestor.exists() and not ancestor.is_dir():
        what = "is an existing file" if ancestor == out_dir else f"lies under the file {ancestor}"
        raise OutputRefused(f"sweep folder {out_dir} {what}, not a folder")
    if out_dir.is_dir() and tool_folder_kind(out_dir) != "sweep" and any(out_dir.iterdir()):
        kind = tool_folder_kind(out_dir)
        held = "a run folder" if kind == "run" else "files that are not a sweep's"
        raise OutputRefused(
            f"sweep folder {out_dir} holds {held}; choose another --out (an empty or new folder)"
        )
    try:
        (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"cannot write sweep folder {out_dir}: {error_cause(err)}") from None


def _prepare_folder(spec: SweepSpec, out_dir: Path, resume: bool, session: str) -> None:
    _check_out(out_dir)
    clean_stale_temps(out_dir)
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
    write_json_atomic(
        manifest,
        {
            "format": RECORD_FORMAT,
            "name": spec.name,
            "source": spec.source,
            "fingerprint": spec.fingerprint,
            "base": canonical(spec.base),
            "seeds": list(spec.seeds),
            "modes": list(spec.modes),
            "points": [canonical(dict(p)) for p in spec.points],
            "session": session,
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


PARENT_POLL_S = 0.5
"""How often (s) a local worker checks that the process that started it is still alive."""


def _worker_init(parent_pid: int, started: Any = None, one_thread: bool = False) -> None:
    """Pool worker initializer: Ctrl-C is the parent's to handle (it cancels and exits), and
    the worker exits by itself once its parent is gone (killed with ``kill -9``, say), so no
    worker outlives the sweep (the pool's queues then lose their last writer, and
    multiprocessing's resource tracker exits too). A spawned worker's unpickling of this
    function has imported the sweep's modules; a forked one has the parent's, and with
    ``one_thread`` its math libraries' thread pools are set to one thread here
    (:func:`_one_thread_each`). A :class:`LocalPool`'s worker (``started``: its barrier) also
    imports every built-in plant's module before it passes the barrier (:func:`import_plants`).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if one_thread:
        _one_thread_each()
    watcher = threading.Thread(
        target=_exit_when_orphaned, args=(parent_pid,), name="rhc-parent-watch", daemon=True
    )
    watcher.start()
    if started is not None:
        import_plants()
        with contextlib.suppress(threading.BrokenBarrierError):
            started.wait(timeout=POOL_START_TIMEOUT_S)


def import_plants() -> None:
    """Import every built-in plant's module, with its physics engine (those not installed
    are skipped): a started pool's first sweep would otherwise pay MuJoCo's and
    ``dm_control``'s imports in each worker (0.2 s of CPU, a seventh of a 60-run rover sweep
    on two workers) that the parent has long paid."""
    import importlib

    from harness.plants import PLANTS

    for module in PLANTS.values():
        with contextlib.suppress(ImportError):
            importlib.import_module(module)


def _exit_when_orphaned(parent_pid: int) -> None:
    """Poll ``os.getppid()``; a changed parent (the child was re-parented) ends the process."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(1)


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


def _one_thread_each() -> None:
    """In a forked worker: the math libraries already loaded (OpenBLAS, OpenMP) run one
    thread each, as :func:`single_threaded_children` makes a spawned worker's (a fork
    inherits the libraries as loaded, so the variables have no effect there)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def _worker_plugins(spec: SweepSpec) -> PluginState | None:
    """What this process allowed and registered (:func:`harness.plugins.snapshot`), for the
    workers, or None when there is nothing; refused when it cannot travel to them."""
    try:
        state = plugins.snapshot()
    except plugins.PluginError as err:
        raise SweepError(f"{spec.source}: {err}; or run with --workers 0") from None
    return None if state.empty else state


POOL_START_TIMEOUT_S = 120.0
"""How long (s) a :class:`LocalPool` waits for all its workers to start."""


START_METHODS = ("auto", "spawn")
"""How local workers start: ``"auto"`` forks them where that is safe
(:func:`harness.forking.fork_is_safe`: Linux, no other thread alive in this process) and
spawns them elsewhere; ``"spawn"`` always spawns them (a fresh interpreter each, nothing of
this process's state: for a plugin that holds a GPU or other device context, say).

A forked worker starts in about 30 ms with every module this process has imported, where a
spawned one pays an interpreter and the imports, about 0.7-1 s of CPU: on the 2-core machine
the bench's 200-run ODE sweep with 2 workers took 1.78-2.05 s forked against 2.51-2.86 s
spawned (3.0-3.6 s in process; ``docs/performance.md``). The records are the same either way."""


def resolve_start_method(start_method: str) -> str:
    """The multiprocessing start method for ``start_method`` (:data:`START_METHODS`)."""
    if start_method not in START_METHODS:
        raise ValueError(f"start_method must be one of {START_METHODS}, got {start_method!r}")
    return "fork" if start_method == "auto" and fork_is_safe() else "spawn"


def _forking(method: str) -> contextlib.AbstractContextManager[None]:
    """Where workers started by ``method`` are forked: the parent's heap frozen for them
    (:func:`harness.forking.frozen_heap`); nothing for spawned ones."""
    return frozen_heap() if method == "fork" else contextlib.nullcontext()


def _worker_pool(workers: int, method: str, barrier: bool = False) -> cf.ProcessPoolExecutor:
    """``workers`` local worker processes (:func:`_worker_init`) started by ``method``
    (``"fork"`` or ``"spawn"``, from :func:`resolve_start_method`); with ``barrier`` each
    imports the plants and waits for the others before it takes work (a :class:`LocalPool`)."""
    import multiprocessing as mp

    ctx = mp.get_context(method)
    started = ctx.Barrier(workers) if barrier else None
    # a forked worker's libraries are limited to one thread unless the user set a count
    one_thread = method == "fork" and not any(name in os.environ for name in WORKER_THREAD_ENV)
    return cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_worker_init,
        initargs=(os.getpid(), started, one_thread),
    )


class LocalPool:
    """Local worker processes kept for several sweeps: pass it as ``scheduler``.

    ``with LocalPool(2) as pool: run_sweep(a, out_a, scheduler=pool); run_sweep(b, ...)``.
    The workers are started (forked or spawned as ``start_method`` says, :data:`START_METHODS`;
    every one of them with the sweep's modules and the built-in plants' physics engines
    imported) when the pool is made, so no sweep pays that start-up (about 1.2 s of CPU per
    spawned worker); they keep their setups (:func:`cached_setup`) between sweeps. They have
    the same guarantees as a sweep's own workers: single-threaded math libraries, Ctrl-C left
    to this process, and they exit when it dies. An interrupted sweep cancels its own pending
    batches only.
    """

    def __init__(self, workers: int, start_method: str = "auto") -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"LocalPool needs an int >= 1 of workers, got {workers!r}")
        self.workers = workers
        self.start_method = resolve_start_method(start_method)
        """How the workers were started: ``"fork"`` or ``"spawn"``."""
        self._executor = _worker_pool(workers, self.start_method, barrier=True)
        with single_threaded_children(), _forking(self.start_method):
            pings = [self._executor.submit(os.getpid) for _ in range(workers)]
        cf.wait(pings, timeout=POOL_START_TIMEOUT_S)

    @property
    def pids(self) -> list[int]:
        """Process ids of the live workers."""
        processes = getattr(self._executor, "_processes", None) or {}
        return sorted(int(pid) for pid in processes)

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future[Any]:
        """``fn(*args)`` on a worker."""
        return self._executor.submit(fn, *args)

    def close(self) -> None:
        """Stop the workers (running batches finish, pending ones are dropped)."""
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _iter_local(
    tasks: Sequence[RunTask],
    workers: int | LocalPool,
    out_dir: str,
    state: PluginState | None,
    start_method: str = "auto",
) -> Iterator[Done]:
    """Batches (:func:`batches`) on ``workers`` processes started for them (forked or
    spawned as ``start_method`` says), or on a started :class:`LocalPool`, which write the
    records."""
    own = not isinstance(workers, LocalPool)
    method = resolve_start_method(start_method) if own else workers.start_method
    pool: Any = _worker_pool(workers, method) if isinstance(workers, int) else workers
    n = workers if isinstance(workers, int) else workers.workers
    futures: list[cf.Future[Any]] = []
    complete = False
    try:
        # a pool of its own starts its workers during the first submit; a started one forks none
        starting = _forking(method) if own else contextlib.nullcontext()
        with single_threaded_children(), starting:
            futures = [
                pool.submit(execute_batch, batch, out_dir, state) for batch in batches(tasks, n)
            ]
        for fut in cf.as_completed(futures):
            yield from fut.result()
        complete = True
    finally:
        if own:
            # forked workers exit in about 8 ms (no interpreter to finalise, against 0.23 s for
            # spawned ones): waited for after a complete sweep, the pool leaves no thread here,
            # so this process's next sweep may fork its workers too
            pool.shutdown(wait=complete and method == "fork", cancel_futures=True)
        else:
            for fut in futures:
                fut.cancel()


def _iter_dask(
    tasks: Sequence[RunTask],
    scheduler: Any,
    out_dir: str,
    state: PluginState | None,
    session: str,
) -> Iterator[Done]:
    """Batches on a dask cluster; workers that see the sweep folder write the records."""
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        todo = batches(tasks, n_workers, DASK_BATCH_RUNS)
        # one graph for all batches: the scheduler materialises and orders a graph per call
        futures = client.map(
            execute_batch,
            todo,
            [out_dir] * len(todo),
            [state] * len(todo),
            [session] * len(todo),
            key=[f"rhc-batch-{session}-{batch[0].run_id}-{len(batch)}" for batch in todo],
            pure=False,
        )
        try:  # the results come with the completions, gathered together (no round trip each)
            for _fut, done in as_completed(futures, with_results=True):
                yield from done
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
    start_method: str = "auto",
) -> SweepResult:
    """Run a sweep, writing each run's record to ``out_dir/runs/<id>.json`` as it finishes.

    Args:
        spec: A SweepSpec, or the path of a sweep file.
        out_dir: Sweep folder (created). An existing sweep folder is refused unless ``resume``.
        workers: Local worker processes, started for this sweep; ignored with a scheduler.
            ``workers = 0`` runs in this process (for debugging).
        scheduler: None for local processes; a started :class:`LocalPool`; a dask
            ``distributed.Client``, or the address of a dask scheduler (``"tcp://host:8786"``)
            whose workers can import this project.
        resume: Continue a sweep in ``out_dir``: finished runs are skipped, never repeated.
        progress: Called as ``progress(record, finished, total)`` after each record is written.
        start_method: How the local workers start (:data:`START_METHODS`): ``"auto"`` forks
            them where no other thread is alive on Linux, else spawns them; ``"spawn"``
            always spawns them.

    Returns:
        A SweepResult; ``pending > 0`` (with ``interruption``) if a worker died or the cluster
        went away: call again with ``resume=True``. ``KeyboardInterrupt`` propagates after the
        finished runs are on disk and the summary is written.

    Raises:
        OutputRefused: ``out_dir`` is a file, lies under one, or holds files of something
            other than a sweep (before any run).
        OutputError: ``out_dir`` cannot be created or written (before any run), or a record
            or the summary could not be written (the sweep stops; the records on disk stay).
        SweepError: The folder holds another sweep, or one without ``resume``.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_sweep(spec)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an int >= 0, got {workers!r}")
    resolve_start_method(start_method)  # refused before the folder is touched
    started = time.perf_counter()
    out = Path(out_dir)
    session = secrets.token_hex(8)
    _prepare_folder(spec, out, resume, session)
    tasks = spec.tasks()
    ids = [t.run_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise SweepError(f"{spec.source}: two runs of the sweep have the same parameters")
    done = load_records(out) if resume else {}
    todo = [t for t in tasks if t.run_id not in done]
    skipped = len(tasks) - len(todo)
    finished = 0
    interruption = ""
    stream: Iterator[Done]
    if not todo:
        stream = iter(())
    elif isinstance(scheduler, LocalPool):
        stream = _iter_local(todo, scheduler, str(out), _worker_plugins(spec))
    elif scheduler is not None:
        stream = _iter_dask(todo, scheduler, str(out), _worker_plugins(spec), session)
    elif workers == 0:
        stream = iter_batch(todo, str(out))
    else:
        stream = _iter_local(
            todo, min(workers, len(todo)), str(out), _worker_plugins(spec), start_method
        )
    try:
        for record, written in stream:
            if not written:  # a dask worker without the sweep folder
                write_json_atomic(out / "runs" / f"{record['run_id']}.json", record)
            finished += 1
            if progress is not None:
                progress(record, skipped + finished, len(tasks))
    except KeyboardInterrupt:
        if hasattr(stream, "close"):
            stream.close()
        write_summary(out, spec)
        raise
    except OutputError as err:  # a record could not be written: stop, keep what is on disk
        if hasattr(stream, "close"):
            stream.close()
        kept = len(load_records(out))
        raise OutputError(
            f"{err}; the sweep stopped with {kept} finished runs kept in {out}; "
            "free the space and continue with --resume"
        ) from None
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
