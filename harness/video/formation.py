"""The formation video: every rover of a formation run, one pane per controller mode.

Each pane is the N-rover MuJoCo arena (:class:`harness.video.scenes.RoverReplayScene`, the
rovers in the plant's colours, :func:`harness.plants.mujoco_formation.rover_colors`) posed
from the run's logged ``qpos`` at the frame's simulated time and seen by the same overhead
camera, framed on the union of all runs' off-axis points and slots, so panes compare
position for position. Drawn into it:

* every rover's trail (its off-axis point so far, in a darker shade of its colour, part of
  the 3-D scene as in the single-rover video);
* the desired shape at the frame's time (it moves with the formation centre's path): each
  slot as a ring in its rover's colour with a white centre dot, and the formation polygon
  (the slots in angular order about their centroid) in white;
* a head-up display: the mode, simulated time, the formation error then (RMS over all rover
  pairs of ``|p_i - p_j - (d_i - d_j)|``, m), the smallest distance between two off-axis
  points then and over the run so far (m), the collisions so far, and the plant failure or
  the run's end in red.

Frames go through the package's one path (:func:`harness.video.compose.render_comparison_video`:
frame times, worker processes of :mod:`harness.video.frames`, the H.264 writer, the progress
callback): :class:`FormationViewBuilder` is a :class:`~harness.video.compose.ViewBuilder` of
plain data, so it pickles into render workers. The runs are
:class:`harness.formation_runs.FormationRecord` objects (or anything with the same ``log``,
``t``, ``x``, ``u``, ``qpos`` and ``failure``); :func:`film_logs` keeps only the physics steps
the frames and trails look up, so workers get small arrays and draw the same pixels.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np

from harness.formation_runs import formation_error_series, shape_order, slot_path
from harness.plants.mujoco_formation import rover_colors
from harness.plants.rover_model import ROVER_NQ
from harness.video.compose import (
    RGBA,
    TRAIL_HEIGHT,
    Track,
    TrailBox,
    VideoResult,
    VideoSettings,
    append_trail_boxes,
    floor_fills_view,
    framing_camera,
    render_comparison_video,
    render_snapshots,
    run_status,
    thin_trail,
    time_span,
    trail_boxes,
    trail_times,
    world_to_pixel,
)
from harness.video.render import OffscreenRenderer
from harness.video.scenes import RoverReplayScene

HUD_PX = 78
"""Height in pixels of a pane's head-up display block (4 text lines and padding)."""

LABEL_RGB = (235, 235, 235)
"""Colour of a pane's mode label."""

DEFAULT_SETTINGS = VideoSettings()
"""30 fps, 640x480 panes."""


@dataclass(frozen=True)
class FilmedRun:
    """What the video shows of one run besides its poses (plain arrays, aligned with the
    run's filmed step times ``t`` ``(m,)`` s).

    Attributes:
        t: Step times ``(m,)`` s.
        formation_error: ``(m,)`` m at each step.
        separation: Smallest off-axis point distance ``(m,)`` m at each step.
        separation_so_far: Its running minimum from the start ``(m,)`` m.
        collision_times: First-contact time of each rover pair that touched, s, sorted.
        slot_t: The period starts ``(K+1,)`` s; slot_xy: the slots there ``(K+1, N, 2)`` m
            (moving with the formation centre's path, or fixed).
    """

    t: np.ndarray
    formation_error: np.ndarray
    separation: np.ndarray
    separation_so_far: np.ndarray
    collision_times: tuple[float, ...]
    slot_t: np.ndarray
    slot_xy: np.ndarray

    def slots_at(self, at: float) -> np.ndarray:
        """The slots ``(N, 2)`` m at ``at`` s, linear between the period starts (the centre's
        path is smooth), held before the first and after the last."""
        flat = self.slot_xy.reshape(self.slot_t.size, -1)
        out = [np.interp(at, self.slot_t, flat[:, c]) for c in range(flat.shape[1])]
        return np.array(out).reshape(-1, 2)

    def at(self, at: float) -> tuple[float, float, float, int]:
        """``(formation error, separation, separation so far, collisions)`` at ``at`` s
        (the last step at or before it, the step whose pose the frame shows)."""
        k = int(np.clip(np.searchsorted(self.t, at, side="right") - 1, 0, self.t.size - 1))
        hits = sum(1 for c in self.collision_times if c <= at)
        return (
            float(self.formation_error[k]),
            float(self.separation[k]),
            float(self.separation_so_far[k]),
            hits,
        )


