"""The formation scenarios' paths of ``rhc-harness run``, ``compare``, ``show``, ``list`` and
``regress`` (:mod:`harness.cli` sends a scenario argument here when
:func:`harness.formation_runs.is_formation` says it is one).

``run NAME [--mode M]`` and ``compare NAME [--modes A,B]`` run the modes on one seed
(``--seed``, default the scenario's first), each on a fresh plant with the same draws, and
write the run folder ``runs/<name>/<mode>_seed<S>`` or ``compare_seed<S>`` (``--out``,
``--force`` as for any scenario; written atomically by :func:`harness.artifacts.write_run_folder`):
``scenario.toml`` / ``.json`` (resolved), ``trajectories_<mode>.npz`` (every physics step and
the period samples), ``steps_<mode>.csv`` (per period and rover), ``metrics.json``,
``results_table.md`` / ``.csv``, ``rovers.csv``, the figures of :mod:`harness.formation_plots`
and ``manifest.json``. ``--set PATH=VALUE`` changes a field before validation. The filming
options reach the run through the hooks :mod:`harness.cli` passes in (its table
``FORMATION_OPTIONS``); ``--report`` has no formation page and is refused before the run.

Bad input is one line: :class:`FormationUsageError` (a subclass of
:class:`~harness.formation.FormationScenarioError`, which the command line reports with exit
code 2).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from harness import regress
from harness.artifacts import check_output_folder, write_run_folder
from harness.formation import FormationScenario, FormationScenarioError, list_formations
from harness.formation_runs import (
    check_modes,
    folder_files,
    is_formation,
    load_formation_with,
    record_formation,
    record_metrics,
    resolved_formation,
)
from harness.scenario import parse_override
from harness.typed_toml import to_toml

__all__ = [
    "FormationUsageError",
    "is_formation",
    "list_rows",
    "load_all",
    "regress_formations",
    "run",
    "show",
]

PROG = "rhc-harness"


class FormationUsageError(FormationScenarioError):
    """An option that a formation scenario cannot honour; the message is one line."""


Hook = Any
"""A filming module: ``check_formation_options(args, scenario) -> problem or None`` and
``after_formation(args, scenario, records, out_dir) -> exit code``."""


def load(args: argparse.Namespace) -> FormationScenario:
    """The formation scenario of ``args.scenario`` with its ``--set`` overrides."""
    pairs = getattr(args, "set", None) or []
    overrides = {}
    for text in pairs:
        try:
            path, value = parse_override(text)
        except ValueError as err:
            raise FormationUsageError(str(err)) from None
        overrides[path] = value
    return load_formation_with(args.scenario, overrides)


def show(args: argparse.Namespace) -> int:
    """``show NAME``: the resolved formation scenario as TOML."""
    sys.stdout.write(to_toml(resolved_formation(load(args))))
    return 0


def run(args: argparse.Namespace, modes: Sequence[str] | None, hooks: Sequence[Hook]) -> int:
    """``run`` / ``compare`` of a formation scenario; returns the exit code (1: a run failed
    or a hook failed).

    Args:
        args: The parsed command line (``scenario``, ``seed``, ``out``, ``force``, the
            filming options).
        modes: The modes asked for (None: ``run``: the first; ``compare``: all the
            scenario's).
        hooks: The filming modules (see :data:`Hook`).
    """
    scenario = load(args)
    if getattr(args, "report", False):
        raise FormationUsageError(
            f"{scenario.source}: --report: a formation scenario has no HTML report (its run "
            "folder holds the metrics, tables and figures); run it without --report"
        )
    compare = getattr(args, "command", "") == "compare"
    if modes is None:
        modes = scenario.run.modes if compare else scenario.run.modes[:1]
    check_modes(scenario, modes)
    for hook in hooks:
        problem = hook.check_formation_options(args, scenario)
        if problem:
            raise FormationUsageError(problem)
    seed = scenario.run.seeds[0] if args.seed is None else int(args.seed)
    leaf = f"compare_seed{seed}" if compare else f"{modes[0]}_seed{seed}"
    out = Path(args.out) if args.out else Path("runs") / scenario.name / leaf
    try:
        check_output_folder(out, bool(args.force))
    except FileExistsError:
        raise FormationUsageError(
            f"output folder {out} exists; pass --force to replace it"
        ) from None
    print(
        f"{PROG}: running {scenario.name} ({', '.join(modes)}) seed {seed} -> {out}",
        file=sys.stderr,
        flush=True,
    )
    records = {}
    for mode in modes:
        records[mode] = record_formation(scenario, mode, seed)
        if not getattr(args, "quiet", False):
            print(f"{PROG}: {mode} done", file=sys.stderr, flush=True)
    return finish(args, scenario, seed, records, out, hooks)


def finish(
    args: argparse.Namespace,
    scenario: FormationScenario,
    seed: int,
    records: dict[str, Any],
    out: Path,
    hooks: Sequence[Hook],
) -> int:
    """Metrics, tables, figures, the run folder, then the hooks; the exit code."""
    from harness.formation_plots import formation_figures

    metrics = {mode: record_metrics(rec) for mode, rec in records.items()}
    n = scenario.formation.n_rovers
    files, printed = folder_files(f"{scenario.name}, seed {seed}", metrics, n)
    print(f"{scenario.name}  seed {seed}  ({n} rovers)")
    print(printed)
    resolved = resolved_formation(scenario)
    resolved["run"]["seeds"] = [seed]
    resolved["run"]["modes"] = list(records)
    figures = formation_figures(records, scenario.formation.safe_distance)
    write_run_folder(
        out, resolved, records, metrics, figures, force=bool(args.force), extra_files=files
    )
    print(f"wrote {out}")
    code = 0
    for mode, rec in records.items():
        if rec.failure is not None:
            print(
                f"{PROG}: error: run {mode!r} failed at t = {rec.failure.time:.3f} s: "
                f"{rec.failure.cause}",
                file=sys.stderr,
            )
            code = 1
    for hook in hooks:
        code = max(code, int(hook.after_formation(args, scenario, records, out) or 0))
    return code


def list_rows() -> list[tuple[str, str, str, str]]:
    """``(name, kind, golden mark, first description line)`` of every formation scenario
    (an invalid file: ``INVALID: <why>``)."""
    goldens = set(regress.formation_names_with_goldens())
    rows = []
    for name in list_formations():
        try:
            scenario = load_formation_with(name)
            summary = scenario.description.strip().splitlines()[0] if scenario.description else ""
        except FormationScenarioError as err:
            summary = f"INVALID: {err}"
        rows.append((name, "formation", "golden" if name in goldens else "", summary))
    return rows


def load_all(names: Sequence[str]) -> list[FormationScenario]:
    """The formation scenarios ``names`` (every file validated before any run)."""
    return [load_formation_with(name) for name in names]


def regress_formations(
    scenarios: Sequence[FormationScenario],
    bless: bool,
    goldens_dir: Path,
    out: Callable[[str], None] = print,
) -> int:
    """``regress`` (or ``--bless``) of formation scenarios; the exit code (1: a mismatch or
    a missing golden)."""
    code = 0
    for scenario in scenarios:
        if bless:
            golden = regress.bless_formation(scenario, goldens_dir)
            path = regress.golden_path(scenario.name, regress.formation_golden_dir(goldens_dir))
            out(f"blessed {path} (seed {golden.seed})")
            for mode, values in golden.values.items():
                shown = "  ".join(f"{q} {v:.6g}" for q, v in sorted(values.items()))
                out(f"  {mode:<17} {shown}")
            continue
        try:
            report = regress.check_formation(scenario, goldens_dir)
        except FileNotFoundError:
            print(
                f"{PROG}: error: formation scenario {scenario.name!r} has no golden in "
                f"{regress.formation_golden_dir(goldens_dir)}; create it with: {PROG} regress "
                f"--bless {scenario.name}",
                file=sys.stderr,
            )
            code = 1
            continue
        out(f"{scenario.name}: {'ok' if report.ok else 'MISMATCH'}")
        for problem in report.problems:
            out(f"  FAIL {problem}")
        for comparison in report.comparisons:
            out(f"  {comparison.describe()}")
        if not report.ok:
            code = 1
    return code
