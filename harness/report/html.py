"""HTML building blocks of the report pages: escaping, tables, embedded data, the page shell.

Safety rules every page follows (they live here, once):

* every piece of text that reaches the page goes through :func:`esc` (scenario names and
  descriptions are user text);
* data for the page's scripts is embedded as JSON in ``<script type="application/json">``
  blocks (:func:`json_block`), never executed, with ``<``, ``>`` and ``&`` written as
  ``\\u003c``-style escapes so no ``</script>`` can end the block early;
* the only scripts that run are the page's own (Plotly and the static code of
  :data:`PAGE_JS`): the page's Content-Security-Policy lists their SHA-256 hashes and allows
  no other script, no network fetch, no plugin;
* links and image sources are relative paths inside the folder (:func:`href`).
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import math
import os
import urllib.parse
from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = [
    "PAGE_JS",
    "Raw",
    "esc",
    "fmt",
    "href",
    "json_block",
    "key_values",
    "machine_table",
    "page",
    "plotly_js",
    "table",
    "write_page",
]


class Raw(str):
    """HTML this module built itself (a link, a mark): :func:`table` inserts it unescaped.

    Only code of this package makes one, from escaped parts; user text never becomes Raw.
    """


def esc(text: Any) -> str:
    """``text`` as HTML text (``&``, ``<``, ``>``, quotes escaped)."""
    return html.escape(str(text), quote=True)


def fmt(value: Any, digits: int = 4) -> str:
    """A table cell's text: floats to ``digits`` significant digits, non-finite as ``-``."""
    if isinstance(value, bool) or value is None:
        return "-" if value is None else str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        if value != 0 and (abs(value) >= 1e6 or abs(value) < 1e-3):
            return f"{value:.{digits - 1}e}"
        return f"{value:.{digits}g}"
    return str(value)


def href(relative_path: str) -> str:
    """A relative path as an attribute value (percent-encoded, then HTML-escaped)."""
    return esc(urllib.parse.quote(relative_path, safe="/._-+"))


def table(
    head: Sequence[str],
    rows: Iterable[Sequence[Any]],
    *,
    classes: str = "",
    cell_classes: Mapping[tuple[int, int], str] | None = None,
    sortable: bool = False,
    table_id: str | None = None,
) -> str:
    """An HTML table; cells through :func:`fmt` and :func:`esc`.

    ``cell_classes`` maps ``(row index, column index)`` to a CSS class (e.g. ``best``).
    A ``sortable`` table carries each cell's raw value in ``data-v`` and its headers sort it
    when clicked (:data:`PAGE_JS`).
    """
    cell_classes = cell_classes or {}
    cls = " ".join(c for c in (classes, "sortable" if sortable else "") if c)
    attrs = (f' class="{cls}"' if cls else "") + (f' id="{esc(table_id)}"' if table_id else "")
    parts = [f"<table{attrs}><thead><tr>"]
    parts += [f"<th>{esc(h)}</th>" for h in head]
    parts.append("</tr></thead><tbody>")
    for i, row in enumerate(rows):
        parts.append("<tr>")
        for j, value in enumerate(row):
            c = cell_classes.get((i, j))
            a = f' class="{c}"' if c else ""
            if sortable:
                raw = (
                    value
                    if isinstance(value, int | float) and not isinstance(value, bool)
                    else None
                )
                key = repr(float(raw)) if raw is not None and math.isfinite(raw) else ""
                a += f' data-v="{esc(key)}"'
            if isinstance(value, str) and c is None and not isinstance(value, Raw):
                a += ' class="t"'
            text = value if isinstance(value, Raw) else esc(fmt(value))
            parts.append(f"<td{a}>{text}</td>")
        parts.append("</tr>")
    parts.append("</tbody></table>")
    return "".join(parts)


def key_values(pairs: Iterable[tuple[str, Any]]) -> str:
    """A two-column table without a header: name, value (both escaped)."""
    rows = "".join(
        f'<tr><th>{esc(k)}</th><td class="t">{v if isinstance(v, Raw) else esc(fmt(v))}</td></tr>'
        for k, v in pairs
    )
    return f'<table class="kv"><tbody>{rows}</tbody></table>'


