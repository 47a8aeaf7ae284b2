"""Command-line options that film runs: ``--video`` and ``--snapshot`` on ``run`` / ``compare``.

After a run folder is written (so a missing renderer never costs the other artifacts):

* ``--video`` writes ``<video-dir>/<scenario>__<mode-a>-<mode-b>....mp4`` (H.264, plays in
  browsers): the modes side by side, synchronised on simulated time (see
  :mod:`harness.video.compose`);
* ``--snapshot T1,T2,...`` writes PNG stills of those simulated instants (s) into
  ``<run folder>/snapshots/``.

Only plants that log a replayable MuJoCo pose (``extra["qpos"]`` of the rover, 9 entries) can
be filmed; other plants get a message naming the plant kind.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.scenario import Scenario

PROG = "rhc-harness"
FILMABLE_PLANTS = ("mujoco_rover",)
"""Plant kinds whose logs carry a MuJoCo pose the replay scene can show."""

DEFAULT_VIDEO_DIR = Path("videos")


def _times(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--snapshot wants comma-separated times in s, e.g. 0,5,10; got {text!r}"
        ) from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"--snapshot times must be >= 0 s, got {text!r}")
    return values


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


def _err(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def after_run(
    args: argparse.Namespace, scenario: Scenario, logs: Mapping[str, Any], out: Path
) -> int:
    """After the run folder ``out`` is written: the requested video and snapshots; exit code."""
    if not (args.video or args.snapshot):
        return 0
    if scenario.plant.kind not in FILMABLE_PLANTS:
        _err(
            f"cannot film plant kind {scenario.plant.kind!r}: video and snapshots need one of "
            f"{', '.join(FILMABLE_PLANTS)} (the run folder {out} is complete)"
        )
        return 1
    filmed = {mode: log for mode, log in logs.items() if "qpos" in log.extra and len(log.t) > 1}
    if not filmed:
        _err(f"no run logged a pose to replay (the run folder {out} is complete)")
        return 1

    from harness.plants.rover_model import geometry_from
    from harness.video.compose import VideoSettings, render_comparison_video, render_snapshots
    from harness.video.render import RendererUnavailable
    from harness.video.scenes import rover_scene_builder

    params = scenario.plant.params
    target = tuple(float(v) for v in getattr(params, "target", (0.0, 0.0)))
    settings = VideoSettings(fps=args.fps, size=args.pane_size, target=target)
    builder = rover_scene_builder(geometry_from(params), target=target)
    code = 0
    try:
        if args.video:
            path = video_path(Path(args.video_dir), scenario.name, tuple(filmed))
            path.parent.mkdir(parents=True, exist_ok=True)
            progress = _progress_bar(args, "video")
            result = render_comparison_video(filmed, builder, path, settings, progress=progress)
            if progress is not None:
                progress.close()
            print(
                f"wrote {result.path} ({result.n_frames} frames, {result.width}x{result.height}, "
                f"{result.duration:.1f} s at {result.fps} fps, rendered in {result.total_s:.0f} s)"
            )
        if args.snapshot:
            paths = render_snapshots(filmed, args.snapshot, out / "snapshots", builder, settings)
            print(f"wrote {len(paths)} snapshot(s) to {out / 'snapshots'}")
    except RendererUnavailable as err:
        _err(f"{err}\n(the run folder {out} is complete; only the video is missing)")
        code = 1
    return code


class _Bar:
    """``progress(done, total)`` adapter onto a tqdm bar."""

    def __init__(self, desc: str) -> None:
        from tqdm import tqdm

        self._bar = tqdm(desc=desc, unit="frame", file=sys.stderr, leave=False)

    def __call__(self, done: int, total: int) -> None:
        self._bar.total = total
        self._bar.n = done
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


def _progress_bar(args: argparse.Namespace, desc: str) -> _Bar | None:
    if getattr(args, "quiet", False) or not sys.stderr.isatty():
        return None
    return _Bar(desc)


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
    group.add_argument("--fps", type=int, default=30, help="video frame rate (default 30)")
    group.add_argument(
        "--pane-size",
        type=_size,
        default=(640, 480),
        metavar="WxH",
        help="size of one mode's pane in pixels (default 640x480)",
    )
    group.add_argument(
        "--video-dir",
        default=str(DEFAULT_VIDEO_DIR),
        help="folder of the MP4s (default videos/)",
    )
