"""``--video`` and ``--snapshot`` on a formation scenario's ``run`` / ``compare``.

The options are :mod:`harness.video.cli`'s (same names, same checks when the command line is
read); here they act on formation runs (:class:`harness.formation_runs.FormationRecord`):

* ``--video`` writes ``<video-dir>/<scenario>__<mode-a>-<mode-b>....mp4`` through
  :func:`harness.video.formation.render_formation_video`, with the progress bar unless
  ``--quiet``;
* ``--snapshot T1,T2,...`` writes PNG stills of those simulated instants (s) into
  ``<run folder>/snapshots/``.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harness.video.cli import _err, late_snapshots, video_path


def check_formation_options(args: argparse.Namespace, scenario: Any) -> str | None:
    """Before any run: why the filming options cannot be honoured, or None (a snapshot
    after the run's end)."""
    return late_snapshots(getattr(args, "snapshot", None), scenario.run.duration)


def after_formation(
    args: argparse.Namespace, scenario: Any, records: Mapping[str, Any], out: Path
) -> int:
    """After the run folder ``out`` is written: the requested video and snapshots; exit code."""
    if not (getattr(args, "video", False) or getattr(args, "snapshot", None)):
        return 0
    from harness.progress import Progress
    from harness.video.compose import VideoSettings
    from harness.video.formation import render_formation_snapshots, render_formation_video
    from harness.video.render import RendererUnavailable

    filmed = {mode: rec for mode, rec in records.items() if rec.t.size > 1}
    if not filmed:
        _err(f"no run logged more than one state (the run folder {out} is complete)")
        return 1
    settings = VideoSettings(
        fps=args.fps, size=args.pane_size, render_procs=getattr(args, "render_procs", None)
    )
    try:
        if args.video:
            path = video_path(Path(args.video_dir), scenario.name, tuple(filmed))
            path.parent.mkdir(parents=True, exist_ok=True)
            progress = None if getattr(args, "quiet", False) else Progress("video", "frames")
            try:
                result = render_formation_video(filmed, path, settings, progress)
            finally:
                if progress is not None:
                    progress.close()
            procs = result.render_procs
            print(
                f"wrote {result.path} ({result.n_frames} frames, {result.width}x{result.height}, "
                f"{result.duration:.1f} s at {result.fps} fps, rendered in {result.total_s:.0f} s "
                f"by {procs} process{'es' if procs > 1 else ''})"
            )
        if args.snapshot:
            paths = render_formation_snapshots(filmed, args.snapshot, out / "snapshots", settings)
            print(f"wrote {len(paths)} snapshot(s) to {out / 'snapshots'}")
    except RendererUnavailable as err:
        _err(f"{err}\n(the run folder {out} is complete; only the video is missing)")
        return 1
    return 0