@dataclass
class _FilmLog:
    """A run log as :func:`harness.video.compose.tracks_of` reads it."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    extra: dict[str, np.ndarray]
    failure: Any


def film_keep(t: np.ndarray, fps: int, snapshot_times: Sequence[float] = ()) -> np.ndarray:
    """Indices of the steps ``t`` ``(n,)`` s that a video at ``fps`` looks up: the first and
    last, the last step at or before each frame time, trail time and snapshot time."""
    t = np.asarray(t, dtype=float)
    n_frames = max(1, int(math.ceil((t[-1] - t[0]) * fps - 1e-9)))
    probes = np.concatenate(
        [
            t[0] + np.arange(n_frames) / fps,
            trail_times(float(t[0]), float(t[-1]), fps),
            np.asarray(snapshot_times, dtype=float),
        ]
    )
    idx = np.clip(np.searchsorted(t, probes, side="right") - 1, 0, t.size - 1)
    return np.unique(np.concatenate([[0, t.size - 1], idx]))


def film_logs(
    records: Mapping[str, Any], fps: int, keep_all: bool = False
) -> tuple[dict[str, _FilmLog], dict[str, FilmedRun]]:
    """The logs the video replays and the HUD series of each run (mode -> record).

    Args:
        records: ``mode -> FormationRecord`` (``log``, ``t``, ``x``, ``u``, ``qpos``,
            ``failure``), in pane order.
        fps: Video frame rate (what :func:`film_keep` keeps).
        keep_all: Keep every physics step (snapshots at any instant).
    """
    logs: dict[str, _FilmLog] = {}
    runs: dict[str, FilmedRun] = {}
    for mode, rec in records.items():
        t = np.asarray(rec.t, dtype=float)
        sep = np.asarray(rec.log.min_separation, dtype=float)[: t.size]
        if sep.size < t.size:  # a run stopped inside a period: hold the last value
            sep = np.concatenate([sep, np.full(t.size - sep.size, sep[-1] if sep.size else np.nan)])
        keep = np.arange(t.size) if keep_all else film_keep(t, fps)
        u = np.asarray(rec.u, dtype=float)
        logs[mode] = _FilmLog(
            t=t[keep],
            x=np.asarray(rec.x)[keep],
            u=u[np.minimum(keep, u.shape[0] - 1)] if u.size else u,
            extra={"qpos": np.asarray(rec.qpos)[keep]},
            failure=rec.failure,
        )
        runs[mode] = FilmedRun(
            t=t[keep],
            formation_error=formation_error_series(np.asarray(rec.x)[keep], rec.log.offsets),
            separation=sep[keep],
            separation_so_far=np.minimum.accumulate(sep)[keep],
            collision_times=tuple(sorted(float(c[0]) for c in rec.log.collisions)),
            slot_t=np.asarray(rec.log.t, dtype=float),
            slot_xy=slot_path(rec.log),
        )
    return logs, runs


@dataclass(frozen=True)
class FormationViewBuilder:
    """A :class:`~harness.video.compose.ViewBuilder` of a formation comparison.

    Attributes:
        runs: ``mode -> FilmedRun`` (the HUD series and the slots), the panes' labels.
        centre: The formation centre ``(x, y)`` m (the arena's target mark).
        arena_half_size: Floor half size in m.
        geometry: A ``RoverGeometry`` (None: the default rover).
    """

    runs: Mapping[str, FilmedRun]
    centre: tuple[float, float] = (0.0, 0.0)
    arena_half_size: float = 4.0
    geometry: Any = None
    pose_channel: str | None = "qpos"
    uses_gl: bool = True

    def build_view(self, tracks: Sequence[Track], settings: VideoSettings) -> FormationView:
        """The view of ``tracks`` (one per mode, pane order)."""
        return FormationView(self, tracks, settings)


class FormationView:
    """Poses, renders and decorates the formation frame at any simulated time."""

    def __init__(
        self, builder: FormationViewBuilder, tracks: Sequence[Track], settings: VideoSettings
    ) -> None:
        if settings.layout != "side_by_side":
            raise ValueError(
                f"the formation video has one pane per mode; layout {settings.layout!r} "
                "is not one (expected 'side_by_side')"
            )
        if not tracks:
            raise ValueError("need at least one run to render, got none")
        self.settings, self.tracks = settings, list(tracks)
        missing = [tr.label for tr in self.tracks if tr.label not in builder.runs]
        if missing:
            raise ValueError(f"no HUD series for the run(s) {missing}")
        self.n = int(builder.runs[self.tracks[0].label].slot_xy.shape[1])
        for tr in self.tracks:
            if tr.qpos.shape[1] != ROVER_NQ * self.n or tr.x.shape[1] != 4 * self.n:
                raise ValueError(
                    f"run {tr.label!r}: qpos must have {ROVER_NQ * self.n} and x {4 * self.n} "
                    f"columns for {self.n} rovers, got {tr.qpos.shape[1]} and {tr.x.shape[1]}"
                )
        self.runs = [builder.runs[tr.label] for tr in self.tracks]
        self.colors: list[RGBA] = list(rover_colors(self.n))
        self.scene = RoverReplayScene(
            self.colors, builder.geometry, builder.centre, builder.arena_half_size
        )
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        w, h = settings.size
        gl = self.model.vis.global_
        gl.offwidth, gl.offheight = max(gl.offwidth, w), max(gl.offheight, h)
        self.t0, self.t_end = time_span(self.tracks)
        union = np.vstack([tr.x[:, c] for tr in self.tracks for c in self._xy_columns()])
        slots = [run.slot_xy.reshape(-1, 2) for run in self.runs]
        band = min(0.6, (HUD_PX + 8) / h)
        self.camera = framing_camera(
            self.model, np.vstack([union, *slots]), w / h, settings.margin, band
        )
        if settings.trail_radius is not None:
            self.trail_radius = float(settings.trail_radius)
        else:
            fovy = math.radians(self.model.vis.global_.fovy)
            self.trail_radius = 0.004 * 2.0 * self.camera.distance * math.tan(fovy / 2.0)
        self._trail_t = trail_times(self.t0, self.t_end, settings.fps)
        self._trails = [self._trail_of(tr) for tr in self.tracks]
        max_geom = 1000 + self.n * (self._trail_t.size + 1)
        self.renderer = OffscreenRenderer(
            self.model,
            w,
            h,
            max_geom=max_geom,
            shadows=settings.shadows,
            reflections=settings.reflections,
        )
        self.renderer.skybox = not floor_fills_view(self.model, self.camera, w / h)
        self.order = shape_order(self.runs[0].slot_xy[0])

    def _xy_columns(self) -> list[list[int]]:
        """Per rover the state columns of its off-axis point ``(x, y)``."""
        return [[4 * i, 4 * i + 2] for i in range(self.n)]

    def _trail_of(self, track: Track) -> list[tuple[np.ndarray, np.ndarray, list[list[TrailBox]]]]:
        """Per rover: the trail vertices' times ``(m,)`` s, positions ``(m, 3)`` m and the boxes
        of each segment between them (computed once, reused by every frame)."""
        out = []
        for cols in self._xy_columns():
            xy = np.array([track.state(s)[cols] for s in self._trail_t])
            keep = thin_trail(xy, 3.0 * self.trail_radius)
            pts = np.column_stack([xy[keep], np.full(len(keep), TRAIL_HEIGHT)])
            boxes = [trail_boxes(pts[j : j + 2], self.trail_radius) for j in range(len(pts) - 1)]
            out.append((self._trail_t[keep], pts, boxes))
        return out

    @property
    def frame_size(self) -> tuple[int, int]:
        """``(width, height)``: one pane per run side by side."""
        w, h = self.settings.size
        return w * len(self.tracks), h

    def frame(self, at: float, out: np.ndarray | None = None) -> np.ndarray:
        """The composed RGB frame ``(height, panes * width, 3)`` at simulated time ``at``."""
        w, h = self.settings.size
        if out is None:
            out = np.empty((h, w * len(self.tracks), 3), dtype=np.uint8)
        for k, tr in enumerate(self.tracks):
            pose = tr.pose(at)
            for i in range(self.n):
                self.scene.set_pose(self.data, i, pose[ROVER_NQ * i : ROVER_NQ * (i + 1)])
            mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, self.camera)
            state = tr.state(at)
            for i, (times, vertices, boxes) in enumerate(self._trails[k]):
                shown = int(np.searchsorted(times, at + 1e-9, side="right"))
                head = np.append(state[[4 * i, 4 * i + 2]], TRAIL_HEIGHT)
                segs = [b for seg in boxes[: max(shown - 1, 0)] for b in seg]
                if shown:
                    segs += trail_boxes(np.vstack([vertices[shown - 1], head]), self.trail_radius)
                append_trail_boxes(self.renderer.scene, segs, self.colors[i])
            pane = out[:, k * w : (k + 1) * w]
            self.renderer.render(out=pane)
            self._decorate(pane, tr, self.runs[k], at)
            if k:
                pane[:, 0] = 255  # pane separator
        return out

    def _decorate(self, pane: np.ndarray, track: Track, run: FilmedRun, at: float) -> None:
        w, h = self.settings.size
        world = np.column_stack([run.slots_at(at), np.zeros(self.n)])
        px = world_to_pixel(self.renderer.scene, w, h, world)
        draw_shape(pane, px, self.order, self.colors)
        err, sep, sep_min, hits = run.at(at)
        draw_formation_hud(pane, track.label, at, err, sep, sep_min, hits, run_status(track, at))

    def close(self) -> None:
        """Free the GL context."""
        self.renderer.close()


def _rgb255(color: RGBA) -> tuple[int, int, int]:
    return (int(255 * color[0]), int(255 * color[1]), int(255 * color[2]))


def draw_shape(
    image: np.ndarray, pixels: np.ndarray, order: Sequence[int], colors: Sequence[RGBA]
) -> None:
    """Draw the desired shape into ``image`` in place: the polygon through the slots'
    ``pixels`` ``(N, 2)`` (continuous column, row) in ``order``, white, and each slot as a
    ring in its rover's colour around a white dot; non-finite pixels are skipped."""
    pts = [
        (int(round(pixels[i, 0])), int(round(pixels[i, 1])))
        for i in order
        if np.all(np.isfinite(pixels[i]))
    ]
    if len(pts) >= 2:
        poly = np.array(pts, dtype=np.int32).reshape(-1, 1, 2)
        cv2.polylines(image, [poly], len(pts) > 2, (255, 255, 255), 1, cv2.LINE_AA)
    for i, p in enumerate(pixels):
        if not np.all(np.isfinite(p)):
            continue
        c = (int(round(p[0])), int(round(p[1])))
        cv2.circle(image, c, 9, _rgb255(colors[i]), 2, cv2.LINE_AA)
        cv2.circle(image, c, 2, (255, 255, 255), -1, cv2.LINE_AA)


def draw_formation_hud(
    image: np.ndarray,
    label: str,
    t: float,
    formation_error: float,
    separation: float,
    separation_so_far: float,
    collisions: int,
    status: str | None = None,
) -> None:
    """Draw a pane's head-up display into ``image`` in place (top left, on a darkened box):
    the mode, ``t`` (s), the formation error (m), the smallest off-axis point distance now and
    so far (m), the collisions so far, and ``status`` in red."""
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1
    white, red = (255, 255, 255), (255, 90, 90)
    lines = [
        (label, LABEL_RGB),
        (f"t = {t:6.2f} s   formation error {formation_error:.3f} m", white),
        (f"min distance {separation:.2f} m (run so far {separation_so_far:.2f} m)", white),
        (f"collisions {collisions}", white),
    ]
    if status:
        lines[3] = (f"collisions {collisions}   {status}", red)
    width = max(cv2.getTextSize(text, font, scale, thick)[0][0] for text, _ in lines) + 16
    roi = image[8 : 8 + HUD_PX - 6, 8 : 8 + min(width, image.shape[1] - 8)]
    roi[:] = (roi.astype(np.uint16) * 2 // 5).astype(np.uint8)
    for k, (text, rgb) in enumerate(lines):
        cv2.putText(image, text, (16, 26 + 16 * k), font, scale, rgb, thick, cv2.LINE_AA)


def formation_builder(
    records: Mapping[str, Any], fps: int, keep_all: bool = False
) -> tuple[FormationViewBuilder, dict[str, _FilmLog]]:
    """The view builder and the filmed logs of ``records`` (mode -> FormationRecord: its
    ``centre``, ``floor_half_size`` and ``geometry`` set the scene)."""
    logs, runs = film_logs(records, fps, keep_all)
    first = next(iter(records.values()))
    builder = FormationViewBuilder(
        runs=runs,
        centre=(float(first.centre[0]), float(first.centre[1])),
        arena_half_size=float(first.floor_half_size),
        geometry=first.geometry,
    )
    return builder, logs


def render_formation_video(
    records: Mapping[str, Any],
    out_path: str | os.PathLike[str],
    settings: VideoSettings = DEFAULT_SETTINGS,
    progress: Callable[[int, int], None] | None = None,
) -> VideoResult:
    """Render the runs ``records`` (mode -> FormationRecord, pane order) into one MP4 (see
    the module docstring); the file holds ``ceil(duration * fps)`` frames.

    Raises:
        harness.video.render.RendererUnavailable: no offscreen GL backend (nothing written).
    """
    builder, logs = formation_builder(records, settings.fps)
    return render_comparison_video(logs, builder, out_path, settings, progress)


def render_formation_snapshots(
    records: Mapping[str, Any],
    times: Sequence[float],
    out_dir: str | os.PathLike[str],
    settings: VideoSettings = DEFAULT_SETTINGS,
) -> list[Path]:
    """PNG stills of the composed formation frame at the simulated ``times`` (s)."""
    builder, logs = formation_builder(records, settings.fps, keep_all=True)
    return render_snapshots(logs, times, out_dir, builder, settings)
