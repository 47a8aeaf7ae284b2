"""H.264 encoding of RGB frames into a browser-playable MP4 (PyAV's bundled libx264).

``yuv420p``, even frame size, ``+faststart`` (index first), which web browsers play; see
``docs/video.md`` for the measured choice. The encoder can run in a worker thread fed through
a bounded queue.
"""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

import av
import numpy as np

H264_ENCODERS: tuple[str, ...] = ("libx264", "libopenh264")
"""H.264 encoders tried in order (the first one the installed PyAV carries is used)."""


def available_h264_encoder() -> str:
    """Name of the first of :data:`H264_ENCODERS` the installed PyAV can encode with."""
    for name in H264_ENCODERS:
        try:
            av.codec.Codec(name, "w")
        except av.codec.codec.UnknownCodecError:
            continue
        return name
    raise RuntimeError(
        f"none of the H.264 encoders {H264_ENCODERS} is available in PyAV {av.__version__}; "
        "install a PyAV wheel (pip install av), which bundles libx264"
    )


class VideoWriter:
    """Write RGB frames to a browser-playable H.264 MP4 (yuv420p, ``+faststart``).

    Frames are given in simulated-time order at the video's ``fps``; the file is first
    written beside ``path`` and renamed on success, so a failed call leaves no half file.
    With ``threaded=True`` encoding runs in a worker thread behind a queue of
    ``queue_size`` frames (an encoder error is re-raised by :meth:`write` / :meth:`close`).

    Args:
        path: Output ``.mp4`` path.
        width, height: Frame size in pixels, both even.
        fps: Frames per second.
        crf, preset: x264 quality and speed (ignored by other encoders).
        threaded: Encode off the calling thread.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        width: int,
        height: int,
        fps: int = 30,
        crf: int = 23,
        preset: str = "veryfast",
        threaded: bool = True,
        queue_size: int = 16,
    ) -> None:
        if width <= 0 or height <= 0 or width % 2 or height % 2:
            raise ValueError(f"frame size must be positive and even, got {width}x{height}")
        if not (isinstance(fps, int) and fps > 0):
            raise ValueError(f"fps must be a positive int, got {fps!r}")
        self.path = Path(path)
        self.width, self.height, self.fps = int(width), int(height), fps
        self.frames_written = 0
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.partial.mp4")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.encoder = available_h264_encoder()
        self._container = av.open(
            str(self._tmp), "w", format="mp4", container_options={"movflags": "+faststart"}
        )
        stream = self._container.add_stream(self.encoder, rate=fps)
        stream.width, stream.height, stream.pix_fmt = self.width, self.height, "yuv420p"
        if self.encoder == "libx264":
            stream.options = {"crf": str(crf), "preset": preset}
        else:
            stream.bit_rate = 2_000_000
        self._stream = stream
        self._error: BaseException | None = None
        self._queue: queue.Queue[np.ndarray | None] | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        if threaded:
            self._queue = queue.Queue(maxsize=queue_size)
            self._thread = threading.Thread(
                target=self._worker, args=(self._queue,), name="video-encoder", daemon=True
            )
            self._thread.start()

    def _encode(self, frame: np.ndarray | None) -> None:
        if frame is None:
            packets = self._stream.encode(None)
        else:
            vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
            vf.pts = self.frames_written
            packets = self._stream.encode(vf)
            self.frames_written += 1
        self._container.mux(packets)

    def _worker(self, frames: queue.Queue[np.ndarray | None]) -> None:
        while True:
            frame = frames.get()
            if frame is None:
                return
            if self._error is None:
                try:
                    self._encode(frame)
                except BaseException as err:  # handed to the caller by write()/close()
                    self._error = err

    def write(self, frame: np.ndarray) -> None:
        """Append one RGB frame ``(height, width, 3)`` uint8."""
        if self._closed:
            raise RuntimeError("VideoWriter is closed")
        frame = np.asarray(frame)
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"frame must be uint8 ({self.height}, {self.width}, 3), "
                f"got {frame.dtype} {frame.shape}"
            )
        if self._error is not None:
            raise RuntimeError(f"video encoding failed: {self._error}") from self._error
        if self._queue is None:
            self._encode(frame)
        else:
            self._queue.put(np.ascontiguousarray(frame))

    def close(self, discard: bool = False) -> None:
        """Flush, finish the file and move it to ``path`` (or delete it if ``discard``)."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None and self._queue is not None:
            self._queue.put(None)
            self._thread.join()
        try:
            if self._error is None and not discard:
                self._encode(None)
        finally:
            self._container.close()
        if self._error is not None or discard:
            self._tmp.unlink(missing_ok=True)
            if self._error is not None:
                raise RuntimeError(f"video encoding failed: {self._error}") from self._error
            return
        os.replace(self._tmp, self.path)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        self.close(discard=exc_type is not None)
