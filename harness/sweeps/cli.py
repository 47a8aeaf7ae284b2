"""The ``rhc-harness sweep`` command."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.sweeps.run import run_sweep
from harness.sweeps.spec import SweepError, load_sweep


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
    parser.set_defaults(func=sweep_main, handler=sweep_main)
    return parser


def sweep_main(args: argparse.Namespace) -> int:
    """Entry point of ``rhc-harness sweep``; returns the process exit code."""
    from tqdm import tqdm

    try:
        spec = load_sweep(args.spec)
    except SweepError as err:
        print(f"rhc-harness sweep: error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("runs") / "sweeps" / spec.name
    bar = tqdm(total=len(spec.points) * len(spec.seeds) * len(spec.modes), unit="run")

    def progress(record: Mapping[str, Any], finished: int, total: int) -> None:
        bar.n = finished
        bar.set_postfix_str(f"{record['mode']} seed {record['seed']}: {record['status']}")
        bar.refresh()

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
        bar.close()
        print(f"rhc-harness sweep: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted; finished runs are kept in {out}; continue with --resume")
        return 130
    bar.close()
    if not args.no_plots:
        from harness.sweeps.plots import write_sweep_plots

        write_sweep_plots(out)
    print(
        f"{result.finished} runs done, {result.skipped} already there, {result.failed} not ok, "
        f"{result.pending} pending; {result.throughput:.3g} runs/s; summary {result.summary}"
    )
    if result.pending:
        print(f"sweep incomplete ({result.interruption}); continue with --resume")
        return 1
    return 0
