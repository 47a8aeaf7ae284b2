"""The report page of a run, comparison or overlay folder (``<folder>/report.html``).

Everything comes from the folder :mod:`harness.artifacts` wrote (``scenario.json`` and
``scenario.toml``, ``metrics.json``, ``trajectories_<mode>.npz``, ``results_table.csv``,
``windows.csv``, ``certificate*.json`` / ``.txt``, the PNGs, ``manifest.json``) plus, when
given or found, the comparison MP4 (linked by a relative path, not copied).

Sections: summary, scenario (in words and the resolved TOML), metrics per mode with the best
value per row marked, tail-window tables, the chapter-3 certificate in plain words, solver
timing and deadline misses, failures, the video, interactive time histories (Plotly: states,
inputs, measured ``g``, the correction's ``du``; one trace per mode), every figure, the command
that reproduces the run, versions and machine.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harness.report import describe
from harness.report.html import (
    esc,
    fmt,
    href,
    json_block,
    key_values,
    machine_table,
    page,
    table,
    write_page,
)

__all__ = [
    "HIGHER_IS_BETTER",
    "MAX_POINTS",
    "NEUTRAL_PREFIXES",
    "best_cells",
    "find_video",
    "history_data",
    "reproduce_command",
    "write_run_page",
]

REPORT_NAME = "report.html"
MAX_POINTS = 1500
"""Samples per trace in the interactive plots (evenly strided, first and last kept)."""
HIGHER_IS_BETTER = ("real_time_factor", "fraction_inside")
"""Metric name prefixes where a larger value is better (others: smaller is better)."""
NEUTRAL_PREFIXES = (
    "n_periods",
    "t_end",
    "failed",
    "certificate_",
    "g_norm_",
    "du_max_",
    "dx0_norm_",
)
"""Metric name prefixes that describe the run rather than rank it (no best value marked)."""

_DASHES = {"-": "solid", "--": "dash", ":": "dot", "-.": "dashdot"}


# ----------------------------------------------------------------------------- pieces


def best_cells(names: Sequence[str], values: Sequence[Sequence[float]]) -> dict[int, set[int]]:
    """Per metric row, the columns (modes) holding its best value.

    Smaller is better unless the name starts with one of :data:`HIGHER_IS_BETTER`; rows in
    :data:`NEUTRAL_PREFIXES`, rows with fewer than two finite values, and rows where every
    finite value is equal get no mark.
    """
    out: dict[int, set[int]] = {}
    for i, (name, row) in enumerate(zip(names, values, strict=True)):
        if name.startswith(NEUTRAL_PREFIXES):
            continue
        finite = [(j, v) for j, v in enumerate(row) if isinstance(v, float) and math.isfinite(v)]
        if len(finite) < 2 or len({v for _, v in finite}) == 1:
            continue
        pick = max if name.startswith(HIGHER_IS_BETTER) else min
        best = pick(v for _, v in finite)
        out[i] = {j for j, v in finite if v == best}
    return out


def _stride(n: int, limit: int = MAX_POINTS) -> np.ndarray:
    if n <= limit:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, limit).round().astype(int))


def _series(t: np.ndarray, y: np.ndarray) -> dict[str, list[float | None]]:
    n = min(len(t), len(y))
    idx = _stride(n)

    def short(v: float) -> float | None:
        return float(f"{v:.6g}") if math.isfinite(v) else None

    return {"t": [short(float(v)) for v in t[idx]], "y": [short(float(v)) for v in y[idx]]}


def _color(name: str) -> str:
    from matplotlib.colors import to_hex

    return str(to_hex(name))


def history_data(logs: Mapping[str, Any]) -> dict[str, Any]:
    """The interactive plots' data: per signal, one ``{t, y}`` series per mode (s, units).

    Signals: every state ``x_i`` at the physics steps, every input ``u_i`` (held over a step),
    each component of the measured mismatch ``g`` (``extra["g"]``) that is nonzero somewhere,
    and the correction's largest ``|du|`` per period (``info["du_max"]``) when some mode has it.
    """
    from harness.plots import mode_style

    modes = list(logs)
    first = logs[modes[0]]
    signals: list[dict[str, Any]] = []

    def add(title: str, unit: str, held: bool, pick) -> None:
        series = []
        for log in logs.values():
            got = pick(log)
            series.append({"t": [], "y": []} if got is None else _series(*got))
        signals.append({"title": title, "unit": unit, "held": held, "series": series})

    for i, name in enumerate(first.state_names):
        add(f"state {name}", name, False, lambda log, i=i: (log.t, log.x[:, i]))
    for i, name in enumerate(first.input_names):
        add(
            f"input {name}",
            name,
            True,
            lambda log, i=i: (log.t[:-1], log.u[:, i]) if len(log.u) else None,
        )

    def g_of(log: Any) -> np.ndarray | None:
        g = log.extra.get("g")
        return None if g is None or np.ndim(g) != 2 else np.asarray(g, dtype=float)

    n_g = max((g.shape[1] for g in map(g_of, logs.values()) if g is not None), default=0)
    for i in range(n_g):
        used = any(
            g is not None and i < g.shape[1] and np.nanmax(np.abs(g[:, i]), initial=0.0) > 0
            for g in map(g_of, logs.values())
        )
        if used:
            add(
                f"measured mismatch g{i + 1} (plant minus nominal model, x{i + 1}')",
                f"g{i + 1}",
                True,
                lambda log, i=i: (
                    None
                    if g_of(log) is None or i >= g_of(log).shape[1]
                    else (log.t[: len(g_of(log))], g_of(log)[:, i])
                ),
            )
    if any(np.isfinite(log.info.get("du_max", np.array([np.nan]))).any() for log in logs.values()):
        add(
            "correction: largest |du| per period",
            "|du|",
            True,
            lambda log: (log.t_k, log.info["du_max"]) if "du_max" in log.info else None,
        )
    styles = [mode_style(m, i) for i, m in enumerate(modes)]
    return {
        "modes": modes,
        "colors": [_color(s["color"]) for s in styles],
        "dashes": [_DASHES.get(s["linestyle"], "solid") for s in styles],
        "signals": signals,
    }


def find_video(
    folder: Path, scenario_name: str, modes: Sequence[str], video: Path | None
) -> Path | None:
    """The comparison MP4: ``video`` when given and present, else an MP4 inside the folder,
    else ``videos/<scenario>__<modes>.mp4`` (the ``--video`` default) from the current folder."""
    if video is not None:
        return video if video.is_file() else None
    inside = sorted(folder.glob("*.mp4"))
    if inside:
        return inside[0]
    from harness.video.cli import DEFAULT_VIDEO_DIR, video_path

    candidate = video_path(DEFAULT_VIDEO_DIR, scenario_name, tuple(modes))
    return candidate if candidate.is_file() else None


def reproduce_command(folder: Path, scenario: Mapping[str, Any], modes: Sequence[str]) -> str:
    """A command line that recomputes this folder from its own resolved ``scenario.toml``."""
    out = str(folder)
    if "overlay" in scenario:
        runs = [
            f"{r['scenario']}:{r['mode']}" + ("" if r["label"] == r["mode"] else f"={r['label']}")
            for r in scenario["overlay"]
        ]
        seeds = {r.get("seed") for r in scenario["overlay"]}
        seed = ["--seed", str(seeds.pop())] if len(seeds) == 1 else []
        return shlex.join(["rhc-harness", "overlay", *runs, *seed, "--out", out, "--force"])
    seed = str((scenario.get("run", {}).get("seeds") or [0])[0])
    toml = str(folder / "scenario.toml")
    if len(modes) == 1:
        cmd = ["rhc-harness", "run", toml, "--mode", modes[0]]
    else:
        cmd = ["rhc-harness", "compare", toml, "--modes", ",".join(modes)]
    return shlex.join([*cmd, "--seed", seed, "--out", out, "--force"])


def _read_csv(path: Path) -> tuple[list[str], list[list[Any]]] | None:
    if not path.is_file():
        return None
    rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"))))
    if not rows:
        return None

    def cell(v: str) -> Any:
        try:
            return float(v)
        except ValueError:
            return v

    return rows[0], [[cell(v) for v in row] for row in rows[1:]]


def _metrics_section(metrics: Mapping[str, Mapping[str, float]], modes: Sequence[str]) -> str:
    names: list[str] = []
    for mode in modes:
        names += [k for k in metrics.get(mode, {}) if k not in names]
    values = [[float(metrics.get(m, {}).get(k, math.nan)) for m in modes] for k in names]
    best = best_cells(names, values)
    classes = {(i, j + 1): "best" for i, cols in best.items() for j in cols}
    rows = [[k, *v] for k, v in zip(names, values, strict=True)]
    return (
        '<p class="note">Green: the best value of the row (smaller is better, except '
        f"{esc(', '.join(HIGHER_IS_BETTER))}; descriptive rows such as the measured g, "
        "the correction size and the certificate constants are not ranked).</p>"
        + table(["metric", *modes], rows, cell_classes=classes)
    )


def _certificate_section(folder: Path) -> str:
    parts = []
    for path in sorted(folder.glob("certificate*.json")):
        label = path.stem.removeprefix("certificate").lstrip("_") or "all modes"
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            parts.append(f'<p class="warn">{esc(path.name)}: unreadable ({esc(err)})</p>')
            continue
        items = []
        for e in data.get("entries", []):
            rho, r = e.get("region_radius"), e.get("r")
            head = (
                f"K_J = {fmt(e.get('K_J'))} ({e.get('method') or 'estimate'}) on |x| <= {fmt(rho)}"
            )
            if r is None:
                verdict = "no finite ultimate-bound radius r: nothing is certified."
            elif e.get("vacuous"):
                verdict = (
                    f"r = {fmt(r)} is larger than the region it was derived on "
                    f"({fmt(rho)}): the certificate is vacuous, it promises nothing here."
                )
            elif e.get("stays_inside"):
                verdict = (
                    f"r = {fmt(r)}: the state entered B_r at t = {fmt(e.get('enter_time'))} s "
                    "and stayed inside to the end, as certified."
                )
            else:
                verdict = (
                    f"r = {fmt(r)}: the state did not stay inside B_r by the end of the run "
                    f"(inside for {fmt(100 * (e.get('fraction_inside') or 0.0))} % of the samples)."
                )
            items.append(f"<li>{esc(head)}: {esc(verdict)}</li>")
        parts.append(f"<h3>{esc(label)}</h3><ul>{''.join(items)}</ul>")
        text = path.with_suffix(".txt")
        if text.is_file():
            parts.append(f"<pre>{esc(text.read_text(encoding='utf-8'))}</pre>")
    return "".join(parts)


def _timing_section(logs: Mapping[str, Any]) -> str:
    head = [
        "mode",
        "periods",
        "solves",
        "solve median [ms]",
        "solve p95 [ms]",
        "solve max [ms]",
        "deadline misses",
        "fallbacks",
        "solve statuses",
    ]
    rows, classes = [], {}
    for i, (mode, log) in enumerate(logs.items()):
        st = np.asarray(log.solve_time, dtype=float)
        st = st[np.isfinite(st)] * 1e3
        statuses: dict[str, int] = {}
        for s in log.solve_status:
            statuses[str(s)] = statuses.get(str(s), 0) + 1
        misses = int(np.sum(log.deadline_missed))
        fallbacks = int(np.sum(np.asarray(log.fallback) != ""))
        rows.append(
            [
                mode,
                len(log.t_k),
                int(st.size),
                float(np.median(st)) if st.size else math.nan,
                float(np.percentile(st, 95)) if st.size else math.nan,
                float(st.max()) if st.size else math.nan,
                misses,
                fallbacks,
                ", ".join(f"{k} {v}" for k, v in sorted(statuses.items())),
            ]
        )
        if misses:
            classes[(i, 6)] = "bad"
        if fallbacks:
            classes[(i, 7)] = "bad"
    return table(head, rows, cell_classes=classes)


def _failures_section(logs: Mapping[str, Any]) -> str:
    failed = [(m, log.failure) for m, log in logs.items() if log.failure is not None]
    if not failed:
        return "<p>No run failed: every mode ran to the end.</p>"
    return table(
        ["mode", "time [s]", "cause"], [[m, float(f.time), str(f.cause)] for m, f in failed]
    )


def _figures_section(folder: Path) -> str:
    pngs = sorted(folder.glob("*.png")) + sorted(folder.glob("snapshots/*.png"))
    if not pngs:
        return "<p>No figures in the folder.</p>"
    return "".join(
        f'<figure><a href="{href(rel)}"><img src="{href(rel)}" alt="{esc(rel)}"></a>'
        f"<figcaption>{esc(rel)}</figcaption></figure>"
        for rel in (p.relative_to(folder).as_posix() for p in pngs)
    )


# ----------------------------------------------------------------------------- the page


def write_run_page(
    folder: str | Path,
    *,
    video: Path | None = None,
    command: str | None = None,
) -> Path:
    """Write ``<folder>/report.html`` for a run, compare or overlay folder; return its path.

    Args:
        folder: A folder written by :func:`harness.artifacts.write_run_folder`.
        video: The comparison MP4 (default: :func:`find_video`).
        command: The command line that produced the folder, when known (shown with the
            command that recomputes it from the folder's own ``scenario.toml``).

    Raises:
        FileNotFoundError, ValueError: Not a run folder (:func:`harness.artifacts.load_run_folder`).
    """
    from harness.artifacts import load_run_folder

    folder = Path(folder)
    run = load_run_folder(folder)
    scenario, logs, metrics = run["scenario"], run["logs"], run["metrics"]
    modes = list(logs)
    overlay = "overlay" in scenario
    if overlay:
        name = "overlay of " + ", ".join(f"{r['label']}" for r in scenario["overlay"])
        scenarios = scenario.get("scenarios", {})
    else:
        name = str(scenario.get("name", folder.name))
        scenarios = {name: scenario}
    failed = [m for m, log in logs.items() if log.failure is not None]
    seed = (scenario.get("run", {}).get("seeds") or ["?"])[0] if not overlay else "per run"

    body = ['<section id="summary"><h2>Summary</h2>']
    status = "every mode ran to the end" if not failed else f"failed: {', '.join(failed)}"
    body.append(
        key_values(
            [
                ("folder", str(folder)),
                ("modes", ", ".join(modes)),
                ("seed", seed),
                ("status", status),
            ]
        )
    )
    body.append("</section>")

    body.append('<section id="scenario"><h2>Scenario</h2>')
    if overlay:
        body.append(
            table(
                ["label", "scenario", "mode", "seed"],
                [
                    [r["label"], r["scenario"], r["mode"], r.get("seed")]
                    for r in scenario["overlay"]
                ],
            )
        )
    for sname, sc in scenarios.items():
        effects = "".join(f"<li>{esc(w)}</li>" for w in describe.plant_words(sc))
        body.append(
            f"<h3>{esc(sname)}</h3><p>{esc(sc.get('description', ''))}</p>"
            f"<p><b>Nominal model</b> (what the controller designs on): "
            f"{esc(describe.model_words(sc))}.</p>"
            f"<p><b>Plant</b> ({esc(sc.get('plant', {}).get('kind', '?'))}): what it does that "
            f"the nominal model does not:</p><ul>{effects}</ul>"
        )
    toml = folder / "scenario.toml"
    if toml.is_file():
        body.append(
            "<details><summary>resolved scenario (scenario.toml)</summary>"
            f"<pre>{esc(toml.read_text(encoding='utf-8'))}</pre></details>"
        )
    body.append("</section>")

    body.append('<section id="metrics"><h2>Metrics per mode</h2>')
    body.append(_metrics_section(metrics, modes))
    tracking = any("tracking_rms" in metrics.get(m, {}) for m in modes)
    for file, title in (
        (
            "results_table.csv",
            "Tracking against the reference"
            if tracking
            else "Tail window: the last part of the run",
        ),
        ("windows.csv", "Oscillation amplitude and cost per window"),
    ):
        got = _read_csv(folder / file)
        if got is not None:
            body.append(f"<h3>{esc(title)} ({esc(file)})</h3>" + table(*got))
    body.append("</section>")

    cert = _certificate_section(folder)
    if cert:
        body.append('<section id="certificate"><h2>Robustness certificate (chapter 3)</h2>')
        body.append(cert + "</section>")

    body.append('<section id="timing"><h2>Solver timing and deadlines</h2>')
    body.append(_timing_section(logs) + "</section>")
    body.append('<section id="failures"><h2>Failures</h2>')
    body.append(_failures_section(logs) + "</section>")

    mp4 = find_video(folder, name, [m for m in modes if "qpos" in logs[m].extra], video)
    if mp4 is not None:
        rel = Path(os.path.relpath(mp4.resolve(), folder.resolve())).as_posix()
        body.append(
            '<section id="video"><h2>Video</h2>'
            f'<video id="comparison-video" controls preload="metadata" src="{href(rel)}"></video>'
            f'<p class="note">{esc(rel)} (linked, not copied: keep it beside the folder)</p>'
            "</section>"
        )

    body.append('<section id="histories"><h2>Time histories (interactive)</h2>')
    body.append(
        '<p class="note">Drag to zoom, double-click to reset; click a legend entry to hide it in '
        "one plot, or use the boxes to show or hide a mode in every plot. At most "
        f"{MAX_POINTS} samples per trace (evenly strided).</p><p>"
    )
    body.append(
        "".join(
            f'<label><input type="checkbox" class="mode-toggle" data-index="{i}" checked> '
            f"{esc(m)}</label> "
            for i, m in enumerate(modes)
        )
    )
    body.append('</p><div id="histories-plots"></div>')
    body.append(json_block("histories-data", history_data(logs)) + "</section>")

    body.append('<section id="figures"><h2>Figures</h2>' + _figures_section(folder) + "</section>")

    body.append('<section id="reproduce"><h2>Reproduce</h2>')
    if command:
        body.append(f"<p>Written by:</p><pre>{esc(command)}</pre>")
    body.append(
        "<p>Recompute this folder from its own resolved scenario:</p>"
        f"<pre>{esc(reproduce_command(folder, scenario, modes))}</pre>"
        "<p>Rewrite this page:</p>"
        f"<pre>{esc(shlex.join(['rhc-harness', 'report', str(folder)]))}</pre>"
        "</section>"
    )
    body.append('<section id="machine"><h2>Versions and machine</h2>' + machine_table())
    body.append("</section>")

    sections = [
        "summary|summary",
        "scenario|scenario",
        "metrics|metrics",
        *(["certificate|certificate"] if cert else []),
        "timing|timing",
        "failures|failures",
        *(["video|video"] if mp4 is not None else []),
        "histories|time histories",
        "figures|figures",
        "reproduce|reproduce",
        "machine|machine",
    ]
    text = page(f"{name}: report", "".join(body), plotly=True, sections=sections)
    return write_page(folder / REPORT_NAME, text)
