"""Browser-playable MP4 comparison videos replayed from logged poses.

Rendering happens after the simulation, off its critical path: a rover plant logs its
MuJoCo ``qpos`` per physics step (``extra["qpos"]``); here those poses are written back into
a replay scene (``mj_forward`` only, no stepping) at the frame times and rendered offscreen
(:mod:`harness.video.render`). Frame ``i`` shows simulated time ``t0 + i / fps`` in every pane, so
the runs are synchronised on simulated time and the video lasts as long as the simulation.

Composition: one pane per mode, side by side, each labelled, with its own head-up display
(simulated time, state error ``|x|``, applied input), the trail of the tracked point and
the target marked; every pane uses the same overhead camera, framed on the union of all
trajectories, so positions compare directly across panes. ``layout="overlay"`` instead
draws all rovers, coloured, in one scene.

Encoding: :mod:`harness.video.encode` (H.264), once, in frame order; the frames are rendered
in this process or in worker processes (:mod:`harness.video.frames`). Scenes: a
:data:`SceneBuilder` makes the K-rover MuJoCo replay scene (:mod:`harness.video.scenes`); a
:class:`ViewBuilder` makes another view of the same composition (the top-down 2-D view of
:mod:`harness.video.planar`, for plants without a MuJoCo scene), sharing the framing, trail
sampling, target mark and HUD defined here.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import mujoco
import numpy as np

from harness.video.encode import VideoWriter
from harness.video.render import OffscreenRenderer

RGBA = tuple[float, float, float, float]

MODE_COLORS: dict[str, RGBA] = {
    "ideal": (0.55, 0.55, 0.55, 1.0),
    "delayed": (0.60, 0.30, 0.70, 1.0),
    "unmodified": (0.85, 0.35, 0.15, 1.0),
    "corrected": (0.20, 0.45, 0.80, 1.0),
    "ideal+observer": (0.25, 0.25, 0.25, 1.0),
    "delayed+observer": (0.40, 0.15, 0.50, 1.0),
    "unmodified+observer": (0.90, 0.60, 0.10, 1.0),
    "corrected+observer": (0.10, 0.65, 0.35, 1.0),
    "advanced_step": (0.80, 0.25, 0.55, 1.0),
    "rti": (0.20, 0.65, 0.30, 1.0),
}
"""Chassis/trail colour of each controller mode (RGBA in [0, 1]); an observer mode is told
apart from its mode (``corrected+observer`` green beside ``corrected``'s blue)."""

_EXTRA_COLORS: tuple[RGBA, ...] = (
    (0.20, 0.65, 0.30, 1.0),
    (0.85, 0.70, 0.10, 1.0),
    (0.25, 0.70, 0.75, 1.0),
    (0.80, 0.25, 0.55, 1.0),
)

TRAIL_HEIGHT = 0.004
"""Height of the trail's centre line above the ground in m."""

TRAIL_SHADE = 0.6
"""Trail colour = this factor times the rover's colour (same hue, darker)."""

MAX_TRAIL = 600
"""Most trail samples per run (uniform in simulated time)."""

REFERENCE_COLOR: RGBA = (0.05, 0.05, 0.05, 1.0)
"""Colour of the reference path (RGBA in [0, 1]), drawn unshaded: black dashes on the light
floor, unlike every mode's colour."""

REFERENCE_HEIGHT = 0.25 * TRAIL_HEIGHT
"""Height of the reference path's centre line above the ground in m (under the trails)."""

REFERENCE_THICKNESS = 0.1
"""Thickness of the reference path's boxes in trail radii (a trail's is 0.5): thin and low,
so a trail over it wins the depth test."""

REFERENCE_DASH = 6.0
"""Length of one dash (and of one gap) of the reference path, in trail radii."""

HIDDEN_POS = (0.0, 0.0, -1.0e4)
"""Where, in m, a side-by-side pane parks the other panes' rover geoms (fully transparent, far
below the floor, outside the view)."""

HUD_ROW_PX = 62
"""Height in pixels of one run's head-up display block (3 text lines and padding)."""


class RunLogLike(Protocol):
    """What a video needs from a run log (``harness.runner.RunLog`` satisfies it).

    Attributes:
        t: Physics-step times ``(N,)`` in s, increasing.
        x: Nominal-coordinate states ``(N, nx)`` at ``t``.
        u: Applied nominal inputs ``(N, nu)`` or ``(N-1, nu)`` (held on ``[t[i], t[i+1])``).
        extra: Must hold ``"qpos"``, ``(N, nq)`` aligned with ``t`` or ``(N-1, nq)`` aligned
            with ``t[1:]`` (the pose after each step).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    extra: Mapping[str, np.ndarray]


class PoseScene(Protocol):
    """A compiled scene holding K posable rovers (for replay only)."""

    model: mujoco.MjModel

    def set_pose(self, data: mujoco.MjData, index: int, qpos: np.ndarray) -> None:
        """Write rover ``index``'s logged ``qpos`` block into ``data.qpos``."""
        ...


SceneBuilder = Callable[[Sequence[RGBA]], PoseScene]
"""``colors (one RGBA per rover) -> PoseScene`` with that many rovers."""


@dataclass(frozen=True)
class VideoSettings:
    """How a video looks and is encoded.

    Attributes:
        fps: Video frames per second; frame ``i`` shows simulated time ``t0 + i / fps``.
        size: ``(width, height)`` of one pane in pixels; both even (yuv420p needs it).
        layout: ``"side_by_side"`` (one pane per run) or ``"overlay"`` (one scene).
        camera: ``None`` for the computed overhead framing, else a model camera name.
        margin: Free border around the trajectories' union in the computed framing, m.
        point_indices: State indices of the tracked point's ``(x, y)`` in ``log.x``
            (``(0, 2)`` for the double integrator ``[p_x, v_x, p_y, v_y]``).
        target: Target point ``(x, y)`` in m (the regulation problem's origin).
        reference: A time-varying reference of the tracked point: samples ``(t, x, y)``
            (s, m, m) in time order (e.g. the lemniscate of a tracking scenario). When
            given, every pane draws its path (dashed, :data:`REFERENCE_COLOR`), the target
            mark follows its point at the frame's time (linear between samples, held past
            the ends) and the head-up display shows the tracked point's distance to it.
            Empty: the fixed ``target``.
        trail_radius: Half width of the trail in m (0: no trail; ``None``: 0.4 % of
            the computed view's height, i.e. about 2 px wide at any scale).
        shadows: Render shadows (about 4x slower on a software rasteriser).
        reflections: Render floor reflections (about 2x slower on a software rasteriser).
        crf: x264 constant rate factor (0 lossless ... 51 worst; 23 is x264's default).
        preset: x264 speed preset (``"ultrafast"`` ... ``"veryslow"``).
        threaded_encoding: Encode in a worker thread through a bounded queue (one render
            process only; with workers this process encodes while they render).
        render_procs: Processes rendering the frames (1: in this process; None: automatic,
            :func:`harness.video.frames.default_render_procs`).
    """

    fps: int = 30
    size: tuple[int, int] = (640, 480)
    layout: str = "side_by_side"
    camera: str | None = None
    margin: float = 0.6
    point_indices: tuple[int, int] = (0, 2)
    target: tuple[float, float] = (0.0, 0.0)
    reference: tuple[tuple[float, float, float], ...] = ()
    trail_radius: float | None = None
    shadows: bool = False
    reflections: bool = False
    crf: int = 23
    preset: str = "veryfast"
    threaded_encoding: bool = True
    render_procs: int | None = None

    def __post_init__(self) -> None:
        procs = self.render_procs
        if procs is not None and (
            isinstance(procs, bool) or not isinstance(procs, int) or procs < 1
        ):
            raise ValueError(f"render_procs must be an int >= 1 or None, got {procs!r}")
        if not (isinstance(self.fps, int) and self.fps > 0):
            raise ValueError(f"fps must be a positive int, got {self.fps!r}")
        w, h = self.size
        if not (w > 0 and h > 0 and w % 2 == 0 and h % 2 == 0):
            raise ValueError(f"size must be positive even (width, height) for yuv420p, got {w}x{h}")
        if self.layout not in ("side_by_side", "overlay"):
            raise ValueError(f"layout must be 'side_by_side' or 'overlay', got {self.layout!r}")
        if not self.margin >= 0:
            raise ValueError(f"margin must be >= 0 m, got {self.margin!r}")
        if not 0 <= self.crf <= 51:
            raise ValueError(f"crf must be in [0, 51], got {self.crf!r}")
        if self.reference:
            ref = np.asarray(self.reference, dtype=float)
            if ref.ndim != 2 or ref.shape[1] != 3 or not np.all(np.isfinite(ref)):
                raise ValueError(f"reference must be finite (t, x, y) samples, got {ref.shape}")
            if np.any(np.diff(ref[:, 0]) < 0):
                raise ValueError("reference sample times must be non-decreasing")


@dataclass(frozen=True)
class VideoResult:
    """What was written.

    Attributes:
        path: The MP4 file.
        n_frames: Frames in the file (``ceil(duration * fps)``).
        fps: Frame rate.
        width, height: Frame size in pixels.
        duration: Simulated duration covered, s.
        render_s: Wall time spent rendering the frames (posing, rendering, drawing; with
            worker processes: their start and the waits for frames), encoding excluded, s.
        total_s: Wall time of the whole call including encoding, s.
        render_procs: Processes that rendered the frames.
    """

    path: Path
    n_frames: int
    fps: int
    width: int
    height: int
    duration: float
    render_s: float
    total_s: float
    render_procs: int = 1


# ------------------------------------------------------------------------------- geometry


def world_to_pixel(
    scene: mujoco.MjvScene, width: int, height: int, points: np.ndarray
) -> np.ndarray:
    """Project world points to pixel coordinates of the image last built into ``scene``.

    Uses the scene's (stereo-averaged) OpenGL camera and its frustum, i.e. exactly the
    projection ``mjr_render`` applies.

    Args:
        scene: An ``MjvScene`` after ``mjv_updateScene``.
        width, height: Image size in pixels.
        points: World positions ``(N, 3)`` in m.

    Returns:
        ``(N, 2)`` continuous pixel coordinates ``(column, row)``, row 0 at the top, pixel
        ``(i, j)`` covering ``[i, i+1) x [j, j+1)`` (its centre at ``+0.5``); points behind
        the camera are ``nan``.
    """
    cam = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])
    pos = np.asarray(cam.pos, dtype=float)
    forward = np.asarray(cam.forward, dtype=float)
    up = np.asarray(cam.up, dtype=float)
    right = np.cross(forward, up)
    p = np.atleast_2d(np.asarray(points, dtype=float)) - pos
    xc, yc, zc = p @ right, p @ up, p @ forward
    top, bottom = float(cam.frustum_top), float(cam.frustum_bottom)
    half_w = float(cam.frustum_width) or 0.5 * width / height * (top - bottom)
    left = float(cam.frustum_center) - half_w
    near = float(cam.frustum_near)
    if cam.orthographic:
        xn, yn = xc, yc
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            xn, yn = near * xc / zc, near * yc / zc
    col = (xn - left) / (2.0 * half_w) * width
    row = (top - yn) / (top - bottom) * height
    out = np.stack([col, row], axis=1)
    if not cam.orthographic:
        out[zc <= 0] = np.nan
    return out


