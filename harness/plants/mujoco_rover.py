"""The MuJoCo differential-drive rover as the "real" plant of the double-integrator RHC.

Input path (every physics step ``dt``): the controller's ``u = p''`` desired ``(2,)`` m/s^2
-> the flat input map with the *measured* heading ``th``, forward speed ``v`` and yaw rate
``w`` and the *nominal* ``M``, ``J`` (``M_eff``, ``J_eff`` of the compiled model times the
mismatch factors) -> ``(F, tau)`` -> wheel torques ``tau_r = r/2 (F + tau/b)``,
``tau_l = r/2 (F - tau/b)`` -> motor command ``tau_wheel / gear`` clipped to the actuator
range -> MuJoCo (optional first-order lag, bearing losses, friction, contacts).

Measurement: the off-axis site's position and velocity, ``[p_x, v_x, p_y, v_y]`` (m, m/s),
read between ``mj_step1`` and ``mj_step2`` so that the state and the input computed from
it belong to the same instant (reading after ``mj_step`` is one step stale).

Per-step channels in :attr:`PlantSegment.extra`:

| key              | shape        | unit    | meaning                                             |
|------------------|--------------|---------|-----------------------------------------------------|
| ``accel``        | (n, 2)       | m/s^2   | measured ``p''``: finite difference of the measured |
|                  |              |         | off-axis velocities over each step                  |
| ``g``            | (n, 2)       | m/s^2   | ``accel - u``: the model mismatch                   |
| ``qpos``         | (n+1, 9)     | m, -, rad | rover pose for replay (:class:`ReplayScene`)      |
| ``heading``      | (n+1,)       | rad     | chassis heading ``th``                              |
| ``yaw_rate``     | (n+1,)       | rad/s   | world yaw rate ``w``                                |
| ``wheel_torque`` | (n, 2)       | N m     | applied joint torques (right, left)                 |
| ``wheel_slip``   | (n+1, 2)     | m/s     | rim speed minus wheel-centre forward speed          |
| ``external_force`` | (n, 2)     | N       | disturbance force applied at the off-axis point     |
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from harness.plants.base import Disturbance, InputSchedule, PlantFailure, PlantSegment
from harness.rover_model import (
    ROVER_NQ,
    RoverGeometry,
    build_scene,
    compile_scene,
    geometry_from,
    rover_constants,
    rover_index,
)
from rhc.flat import FlatParams, flat_input_to_wrench
from rhc.models import NominalModel

HEADING_POLICIES = ("from_velocity", "given")
"""``from_velocity``: heading along the initial velocity, or toward the target when the
velocity is zero; ``given``: ``initial_heading``."""

_NAME = "rover"
_NODE_CHANNELS = ("qpos", "heading", "yaw_rate", "wheel_slip")  # (n+1)-row channels
_VEL_EPS = 1e-9  # m/s: below this the initial velocity counts as zero


@dataclass(frozen=True)
class Params(RoverGeometry):
    """Rover plant parameters: the physical rover (inherited from :class:`RoverGeometry`)
    plus the physics step, the nominal-model mismatch, the initial heading and failure limits.
    """

    dt: float = 0.002
    """Physics step in s (MuJoCo timestep; the control period is a whole multiple)."""
    mass_factor: float = 1.0
    """Nominal mass used by the input map / ``M_eff`` of the compiled model (dimensionless)."""
    inertia_factor: float = 1.0
    """Nominal yaw inertia used by the input map / ``J_eff`` of the compiled model."""
    nominal_gear_factor: float = 1.0
    """Gear ratio the input path assumes / the true ``gear`` (dimensionless)."""
    heading_policy: str = "from_velocity"
    """Initial heading rule, one of :data:`HEADING_POLICIES`."""
    initial_heading: float = 0.0
    """Initial heading in rad for ``heading_policy = "given"`` (0: facing +x)."""
    heading_noise: float = 0.0
    """Standard deviation of a random initial heading error in rad (drawn at reset)."""
    align_time: float = 0.0
    """Length in s of an on-the-spot turn toward the target before t = 0 (0: none); needs a
    zero initial velocity. The turn is about the axle, placed so that a perfect alignment
    ends with the off-axis point at ``x0``."""
    align_kp: float = 25.0
    """Heading gain of the alignment turn in 1/s^2."""
    align_kd: float = 10.0
    """Yaw-rate (and speed) damping of the alignment turn in 1/s."""
    settle_time: float = 0.1
    """Time in s the rover rests on its wheels at reset before the initial velocity is set
    (lets the contacts reach equilibrium; not part of the run)."""
    target: tuple[float, float] = (0.0, 0.0)
    """Target position (x, y) in m: the marker, and the heading at zero initial velocity."""
    arena_half_size: float = 4.0
    """Floor half size in m."""
    max_tilt: float = 0.7854
    """Largest tilt of the chassis z axis from vertical in rad before a flip is reported."""
    slip_speed: float = 0.5
    """Wheel slip (|rim speed - wheel forward speed|) in m/s counted as spinning in place."""
    slip_duration: float = 0.5
    """Time in s a wheel may slip above ``slip_speed`` before a failure is reported."""
    spin_rate: float = 10.0
    """Yaw rate in rad/s counted as a spin."""
    spin_duration: float = 1.0
    """Time in s the yaw rate may exceed ``spin_rate`` before a failure is reported."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (0 < self.dt <= 0.01):
            raise ValueError(f"Params.dt must be in (0, 0.01] s, got {self.dt!r}")
        for name in (
            "mass_factor",
            "inertia_factor",
            "nominal_gear_factor",
            "max_tilt",
            "slip_speed",
            "slip_duration",
            "spin_rate",
            "spin_duration",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"Params.{name} must be a finite number > 0, got {v!r}")
        for name in ("heading_noise", "align_time", "align_kp", "align_kd", "settle_time"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Params.{name} must be a finite number >= 0, got {v!r}")
        if self.heading_policy not in HEADING_POLICIES:
            raise ValueError(
                f"Params.heading_policy must be one of {HEADING_POLICIES}, "
                f"got {self.heading_policy!r}"
            )
        if not math.isfinite(self.initial_heading):
            raise ValueError(
                f"Params.initial_heading must be finite (rad), got {self.initial_heading!r}"
            )
        target = tuple(float(v) for v in self.target)
        if len(target) != 2:
            raise ValueError(f"Params.target must be (x, y) in m, got {self.target!r}")
        object.__setattr__(self, "target", target)

    def geometry(self) -> RoverGeometry:
        """The physical rover part of these parameters."""
        return geometry_from(self)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class MujocoRoverPlant:
    """A MuJoCo diff-drive rover behind the :class:`~harness.plants.base.Plant` protocol.

    Attributes:
        dt: Physics step in s.
        nx, nu: 4 and 2 (the double integrator's dimensions).
        params: The parameters it was built with.
        model, data: The raw MuJoCo model and data (scene with one rover named ``"rover"``).
        constants: :class:`~harness.rover_model.RoverConstants` of the compiled rover.
        flat: The nominal flat-map parameters (``M``, ``J`` with the mismatch factors).
        failure: The failure that ended the run, or None.
    """

    nx = 4
    nu = 2

    def __init__(self, params: Params, disturbance: Disturbance | None = None) -> None:
        self.params = params
        self.dt = float(params.dt)
        self.disturbance = disturbance
        scene = build_scene(
            [params.geometry()],
            names=[_NAME],
            target=params.target,
            dt=params.dt,
            arena_half_size=params.arena_half_size,
        )
        self.model = compile_scene(scene)
        self.data = mujoco.MjData(self.model)
        self._warn_numbers = self.data.warning.number  # a live view of the counters
        self.index = rover_index(self.model, _NAME)
        self.constants = rover_constants(self.model, _NAME)
        c = self.constants
        self.flat = FlatParams(
            mass=params.mass_factor * c.m_eff,
            inertia=params.inertia_factor * c.j_eff,
            la=c.la,
        )
        self._gear_nominal = params.gear * params.nominal_gear_factor
        self._ctrl_lim = params.torque_limit / params.gear
        self._vel6 = np.zeros(6)
        self._time = 0.0
        self._fresh = False
        self._warnings = 0
        self._slip_time = np.zeros(2)
        self._spin_time = 0.0
        self.failure: PlantFailure | None = None
        self._x = np.zeros(4)
        self.reset(np.zeros(4), np.random.default_rng(0))

    # -- reading the truth ------------------------------------------------------------

    def _read(self) -> tuple[np.ndarray, float, float, float]:
        """``(x (4,), th, v, w)`` from the current (step1-consistent) data."""
        d, idx = self.data, self.index
        mujoco.mj_objectVelocity(
            self.model, d, mujoco.mjtObj.mjOBJ_SITE, idx.offaxis_site, self._vel6, 0
        )
        p = d.site_xpos[idx.offaxis_site]
        xm = d.xmat[idx.chassis_body]
        th = math.atan2(xm[3], xm[0])
        vx, vy = self._vel6[3], self._vel6[4]
        v = math.cos(th) * vx + math.sin(th) * vy
        w = float(self._vel6[2])
        return np.array([p[0], vx, p[1], vy]), th, v, w

    def _warning_count(self) -> int:
        return int(self._warn_numbers.sum())

    def _warning_cause(self) -> str:
        names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(self._warn_numbers)]
        return "MuJoCo warning " + ", ".join(names) + " (MuJoCo reset or zeroed part of its state)"

    def _wheel_slip(self, th: float) -> np.ndarray:
        d, idx = self.data, self.index
        e = np.array([math.cos(th), math.sin(th)])
        r = self.constants.wheel_radius
        slip = np.empty(2)
        for k, (body, dof) in enumerate(zip(idx.wheel_bodies, idx.wheel_dofs, strict=True)):
            mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_BODY, body, self._vel6, 0)
            slip[k] = d.qvel[dof] * r - float(e @ self._vel6[3:5])
        return slip

    def _wheel_torques(self, force: float, torque: float) -> np.ndarray:
        r, b = self.constants.wheel_radius, self.constants.half_track
        return np.array([0.5 * r * (force + torque / b), 0.5 * r * (force - torque / b)])

    def _set_ctrl(self, wheel_torque: np.ndarray) -> None:
        ctrl = np.clip(wheel_torque / self._gear_nominal, -self._ctrl_lim, self._ctrl_lim)
        self.data.ctrl[list(self.index.actuators)] = ctrl

    # -- Plant protocol ---------------------------------------------------------------

    @property
    def time(self) -> float:
        """Current simulated time in s."""
        return self._time

    @property
    def heading(self) -> float:
        """Current chassis heading in rad (internal state the double integrator lacks)."""
        self._step1()
        return self._read()[1]

    def measure(self) -> np.ndarray:
        """Off-axis point ``[p_x, v_x, p_y, v_y]`` (m, m/s), shape ``(4,)``."""
        self._step1()
        return self._read()[0]

    def _step1(self) -> None:
        if not self._fresh:
            mujoco.mj_step1(self.model, self.data)
            self._fresh = True

    def _initial_heading(self, x0: np.ndarray, rng: np.random.Generator) -> float:
        p = self.params
        if p.heading_policy == "given":
            th = p.initial_heading
        elif math.hypot(x0[1], x0[3]) > _VEL_EPS:
            th = math.atan2(x0[3], x0[1])
        else:
            th = self._toward_target(x0)
        if p.heading_noise > 0:
            th += p.heading_noise * float(rng.standard_normal())
        return th

    def _toward_target(self, x0: np.ndarray) -> float:
        dx, dy = self.params.target[0] - x0[0], self.params.target[1] - x0[2]
        return math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-12 else 0.0

    def _place(self, axle_xy: np.ndarray, th: float, v: float, w: float) -> None:
        """Set the planar pose (axle midpoint, heading) and a no-side-slip velocity."""
        d, idx, c = self.data, self.index, self.constants
        q = idx.qpos_adr
        d.qpos[q : q + 2] = axle_xy
        d.qpos[q + 3 : q + 7] = [math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)]
        dof = idx.dof_adr
        d.qvel[dof : dof + 3] = [v * math.cos(th), v * math.sin(th), 0.0]
        d.qvel[dof + 3 : dof + 6] = [0.0, 0.0, w]
        r, b = c.wheel_radius, c.half_track
        d.qvel[idx.wheel_dofs[0]] = (v + b * w) / r
        d.qvel[idx.wheel_dofs[1]] = (v - b * w) / r

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Place the rover with its off-axis point at ``(x0[0], x0[2])`` moving at
        ``(x0[1], x0[3])`` (no side slip: ``v``, ``w`` from the flat state map), time 0.

        The heading follows ``heading_policy``; a velocity off the heading is taken up by
        the yaw rate through ``La``. With ``align_time > 0`` the rover first turns on the
        spot toward the target (zero initial velocity required).
        """
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (4,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite [p_x, v_x, p_y, v_y] of shape (4,), got {x0}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        p, la = self.params, self.constants.la
        moving = math.hypot(x0[1], x0[3]) > _VEL_EPS
        if p.align_time > 0 and moving:
            raise ValueError(
                f"align_time = {p.align_time} s needs a zero initial velocity, got "
                f"v = ({x0[1]}, {x0[3]}) m/s"
            )
        th = self._initial_heading(x0, rng)
        th_goal = self._toward_target(x0) if p.align_time > 0 else th
        if self.disturbance is not None:
            self.disturbance.reset(rng)
        d = self.data
        mujoco.mj_resetData(self.model, d)
        axle = np.array([x0[0] - la * math.cos(th_goal), x0[2] - la * math.sin(th_goal)])
        self._place(axle, th, 0.0, 0.0)
        for _ in range(int(round(p.settle_time / self.dt))):
            mujoco.mj_step(self.model, d)
        self.failure = None
        if p.align_time > 0:
            self._align(th_goal)
        else:
            z_quat = np.array(d.qpos[self.index.qpos_adr + 2 : self.index.qpos_adr + 7])
            s = np.array([x0[0], x0[1], x0[2], x0[3]])
            v = math.cos(th) * s[1] + math.sin(th) * s[3]
            w = (-math.sin(th) * s[1] + math.cos(th) * s[3]) / la
            axle = np.array([x0[0] - la * math.cos(th), x0[2] - la * math.sin(th)])
            self._place(axle, th, v, w)
            # keep the settled height and tilt, rotated to the exact heading
            q = self.index.qpos_adr
            d.qpos[q + 2] = z_quat[0]
            tilt = _yaw_free(z_quat[1:])
            d.qpos[q + 3 : q + 7] = _quat_mul(
                np.array([math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)]), tilt
            )
            if d.act.size:
                d.act[:] = 0.0
            d.ctrl[:] = 0.0
        d.time = 0.0
        self._time = 0.0
        self._fresh = False
        self._slip_time[:] = 0.0
        self._spin_time = 0.0
        self._step1()
        x, th, _, w = self._read()
        self._x = x
        q = self.index.qpos_adr
        self._last_node = {
            "qpos": np.array(d.qpos[q : q + ROVER_NQ]),
            "heading": np.array(th),
            "yaw_rate": np.array(w),
            "wheel_slip": self._wheel_slip(th),
        }
        self._warnings = self._warning_count()
        if self.failure is None and self._warnings > 0:
            self.failure = PlantFailure(0.0, self._warning_cause() + " during reset")

    def _align(self, th_goal: float) -> None:
        """Turn on the spot toward ``th_goal`` for ``align_time`` with a PD yaw law."""
        p, d = self.params, self.data
        m, j = self.constants.m_eff, self.constants.j_eff
        for _ in range(int(round(p.align_time / self.dt))):
            mujoco.mj_step1(self.model, d)
            _, th, v, w = self._read()
            force = -m * p.align_kd * v
            torque = j * (p.align_kp * _wrap(th_goal - th) - p.align_kd * w)
            self._set_ctrl(self._wheel_torques(force, torque))
            mujoco.mj_step2(self.model, d)
        d.ctrl[:] = 0.0
        if not np.all(np.isfinite(d.qpos)) or self._warning_count() > 0:
            self.failure = PlantFailure(0.0, "alignment phase diverged: " + self._warning_cause())

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps applying ``schedule(tau)`` (held over each step)."""
        if not (isinstance(n_steps, int | np.integer) and n_steps >= 1):
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        n = int(n_steps)
        d, m, idx = self.data, self.model, self.index
        nq = ROVER_NQ
        t = np.empty(n + 1)
        xs = np.empty((n + 1, 4))
        us = np.empty((n, 2))
        qpos = np.empty((n + 1, nq))
        heading = np.empty(n + 1)
        yaw_rate = np.empty(n + 1)
        torque = np.empty((n, 2))
        slip = np.empty((n + 1, 2))
        fext = np.zeros((n, 2))
        q0, dofs = idx.qpos_adr, list(idx.wheel_dofs)
        chassis, site = idx.chassis_body, idx.offaxis_site
        m_eff = self.constants.m_eff
        t0 = self._time
        failure = self.failure
        last = -1  # index of the last good state
        for i in range(n + 1):
            self._step1()
            ti = t0 + i * self.dt
            if self._warning_count() > self._warnings:
                failure = PlantFailure(ti, self._warning_cause())
                break
            x, th, v, w = self._read()
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(d.qvel))):
                failure = PlantFailure(ti, "non-finite rover state")
                break
            t[i], xs[i], heading[i], yaw_rate[i] = ti, x, th, w
            qpos[i] = d.qpos[q0 : q0 + nq]
            slip[i] = self._wheel_slip(th)
            last = i
            if failure is not None:  # a failure carried over from reset
                break
            cause = self._physical_failure(th, w, slip[i], i > 0)
            if cause is not None:
                failure = PlantFailure(ti, cause)
                break
            if i == n:
                break
            u = np.asarray(schedule(i * self.dt), dtype=float).reshape(2)
            us[i] = u
            s = np.array([0.0, 0.0, th, v, w])
            force, tq = flat_input_to_wrench(u, s, self.flat)
            self._set_ctrl(self._wheel_torques(force, tq))
            if self.disturbance is not None:
                g = np.asarray(self.disturbance(ti, x, u), dtype=float).reshape(4)
                f = np.array([m_eff * g[1], m_eff * g[3], 0.0])
                arm = d.site_xpos[site] - d.xipos[chassis]
                d.xfrc_applied[chassis, :3] = f
                d.xfrc_applied[chassis, 3:] = np.cross(arm, f)
                fext[i] = f[:2]
            mujoco.mj_step2(m, d)
            self._fresh = False
            torque[i] = d.qfrc_actuator[dofs]
        k = last + 1  # number of good states
        self._time = t0 + max(last, 0) * self.dt
        if failure is not None:
            self.failure = failure
            self._x = xs[last] if last >= 0 else self._x
        vel = xs[:k, [1, 3]]
        accel = np.diff(vel, axis=0) / self.dt
        nu = max(k - 1, 0)
        extra = {
            "accel": accel,
            "g": accel - us[:nu],
            "qpos": qpos[:k].copy(),
            "heading": heading[:k].copy(),
            "yaw_rate": yaw_rate[:k].copy(),
            "wheel_torque": torque[:nu].copy(),
            "wheel_slip": slip[:k].copy(),
            "external_force": fext[:nu].copy(),
        }
        if k == 0:  # nothing valid this segment: repeat the last known state, no steps
            node = {key: val[None, ...].copy() for key, val in self._last_node.items()}
            return PlantSegment(
                t=np.array([t0]),
                x=self._x[None, :].copy(),
                u=np.zeros((0, 2)),
                extra={key: val[:0] for key, val in extra.items()} | node,
                failure=failure,
            )
        self._last_node = {key: extra[key][-1].copy() for key in _NODE_CHANNELS}
        self._x = xs[last].copy()
        return PlantSegment(
            t=t[:k].copy(), x=xs[:k].copy(), u=us[:nu].copy(), extra=extra, failure=failure
        )

    def _physical_failure(self, th: float, w: float, slip: np.ndarray, count: bool) -> str | None:
        p, d = self.params, self.data
        tilt = math.acos(max(-1.0, min(1.0, float(d.xmat[self.index.chassis_body][8]))))
        if tilt > p.max_tilt:
            return (
                f"chassis flipped: tilt {math.degrees(tilt):.0f} deg > max_tilt "
                f"{math.degrees(p.max_tilt):.0f} deg"
            )
        if count:
            over = np.abs(slip) > p.slip_speed
            self._slip_time = np.where(over, self._slip_time + self.dt, 0.0)
            self._spin_time = self._spin_time + self.dt if abs(w) > p.spin_rate else 0.0
        if np.any(self._slip_time > p.slip_duration):
            return (
                f"wheels spinning in place: slip {np.max(np.abs(slip)):.2f} m/s > "
                f"slip_speed {p.slip_speed} m/s for over {p.slip_duration} s"
            )
        if self._spin_time > p.spin_duration:
            return (
                f"chassis spinning: yaw rate {abs(w):.1f} rad/s > spin_rate {p.spin_rate} "
                f"rad/s for over {p.spin_duration} s"
            )
        return None


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _yaw_free(quat: np.ndarray) -> np.ndarray:
    """The quaternion with its yaw removed (tilt only), ``(4,)`` ``[w, x, y, z]``."""
    q = np.asarray(quat, dtype=float)
    yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    inv_yaw = np.array([math.cos(yaw / 2), 0.0, 0.0, -math.sin(yaw / 2)])
    return _quat_mul(inv_yaw, q)


def build(
    params: Params, nominal: NominalModel, disturbance: Disturbance | None = None
) -> MujocoRoverPlant:
    """Build the rover plant for a double-integrator nominal model (``nx = 4, nu = 2``)."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be mujoco_rover.Params, got {type(params).__name__}")
    if nominal.nx != 4 or nominal.nu != 2:
        raise ValueError(
            f"the rover plant drives a 2D double integrator (nx = 4, nu = 2); nominal model "
            f"{nominal.name!r} has nx = {nominal.nx}, nu = {nominal.nu}"
        )
    return MujocoRoverPlant(params, disturbance)
