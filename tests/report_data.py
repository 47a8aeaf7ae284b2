"""Small folders for the report tests: a short ODE comparison, a tiny sweep, a bench result.

Each is produced by the real commands (``harness.cli.main``) from library files shortened to a
few seconds, with a description holding markup that the pages must show as text.
"""

from __future__ import annotations

import tomllib
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

from harness.cli import main
from harness.typed_toml import to_toml

ROOT = Path(__file__).resolve().parents[1]
HOSTILE = 'probe <script>document.title = "pwned"</script> & <b>bold</b>'
"""Scenario description with markup: every page must show it literally."""
SHORT_MODES = ("ideal", "unmodified", "corrected")
SHORT_DURATION = 3.0  # s: six control periods of h = 0.5 s
SWEEP_SEEDS = 2
SWEEP_MODES = ("unmodified", "corrected")


def _library(rel: str) -> dict[str, Any]:
    return tomllib.loads((ROOT / "harness" / rel).read_text(encoding="utf-8"))


def short_scenario(folder: Path) -> Path:
    """``thesis_ch4_delay_v1`` over :data:`SHORT_DURATION` s with :data:`HOSTILE` as its
    description, written to ``folder/report_probe_v1.toml``."""
    data = _library("scenarios/thesis_ch4_delay_v1.toml")
    data["name"] = "report_probe_v1"
    data["description"] = HOSTILE
    data["run"]["duration"] = SHORT_DURATION
    path = folder / "report_probe_v1.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    return path


def compare_folder(folder: Path, *extra: str) -> Path:
    """Run ``compare`` of :func:`short_scenario` into ``folder/compare`` (``extra`` options)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "compare"
    code = main(
        [
            "compare",
            str(short_scenario(folder)),
            "--modes",
            ",".join(SHORT_MODES),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
    )
    assert code == 0
    return out


def sweep_folder(folder: Path, *extra: str) -> Path:
    """``sweep_thesis_ch4_seeds_v1`` cut to :data:`SWEEP_SEEDS` seeds of 2 s with saved logs,
    run into ``folder/sweep``."""
    folder.mkdir(parents=True, exist_ok=True)
    data = _library("scenarios/sweeps/sweep_thesis_ch4_seeds_v1.toml")
    data["description"] = HOSTILE
    data["run"]["duration"] = 2.0
    data["sweep"].update(name="report_probe_sweep", seeds=SWEEP_SEEDS, save_logs=True)
    data["sweep"]["modes"] = list(SWEEP_MODES)
    spec = folder / "report_probe_sweep.toml"
    spec.write_text(to_toml(data), encoding="utf-8")
    out = folder / "sweep"
    assert main(["sweep", str(spec), "--workers", "1", "--out", str(out), *extra]) == 0
    return out


def bench_result() -> dict[str, Any]:
    """A benchmark result in :meth:`harness.bench.results.Results.to_json` form: two timed
    rows and three targets (a passing and a missing ratio, a passing ``<=``)."""
    from harness.bench.results import Results, Stats, machine_info

    res = Results(machine=machine_info())
    res.add("solvers", "qp", Stats(5, 2e-5, 1e-5, 3e-5, 1e-5, 4e-5))
    res.add("solvers", "ipopt", Stats(5, 2e-3, 1e-3, 3e-3, 1e-3, 4e-3))
    res.target("flat QP vs IPOPT (speed-up)", 100.0, 50.0, ">=", "x")
    res.target("flat QP vs python-control (speed-up)", 500.0, 1000.0, ">=", "x")
    res.target("constrained solve median", 20.0, 50.0, "<=", "us")
    return res.to_json()


class _Tables(HTMLParser):
    """Collects every table as rows of ``(text, class)`` cells, the JSON data blocks, the
    elements' ``src`` / ``href`` values and the script elements' types."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[list[list[tuple[str, str]]]] = []
        self.blocks: dict[str, str] = {}
        self.urls: list[str] = []  # every src and href of an element
        self.scripts: list[str | None] = []  # the type of each script element
        self._cell: list[str] | None = None
        self._cls = ""
        self._block: str | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self.urls += [v for k, v in attrs if k in ("src", "href") and v is not None]
        if tag == "script":
            self.scripts.append(a.get("type"))
        if tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell, self._cls = [], a.get("class") or ""
        elif tag == "script" and a.get("type") == "application/json":
            self._block = a.get("id") or ""
            self.blocks[self._block] = ""

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append(("".join(self._cell), self._cls))
            self._cell = None
        elif tag == "script":
            self._block = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)
        if self._block is not None:
            self.blocks[self._block] += data


def parse_page(text: str) -> _Tables:
    """The tables and JSON blocks of a page."""
    parser = _Tables()
    parser.feed(text)
    return parser
