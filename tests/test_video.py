"""Offscreen rendering and MP4 videos: decoded back and checked against the logged motion.

The scene is a small MJCF of its own (a box rover on a plane, cameras "overhead" and
"tracking") and the logs are duck-typed (t, x, u, extra["qpos"]), so these tests depend on
nothing but harness.video.render and harness.video.compose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import av
import cv2
import mujoco
import numpy as np
import pytest

from harness.video import render
from harness.video.compose import (
    MODE_COLORS,
    TRAIL_SHADE,
    VideoSettings,
    framing_camera,
    hud_band,
    n_video_frames,
    render_comparison_video,
    render_snapshots,
    world_to_pixel,
)
from harness.video.encode import VideoWriter
from harness.video.render import ProbeResult, RendererUnavailable
from tests.conftest import skip_or_fail_in_ci

BOX_HALF = (0.2, 0.15, 0.04)
BOX_Z = 0.05  # chassis centre height, m

_XML = """
<mujoco model="box_rovers">
  <visual>
    <global offwidth="640" offheight="480" fovy="45"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.2 0.2 0.2" specular="0 0 0"/>
  </visual>
  <worldbody>
    <light name="sun" pos="0 0 10" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4"
           specular="0 0 0"/>
    <geom name="floor" type="plane" size="10 10 0.1" rgba="0.25 0.25 0.25 1"/>
    <camera name="overhead" pos="0 0 8" fovy="45"/>
    {bodies}
  </worldbody>
</mujoco>
"""
_BODY = """
    <body name="rover{i}" pos="0 {y} {z}">
      <freejoint name="rover{i}_root"/>
      <geom name="rover{i}_chassis" type="box" size="{hx} {hy} {hz}" rgba="{rgba}"/>
      <camera name="rover{i}_tracking" pos="-1 0 1" xyaxes="0 -1 0 0.5 0 1"/>
    </body>
"""


class BoxScene:
    """K box rovers; rover i's qpos block is its free joint (7 entries)."""

    def __init__(self, colors):
        bodies = "".join(
            _BODY.format(
                i=i,
                y=2.0 * i,
                z=BOX_Z,
                hx=BOX_HALF[0],
                hy=BOX_HALF[1],
                hz=BOX_HALF[2],
                rgba=" ".join(f"{c:g}" for c in col),
            )
            for i, col in enumerate(colors)
        )
        self.model = mujoco.MjModel.from_xml_string(_XML.format(bodies=bodies))

    def set_pose(self, data, index, qpos):
        data.qpos[7 * index : 7 * index + 7] = qpos


@dataclass
class Log:
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    extra: dict = field(default_factory=dict)
    failure: object = None


def straight_log(start, end, duration=2.0, dt=0.01, heading=0.0):
    """Uniform motion of the box centre from ``start`` to ``end`` (m) over ``duration`` s."""
    t = np.arange(0.0, duration + dt / 2, dt)
    s = t / duration
    p = np.outer(1 - s, start) + np.outer(s, end)
    v = (np.asarray(end) - np.asarray(start)) / duration
    x = np.column_stack([p[:, 0], np.full_like(t, v[0]), p[:, 1], np.full_like(t, v[1])])
    quat = [math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)]
    qpos = np.column_stack([p, np.full_like(t, BOX_Z), np.tile(quat, (t.size, 1))])
    u = np.zeros((t.size - 1, 2))
    return Log(t, x, u, {"qpos": qpos})


@pytest.fixture(scope="module")
def backend():
    try:
        return render.select_backend()
    except RendererUnavailable as err:
        skip_or_fail_in_ci(f"no offscreen GL on this machine: {err}")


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