def hud_band(n_rows: int, height: int) -> float:
    """Fraction of the image height (from the top) the head-up display of ``n_rows`` runs
    covers; the computed framing keeps the trajectories below it."""
    return min(0.6, (HUD_ROW_PX * n_rows + 8) / height)


def framing_extent(
    points_xy: np.ndarray,
    aspect: float,
    margin: float = 0.6,
    top_reserve: float = 0.0,
) -> tuple[float, float, float]:
    """The overhead view that contains every point: its centre and half height.

    Shared by the MuJoCo camera (:func:`framing_camera`) and the 2-D view
    (:mod:`harness.video.planar`), so both frame a run alike.

    Args:
        points_xy: Ground positions ``(N, 2)`` in m (the union of all trajectories).
        aspect: Image width / height.
        margin: Free border in m on each side.
        top_reserve: Fraction of the image height at the top kept free of the points
            (room for the head-up display), in ``[0, 1)``.

    Returns:
        ``(cx, cy, half_h)`` in m: the world point at the image centre and half the height
        of the ground strip the image shows (at least 0.5 m).
    """
    if not 0.0 <= top_reserve < 1.0:
        raise ValueError(f"top_reserve must be in [0, 1), got {top_reserve!r}")
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.size == 0:
        raise ValueError("framing needs at least one finite (x, y) point")
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    center = 0.5 * (lo + hi)
    half_h = max(0.5 * (hi[1] - lo[1]) / (1.0 - top_reserve), 0.5 * (hi[0] - lo[0]) / aspect, 0.5)
    # usable rows: world y in [cy - V, cy + V - 2 r V]; centre the points in them
    return float(center[0]), float(center[1] + top_reserve * half_h), float(half_h)


