"""Progress reporting: plain lines every 10 % off a terminal, one tqdm bar on it."""

from __future__ import annotations

import io

from harness.progress import Progress


def test_off_a_terminal_a_line_per_ten_percent_and_one_at_the_end() -> None:
    out = io.StringIO()  # not a TTY
    report = Progress("sweep_x", "runs", stream=out)
    for done in range(1, 38):
        report(done, 37, f"seed {done}: ok")
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    percents = [int(line.split("(")[1].split(" %")[0]) for line in lines]
    assert percents == [2, 10, 21, 32, 40, 51, 62, 70, 81, 91, 100]
    assert lines[-1] == "sweep_x: 37/37 runs (100 %): seed 37: ok"


def test_on_a_terminal_one_bar_updated_in_place() -> None:
    out = io.StringIO()
    report = Progress("video", "frames", stream=out, tty=True)
    for done in range(1, 11):
        report(done, 10)
    report.close()
    text = out.getvalue()
    assert "\r" in text and "10/10" in text and "\n" not in text.rstrip("\n")