def blob_centroid(image, rgba):
    """Centroid (col, row) of the pixels whose hue matches ``rgba``'s (lit colours vary in
    value but keep their hue)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(float)
    target = cv2.cvtColor(np.uint8([[[255 * c for c in rgba[:3]]]]), cv2.COLOR_RGB2HSV).astype(
        float
    )[0, 0]
    dh = np.abs(hsv[..., 0] - target[0])
    dh = np.minimum(dh, 180 - dh)
    # the chassis is lit to V ~ 215; its trail is the same hue at 0.6x (V ~ 130)
    mask = (dh < 6) & (hsv[..., 1] > 120) & (hsv[..., 2] > 175)
    # an opening removes the thin trail drawn in the same colour and keeps the chassis
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    rows, cols = np.nonzero(mask)
    if rows.size < 12:
        return None
    return np.array([cols.mean(), rows.mean()])


def pinhole(point, lookat, distance, fovy_deg, width, height):
    """Closed-form overhead pinhole projection (camera above ``lookat``, +x right, +y up)."""
    depth = distance - point[2]
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return np.array(
        [
            width / 2 + f * (point[0] - lookat[0]) / depth,
            height / 2 - f * (point[1] - lookat[1]) / depth,
        ]
    )


PANE = (256, 192)
FPS = 10
LOGS = {
    "unmodified": straight_log((-1.5, -1.0), (1.5, -1.0)),
    "corrected": straight_log((-1.0, -1.5), (-1.0, 1.5), heading=math.pi / 2),
}


def test_world_to_pixel_matches_closed_form_pinhole(backend):
    model = BoxScene([MODE_COLORS["corrected"]]).model
    data = mujoco.MjData(model)
    cam = framing_camera(model, np.array([[-2.0, -1.0], [3.0, 2.0]]), aspect=4 / 3, margin=0.3)
    scene = mujoco.MjvScene(model, maxgeom=100)
    mujoco.mj_forward(model, data)
    mujoco.mjv_updateScene(
        model, data, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene
    )
    pts = np.array([[-2.0, -1.0, 0.0], [3.0, 2.0, 0.0], [0.5, 0.5, 0.3], [1.0, -0.2, 0.0]])
    got = world_to_pixel(scene, 640, 480, pts)
    want = np.array([pinhole(p, cam.lookat, cam.distance, 45.0, 640, 480) for p in pts])
    # float32 camera in MjvGLCamera: agreement to well under a pixel
    np.testing.assert_allclose(got, want, atol=0.05)
    # the framed points lie inside the image with the margin left free
    assert np.all(got[:2, 0] > 0) and np.all(got[:2, 0] < 640)
    assert np.all(got[:2, 1] > 0) and np.all(got[:2, 1] < 480)


@pytest.fixture(scope="module")
def comparison(backend, tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "cmp.mp4"
    settings = VideoSettings(fps=FPS, size=PANE)
    result = render_comparison_video(LOGS, BoxScene, out, settings)
    return result, out, settings


def test_comparison_video_frame_count_size_and_stream(comparison):
    result, path, _ = comparison
    frames, count = decode(path)
    n = n_video_frames(2.0, FPS)
    assert n == 20  # 2 s at 10 fps: frames at 0.0, 0.1, ..., 1.9 s
    assert result.n_frames == n and count == n and len(frames) == n
    assert frames[0].shape == (PANE[1], 2 * PANE[0], 3)
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264"
        assert s.codec_context.pix_fmt == "yuv420p"
        assert float(s.duration * s.time_base) == pytest.approx(n / FPS, abs=1e-6)


def mp4_top_level_boxes(path):
    data = Path(path).read_bytes()
    boxes, pos = [], 0
    while pos + 8 <= len(data):
        size = int.from_bytes(data[pos : pos + 4], "big")
        boxes.append(data[pos + 4 : pos + 8].decode("latin-1"))
        if size == 1:
            size = int.from_bytes(data[pos + 8 : pos + 16], "big")
        if size < 8:
            break
        pos += size
    return boxes


def test_faststart_puts_the_index_before_the_media(comparison):
    boxes = mp4_top_level_boxes(comparison[1])
    assert boxes[0] == "ftyp"
    assert boxes.index("moov") < boxes.index("mdat")


def test_rover_blobs_sit_where_the_logged_positions_project(comparison):
    result, path, settings = comparison
    frames, _ = decode(path)
    w, h = PANE
    model = BoxScene([MODE_COLORS["unmodified"]]).model
    pts = np.vstack([lg.x[:, [0, 2]] for lg in LOGS.values()] + [np.zeros((1, 2))])
    band = hud_band(1, h)
    cam = framing_camera(model, pts, w / h, settings.margin, band)
    top = BOX_Z + BOX_HALF[2]
    for frame_index in (0, 10, 19):
        at = frame_index / FPS
        for k, (label, log) in enumerate(LOGS.items()):
            pane = frames[frame_index][:, k * w : (k + 1) * w]
            # blank the HUD box (its label is drawn in the mode colour)
            pane = pane.copy()
            pane[: int(band * h), :] = 0
            got = blob_centroid(pane, MODE_COLORS[label])
            assert got is not None, f"no {label} rover at t={at}"
            i = int(round(at / 0.01))
            p = np.array([log.x[i, 0], log.x[i, 2], top])
            # pixel indices vs continuous coordinates: index i is centred at i + 0.5
            want = pinhole(p, cam.lookat, cam.distance, 45.0, w, h) - 0.5
            # blob of the box's top face vs its projected centre: 2 px covers the visible
            # side faces (perspective) and H.264 chroma subsampling at the blob's edge
            np.testing.assert_allclose(got, want, atol=2.0)
    # the two panes show different motions: the rovers' pixel paths part
    first = [
        blob_centroid(frames[0][:, k * w : (k + 1) * w], MODE_COLORS[m]) for k, m in enumerate(LOGS)
    ]
    last = [
        blob_centroid(frames[-1][:, k * w : (k + 1) * w], MODE_COLORS[m])
        for k, m in enumerate(LOGS)
    ]
    d0, d1 = last[0] - first[0], last[1] - first[1]
    assert d0[0] > 20 and abs(d0[1]) < 3  # unmodified drove along +x (image right)
    assert d1[1] < -20 and abs(d1[0]) < 3  # corrected drove along +y (image up)


def test_trail_follows_the_tracked_point(comparison):
    _, path, settings = comparison
    frames, _ = decode(path)
    w, h = PANE
    mid = frames[10][:, :w]  # t = 1.0 s: the unmodified rover is at (0, -1)
    pts = np.vstack([lg.x[:, [0, 2]] for lg in LOGS.values()] + [np.zeros((1, 2))])
    cam = framing_camera(
        BoxScene([MODE_COLORS["unmodified"]]).model, pts, w / h, settings.margin, hud_band(1, h)
    )
    tint = cv2.cvtColor(
        np.uint8([[[255 * TRAIL_SHADE * c for c in MODE_COLORS["unmodified"][:3]]]]),
        cv2.COLOR_RGB2HSV,
    )[0, 0].astype(float)

    def trail_at(xw):
        c, r = pinhole((xw, -1.0, 0.004), cam.lookat, cam.distance, 45.0, w, h)
        patch = mid[int(r) - 1 : int(r) + 2, int(c) - 1 : int(c) + 2]
        hsv = cv2.cvtColor(patch, cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(float)
        # the grey floor has saturation < 20; the lit tint keeps the mode's hue (+-8)
        return bool(np.any((np.abs(hsv[:, 0] - tint[0]) < 8) & (hsv[:, 1] > 40)))

    behind = [trail_at(xw) for xw in np.linspace(-1.4, -0.4, 8)]
    ahead = [trail_at(xw) for xw in np.linspace(0.4, 1.4, 8)]
    assert all(behind), behind  # drawn where the tracked point has been
    assert not any(ahead), ahead  # and not where it has yet to go


def test_overlay_layout_shows_both_rovers_in_one_pane(backend, tmp_path):
    out = tmp_path / "overlay.mp4"
    res = render_comparison_video(
        LOGS, BoxScene, out, VideoSettings(fps=FPS, size=(384, 288), layout="overlay")
    )
    frames, count = decode(out)
    assert count == res.n_frames == 20
    assert frames[0].shape == (288, 384, 3)
    img = frames[-1].copy()
    img[: int(hud_band(2, 288) * 288)] = 0  # the two stacked HUD boxes
    a = blob_centroid(img, MODE_COLORS["unmodified"])
    b = blob_centroid(img, MODE_COLORS["corrected"])
    assert a is not None and b is not None
    assert np.linalg.norm(a - b) > 20  # ends (1.5, -1) and (-1, 1.5) are far apart


def test_snapshots_exist_with_the_frame_size(backend, tmp_path):
    paths = render_snapshots(LOGS, [0.0, 1.25], tmp_path, BoxScene, VideoSettings(size=PANE))
    assert [p.name for p in paths] == ["snapshot_t0000.000s.png", "snapshot_t0001.250s.png"]
    for p in paths:
        img = cv2.imread(str(p))
        assert img is not None and img.shape == (PANE[1], 2 * PANE[0], 3)


def test_named_camera_and_bad_camera(backend, tmp_path):
    with pytest.raises(ValueError, match="camera 'nope' is not in the model"):
        render_snapshots(LOGS, [0.0], tmp_path, BoxScene, VideoSettings(size=PANE, camera="nope"))
    (p,) = render_snapshots(
        LOGS, [0.0], tmp_path, BoxScene, VideoSettings(size=PANE, camera="overhead")
    )
    assert cv2.imread(str(p)).shape == (PANE[1], 2 * PANE[0], 3)


def test_video_writer_round_trips_colours_and_discards_on_error(tmp_path):
    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200)]
    path = tmp_path / "solid.mp4"
    with VideoWriter(path, 64, 48, fps=5) as wr:
        for c in colours:
            for _ in range(5):
                wr.write(np.full((48, 64, 3), c, dtype=np.uint8))
    frames, count = decode(path)
    assert count == 15
    for k, c in enumerate(colours):
        # yuv420p quantisation + crf 23 on flat colour: within 12 levels per channel
        np.testing.assert_allclose(frames[5 * k + 2].mean(axis=(0, 1)), c, atol=12)
    bad = tmp_path / "bad.mp4"
    with pytest.raises(KeyError), VideoWriter(bad, 64, 48) as wr:
        wr.write(np.zeros((48, 64, 3), np.uint8))
        raise KeyError("simulated failure mid-video")
    assert not bad.exists() and not list(tmp_path.glob(".bad*"))


def test_video_writer_rejects_bad_sizes(tmp_path):
    with pytest.raises(ValueError, match="positive and even, got 63x48"):
        VideoWriter(tmp_path / "a.mp4", 63, 48)
    with VideoWriter(tmp_path / "b.mp4", 64, 48, threaded=False) as wr:
        with pytest.raises(ValueError, match=r"uint8 \(48, 64, 3\)"):
            wr.write(np.zeros((48, 63, 3), np.uint8))
        wr.write(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="even"):
        VideoSettings(size=(641, 480))
    with pytest.raises(ValueError, match="layout must be"):
        VideoSettings(layout="grid")


def test_missing_qpos_is_named():
    log = straight_log((0, 0), (1, 0))
    log.extra.clear()
    with pytest.raises(ValueError, match="log 'corrected' has no extra\\['qpos'\\]"):
        render_snapshots({"corrected": log}, [0.0], "/nonexistent-never-written", BoxScene)


def test_renderer_unavailable_names_libraries_and_install_command(monkeypatch):
    probed = []

    def failing_probe(backend, timeout=60.0):
        probed.append(backend)
        return ProbeResult(backend, False, "exit 1: cannot initialise GL")

    real_find = render.ctypes.util.find_library
    monkeypatch.setattr(render, "_selected", None)
    monkeypatch.setattr(render, "probe_backend", failing_probe)
    monkeypatch.setattr(
        render.ctypes.util,
        "find_library",
        lambda name: None if name in ("EGL", "OSMesa") else real_find(name),
    )
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(RendererUnavailable) as info:
        render.select_backend()
    msg = str(info.value)
    assert probed == ["egl", "osmesa"]
    assert "libEGL (libegl1)" in msg and "libOSMesa (libosmesa6)" in msg
    assert "apt-get install -y libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri" in msg
    assert "libosmesa6" in msg.splitlines()[-2]


def test_explicit_mujoco_gl_is_honoured_and_fallback_order(monkeypatch):
    probed = []

    def probe(backend, timeout=60.0):
        probed.append(backend)
        return ProbeResult(backend, backend == "osmesa", "llvmpipe")

    monkeypatch.setattr(render, "_selected", None)
    monkeypatch.setattr(render, "probe_backend", probe)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    assert render.select_backend() == "osmesa"  # egl failed, osmesa is the fallback
    assert probed == ["egl", "osmesa"]
    assert render.select_backend() == "osmesa" and len(probed) == 2  # cached
    monkeypatch.setattr(render, "_selected", None)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    probed.clear()
    with pytest.raises(RendererUnavailable, match="MUJOCO_GL=egl"):
        render.select_backend()  # the user's choice is not silently replaced
    assert probed == ["egl"]


def test_real_probe_reports_a_gl_renderer(backend):
    result = render.probe_backend(backend)
    assert result.ok and result.backend == backend and result.detail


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


def test_frames_rendered_in_two_processes_equal_the_serial_frames(backend):
    from harness.video.compose import frame_times, tracks_of
    from harness.video.frames import render_frames

    settings = VideoSettings(fps=FPS, size=PANE)
    tracks = tracks_of(LOGS, BoxScene)
    times = frame_times(tracks, FPS)
    sinks = []

    def open_sink(size):
        sinks.append(_Frames(size))
        return sinks[-1]

    _, serial_procs = render_frames(BoxScene, tracks, settings, times, open_sink, procs=1)
    _, parallel_procs = render_frames(BoxScene, tracks, settings, times, open_sink, procs=2)
    assert (serial_procs, parallel_procs) == (1, 2)
    serial, parallel = sinks
    assert serial.size == parallel.size == (2 * PANE[0], PANE[1])
    assert len(serial.frames) == len(parallel.frames) == times.size == 20
    for i, (a, b) in enumerate(zip(serial.frames, parallel.frames, strict=True)):
        assert np.array_equal(a, b), f"frame {i} differs between 1 and 2 render processes"
    # the frames are not trivially equal: the rovers move between the first and last
    assert np.count_nonzero(np.any(serial.frames[0] != serial.frames[-1], axis=2)) > 500


def test_parallel_video_matches_the_frame_count_and_reports_its_processes(backend, tmp_path):
    out = tmp_path / "par.mp4"
    res = render_comparison_video(
        LOGS, BoxScene, out, VideoSettings(fps=FPS, size=PANE, render_procs=2)
    )
    frames, count = decode(out)
    assert res.render_procs == 2 and res.n_frames == count == len(frames) == 20
    with pytest.raises(ValueError, match="render_procs must be an int >= 1"):
        VideoSettings(render_procs=0)


def test_a_scene_builder_that_does_not_pickle_renders_in_this_process(backend, tmp_path):
    def closure(colors):  # a local function cannot be sent to a worker
        return BoxScene(colors)

    res = render_comparison_video(
        LOGS, closure, tmp_path / "c.mp4", VideoSettings(fps=FPS, size=PANE, render_procs=2)
    )
    assert res.render_procs == 1 and res.n_frames == 20


def test_render_workers_do_not_run_the_cli_launcher_again(monkeypatch, tmp_path):
    """Started under the ``rhc-harness`` launcher (a ``__main__`` with a file and
    ``harness.cli.main``), a spawned worker does not re-run that file: here it does not exist,
    so a child that tried would die before its target. A user's own ``__main__`` is left as
    it is, and the launcher's ``__file__`` is back once the workers have started."""
    import multiprocessing
    import sys
    import types

    from harness import cli
    from harness.video import frames

    launcher = types.ModuleType("__main__")
    launcher.__file__ = str(tmp_path / "no-such-launcher")
    launcher.main = cli.main
    monkeypatch.setitem(sys.modules, "__main__", launcher)
    ctx = multiprocessing.get_context("spawn")
    flag = tmp_path / "flag"
    code = f"open({str(flag)!r}, 'w').write(str('harness.cli' in __import__('sys').modules))"
    with frames._without_the_cli_as_main():
        assert not hasattr(launcher, "__file__")
        child = ctx.Process(target=exec, args=(code,))
        child.start()
    assert launcher.__file__ == str(tmp_path / "no-such-launcher")
    child.join(60)
    assert child.exitcode == 0 and flag.read_text() == "False"

    user_script = types.ModuleType("__main__")
    user_script.__file__ = str(tmp_path / "my_script.py")
    monkeypatch.setitem(sys.modules, "__main__", user_script)
    with frames._without_the_cli_as_main():
        assert user_script.__file__ == str(tmp_path / "my_script.py")


