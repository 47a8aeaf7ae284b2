"""Monte Carlo sweeps, executed: many closed-loop runs over seeds, parameters and modes.

The sweep file format (the ``[sweep]`` table, grids, random draws, dotted field paths, run
ids) is :mod:`harness.sweeps.spec`; the on-disk records are :mod:`harness.sweeps.records`.
This module runs the tasks: in this process, on local worker processes or on a dask cluster,
and resumes an interrupted sweep.

Every run (one parameter point, one seed, one mode) has a stable id derived from those three.
Its result is written atomically to ``<out>/runs/<id>.json`` the moment it arrives, so an
interrupted sweep (Ctrl-C, a killed worker, a lost cluster) keeps everything finished and
``resume=True`` runs only what is missing. A run that raises, or whose plant or controller
fails, is recorded with ``status`` ``"error"`` / ``"failed"`` and its cause; the sweep goes on.
At the end ``<out>/summary.csv`` has one row per run.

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
from harness.experiment import build_setup, robustness_certificate, run_mode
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


def _certificate_radius(scenario: Any) -> float:
    """The chapter-3 radius ``r`` of ``B_r`` when the scenario has ``[robustness]``, else nan."""
    if scenario.robustness is None:
        return math.nan
    key = digest(scenario.resolved())
    if key not in _RADIUS_CACHE:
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
    if not history_free(scenario):
        return build_setup(scenario)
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
        plugins.restore(plugin_state)  # a worker allows and registers what the parent did
        scenario = parse_scenario(task.scenario, source=f"sweep run {task.run_id}")
        log = run_mode(cached_setup(scenario), task.mode, task.seed)
        metrics = core_metrics(log, scenario.controller.period)
        radius = _certificate_radius(scenario)
        try:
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


def _prepare_folder(spec: SweepSpec, out_dir: Path, resume: bool) -> None:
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


def _worker_init(parent_pid: int) -> None:
    """Pool worker initializer: Ctrl-C is the parent's to handle (it cancels and exits), and
    the worker exits by itself once its parent is gone (killed with ``kill -9``, say), so no
    worker outlives the sweep (the pool's queues then lose their last writer, and
    multiprocessing's resource tracker exits too)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    watcher = threading.Thread(
        target=_exit_when_orphaned, args=(parent_pid,), name="rhc-parent-watch", daemon=True
    )
    watcher.start()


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


def _worker_plugins(spec: SweepSpec) -> PluginState | None:
    """What this process allowed and registered (:func:`harness.plugins.snapshot`), for the
    workers, or None when there is nothing; refused when it cannot travel to them."""
    try:
        state = plugins.snapshot()
    except plugins.PluginError as err:
        raise SweepError(f"{spec.source}: {err}; or run with --workers 0") from None
    return None if state.empty else state


def _iter_local(
    tasks: Sequence[RunTask], workers: int, out_dir: str, state: PluginState | None
) -> Any:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    pool = cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),)
    )
    try:
        with single_threaded_children():  # spawn-context workers start during submit
            futures = {pool.submit(execute_run, task, out_dir, state): task for task in tasks}
        for fut in cf.as_completed(futures):
            yield fut.result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _iter_dask(
    tasks: Sequence[RunTask], scheduler: Any, out_dir: str, state: PluginState | None
) -> Any:
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        futures = [
            client.submit(
                execute_run, task, out_dir, state, key=f"rhc-run-{task.run_id}", pure=False
            )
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
    started = time.perf_counter()
    out = Path(out_dir)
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
        stream = _iter_dask(todo, scheduler, str(out), _worker_plugins(spec))
    elif workers == 0:
        stream = (execute_run(t, str(out)) for t in todo)
    else:
        stream = _iter_local(todo, min(workers, len(todo)), str(out), _worker_plugins(spec))
    try:
        for record in stream:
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
