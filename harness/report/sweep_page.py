"""The report page of a sweep folder (``<sweep folder>/report.html``).

From the folder :mod:`harness.sweeps.records` describes (``manifest.json``, ``runs/*.json``,
``logs/*.npz``, ``plots/*.png``): the sweep and its base scenario in words, status counts, the
summary table of every run (sortable by any column), the paired win counts per grid cell
(:func:`harness.sweeps.campaign.win_table`) and the ``B_r`` table, the distribution and ratio
figures (the sweep's own plots, and the campaign figures, written into ``plots/`` when
missing), the runs that are not ``ok`` with their causes, links to the saved run logs, the
command that continues the sweep, versions and machine.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from harness.report import describe
from harness.report.html import (
    Raw,
    esc,
    href,
    key_values,
    machine_table,
    page,
    table,
    write_page,
)

__all__ = ["SUMMARY_METRICS", "WIN_METRICS", "write_sweep_page"]

REPORT_NAME = "report.html"
SUMMARY_METRICS = (
    "final_error",
    "steady_state_error",
    "integrated_cost",
    "ultimate_bound",
    "bh",
    "iae_total",
    "peak_norm_tail",
    "r_certificate",
    "solve_time_median",
    "deadline_misses",
    "fallback_count",
    "t_end",
    "g_hat_error_rms",
    "g_hat_error_rms_tail",
    "estimation_time_mean",
)
"""Metrics shown in the summary table (when the records hold them); every metric of every run
is in ``summary.csv``."""
WIN_METRICS = ("final_error", "ultimate_bound", "integrated_cost")
"""Metrics of the paired win tables (corrected against unmodified)."""


def _number(value: Any) -> Any:
    return math.nan if value is None else value


def _summary_table(records: Sequence[Mapping[str, Any]], folder: Path) -> str:
    params = sorted({k for rec in records for k in rec.get("params", {})})
    metrics = [m for m in SUMMARY_METRICS if any(m in rec.get("metrics", {}) for rec in records)]
    head = ["run", "mode", "seed", *params, "status", *metrics, "wall time [s]", "cause", "log"]
    rows, classes = [], {}
    for i, rec in enumerate(records):
        p, m = rec.get("params", {}), rec.get("metrics", {})
        log = folder / "logs" / f"{rec.get('run_id')}.npz"
        link = (
            Raw(f'<a href="{href(log.relative_to(folder).as_posix())}">npz</a>')
            if log.is_file()
            else ""
        )
        cells = [
            str(rec.get("run_id", "")),
            str(rec.get("mode", "")),
            rec.get("seed", ""),
            *[p[k] if isinstance(p.get(k), int | float) else json.dumps(p.get(k)) for k in params],
            str(rec.get("status", "")),
            *[_number(m.get(k)) for k in metrics],
            _number(rec.get("wall_time")),
            str(rec.get("cause", "")),
            link,
        ]
        if rec.get("status") != "ok":
            classes[(i, 3 + len(params))] = "bad"
        rows.append(cells)
    return table(head, rows, cell_classes=classes, sortable=True, table_id="summary-table")


def _figures(folder: Path, records: Sequence[Mapping[str, Any]]) -> list[Path]:
    """The sweep's PNGs; writes the summary and campaign figures into ``plots/`` if missing."""
    from harness.sweeps.campaign import campaign_figures
    from harness.sweeps.plots import plt, write_sweep_plots

    plots = folder / "plots"
    if records and not any(plots.glob("*.png")):
        write_sweep_plots(folder)
    if records:
        for name, fig in campaign_figures(records).items():
            path = plots / f"campaign_{name}.png"
            if not path.is_file():
                fig.savefig(path, dpi=120)
            plt.close(fig)
    return sorted(plots.glob("*.png"))


