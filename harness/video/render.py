"""Offscreen OpenGL for MuJoCo: backend selection and a small offscreen renderer.

MuJoCo renders headless through EGL (GPU or Mesa's llvmpipe) or OSMesa (pure software).
Which one works depends on the machine's libraries, and a failed GL initialisation can
crash or poison the process that tried it. So each candidate is *probed in a subprocess*
(a tiny model rendered at 8x8 pixels); the first that works is chosen and cached for the
process. Order: an explicit ``MUJOCO_GL`` from the user (honoured, never overridden), then
``egl``, then ``osmesa``. Where none works, :class:`RendererUnavailable` says which
libraries are missing and the Debian command that installs them.

``import mujoco`` reads ``MUJOCO_GL`` once, at import, for ``mujoco.Renderer``.
:class:`OffscreenRenderer` does not depend on that: it creates the GL context of the
selected backend itself (``mujoco.egl`` / ``mujoco.osmesa``), so the choice is effective
even when ``mujoco`` was imported earlier without ``MUJOCO_GL``. After a selection
``MUJOCO_GL`` and ``PYOPENGL_PLATFORM`` are set in ``os.environ`` (if unset) so that
worker processes started later inherit the choice.
"""

from __future__ import annotations

import ctypes.util
import importlib
import os
import subprocess
import sys
import threading
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

BACKENDS: tuple[str, ...] = ("egl", "osmesa")
"""Headless backends tried, in order of preference."""

_PROBE_TIMEOUT_S = 60.0

_PROBE_SCRIPT = """
import mujoco
from mujoco.rendering.classic import gl_context
xml = '<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size=".1"/></worldbody></mujoco>'
model = mujoco.MjModel.from_xml_string(xml)
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
with mujoco.Renderer(model, 8, 8) as renderer:
    renderer.update_scene(data)
    image = renderer.render()
    from OpenGL import GL
    name = GL.glGetString(GL.GL_RENDERER)
print("RHC_GL_OK", (name or b"unknown").decode(), image.shape)
"""

# Shared objects each backend loads, with the Debian package that ships them.
_LIBRARIES: dict[str, tuple[tuple[str, str], ...]] = {
    "egl": (("EGL", "libegl1"), ("EGL_mesa", "libegl-mesa0"), ("GL", "libgl1")),
    "osmesa": (("OSMesa", "libosmesa6"), ("GL", "libgl1")),
}
_DEBIAN_PACKAGES: dict[str, tuple[str, ...]] = {
    "egl": ("libegl1", "libegl-mesa0", "libgl1", "libgl1-mesa-dri", "libgles2"),
    "osmesa": ("libosmesa6", "libgl1"),
}


class RendererUnavailable(RuntimeError):
    """No offscreen OpenGL backend works on this machine (the run's other artifacts stay)."""


@dataclass(frozen=True)
class ProbeResult:
    """Outcome of probing one backend in a subprocess.

    Attributes:
        backend: ``"egl"`` or ``"osmesa"`` (or the user's ``MUJOCO_GL`` value).
        ok: True when a context was created and a frame read back.
        detail: The GL renderer string on success, else the tail of the error output.
    """

    backend: str
    ok: bool
    detail: str


def missing_libraries(backend: str) -> list[str]:
    """Shared libraries ``backend`` needs that the dynamic loader cannot find.

    Returns:
        Entries ``"libX (Debian package)"``; empty when all are found.
    """
    if backend not in _LIBRARIES:
        raise ValueError(f"unknown GL backend {backend!r}; expected one of {BACKENDS}")
    return [
        f"lib{name} ({package})"
        for name, package in _LIBRARIES[backend]
        if ctypes.util.find_library(name) is None
    ]


def install_command(backends: tuple[str, ...] = BACKENDS) -> str:
    """The Debian command that installs what ``backends`` need."""
    packages: list[str] = []
    for backend in backends:
        for package in _DEBIAN_PACKAGES.get(backend, ()):
            if package not in packages:
                packages.append(package)
    return "apt-get install -y " + " ".join(packages)


def probe_backend(backend: str, timeout: float = _PROBE_TIMEOUT_S) -> ProbeResult:
    """Try to render one tiny frame with ``MUJOCO_GL=backend`` in a fresh subprocess."""
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    if backend in BACKENDS:
        env["PYOPENGL_PLATFORM"] = backend
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return ProbeResult(backend, False, f"probe timed out after {timeout:g} s")
    for line in proc.stdout.splitlines():
        if line.startswith("RHC_GL_OK"):
            return ProbeResult(backend, True, line.removeprefix("RHC_GL_OK").strip())
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
    return ProbeResult(backend, False, f"exit {proc.returncode}: " + " | ".join(tail))