def test_default_render_procs_one_per_cpu_for_long_videos(monkeypatch):
    from harness.video import frames

    monkeypatch.setattr(frames, "available_cpus", lambda: 2)
    assert frames.default_render_procs(600) == 2  # the main job: 20 s at 30 fps
    assert frames.default_render_procs(90) == 1  # one worker per 60 frames at most
    assert frames.default_render_procs(600, gl=False) == 1  # the 2-D view draws in ms


def test_skybox_is_skipped_only_where_the_floor_fills_the_view(backend):
    from harness.video.compose import _Composer, floor_fills_view, tracks_of
    from harness.video.scenes import RoverSceneBuilder

    def rover_log(start, end):  # the rover's qpos: free joint (7) and two wheel angles
        log = straight_log(start, end)
        log.extra["qpos"] = np.column_stack([log.extra["qpos"], np.zeros((log.t.size, 2))])
        return log

    builder = RoverSceneBuilder()  # the project's arena: an 8 m x 8 m floor and a skybox
    small = {"corrected": rover_log((-1.0, -1.0), (1.0, 0.5))}
    view = _Composer(tracks_of(small, builder), builder, VideoSettings(fps=FPS, size=PANE))
    try:
        assert view.renderer.skybox is False  # the framed 3 m x 2.5 m lies inside the floor
        skipped = [view.frame(at) for at in (0.0, 1.0, 1.9)]
        view.renderer.skybox = True
        drawn = [view.frame(at) for at in (0.0, 1.0, 1.9)]
        for a, b in zip(skipped, drawn, strict=True):
            assert np.array_equal(a, b)  # not drawing it changes no pixel
        # looking beyond the floor's edge (x = 4 m) the skybox shows, so it is drawn
        cam = framing_camera(view.model, np.array([[3.0, 0.0], [5.0, 1.0]]), 4 / 3)
        assert not floor_fills_view(view.model, cam, 4 / 3)
        assert floor_fills_view(
            view.model, framing_camera(view.model, np.zeros((1, 2)), 4 / 3), 4 / 3
        )
    finally:
        view.close()
    wide = {"corrected": rover_log((-3.5, 0.0), (3.5, 0.0))}  # 8.2 m wide view
    view = _Composer(tracks_of(wide, builder), builder, VideoSettings(fps=FPS, size=PANE))
    try:
        assert view.renderer.skybox is True
    finally:
        view.close()