def _json_default(value: Any) -> Any:
    try:
        import numpy as np
    except ImportError:  # pragma: no cover - numpy is a dependency
        raise TypeError(type(value).__name__) from None
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def json_block(block_id: str, data: Any) -> str:
    """``data`` as an inert ``<script type="application/json" id=...>`` block.

    Non-finite floats become ``null``; ``<``, ``>``, ``&`` and U+2028/9 are escaped, so the text
    cannot close the block or be parsed as markup.
    """
    text = json.dumps(_finite(data), default=_json_default, allow_nan=False, separators=(",", ":"))
    for ch, rep in (("<", "\\u003c"), (">", "\\u003e"), ("&", "\\u0026")):
        text = text.replace(ch, rep)
    text = text.replace("\u2028", "\\u2028").replace("\u2029", "\\u2029")
    return f'<script type="application/json" id="{esc(block_id)}">{text}</script>'


@lru_cache(maxsize=1)
def plotly_js() -> str:
    """The text of ``plotly.min.js`` shipped by the ``plotly`` package (about 4.8 MB)."""
    return (resources.files("plotly") / "package_data" / "plotly.min.js").read_text("utf-8")


PAGE_JS = r"""
(function () {
  "use strict";
  function data(id) {
    var el = document.getElementById(id);
    return el ? JSON.parse(el.textContent) : null;
  }
  // sortable tables: click a header to sort by it (numbers by value, then text)
  function sortBy(table, col, th) {
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var asc = th.getAttribute("aria-sort") !== "ascending";
    rows.sort(function (a, b) {
      var ca = a.cells[col], cb = b.cells[col];
      var va = ca.getAttribute("data-v"), vb = cb.getAttribute("data-v");
      var na = va === null || va === "" ? NaN : parseFloat(va);
      var nb = vb === null || vb === "" ? NaN : parseFloat(vb);
      var r;
      if (!isNaN(na) && !isNaN(nb)) { r = na - nb; }
      else if (!isNaN(na)) { r = -1; }
      else if (!isNaN(nb)) { r = 1; }
      else { r = ca.textContent.localeCompare(cb.textContent); }
      return asc ? r : -r;
    });
    var ths = table.tHead.rows[0].cells;
    for (var i = 0; i < ths.length; i++) { ths[i].removeAttribute("aria-sort"); }
    th.setAttribute("aria-sort", asc ? "ascending" : "descending");
    var frag = document.createDocumentFragment();
    rows.forEach(function (r) { frag.appendChild(r); });
    body.appendChild(frag);
  }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    var ths = table.tHead.rows[0].cells;
    for (var i = 0; i < ths.length; i++) {
      (function (col, th) {
        th.title = "sort by this column";
        th.addEventListener("click", function () { sortBy(table, col, th); });
      })(i, ths[i]);
    }
  });
  if (typeof Plotly === "undefined") { return; }
  var config = {responsive: true, displaylogo: false};
  // time histories: one plot per signal, one trace per mode, modes toggled together
  var hist = data("histories-data");
  if (hist) {
    var host = document.getElementById("histories-plots");
    var plots = [];
    hist.signals.forEach(function (sig, k) {
      var div = document.createElement("div");
      div.className = "plot";
      div.id = "history-" + k;
      host.appendChild(div);
      var traces = hist.modes.map(function (mode, i) {
        var s = sig.series[i];
        return {x: s.t, y: s.y, name: mode, mode: "lines", type: "scatter",
                line: {color: hist.colors[i], dash: hist.dashes[i], width: 1.5,
                       shape: sig.held ? "hv" : "linear"}};
      });
      Plotly.newPlot(div, traces, {
        title: {text: sig.title, font: {size: 14}}, height: 280,
        margin: {l: 60, r: 20, t: 36, b: 40},
        xaxis: {title: {text: "t [s]"}}, yaxis: {title: {text: sig.unit}},
        legend: {orientation: "h", x: 1, xanchor: "right", y: 1.02, yanchor: "bottom"}
      }, config);
      plots.push(div);
    });
    document.querySelectorAll("input.mode-toggle").forEach(function (box) {
      box.addEventListener("change", function () {
        var i = parseInt(box.getAttribute("data-index"), 10);
        plots.forEach(function (div) {
          Plotly.restyle(div, {visible: box.checked ? true : "legendonly"}, [i]);
        });
      });
    });
  }
  // bar charts (benchmark page)
  var bars = data("bars-data");
  if (bars) {
    var barHost = document.getElementById("bar-plots");
    bars.forEach(function (chart, k) {
      var div = document.createElement("div");
      div.className = "plot";
      div.id = "bars-" + k;
      barHost.appendChild(div);
      // horizontal bars: the long measurement names read on the y axis
      var trace = {type: "bar", orientation: "h", y: chart.labels, x: chart.values,
                   marker: {color: chart.colors}, name: chart.title, text: chart.texts,
                   textposition: "auto"};
      var shapes = chart.line === null ? [] : [{type: "line", yref: "paper", y0: 0, y1: 1,
        x0: chart.line, x1: chart.line, line: {dash: "dash", color: "#444"}}];
      Plotly.newPlot(div, [trace], {
        title: {text: chart.title, font: {size: 14}}, height: 110 + 26 * chart.labels.length,
        margin: {l: 430, r: 20, t: 40, b: 50},
        xaxis: {title: {text: chart.unit}, type: chart.log ? "log" : "linear"},
        yaxis: {autorange: "reversed", automargin: true},
        shapes: shapes
      }, config);
    });
  }
})();
"""
"""The pages' own script: sortable tables, the time-history plots and mode toggles, the bar
charts. It reads its data from the JSON blocks ``histories-data`` and ``bars-data``."""


