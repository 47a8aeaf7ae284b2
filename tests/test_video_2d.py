"""The top-down 2-D view (harness.video.planar): drawn where the state says, checked in pixels
against the world-to-pixel map, which is itself checked against the framing's closed form; and
``rhc-harness compare <ODE scenario> --video`` writing an MP4 of the right frame count."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from harness.video.compose import (
    MODE_COLORS,
    TRAIL_SHADE,
    VideoSettings,
    hud_band,
    render_snapshots,
    tracks_of,
)
from harness.video.planar import (
    ARROW_RGB,
    ARROW_TIME,
    POINT_RADIUS_PX,
    PlanarMap,
    PlanarViewBuilder,
    RoverOutline,
)

ROOT = Path(__file__).resolve().parents[1]
PANE = (320, 240)


@dataclass
class Log:
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    extra: dict = field(default_factory=dict)
    failure: object = None


def straight(start, end, duration=2.0, dt=0.01):
    """The double integrator moving uniformly from ``start`` to ``end`` (m) in ``duration`` s."""
    t = np.arange(0.0, duration + dt / 2, dt)
    s = (t / duration)[:, None]
    p = (1 - s) * np.asarray(start, float) + s * np.asarray(end, float)
    v = (np.asarray(end, float) - np.asarray(start, float)) / duration
    x = np.column_stack([p[:, 0], np.full(t.size, v[0]), p[:, 1], np.full(t.size, v[1])])
    return Log(t, x, np.zeros((t.size - 1, 2)))


LOGS = {
    "unmodified": straight((-1.5, -1.0), (1.5, -1.0)),
    "corrected": straight((-1.0, -1.5), (-1.0, 1.5)),
}


POINT_VIEW = PlanarViewBuilder()


def view_of(logs, builder=POINT_VIEW, **settings):
    s = VideoSettings(size=PANE, **settings)
    return builder.build_view(tracks_of(logs, builder), s), s


def colour_mask(image, rgb, tol=3):
    return np.all(np.abs(image.astype(int) - np.asarray(rgb, int)) <= tol, axis=2)


def centroid(mask):
    rows, cols = np.nonzero(mask)
    assert rows.size > 0, "nothing drawn in that colour"
    # pixel (col, row) covers [col, col+1) x [row, row+1): its centre is at +0.5
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


def rgb255(color, shade=1.0):
    return tuple(int(255 * shade * c) for c in color[:3])


def test_planar_map_is_the_framing_closed_form():
    # points (-2, -1), (3, 2) with a 0.3 m margin in a 4:3 pane, no HUD band: the x extent
    # (5.6 m) binds, half height = 5.6 / 2 / (4/3) = 2.1 m, centre (0.5, 0.5)
    m = PlanarMap.framing(np.array([[-2.0, -1.0], [3.0, 2.0]]), 640, 480, 0.3, 0.0)
    assert (m.cx, m.cy, m.half_h) == pytest.approx((0.5, 0.5, 2.1))
    assert m.scale == pytest.approx(480 / 4.2)
    got = m.to_pixel(np.array([[0.5, 0.5], [3.3, 0.5], [-2.3, 0.5], [0.5, 2.6], [0.5, -1.6]]))
    want = [[320, 240], [640, 240], [0, 240], [320, 0], [320, 480]]  # centre, edges; +y up
    np.testing.assert_allclose(got, want, atol=1e-9)
    # a HUD band r keeps the points in the lower 1 - r of the pane
    band = hud_band(1, 480)
    mb = PlanarMap.framing(np.array([[-2.0, -1.0], [3.0, 2.0]]), 640, 480, 0.3, band)
    top = mb.to_pixel(np.array([[0.0, 2.3]]))[0, 1]
    assert top >= band * 480 - 1e-9


def test_point_sits_where_the_state_says_in_every_pane():
    view, s = view_of(LOGS)
    w, h = PANE
    for at in (0.0, 0.7, 1.3, 2.0):
        frame = view.frame(at)
        assert frame.shape == (h, 2 * w, 3)
        for k, (label, log) in enumerate(LOGS.items()):
            pane = frame[:, k * w : (k + 1) * w].copy()
            pane[: int(hud_band(1, h) * h) + 2] = 0  # the HUD's label is drawn in the colour
            i = int(round(at / 0.01))
            want = view.map.to_pixel([log.x[i, [0, 2]]])[0]
            # the dot's interior (the arrow starts inside it, drawn under the dot)
            got = centroid(colour_mask(pane, rgb255(MODE_COLORS[label]), tol=2))
            # within a pixel: OpenCV approximates an anti-aliased circle by a polygon
            np.testing.assert_allclose(got, want, atol=1.0)


def test_velocity_arrow_points_along_the_velocity():
    view, _ = view_of(LOGS)
    w, _h = PANE
    frame = view.frame(1.0)
    for k, (_label, log) in enumerate(LOGS.items()):
        pane = frame[:, k * w : (k + 1) * w]
        x = log.x[100]
        p = view.map.to_pixel([x[[0, 2]]])[0]
        tip = view.map.to_pixel([x[[0, 2]] + ARROW_TIME * x[[1, 3]]])[0]
        dark = colour_mask(pane, ARROW_RGB, tol=10)
        cols, rows = np.nonzero(dark.T)
        d = np.column_stack([cols + 0.5, rows + 0.5]) - p
        outside = np.linalg.norm(d, axis=1) > POINT_RADIUS_PX + 2  # not the dot's outline
        direction = d[outside].mean(axis=0)
        want = (tip - p) / np.linalg.norm(tip - p)
        assert np.dot(direction / np.linalg.norm(direction), want) > 0.99
        # the arrow reaches its tip and not beyond
        reach = np.linalg.norm(d[outside], axis=1).max()
        assert reach == pytest.approx(np.linalg.norm(tip - p), abs=3.0)
    # unmodified moves +x (image right), corrected +y (image up): the arrows differ
    assert LOGS["unmodified"].x[0, 1] > 0 and LOGS["corrected"].x[0, 3] > 0


def test_trail_is_drawn_behind_the_point_and_not_ahead():
    view, _ = view_of(LOGS)
    w, _h = PANE
    pane = view.frame(1.0)[:, :w]  # unmodified at (0, -1), moving +x
    shade = rgb255(MODE_COLORS["unmodified"], TRAIL_SHADE)

    def trail_at(xw):
        c, r = view.map.to_pixel([[xw, -1.0]])[0]
        patch = pane[int(r) - 2 : int(r) + 3, int(c) - 2 : int(c) + 3]
        return bool(colour_mask(patch, shade, tol=25).any())

    behind = [trail_at(xw) for xw in np.linspace(-1.4, -0.4, 8)]
    ahead = [trail_at(xw) for xw in np.linspace(0.5, 1.4, 8)]
    assert all(behind), behind
    assert not any(ahead), ahead


def test_rover_outline_from_the_logged_pose():
    la, b, r = 0.2, 0.17, 0.06
    t = np.arange(0.0, 1.005, 0.01)
    th = math.radians(30.0)
    axle = np.column_stack([0.5 * t, 0.3 * t])
    pose = np.column_stack([axle, np.full(t.size, th)])
    p = axle + la * np.array([math.cos(th), math.sin(th)])
    x = np.column_stack([p[:, 0], np.zeros(t.size), p[:, 1], np.zeros(t.size)])
    log = Log(t, x, np.zeros((t.size - 1, 2)), {"pose": pose})
    builder = PlanarViewBuilder(None, RoverOutline(la, b, r), pose_channel="pose")
    view, _ = view_of({"corrected": log}, builder)
    frame = view.frame(0.5)
    mask = colour_mask(frame, rgb255(MODE_COLORS["corrected"]), tol=2)
    mask[: int(hud_band(1, PANE[1]) * PANE[1]) + 2] = False
    # the chassis spans [-la/2, la] along the heading: its centre is la/4 ahead of the axle
    centre = axle[50] + 0.25 * la * np.array([math.cos(th), math.sin(th)])
    np.testing.assert_allclose(centroid(mask), view.map.to_pixel([centre])[0], atol=1.0)
    chassis, wheels = RoverOutline(la, b, r).polygons(pose[50])
    np.testing.assert_allclose(chassis.mean(axis=0), centre, atol=1e-12)
    for side, wheel in zip((1, -1), wheels, strict=True):
        normal = side * b * np.array([-math.sin(th), math.cos(th)])
        np.testing.assert_allclose(wheel.mean(axis=0), axle[50] + normal, atol=1e-12)
        c, row = view.map.to_pixel([wheel.mean(axis=0)])[0]
        assert np.all(frame[int(row), int(c)] < 60)  # the wheel is drawn dark there
    with pytest.raises(ValueError, match="needs the pose_channel"):
        PlanarViewBuilder(None, RoverOutline(la, b, r))
    log.extra.clear()
    with pytest.raises(ValueError, match=r"log 'corrected' has no extra\['pose'\]"):
        tracks_of({"corrected": log}, builder)


def test_snapshot_png_and_overlay(tmp_path):
    (p,) = render_snapshots(LOGS, [1.0], tmp_path, PlanarViewBuilder(), VideoSettings(size=PANE))
    assert cv2.imread(str(p)).shape == (PANE[1], 2 * PANE[0], 3)
    view, _ = view_of(LOGS, layout="overlay")
    frame = view.frame(1.0)
    assert frame.shape == (PANE[1], PANE[0], 3)
    for label in LOGS:
        assert colour_mask(frame, rgb255(MODE_COLORS[label]), tol=2).sum() > 20
    with pytest.raises(ValueError, match="state indices \\[0, 2, 1, 3\\]"):
        bad = Log(LOGS["corrected"].t, LOGS["corrected"].x[:, :2], LOGS["corrected"].u)
        view_of({"corrected": bad})


def test_scene_choice_per_plant():
    from harness.video.cli import Unfilmable, scene_for
    from harness.video.planar import PlanarViewBuilder as Planar
    from harness.video.scenes import RoverSceneBuilder

    def scenario(kind, model="double_integrator_2d", **params):
        return SimpleNamespace(
            plant=SimpleNamespace(kind=kind, params=SimpleNamespace(**params)),
            model=SimpleNamespace(name=model),
        )

    ode, point = scene_for(scenario("ode"))
    assert isinstance(ode, Planar) and ode.body is None and ode.velocity_indices == (1, 3)
    assert point == (0, 2)
    pm, _ = scene_for(scenario("pymunk_rover", la=0.2, half_track=0.17, wheel_radius=0.06))
    assert pm.body == RoverOutline(0.2, 0.17, 0.06) and pm.pose_channel == "pose"
    from harness.plants.mujoco_rover import Params

    mj, _ = scene_for(
        SimpleNamespace(
            plant=SimpleNamespace(kind="mujoco_rover", params=Params()),
            model=SimpleNamespace(name="double_integrator_2d"),
        )
    )
    assert isinstance(mj, RoverSceneBuilder)
    with pytest.raises(Unfilmable, match="plant kind 'ode' with model 'van_der_pol'"):
        scene_for(scenario("ode", model="van_der_pol"))


def test_cli_compare_thesis_scenario_writes_the_video(tmp_path):
    src = (ROOT / "harness/scenarios/thesis_ch4_delay_v1.toml").read_text()
    assert "duration = 20.0" in src
    scenario = tmp_path / "thesis_short.toml"
    scenario.write_text(src.replace("duration = 20.0", "duration = 1.0"))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "harness",
            "compare",
            str(scenario),
            "--video",
            "--no-report",
            "--video-dir",
            str(tmp_path / "videos"),
            "--out",
            str(tmp_path / "run"),
            "--fps",
            "10",
            "--pane-size",
            "160x120",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (video,) = (tmp_path / "videos").glob("*.mp4")
    assert video.name == "thesis_ch4_delay_v1__ideal-delayed-unmodified-corrected.mp4"
    cap = cv2.VideoCapture(str(video))
    frames = 0
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        assert bgr.shape == (120, 4 * 160, 3)
        frames += 1
    cap.release()
    assert frames == 10  # 1 s at 10 fps
    # off a TTY: plain progress lines, no carriage returns
    assert "video: 10/10 frames (100 %)" in proc.stderr and "\r" not in proc.stderr