_lock = threading.Lock()
_selected: str | None = None


def _unavailable_message(results: list[ProbeResult]) -> str:
    lines = ["no offscreen OpenGL backend works for MuJoCo rendering:"]
    for result in results:
        lines.append(f"  MUJOCO_GL={result.backend}: {result.detail}")
        if result.backend in _LIBRARIES:
            missing = missing_libraries(result.backend)
            if missing:
                lines.append(f"    missing libraries: {', '.join(missing)}")
    lines.append(f"install them (Debian/Ubuntu): {install_command()}")
    lines.append("videos and snapshots are skipped; the run's other artifacts are kept")
    return "\n".join(lines)


def select_backend(refresh: bool = False) -> str:
    """The headless GL backend to use in this process (probed once, then cached).

    Args:
        refresh: Probe again instead of returning the cached choice.

    Returns:
        ``"egl"`` or ``"osmesa"`` (or the user's explicit ``MUJOCO_GL`` value).

    Raises:
        RendererUnavailable: when no candidate renders; the message names the missing
            libraries and the install command.
    """
    global _selected
    with _lock:
        if _selected is not None and not refresh:
            return _selected
        explicit = os.environ.get("MUJOCO_GL", "").strip().lower()
        candidates = (explicit,) if explicit else BACKENDS
        results: list[ProbeResult] = []
        for backend in candidates:
            result = probe_backend(backend)
            results.append(result)
            if result.ok:
                _selected = backend
                os.environ.setdefault("MUJOCO_GL", backend)
                if backend in BACKENDS:
                    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
                return backend
        raise RendererUnavailable(_unavailable_message(results))


def adopt_backend(backend: str) -> None:
    """Use ``backend`` in this process without probing (a render worker adopts the backend its
    parent selected; the environment variables are set as :func:`select_backend` sets them)."""
    global _selected
    with _lock:
        _selected = backend
        os.environ.setdefault("MUJOCO_GL", backend)
        if backend in BACKENDS:
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)


def _gl_context_class(backend: str) -> Any:
    """The ``GLContext`` class of ``backend`` (imports ``mujoco.<backend>`` on first use)."""
    if backend in BACKENDS:
        return importlib.import_module(f"mujoco.{backend}").GLContext
    return mujoco.GLContext  # an explicit user choice such as "glfw": mujoco's own


class OffscreenRenderer:
    """Render an ``MjModel`` into RGB arrays through the selected headless backend.

    Use as a context manager (the GL context is freed on exit). Not thread-safe: use it
    from the thread that created it.

    Args:
        model: The compiled model; its ``<visual><global offwidth/offheight>`` must be at
            least ``width`` x ``height``.
        width, height: Image size in pixels.
        max_geom: Capacity of the ``MjvScene`` (extra geoms can be appended after
            :meth:`update_scene`).
        shadows: Render shadows (about 4x slower on a software rasteriser).
        reflections: Render reflective materials (draws the scene a second time).

    Attribute ``skybox`` (default True) draws the model's skybox; a caller that knows an
    opaque floor fills the whole view turns it off (the image is the same, about 18 % less
    work for a software rasteriser).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        width: int,
        height: int,
        max_geom: int = 2000,
        shadows: bool = False,
        reflections: bool = False,
    ) -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image {width}x{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}; "
                "raise <visual><global offwidth=... offheight=...> in the MJCF"
            )
        self.backend = select_backend()
        self.model = model
        self.width = int(width)
        self.height = int(height)
        self._context = _gl_context_class(self.backend)(self.width, self.height)
        self._context.make_current()
        self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self.scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self.option = mujoco.MjvOption()
        self.shadows = shadows
        self.reflections = reflections
        self.skybox = True
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._closed = False

    def update_scene(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> None:
        """Rebuild the scene from ``data`` (after ``mj_forward``) seen from ``camera``."""
        mujoco.mjv_updateScene(
            self.model, data, self.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.shadows)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.reflections)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = int(self.skybox)

    def render(self, out: np.ndarray | None = None) -> np.ndarray:
        """Rasterise the current scene; returns RGB ``(height, width, 3)`` uint8, top row first."""
        if self._closed:
            raise RuntimeError("OffscreenRenderer is closed")
        buffer = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._context.make_current()
        mujoco.mjr_render(self._rect, self.scene, self._mjr)
        mujoco.mjr_readPixels(buffer, None, self._rect, self._mjr)
        if out is None:
            return np.flipud(buffer).copy()
        np.copyto(out, np.flipud(buffer))
        return out

    def close(self) -> None:
        """Free the MuJoCo render context and the GL context (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._context.make_current()
        self._mjr.free()
        self._context.free()

    def __enter__(self) -> OffscreenRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
