"""The MP4 the testbed writes plays in a real browser (headless Chromium via Playwright).

Skipped where no Chromium is installed at /usr/bin/chromium (Debian package ``chromium``),
except under CI, which installs it: there its absence fails the test.
"""

from __future__ import annotations

import functools
import http.server
import threading

import numpy as np
import pytest

from harness.video.encode import VideoWriter
from tests.conftest import CHROMIUM, launch_chromium, skip_or_fail_in_ci

pytestmark = [pytest.mark.browser]


@pytest.fixture(autouse=True)
def _chromium_present():
    if not CHROMIUM.exists():
        skip_or_fail_in_ci(f"no Chromium at {CHROMIUM}")


WIDTH, HEIGHT, FPS, N_FRAMES = 320, 240, 30, 45  # 1.5 s of video

PAGE = """<!doctype html><html><body>
<video id="v" src="clip.mp4" muted playsinline preload="auto"></video>
<script>
  const v = document.getElementById("v");
  window.result = {events: []};
  for (const e of ["loadedmetadata", "canplay", "playing", "ended", "error"]) {
    v.addEventListener(e, () => window.result.events.push(e));
  }
  v.addEventListener("ended", () => { window.result.ended_at = v.currentTime; });
  v.addEventListener("error", () => { window.result.error = v.error && v.error.code; });
</script></body></html>"""


@pytest.fixture()
def served(tmp_path):
    with VideoWriter(tmp_path / "clip.mp4", WIDTH, HEIGHT, fps=FPS) as writer:
        for i in range(N_FRAMES):
            frame = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)
            frame[:, : (i + 1) * WIDTH // N_FRAMES] = (40, 160, 220)  # a growing bar
            writer.write(frame)
    (tmp_path / "index.html").write_text(PAGE)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a, **k: None  # type: ignore[attr-defined]
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/index.html"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def test_chromium_plays_the_mp4_to_the_end(served):
    try:
        from playwright import sync_api
    except ImportError:
        skip_or_fail_in_ci("playwright is not installed")
    with sync_api.sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            page = browser.new_page()
            page.goto(served)
            page.wait_for_function(
                "document.getElementById('v').readyState >= 1 || window.result.error",
                timeout=30_000,
            )
            meta = page.evaluate(
                "() => { const v = document.getElementById('v');"
                " return {w: v.videoWidth, h: v.videoHeight, d: v.duration,"
                " err: v.error && v.error.code}; }"
            )
            assert meta["err"] is None
            assert (meta["w"], meta["h"]) == (WIDTH, HEIGHT)
            # N frames at FPS: the container's duration is N / FPS (1 ms for rounding)
            assert meta["d"] == pytest.approx(N_FRAMES / FPS, abs=1e-3)
            page.evaluate(
                "() => { const v = document.getElementById('v');"
                " v.playbackRate = 4; return v.play(); }"
            )
            page.wait_for_function(
                "window.result.events.includes('ended') || window.result.error",
                timeout=30_000,
            )
            result = page.evaluate("() => window.result")
        finally:
            browser.close()
    assert result.get("error") is None, result
    assert "playing" in result["events"] and "ended" in result["events"]
    assert result["ended_at"] == pytest.approx(N_FRAMES / FPS, abs=1e-3)
