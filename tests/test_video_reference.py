"""The reference path of a tracking scenario in the comparison video.

A synthetic unicycle log (the rover driving a straight line) is filmed in the project's rover
arena with a circular reference whose geometry is known in closed form: the dashes of the
drawn path must sit where the camera's projection puts the circle's arc (and the gaps must
not), in a still and in the decoded MP4; the trail follows the rover's ``(x, y)``; the
head-up display gets the rover's distance to the reference point of the frame's time; the
MP4 plays in Chromium. The scenario side (``harness.video.cli``) is checked against the
lemniscate's closed form.
"""

from __future__ import annotations

import functools
import http.server
import math
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest

from harness.scenario import load_scenario
from harness.video import compose, render
from harness.video.cli import reference_samples, scene_for
from harness.video.compose import (
    REFERENCE_DASH,
    VideoSettings,
    build_view,
    hud_band,
    reference_point,
    render_comparison_video,
    tracks_of,
    world_to_pixel,
)
from harness.video.render import RendererUnavailable
from harness.video.scenes import RoverSceneBuilder
from tests.conftest import launch_chromium, skip_or_fail_in_ci

CENTER, RADIUS, LOOP = (0.5, -0.4), 1.2, 4.0  # the reference circle: m, m, s per loop
DURATION, FPS, PANE = 4.0, 10, (320, 240)


def circle(t: np.ndarray) -> np.ndarray:
    """The reference point ``(n, 2)`` in m at times ``t`` (s): counter-clockwise from angle 0."""
    phi = 2 * math.pi * np.asarray(t) / LOOP
    return np.column_stack([CENTER[0] + RADIUS * np.cos(phi), CENTER[1] + RADIUS * np.sin(phi)])


@dataclass
class Log:
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    extra: dict = field(default_factory=dict)
    failure: object = None


def line_log(dt: float = 0.01) -> Log:
    """The unicycle ``[x, y, th, v, w]`` driving ``y = 1.5`` from ``x = -2`` to ``x = 2``
    (outside the circle) with its rover qpos (free joint + two wheels)."""
    t = np.arange(0.0, DURATION + dt / 2, dt)
    px = -2.0 + 4.0 * t / DURATION
    x = np.column_stack([px, np.full_like(t, 1.5), np.zeros_like(t), np.ones_like(t), 0 * t])
    qpos = np.column_stack([px, np.full_like(t, 1.5), np.zeros((t.size, 1)),
                            np.ones_like(t), np.zeros((t.size, 5))])  # fmt: skip
    return Log(t, x, np.zeros((t.size - 1, 2)), {"qpos": qpos})


@pytest.fixture(scope="module")
def backend():
    try:
        return render.select_backend()
    except RendererUnavailable as err:
        skip_or_fail_in_ci(f"no offscreen GL on this machine: {err}")


def settings(with_reference: bool = True) -> VideoSettings:
    times = np.linspace(0.0, DURATION, 401)
    ref = tuple(
        (float(t), float(p[0]), float(p[1])) for t, p in zip(times, circle(times), strict=True)
    )
    return VideoSettings(
        fps=FPS,
        size=PANE,
        point_indices=(0, 1),
        reference=ref if with_reference else (),
        render_procs=1,
    )


def arc_pixels(view, at: float, which: str) -> np.ndarray:
    """Projected pixels ``(n, 2)`` (continuous ``(column, row)``) of the dashes' (or the
    gaps') mid-points on the circle, in the view's camera after it drew time ``at``."""
    view.frame(at)
    dash = REFERENCE_DASH * view.trail_radius
    offset = 0.5 if which == "dash" else 1.5
    s = np.arange(offset * dash, 2 * math.pi * RADIUS - dash, 2 * dash)
    phi = s / RADIUS
    pts = np.column_stack([CENTER[0] + RADIUS * np.cos(phi), CENTER[1] + RADIUS * np.sin(phi)])
    w, h = PANE
    px = world_to_pixel(view.renderer.scene, w, h, np.column_stack([pts, np.zeros(len(pts))]))
    mark = world_to_pixel(view.renderer.scene, w, h, np.array([[*circle([at])[0], 0.0]]))[0]
    free = np.linalg.norm(px - mark, axis=1) > 18  # off the target mark (ring and cross)
    free &= (px[:, 0] > 2) & (px[:, 0] < w - 2) & (px[:, 1] < h - 2)  # in the image
    return px[free & (px[:, 1] > hud_band(1, h) * h + 4)]  # and below the head-up display


