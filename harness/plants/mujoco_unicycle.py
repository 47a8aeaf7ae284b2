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
"""

from __future__ import annotations

import math

import numpy as np

from harness.plants.base import (
    InputSchedule,
    PlantFailure,
    PlantSegment,
    check_n_steps,
    input_at,
    sample_schedule,
    stopped_segment,
)
from harness.plants.mujoco_rover import ROVER_NQ, MujocoRoverPlant, Params

_NODE_CHANNELS = ("qpos", "heading", "yaw_rate", "wheel_slip")
_STEP_CHANNELS = {"wheel_torque": (2,)}


class MujocoUnicyclePlant(MujocoRoverPlant):
    """The rover driven by ``[F, tau]`` and measured as ``[x, y, th, v, w]`` (see the module
    docstring). ``nx = 5``, ``nu = 2``."""

    nx = 5
    nu = 2

    def __init__(self, params: Params) -> None:
        self._th_last = 0.0
        self._initialising = True  # the base constructor resets with its flat x0 = 0
        super().__init__(params, None)
        self._initialising = False

    def _unicycle(self, px: float, py: float, th: float, v: float, w: float) -> np.ndarray:
        """The unicycle state from a reading, the heading unwrapped against the last one."""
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

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps applying ``[F, tau] = schedule(tau)`` (held per step);
        the failure rules of the rover at every step."""
        n = check_n_steps(n_steps)
        if self.failure is not None:
            return self._stopped(self.failure)
        physics, rules, dt = self.physics, self._rules, self.dt
        sense, warned, step, commands = (
            physics.sense,
            physics.warned,
            physics.step,
            self._motor_commands,
        )
        t: list[float] = []
        xs: list[np.ndarray] = []
        us: list[tuple[float, float]] = []
        qpos: list[list[float]] = []
        yaw_rate: list[float] = []
        torque: list[tuple[float, float]] = []
        slip: list[tuple[float, float]] = []
        t0, failure = self._time, None
        u_all = sample_schedule(schedule, n, dt, 2)
        sampled = None if u_all is None else u_all.tolist()
        physics.step1()
        for i in range(n + 1):
            ti = t0 + i * dt
            if warned():
                failure = PlantFailure(ti, physics.warning_cause())
                break
            px, _, py, _, th, v, w, tilt_cos, slip_r, slip_l, finite = sense()
            if not finite:
                failure = PlantFailure(ti, "non-finite rover state")
                break
            x = self._unicycle(px, py, th, v, w)
            self._th_last = float(x[2])
            t.append(ti)
            xs.append(x)
            yaw_rate.append(w)
            qpos.append(physics.qpos_rover.tolist())
            slip.append((slip_r, slip_l))
            failure = rules.check(ti, i > 0, tilt_cos, slip_r, slip_l, w)
            if failure is not None or i == n:
                break
            if sampled is None:
                force, tq = input_at(schedule, i * dt, 2).tolist()
            else:
                force, tq = sampled[i]
            us.append((force, tq))
            torque.append(step(*commands(force, tq)))
        k = len(t)
        if k == 0:
            self.failure = failure
            return self._stopped(failure)
        m = k - 1
        x_arr = np.array(xs, dtype=float).reshape(k, 5)
        extra = {
            "qpos": np.array(qpos, dtype=float).reshape(k, ROVER_NQ),
            "heading": x_arr[:, 2].copy(),
            "yaw_rate": np.array(yaw_rate, dtype=float),
            "wheel_torque": np.array(torque[:m], dtype=float).reshape(m, 2),
            "wheel_slip": np.array(slip, dtype=float).reshape(k, 2),
        }
        self._time = t[-1]
        self.failure = failure
        self._last_node = {key: extra[key][-1].copy() for key in _NODE_CHANNELS}
        self._x = x_arr[-1].copy()
        return PlantSegment(
            t=np.array(t, dtype=float),
            x=x_arr,
            u=np.array(us[:m], dtype=float).reshape(m, 2),
            extra=extra,
            failure=failure,
        )

    def _stopped(self, failure: PlantFailure | None) -> PlantSegment:
        return stopped_segment(self._time, self._x, 2, failure, self._last_node, _STEP_CHANNELS)
