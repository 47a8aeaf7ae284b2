"""The ``rhc-harness sweep`` command."""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.artifacts import OutputError, error_cause
from harness.progress import Progress
from harness.scenario import ScenarioError, parse_override
from harness.sweeps.run import run_sweep
from harness.sweeps.spec import SweepError, load_sweep

_PROG = "rhc-harness sweep"
_HOST_PORT = re.compile(r"(?:\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):(\d{1,5})")
_PORTED_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


def check_scheduler(address: str) -> str:
    """A dask scheduler address as ``[tcp|tls|ws|wss|ucx://]HOST:PORT`` or ``inproc://...``.

    Raises:
        SweepError: Anything else, with what was expected.
    """
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme == "inproc" and rest:
        return address
    m = _HOST_PORT.fullmatch(rest) if scheme in _PORTED_SCHEMES else None
    if m is None or not 1 <= int(m.group(1)) <= 65535:
        raise SweepError(
            f"--scheduler {address!r} is not a dask scheduler address; expected "
            "[tcp://]HOST:PORT with a port in 1..65535, e.g. tcp://10.0.0.5:8786"
        )
    return address


def add_command(subparsers: Any) -> argparse.ArgumentParser:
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
    parser.add_argument(
        "--report", action="store_true", help="write report.html into the sweep folder"
    )
    parser.set_defaults(func=sweep_main, handler=sweep_main)
    return parser


def _error(message: str) -> None:
    print(f"{_PROG}: error: {message}", file=sys.stderr)


def sweep_main(args: argparse.Namespace) -> int:
    """Entry point of ``rhc-harness sweep``; returns the process exit code."""
    if args.workers < 0:
        _error(f"--workers must be 0 (in this process) or more, got {args.workers}")
        return 2
    try:
        if args.scheduler is not None:
            check_scheduler(args.scheduler)
        overrides = dict(parse_override(text) for text in getattr(args, "set", None) or [])
        spec = load_sweep(args.spec, overrides)
    except (SweepError, ScenarioError) as err:
        _error(str(err))
        return 2
    out = Path(args.out) if args.out else Path("runs") / "sweeps" / spec.name
    report = Progress(spec.name, "runs")  # drawn from the first finished run
    close_bar = report.close

    def progress(record: Mapping[str, Any], finished: int, total: int) -> None:
        params = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in record["params"].items())
        cell = f"{params}, " if params else ""
        report(finished, total, f"{cell}{record['mode']} seed {record['seed']}: {record['status']}")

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
        close_bar()
        _error(str(err))
        return 2
    except OutputError as err:
        close_bar()
        _error(str(err))
        return err.exit_code
    except KeyboardInterrupt:
        close_bar()
        print(f"interrupted; finished runs are kept in {out}; continue with --resume")
        return 130
    close_bar()
    if not args.no_plots:
        from harness.sweeps.plots import write_sweep_plots

        try:
            write_sweep_plots(out)
        except OSError as err:
            _error(f"cannot write the sweep plots in {out}: {error_cause(err)}; records kept")
            return 1
    print(
        f"{result.finished} runs done, {result.skipped} already there, {result.failed} not ok, "
        f"{result.pending} pending; {result.throughput:.3g} runs/s; summary {result.summary}"
    )
    if args.report:
        from harness.report.cli import after_sweep

        if after_sweep(out):
            return 1
    if result.pending:
        print(f"sweep incomplete ({result.interruption}); continue with --resume")
        return 1
    return 0
