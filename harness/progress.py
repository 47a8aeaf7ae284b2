"""Progress of work that takes seconds: a tqdm bar on a terminal, a few plain lines elsewhere.

On a TTY the bar shows done / total and updates in place. Written to a log file or a CI console,
carriage-return updates pile up into one unreadable line, so there a line
``<desc>: <done>/<total> <unit> (<percent> %)[: <note>]`` is printed each time another
:data:`LINE_STEP_PERCENT` of the work is done (and at the end).
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

LINE_STEP_PERCENT = 10
"""Off a TTY, a progress line per this many percent of the work."""


class Progress:
    """``progress(done, total, note="")`` callback reporting on ``stream``.

    Args:
        desc: What is done (the line's or bar's label).
        unit: The unit counted, plural (``"frames"``, ``"runs"``).
        stream: Where to report (default ``sys.stderr``).
        tty: Draw a tqdm bar (True) or plain lines (False); None: ``stream.isatty()``.
    """

    def __init__(
        self, desc: str, unit: str, stream: TextIO | None = None, tty: bool | None = None
    ) -> None:
        self.desc = desc
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty()) if tty is None else tty
        self._bar: Any = None
        self._next_line = 0  # the next percentage step at which a line is due

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if self.tty:
            if self._bar is None:
                from tqdm import tqdm

                unit = self.unit[:-1] if self.unit.endswith("s") else self.unit
                self._bar = tqdm(desc=self.desc, total=total, unit=unit, file=self.stream)
            self._bar.total = total
            self._bar.n = done
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            self._bar.refresh()
            return
        percent = 100 * done // max(total, 1)
        if percent >= self._next_line or done == total:
            tail = f": {note}" if note else ""
            line = f"{self.desc}: {done}/{total} {self.unit} ({percent} %){tail}"
            print(line, file=self.stream, flush=True)
            self._next_line = (percent // LINE_STEP_PERCENT + 1) * LINE_STEP_PERCENT

    def close(self) -> None:
        """Finish the bar (no-op for plain lines)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
