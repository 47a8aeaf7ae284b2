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

Safety of the output path (:func:`check_output_folder`, called by the command line before
anything is simulated and again by :func:`write_run_folder`):

* ``force`` replaces only a folder this tool made: one whose ``manifest.json`` is a run or
  overlay folder's (format :data:`FORMAT`) or a sweep folder's (see :func:`tool_folder_kind`),
  or an empty folder. Anything else is refused (:class:`OutputRefused`).
* ``.``, ``..``, an existing file, and a path under an existing file are refused.
* The folder that will hold ``<out>`` (its parent, or the nearest existing ancestor) must accept
  a new entry: a probe directory is created and removed there; a read-only or
  permission-denied location is an :class:`OutputError` before the run.
* Leftovers of a killed writer (a sibling ``<out>.tmp-<pid>`` or ``<out>.old-<pid>`` whose
  process is gone) are cleaned first: a temporary folder is removed; a moved-aside previous
  folder is put back when ``<out>`` is missing (it is the last complete result), else removed.
* Errors while writing (disk full, permission) become one :class:`OutputError` naming the
  path, the file being written and the cause; the temporary folder is removed.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harness.figure_writing import save_figures
from harness.metrics import as_json_ready
from harness.typed_toml import plain, to_toml

if TYPE_CHECKING:
    from harness.runner import RunLog

__all__ = [
    "FORMAT",
    "OutputError",
    "OutputRefused",
    "check_output_folder",
    "clean_stale_siblings",
    "error_cause",
    "load_run_folder",
    "pid_alive",
    "tool_folder_kind",
    "write_run_folder",
]

FORMAT = "rhc-run/1"
"""Format tag written to ``manifest.json``."""

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
_PNG_DPI = 120


class OutputError(Exception):
    """An output path cannot be written (read-only, permission, disk full); exit code 1.

    The message is one line naming the path and the cause.
    """

    exit_code = 1


class OutputRefused(OutputError):
    """An output path that must not be used as given (``.``, a file, a folder this tool did
    not make); exit code 2 (bad usage)."""

    exit_code = 2


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return False
    return True


def tool_folder_kind(path: str | Path) -> str | None:
    """``"run"`` (a run or overlay folder), ``"sweep"``, or None for anything else.

    A run folder's ``manifest.json`` carries ``format`` = :data:`FORMAT`; a sweep folder's
    (written by ``harness.sweeps``) an integer ``format`` with the keys ``fingerprint``,
    ``points`` and ``seeds``.
    """
    manifest = Path(path) / "manifest.json"
    try:
        data = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    if data.get("format") == FORMAT:
        return "run"
    if isinstance(data.get("format"), int) and {"fingerprint", "points", "seeds"} <= set(data):
        return "sweep"
    return None


def error_cause(err: BaseException) -> str:
    """An error as one short phrase: ``"[Errno 28] No space left on device"`` for an OSError
    (without its file name, which messages name separately), else ``"Type: message"``."""
    if isinstance(err, OSError) and err.strerror:
        return f"[Errno {err.errno}] {err.strerror}" if err.errno else err.strerror
    return f"{type(err).__name__}: {err}"


_STALE = re.compile(r"\.(tmp|old)-(\d+)")


def clean_stale_siblings(target: str | Path) -> list[Path]:
    """Remove what a killed writer of ``target`` left: ``<target>.tmp-<pid>`` folders of dead
    processes; a dead writer's ``<target>.old-<pid>`` is renamed back to ``target`` when that
    is missing (it is the previous complete folder), else removed.

    Returns:
        The leftovers handled.
    """
    target = Path(target)
    parent = target.parent
    if not target.name or not parent.is_dir():
        return []
    handled = []
    try:
        entries = sorted(parent.iterdir())
    except OSError:
        return []
    for entry in entries:
        if not entry.name.startswith(target.name):
            continue
        m = _STALE.fullmatch(entry.name[len(target.name) :])
        if m is None or pid_alive(int(m.group(2))) and int(m.group(2)) != os.getpid():
            continue
        if m.group(1) == "old" and not target.exists():
            os.replace(entry, target)
        else:
            shutil.rmtree(entry, ignore_errors=True)
        handled.append(entry)
    return handled


def check_output_folder(out_dir: str | Path, force: bool = False) -> Path:
    """Check before anything runs that ``out_dir`` can become a run folder (module docstring).

    Returns:
        ``out_dir`` as a Path.

    Raises:
        OutputRefused: ``.``/``..``/a root, an existing file, a path under a file, or an
            existing non-empty folder this tool did not make (with or without ``force``).
        FileExistsError: ``out_dir`` exists and ``force`` is False.
        OutputError: The location cannot take a new folder (read-only, no permission).
    """
    target = Path(out_dir)
    if target.name in ("", ".", ".."):
        raise OutputRefused(
            f"output folder {str(out_dir)!r} names an existing directory itself; "
            "give a new folder name, e.g. --out runs/my_run"
        )
    ancestor = target.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputRefused(f"output folder {target}: {ancestor} is a file, not a folder")
    clean_stale_siblings(target)
    if target.exists() or target.is_symlink():
        if not target.is_dir():
            raise OutputRefused(f"output folder {target} is an existing file, not a folder")
        _check_replaceable(target)
        if not force:
            raise FileExistsError(f"run folder {target} exists; pass force=True to replace it")
    try:
        probe = tempfile.mkdtemp(prefix=".rhc-probe-", dir=ancestor)
        os.rmdir(probe)
    except OSError as err:
        raise OutputError(
            f"cannot write output folder {target}: {ancestor}: {error_cause(err)}"
        ) from None
    return target


