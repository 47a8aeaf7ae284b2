"""A top-down 2-D view drawn with OpenCV, for plants that have no MuJoCo scene.

Any run whose state holds planar positions can be filmed this way: the tracked point
(``settings.point_indices`` of ``log.x``, ``(0, 2)`` for the double integrator
``[p_x, v_x, p_y, v_y]``) is a dot in the run's colour with its velocity arrow (the
displacement over :data:`ARROW_TIME` s at the current velocity), and a plant that logs a planar
pose (the pymunk rover's ``extra["pose"]``: axle midpoint ``(x, y)`` in m and heading in rad) is
drawn as its chassis and wheels (:class:`RoverOutline`). The frame has the MuJoCo replay's
composition: the same framing rule (:func:`harness.video.compose.framing_extent`), one pane per
run side by side (or an overlay), the trail of the tracked point in a darker shade of the run's
colour, the target mark and the head-up display (:func:`harness.video.compose.decorate`).

The world-to-pixel map (:class:`PlanarMap`) is an exact scale and shift: +x right, +y up,
``scale`` pixels per metre; no OpenGL is used, so the view renders anywhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from harness.video.compose import (
    TRAIL_SHADE,
    Track,
    VideoSettings,
    composed_size,
    decorate,
    framing_extent,
    hud_band,
    thin_trail,
    time_span,
    track_colors,
    trail_times,
)

ARROW_TIME = 0.5
"""The velocity arrow is the displacement over this many seconds at the current velocity."""

FLOOR_RGB = (200, 200, 200)
"""Floor colour of the 2-D view (light, like the MuJoCo arena's)."""

GRID_RGB = (178, 178, 178)
"""Colour of the 1 m grid lines."""

GRID_STEP = 1.0
"""Grid spacing in m."""

POINT_RADIUS_PX = 6
"""Radius of the tracked point's dot in pixels."""

TRAIL_WIDTH_PX = 2
"""Width of the trail polyline in pixels."""

ARROW_RGB = (30, 30, 30)
"""Colour of the velocity arrow."""

WHEEL_RGB = (45, 45, 45)
"""Colour of the rover's wheels."""

_SHIFT = 4
"""Fractional bits of OpenCV's sub-pixel drawing coordinates."""


@dataclass(frozen=True)
class PlanarMap:
    """World ``(x, y)`` in m to continuous pixel ``(column, row)`` of a pane.

    Pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)`` (as
    :func:`harness.video.compose.world_to_pixel`); the world point ``(cx, cy)`` is the image
    centre and ``2 half_h`` metres span the image height.

    Attributes:
        cx, cy: World point at the image centre, m.
        half_h: Half the height of the ground strip shown, m.
        width, height: Pane size in pixels.
    """

    cx: float
    cy: float
    half_h: float
    width: int
    height: int

    @property
    def scale(self) -> float:
        """Pixels per metre."""
        return self.height / (2.0 * self.half_h)

    def to_pixel(self, points: np.ndarray) -> np.ndarray:
        """``(N, 2)`` world points (m) to ``(N, 2)`` continuous pixel coordinates."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        col = 0.5 * self.width + (p[:, 0] - self.cx) * self.scale
        row = 0.5 * self.height - (p[:, 1] - self.cy) * self.scale
        return np.column_stack([col, row])

    @staticmethod
    def framing(
        points_xy: np.ndarray, width: int, height: int, margin: float, top_reserve: float
    ) -> PlanarMap:
        """The map whose pane contains every point (the MuJoCo camera's framing rule)."""
        cx, cy, half_h = framing_extent(points_xy, width / height, margin, top_reserve)
        return PlanarMap(cx, cy, half_h, int(width), int(height))


def _cv(pixels: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates to OpenCV's fixed-point drawing coordinates (pixel
    centres at integers, :data:`_SHIFT` fractional bits)."""
    return np.round((np.asarray(pixels, dtype=float) - 0.5) * (1 << _SHIFT)).astype(np.int32)


@dataclass(frozen=True)
class RoverOutline:
    """A differential-drive rover drawn from its planar pose (the pymunk rover's geometry).

    Body frame: +x along the heading from the axle midpoint. The chassis spans
    ``[-la / 2, la]`` along x (the tracked point at its front edge) and ``0.8 half_track`` to
    each side; the wheels are ``2 wheel_radius`` long and ``wheel_radius / 2`` wide, centred on
    the axle at ``+-half_track``.

    Attributes:
        la: Distance of the tracked point ahead of the axle midpoint, m.
        half_track: Half the distance between the wheels, m.
        wheel_radius: Wheel radius, m.
    """

    la: float
    half_track: float
    wheel_radius: float

    def polygons(self, pose: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """World corners ``(4, 2)`` (m) of the chassis and of each wheel at ``pose``
        ``(x, y, heading)`` (m, m, rad)."""
        x, y, th = (float(v) for v in np.asarray(pose, dtype=float).reshape(-1)[:3])
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])

        def box(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            return corners @ rot.T + (x, y)

        side = 0.8 * self.half_track
        chassis = box(-0.5 * self.la, self.la, -side, side)
        r, half_w = self.wheel_radius, 0.25 * self.wheel_radius
        wheels = [
            box(-r, r, s * self.half_track - half_w, s * self.half_track + half_w) for s in (1, -1)
        ]
        return chassis, wheels


@dataclass(frozen=True)
class PlanarViewBuilder:
    """A :class:`harness.video.compose.ViewBuilder` of the top-down 2-D view.

    Attributes:
        velocity_indices: State indices of the tracked point's velocity ``(v_x, v_y)`` in
            ``log.x`` (None: no arrow).
        body: The rover drawn from the logged pose (None: the point only).
        pose_channel: The ``extra`` entry holding the pose ``(x, y, heading)`` (needed with
            ``body``; the pymunk rover logs ``"pose"``).
        uses_gl: False: drawn without OpenGL.
    """

    velocity_indices: tuple[int, int] | None = (1, 3)
    body: RoverOutline | None = None
    pose_channel: str | None = None
    uses_gl: bool = False

    def __post_init__(self) -> None:
        if self.body is not None and self.pose_channel is None:
            raise ValueError(
                "a PlanarViewBuilder with a body needs the pose_channel it is posed from"
            )

    def build_view(self, tracks: Sequence[Track], settings: VideoSettings) -> PlanarView:
        """The 2-D view of ``tracks`` (pane order) drawn as ``settings`` say."""
        return PlanarView(tracks, self, settings)


class PlanarView:
    """Draws the composed 2-D frame at any simulated time (a ``compose.View``)."""

    def __init__(
        self, tracks: Sequence[Track], builder: PlanarViewBuilder, settings: VideoSettings
    ) -> None:
        if not tracks:
            raise ValueError("need at least one log to render, got none")
        if settings.camera is not None:
            raise ValueError(
                f"camera {settings.camera!r}: the 2-D view has only its computed overhead framing"
            )
        self.tracks = list(tracks)
        self.builder = builder
        self.settings = settings
        self.colors = track_colors(self.tracks)
        self.t0, self.t_end = time_span(self.tracks)
        w, h = settings.size
        overlay = settings.layout == "overlay"
        self.panes = 1 if overlay else len(self.tracks)
        idx = list(settings.point_indices)
        nx = min(tr.x.shape[1] for tr in self.tracks)
        wanted = idx + list(builder.velocity_indices or ())
        if max(wanted) >= nx:
            raise ValueError(
                f"the 2-D view reads state indices {wanted}, but the logged state has {nx} entries"
            )
        pts = [tr.x[:, idx] for tr in self.tracks] + [np.array([settings.target])]
        rows = len(self.tracks) if overlay else 1
        self.map = PlanarMap.framing(np.vstack(pts), w, h, settings.margin, hud_band(rows, h))
        self._background = self._floor()
        spacing = 1.5 / self.map.scale  # vertices 1.5 px apart at least
        times = trail_times(self.t0, self.t_end, settings.fps)
        self._trails: list[tuple[np.ndarray, np.ndarray]] = []
        for tr in self.tracks:
            xy = np.array([tr.state(s)[idx] for s in times])
            keep = thin_trail(xy, spacing)
            self._trails.append((times[keep], xy[keep]))

    @property
    def frame_size(self) -> tuple[int, int]:
        """``(width, height)`` of a composed frame in pixels."""
        return composed_size(len(self.tracks), self.settings)

    def _floor(self) -> np.ndarray:
        w, h = self.settings.size
        img = np.empty((h, w, 3), dtype=np.uint8)
        img[:] = FLOOR_RGB
        m = self.map
        x_lo, x_hi = m.cx - 0.5 * w / m.scale, m.cx + 0.5 * w / m.scale
        y_lo, y_hi = m.cy - m.half_h, m.cy + m.half_h
        for gx in np.arange(math.ceil(x_lo / GRID_STEP), math.floor(x_hi / GRID_STEP) + 1):
            col = int(round(m.to_pixel([[gx * GRID_STEP, 0.0]])[0, 0] - 0.5))
            cv2.line(img, (col, 0), (col, h - 1), GRID_RGB, 1)
        for gy in np.arange(math.ceil(y_lo / GRID_STEP), math.floor(y_hi / GRID_STEP) + 1):
            row = int(round(m.to_pixel([[0.0, gy * GRID_STEP]])[0, 1] - 0.5))
            cv2.line(img, (0, row), (w - 1, row), GRID_RGB, 1)
        return img

    def frame(self, at: float, out: np.ndarray | None = None) -> np.ndarray:
        """The composed RGB frame ``(height, panes * width, 3)`` at simulated time ``at``."""
        w, h = self.settings.size
        if out is None:
            out = np.empty((h, w * self.panes, 3), dtype=np.uint8)
        if self.settings.layout == "overlay":
            self._draw_pane(out, range(len(self.tracks)), at)
            return out
        for k in range(len(self.tracks)):
            self._draw_pane(out[:, k * w : (k + 1) * w], [k], at)
            if k:
                out[:, k * w] = 255  # pane separator
        return out

    def _draw_pane(self, pane: np.ndarray, runs: Sequence[int], at: float) -> None:
        s = self.settings
        img = self._background.copy()
        idx = list(s.point_indices)
        for k in runs:
            tr, color = self.tracks[k], self.colors[k]
            times, xy = self._trails[k]
            n_shown = int(np.searchsorted(times, at + 1e-9, side="right"))
            head = tr.state(at)[idx]
            trail = np.vstack([xy[:n_shown], head])
            shade = tuple(int(255 * TRAIL_SHADE * c) for c in color[:3])
            cv2.polylines(
                img,
                [_cv(self.map.to_pixel(trail))],
                False,
                shade,
                TRAIL_WIDTH_PX,
                cv2.LINE_AA,
                _SHIFT,
            )
        for k in runs:
            self._draw_run(img, k, at)
        decorate(
            img,
            [self.tracks[k] for k in runs],
            [self.colors[k] for k in runs],
            at,
            self.map.to_pixel([s.target])[0],
        )
        pane[:] = img

    def _draw_run(self, img: np.ndarray, k: int, at: float) -> None:
        tr, color = self.tracks[k], self.colors[k]
        rgb = tuple(int(255 * c) for c in color[:3])
        state = tr.state(at)
        body = self.builder.body
        if body is not None:
            chassis, wheels = body.polygons(tr.pose(at))
            for wheel in wheels:
                cv2.fillPoly(img, [_cv(self.map.to_pixel(wheel))], WHEEL_RGB, cv2.LINE_AA, _SHIFT)
            cv2.fillPoly(img, [_cv(self.map.to_pixel(chassis))], rgb, cv2.LINE_AA, _SHIFT)
        point = self.map.to_pixel([state[list(self.settings.point_indices)]])[0]
        vel = self.builder.velocity_indices
        if vel is not None:
            tip = state[list(self.settings.point_indices)] + ARROW_TIME * state[list(vel)]
            tip_px = self.map.to_pixel([tip])[0]
            if np.linalg.norm(tip_px - point) >= 1.0:
                a, b = _cv(point), _cv(tip_px)
                cv2.arrowedLine(img, tuple(a), tuple(b), ARROW_RGB, 2, cv2.LINE_AA, _SHIFT, 0.25)
        c = tuple(_cv(point))
        r = POINT_RADIUS_PX << _SHIFT
        cv2.circle(img, c, r, rgb, -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, c, r, ARROW_RGB, 1, cv2.LINE_AA, _SHIFT)

    def close(self) -> None:
        """Nothing to free (no GL context)."""