def framing_camera(
    model: mujoco.MjModel,
    points_xy: np.ndarray,
    aspect: float,
    margin: float = 0.6,
    top_reserve: float = 0.0,
) -> mujoco.MjvCamera:
    """An overhead free camera whose view contains every point (+x right, +y up).

    Args:
        model: Supplies the free camera's vertical field of view (``vis.global_.fovy``).
        points_xy: Ground positions ``(N, 2)`` in m (the union of all trajectories).
        aspect: Image width / height.
        margin: Free border in m on each side.
        top_reserve: Fraction of the image height at the top kept free of the points
            (room for the head-up display), in ``[0, 1)``.
    """
    cx, cy, half_h = framing_extent(points_xy, aspect, margin, top_reserve)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = [cx, cy, 0.0]
    cam.azimuth = 90.0
    cam.elevation = -90.0
    cam.distance = half_h / math.tan(math.radians(model.vis.global_.fovy) / 2.0)
    return cam


def floor_fills_view(model: mujoco.MjModel, camera: mujoco.MjvCamera, aspect: float) -> bool:
    """Whether an opaque ground plane fills the whole view of an overhead camera.

    True only for a free camera looking straight down (elevation -90 deg, as
    :func:`framing_camera` makes) on a point of an untilted, opaque world plane at the
    look-at height whose extent covers the ground rectangle the image shows (with 2 % to
    spare). Then every pixel's ray ends on the floor and nothing behind it (the skybox)
    can show.

    Args:
        model: The scene's model (its planes and ``vis.global_.fovy``).
        camera: The camera.
        aspect: Image width / height.
    """
    if camera.type != mujoco.mjtCamera.mjCAMERA_FREE or float(camera.elevation) != -90.0:
        return False
    half_h = 1.02 * float(camera.distance) * math.tan(math.radians(model.vis.global_.fovy) / 2)
    half_w = half_h * aspect
    lx, ly, lz = (float(v) for v in camera.lookat)
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE or model.geom_bodyid[g] != 0:
            continue
        mat = int(model.geom_matid[g])
        opaque = model.geom_rgba[g][3] >= 1.0 and (mat < 0 or model.mat_rgba[mat][3] >= 1.0)
        flat = np.array_equal(model.geom_quat[g], [1.0, 0.0, 0.0, 0.0])
        if not (opaque and flat and float(model.geom_pos[g][2]) == lz):
            continue
        sx, sy = (float(v) for v in model.geom_size[g][:2])  # 0: infinite
        px, py = (float(v) for v in model.geom_pos[g][:2])
        if (sx == 0 or abs(lx - px) + half_w <= sx) and (sy == 0 or abs(ly - py) + half_h <= sy):
            return True
    return False


def _named_camera(model: mujoco.MjModel, name: str) -> mujoco.MjvCamera:
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam_id < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"camera {name!r} is not in the model; cameras: {names}")
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = cam_id
    return cam


# ------------------------------------------------------------------------------ sampling


