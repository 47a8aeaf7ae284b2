"""The on-disk records of a sweep folder: one JSON file per finished run, and the summary.

Layout: ``<out>/manifest.json`` (what the sweep is), ``<out>/runs/<run id>.json`` (one record
per finished run, written atomically), ``<out>/summary.csv`` (one row per run). Readers
(:mod:`harness.sweeps.plots`, :mod:`harness.sweeps.campaign`) and the executor
(:mod:`harness.sweeps.run`) share this module, so neither imports the other.

Every file is written to a temporary ``.<name>.<pid>.tmp`` (``logs/.<id>.<pid>.npz`` for a
saved log) and renamed into place. An error while writing (disk full, permission) removes the
temporary file and raises one :class:`~harness.artifacts.OutputError` naming the file and the
cause; temporaries a killed process left behind are removed by :func:`clean_stale_temps`.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.artifacts import OutputError, error_cause, pid_alive
from harness.sweeps.spec import SweepSpec

STATUSES = ("ok", "failed", "error")
"""``ok``: ran to the end; ``failed``: the plant failed (diverged, flipped, spun) or the
controller did (the failure policy of ``docs/architecture.md``: no fresh plan for a horizon,
or too many periods without one); ``error``: the run raised (bad parameters, a solver or
controller exception)."""

RECORD_FORMAT = 1
"""Version of the on-disk record layout (``manifest.json`` and ``runs/*.json``)."""


WALL_CLOCK_METRICS = ("real_time_factor", "wall_time")
"""Record metrics measured on the wall clock besides the ``*_time_{max,mean,median,p95}``
figures (solve, prediction, correction and sweep times): they differ between any two runs."""
_WALL_CLOCK = re.compile(r".+_time_(max|mean|median|p95)")


def is_wall_clock_metric(name: str) -> bool:
    """Whether the record metric ``name`` is a wall-clock figure (not a function of the
    simulation alone); ``time_to_ball`` is simulated time and is not one."""
    return name in WALL_CLOCK_METRICS or _WALL_CLOCK.fullmatch(name) is not None


def simulation_metrics(record: Mapping[str, Any]) -> dict[str, Any]:
    """A record's metrics without the wall-clock ones: equal for the same run on any executor."""
    return {k: v for k, v in record.get("metrics", {}).items() if not is_wall_clock_metric(k)}


def differing_runs(
    a: Mapping[str, Mapping[str, Any]], b: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    """Run ids whose status or :func:`simulation_metrics` differ between two sets of records
    (by run id), or that only one of them has."""
    out = sorted(set(a) ^ set(b))
    for rid in sorted(set(a) & set(b)):
        ra, rb = a[rid], b[rid]
        if ra.get("status") != rb.get("status") or simulation_metrics(ra) != simulation_metrics(rb):
            out.append(rid)
    return out


def _temp_for(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file, fsync and rename (never torn).

    Raises:
        OutputError: The write failed (the temp file is removed; ``path`` is unchanged).
    """
    tmp = _temp_for(path)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {error_cause(err)}") from None


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (:func:`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(obj, indent=1, sort_keys=True, allow_nan=False))


_TEMP = re.compile(r"\..+\.(\d+)\.(tmp|npz)")


def clean_stale_temps(out_dir: str | Path) -> list[Path]:
    """Remove the temporary files a killed process left in a sweep folder.

    Those are ``.<name>.<pid>.tmp`` in the folder and in ``runs/``, ``logs/.<id>.<pid>.npz``
    and the older ``.summary.csv.tmp``, whose process no longer runs on this machine.

    Returns:
        The files removed.
    """
    out_dir = Path(out_dir)
    removed = []
    for folder in (out_dir, out_dir / "runs", out_dir / "logs"):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            m = _TEMP.fullmatch(path.name)
            stale = path.name == ".summary.csv.tmp" or (
                m is not None and not pid_alive(int(m.group(1)))
            )
            if stale and path.is_file():
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def load_records(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Every finished run's record in a sweep folder, by run id (unreadable files skipped)."""
    runs = Path(out_dir) / "runs"
    out: dict[str, dict[str, Any]] = {}
    if not runs.is_dir():
        return out
    for path in sorted(runs.glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # a torn write cannot happen (atomic rename); be lenient anyway
        if isinstance(rec, dict) and rec.get("run_id") == path.stem:
            out[path.stem] = rec
    return out


def write_summary(out_dir: str | Path, spec: SweepSpec | None = None) -> Path:
    """Write ``summary.csv``: one row per finished run (parameters, seed, mode, status, metrics).

    Rows follow the sweep's task order when ``spec`` is given, else the run-id order.

    Raises:
        OutputError: The file cannot be written (its temp file is removed).
    """
    out_dir = Path(out_dir)
    records = load_records(out_dir)
    order = [t.run_id for t in spec.tasks()] if spec is not None else sorted(records)
    rows = [records[r] for r in order if r in records]
    rows += [records[r] for r in sorted(set(records) - set(order))]
    params = sorted({k for rec in rows for k in rec.get("params", {})})
    metrics = sorted({k for rec in rows for k in rec.get("metrics", {})})
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(
        ["run_id", "mode", "seed", "x0", *params, "status", *metrics, "wall_time", "cause"]
    )
    for rec in rows:
        p, m = rec.get("params", {}), rec.get("metrics", {})
        writer.writerow(
            [
                rec["run_id"],
                rec.get("mode", ""),
                rec.get("seed", ""),
                json.dumps(rec["x0"]) if "x0" in rec else "",
                *[json.dumps(p[k]) if isinstance(p.get(k), list) else p.get(k, "") for k in params],
                rec.get("status", ""),
                *["" if m.get(k) is None else repr(float(m[k])) for k in metrics],
                repr(float(rec.get("wall_time", math.nan))),
                rec.get("cause", ""),
            ]
        )
    path = out_dir / "summary.csv"
    write_text_atomic(path, buf.getvalue())
    return path