def darkness(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """The darkest channel value in the 3x3 block around each pixel (0 black, 255 white)."""
    out = []
    for c, r in pixels:
        i, j = int(r), int(c)
        out.append(int(image[i - 1 : i + 2, j - 1 : j + 2].max(axis=2).min()))
    return np.array(out)


@pytest.fixture(scope="module")
def filmed(backend, tmp_path_factory):
    logs = {"rti": line_log()}
    scene = RoverSceneBuilder()
    view = build_view(scene, tracks_of(logs, scene), settings())
    try:
        dash, gap = arc_pixels(view, 2.0, "dash"), arc_pixels(view, 2.0, "gap")
        still = view.frame(2.0).copy()
    finally:
        view.close()
    out = tmp_path_factory.mktemp("ref") / "clip.mp4"
    render_comparison_video(logs, scene, out, settings())
    return logs, scene, still, dash, gap, out


def test_the_dashes_sit_on_the_projected_reference_and_the_gaps_stay_floor(filmed):
    _, _, still, dash, gap, _ = filmed
    assert len(dash) > 20 and len(gap) > 20
    # the path is near black (0.05 of white); the floor's checker is 180-220
    assert np.all(darkness(still, dash) < 60), darkness(still, dash)
    assert np.all(darkness(still, gap) > 150), darkness(still, gap)


def test_the_decoded_mp4_frame_shows_the_same_path(filmed):
    _, _, _, dash, gap, path = filmed
    cap = cv2.VideoCapture(str(path))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 20)  # t = 2.0 s
    ok, bgr = cap.read()
    cap.release()
    assert ok
    frame = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    assert np.all(darkness(frame, dash) < 80), darkness(frame, dash)
    assert np.all(darkness(frame, gap) > 140), darkness(frame, gap)


def test_without_a_reference_no_path_is_drawn(filmed, backend):
    logs, scene, _, _, _, _ = filmed
    view = build_view(scene, tracks_of(logs, scene), settings(with_reference=False))
    try:
        # the framing differs without the circle: where its dashes would be in this view
        dash = arc_pixels(view, 2.0, "dash")
        plain = view.frame(2.0).copy()
    finally:
        view.close()
    assert len(dash) > 10
    assert np.all(darkness(plain, dash) > 150), darkness(plain, dash)


def test_the_trail_follows_the_unicycle_position(filmed, backend):
    logs, scene, _, _, _, _ = filmed
    view = build_view(scene, tracks_of(logs, scene), settings())
    try:
        image = view.frame(2.0)  # the rover is at (0, 1.5)
        w, h = PANE

        def tinted(xw: float) -> bool:
            p = world_to_pixel(view.renderer.scene, w, h, np.array([[xw, 1.5, 0.004]]))[0]
            patch = image[int(p[1]) - 1 : int(p[1]) + 2, int(p[0]) - 1 : int(p[0]) + 2]
            hsv = cv2.cvtColor(patch, cv2.COLOR_RGB2HSV).reshape(-1, 3)
            return bool(np.any(hsv[:, 1] > 60))  # the floor is grey (saturation < 20)

        behind = [tinted(xw) for xw in np.linspace(-1.8, -0.6, 6)]
        ahead = [tinted(xw) for xw in np.linspace(0.6, 1.8, 6)]
    finally:
        view.close()
    assert all(behind), behind
    assert not any(ahead), ahead


