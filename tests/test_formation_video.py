"""The formation video: decoded back and checked against the recorded runs, and played in
Chromium.

The runs are two modes of ``formation_square_v1`` cut to 2 s. Checks: the frame count is
duration x fps; the panes start identical (same starts) and part; every rover's colour sits
where a closed-form pinhole projection of its logged chassis position lands; the frames
drawn from the filmed subset of the steps equal those drawn from every step; the HUD series
are the formation error and separation of the recorded states; the MP4 plays to its end in
headless Chromium.
"""

from __future__ import annotations

import functools
import http.server
import math
import pickle
import threading

import cv2
import numpy as np
import pytest

from harness.formation_runs import load_formation_with, record_formation
from harness.plants.mujoco_formation import rover_colors
from harness.video import render
from harness.video.compose import Track, VideoSettings
from harness.video.formation import (
    FormationView,
    film_logs,
    formation_builder,
    render_formation_snapshots,
    render_formation_video,
)
from harness.video.render import RendererUnavailable
from tests.conftest import CHROMIUM, launch_chromium, skip_or_fail_in_ci

DURATION, FPS, PANE = 2.0, 10, (640, 480)
MODES = ("centralised", "distributed")


@pytest.fixture(scope="module")
def backend():
    try:
        return render.select_backend()
    except RendererUnavailable as err:
        skip_or_fail_in_ci(f"no offscreen GL backend: {err}")


@pytest.fixture(scope="module")
def records():
    scenario = load_formation_with("formation_square_v1", {"run.duration": DURATION})
    return {m: record_formation(scenario, m, 1) for m in MODES}


@pytest.fixture(scope="module")
def video(backend, records, tmp_path_factory):
    path = tmp_path_factory.mktemp("formation_video") / "square.mp4"
    settings = VideoSettings(fps=FPS, size=PANE, render_procs=1)
    result = render_formation_video(records, path, settings)
    return result, path, settings


def decode(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    return frames, count


def _view(records, settings, keep_all=False) -> FormationView:
    builder, logs = formation_builder(records, settings.fps, keep_all)
    return builder.build_view([Track.of(m, lg) for m, lg in logs.items()], settings)


def test_frame_count_size_and_panes(video):
    result, path, _ = video
    frames, count = decode(path)
    n = int(math.ceil(DURATION * FPS))
    assert result.n_frames == n == len(frames) == count == 20
    assert frames[0].shape == (PANE[1], 2 * PANE[0], 3)
    w = PANE[0]
    hud = 90  # rows of the HUD block (its label differs between the panes)

    def pane_gap(frame):
        a = frame[hud:, 2:w].astype(float)
        b = frame[hud:, w + 2 :].astype(float)
        return float(np.abs(a - b).mean())

    # the same starts: the panes agree below the HUD (H.264 noise only) ...
    assert pane_gap(frames[0]) < 1.0
    # ... and the two controllers drive the rovers apart
    assert pane_gap(frames[-1]) > 3 * pane_gap(frames[0]) + 1.0


def _pinhole(point, lookat, distance, fovy_deg, width, height):
    """Closed-form overhead pinhole projection (camera above ``lookat``, +x right, +y up)."""
    depth = distance - point[2]
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return np.array(
        [
            width / 2 + f * (point[0] - lookat[0]) / depth,
            height / 2 - f * (point[1] - lookat[1]) / depth,
        ]
    )


def _hue(rgb):
    return float(cv2.cvtColor(np.uint8([[rgb]]), cv2.COLOR_RGB2HSV)[0, 0, 0])


def _chassis_tops(view: FormationView, qpos: np.ndarray) -> np.ndarray:
    """World centres ``(N, 3)`` m of the chassis boxes' top faces posed at ``qpos`` (MuJoCo's
    kinematics of the replay scene)."""
    import mujoco

    data = mujoco.MjData(view.model)
    for i in range(view.n):
        view.scene.set_pose(data, i, qpos[9 * i : 9 * i + 9])
    mujoco.mj_forward(view.model, data)
    out = []
    for i in range(view.n):
        g = mujoco.mj_name2id(view.model, mujoco.mjtObj.mjOBJ_GEOM, f"rover{i}/chassis_geom")
        out.append(data.geom_xpos[g] + [0.0, 0.0, view.model.geom_size[g][2]])
    return np.array(out)


def test_rover_colours_sit_at_their_projected_positions(video, records):
    _, path, settings = video
    frames, _ = decode(path)
    w, h = PANE
    view = _view(records, settings)
    try:
        cam, fovy = view.camera, float(view.model.vis.global_.fovy)
        tops = {
            (mode, index): _chassis_tops(view, rec.qpos[_step(rec, index / FPS)])
            for mode, rec in records.items()
            for index in (0, 10, 19)
        }
    finally:
        view.close()
    hues = [_hue([255 * c for c in col[:3]]) for col in rover_colors(4)]
    for k, mode in enumerate(records):
        for index in (0, 10, 19):
            pane = frames[index][:, k * w : (k + 1) * w]
            hsv = cv2.cvtColor(pane, cv2.COLOR_RGB2HSV).astype(float)
            for i in range(4):
                want = _pinhole(tops[mode, index][i], cam.lookat, cam.distance, fovy, w, h) - 0.5
                dh = np.abs(hsv[..., 0] - hues[i])
                # lit and clipped at 255 the chassis keeps its hue within 16 (the four rovers'
                # hues are at least 35 apart, so this names one rover)
                mask = (np.minimum(dh, 180 - dh) < 16) & (hsv[..., 1] > 25) & (hsv[..., 2] > 120)
                # the lit top face shades from pale to full colour (S > 25); an opening removes the
                # thin trails and the 2 px slot rings drawn in the same hue
                mask = cv2.morphologyEx(
                    mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)
                )
                r0, c0 = int(round(want[1])), int(round(want[0]))
                rows, cols = np.nonzero(mask[r0 - 30 : r0 + 31, c0 - 30 : c0 + 31])
                assert rows.size >= 20, f"{mode} rover{i} frame {index}: its colour is not there"
                got = np.array([cols.mean() + c0 - 30, rows.mean() + r0 - 30])
                # the blob's centroid vs the top face's projected centre, on a chassis about
                # 40 px long: 3 px for the visible side faces, the start of the rover's own
                # trail and chroma subsampling (another rover is at least 30 px away)
                np.testing.assert_allclose(got, want, atol=3.0, err_msg=f"{mode} rover{i} {index}")


