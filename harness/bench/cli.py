"""The ``rhc-harness bench`` command (also ``python -m harness.bench``)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from harness.bench.results import format_results, markdown_table
from harness.bench.suite import SECTIONS, BenchConfig, run_bench


def _config_from_args(args: argparse.Namespace) -> BenchConfig:
    sections = tuple(args.only) if args.only else SECTIONS
    if args.skip:
        sections = tuple(s for s in sections if s not in args.skip)
    overrides: dict[str, Any] = {"sections": sections, "profile": args.profile, "seed": args.seed}
    if args.no_dask:
        overrides["dask"] = False
    return BenchConfig.quick(**overrides) if args.quick else BenchConfig(**overrides)


def _configure(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--quick", action="store_true", help="fewer samples, about a minute")
    parser.add_argument("--json", default=None, metavar="PATH", help="save the results as JSON")
    parser.add_argument(
        "--markdown", default=None, metavar="PATH", help="save the results as a Markdown table"
    )
    parser.add_argument(
        "--html",
        default=None,
        metavar="PATH",
        help="save the results as an HTML page (targets, ratio bar charts; works offline)",
    )
    parser.add_argument(
        "--only", nargs="+", choices=SECTIONS, default=None, help="run only these sections"
    )
    parser.add_argument(
        "--skip", nargs="+", choices=SECTIONS, default=None, help="skip these sections"
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="print cProfile's top entries of the solve and MuJoCo loops",
    )
    parser.add_argument("--no-dask", action="store_true", help="do not start a Dask cluster")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    parser.set_defaults(handler=bench_main)
    return parser


def add_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bench [--quick] [--json PATH] [--only ...] [--skip ...] [--profile]``."""
    parser = subparsers.add_parser(
        "bench",
        help="benchmark the solvers, the correction, the plants, video and sweeps",
        description="Run the project's solvers and the baselines on the same problems in one "
        "process; print medians, p10/p90, ratios and PASS/MISS per target.",
    )
    return _configure(parser)


def bench_main(args: argparse.Namespace) -> int:
    """Entry point of the ``bench`` command; returns 0 (misses are results, not errors)."""
    cfg = _config_from_args(args)
    res = run_bench(cfg, progress=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True))
    print(format_results(res))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res.to_json(), indent=2) + "\n", encoding="utf-8")
        print(f"\nresults written to {path}")
    if args.markdown:
        path = Path(args.markdown)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(markdown_table(res.to_json()), encoding="utf-8")
        print(f"table written to {path}")
    if args.html:
        from harness.report.bench_page import write_bench_page

        path = write_bench_page(res.to_json(), Path(args.html))
        print(f"page written to {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m harness.bench``."""
    parser = _configure(argparse.ArgumentParser(prog="python -m harness.bench"))
    return bench_main(parser.parse_args(argv))