def write_sweep_page(folder: str | Path, *, command: str | None = None) -> Path:
    """Write ``<folder>/report.html`` for a sweep folder; return its path.

    Args:
        folder: A folder written by ``rhc-harness sweep`` (its ``manifest.json`` and runs).
        command: The command line that produced it, when known.
    """
    from harness.sweeps.campaign import ball_table, grid_axes, win_table
    from harness.sweeps.records import load_records

    folder = Path(folder)
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    records = list(load_records(folder).values())
    name = str(manifest.get("name", folder.name))
    base = manifest.get("base", {}) if isinstance(manifest.get("base"), Mapping) else {}
    points = manifest.get("points", [])
    seeds, modes = manifest.get("seeds", []), manifest.get("modes", [])
    expected = len(points) * len(seeds) * len(modes)
    status: dict[str, int] = {}
    for rec in records:
        status[str(rec.get("status"))] = status.get(str(rec.get("status")), 0) + 1
    saved = sorted((folder / "logs").glob("*.npz")) if (folder / "logs").is_dir() else []

    body = ['<section id="summary"><h2>Summary</h2>']
    body.append(
        key_values(
            [
                ("folder", str(folder)),
                ("sweep file", manifest.get("source", "")),
                ("base scenario", base.get("name", "")),
                ("parameter points", len(points)),
                ("seeds", len(seeds)),
                ("modes", ", ".join(map(str, modes))),
                ("runs finished / planned", f"{len(records)} / {expected}"),
                ("status", ", ".join(f"{k} {v}" for k, v in sorted(status.items())) or "none"),
                ("saved run logs", len(saved)),
                ("total run time", f"{sum(float(r.get('wall_time') or 0) for r in records):.1f} s"),
            ]
        )
    )
    body.append("</section>")

    effects = "".join(f"<li>{esc(w)}</li>" for w in describe.plant_words(base))
    axes = grid_axes(records) or sorted({k for p in points for k in p})
    body.append(
        '<section id="scenario"><h2>Base scenario and grid</h2>'
        f"<p>{esc(base.get('description', ''))}</p>"
        f"<p><b>Nominal model</b>: {esc(describe.model_words(base))}.</p>"
        f"<p><b>Plant</b> ({esc(base.get('plant', {}).get('kind', '?'))}):</p><ul>{effects}</ul>"
        f"<p>Grid axes: {esc(', '.join(axes) or 'none')}.</p>"
        + table(
            ["point", *axes],
            [[i, *[json.dumps(p.get(a)) for a in axes]] for i, p in enumerate(points)],
        )
        + "</section>"
    )

    body.append('<section id="runs"><h2>Every run (click a header to sort)</h2>')
    body.append(f'<div class="scroll">{_summary_table(records, folder)}</div></section>')

    wins = []
    for metric in WIN_METRICS:
        rows = win_table(records, metric)
        if rows:
            cols = list(rows[0])
            wins.append(
                f"<h3>corrected beats unmodified on {esc(metric)}</h3>"
                + table(cols, [[r[c] for c in cols] for r in rows])
            )
    balls = ball_table(records)
    if balls:
        cols = list(balls[0])
        wins.append(
            "<h3>ending inside B_r; empirical ultimate bound against r</h3>"
            + table(cols, [[r[c] for c in cols] for r in balls])
        )
    body.append('<section id="wins"><h2>Paired win counts per cell</h2>')
    body.append(
        '<p class="note">Pairs share the parameter point and the seed (same disturbance, same '
        "initial state); runs that are not ok in either mode are left out.</p>"
        if wins
        else "<p>No corrected / unmodified pairs in this sweep.</p>"
    )
    body.append("".join(wins) + "</section>")

    pngs = _figures(folder, records)
    body.append('<section id="figures"><h2>Distributions and ratios</h2>')
    body.append(
        "".join(
            f'<figure><a href="{href(rel)}"><img src="{href(rel)}" alt="{esc(rel)}"></a>'
            f"<figcaption>{esc(rel)}</figcaption></figure>"
            for rel in (p.relative_to(folder).as_posix() for p in pngs)
        )
        or "<p>No figures.</p>"
    )
    body.append("</section>")

    bad = [r for r in records if r.get("status") != "ok"]
    body.append('<section id="failures"><h2>Runs that are not ok</h2>')
    if bad:
        params = sorted({k for r in bad for k in r.get("params", {})})
        body.append(
            table(
                ["run", "mode", "seed", *params, "status", "cause"],
                [
                    [
                        str(r.get("run_id")),
                        str(r.get("mode")),
                        r.get("seed"),
                        *[json.dumps(r.get("params", {}).get(k)) for k in params],
                        str(r.get("status")),
                        str(r.get("cause", "")),
                    ]
                    for r in bad
                ],
            )
        )
    else:
        body.append("<p>Every finished run is ok.</p>")
    body.append("</section>")

    body.append('<section id="logs"><h2>Saved run logs</h2>')
    if saved:
        body.append(
            '<p class="note">Each is a RunLog (<code>RunLog.load_npz</code>).</p><ul>'
            + "".join(
                f'<li><a href="{href(p.relative_to(folder).as_posix())}">{esc(p.name)}</a></li>'
                for p in saved
            )
            + "</ul>"
        )
    else:
        body.append(
            "<p>None (set <code>save_logs = true</code> in the sweep file to keep them).</p>"
        )
    body.append("</section>")

    source = str(manifest.get("source") or name)
    resume = ["rhc-harness", "sweep", source, "--out", str(folder)]
    body.append('<section id="reproduce"><h2>Reproduce</h2>')
    if command:
        body.append(f"<p>Written by:</p><pre>{esc(command)}</pre>")
    body.append(
        "<p>Continue (or re-run into a new folder without <code>--resume</code>):</p>"
        f"<pre>{esc(shlex.join([*resume, '--resume']))}</pre><p>Rewrite this page:</p>"
        f"<pre>{esc(shlex.join(['rhc-harness', 'report', str(folder)]))}</pre></section>"
    )
    body.append('<section id="machine"><h2>Versions and machine</h2>' + machine_table())
    body.append("</section>")
    sections = [
        "summary|summary",
        "scenario|scenario",
        "runs|runs",
        "wins|win counts",
        "figures|figures",
        "failures|not ok",
        "logs|logs",
        "reproduce|reproduce",
        "machine|machine",
    ]
    text = page(f"sweep {name}: report", "".join(body), sections=sections)
    return write_page(folder / REPORT_NAME, text)