def test_the_hud_gets_the_distance_to_the_reference_point(filmed, backend, monkeypatch):
    logs, scene, _, _, _, _ = filmed
    seen: list[float | None] = []
    original = compose.draw_hud

    def spy(*args, **kwargs):
        seen.append(args[8] if len(args) > 8 else kwargs.get("error"))
        return original(*args, **kwargs)

    monkeypatch.setattr(compose, "draw_hud", spy)
    view = build_view(scene, tracks_of(logs, scene), settings())
    try:
        for at in (0.0, 1.3, 3.05):
            view.frame(at)
    finally:
        view.close()
    for at, got in zip((0.0, 1.3, 3.05), seen, strict=True):
        i = int(np.searchsorted(logs["rti"].t, at, side="right") - 1)  # the held state
        want = float(np.hypot(*(logs["rti"].x[i, :2] - circle([at])[0])))
        assert got == pytest.approx(want, abs=2e-3)  # 401 samples: chords 2 cm, sag < 0.1 mm
    np.testing.assert_allclose(reference_point(settings(), 1.0), circle([1.0])[0], atol=1e-3)


def test_the_lemniscate_scenario_films_x_y_and_samples_its_reference():
    scenario = load_scenario("rover_unicycle_lemniscate_v1")
    _, point = scene_for(scenario)
    assert point == (0, 1)  # the unicycle's [x, y], not the double integrator's (x1, x3)
    ref = np.array(reference_samples(scenario))
    s = 2 * math.pi * ref[:, 0] / 9.0  # one loop in 9 s, half width 2 m (the file)
    np.testing.assert_allclose(ref[:, 1], 2.0 * np.sin(s), atol=1e-12)
    np.testing.assert_allclose(ref[:, 2], 2.0 * np.sin(s) * np.cos(s), atol=1e-12)
    assert ref[0, 0] == 0.0 and ref[-1, 0] == pytest.approx(9.0)
    pose = np.array(reference_samples(load_scenario("rover_unicycle_pose_v1")))
    assert np.all(pose[:, 1:] == 0.0)  # the pose task: the origin
    assert reference_samples(load_scenario("rover_ch4_delay_v1")) == ()


PAGE = """<!doctype html><html><body>
<video id="v" src="clip.mp4" muted playsinline preload="auto"></video>
<script>
  const v = document.getElementById("v");
  window.result = {events: []};
  for (const e of ["playing", "ended", "error"]) {
    v.addEventListener(e, () => window.result.events.push(e));
  }
</script></body></html>"""


@pytest.mark.browser
def test_the_reference_video_plays_in_chromium(filmed, tmp_path):
    try:
        from playwright import sync_api
    except ImportError:
        skip_or_fail_in_ci("playwright is not installed")
    (tmp_path / "clip.mp4").write_bytes(filmed[5].read_bytes())
    (tmp_path / "index.html").write_text(PAGE)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a, **k: None  # type: ignore[attr-defined]
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        with sync_api.sync_playwright() as pw:
            browser = launch_chromium(pw)
            try:
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{server.server_address[1]}/index.html")
                page.wait_for_function(
                    "document.getElementById('v').readyState >= 1", timeout=30_000
                )
                meta = page.evaluate(
                    "() => { const v = document.getElementById('v');"
                    " return {w: v.videoWidth, h: v.videoHeight, d: v.duration}; }"
                )
                page.evaluate(
                    "() => { const v = document.getElementById('v');"
                    " v.playbackRate = 4; return v.play(); }"
                )
                page.wait_for_function(
                    "window.result.events.includes('ended') || "
                    "window.result.events.includes('error')",
                    timeout=30_000,
                )
                result = page.evaluate("() => window.result")
            finally:
                browser.close()
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
    assert (meta["w"], meta["h"]) == PANE
    assert meta["d"] == pytest.approx(DURATION, abs=1e-3)  # 40 frames at 10 fps
    assert "playing" in result["events"] and "ended" in result["events"], result
