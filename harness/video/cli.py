"""Command-line options that film runs: ``--video`` and ``--snapshot`` on ``run`` / ``compare``.

After a run folder is written (so a missing renderer never costs the other artifacts):

* ``--video`` writes ``<video-dir>/<scenario>__<mode-a>-<mode-b>....mp4`` (H.264, plays in
  browsers): the modes side by side, synchronised on simulated time (see
  :mod:`harness.video.compose`);
* ``--snapshot T1,T2,...`` writes PNG stills of those simulated instants (s) into
  ``<run folder>/snapshots/``.

The scene is chosen per plant (:func:`scene_for`): the MuJoCo rover is replayed in its MuJoCo
arena from ``extra["qpos"]``; the pymunk rover is drawn top-down in 2-D from its logged
``extra["pose"]`` (chassis and wheels); any other plant whose model's state holds planar
positions (:data:`PLANAR_MODELS`) is drawn in 2-D as its tracked point with a velocity arrow.
A model without planar positions gets one line naming it. Rendering reports its progress
(:class:`harness.progress.Progress`: a bar on a terminal, a line per 10 % elsewhere) unless
``--quiet``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.scenario import Scenario

PROG = "rhc-harness"

PLANAR_MODELS: dict[str, tuple[tuple[int, int], tuple[int, int] | None]] = {
    "double_integrator_2d": ((0, 2), (1, 3)),
    "dynamic_unicycle": ((0, 1), None),
}
"""Nominal models whose state holds planar positions: model name -> (state indices of the
tracked point's ``(x, y)``, of its velocity ``(v_x, v_y)`` or None)."""

DEFAULT_VIDEO_DIR = Path("videos")


def _times(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--snapshot wants comma-separated times in s, e.g. 0,5,10; got {text!r}"
        ) from None
    if not values or any(not (math.isfinite(v) and v >= 0) for v in values):
        raise argparse.ArgumentTypeError(
            f"--snapshot times must be finite and >= 0 s, got {text!r}"
        )
    return values


MAX_FPS = 240
"""Highest video frame rate accepted (frames per second)."""


def _fps(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= MAX_FPS:
        raise argparse.ArgumentTypeError(f"--fps wants an int in [1, {MAX_FPS}], got {text!r}")
    return value


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--pane-size wants WIDTHxHEIGHT, got {text!r}") from None
    if w <= 0 or h <= 0 or w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"--pane-size needs positive even sides, got {text!r}")
    return w, h


def video_path(video_dir: Path, scenario: str, modes: tuple[str, ...]) -> Path:
    """``<video_dir>/<scenario>__<modes joined by '-'>.mp4``."""
    return video_dir / f"{scenario}__{'-'.join(modes)}.mp4"


def _procs(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"--render-procs wants an integer >= 1, got {text!r}")
    return value


def _err(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


class Unfilmable(ValueError):
    """The scenario's plant and model have no scene to film them in."""


def scene_for(scenario: Scenario) -> tuple[Any, tuple[int, int]]:
    """The scene that films ``scenario``'s runs and the state indices of its tracked point.

    Returns:
        ``(scene, point_indices)``: a MuJoCo scene builder or a 2-D view builder (see
        :func:`harness.video.compose.render_comparison_video`).

    Raises:
        Unfilmable: no scene fits (the message names the plant kind and the model).
    """
    kind, params = scenario.plant.kind, scenario.plant.params
    model = scenario.model.name
    if kind == "mujoco_rover":
        from harness.plants.rover_model import geometry_from
        from harness.video.scenes import RoverSceneBuilder

        point = PLANAR_MODELS[model][0] if model in PLANAR_MODELS else (0, 2)
        return RoverSceneBuilder(geometry_from(params), _target(scenario)), point
    if model not in PLANAR_MODELS:
        raise Unfilmable(
            f"cannot film plant kind {kind!r} with model {model!r}: the 2-D view needs a model "
            f"whose state holds planar positions ({', '.join(PLANAR_MODELS)}), the MuJoCo "
            "replay the mujoco_rover plant"
        )
    from harness.video.planar import PlanarViewBuilder, RoverOutline

    point, velocity = PLANAR_MODELS[model]
    if kind == "pymunk_rover":
        body = RoverOutline(params.la, params.half_track, params.wheel_radius)
        return PlanarViewBuilder(velocity, body, pose_channel="pose"), point
    return PlanarViewBuilder(velocity), point


def _target(scenario: Scenario) -> tuple[float, float]:
    target = getattr(scenario.plant.params, "target", (0.0, 0.0))
    return (float(target[0]), float(target[1]))


REFERENCE_SAMPLES_PER_S = 30
"""Samples per simulated second of a tracking scenario's reference in the video."""


def reference_samples(scenario: Scenario) -> tuple[tuple[float, float, float], ...]:
    """``(t, x, y)`` (s, m, m) of a tracking scenario's reference over the run
    (``harness.experiment.reference_poses``: ``[ocp.reference]``, or the origin pose), for
    ``VideoSettings.reference``; empty for any other scenario."""
    from harness.experiment import reference_poses

    n = max(2, int(math.ceil(REFERENCE_SAMPLES_PER_S * scenario.run.duration)) + 1)
    times = [scenario.run.duration * i / (n - 1) for i in range(n)]
    poses = reference_poses(scenario, times)
    if poses is None:
        return ()
    return tuple((t, float(p[0]), float(p[1])) for t, p in zip(times, poses, strict=True))


def check_options(args: argparse.Namespace, scenario: Scenario) -> str | None:
    """Before any run: why the filming options cannot be honoured for ``scenario``, or None.

    A plant that cannot be filmed, and a snapshot time past the run's end, are found here, so
    the simulation is not run for nothing.
    """
    if not (args.video or args.snapshot):
        return None
    try:
        scene_for(scenario)
    except Unfilmable as err:
        return str(err)
    return late_snapshots(args.snapshot, scenario.run.duration)


def late_snapshots(snapshots: Any, duration: float) -> str | None:
    """The problem with ``--snapshot`` times (s) after a run of ``duration`` s ends, or None."""
    late = [t for t in snapshots or () if t > duration + 1e-9]
    if late:
        return (
            f"--snapshot {', '.join(f'{t:g}' for t in late)} s: after the run's end; "
            f"expected times in [0, {duration:g}] s (run.duration)"
        )
    return None


def after_run(
    args: argparse.Namespace, scenario: Scenario, logs: Mapping[str, Any], out: Path
) -> int:
    """After the run folder ``out`` is written: the requested video and snapshots; exit code."""
    if not (args.video or args.snapshot):
        return 0
    try:
        builder, point = scene_for(scenario)
    except Unfilmable as err:
        _err(f"{err} (the run folder {out} is complete)")
        return 1
    from harness.progress import Progress
    from harness.video.compose import (
        VideoSettings,
        pose_channel,
        render_comparison_video,
        render_snapshots,
    )
    from harness.video.render import RendererUnavailable

    channel = pose_channel(builder)
    filmed = {
        mode: log
        for mode, log in logs.items()
        if (channel is None or channel in log.extra) and len(log.t) > 1
    }
    if not filmed:
        what = "a pose to replay" if channel else "more than one state"
        _err(f"no run logged {what} (the run folder {out} is complete)")
        return 1
    settings = VideoSettings(
        fps=args.fps,
        size=args.pane_size,
        target=_target(scenario),
        reference=reference_samples(scenario),
        point_indices=point,
        render_procs=getattr(args, "render_procs", None),
    )
    code = 0
    try:
        if args.video:
            path = video_path(Path(args.video_dir), scenario.name, tuple(filmed))
            path.parent.mkdir(parents=True, exist_ok=True)
            progress = None if getattr(args, "quiet", False) else Progress("video", "frames")
            try:
                result = render_comparison_video(filmed, builder, path, settings, progress)
            finally:
                if progress is not None:
                    progress.close()
            print(
                f"wrote {result.path} ({result.n_frames} frames, {result.width}x{result.height}, "
                f"{result.duration:.1f} s at {result.fps} fps, rendered in {result.total_s:.0f} s "
                f"by {result.render_procs} process{'es' if result.render_procs > 1 else ''})"
            )
        if args.snapshot:
            paths = render_snapshots(filmed, args.snapshot, out / "snapshots", builder, settings)
            print(f"wrote {len(paths)} snapshot(s) to {out / 'snapshots'}")
    except RendererUnavailable as err:
        _err(f"{err}\n(the run folder {out} is complete; only the video is missing)")
        code = 1
    return code


def add_options(parser: argparse.ArgumentParser) -> None:
    """Add the filming options (``--video``, ``--snapshot``, ...) to ``run`` or ``compare``."""
    group = parser.add_argument_group("video")
    group.add_argument(
        "--video", action="store_true", help="write an MP4 of the run(s) (rendered plants)"
    )
    group.add_argument(
        "--snapshot",
        type=_times,
        default=None,
        metavar="T1,T2",
        help="PNG stills of these simulated instants (s) into the run folder",
    )
    group.add_argument("--fps", type=_fps, default=30, help="video frame rate (default 30)")
    group.add_argument(
        "--pane-size",
        type=_size,
        default=(640, 480),
        metavar="WxH",
        help="size of one mode's pane in pixels (default 640x480)",
    )
    group.add_argument(
        "--render-procs",
        type=_procs,
        default=None,
        metavar="N",
        help="processes rendering the video's frames (default: one per CPU, 1 for short videos)",
    )
    group.add_argument(
        "--video-dir",
        default=str(DEFAULT_VIDEO_DIR),
        help="folder of the MP4s (default videos/)",
    )