def _check_replaceable(target: Path) -> None:
    """Raise OutputRefused unless ``target`` is empty or a folder this tool made."""
    if tool_folder_kind(target) is not None:
        return
    try:
        names = sorted(p.name for p in target.iterdir())
    except OSError as err:
        raise OutputError(f"cannot read output folder {target}: {error_cause(err)}") from None
    if not names:
        return
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    entries = "1 entry" if len(names) == 1 else f"{len(names)} entries"
    raise OutputRefused(
        f"refusing to replace {target}: it holds no manifest of a run, overlay or sweep of "
        f"this tool ({entries}: {shown}); choose another folder or remove it yourself"
    )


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


class _Writing:
    """The file being written (named in an error message)."""

    def __init__(self) -> None:
        self.name = ""

    def __call__(self, name: str) -> str:
        self.name = name
        return name


def _write_contents(
    folder: Path,
    resolved_scenario: Mapping[str, Any],
    logs: Mapping[str, RunLog],
    metrics: Mapping[str, Mapping[str, float]],
    figures: Mapping[str, Any],
    extra_files: Mapping[str, str] | None = None,
    at: _Writing | None = None,
) -> None:
    at = _Writing() if at is None else at
    folder.mkdir()
    scenario = plain(dict(resolved_scenario))
    _write_text(folder / at("scenario.toml"), to_toml(scenario))
    _write_text(
        folder / at("scenario.json"), json.dumps(_json_safe(scenario), indent=2, allow_nan=False)
    )

    def write_logs_and_metrics() -> None:
        for mode, log in logs.items():
            log.save_npz(folder / at(f"trajectories_{mode}.npz"))
            log.to_step_table().to_csv(folder / at(f"steps_{mode}.csv"))
        metrics_out = {str(mode): as_json_ready(values) for mode, values in metrics.items()}
        text = json.dumps(metrics_out, indent=2, allow_nan=False)
        _write_text(folder / at("metrics.json"), text)

    save_figures(figures, folder, _PNG_DPI, at, meanwhile=write_logs_and_metrics)
    for name, text in (extra_files or {}).items():
        _write_text(folder / at(name), text)
    at("manifest.json")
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
        OutputRefused, OutputError: See :func:`check_output_folder`; OutputError also for an
            error while writing (the temporary folder removed, a replaced folder kept).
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
    check_output_folder(target, force)
    pid = os.getpid()
    tmp = target.with_name(f"{target.name}.tmp-{pid}")
    old = target.with_name(f"{target.name}.old-{pid}")
    moved_old = False
    at = _Writing()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        _write_contents(tmp, resolved_scenario, logs, metrics, figures, extra_files, at)
        if target.exists():
            at("(moving the previous folder aside)")
            os.replace(target, old)
            moved_old = True
        at("(renaming the finished folder into place)")
        os.replace(tmp, target)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if moved_old and not target.exists():
            os.replace(old, target)  # put the previous folder back
        if isinstance(err, OSError):
            where = f" ({at.name})" if at.name else ""
            raise OutputError(
                f"cannot write run folder {target}{where}: {error_cause(err)}; "
                + ("the previous folder is kept" if target.exists() else "no folder was left")
            ) from None
        raise
    if moved_old:
        shutil.rmtree(old, ignore_errors=True)
    return target


def _read_json(path: Path) -> Any:
    """A JSON file of a run folder; a missing or malformed one is a ValueError naming it."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: unreadable ({err}); expected this tool's JSON") from None


def load_run_folder(path: str | Path) -> dict[str, Any]:
    """Read a run folder back.

    Returns:
        ``{"scenario": dict (from scenario.json), "logs": {mode: RunLog},
        "metrics": {mode: {name: float}} (null -> nan), "manifest": dict}``.

    Raises:
        FileNotFoundError: no ``manifest.json``.
        ValueError: a file of the folder is missing or malformed (the message names it).
    """
    folder = Path(path)
    manifest_path = folder / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{folder} is not a run folder (no manifest.json)")
    manifest = _read_json(manifest_path)
    if manifest.get("format") != FORMAT:
        raise ValueError(
            f"{folder}: run folder format {manifest.get('format')!r}, expected {FORMAT!r}"
        )
    from harness.runner import RunLog

    metrics = _read_json(folder / "metrics.json")
    logs = {}
    for mode in manifest["modes"]:
        npz = folder / f"trajectories_{mode}.npz"
        try:
            logs[mode] = RunLog.load_npz(npz)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
            raise ValueError(f"{npz}: unreadable ({err}); expected this tool's log") from None
    try:
        metrics = {
            mode: {k: (math.nan if v is None else float(v)) for k, v in values.items()}
            for mode, values in metrics.items()
        }
    except (AttributeError, TypeError, ValueError) as err:
        raise ValueError(
            f"{folder / 'metrics.json'}: {err}; expected mode -> name -> number"
        ) from None
    return {
        "scenario": _read_json(folder / "scenario.json"),
        "logs": logs,
        "metrics": metrics,
        "manifest": manifest,
    }
