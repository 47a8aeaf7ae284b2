"""The MuJoCo rover as the plant of the *dynamic unicycle* (``Params.measurement = "unicycle"``).

The same rover, physics, failure rules and motors as :mod:`harness.plants.mujoco_rover`, with
the controller's own variables on both sides instead of the flat ones:

* input ``[F, tau]`` (N, N m), held over each physics step: the wheel split
  ``tau_r,l = r/2 (F +- tau/b)`` and the nominal gear give the motor commands, clipped to the
  actuator range ``+-torque_limit / gear`` (so a wrench beyond the wheel torque limit
  saturates in the plant); then the optional first-order lag, bearing losses, friction and
  contacts of the physics;
* measurement ``[x, y, th, v, w]`` (m, m, rad, m/s, rad/s): the axle midpoint (the off-axis
  site minus ``La`` along the heading), the heading *unwrapped* (continuous across
  ``+-pi`` from the reset heading on), the forward speed and the world yaw rate, read
  between ``mj_step1`` and ``mj_step2`` like the flat plant.

Per-step channels in :attr:`PlantSegment.extra`: ``qpos``, ``heading``, ``yaw_rate``,
``wheel_slip`` ((n+1) rows) and ``wheel_torque`` ((n, 2), N m, the joint torques applied)
with the meanings of :mod:`harness.plants.mujoco_rover`. Disturbances are not supported
(their interface is the flat state's); :func:`harness.plants.mujoco_rover.build` refuses one.

The steps are the flat plant's loop (:meth:`MujocoRoverPlant._steps`, with
:attr:`~MujocoRoverPlant.flat_input` False: the input is the wrench); this module only
turns its rows into the unicycle's state and channels.
"""

from __future__ import annotations

import math

import numpy as np

from harness.plants.base import PlantFailure, PlantSegment, stopped_segment
from harness.plants.mujoco_rover import MujocoRoverPlant, Params, RoverSteps

_NODE_CHANNELS = ("qpos", "heading", "yaw_rate", "wheel_slip")
_STEP_CHANNELS = {"wheel_torque": (2,)}


class MujocoUnicyclePlant(MujocoRoverPlant):
    """The rover driven by ``[F, tau]`` and measured as ``[x, y, th, v, w]`` (see the module
    docstring). ``nx = 5``, ``nu = 2``."""

    nx = 5
    nu = 2
    flat_input = False  # the input is the wrench [F, tau] itself

    def __init__(self, params: Params) -> None:
        self._th_last = 0.0
        self._initialising = True  # the base constructor resets with its flat x0 = 0
        super().__init__(params, None)
        self._initialising = False

    def _unwrap(self, th: float) -> float:
        """The heading ``th`` (rad, in ``[-pi, pi]``) continued from the last one (which it
        becomes)."""
        self._th_last = self._th_last + (th - self._th_last + math.pi) % (2.0 * math.pi) - math.pi
        return self._th_last

    def _unicycle(self, px: float, py: float, th: float, v: float, w: float) -> np.ndarray:
        """The unicycle state from a reading, the heading unwrapped against the last one
        (which it does not move)."""
        th_c = self._th_last + (th - self._th_last + math.pi) % (2.0 * math.pi) - math.pi
        la = self.constants.la
        return np.array([px - la * math.cos(th), py - la * math.sin(th), th_c, v, w])

    def measure(self) -> np.ndarray:
        """``[x, y, th, v, w]`` ``(5,)``; after a failure the last good state."""
        if self.failure is not None:
            return self._x.copy()
        self.physics.step1()
        px, _, py, _, th, v, w, *_ = self.physics.sense()
        return self._unicycle(px, py, th, v, w)

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Place the axle midpoint at ``(x0[0], x0[1])`` with heading ``x0[2]``, forward speed
        ``x0[3]`` and yaw rate ``x0[4]`` (no side slip) after resting on its wheels; time 0."""
        x0 = np.zeros(5) if self._initialising else np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (5,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite [x, y, th, v, w] of shape (5,), got {x0}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        physics = self.physics
        th = float(x0[2])
        physics.reset_data()
        physics.place(x0[:2], th, 0.0, 0.0)
        physics.settle(int(round(self.params.settle_time / self.dt)))
        physics.place(
            x0[:2], th, float(x0[3]), float(x0[4]), settled=np.array(physics.qpos_rover[2:7])
        )
        physics.zero_controls()
        self.failure = None
        self.data.time = 0.0
        physics.fresh = False
        self._time = 0.0
        self._rules.reset()
        physics.step1()
        px, _, py, _, th_m, v, w, _, slip_r, slip_l, _ = physics.sense()
        self._th_last = th
        self._x = self._unicycle(px, py, th_m, v, w)
        self._th_last = float(self._x[2])
        self._last_node = {
            "qpos": np.array(physics.qpos_rover),
            "heading": np.array(self._x[2]),
            "yaw_rate": np.array(w),
            "wheel_slip": np.array([slip_r, slip_l]),
        }
        physics.mark_warnings()
        if physics.warning_count() > 0:
            self.failure = PlantFailure(0.0, physics.warning_cause() + " during reset")

    def _segment(self, steps: RoverSteps) -> PlantSegment:
        """The unicycle segment from the rows of the rover's shared stepping loop
        (:meth:`~harness.plants.mujoco_rover.MujocoRoverPlant._steps`, with the input taken as
        the wrench): the state ``[x, y, th, v, w]`` of every row, the heading unwrapped
        row by row from the last one."""
        k, failure = len(steps.t), steps.failure
        if k == 0:
            self.failure = failure
            return self._stopped(failure)
        physics, sd, la = self.physics, steps.sensordata, self.constants.la
        p = sd[:, physics.state_columns]  # p_x, v_x, p_y, v_y of the off-axis point
        c, s = steps.trig[:, 1], steps.trig[:, 2]
        x_arr = np.empty((k, 5))
        x_arr[:, 0] = p[:, 0] - la * c
        x_arr[:, 1] = p[:, 2] - la * s
        x_arr[:, 2] = [self._unwrap(th) for th in steps.trig[:, 0].tolist()]
        x_arr[:, 3] = c * p[:, 1] + s * p[:, 3]
        x_arr[:, 4] = sd[:, physics.yaw_column]
        extra = {
            "qpos": steps.qpos,
            "heading": x_arr[:, 2].copy(),
            "yaw_rate": x_arr[:, 4].copy(),
            "wheel_torque": steps.wheel_torque,
            "wheel_slip": physics.wheel_slip(sd, steps.trig),
        }
        self._commit(steps, x_arr[-1], extra)
        return PlantSegment(t=steps.t, x=x_arr, u=steps.u, extra=extra, failure=failure)

    def _stopped(self, failure: PlantFailure | None) -> PlantSegment:
        return stopped_segment(self._time, self._x, 2, failure, self._last_node, _STEP_CHANNELS)