@dataclass(frozen=True)
class Track:
    """One run's arrays, validated, with zero-order-hold lookup by simulated time.

    Plain arrays only, so a track pickles cheaply into a render worker process.

    Attributes:
        label: Pane label (the mode).
        t: ``(N,)`` s. x: ``(N, nx)``. u: ``(N, nu)`` or ``(N-1, nu)``.
        qpos: The pose channel replayed (``(N, nq)`` or ``(N-1, nq)``; ``(0, 0)`` when the
            view needs none). qpos_t: the times of its rows, s.
        failure: The run's plant failure (``time``, ``cause``) or None.
    """

    label: str
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    qpos: np.ndarray
    qpos_t: np.ndarray
    failure: Any

    @staticmethod
    def of(label: str, log: RunLogLike, channel: str | None = "qpos") -> Track:
        """Validate ``log``; ``channel``: the ``extra`` entry holding the pose (None: none)."""
        t = np.asarray(log.t, dtype=float).reshape(-1)
        x = np.asarray(log.x, dtype=float)
        u = np.asarray(log.u, dtype=float)
        if t.size == 0 or np.any(np.diff(t) < 0):
            raise ValueError(f"log {label!r}: t must be non-empty and non-decreasing")
        if x.ndim != 2 or x.shape[0] != t.size:
            raise ValueError(f"log {label!r}: x must be ({t.size}, nx), got {x.shape}")
        failure = getattr(log, "failure", None)
        if channel is None:
            return Track(label, t, x, u, np.zeros((0, 0)), t[:0], failure)
        extra = getattr(log, "extra", None)
        if extra is None or channel not in extra:
            raise ValueError(f"log {label!r} has no extra[{channel!r}] channel to replay")
        qpos = np.asarray(extra[channel], dtype=float)
        if qpos.ndim != 2 or qpos.shape[0] not in (t.size, t.size - 1) or qpos.shape[0] == 0:
            raise ValueError(
                f"log {label!r}: extra[{channel!r}] must be ({t.size}, nq) or "
                f"({t.size - 1}, nq), got {qpos.shape}"
            )
        qpos_t = t if qpos.shape[0] == t.size else t[1:]
        return Track(label, t, x, u, qpos, qpos_t, failure)

    @staticmethod
    def _index(times: np.ndarray, at: float) -> int:
        return int(np.clip(np.searchsorted(times, at, side="right") - 1, 0, times.size - 1))

    def pose(self, at: float) -> np.ndarray:
        return self.qpos[self._index(self.qpos_t, at)]

    def state(self, at: float) -> np.ndarray:
        return self.x[self._index(self.t, at)]

    def input(self, at: float) -> np.ndarray:
        if self.u.size == 0:
            return np.zeros(0)
        return self.u[min(self._index(self.t, at), self.u.shape[0] - 1)]

    def points(self, idx: tuple[int, int]) -> np.ndarray:
        return self.x[:, list(idx)]


def _rover_roots(model: mujoco.MjModel, n: int) -> list[int]:
    """Root body ids of the scene's free-joint rovers, in the order of their qpos blocks."""
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    free.sort(key=lambda j: int(model.jnt_qposadr[j]))
    roots = [int(model.body_rootid[model.jnt_bodyid[j]]) for j in free]
    if len(roots) != n:
        raise ValueError(
            f"the replay scene must hold one free-joint rover per run ({n}), found {len(roots)}"
        )
    return roots


def _color_for(label: str, i: int) -> RGBA:
    return MODE_COLORS.get(label, _EXTRA_COLORS[i % len(_EXTRA_COLORS)])


def _rgb255(color: RGBA) -> tuple[int, int, int]:
    return (int(255 * color[0]), int(255 * color[1]), int(255 * color[2]))


# ---------------------------------------------------------------------------------- HUD


