"""Replay scenes: the project's MuJoCo rover arena posed from logged ``qpos`` for the video."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from harness.plants import rover_model
from harness.video.compose import RGBA, PoseScene, SceneBuilder


class RoverReplayScene:
    """The project's MuJoCo rover arena with K rovers, posed from logged ``qpos``.

    Built with :mod:`harness.plants.rover_model`; rover ``i`` is ``"rover{i}/"`` and its 9-entry
    qpos block (free joint 7 + two wheel angles) is written by :meth:`set_pose`.
    """

    def __init__(
        self,
        colors: Sequence[RGBA],
        geometry: Any = None,
        target: tuple[float, float] = (0.0, 0.0),
        arena_half_size: float = 4.0,
    ) -> None:
        geometry = rover_model.RoverGeometry() if geometry is None else geometry
        names = [f"rover{i}" for i in range(len(colors))]
        root = rover_model.build_scene(
            [geometry] * len(colors),
            names=names,
            target=target,
            colors=list(colors),
            arena_half_size=arena_half_size,
        )
        self.model = rover_model.compile_scene(root)
        self.nq = rover_model.ROVER_NQ
        self._adr = [rover_model.rover_index(self.model, n).qpos_adr for n in names]

    def set_pose(self, data: mujoco.MjData, index: int, qpos: np.ndarray) -> None:
        """Write rover ``index``'s ``(9,)`` qpos block (m, unit quaternion, rad)."""
        q = np.asarray(qpos, dtype=float).reshape(-1)
        if q.size != self.nq:
            raise ValueError(f"rover qpos must have {self.nq} entries, got {q.size}")
        adr = self._adr[index]
        data.qpos[adr : adr + self.nq] = q


@dataclass(frozen=True)
class RoverSceneBuilder:
    """A :data:`SceneBuilder` for the MuJoCo rover: plain data, so it pickles into render
    worker processes.

    Attributes:
        geometry: A ``RoverGeometry`` (None: the default rover).
        target: Target point ``(x, y)`` in m, marked in the arena.
        arena_half_size: Half the side of the square arena in m.
    """

    geometry: Any = None
    target: tuple[float, float] = (0.0, 0.0)
    arena_half_size: float = 4.0

    def __call__(self, colors: Sequence[RGBA]) -> PoseScene:
        """The arena with one rover per colour."""
        return RoverReplayScene(colors, self.geometry, self.target, self.arena_half_size)


def rover_scene_builder(
    geometry: Any = None,
    target: tuple[float, float] = (0.0, 0.0),
    arena_half_size: float = 4.0,
) -> SceneBuilder:
    """A :data:`SceneBuilder` for the MuJoCo rover (``geometry``: a ``RoverGeometry``)."""
    return RoverSceneBuilder(geometry, tuple(target), arena_half_size)
