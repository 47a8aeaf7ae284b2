"""PNG files of a run folder's figures, drawn on two cores where the machine has them.

Drawing is most of a run folder's cost (the MuJoCo rover's comparison: 14 figures, 3.5 s of
3.9 s; matplotlib draws each twice, once for its constrained layout) and it is single-threaded
work on figures that are already built. On Linux with more than one CPU, and no other Python
thread alive, :func:`save_figures` forks a child that draws every second figure while this
process draws the rest: the child has the figures already in memory (no pickling: the
rover's figures pickle to 61 MB), and the PNG bytes are the ones this process would write.
The child reports a failure (its file name and cause) through a pipe and exits with
``os._exit``; the parent raises it as a failed ``savefig`` here would be raised (an
``OSError`` for the disk, ``KeyboardInterrupt`` for Ctrl-C, a ``RuntimeError`` naming any
other exception), so the caller's error handling (one message naming the file, no half
folder) is the same.
Anywhere else the figures are drawn in this process, one after the other.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from harness.forking import fork_is_safe

FORK_MIN_FIGURES = 4
"""Fewer figures than this are drawn here (a fork costs a few milliseconds)."""

# How a child's failure is raised here: as the OSError a savefig here would raise, as Ctrl-C,
# or as a RuntimeError naming the original exception's type (a bug, not the disk)
_OS, _INTERRUPT, _OTHER = "os", "interrupt", "other"


def can_fork() -> bool:
    """Whether a child may draw figures: a fork is safe here (:func:`fork_is_safe`: Linux,
    no other thread) and this process has more than one CPU."""
    if not fork_is_safe():
        return False
    try:
        return len(os.sched_getaffinity(0)) > 1
    except OSError:
        return False


def save_figures(
    figures: Mapping[str, Any],
    folder: Path,
    dpi: int,
    writing: Callable[[str], str],
    meanwhile: Callable[[], None] | None = None,
) -> None:
    """Write every figure ``name -> matplotlib Figure`` as ``folder/<name>.png`` at ``dpi``,
    and call ``meanwhile()`` (the folder's other files) in this process while a child draws.

    ``writing(file_name)`` is called with each file name before this process writes it (the
    caller's record of the file being written, for its error message); a file the child
    failed to write is passed to it before the error is raised.

    Raises:
        OSError: a figure could not be written (here, or in the child's disk error).
        KeyboardInterrupt: Ctrl-C, here or in the child.
        RuntimeError: any other exception of the child (its type and message in the text);
            here, whatever a ``savefig`` or ``meanwhile`` raises, after the child has ended.
    """
    items = list(figures.items())
    if len(items) < FORK_MIN_FIGURES or not can_fork():
        if meanwhile is not None:
            meanwhile()
        for name, fig in items:
            fig.savefig(folder / writing(f"{name}.png"), dpi=dpi, format="png")
        return
    theirs, mine = items[1::2], items[0::2]
    read_end, write_end = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: draw its share, report, exit without the parent's cleanup
        os.close(read_end)
        code, current = 0, ""
        try:
            for name, fig in theirs:
                current = f"{name}.png"
                fig.savefig(folder / current, dpi=dpi, format="png")
        except BaseException as err:  # every failure is reported, none escapes the child
            os.write(write_end, f"{current}\n{_failure(err)}".encode())
            code = 1
        finally:
            os.close(write_end)
            os._exit(code)
    os.close(write_end)
    try:
        if meanwhile is not None:
            meanwhile()
        for name, fig in mine:
            fig.savefig(folder / writing(f"{name}.png"), dpi=dpi, format="png")
    finally:
        with os.fdopen(read_end, "rb") as pipe:
            report = pipe.read().decode(errors="replace")
        _, status = os.waitpid(pid, 0)
    if report or status != 0:
        name, kind, number, cause = (report.split("\n", 3) + ["", "", ""])[:4]
        writing(name or "(a figure drawn in the child process)")
        if kind == _INTERRUPT:
            raise KeyboardInterrupt
        if kind == _OTHER:
            raise RuntimeError(f"{cause} (drawing {name})")
        if number:
            raise OSError(int(number), cause)
        raise OSError(cause or f"the figure process ended with status {status}")


def _failure(err: BaseException) -> str:
    """``"<kind>\\n<errno>\\n<message>"`` of the child's exception (errno empty where it has
    none), for :func:`save_figures` to raise."""
    if isinstance(err, OSError):  # raised again as OSError(errno, strerror) where it has one
        if err.errno is not None:
            return f"{_OS}\n{err.errno}\n{err.strerror}"
        return f"{_OS}\n\n{err}"
    if isinstance(err, KeyboardInterrupt):
        return f"{_INTERRUPT}\n\n"
    return f"{_OTHER}\n\n{type(err).__name__}: {err}"