def test_the_slots_are_drawn_as_rings_in_their_rovers_colours(video, records):
    _, path, settings = video
    frames, _ = decode(path)
    w, h = PANE
    view = _view(records, settings)
    try:
        cam, fovy = view.camera, float(view.model.vis.global_.fovy)
    finally:
        view.close()
    slots = next(iter(records.values())).log.slots.reshape(4, 4)[:, [0, 2]]
    hues = [_hue([255 * c for c in col[:3]]) for col in rover_colors(4)]
    angles = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    for k in range(len(records)):
        hsv = cv2.cvtColor(frames[0][:, k * w : (k + 1) * w], cv2.COLOR_RGB2HSV).astype(float)
        for i in range(4):
            c = _pinhole((*slots[i], 0.0), cam.lookat, cam.distance, fovy, w, h) - 0.5
            ring = np.round(c + 9.0 * np.column_stack([np.cos(angles), np.sin(angles)]))
            px = hsv[ring[:, 1].astype(int), ring[:, 0].astype(int)]
            dh = np.abs(px[:, 0] - hues[i])
            own = (np.minimum(dh, 180 - dh) < 10) & (px[:, 1] > 100)
            # a 9 px ring in the slot's rover colour around the projected slot (no rover
            # stands on a slot at t = 0)
            assert own.mean() > 0.7, (k, i, own.mean())


def _step(rec, at: float) -> int:
    return int(np.searchsorted(rec.t, at, side="right") - 1)


def test_filmed_subset_draws_the_same_pixels_as_every_step(backend, records):
    settings = VideoSettings(fps=FPS, size=(160, 120))
    sparse, full = _view(records, settings), _view(records, settings, keep_all=True)
    try:
        for at in (0.0, 0.7, 1.3, 1.9):
            np.testing.assert_array_equal(sparse.frame(at), full.frame(at))
    finally:
        sparse.close()
        full.close()
    builder, logs = formation_builder(records, FPS)
    assert all(
        lg.t.size < rec.t.size / 5 for lg, rec in zip(logs.values(), records.values(), strict=True)
    )
    pickle.loads(pickle.dumps(builder))  # plain data: it travels to render workers


class _Frames:
    """A frame sink that keeps copies of the raw RGB arrays (before any encoding)."""

    def __init__(self, size):
        self.size, self.frames = size, []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def write(self, frame):
        self.frames.append(np.array(frame))