def test_trail_boxes_of_a_polyline_are_its_segments_boxes_bit_for_bit():
    from harness.video.compose import trail_boxes

    rng = np.random.default_rng(3)
    pts = np.column_stack([np.cumsum(rng.normal(size=(40, 2)), axis=0), np.full(40, 0.004)])
    pts[7] = pts[6]  # a zero-length segment draws no box
    whole = trail_boxes(pts, 0.02)
    pieces = [b for j in range(len(pts) - 1) for b in trail_boxes(pts[j : j + 2], 0.02)]
    assert len(whole) == len(pieces) == 38
    for (s1, p1, m1), (s2, p2, m2) in zip(whole, pieces, strict=True):
        assert np.array_equal(s1, s2) and np.array_equal(p1, p2) and np.array_equal(m1, m2)
    # a box lies along its segment: centre at the midpoint, x axis along it, half length
    # = |segment| / 2 + radius / 2
    size, pos, mat = whole[0]
    seg = pts[1] - pts[0]
    np.testing.assert_allclose(pos, 0.5 * (pts[0] + pts[1]), atol=1e-15)
    np.testing.assert_allclose(mat.reshape(3, 3)[:, 0], seg / np.linalg.norm(seg), atol=1e-15)
    assert size[0] == pytest.approx(0.5 * np.linalg.norm(seg) + 0.01)


