"""When this process may ``fork`` a child that goes on running Python.

A fork copies only the calling thread: a lock another thread holds (the logging module's, a
progress bar's, an event loop's) would stay held in the child forever. So the project forks
only where no other Python thread is alive, and only on Linux, where ``fork`` is the
platform's own process start (macOS's system libraries are not fork-safe). Everywhere else
its child processes are spawned. The rule has this one home: the run folder's figure drawing
(:mod:`harness.figure_writing`) and the sweeps' local workers (:mod:`harness.sweeps.run`)
both ask :func:`fork_is_safe`.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
import threading
from collections.abc import Iterator


def fork_is_safe() -> bool:
    """Whether a forked child may run Python: Linux, and no other thread alive here."""
    return sys.platform == "linux" and hasattr(os, "fork") and threading.active_count() == 1


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Within the block, this process's objects sit in the collector's permanent generation
    (``gc.freeze``), so a long-lived child forked inside it never walks them in a full
    collection: it neither spends the time nor writes to (and so copies) the pages of a
    parent's heap it only reads, as Python's ``gc`` documentation advises for ``fork``
    without ``exec``. Here they are handed back to the collector when the block ends."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
