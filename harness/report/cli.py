"""The ``report`` command and the ``--report`` option of ``run``, ``compare`` and ``overlay``.

* ``rhc-harness report PATH``: ``PATH`` a run / compare / overlay folder or a sweep folder
  writes ``PATH/report.html``; ``PATH`` a benchmark result (``bench --json``) writes the
  benchmark page next to it (``PATH`` with ``.html``).
* ``sweep --report`` (:func:`after_sweep`) and ``bench --html PATH``
  (:func:`harness.report.bench_page.write_bench_page`);
* ``--report`` / ``--no-report`` on ``run`` and ``compare`` (:func:`add_options`,
  :func:`after_run`, called after the video hook so the page can link the MP4); the page is
  written by default for ``compare --video``. ``overlay`` takes the same option
  (:func:`add_overlay_options`, :func:`after_overlay`).

Exit codes: 0 written; 1 the page could not be written (one message); 2 ``PATH`` is neither
kind of folder nor a benchmark result.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

PROG = "rhc-harness"

__all__ = [
    "add_command",
    "add_options",
    "add_overlay_options",
    "after_overlay",
    "after_run",
    "after_sweep",
    "report_main",
    "write_report",
]


def _err(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def _command_line() -> str:
    return shlex.join([PROG, *sys.argv[1:]])


def write_report(
    path: str | Path, *, video: Path | None = None, command: str | None = None
) -> Path:
    """Write the page of ``path`` (run, compare, overlay or sweep folder, or bench JSON).

    Returns:
        The page's path.

    Raises:
        ValueError: ``path`` is none of those (the message names it and what was expected).
        OSError: The page or a figure could not be written.
    """
    from harness.artifacts import tool_folder_kind

    path = Path(path)
    kind = tool_folder_kind(path) if path.is_dir() else None
    if kind == "run":
        from harness.report.run_page import write_run_page

        return write_run_page(path, video=video, command=command)
    if kind == "sweep":
        from harness.report.sweep_page import write_sweep_page

        return write_sweep_page(path, command=command)
    if path.is_file() and path.suffix == ".json":
        from harness.report.bench_page import write_bench_page

        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except ValueError as err:
            raise ValueError(f"{path}: not JSON ({err})") from None
        if not isinstance(data, Mapping) or not {"rows", "targets"} <= set(data):
            raise ValueError(
                f"{path}: a JSON file without 'rows' and 'targets'; expected the result of "
                f"{PROG} bench --json"
            )
        return write_bench_page(data, path.with_suffix(".html"))
    if path.is_dir():
        found = "a folder without a run or sweep manifest"
    elif path.exists():
        found = "a file that is not a bench --json result"
    else:
        found = "nothing (no such file or folder)"
    raise ValueError(
        f"{path}: found {found}; expected a run, compare, overlay or sweep folder, or a "
        "bench --json result"
    )


def report_main(args: argparse.Namespace) -> int:
    """Entry point of ``rhc-harness report``; returns the exit code."""
    video = Path(args.video) if args.video else None
    if video is not None and not video.is_file():
        _err(f"--video {video}: no such file; expected the MP4 of the run")
        return 2
    try:
        out = write_report(args.path, video=video)
    except (ValueError, FileNotFoundError) as err:
        _err(str(err))
        return 2
    except OSError as err:
        _err(f"cannot write the report of {args.path}: {err}")
        return 1
    print(f"wrote {out}")
    return 0


def add_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``report PATH [--video MP4]``."""
    parser = subparsers.add_parser(
        "report",
        help="write report.html for a run, compare, overlay or sweep folder, or a bench result",
        description="Write one self-contained HTML page (works offline from file://) that "
        "shows everything a run, comparison, overlay or sweep folder holds, or a benchmark "
        "result saved with bench --json.",
    )
    parser.add_argument("path", help="run / sweep folder, or a bench --json file")
    parser.add_argument(
        "--video",
        default=None,
        metavar="MP4",
        help="the run's video (default: an MP4 in the folder, else videos/<scenario>__<modes>.mp4)",
    )
    parser.set_defaults(handler=report_main)
    return parser


def _add(parser: argparse.ArgumentParser, default_note: str) -> None:
    parser.add_argument(
        "--report",
        action=argparse.BooleanOptionalAction,
        default=None,
        help=f"write report.html into the run folder ({default_note})",
    )


def add_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--report`` / ``--no-report`` to ``run`` or ``compare``."""
    _add(parser, "default: on for compare --video, else off")


def add_overlay_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--report`` / ``--no-report`` to ``overlay``."""
    _add(parser, "default off")


def _write(out: Path, video: Path | None) -> int:
    try:
        path = write_report(out, video=video, command=_command_line())
    except Exception as err:  # a page defect must not cost the finished folder
        _err(
            f"cannot write the report of {out}: {type(err).__name__}: {err} "
            "(the folder is complete)"
        )
        return 1
    print(f"report: {path}")
    return 0


def after_run(args: argparse.Namespace, scenario: Any, logs: Mapping[str, Any], out: Path) -> int:
    """After the run folder (and the video) is written: ``report.html`` when asked for."""
    want = args.report
    if want is None:
        want = bool(getattr(args, "video", False)) and len(logs) > 1
    if not want:
        return 0
    video = None
    if getattr(args, "video", False):
        from harness.video.cli import video_path

        filmed = tuple(m for m, log in logs.items() if "qpos" in log.extra and len(log.t) > 1)
        candidate = video_path(Path(args.video_dir), scenario.name, filmed)
        video = candidate if candidate.is_file() else None
    return _write(Path(out), video)


def after_sweep(out: Path) -> int:
    """After ``sweep --report``: ``report.html`` in the sweep folder ``out``; exit code."""
    return _write(Path(out), None)


def after_overlay(args: argparse.Namespace, out: Path) -> int:
    """After an overlay folder is written: ``report.html`` when ``--report`` was given."""
    return _write(Path(out), None) if args.report else 0