CSS = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1200px;
       padding: 0 1.2em 3em; color: #222; }
h1 { font-size: 1.6em; margin-top: 0.8em; } h2 { border-bottom: 1px solid #ccc; margin-top: 1.8em; }
nav { position: sticky; top: 0; background: #fff; padding: 0.4em 0; border-bottom: 1px solid #eee;
      z-index: 10; }
nav a { margin-right: 1em; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 13px; }
th, td { border: 1px solid #ddd; padding: 2px 7px; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
table.sortable th { cursor: pointer; }
th[aria-sort="ascending"]::after { content: " \\25B2"; }
th[aria-sort="descending"]::after { content: " \\25BC"; }
td.t { text-align: left; }
td.best { background: #d8f0d8; font-weight: bold; }
td.pass { background: #d8f0d8; } td.miss { background: #f6d5d5; font-weight: bold; }
td.bad { background: #f6d5d5; }
pre { background: #f7f7f7; padding: 0.6em; overflow-x: auto; font-size: 12.5px; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figure img { max-width: 560px; border: 1px solid #ddd; }
figcaption { font-size: 12px; color: #555; }
video { max-width: 100%; border: 1px solid #ccc; }
.note { color: #555; } .warn { color: #a00; font-weight: bold; }
.plot { width: 100%; }
.scroll { max-height: 36em; overflow: auto; }
"""


def _csp_hash(script: str) -> str:
    digest = hashlib.sha256(script.encode("utf-8")).digest()
    return "'sha256-" + base64.b64encode(digest).decode("ascii") + "'"


def page(title: str, body: str, *, plotly: bool = False, sections: Sequence[str] = ()) -> str:
    """A complete HTML document: ``body`` (already HTML) under a heading and a section menu.

    Args:
        title: Page title (plain text; escaped here).
        body: The page's HTML (built with :func:`esc` and :func:`table`).
        plotly: Inline ``plotly.min.js`` (needed for time histories and bar charts).
        sections: ``(id, label)`` pairs written as ``"id|label"`` for the menu.
    """
    scripts = ([plotly_js()] if plotly else []) + [PAGE_JS]
    csp = (
        "default-src 'none'; img-src 'self' data: file:; media-src 'self' file:; "
        "style-src 'unsafe-inline'; font-src data:; "
        f"script-src {' '.join(_csp_hash(s) for s in scripts)}"
    )
    menu = "".join(
        f'<a href="#{esc(ident)}">{esc(label)}</a>'
        for ident, _, label in (s.partition("|") for s in sections)
    )
    tags = "".join(f"<script>{s}</script>" for s in scripts)
    return (
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{esc(csp)}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{esc(title)}</h1>"
        + (f"<nav>{menu}</nav>" if menu else "")
        + body
        + tags
        + "</body></html>\n"
    )


def machine_table() -> str:
    """The machine and library versions writing the page (``bench.results.machine_info``)."""
    from harness.bench.results import machine_info

    m = machine_info()
    versions = m.pop("versions", {})
    rows = [(k, v) for k, v in m.items()] + [(f"version {k}", v) for k, v in versions.items()]
    try:
        from importlib import metadata

        rows.insert(0, ("rhc-testbed", metadata.version("rhc-testbed")))
    except metadata.PackageNotFoundError:
        pass
    return (
        '<p class="note">The machine and library versions that wrote this page.</p>'
        + key_values(rows)
    )


def write_page(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary sibling and a rename (never half a page)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
