"""The ``rhc-harness`` command line (also ``python -m harness``).

Subcommands: ``list``, ``show``, ``run``, ``compare``, ``regress``, ``overlay``; further ones are
registered from other modules (see :data:`EXTENSION_MODULES`).

Exit codes: :data:`EXIT_OK` 0 success; :data:`EXIT_FAILED` 1 a run failed or a
regression mismatched; :data:`EXIT_USAGE` 2 bad usage or a bad scenario (one message on
stderr, no traceback); :data:`EXIT_INTERRUPTED` 130 on Ctrl-C (run folders are written
atomically, so nothing is left half-written).

Extending: a module listed in :data:`EXTENSION_MODULES` defines
``register_cli(subparsers, parsers)``; ``subparsers`` is argparse's subparsers object
(add a command with ``subparsers.add_parser(...)`` and ``set_defaults(handler=fn)``, where
``fn(args) -> int``), ``parsers`` maps ``"run"`` and ``"compare"`` to their parsers so
options such as ``--video`` can be added to them, with :func:`add_post_run_hook` to act
on the finished runs.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harness.scenario import Scenario, ScenarioError, list_scenarios, load_scenario

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

PROG = "rhc-harness"

EXTENSION_MODULES = ("harness.sweep", "harness.bench", "harness.video_cli")
"""Modules that may add subcommands/options through ``register_cli(subparsers, parsers)``;
one that does not exist, or whose source defines no ``register_cli``, is not imported."""

DEFAULT_RUNS_DIR = Path("runs")
"""Default root of run folders: ``runs/<scenario>/<mode>_seed<S>`` or ``compare_seed<S>``."""

TABLE_KEYS = (
    "final_state_error",
    "integrated_cost",
    "iae_total",
    "peak_norm_tail",
    "time_to_ball",
    "fraction_in_ball",
    "solve_time_median",
    "solve_time_p95",
    "solve_time_max",
    "deadline_misses",
    "fallback_count",
    "dx0_norm_max",
    "du_max_max",
)
"""Metrics shown in the printed table when present (all are written to the run folder)."""

TAIL_SECONDS = 10.0
"""Length in s of the "last part" of the results table's tail metrics (``..._last_10s``)."""

WINDOW_SECONDS = 5.0
"""Length in s of the windows of the oscillation-amplitude / cost table (``windows.csv``)."""

RESULT_KEYS = ("final_state_error", "integrated_cost", "rms_state_last_10s")
"""Leading columns of ``results_table.md`` / ``.csv``; ``peak_abs_<x>_last_10s`` per state
follows."""

PostRunHook = Callable[[argparse.Namespace, Scenario, Mapping[str, Any], Path], int | None]
"""``hook(args, scenario, logs, out_dir) -> exit code or None``, after a run folder is written."""

CommandRegistrar = Callable[[Any], None]


