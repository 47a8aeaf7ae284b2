"""Progress of a video's rendering: a tqdm bar on a terminal, a few plain lines elsewhere.

On a TTY the bar shows frames done / total and updates in place. Written to a log file or a CI
console, carriage-return updates pile up into one unreadable line, so there a line
``<desc>: <done>/<total> frames (<percent> %)`` is printed each time another
:data:`LINE_STEP_PERCENT` of the frames is done (and at the end).
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

LINE_STEP_PERCENT = 10
"""Off a TTY, a progress line per this many percent of the frames."""


class FrameProgress:
    """``progress(done, total)`` callback reporting rendered frames on ``stream``.

    Args:
        desc: What is rendered (the line's or bar's label).
        stream: Where to report (default ``sys.stderr``).
        tty: Draw a tqdm bar (True) or plain lines (False); None: ``stream.isatty()``.
    """

    def __init__(self, desc: str, stream: TextIO | None = None, tty: bool | None = None) -> None:
        self.desc = desc
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty()) if tty is None else tty
        self._bar: Any = None
        self._next_line = 0  # the next percentage step at which a line is due

    def __call__(self, done: int, total: int) -> None:
        if self.tty:
            if self._bar is None:
                from tqdm import tqdm

                self._bar = tqdm(desc=self.desc, total=total, unit="frame", file=self.stream)
            self._bar.total = total
            self._bar.n = done
            self._bar.refresh()
            return
        percent = 100 * done // max(total, 1)
        if percent >= self._next_line or done == total:
            print(f"{self.desc}: {done}/{total} frames ({percent} %)", file=self.stream, flush=True)
            self._next_line = (percent // LINE_STEP_PERCENT + 1) * LINE_STEP_PERCENT

    def close(self) -> None:
        """Finish the bar (no-op for plain lines)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
