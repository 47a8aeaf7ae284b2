"""The ``rhc-harness`` command line (also ``python -m harness``).

Subcommands: ``list``, ``show``, ``run``, ``compare``, ``regress``, ``overlay`` (here), and the
leaf packages' commands named in :data:`LEAF_COMMANDS` (``sweep``, ``bench``, ``report``),
run/compare options in :data:`RUN_OPTIONS` (``--video``, ``--snapshot``, ``--report``) and
overlay options in :data:`OVERLAY_OPTIONS` (``--report``).

Exit codes: :data:`EXIT_OK` 0 success; :data:`EXIT_FAILED` 1 a run failed, a
regression mismatched, or an unexpected error (one line; ``RHC_TRACEBACK=1`` shows the
traceback); :data:`EXIT_USAGE` 2 bad usage or a bad scenario (one message on
stderr, no traceback); :data:`EXIT_INTERRUPTED` 130 on Ctrl-C (run folders are written
atomically, so nothing is left half-written).

Layers: this module is the only core module that imports the leaf packages
(``harness.sweeps``, ``harness.video``, ``harness.report``, ``harness.bench``; ruff's TID251
enforces it), and it
imports them through the tables below, each module when the parser is built. A leaf
command module defines ``add_command(subparsers) -> parser``; a run-option module defines
``add_options(parser)`` (called for ``run`` and ``compare``) and
``after_run(args, scenario, logs, out_dir) -> exit code``, called after the run folder is
written (so a missing renderer never costs the other artifacts); it may also define
``check_options(args, scenario) -> problem or None``, called before any run (an option that
cannot be honoured is refused before the simulation).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harness import formation_commands, metrics, plugins, regress, tables
from harness.artifacts import OutputError, check_output_folder, write_run_folder
from harness.experiment import (
    build_setup,
    certificate_report_for,
    compare_scenario,
    describe_setup,
    lipschitz_estimates,
    reference_poses,
    robustness_certificate,
    run_scenario,
    tracking_run_metrics,
    tracking_words,
)
from harness.formation import FormationScenarioError
from harness.metrics import tail_metrics
from harness.regress import scenarios_with_goldens
from harness.scenario import (
    Scenario,
    ScenarioError,
    list_scenarios,
    load_scenario,
    parse_override,
)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

PROG = "rhc-harness"

TRACEBACK_ENV = "RHC_TRACEBACK"
"""Set to a non-empty value to let an unexpected exception's traceback through (for bug reports)."""

LEAF_COMMANDS: tuple[str, ...] = ("harness.sweeps.cli", "harness.bench.cli", "harness.report.cli")
"""Modules whose ``add_command(subparsers)`` adds a subcommand (``sweep``, ``bench``,
``report``)."""

RUN_OPTIONS: tuple[str, ...] = ("harness.video.cli", "harness.report.cli")
"""Modules whose ``add_options(parser)`` extends ``run`` / ``compare`` and whose
``after_run(args, scenario, logs, out_dir)`` acts on the finished run folder, in this order
(the report links the video written before it)."""

FORMATION_OPTIONS: tuple[str, ...] = ("harness.video.formation_cli",)
"""Modules whose ``check_formation_options(args, scenario)`` and
``after_formation(args, scenario, records, out_dir)`` honour the filming options of
:data:`RUN_OPTIONS` on a formation scenario's ``run`` / ``compare``
(:mod:`harness.formation_commands`)."""

OVERLAY_OPTIONS: tuple[str, ...] = ("harness.report.cli",)
"""Modules whose ``add_overlay_options(parser)`` extends ``overlay`` and whose
``after_overlay(args, out_dir)`` acts on the finished overlay folder (``--report``)."""

DEFAULT_RUNS_DIR = Path("runs")
"""Default root of run folders: ``runs/<scenario>/<mode>_seed<S>`` or ``compare_seed<S>``."""


REFERENCE_SAMPLES = 600
"""Samples of a tracking scenario's reference path over the run in the figures."""