def test_two_render_processes_draw_the_serial_frames(backend, records):
    from harness.video.compose import frame_times
    from harness.video.frames import render_frames

    settings = VideoSettings(fps=5, size=(160, 120))
    builder, logs = formation_builder(records, settings.fps)
    tracks = [Track.of(m, lg) for m, lg in logs.items()]
    times = frame_times(tracks, settings.fps)
    sinks = []

    def open_sink(size):
        sinks.append(_Frames(size))
        return sinks[-1]

    assert render_frames(builder, tracks, settings, times, open_sink, procs=1)[1] == 1
    assert render_frames(builder, tracks, settings, times, open_sink, procs=2)[1] == 2
    serial, parallel = sinks
    assert len(serial.frames) == len(parallel.frames) == 10
    for i, (a, b) in enumerate(zip(serial.frames, parallel.frames, strict=True)):
        assert np.array_equal(a, b), f"frame {i} differs between 1 and 2 render processes"


def test_hud_series_are_the_recorded_formation_error_and_separation(records):
    _, runs = film_logs(records, FPS, keep_all=True)
    _, sparse = film_logs(records, FPS)
    for mode, rec in records.items():
        lg = rec.log
        for frame in range(0, 20, 3):  # the video's series at its frames: the same values
            assert sparse[mode].at(frame / FPS) == runs[mode].at(frame / FPS)
        for at in (0.0, 0.55, 1.99):
            step = int(np.searchsorted(rec.t, at, side="right") - 1)
            pos = rec.x[step].reshape(4, 4)[:, [0, 2]]
            d = lg.offsets
            pairs = [
                np.linalg.norm(pos[i] - pos[j] - (d[i] - d[j]))
                for i in range(4)
                for j in range(i + 1, 4)
            ]
            sep = min(np.linalg.norm(pos[i] - pos[j]) for i in range(4) for j in range(i + 1, 4))
            err, got_sep, so_far, hits = runs[mode].at(at)
            assert err == pytest.approx(math.sqrt(np.mean(np.square(pairs))), rel=1e-12)
            assert got_sep == pytest.approx(sep, rel=1e-12)
            assert so_far == pytest.approx(lg.min_separation[: step + 1].min(), rel=1e-12)
            assert hits == 0


def test_snapshot_is_a_png_of_the_frame_size(backend, records, tmp_path):
    settings = VideoSettings(fps=FPS, size=(160, 120))
    (path,) = render_formation_snapshots(records, [1.0], tmp_path, settings)
    image = cv2.imread(str(path))
    assert image.shape == (120, 320, 3)


PAGE = """<!doctype html><html><body>
<video id="v" src="square.mp4" muted playsinline preload="auto"></video>
<script>
  const v = document.getElementById("v");
  window.result = {events: []};
  for (const e of ["loadedmetadata", "playing", "ended", "error"]) {
    v.addEventListener(e, () => window.result.events.push(e));
  }
  v.addEventListener("ended", () => { window.result.ended_at = v.currentTime; });
  v.addEventListener("error", () => { window.result.error = v.error && v.error.code; });
</script></body></html>"""


@pytest.mark.browser
def test_chromium_plays_the_formation_video_to_the_end(video):
    if not CHROMIUM.exists():
        skip_or_fail_in_ci(f"no Chromium at {CHROMIUM}")
    try:
        from playwright import sync_api
    except ImportError:
        skip_or_fail_in_ci("playwright is not installed")
    _, path, _ = video
    (path.parent / "index.html").write_text(PAGE)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(path.parent))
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
                    "document.getElementById('v').readyState >= 1 || window.result.error",
                    timeout=30_000,
                )
                meta = page.evaluate(
                    "() => { const v = document.getElementById('v');"
                    " return {w: v.videoWidth, h: v.videoHeight, d: v.duration}; }"
                )
                assert (meta["w"], meta["h"]) == (2 * PANE[0], PANE[1])
                assert meta["d"] == pytest.approx(DURATION, abs=1e-3)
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
    finally:
        server.shutdown()
        server.server_close()
        thread.join()
    assert result.get("error") is None, result
    assert "playing" in result["events"] and "ended" in result["events"]
    assert result["ended_at"] == pytest.approx(DURATION, abs=1e-3)


def test_a_moving_formation_draws_its_slots_where_the_centre_path_has_them():
    scenario = load_formation_with("formation_figure_eight_v1", {"run.duration": 1.0})
    rec = record_formation(scenario, "centralised", 0)
    _, runs = film_logs({"centralised": rec}, FPS)
    run, states = runs["centralised"], rec.log.slot_states.reshape(-1, 4, 4)[:, :, [0, 2]]
    assert np.ptp(states[:, 0], axis=0).max() > 0.01  # the slots do move
    for k in (0, 3, 9):
        np.testing.assert_array_equal(run.slots_at(rec.log.t[k]), states[k])
        mid = 0.5 * (rec.log.t[k] + rec.log.t[k + 1])
        np.testing.assert_allclose(run.slots_at(mid), 0.5 * (states[k] + states[k + 1]), atol=1e-12)