class UsageError(Exception):
    """Bad command-line usage detected after parsing (exit code 2)."""


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def _err(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def add_post_run_hook(parser: argparse.ArgumentParser, hook: PostRunHook) -> None:
    """Call ``hook`` after ``run`` / ``compare`` (whichever ``parser`` is) wrote its folder."""
    hooks = list(parser.get_default("post_run_hooks") or [])
    hooks.append(hook)
    parser.set_defaults(post_run_hooks=hooks)


def _load(name: str) -> Scenario:
    return load_scenario(name)


def _parse_modes(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    if not modes:
        raise UsageError(f"--modes needs a comma-separated list of modes, got {text!r}")
    return modes


def _progress_factory(quiet: bool, duration: float) -> Callable[[str], Any]:
    """``factory(label) -> progress(t, duration)`` drawing a tqdm bar on stderr (TTY only)."""
    disabled = quiet or not sys.stderr.isatty()
    bars: list[Any] = []

    def factory(label: str):
        if disabled:
            return None
        from tqdm import tqdm

        bar = tqdm(
            total=duration,
            desc=label,
            unit="s",
            file=sys.stderr,
            leave=True,
            bar_format="{desc:>11}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s "
            "[{elapsed}<{remaining}]",
        )
        bars.append(bar)

        def progress(t: float, total: float) -> None:
            bar.n = min(float(t), float(total))
            bar.refresh()
            if t >= total - 1e-12:
                bar.close()

        return progress

    factory.close_all = lambda: [b.close() for b in bars]  # type: ignore[attr-defined]
    return factory


def format_table(metrics: Mapping[str, Mapping[str, float]], keys: Sequence[str] = ()) -> str:
    """A fixed-width table: one row per run (mode), one column per metric."""
    if not metrics:
        return "(no runs)"
    present = [k for k in (keys or TABLE_KEYS) if any(k in m for m in metrics.values())]
    if not present:
        present = sorted({k for m in metrics.values() for k in m})
    width = max(12, *(len(k) for k in present))
    head = f"{'mode':<12}" + "".join(f" {k:>{width}}" for k in present)
    lines = [head, "-" * len(head)]
    for mode, row in metrics.items():
        cells = []
        for k in present:
            v = row.get(k, math.nan)
            cells.append(f" {_fmt(v):>{width}}")
        lines.append(f"{mode:<12}" + "".join(cells))
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return "nan" if math.isnan(v) else f"{v:.6g}"


def run_metrics(scenario: Scenario, log: Any, r: float | None = None) -> dict[str, float]:
    """All metrics of one run (:func:`harness.metrics.summarize` with the scenario's weights).

    ``r`` is the radius of ``B_r`` (chapter-3 certificate) for the ball metrics, or None.
    """
    from harness import metrics

    return dict(metrics.summarize(log, scenario.ocp.Q_array, scenario.ocp.R_array, r=r))


def _certificate(scenario: Scenario, logs: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """Chapter-3 certificate when the scenario has ``[robustness]``: ``(primary, reports)``.

    ``primary`` is the certificate of ``robustness.region_radius`` with the sampled ``K_J``
    (its ``r`` feeds the ball metrics); ``reports`` maps each mode to its
    ``CertificateReport`` (every region, closed-form LQ and sampled ``K_J``). Both None /
    empty without ``[robustness]``.
    """
    if scenario.robustness is None:
        return None, {}
    from harness.experiment import (
        build_setup,
        certificate_report_for,
        lipschitz_estimates,
        robustness_certificate,
    )

    setup = build_setup(scenario)
    primary = robustness_certificate(setup, scenario.seed)
    estimates = lipschitz_estimates(setup, scenario.seed)
    reports = {mode: certificate_report_for(setup, log, estimates) for mode, log in logs.items()}
    return primary, reports


def _figures(scenario: Scenario, logs: Mapping[str, Any], r: float | None = None) -> dict[str, Any]:
    """PNG figures for the run folder from ``harness.plots`` (name -> matplotlib Figure)."""
    from harness import plots

    figs = dict(plots.run_figures(logs, scenario=scenario, r=r))
    figs.update(plots.signal_figures(logs, scenario=scenario))
    return figs


def results_rows(
    logs: Mapping[str, Any], metrics: Mapping[str, Mapping[str, float]]
) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the results table: one row per mode, :data:`RESULT_KEYS` and
    ``peak_abs_<x>_last_10s`` per state."""
    from harness.metrics import seconds_label

    first = next(iter(logs.values()))
    tag = seconds_label(TAIL_SECONDS)
    keys = [*RESULT_KEYS, *(f"peak_abs_{n}_last_{tag}" for n in first.state_names)]
    rows = [[mode, *(metrics[mode].get(k, math.nan) for k in keys)] for mode in logs]
    return ["mode", *keys], rows


def window_rows(logs: Mapping[str, Any], Q: Any, R: Any) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the per-window table: for every mode and :data:`WINDOW_SECONDS`
    window, the oscillation amplitude (half peak-to-peak) of each state and the window's
    integrated cost."""
    from harness import metrics as mt

    first = next(iter(logs.values()))
    head = ["mode", "window", *(f"amp_{n}" for n in first.state_names), "cost"]
    rows: list[list[Any]] = []
    q, r = Q, R
    for mode, log in logs.items():
        edges, amp = mt.window_amplitudes(log.t, log.x, WINDOW_SECONDS)
        cost = mt.window_costs(log.t, log.x, log.u, q, r, WINDOW_SECONDS)
        for k in range(len(edges) - 1):
            rows.append([mode, f"{edges[k]:g}-{edges[k + 1]:g} s", *amp[k], cost[k]])
    return head, rows


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table (numbers to 6 significant digits)."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def csv_table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Comma-separated values, full precision (``repr`` of each float), header first."""

    def cell(v: Any) -> str:
        return repr(float(v)) if isinstance(v, float) else str(v)

    return "\n".join([",".join(head), *(",".join(cell(v) for v in row) for row in rows)]) + "\n"


def _plain_table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    width = [max(len(h), *(len(_fmt(r[i])) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(f"{h:>{w}}" for h, w in zip(head, width, strict=True))]
    lines.append("-" * len(lines[0]))
    for row in rows:
        lines.append("  ".join(f"{_fmt(v):>{w}}" for v, w in zip(row, width, strict=True)))
    return "\n".join(lines)


def _tables(
    title: str,
    logs: Mapping[str, Any],
    metrics: Mapping[str, Mapping[str, float]],
    Q: Any,
    R: Any,
) -> dict[str, str]:
    """Print the results and per-window tables; return them as run-folder files."""
    rh, rr = results_rows(logs, metrics)
    wh, wr = window_rows(logs, Q, R)
    print(f"\nresults (tail metrics over the last {TAIL_SECONDS:g} s):")
    print(_plain_table(rh, rr))
    print(
        f"\noscillation amplitude (half peak-to-peak) per {WINDOW_SECONDS:g} s window and "
        "the cost in it:"
    )
    print(_plain_table(wh, wr))
    md = (
        f"# {title}\n\n"
        f"Tail metrics over the last {TAIL_SECONDS:g} s of the run.\n\n"
        + markdown_table(rh, rr)
        + f"\nOscillation amplitude (half peak-to-peak) per {WINDOW_SECONDS:g} s window and "
        "the integrated cost in the window.\n\n" + markdown_table(wh, wr)
    )
    return {
        "results_table.md": md,
        "results_table.csv": csv_table(rh, rr),
        "windows.csv": csv_table(wh, wr),
    }


def _announce(scenario: Scenario, modes: Sequence[str], seed: int, out: Path) -> None:
    print(
        f"{PROG}: running {scenario.name} ({', '.join(modes)}) seed {seed} -> {out}",
        file=sys.stderr,
        flush=True,
    )


def _out_dir(args: argparse.Namespace, scenario: Scenario, leaf: str) -> Path:
    out = Path(args.out) if args.out else DEFAULT_RUNS_DIR / scenario.name / leaf
    if out.exists() and not args.force:
        raise UsageError(f"output folder {out} exists; pass --force to replace it")
    return out


def _finish(
    args: argparse.Namespace, scenario: Scenario, logs: Mapping[str, Any], out: Path
) -> int:
    """Metrics and results tables, certificate, run folder, post-run hooks; exit 1 when a
    run failed."""
    from harness.artifacts import write_run_folder
    from harness.metrics import tail_metrics

    print(f"{scenario.name}  seed {scenario.seed}")
    cert, reports = _certificate(scenario, logs)
    r = None if cert is None or not math.isfinite(cert.r) else float(cert.r)
    metrics = {mode: run_metrics(scenario, log, r) for mode, log in logs.items()}
    for mode, log in logs.items():
        metrics[mode].update(tail_metrics(log.t, log.x, log.state_names, TAIL_SECONDS))
    if cert is not None:
        for row in metrics.values():
            row.update(certificate_K_J=float(cert.K_J), certificate_r=float(cert.r))
    print(format_table(metrics))
    files = _tables(
        f"{scenario.name}, seed {scenario.seed}",
        logs,
        metrics,
        scenario.ocp.Q_array,
        scenario.ocp.R_array,
    )
    figures = _figures(scenario, logs, r)
    for mode, report in reports.items():
        print()
        print(report.text, end="")
        suffix = "" if len(reports) == 1 else f"_{mode}"
        files[f"certificate{suffix}.txt"] = report.text
        files[f"certificate{suffix}.json"] = report.to_json()
        for name, fig in report.figures.items():
            figures[f"certificate_{name}{suffix}"] = fig
    path = write_run_folder(
        out, scenario.resolved(), logs, metrics, figures, force=bool(args.force), extra_files=files
    )
    out = Path(path) if path is not None else out
    print(f"wrote {out}")
    code = EXIT_OK
    for mode, log in logs.items():
        if log.failure is not None:
            _err(f"run {mode!r} failed at t = {log.failure.time:.3f} s: {log.failure.cause}")
            code = EXIT_FAILED
    for hook in getattr(args, "post_run_hooks", None) or []:
        result = hook(args, scenario, logs, out)
        if result:
            code = max(code, int(result))
    return code


# --------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------


def _cmd_list(args: argparse.Namespace) -> int:
    from harness.regress import scenarios_with_goldens

    goldens = set(scenarios_with_goldens())
    names = list_scenarios()
    width = max((len(n) for n in names), default=0)
    for name in names:
        try:
            scenario = _load(name)
            summary = scenario.description.strip().splitlines()[0] if scenario.description else ""
            kind = scenario.plant.kind
        except ScenarioError as err:
            summary, kind = f"INVALID: {err}", "?"
        mark = "golden" if name in goldens else ""
        print(f"{name:<{width}}  {kind:<12} {mark:<6}  {summary}")
    return EXIT_OK


def _cmd_show(args: argparse.Namespace) -> int:
    scenario = _load(args.scenario)
    sys.stdout.write(scenario.to_toml())
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    from harness.experiment import run_scenario

    scenario = _load(args.scenario)
    mode = args.mode or scenario.modes[0]
    seed = scenario.seed if args.seed is None else args.seed
    scenario = scenario.with_overrides(modes=[mode], seed=seed)
    out = _out_dir(args, scenario, f"{mode}_seed{seed}")
    _announce(scenario, (mode,), seed, out)
    factory = _progress_factory(args.quiet, scenario.run.duration)
    log = run_scenario(scenario, mode, seed, progress=factory(mode))
    return _finish(args, scenario, {mode: log}, out)


def _cmd_compare(args: argparse.Namespace) -> int:
    from harness.experiment import compare_scenario

    scenario = _load(args.scenario)
    modes = _parse_modes(args.modes) or scenario.modes
    seed = scenario.seed if args.seed is None else args.seed
    scenario = scenario.with_overrides(modes=modes, seed=seed)
    out = _out_dir(args, scenario, f"compare_seed{seed}")
    _announce(scenario, modes, seed, out)
    factory = _progress_factory(args.quiet, scenario.run.duration)
    logs = compare_scenario(scenario, modes, seed, progress=factory)
    return _finish(args, scenario, logs, out)


def parse_overlay_spec(text: str) -> tuple[str, str, str]:
    """``"SCENARIO:MODE[=LABEL]"`` -> ``(scenario, mode, label)``; the label defaults to the
    mode. Raises UsageError on a malformed spec."""
    head, _, label = text.partition("=")
    name, sep, mode = head.rpartition(":")
    if not sep or not name or not mode or (_ and not label):
        raise UsageError(f"overlay run {text!r}: expected SCENARIO:MODE or SCENARIO:MODE=LABEL")
    return name, mode, label or mode


def _cmd_overlay(args: argparse.Namespace) -> int:
    from harness.artifacts import write_run_folder
    from harness.experiment import run_scenario
    from harness.metrics import tail_metrics

    specs = [parse_overlay_spec(text) for text in args.runs]
    labels = [label for _, _, label in specs]
    if len(set(labels)) != len(labels):
        raise UsageError(f"overlay labels must be distinct, got {labels}; name them MODE=LABEL")
    loaded = {name: _load(name) for name, _, _ in specs}  # every file validated first
    first = loaded[specs[0][0]]
    for name, scenario in loaded.items():
        same = scenario.ocp.Q_array.shape == first.ocp.Q_array.shape and bool(
            np.allclose(scenario.ocp.Q_array, first.ocp.Q_array)
            and np.allclose(scenario.ocp.R_array, first.ocp.R_array)
        )
        if not same:
            raise UsageError(
                f"overlay of {name} and {first.name}: their weights Q, R differ, so their "
                "costs are not comparable"
            )
    out = Path(args.out)
    if out.exists() and not args.force:
        raise UsageError(f"output folder {out} exists; pass --force to replace it")
    logs: dict[str, Any] = {}
    metrics: dict[str, dict[str, float]] = {}
    runs = []
    for name, mode, label in specs:
        seed = loaded[name].seed if args.seed is None else args.seed
        scenario = loaded[name].with_overrides(modes=[mode], seed=seed)
        print(f"{PROG}: running {name} ({mode}) seed {seed} as {label!r}", file=sys.stderr)
        factory = _progress_factory(args.quiet, scenario.run.duration)
        log = run_scenario(scenario, mode, seed, progress=factory(label))
        logs[label] = log
        metrics[label] = run_metrics(scenario, log)
        metrics[label].update(tail_metrics(log.t, log.x, log.state_names, TAIL_SECONDS))
        runs.append({"label": label, "scenario": name, "mode": mode, "seed": seed})
    print(format_table(metrics))
    title = "overlay: " + ", ".join(f"{r['label']} = {r['scenario']}:{r['mode']}" for r in runs)
    files = _tables(title, logs, metrics, first.ocp.Q_array, first.ocp.R_array)
    from harness import plots

    figures = dict(plots.run_figures(logs))
    figures.update(plots.signal_figures(logs))
    resolved = {
        "overlay": runs,
        "scenarios": {name: scenario.resolved() for name, scenario in loaded.items()},
    }
    write_run_folder(
        out, resolved, logs, metrics, figures, force=bool(args.force), extra_files=files
    )
    print(f"wrote {out}")
    failed = [label for label, log in logs.items() if log.failure is not None]
    for label in failed:
        failure = logs[label].failure
        _err(f"run {label!r} failed at t = {failure.time:.3f} s: {failure.cause}")
    return EXIT_FAILED if failed else EXIT_OK


def _register_overlay(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "overlay",
        help="run modes of several scenarios (e.g. correction variants) into one folder",
        description="Run SCENARIO:MODE[=LABEL] pairs, each with a fresh plant, controller and "
        "Generator(seed), and write one folder with their metrics, results tables and "
        "overlaid figures. Example: overlay thesis_ch4_delay_bounded_v1:corrected=saturate "
        "thesis_ch4_delay_bounded_active_set_v1:corrected=active_set --out DIR",
    )
    p.add_argument("runs", nargs="+", metavar="SCENARIO:MODE[=LABEL]", help="runs to overlay")
    p.add_argument("--out", required=True, help="run folder to write")
    p.add_argument("--seed", type=int, default=None, help="seed (default: each scenario's first)")
    p.add_argument("--force", action="store_true", help="replace an existing run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_cmd_overlay)


def _cmd_regress(args: argparse.Namespace) -> int:
    from harness import regress

    goldens_dir = Path(args.goldens) if args.goldens else regress.GOLDENS_DIR
    names = list(args.scenarios) or regress.scenarios_with_goldens(goldens_dir)
    if not names:
        _err(f"no goldens in {goldens_dir}; bless scenarios with: {PROG} regress --bless NAME")
        return EXIT_USAGE
    scenarios = [_load(name) for name in names]  # every file validated before any run
    code = EXIT_OK
    for scenario in scenarios:
        if args.bless:
            golden = regress.bless(scenario, goldens_dir=goldens_dir)
            print(f"blessed {regress.golden_path(scenario.name, goldens_dir)} (seed {golden.seed})")
            for mode, values in golden.values.items():
                shown = "  ".join(f"{q} {v:.6g}" for q, v in sorted(values.items()))
                print(f"  {mode:<11} {shown}")
            continue
        try:
            report = regress.check(scenario, goldens_dir=goldens_dir)
        except FileNotFoundError:
            _err(
                f"scenario {scenario.name!r} has no golden in {goldens_dir}; create it with: "
                f"{PROG} regress --bless {scenario.name}"
            )
            code = max(code, EXIT_FAILED)
            continue
        print(f"{scenario.name}: {'ok' if report.ok else 'MISMATCH'}")
        for problem in report.problems:
            print(f"  FAIL {problem}")
        for comparison in report.comparisons:
            print(f"  {comparison.describe()}")
        if not report.ok:
            code = EXIT_FAILED
    return code


def _register_list(subparsers: Any) -> None:
    p = subparsers.add_parser("list", help="list the scenario library")
    p.set_defaults(handler=_cmd_list)


def _register_show(subparsers: Any) -> None:
    p = subparsers.add_parser("show", help="print a scenario resolved (defaults filled in) as TOML")
    p.add_argument("scenario", help="library name or path to a .toml file")
    p.set_defaults(handler=_cmd_show)


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="library name or path to a .toml file")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's first)")
    p.add_argument("--out", default=None, help="run folder (default: runs/<scenario>/...)")
    p.add_argument("--force", action="store_true", help="replace an existing run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _register_run(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("run", help="run one controller mode and write a run folder")
    _add_run_options(p)
    p.add_argument("--mode", default=None, help="controller mode (default: the scenario's first)")
    p.set_defaults(handler=_cmd_run, post_run_hooks=[])
    return p


def _register_compare(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "compare", help="run several modes on identical disturbances and write one folder"
    )
    _add_run_options(p)
    p.add_argument(
        "--modes", default=None, help="comma-separated modes (default: the scenario's modes)"
    )
    p.set_defaults(handler=_cmd_compare, post_run_hooks=[])
    return p


def _register_regress(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "regress", help="check (or --bless) the final-state-error / cost goldens"
    )
    p.add_argument("scenarios", nargs="*", help="scenarios (default: every one with a golden)")
    p.add_argument("--bless", action="store_true", help="rewrite the goldens from fresh runs")
    p.add_argument(
        "--goldens", default=None, help="folder of golden files (default: harness/goldens)"
    )
    p.set_defaults(handler=_cmd_regress)


def build_parser(extensions: Sequence[str] = EXTENSION_MODULES) -> argparse.ArgumentParser:
    """The argument parser with the core commands and those of the extension modules."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Receding horizon control testbed: scenarios, runs, goldens."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    _register_list(subparsers)
    _register_show(subparsers)
    parsers = {"run": _register_run(subparsers), "compare": _register_compare(subparsers)}
    _register_regress(subparsers)
    _register_overlay(subparsers)
    for module_name in extensions:
        if not _provides_register_cli(module_name):
            continue
        module = importlib.import_module(module_name)
        register = getattr(module, "register_cli", None)
        if register is not None:
            register(subparsers, parsers)
    return parser


def _provides_register_cli(module_name: str) -> bool:
    """True when the module exists and its source defines ``register_cli``.

    Read from the source rather than imported, so that modules with heavy imports (MuJoCo,
    video codecs) that add nothing to the command line cost nothing at start-up.
    """
    try:
        spec = importlib.util.find_spec(module_name)
    except ModuleNotFoundError:
        return False
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        return spec is not None
    try:
        source = Path(spec.origin).read_text(encoding="utf-8")
    except OSError:
        return False
    return "def register_cli(" in source


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring)."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.handler(args))
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; no partial run folder was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ScenarioError as err:
        _err(str(err))
        return EXIT_USAGE
    except UsageError as err:
        _err(str(err))
        return EXIT_USAGE
    except FileExistsError as err:
        _err(f"{err}; pass --force to replace it")
        return EXIT_USAGE
