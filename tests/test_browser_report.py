"""The report pages work in a real browser from ``file://`` (headless Chromium via Playwright).

Each kind of page (compare with a video, sweep, benchmark) is opened from disk and must load
without a console error, with every image decoded (``naturalWidth > 0``), its scripts run
under the page's Content-Security-Policy, and a scenario description holding ``<script>``
shown as text. The compare page's video plays to ``ended``; its interactive plots have one
trace per mode; the sweep table sorts when a header is clicked.

Skipped where no Chromium is installed at /usr/bin/chromium (Debian package ``chromium``),
except under CI, which installs it: there its absence fails the test.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from harness.cli import main
from harness.video.encode import VideoWriter
from tests.conftest import CHROMIUM, launch_chromium, skip_or_fail_in_ci
from tests.report_data import (
    HOSTILE,
    SHORT_MODES,
    SWEEP_MODES,
    SWEEP_SEEDS,
    bench_result,
    compare_folder,
    sweep_folder,
)

pytestmark = [pytest.mark.browser]

CLIP_FRAMES, CLIP_FPS = 24, 24  # a 1 s clip stands in for the rendered comparison


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    if not CHROMIUM.exists():
        skip_or_fail_in_ci(f"no Chromium at {CHROMIUM}")
    try:
        from playwright import sync_api
    except ImportError:
        skip_or_fail_in_ci("playwright is not installed")
    with sync_api.sync_playwright() as pw:
        b = launch_chromium(pw)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def pages(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("browser_report")
    compare = compare_folder(root)
    clip = root / "videos" / "clip.mp4"
    clip.parent.mkdir()
    with VideoWriter(clip, 160, 120, fps=CLIP_FPS) as writer:
        for i in range(CLIP_FRAMES):
            frame = np.zeros((120, 160, 3), dtype=np.uint8)
            frame[:, : (i + 1) * 160 // CLIP_FRAMES] = (40, 160, 220)
            writer.write(frame)
    assert main(["report", str(compare), "--video", str(clip)]) == 0
    sweep = sweep_folder(root, "--report")
    bench = root / "bench.json"
    bench.write_text(json.dumps(bench_result()))
    assert main(["report", str(bench)]) == 0
    return {
        "compare": compare / "report.html",
        "sweep": sweep / "report.html",
        "bench": root / "bench.html",
    }


def _open(browser, path: Path):
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(path.resolve().as_uri(), wait_until="load")
    return page, errors


def _images(page) -> list[list]:
    return page.evaluate(
        "() => Array.from(document.images).map(i => [i.getAttribute('src'), i.complete,"
        " i.naturalWidth])"
    )


def _check_common(page, errors: list[str], n_images_min: int) -> None:
    page.wait_for_function(
        "() => Array.from(document.images).every(i => i.complete)", timeout=30_000
    )
    images = _images(page)
    assert len(images) >= n_images_min
    assert [src for src, _, w in images if w <= 0] == []
    assert page.title().endswith(": report") and "pwned" not in page.title()
    assert errors == []


def test_compare_page(browser, pages) -> None:
    page, errors = _open(browser, pages["compare"])
    try:
        page.wait_for_function(
            "() => document.querySelectorAll('#histories-plots .js-plotly-plot').length > 0",
            timeout=30_000,
        )
        _check_common(page, errors, n_images_min=10)
        traces = page.evaluate(
            "() => Array.from(document.querySelectorAll('#histories-plots .js-plotly-plot'))"
            ".map(d => d.data.map(t => t.name))"
        )
        assert len(traces) >= 6  # 4 states and 2 inputs at least
        assert all(names == list(SHORT_MODES) for names in traces)
        # the description is text on the page, not markup
        texts = page.evaluate(
            "() => Array.from(document.querySelectorAll('#scenario p')).map(p => p.textContent)"
        )
        assert HOSTILE in texts
        assert page.evaluate("() => document.querySelectorAll('#scenario b').length") == 2
        # the mode boxes hide a mode in every plot
        page.click("input.mode-toggle[data-index='1']")
        visible = page.evaluate(
            "() => Array.from(document.querySelectorAll('#histories-plots .js-plotly-plot'))"
            ".map(d => d.data[1].visible)"
        )
        assert set(visible) == {"legendonly"}
        # the linked video plays to its end
        page.evaluate(
            "() => { const v = document.getElementById('comparison-video');"
            " window.ended = false; v.addEventListener('ended', () => { window.ended = true; });"
            " v.muted = true; v.playbackRate = 4; return v.play(); }"
        )
        page.wait_for_function("() => window.ended === true", timeout=30_000)
        duration = page.evaluate("() => document.getElementById('comparison-video').duration")
        assert duration == pytest.approx(CLIP_FRAMES / CLIP_FPS, abs=1e-3)
        assert errors == []
    finally:
        page.close()


def test_sweep_page(browser, pages) -> None:
    page, errors = _open(browser, pages["sweep"])
    try:
        _check_common(page, errors, n_images_min=3)
        texts = page.evaluate(
            "() => Array.from(document.querySelectorAll('#scenario p')).map(p => p.textContent)"
        )
        assert HOSTILE in texts
        col = page.evaluate(
            "() => Array.from(document.querySelectorAll('#summary-table thead th'))"
            ".map(t => t.textContent).indexOf('final_error')"
        )
        assert col > 0

        def column() -> list[float]:
            return page.evaluate(
                f"() => Array.from(document.querySelectorAll('#summary-table tbody tr'))"
                f".map(r => parseFloat(r.cells[{col}].getAttribute('data-v')))"
            )

        before = column()
        assert len(before) == SWEEP_SEEDS * len(SWEEP_MODES)
        header = f"#summary-table thead th:nth-child({col + 1})"
        page.click(header)
        assert column() == sorted(before)
        page.click(header)
        assert column() == sorted(before, reverse=True)
        assert errors == []
    finally:
        page.close()


def test_bench_page(browser, pages) -> None:
    page, errors = _open(browser, pages["bench"])
    try:
        page.wait_for_function(
            "() => document.querySelectorAll('#bar-plots .js-plotly-plot').length === 3",
            timeout=30_000,
        )
        _check_common(page, errors, n_images_min=0)
        bars = page.evaluate(
            "() => Array.from(document.querySelectorAll('#bar-plots .js-plotly-plot'))"
            ".map(d => [d.data.length, d.data[0].type, d.data[0].x.length])"
        )
        assert bars == [[1, "bar", 2], [1, "bar", 3], [1, "bar", 2]]
        marks = page.evaluate(
            "() => Array.from(document.querySelectorAll('#targets td.pass, #targets td.miss'))"
            ".map(td => td.textContent)"
        )
        assert marks == ["PASS", "MISS", "PASS"]
        assert errors == []
    finally:
        page.close()