def draw_hud(
    image: np.ndarray,
    label: str,
    t: float,
    x: np.ndarray,
    u: np.ndarray,
    color: RGBA,
    status: str | None = None,
    row: int = 0,
    error: float | None = None,
) -> None:
    """Draw the head-up display into an RGB image in place.

    Shows the label (in ``color``), simulated time ``t`` in s, the state error ``|x|`` (the
    Euclidean norm of the nominal-coordinate state, the regulation target being the origin)
    or, with ``error``, the tracking error ``|p - p_r|`` in m (the tracked point's distance
    to the reference), the applied input ``u`` and, if given, a status (e.g. the plant
    failure) in red. ``row`` stacks several runs' displays (overlay layout).
    """
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1
    u_text = ", ".join(f"{v:+.2f}" for v in np.asarray(u).reshape(-1))
    white, red = (255, 255, 255), (255, 90, 90)
    shown = (
        f"|x| = {float(np.linalg.norm(x)):.3f}" if error is None else f"|p - p_r| = {error:.3f} m"
    )
    lines = [
        [(label, _rgb255(color))],
        [(f"t = {t:6.2f} s   {shown}", white)],
        [(f"u = ({u_text})", white)] + ([(f"  {status}", red)] if status else []),
    ]

    def width(text: str) -> int:
        return cv2.getTextSize(text, font, scale, thick)[0][0]

    y0 = 8 + row * HUD_ROW_PX
    box_w = max(sum(width(text) for text, _ in line) for line in lines) + 16
    box_h = HUD_ROW_PX - 6
    roi = image[y0 : y0 + box_h, 8 : 8 + box_w]
    roi[:] = (roi.astype(np.uint16) * 2 // 5).astype(np.uint8)
    for k, line in enumerate(lines):
        col = 16
        for text, rgb in line:
            cv2.putText(image, text, (col, y0 + 18 + 16 * k), font, scale, rgb, thick, cv2.LINE_AA)
            col += width(text)


def draw_target(image: np.ndarray, pixel: np.ndarray) -> None:
    """Draw the target mark (white ring and cross) centred on continuous pixel ``(column, row)``
    in place; nothing when it is not finite."""
    if not np.all(np.isfinite(pixel)):
        return
    c = (int(round(pixel[0])), int(round(pixel[1])))
    cv2.circle(image, c, 12, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.drawMarker(image, c, (255, 255, 255), cv2.MARKER_CROSS, 30, 1, cv2.LINE_AA)


def add_trail_geoms(
    scene: mujoco.MjvScene, points: np.ndarray, color: RGBA, radius: float = 0.015
) -> int:
    """Append a polyline of flat boxes through ``points`` ``(N, 3)`` (m) to ``scene``.

    The trail is part of the 3-D scene, so a rover drawn over it occludes it. Each segment
    is a box ``2 radius`` wide and ``radius / 2`` thick lying along the segment (boxes are
    12 triangles: far cheaper to rasterise in software than capsules). Its colour is a darker
    shade (:data:`TRAIL_SHADE`) of ``color``, which reads on a light floor. Stops silently
    when the scene is full.

    Returns:
        The number of segments added.
    """
    return append_trail_boxes(scene, trail_boxes(points, radius), color)


TrailBox = tuple[np.ndarray, np.ndarray, np.ndarray]
"""One trail segment's box: ``size (3,)``, centre ``pos (3,)`` in m, rotation ``mat (9,)``."""


def trail_boxes(points: np.ndarray, radius: float) -> list[TrailBox]:
    """The boxes of the trail through ``points`` ``(N, 3)`` (m), one per segment of nonzero
    finite length, in order. Box ``k`` depends only on ``points[k]`` and ``points[k + 1]``, so
    the boxes of a trail's fixed vertices can be computed once and reused."""
    pts = np.asarray(points, dtype=float)
    d = np.diff(pts, axis=0)
    length = np.linalg.norm(d, axis=1)
    up = np.array([0.0, 0.0, 1.0])
    boxes: list[TrailBox] = []
    for k in np.flatnonzero(np.isfinite(length) & (length > 1e-9)):
        ex = d[k] / length[k]
        ey = np.cross(up, ex)
        ny = np.linalg.norm(ey)
        ey = ey / ny if ny > 1e-9 else np.array([0.0, 1.0, 0.0])
        ez = np.cross(ex, ey)
        mat = np.column_stack([ex, ey, ez]).ravel()
        size = np.array([0.5 * length[k] + 0.5 * radius, radius, 0.25 * radius])
        boxes.append((size, 0.5 * (pts[k] + pts[k + 1]), mat))
    return boxes


def append_trail_boxes(
    scene: mujoco.MjvScene, boxes: Sequence[TrailBox], color: RGBA, shade: float = TRAIL_SHADE
) -> int:
    """Append ``boxes`` (:func:`trail_boxes`) to ``scene`` in the trail's shade of ``color``
    (``shade`` times it); stops silently when the scene is full. Returns the number added."""
    tint = np.array([shade * c for c in color[:3]] + [1.0], dtype=np.float32)
    added = 0
    for size, pos, mat in boxes:
        if scene.ngeom >= scene.maxgeom:
            break
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_BOX, size, pos, mat, tint)
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR
        scene.ngeom += 1
        added += 1
    return added


# ------------------------------------------------------------------------- shared by views


class View(Protocol):
    """Draws the composed frame of some runs at any simulated time (one per process)."""

    @property
    def frame_size(self) -> tuple[int, int]:
        """``(width, height)`` of a composed frame in pixels."""
        ...

    def frame(self, at: float, out: np.ndarray | None = None) -> np.ndarray:
        """The RGB frame ``(height, width, 3)`` uint8 at simulated time ``at`` (s), drawn
        into ``out`` when given."""
        ...

    def close(self) -> None:
        """Free what the view holds (a GL context)."""
        ...


class ViewBuilder(Protocol):
    """Makes a :class:`View` of validated tracks (the 2-D view of :mod:`harness.video.planar`).

    A plain :data:`SceneBuilder` (MuJoCo replay scene) is the other kind of scene argument.
    Builders are pickled into render worker processes, so they should be plain data.

    Attributes:
        pose_channel: The ``RunLog.extra`` entry the view replays, or None (state only).
    """

    pose_channel: str | None

    def build_view(self, tracks: Sequence[Track], settings: VideoSettings) -> View:
        """The view of ``tracks`` (in pane order) drawn as ``settings`` say."""
        ...


Scene = SceneBuilder | ViewBuilder
"""What the public functions film with: a MuJoCo :data:`SceneBuilder` or a :class:`ViewBuilder`."""


def pose_channel(scene: Scene) -> str | None:
    """The ``extra`` channel ``scene`` replays (``"qpos"`` for a MuJoCo scene builder)."""
    return getattr(scene, "pose_channel", "qpos")


def tracks_of(logs: Mapping[str, RunLogLike], scene: Scene) -> list[Track]:
    """Validated tracks of ``logs`` (label -> log, pane order) for ``scene``."""
    if not logs:
        raise ValueError("need at least one log to render, got none")
    channel = pose_channel(scene)
    return [Track.of(str(label), log, channel) for label, log in logs.items()]


def build_view(scene: Scene, tracks: Sequence[Track], settings: VideoSettings) -> View:
    """The :class:`View` that draws ``tracks`` with ``scene``."""
    if hasattr(scene, "build_view"):
        return scene.build_view(tracks, settings)
    return _Composer(tracks, scene, settings)


def uses_gl(scene: Scene) -> bool:
    """Whether ``scene`` renders through OpenGL (a MuJoCo scene; a 2-D view does not)."""
    return bool(getattr(scene, "uses_gl", True))


def composed_size(n_runs: int, settings: VideoSettings) -> tuple[int, int]:
    """``(width, height)`` of a composed frame: one pane per run side by side, or one pane
    (overlay)."""
    w, h = settings.size
    return (w if settings.layout == "overlay" else w * n_runs), h


def track_colors(tracks: Sequence[Track]) -> list[RGBA]:
    """Each run's colour: :data:`MODE_COLORS` by label, else a fixed palette by position."""
    return [_color_for(tr.label, i) for i, tr in enumerate(tracks)]


def time_span(tracks: Sequence[Track]) -> tuple[float, float]:
    """``(t0, t_end)`` in s: the earliest start and the latest end over the runs."""
    return min(float(tr.t[0]) for tr in tracks), max(float(tr.t[-1]) for tr in tracks)


def trail_times(t0: float, t_end: float, fps: int) -> np.ndarray:
    """Times (s) at which the trail samples the tracked point: one per video frame plus one,
    at most :data:`MAX_TRAIL`, uniform over ``[t0, t_end]``."""
    n_trail = min(MAX_TRAIL, max(2, int(math.ceil((t_end - t0) * fps)) + 1))
    return np.linspace(t0, t_end, n_trail)


def thin_trail(xy: np.ndarray, spacing: float) -> list[int]:
    """Indices of the trail vertices ``xy`` ``(m, 2)`` kept: the first, then each one at least
    ``spacing`` (m) from the last kept."""
    keep = [0]
    for i in range(1, len(xy)):
        if np.linalg.norm(xy[i] - xy[keep[-1]]) >= spacing:
            keep.append(i)
    return keep


def run_status(track: Track, at: float) -> str | None:
    """The HUD's red status of ``track`` at ``at`` (s): its failure, or that it has ended."""
    fail = track.failure
    if fail is not None and at >= float(getattr(fail, "time", track.t[-1])):
        return (
            f"stopped at {float(getattr(fail, 'time', track.t[-1])):.2f} s: "
            + str(getattr(fail, "cause", fail))[:60]
        )
    if at > float(track.t[-1]) + 1e-9:
        return f"run ended at {float(track.t[-1]):.2f} s"
    return None


def decorate(
    image: np.ndarray,
    tracks: Sequence[Track],
    colors: Sequence[RGBA],
    at: float,
    target_pixel: np.ndarray,
    errors: Sequence[float] | None = None,
) -> None:
    """Draw the target mark at ``target_pixel`` (continuous ``(column, row)``) and one HUD
    block per run (stacked in the order given) into ``image`` in place; ``errors``: each
    run's tracking error in m for its HUD (:func:`draw_hud`), or None."""
    draw_target(image, target_pixel)
    for row, (tr, color) in enumerate(zip(tracks, colors, strict=True)):
        error = None if errors is None else errors[row]
        status = run_status(tr, at)
        draw_hud(image, tr.label, at, tr.state(at), tr.input(at), color, status, row, error)


def reference_point(settings: VideoSettings, at: float) -> np.ndarray:
    """The target ``(x, y)`` in m at simulated time ``at`` (s): the reference's point (linear
    between its samples, held past its ends), or the fixed ``settings.target``."""
    if not settings.reference:
        return np.asarray(settings.target, dtype=float)
    ref = np.asarray(settings.reference, dtype=float)
    return np.array([np.interp(at, ref[:, 0], ref[:, 1]), np.interp(at, ref[:, 0], ref[:, 2])])


def reference_boxes(settings: VideoSettings, radius: float) -> list[TrailBox]:
    """The dashed path of ``settings.reference`` as trail boxes (:func:`trail_boxes`) at
    :data:`REFERENCE_HEIGHT`, :data:`REFERENCE_THICKNESS` thick: dash ``k`` is the chord of
    the path between arc lengths ``2k d`` and ``(2k + 1) d``, ``d`` = :data:`REFERENCE_DASH`
    ``radius``; none without a reference, or for one that stays at one point."""
    if not settings.reference or radius <= 0:
        return []
    xy = np.asarray(settings.reference, dtype=float)[:, 1:]
    if float(np.ptp(xy, axis=0).max()) == 0.0:
        return []
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])  # arc length at each sample, m
    dash = REFERENCE_DASH * radius
    boxes: list[TrailBox] = []
    for start in np.arange(0.0, arc[-1], 2.0 * dash):  # dash k: [2k dash, (2k + 1) dash]
        ends = np.array([start, min(start + dash, arc[-1])])
        chord = np.column_stack(
            [np.interp(ends, arc, xy[:, 0]), np.interp(ends, arc, xy[:, 1]), [REFERENCE_HEIGHT] * 2]
        )
        for size, pos, mat in trail_boxes(chord, radius):
            size[2] = 0.5 * REFERENCE_THICKNESS * radius
            boxes.append((size, pos, mat))
    return boxes


