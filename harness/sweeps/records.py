"""The on-disk records of a sweep folder: one JSON file per finished run, and the summary.

Layout: ``<out>/manifest.json`` (what the sweep is), ``<out>/runs/<run id>.json`` (one record
per finished run, written atomically), ``<out>/summary.csv`` (one row per run). Readers
(:mod:`harness.sweeps.plots`, :mod:`harness.sweeps.campaign`) and the executor
(:mod:`harness.sweeps.run`) share this module, so neither imports the other.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from harness.sweeps.spec import SweepSpec

STATUSES = ("ok", "failed", "error")
"""``ok``: ran to the end; ``failed``: the plant failed (diverged, flipped, spun);
``error``: the run raised (bad parameters, a solver or controller exception)."""

RECORD_FORMAT = 1
"""Version of the on-disk record layout (``manifest.json`` and ``runs/*.json``)."""


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` through a temp file, fsync and rename (never torn)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True, allow_nan=False)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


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
    tmp = out_dir / ".summary.csv.tmp"
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
    return path