def test_parking_the_other_panes_rovers_out_of_view_changes_no_pixel(backend):
    from harness.video.compose import _Composer, tracks_of
    from harness.video.scenes import RoverSceneBuilder

    logs = {}
    for label, (start, end) in {
        "unmodified": ((-1.0, -1.0), (1.0, 0.5)),
        "corrected": ((-1.0, 0.5), (1.0, -1.0)),
        "ideal": ((0.0, -1.0), (0.0, 1.0)),
    }.items():
        log = straight_log(start, end)  # the rover's qpos: free joint and two wheel angles
        log.extra["qpos"] = np.column_stack([log.extra["qpos"], np.zeros((log.t.size, 2))])
        logs[label] = log
    builder = RoverSceneBuilder()
    view = _Composer(tracks_of(logs, builder), builder, VideoSettings(fps=FPS, size=PANE))
    try:
        assert view.park_hidden
        parked = [view.frame(at) for at in (0.0, 0.9, 1.9)]
        view.park_hidden = False  # transparent where they stand
        in_place = [view.frame(at) for at in (0.0, 0.9, 1.9)]
    finally:
        view.close()
    for a, b in zip(parked, in_place, strict=True):
        assert np.array_equal(a, b)
    # each pane still shows its own rover and only it: the panes differ
    w = PANE[0]
    assert not np.array_equal(parked[1][:, :w], parked[1][:, w : 2 * w])