# ------------------------------------------------------------------------ MuJoCo replay


class _Composer:
    """Poses, renders and decorates the MuJoCo replay frame at any simulated time."""

    def __init__(
        self,
        tracks: Sequence[Track],
        scene_builder: SceneBuilder,
        settings: VideoSettings,
    ) -> None:
        if not tracks:
            raise ValueError("need at least one log to render, got none")
        self.settings = settings
        self.tracks = list(tracks)
        self.colors = track_colors(self.tracks)
        overlay = settings.layout == "overlay"
        self.scene = scene_builder(self.colors)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.rover_roots = _rover_roots(self.model, len(self.tracks))
        w, h = settings.size
        gl = self.model.vis.global_
        gl.offwidth, gl.offheight = max(gl.offwidth, w), max(gl.offheight, h)
        self.t0, self.t_end = time_span(self.tracks)
        if settings.camera is None:
            idx = settings.point_indices
            pts = [tr.points(idx) for tr in self.tracks] + [np.array([settings.target])]
            if settings.reference:
                pts.append(np.asarray(settings.reference, dtype=float)[:, 1:])
            rows = len(self.tracks) if overlay else 1
            self.camera = framing_camera(
                self.model, np.vstack(pts), w / h, settings.margin, hud_band(rows, h)
            )
        else:
            self.camera = _named_camera(self.model, settings.camera)
        if settings.trail_radius is not None:
            self.trail_radius = float(settings.trail_radius)
        elif settings.camera is None:
            fovy = math.radians(self.model.vis.global_.fovy)
            self.trail_radius = 0.004 * 2.0 * self.camera.distance * math.tan(fovy / 2.0)
        else:
            self.trail_radius = 0.02
        self._trail_times = trail_times(self.t0, self.t_end, settings.fps)
        self._reference_boxes = reference_boxes(settings, self.trail_radius)
        max_geom = 1000 + len(self.tracks) * (self._trail_times.size + 1)
        max_geom += len(self._reference_boxes)
        self.renderer = OffscreenRenderer(
            self.model,
            w,
            h,
            max_geom=max_geom,
            shadows=settings.shadows,
            reflections=settings.reflections,
        )
        # the floor hides the skybox in the whole view: skip drawing it (same pixels, less work)
        self.renderer.skybox = not floor_fills_view(self.model, self.camera, w / h)
        self.panes = 1 if overlay else len(self.tracks)
        self._geom_root = self.model.body_rootid[self.model.geom_bodyid]
        self._trail_world: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._trail_fixed: list[list[list[TrailBox]]] = []
        self.park_hidden = True

    @property
    def frame_size(self) -> tuple[int, int]:
        return composed_size(len(self.tracks), self.settings)

    @property
    def duration(self) -> float:
        return self.t_end - self.t0

    def _pose(self, rover: int, track: Track, at: float) -> None:
        self.scene.set_pose(self.data, rover, track.pose(at))

    def _trail_points(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per run: trail vertex times ``(m,)`` s and positions ``(m, 3)`` m.

        Vertices are the tracked point at the trail times, thinned so that consecutive ones
        are at least ``3 trail_radius`` apart (each segment is one draw call, the dominant
        cost of a software rasteriser; finer spacing is invisible at the trail's width).
        """
        if self._trail_world is None:
            idx = list(self.settings.point_indices)
            self._trail_world = []
            for tr in self.tracks:
                xy = np.array([tr.state(s)[idx] for s in self._trail_times])
                keep = thin_trail(xy, 3.0 * self.trail_radius)
                pts = np.column_stack([xy[keep], np.full(len(keep), TRAIL_HEIGHT)])
                self._trail_world.append((self._trail_times[keep], pts))
                # box j joins vertices j and j + 1: computed once, reused by every frame
                self._trail_fixed.append(
                    [trail_boxes(pts[j : j + 2], self.trail_radius) for j in range(len(pts) - 1)]
                )
        return self._trail_world

    def _decorate(self, image: np.ndarray, tracks: Sequence[int], at: float) -> None:
        s = self.settings
        w, h = s.size
        point = reference_point(s, at)
        tgt = np.array([[point[0], point[1], 0.0]])
        errors = None
        if s.reference:
            idx = list(s.point_indices)
            errors = [float(np.linalg.norm(self.tracks[k].state(at)[idx] - point)) for k in tracks]
        decorate(
            image,
            [self.tracks[k] for k in tracks],
            [self.colors[k] for k in tracks],
            at,
            world_to_pixel(self.renderer.scene, w, h, tgt)[0],
            errors,
        )

    def frame(self, at: float, out: np.ndarray | None = None) -> np.ndarray:
        """The composed RGB frame ``(height, panes * width, 3)`` at simulated time ``at``."""
        w, h = self.settings.size
        if out is None:
            out = np.empty((h, w * self.panes, 3), dtype=np.uint8)
        for k, tr in enumerate(self.tracks):
            self._pose(k, tr, at)
        mujoco.mj_forward(self.model, self.data)
        if self.settings.layout == "overlay":
            self._render_into(out, range(len(self.tracks)), at)
            return out
        for k in range(len(self.tracks)):
            self._render_into(out[:, k * w : (k + 1) * w], [k], at)
            if k:
                out[:, k * w] = 255  # pane separator
        return out

    def _render_into(self, out: np.ndarray, tracks: Sequence[int], at: float) -> None:
        self.renderer.update_scene(self.data, self.camera)
        hidden = {r for k, r in enumerate(self.rover_roots) if k not in tracks}
        if hidden:  # side by side: only this pane's rover is drawn
            geom_obj = mujoco.mjtObj.mjOBJ_GEOM
            for g in self.renderer.scene.geoms[: self.renderer.scene.ngeom]:
                if g.objtype == geom_obj and self._geom_root[g.objid] in hidden:
                    # fully transparent, and parked out of view: a transparent geom in view
                    # still costs the rasteriser its fragments (a third of a four-pane frame)
                    g.rgba[3] = 0.0
                    if self.park_hidden:
                        g.pos[:] = HIDDEN_POS
        if self._reference_boxes:  # every pane: the same path, under the trails
            scene = self.renderer.scene
            first = scene.ngeom
            append_trail_boxes(scene, self._reference_boxes, REFERENCE_COLOR, 1.0)
            for geom in scene.geoms[first : scene.ngeom]:
                geom.specular = 0.0  # matte: the same black whatever the dash's direction
        if self.trail_radius > 0:
            idx = list(self.settings.point_indices)
            trails = self._trail_points()
            for k in tracks:
                times, vertices = trails[k]
                n_shown = int(np.searchsorted(times, at + 1e-9, side="right"))
                head = np.append(self.tracks[k].state(at)[idx], TRAIL_HEIGHT)
                # the boxes of add_trail_geoms(vertices[:n_shown] + head), fixed ones reused
                boxes = [b for seg in self._trail_fixed[k][: max(n_shown - 1, 0)] for b in seg]
                if n_shown:
                    boxes += trail_boxes(
                        np.vstack([vertices[n_shown - 1], head]), self.trail_radius
                    )
                append_trail_boxes(self.renderer.scene, boxes, self.colors[k])
        pane = self.renderer.render()
        self._decorate(pane, list(tracks), at)
        out[:] = pane

    def close(self) -> None:
        self.renderer.close()


# --------------------------------------------------------------------------- public API


def n_video_frames(duration: float, fps: int) -> int:
    """Frames of a video covering ``duration`` s: ``ceil(duration * fps)`` (at least 1).

    Frame ``i`` shows simulated time ``i / fps``, so the file lasts ``n / fps`` s, which is
    the simulated duration rounded up to a whole frame (a 1e-9 s slack absorbs float noise).
    """
    return max(1, int(math.ceil(duration * fps - 1e-9)))


def frame_times(tracks: Sequence[Track], fps: int) -> np.ndarray:
    """Simulated time (s) of every video frame: ``t0 + i / fps``, :func:`n_video_frames` of
    them."""
    t0, t_end = time_span(tracks)
    n = n_video_frames(t_end - t0, fps)
    return np.array([t0 + i / fps for i in range(n)])


def render_comparison_video(
    logs: Mapping[str, RunLogLike],
    scene_builder: Scene,
    out_path: str | os.PathLike[str],
    settings: VideoSettings = VideoSettings(),
    progress: Callable[[int, int], None] | None = None,
) -> VideoResult:
    """Render several runs (label -> log, e.g. mode -> RunLog) into one MP4.

    Frames are rendered in ``settings.render_procs`` worker processes (None: automatic, see
    :func:`harness.video.frames.default_render_procs`) and encoded in this process in frame
    order; one process renders here, without workers. The frames are the same either way.

    Args:
        logs: Runs to show, in pane order; each needs ``t``, ``x``, ``u`` and the scene's
            pose channel (``extra["qpos"]`` for a MuJoCo scene builder).
        scene_builder: A MuJoCo :data:`SceneBuilder` that builds the replay scene with one
            free-joint rover per run, coloured as given (in ``side_by_side`` each pane draws
            only its own rover; see :func:`harness.video.scenes.rover_scene_builder`), or a
            :class:`ViewBuilder` (the 2-D view, :mod:`harness.video.planar`).
        out_path: The ``.mp4`` to write (replaced atomically).
        settings: Frame rate, pane size, layout, camera, encoder quality, render processes.
        progress: Called as ``progress(frames_done, n_frames)`` after each frame is encoded.

    Returns:
        A :class:`VideoResult`; the file holds :func:`n_video_frames` frames.

    Raises:
        harness.video.render.RendererUnavailable: no offscreen GL backend (nothing is written).
    """
    from harness.video.frames import default_render_procs, render_frames

    start = time.perf_counter()
    tracks = tracks_of(logs, scene_builder)
    times = frame_times(tracks, settings.fps)
    t0, t_end = time_span(tracks)
    procs = settings.render_procs or default_render_procs(times.size, uses_gl(scene_builder))
    procs = max(1, min(procs, times.size))
    width = height = 0

    def open_writer(size: tuple[int, int]) -> VideoWriter:
        nonlocal width, height
        width, height = size
        return VideoWriter(
            out_path,
            width,
            height,
            settings.fps,
            settings.crf,
            settings.preset,
            # workers' frames live in shared memory slots reused at once: encode inline
            threaded=settings.threaded_encoding and procs == 1,
        )

    render_s, procs = render_frames(
        scene_builder, tracks, settings, times, open_writer, procs, progress
    )
    return VideoResult(
        path=Path(out_path),
        n_frames=times.size,
        fps=settings.fps,
        width=width,
        height=height,
        duration=t_end - t0,
        render_s=render_s,
        total_s=time.perf_counter() - start,
        render_procs=procs,
    )


def render_single_video(
    log: RunLogLike,
    scene_builder: Scene,
    out_path: str | os.PathLike[str],
    label: str = "run",
    settings: VideoSettings = VideoSettings(),
    progress: Callable[[int, int], None] | None = None,
) -> VideoResult:
    """Render one run into an MP4 (one pane labelled ``label``); see
    :func:`render_comparison_video`."""
    return render_comparison_video({label: log}, scene_builder, out_path, settings, progress)


def render_snapshots(
    logs: Mapping[str, RunLogLike],
    times: Sequence[float],
    out_dir: str | os.PathLike[str],
    scene_builder: Scene,
    settings: VideoSettings = VideoSettings(),
    prefix: str = "snapshot",
) -> list[Path]:
    """Write PNG stills of the composed frame at the simulated ``times`` (s), in this process.

    Returns:
        The written paths, ``<out_dir>/<prefix>_t<seconds, 3 decimals>s.png``, in the order
        of ``times``; each image is ``(height, panes * width)`` like the video's frames.
    """
    out = Path(out_dir)
    view = build_view(scene_builder, tracks_of(logs, scene_builder), settings)
    paths: list[Path] = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        for at in times:
            if not math.isfinite(at):
                raise ValueError(f"snapshot time must be finite, got {at!r}")
            rgb = view.frame(float(at))
            path = out / f"{prefix}_t{float(at):08.3f}s.png"
            if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {path}")
            paths.append(path)
    finally:
        view.close()
    return paths