class UsageError(Exception):
    """Bad command-line usage detected after parsing (exit code 2)."""


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def _err(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def _load(name: str, args: argparse.Namespace | None = None) -> Scenario:
    """The scenario ``name`` with the command's ``--set`` overrides (when it takes them)."""
    pairs = getattr(args, "set", None) or []
    return load_scenario(name, dict(parse_override(text) for text in pairs))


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


def run_metrics(scenario: Scenario, log: Any, r: float | None = None) -> dict[str, float]:
    """All metrics of one run (:func:`harness.metrics.summarize` with the scenario's weights).

    ``r`` is the radius of ``B_r`` (chapter-3 certificate) for the ball metrics, or None.
    A tracking scenario (``harness.experiment.is_tracking``) also gets the tracking metrics
    (``harness.experiment.tracking_run_metrics``).
    """
    out = dict(metrics.summarize(log, scenario.ocp.Q_array, scenario.ocp.R_array, r=r))
    out.update(tracking_run_metrics(scenario, log) or {})
    return out


def _certificate(scenario: Scenario, logs: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """Chapter-3 certificate when the scenario has ``[robustness]``: ``(primary, reports)``.

    ``primary`` is the certificate of ``robustness.region_radius`` with the sampled ``K_J``
    (its ``r`` feeds the ball metrics); ``reports`` maps each mode to its
    ``CertificateReport`` (every region, closed-form LQ and sampled ``K_J``). Both None /
    empty without ``[robustness]``.
    """
    if scenario.robustness is None:
        return None, {}
    setup = build_setup(scenario)
    primary = robustness_certificate(setup, scenario.seed)
    estimates = lipschitz_estimates(setup, scenario.seed)
    reports = {mode: certificate_report_for(setup, log, estimates) for mode, log in logs.items()}
    return primary, reports


def _figures(scenario: Scenario, logs: Mapping[str, Any], r: float | None = None) -> dict[str, Any]:
    """PNG figures for the run folder from ``harness.plots`` (name -> matplotlib Figure)."""
    from harness import plots

    path = reference_poses(scenario, np.linspace(0.0, scenario.run.duration, REFERENCE_SAMPLES))
    reference = None if path is None else path[:, :2]
    figs = dict(plots.run_figures(logs, scenario=scenario, r=r, reference=reference))
    figs.update(plots.signal_figures(logs, scenario=scenario))
    return figs


def _tables(
    title: str,
    logs: Mapping[str, Any],
    metrics: Mapping[str, Mapping[str, float]],
    Q: Any,
    R: Any,
    tracking: str | None = None,
) -> dict[str, str]:
    """Print the results and per-window tables; return them as run-folder files.

    ``tracking``: the reference in words for a tracking scenario; then ``results_table.md``
    / ``.csv`` hold the tracking table (already printed) and there is no window table.
    """
    if tracking is not None:
        th, tr = tables.tracking_rows(metrics)
        md = (
            f"# {title}\n\nTracking metrics against {tracking} (harness.metrics."
            "tracking_summary).\n\n" + tables.tracking_markdown(metrics)
        )
        return {"results_table.md": md, "results_table.csv": tables.csv_table(th, tr)}
    rh, rr = tables.results_rows(logs, metrics)
    wh, wr = tables.window_rows(logs, Q, R)
    print(f"\nresults (tail metrics over the last {tables.TAIL_SECONDS:g} s):")
    print(tables.plain_table(rh, rr))
    print(
        f"\noscillation amplitude (half peak-to-peak) per {tables.WINDOW_SECONDS:g} s window and "
        "the cost in it:"
    )
    print(tables.plain_table(wh, wr))
    md = (
        f"# {title}\n\n"
        f"Tail metrics over the last {tables.TAIL_SECONDS:g} s of the run.\n\n"
        + tables.markdown_table(rh, rr)
        + f"\nOscillation amplitude (half peak-to-peak) per {tables.WINDOW_SECONDS:g} s window and "
        "the integrated cost in the window.\n\n" + tables.markdown_table(wh, wr)
    )
    return {
        "results_table.md": md,
        "results_table.csv": tables.csv_table(rh, rr),
        "windows.csv": tables.csv_table(wh, wr),
    }


def _announce(scenario: Scenario, modes: Sequence[str], seed: int, out: Path) -> None:
    print(
        f"{PROG}: running {scenario.name} ({', '.join(modes)}) seed {seed} -> {out}",
        file=sys.stderr,
        flush=True,
    )


def _out_dir(args: argparse.Namespace, scenario: Scenario, leaf: str) -> Path:
    out = Path(args.out) if args.out else DEFAULT_RUNS_DIR / scenario.name / leaf
    return _checked_out(out, bool(args.force))


def _checked_out(out: Path, force: bool) -> Path:
    """``out`` checked before anything is simulated (``harness.artifacts.check_output_folder``)."""
    try:
        return check_output_folder(out, force)
    except FileExistsError:
        raise UsageError(f"output folder {out} exists; pass --force to replace it") from None


def _finish(
    args: argparse.Namespace, scenario: Scenario, logs: Mapping[str, Any], out: Path
) -> int:
    """Metrics and results tables, certificate, run folder, post-run hooks; exit 1 when a
    run failed."""
    print(f"{scenario.name}  seed {scenario.seed}")
    cert, reports = _certificate(scenario, logs)
    r = None if cert is None or not math.isfinite(cert.r) else float(cert.r)
    metrics = {mode: run_metrics(scenario, log, r) for mode, log in logs.items()}
    for mode, log in logs.items():
        metrics[mode].update(tail_metrics(log.t, log.x, log.state_names, tables.TAIL_SECONDS))
    if cert is not None:
        for row in metrics.values():
            row.update(certificate_K_J=float(cert.K_J), certificate_r=float(cert.r))
    tracking = tracking_words(scenario)
    if tracking is None:
        print(tables.format_table(metrics))
    else:
        print(f"tracking metrics against {tracking}:")
        print(tables.tracking_text(metrics))
    files = _tables(
        f"{scenario.name}, seed {scenario.seed}",
        logs,
        metrics,
        scenario.ocp.Q_array,
        scenario.ocp.R_array,
        tracking,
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
    for module_name in RUN_OPTIONS:
        result = importlib.import_module(module_name).after_run(args, scenario, logs, out)
        if result:
            code = max(code, int(result))
    return code


# --------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------


def _cmd_list(args: argparse.Namespace) -> int:
    if args.plugins:
        return _list_plugins()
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
    for name, kind, mark, summary in formation_commands.list_rows():
        print(f"{name:<{width}}  {kind:<12} {mark:<6}  {summary}")
    return EXIT_OK


def _list_plugins() -> int:
    """``list --plugins``: every plugin (Python registrations and installed entry points)."""
    rows = plugins.describe_plugins()
    if not rows:
        groups = ", ".join(plugins.GROUPS.values())
        print(f"no plugins: none registered, no installed entry points in {groups}")
        return EXIT_OK
    width = max(len(name) for _, name, _ in rows)
    for kind, name, source in rows:
        print(f"{kind:<12} {name:<{width}}  {source}")
    return EXIT_OK


def _cmd_show(args: argparse.Namespace) -> int:
    if formation_commands.is_formation(args.scenario):
        return formation_commands.show(args)
    scenario = _load(args.scenario, args)
    sys.stdout.write(scenario.to_toml())
    sys.stdout.write("\n" + "".join(f"# {line}\n" for line in describe_setup(scenario)))
    return EXIT_OK


def _check_run_options(args: argparse.Namespace, scenario: Scenario) -> None:
    """Before any run: the :data:`RUN_OPTIONS` modules' ``check_options`` (a UsageError)."""
    for module_name in RUN_OPTIONS:
        check = getattr(importlib.import_module(module_name), "check_options", None)
        problem = check(args, scenario) if check is not None else None
        if problem:
            raise UsageError(problem)


def _formation_hooks() -> list[Any]:
    return [importlib.import_module(name) for name in FORMATION_OPTIONS]


def _cmd_run(args: argparse.Namespace) -> int:
    if formation_commands.is_formation(args.scenario):
        modes = [args.mode] if args.mode else None
        return formation_commands.run(args, modes, _formation_hooks())
    scenario = _load(args.scenario, args)
    mode = args.mode or scenario.modes[0]
    seed = scenario.seed if args.seed is None else args.seed
    scenario = scenario.with_overrides(modes=[mode], seed=seed)
    _check_run_options(args, scenario)
    out = _out_dir(args, scenario, f"{mode}_seed{seed}")
    _announce(scenario, (mode,), seed, out)
    factory = _progress_factory(args.quiet, scenario.run.duration)
    log = run_scenario(scenario, mode, seed, progress=factory(mode))
    return _finish(args, scenario, {mode: log}, out)


def _cmd_compare(args: argparse.Namespace) -> int:
    if formation_commands.is_formation(args.scenario):
        return formation_commands.run(args, _parse_modes(args.modes), _formation_hooks())
    scenario = _load(args.scenario, args)
    modes = _parse_modes(args.modes) or scenario.modes
    seed = scenario.seed if args.seed is None else args.seed
    scenario = scenario.with_overrides(modes=modes, seed=seed)
    _check_run_options(args, scenario)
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
    specs = [parse_overlay_spec(text) for text in args.runs]
    labels = [label for _, _, label in specs]
    if len(set(labels)) != len(labels):
        raise UsageError(f"overlay labels must be distinct, got {labels}; name them MODE=LABEL")
    loaded = {name: _load(name, args) for name, _, _ in specs}  # every file validated first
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
    out = _checked_out(Path(args.out), bool(args.force))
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
        metrics[label].update(tail_metrics(log.t, log.x, log.state_names, tables.TAIL_SECONDS))
        runs.append({"label": label, "scenario": name, "mode": mode, "seed": seed})
    print(tables.format_table(metrics))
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
    code = EXIT_FAILED if failed else EXIT_OK
    for module_name in OVERLAY_OPTIONS:
        code = max(code, int(importlib.import_module(module_name).after_overlay(args, out) or 0))
    return code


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
    for module_name in OVERLAY_OPTIONS:
        importlib.import_module(module_name).add_overlay_options(p)
    p.set_defaults(handler=_cmd_overlay)


def _cmd_regress(args: argparse.Namespace) -> int:
    goldens_dir = Path(args.goldens) if args.goldens else regress.GOLDENS_DIR
    if args.scenarios:
        formations = [n for n in args.scenarios if formation_commands.is_formation(n)]
        names = [n for n in args.scenarios if n not in formations]
    else:
        names = regress.scenarios_with_goldens(goldens_dir)
        formations = regress.formation_names_with_goldens(goldens_dir)
    if not names and not formations:
        _err(f"no goldens in {goldens_dir}; bless scenarios with: {PROG} regress --bless NAME")
        return EXIT_USAGE
    scenarios = [_load(name) for name in names]  # every file validated before any run
    formation_scenarios = formation_commands.load_all(formations)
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
    if formation_scenarios:
        code = max(
            code,
            formation_commands.regress_formations(formation_scenarios, args.bless, goldens_dir),
        )
    return code


def _register_list(subparsers: Any) -> None:
    p = subparsers.add_parser("list", help="list the scenario library (or --plugins)")
    p.add_argument(
        "--plugins", action="store_true", help="list the installed and registered plugins instead"
    )
    p.set_defaults(handler=_cmd_list)


PLUGIN_COMMANDS = ("list", "show", "run", "compare", "overlay", "regress", "sweep")
"""Commands that take ``--plugin MODULE`` (repeatable): the modules scenario files may use."""


SET_COMMANDS = ("show", "run", "compare", "overlay", "sweep")
"""Commands that take ``--set PATH=VALUE`` (repeatable): change a field before validation."""


def add_set_option(p: argparse.ArgumentParser) -> None:
    """``--set PATH=VALUE`` (repeatable), read by :func:`harness.scenario.parse_override`."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="set a scenario field before validation, e.g. --set run.duration=2.0 "
        '(repeatable; VALUE is TOML: 0.5, [1.0, 2.0], "rk4"; a bare word is a string)',
    )


def _add_plugin_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE (a module name or a .py file) and let scenario files use its "
        "functions (repeatable); scenario files never import code themselves",
    )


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
    p.set_defaults(handler=_cmd_run)
    return p


def _register_compare(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "compare", help="run several modes on identical disturbances and write one folder"
    )
    _add_run_options(p)
    p.add_argument(
        "--modes", default=None, help="comma-separated modes (default: the scenario's modes)"
    )
    p.set_defaults(handler=_cmd_compare)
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser: the core commands, :data:`LEAF_COMMANDS` and :data:`RUN_OPTIONS`."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Receding horizon control testbed: scenarios, runs, goldens."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    _register_list(subparsers)
    _register_show(subparsers)
    run_parsers = (_register_run(subparsers), _register_compare(subparsers))
    _register_regress(subparsers)
    _register_overlay(subparsers)
    for module_name in LEAF_COMMANDS:
        importlib.import_module(module_name).add_command(subparsers)
    for module_name in RUN_OPTIONS:
        module = importlib.import_module(module_name)
        for run_parser in run_parsers:
            module.add_options(run_parser)
    for command in PLUGIN_COMMANDS:
        _add_plugin_option(subparsers.choices[command])
    for command in SET_COMMANDS:
        add_set_option(subparsers.choices[command])
    return parser


def _load_plugins(specs: Sequence[str]) -> None:
    """Import the ``--plugin`` modules (a failure is one UsageError line)."""
    if not specs:
        return
    try:
        plugins.load_plugins(list(specs))
    except plugins.PluginError as err:
        raise UsageError(str(err)) from None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring)."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        _load_plugins(getattr(args, "plugin", None) or [])
        return int(args.handler(args))
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; no partial run folder was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ScenarioError, FormationScenarioError) as err:
        _err(str(err))
        return EXIT_USAGE
    except UsageError as err:
        _err(str(err))
        return EXIT_USAGE
    except OutputError as err:
        _err(str(err))
        return err.exit_code
    except FileExistsError as err:
        _err(f"{err}; pass --force to replace it")
        return EXIT_USAGE
    except Exception as err:  # unforeseen: one line; the traceback on request
        if os.environ.get(TRACEBACK_ENV):
            raise
        _err(f"unexpected {type(err).__name__}: {err} (set {TRACEBACK_ENV}=1 for the traceback)")
        return EXIT_FAILED
