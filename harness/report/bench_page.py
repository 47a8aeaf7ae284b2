"""The page of a benchmark result (``rhc-harness bench --html PATH``, or ``report RESULT.json``).

From :meth:`harness.bench.results.Results.to_json`: the machine and versions of the run, the
targets table (PASS / MISS), the targets as bar charts (the measured speed-up ratios, and every
target's margin: measured / limit for ``>=`` targets, limit / measured for ``<=`` ones, so a bar
above 1 passes), one bar chart of median times per section, and every row of every section.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from harness.report.html import (
    esc,
    fmt,
    json_block,
    key_values,
    machine_table,
    page,
    table,
    write_page,
)

__all__ = ["bar_charts", "target_margin", "write_bench_page"]

_PASS, _MISS = "#3a9a3a", "#c83232"


def _float(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def target_margin(target: Mapping[str, Any]) -> float:
    """How far a target is met: ``value / limit`` (``>=``) or ``limit / value`` (``<=``); a
    margin above 1 passes. ``nan`` when the value is missing; ``inf`` for a zero value of a
    ``<=`` target."""
    value, limit = _float(target.get("value")), _float(target.get("limit"))
    if not (math.isfinite(value) and math.isfinite(limit)) or limit == 0:
        return math.nan
    if target.get("kind") == ">=":
        return value / limit
    return math.inf if value == 0 else limit / value


def bar_charts(data: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The charts' data (labels, values, colours, texts, reference line, log axis)."""
    targets: Sequence[Mapping[str, Any]] = data.get("targets", [])
    charts = []
    ratios = [t for t in targets if t.get("unit") == "x" and t.get("kind") == ">="]
    if ratios:
        charts.append(
            {
                "title": "measured speed-up ratios (bar) and their targets",
                "unit": "ratio (x)",
                "labels": [str(t["name"]) for t in ratios],
                "values": [_float(t.get("value")) for t in ratios],
                "colors": [_PASS if t.get("pass") else _MISS for t in ratios],
                "texts": [
                    f"{fmt(_float(t.get('value')), 3)} x (target >= {fmt(_float(t['limit']), 3)})"
                    for t in ratios
                ],
                "line": None,
                "log": True,
            }
        )
    if targets:
        margins = [target_margin(t) for t in targets]
        charts.append(
            {
                "title": "every target's margin (above 1: PASS)",
                "unit": "margin",
                "labels": [str(t["name"]) for t in targets],
                "values": [m if math.isfinite(m) else None for m in margins],
                "colors": [_PASS if t.get("pass") else _MISS for t in targets],
                "texts": ["PASS" if t.get("pass") else "MISS" for t in targets],
                "line": 1.0,
                "log": True,
            }
        )
    for section, rows in data.get("rows", {}).items():
        timed = [r for r in rows if _float(r.get("median_s")) > 0]
        if timed:
            charts.append(
                {
                    "title": f"{section}: median times",
                    "unit": "s",
                    "labels": [str(r["name"]) for r in timed],
                    "values": [_float(r["median_s"]) for r in timed],
                    "colors": ["#4a78b0"] * len(timed),
                    "texts": [fmt(_float(r["median_s"]), 3) + " s" for r in timed],
                    "line": None,
                    "log": True,
                }
            )
    return charts


def _targets_table(targets: Sequence[Mapping[str, Any]]) -> str:
    rows, classes = [], {}
    for i, t in enumerate(targets):
        value = _float(t.get("value"))
        rows.append(
            [
                "PASS" if t.get("pass") else "MISS",
                str(t.get("name", "")),
                value,
                f"{t.get('kind', '')} {fmt(_float(t.get('limit')))}",
                str(t.get("unit", "")),
            ]
        )
        classes[(i, 0)] = "pass" if t.get("pass") else "miss"
    return table(["result", "target", "measured", "criterion", "unit"], rows, cell_classes=classes)


def _rows_table(rows: Sequence[Mapping[str, Any]]) -> str:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    return table(keys, [[r.get(k) for k in keys] for r in rows])


def write_bench_page(data: Mapping[str, Any], path: str | Path) -> Path:
    """Write the page of a benchmark result ``data`` (``Results.to_json()``) to ``path``."""
    path = Path(path)
    machine = data.get("machine", {})
    versions = machine.get("versions", {}) if isinstance(machine.get("versions"), Mapping) else {}
    targets = data.get("targets", [])
    passed = sum(1 for t in targets if t.get("pass"))
    body = ['<section id="summary"><h2>Summary</h2>']
    body.append(
        key_values(
            [
                ("date", machine.get("date", "")),
                ("targets", f"{passed} PASS, {len(targets) - passed} MISS"),
                ("cpu", machine.get("cpu", "")),
                ("cores", machine.get("cores", "")),
                ("load (1 min) at the start", machine.get("load_1min")),
                ("platform", machine.get("platform", "")),
                ("python", machine.get("python", "")),
                *[(f"version {k}", v) for k, v in versions.items()],
            ]
        )
    )
    body.append("</section>")
    body.append('<section id="targets"><h2>Targets</h2>' + _targets_table(targets) + "</section>")
    body.append('<section id="charts"><h2>Ratios and times</h2><div id="bar-plots"></div>')
    body.append(json_block("bars-data", bar_charts(data)) + "</section>")
    body.append('<section id="rows"><h2>Every measurement</h2>')
    for section, rows in data.get("rows", {}).items():
        body.append(f"<h3>{esc(section)}</h3>" + _rows_table(rows))
    for note in data.get("notes", []):
        body.append(f'<p class="note">{esc(note)}</p>')
    body.append("</section>")
    for name, text in data.get("profiles", {}).items():
        body.append(f"<h3>profile: {esc(name)}</h3><pre>{esc(text)}</pre>")
    body.append('<section id="machine"><h2>The machine that wrote this page</h2>')
    body.append(machine_table() + "</section>")
    sections = [
        "summary|summary",
        "targets|targets",
        "charts|charts",
        "rows|measurements",
        "machine|machine",
    ]
    text = page("benchmark: report", "".join(body), plotly=True, sections=sections)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_page(path, text)
