"""Run folders: everything one run or comparison produced, written atomically.

Layout of ``<out>/``:

=========================== =================================================================
``scenario.toml``           the resolved scenario (defaults filled in), TOML
``scenario.json``           the same as JSON
``trajectories_<mode>.npz`` the mode's :class:`~harness.runner.RunLog` (``RunLog.load_npz``)
``steps_<mode>.csv``        per-period table (``RunLog.to_step_table``)
``metrics.json``            ``{mode: {metric: value}}``; non-finite values are ``null``
``<figure>.png``            one PNG per figure
``manifest.json``           format tag, modes, figure names, failures, file list
=========================== =================================================================

Atomicity: everything is first written to the sibling ``<out>.tmp-<pid>``, which is renamed to
``<out>`` only when complete. On any exception (``KeyboardInterrupt`` included) the temporary
folder is removed and no partial ``<out>`` exists. An existing ``<out>`` is refused unless
``force=True``; then it is replaced only after the new folder is complete (moved aside to
``<out>.old-<pid>``, the new one renamed in, the old one deleted).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.metrics import as_json_ready
from harness.runner import RunLog
from harness.typed_toml import plain, to_toml

__all__ = ["FORMAT", "load_run_folder", "write_run_folder"]

FORMAT = "rhc-run/1"
"""Format tag written to ``manifest.json``."""

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
_PNG_DPI = 120


def _check_name(what: str, name: str) -> str:
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or name.endswith("."):
        raise ValueError(
            f"{what} name {name!r} cannot be used in a file name; use letters, digits and _.+-"
        )
    return name


def _json_safe(value: Any) -> Any:
    """Plain JSON values; non-finite floats become None (strict JSON has no NaN)."""
    value = plain(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def _write_text(path: Path, text: str) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def _write_contents(
    folder: Path,
    resolved_scenario: Mapping[str, Any],
    logs: Mapping[str, RunLog],
    metrics: Mapping[str, Mapping[str, float]],
    figures: Mapping[str, Any],
    extra_files: Mapping[str, str] | None = None,
) -> None:
    folder.mkdir()
    scenario = plain(dict(resolved_scenario))
    _write_text(folder / "scenario.toml", to_toml(scenario))
    _write_text(
        folder / "scenario.json", json.dumps(_json_safe(scenario), indent=2, allow_nan=False)
    )
    for mode, log in logs.items():
        log.save_npz(folder / f"trajectories_{mode}.npz")
        log.to_step_table().to_csv(folder / f"steps_{mode}.csv")
    metrics_out = {str(mode): as_json_ready(values) for mode, values in metrics.items()}
    _write_text(folder / "metrics.json", json.dumps(metrics_out, indent=2, allow_nan=False))
    for name, fig in figures.items():
        fig.savefig(folder / f"{name}.png", dpi=_PNG_DPI, format="png")
    for name, text in (extra_files or {}).items():
        _write_text(folder / name, text)
    manifest = {
        "format": FORMAT,
        "modes": list(logs),
        "figures": list(figures),
        "failures": {
            mode: None
            if log.failure is None
            else {"time": log.failure.time, "cause": log.failure.cause}
            for mode, log in logs.items()
        },
        "files": sorted(p.name for p in folder.iterdir()) + ["manifest.json"],
    }
    _write_text(folder / "manifest.json", json.dumps(_json_safe(manifest), indent=2))


def write_run_folder(
    out_dir: str | Path,
    resolved_scenario: Mapping[str, Any],
    logs: Mapping[str, RunLog],
    metrics: Mapping[str, Mapping[str, float]],
    figures: Mapping[str, Any],
    force: bool = False,
    extra_files: Mapping[str, str] | None = None,
) -> Path:
    """Write a run folder atomically (see the module docstring for layout and guarantees).

    Args:
        out_dir: Target folder; its parent is created when missing.
        resolved_scenario: The scenario with defaults filled in (nested plain values).
        logs: ``mode -> RunLog``.
        metrics: ``mode -> {name: value}`` (e.g. :func:`harness.metrics.summarize`).
        figures: ``name -> matplotlib Figure``, written as ``<name>.png``.
        force: Replace an existing ``out_dir`` (only once the new folder is complete).
        extra_files: ``file name -> text`` of further files (reports, tables) written into
            the folder with the rest; names must be plain file names.

    Returns:
        The target path.

    Raises:
        FileExistsError: ``out_dir`` exists and ``force`` is False.
        ValueError: A mode or figure name unusable as a file name, or metrics for a mode
            without a log.
    """
    target = Path(out_dir)
    for mode in logs:
        _check_name("mode", mode)
    for name in figures:
        _check_name("figure", name)
    for name in extra_files or {}:
        _check_name("file", name)
    extra = sorted(set(metrics) - set(logs))
    if extra:
        raise ValueError(f"metrics given for mode(s) {extra} that have no log; logs: {list(logs)}")
    if target.exists() and not force:
        raise FileExistsError(f"run folder {target} exists; pass force=True to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    pid = os.getpid()
    tmp = target.with_name(f"{target.name}.tmp-{pid}")
    old = target.with_name(f"{target.name}.old-{pid}")
    for stale in (tmp, old):
        if stale.exists():
            shutil.rmtree(stale)
    moved_old = False
    try:
        _write_contents(tmp, resolved_scenario, logs, metrics, figures, extra_files)
        if target.exists():
            os.replace(target, old)
            moved_old = True
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if moved_old and not target.exists():
            os.replace(old, target)  # put the previous folder back
        raise
    if moved_old:
        shutil.rmtree(old, ignore_errors=True)
    return target


def load_run_folder(path: str | Path) -> dict[str, Any]:
    """Read a run folder back.

    Returns:
        ``{"scenario": dict (from scenario.json), "logs": {mode: RunLog},
        "metrics": {mode: {name: float}} (null -> nan), "manifest": dict}``.
    """
    folder = Path(path)
    manifest_path = folder / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{folder} is not a run folder (no manifest.json)")
    manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    if manifest.get("format") != FORMAT:
        raise ValueError(
            f"{folder}: run folder format {manifest.get('format')!r}, expected {FORMAT!r}"
        )
    metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    return {
        "scenario": json.loads((folder / "scenario.json").read_text(encoding="utf-8")),
        "logs": {m: RunLog.load_npz(folder / f"trajectories_{m}.npz") for m in manifest["modes"]},
        "metrics": {
            mode: {k: (math.nan if v is None else float(v)) for k, v in values.items()}
            for mode, values in metrics.items()
        },
        "manifest": manifest,
    }
