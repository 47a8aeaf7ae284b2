"""The frame loop of a video: frames rendered in this process or in worker processes, encoded
here in frame order.

With ``procs > 1`` each worker (``spawn`` start method, so it owns a fresh OpenGL context of the
backend this process selected) builds the same view from the same tracks and settings and
renders the frames it is handed into slots of one shared-memory ring; this process hands out
frame indices in order, encodes each finished frame straight from its slot and then reuses the
slot for a later frame. Nothing but indices crosses the pipes per frame. A frame depends only on
its simulated time, so which process draws it does not change a pixel (tested).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import queue
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.shared_memory import SharedMemory
from typing import Any, Protocol

import numpy as np

from harness.video import render
from harness.video.compose import Scene, Track, VideoSettings, build_view, composed_size, uses_gl

FRAMES_PER_PROC = 60
"""A worker is started per this many frames at most (its start costs about a second)."""

_POLL_S = 0.5
"""How often the parent checks that its workers are alive while it waits, s."""


class FrameSink(Protocol):
    """Takes the frames in order (a :class:`harness.video.encode.VideoWriter`)."""

    def write(self, frame: np.ndarray) -> None:
        """Consume one RGB frame (it may be overwritten once this returns)."""
        ...

    def __enter__(self) -> FrameSink: ...

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None: ...


def available_cpus() -> int:
    """CPUs this process may run on (its affinity set where the OS reports one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_render_procs(n_frames: int, gl: bool = True) -> int:
    """Render processes for a video of ``n_frames``: one per CPU, at most one per
    :data:`FRAMES_PER_PROC` frames; 1 for a view drawn without OpenGL (cheaper than a
    worker's start)."""
    if not gl:
        return 1
    return max(1, min(available_cpus(), n_frames // FRAMES_PER_PROC))


def render_frames(
    scene: Scene,
    tracks: Sequence[Track],
    settings: VideoSettings,
    times: np.ndarray,
    open_sink: Callable[[tuple[int, int]], FrameSink],
    procs: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[float, int]:
    """Render the frames at ``times`` (s) and write them in order into ``open_sink(size)``.

    Args:
        scene, tracks, settings: What :func:`harness.video.compose.build_view` builds from.
        times: ``(n,)`` simulated times of the frames, s.
        open_sink: ``(width, height) -> sink``, used as a context manager (a
            ``VideoWriter``; an exception inside discards its file).
        procs: Render processes (1: this process, no workers).
        progress: ``progress(frames_done, n)`` after each frame is written.

    Returns:
        ``(render_s, procs)``: wall seconds spent rendering, the sink's time excluded (see
        ``VideoResult.render_s``), and the processes that rendered (1 where ``scene`` does not
        pickle, e.g. a closure: it is rendered here).

    Raises:
        harness.video.render.RendererUnavailable: no offscreen GL backend (nothing written).
        RuntimeError: a worker failed (its error message) or died (its exit code).
    """
    if procs > 1 and not _picklable(scene):
        procs = 1  # a scene builder that is not plain data (a closure) renders here
    procs = max(1, min(procs, times.size))
    if procs == 1:
        return _render_here(scene, tracks, settings, times, open_sink, progress), 1
    return _render_in_workers(scene, tracks, settings, times, open_sink, procs, progress), procs


def _picklable(obj: object) -> bool:
    try:
        pickle.dumps(obj)
    except Exception:  # any pickling failure means: not shippable to a worker
        return False
    return True


def _render_here(
    scene: Scene,
    tracks: Sequence[Track],
    settings: VideoSettings,
    times: np.ndarray,
    open_sink: Callable[[tuple[int, int]], FrameSink],
    progress: Callable[[int, int], None] | None,
) -> float:
    view = build_view(scene, tracks, settings)
    render_s = 0.0
    try:
        with open_sink(view.frame_size) as sink:
            for i, at in enumerate(times):
                start = time.perf_counter()
                frame = view.frame(float(at))
                render_s += time.perf_counter() - start
                sink.write(frame)
                if progress is not None:
                    progress(i + 1, times.size)
    finally:
        view.close()
    return render_s


def _render_in_workers(
    scene: Scene,
    tracks: Sequence[Track],
    settings: VideoSettings,
    times: np.ndarray,
    open_sink: Callable[[tuple[int, int]], FrameSink],
    procs: int,
    progress: Callable[[int, int], None] | None,
) -> float:
    start = time.perf_counter()
    backend = render.select_backend() if uses_gl(scene) else None
    width, height = composed_size(len(tracks), settings)
    n = times.size
    n_slots = min(n, 2 * procs + 2)
    shape = (n_slots, height, width, 3)
    shm = SharedMemory(create=True, size=int(np.prod(shape)))
    slots: np.ndarray = np.ndarray(shape, dtype=np.uint8, buffer=shm.buf)
    ctx = multiprocessing.get_context("spawn")
    tasks: Any = ctx.Queue()
    results: Any = ctx.Queue()
    workers = [
        ctx.Process(
            target=_worker,
            args=(scene, list(tracks), settings, backend, shm.name, shape, tasks, results),
            name=f"video-render-{k}",
            daemon=True,
        )
        for k in range(procs)
    ]
    encode_s = 0.0
    started: list[Any] = []
    try:
        with _without_the_cli_as_main():
            for w in workers:
                w.start()
                started.append(w)
        next_task = 0
        for slot in range(n_slots):
            tasks.put((next_task, slot, float(times[next_task])))
            next_task += 1
        done: dict[int, int] = {}
        written = 0
        with open_sink((width, height)) as sink:
            while written < n:
                try:
                    msg = results.get(timeout=_POLL_S)
                except queue.Empty:
                    _check_alive(workers)
                    continue
                if msg[0] == "error":
                    _, kind, text = msg
                    if kind == "RendererUnavailable":
                        raise render.RendererUnavailable(text)
                    raise RuntimeError(f"video render worker failed: {kind}: {text}")
                _, index, slot = msg
                done[index] = slot
                while written in done:
                    slot = done.pop(written)
                    t_sink = time.perf_counter()
                    sink.write(slots[slot])
                    encode_s += time.perf_counter() - t_sink
                    written += 1
                    if next_task < n:
                        tasks.put((next_task, slot, float(times[next_task])))
                        next_task += 1
                    if progress is not None:
                        progress(written, n)
    finally:
        for _ in started:
            tasks.put(None)
        for w in started:
            w.join(timeout=10.0)
            if w.is_alive():
                w.terminate()
                w.join()
        del slots
        shm.close()
        shm.unlink()
    return time.perf_counter() - start - encode_s


@contextlib.contextmanager
def _without_the_cli_as_main() -> Iterator[None]:
    """While render processes start: keep ``spawn`` from running the ``rhc-harness`` launcher
    script again as each child's ``__main__``.

    A spawned child first imports its parent's main module from ``__main__.__file__``; started
    from the command line, a render worker so imported the whole CLI (0.86 s of CPU) on top of
    the 0.51 s of modules it renders with. The launcher (``from harness.cli import main`` and a
    ``__name__`` guard) defines nothing a worker's arguments can refer to, so its file is hidden
    while the workers start. Any other main module (a user's script, whose functions a pickled
    scene may name) is left alone; ``python -m harness`` is never re-imported by ``spawn``.
    """
    main = sys.modules.get("__main__")
    cli = sys.modules.get("harness.cli")
    launcher = (
        main is not None
        and cli is not None
        and getattr(main, "__spec__", None) is None
        and "__file__" in vars(main)
        and getattr(main, "main", None) is getattr(cli, "main", object())
    )
    if not launcher:
        yield
        return
    path = vars(main).pop("__file__")
    try:
        yield
    finally:
        main.__file__ = path


def _check_alive(workers: Sequence[Any]) -> None:
    for w in workers:
        if w.exitcode is not None:
            raise RuntimeError(
                f"video render worker {w.name} exited with code {w.exitcode} before the video "
                "was complete"
            )


def _worker(
    scene: Scene,
    tracks: list[Track],
    settings: VideoSettings,
    backend: str | None,
    shm_name: str,
    shape: tuple[int, int, int, int],
    tasks: Any,
    results: Any,
) -> None:
    """A render process: build the view once, then render ``(index, slot, time)`` tasks into
    the shared ring until ``None`` arrives."""
    # a spawned child shares its parent's resource tracker, so attaching registers nothing
    # new and the segment is unlinked once, by the parent
    shm = SharedMemory(name=shm_name)
    slots: np.ndarray = np.ndarray(shape, dtype=np.uint8, buffer=shm.buf)
    view = None
    try:
        if backend is not None:
            render.adopt_backend(backend)
        view = build_view(scene, tracks, settings)
        while (task := tasks.get()) is not None:
            index, slot, at = task
            view.frame(at, out=slots[slot])
            results.put(("done", index, slot))
    except BaseException as err:  # reported to the parent, which raises it
        results.put(("error", type(err).__name__, str(err)))
    finally:
        if view is not None:
            view.close()
        del slots
        shm.close()
