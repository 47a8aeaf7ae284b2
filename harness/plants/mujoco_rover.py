"""The MuJoCo differential-drive rover as the "real" plant of the double-integrator RHC.

Input path (every physics step ``dt``): the controller's ``u = p''`` desired ``(2,)`` m/s^2
-> the flat input map with the *measured* heading ``th``, forward speed ``v`` and yaw rate
``w`` and the *nominal* ``M``, ``J`` (``M_eff``, ``J_eff`` of the compiled model times the
mismatch factors) -> ``(F, tau)`` -> wheel torques ``tau_r = r/2 (F + tau/b)``,
``tau_l = r/2 (F - tau/b)`` -> motor command ``tau_wheel / gear`` clipped to the actuator
range -> MuJoCo (optional first-order lag, bearing losses, friction, contacts).

Measurement: the off-axis site's position and velocity, ``[p_x, v_x, p_y, v_y]`` (m, m/s),
read between ``mj_step1`` and ``mj_step2`` so that the state and the input computed from
it belong to the same instant (reading after ``mj_step`` is one step stale). The plant reads
it, the heading and the wheel velocities from frame sensors it adds to the scene
(:data:`_SENSORS`, evaluated inside ``mj_step1``), and runs each physics step on Python
floats; the failure checks run at every step.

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
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from harness.plants.base import (
    Disturbance,
    InputSchedule,
    PlantFailure,
    PlantSegment,
    sample_schedule,
)
from harness.plants.rover_model import (
    ROVER_NQ,
    RoverGeometry,
    build_scene,
    compile_scene,
    geometry_from,
    rover_constants,
    rover_index,
)
from rhc.flat import FlatParams, flat_input_to_wrench_scalar
from rhc.models import NominalModel

if TYPE_CHECKING:
    from dm_control import mjcf

HEADING_POLICIES = ("from_velocity", "given")
"""``from_velocity``: heading along the initial velocity, or toward the target when the
velocity is zero; ``given``: ``initial_heading``."""

_NAME = "rover"
_NODE_CHANNELS = ("qpos", "heading", "yaw_rate", "wheel_slip")  # (n+1)-row channels
_VEL_EPS = 1e-9  # m/s: below this the initial velocity counts as zero
_SENSORS = (
    # (name, sensor, objtype, element kind, element): each 3 values, world frame
    ("offaxis_pos", "framepos", "site", "site", "offaxis_point"),
    ("offaxis_linvel", "framelinvel", "site", "site", "offaxis_point"),
    ("offaxis_angvel", "frameangvel", "site", "site", "offaxis_point"),
    ("chassis_xaxis", "framexaxis", "xbody", "body", "chassis"),
    ("chassis_zaxis", "framezaxis", "xbody", "body", "chassis"),
    ("right_wheel_linvel", "framelinvel", "body", "body", "right_wheel"),
    ("left_wheel_linvel", "framelinvel", "body", "body", "left_wheel"),
)
"""What the plant reads every physics step, as MuJoCo frame sensors (computed inside
``mj_step1`` by the same ``mj_objectVelocity`` and copies of ``site_xpos`` / ``xmat`` that a
read from Python would use, so the values are identical, without a call per quantity).
Named ``"rover_<name>"``; ``"body"`` is the inertial frame (as ``mjOBJ_BODY``), ``"xbody"``
the body frame (``xmat``)."""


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
        constants: :class:`~harness.plants.rover_model.RoverConstants` of the compiled rover.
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
        _add_sensors(scene)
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
        self._heading_dir = np.zeros(2)  # [cos th, sin th] for the slip projection
        self._bind_views()
        self._time = 0.0
        self._fresh = False
        self._warnings = 0
        self._warn_seen = (b"", False)  # (counter bytes, their verdict): see _warned
        self._slip_time = [0.0, 0.0]  # s above slip_speed, (right, left)
        self._spin_time = 0.0
        self.failure: PlantFailure | None = None
        self._x = np.zeros(4)
        self.reset(np.zeros(4), np.random.default_rng(0))

    # -- reading the truth ------------------------------------------------------------

    def _bind_views(self) -> None:
        """Views into ``self.data`` used every physics step (MjData never reallocates)."""
        d, idx = self.data, self.index
        self._sensordata = d.sensordata
        adr = {name: int(self.model.sensor(_NAME + "_" + name).adr[0]) for name, *_ in _SENSORS}
        self._adr = adr
        w_r, w_l = adr["right_wheel_linvel"], adr["left_wheel_linvel"]
        self._wheel_lin = (d.sensordata[w_r : w_r + 2], d.sensordata[w_l : w_l + 2])
        self._qpos_rover = d.qpos[idx.qpos_adr : idx.qpos_adr + ROVER_NQ]  # (9,)
        self._qvel = d.qvel  # (nv,)
        self._ctrl = d.ctrl  # (nu,)
        self._qfrc_actuator = d.qfrc_actuator  # (nv,)

    def _read_scalars(self) -> tuple[float, float, float, float, float, float, float, float]:
        """``(p_x, v_x, p_y, v_y, th, v, w, c33)`` as floats from the step1-consistent data.

        ``c33`` is the z component of the chassis z axis (the cosine of its tilt).
        """
        sd, adr = self._sensordata.tolist(), self._adr
        px, py = sd[adr["offaxis_pos"]], sd[adr["offaxis_pos"] + 1]
        vx, vy = sd[adr["offaxis_linvel"]], sd[adr["offaxis_linvel"] + 1]
        w = sd[adr["offaxis_angvel"] + 2]
        th = math.atan2(sd[adr["chassis_xaxis"] + 1], sd[adr["chassis_xaxis"]])
        v = math.cos(th) * vx + math.sin(th) * vy
        return px, vx, py, vy, th, v, w, sd[adr["chassis_zaxis"] + 2]

    def _read(self) -> tuple[np.ndarray, float, float, float]:
        """``(x (4,), th, v, w)`` from the current (step1-consistent) data."""
        px, vx, py, vy, th, v, w, _ = self._read_scalars()
        return np.array([px, vx, py, vy]), th, v, w

    def _warning_count(self) -> int:
        return int(self._warn_numbers.sum())

    def _warned(self) -> bool:
        """True when MuJoCo's warning counters exceed those at reset.

        The verdict is memoised on the counters' bytes: unchanged counters (every step of a
        healthy run) cost one byte comparison instead of a reduction.
        """
        raw = self._warn_numbers.tobytes()
        seen, verdict = self._warn_seen
        if raw != seen:
            verdict = self._warning_count() > self._warnings
            self._warn_seen = (raw, verdict)
        return verdict

    def _warned_bytes(self) -> bytes:
        """Counter bytes for which :meth:`_warned` is known to be False (b"" if none): while
        the counters keep these bytes, no step needs to ask."""
        self._warned()
        raw, verdict = self._warn_seen
        return b"" if verdict else raw

    def _warning_cause(self) -> str:
        names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(self._warn_numbers)]
        return "MuJoCo warning " + ", ".join(names) + " (MuJoCo reset or zeroed part of its state)"

    def _wheel_slip(self, th: float) -> np.ndarray:
        """Rim speed minus wheel-centre forward speed ``(2,)`` m/s, (right, left)."""
        return np.array(self._wheel_slip_scalars(th))

    def _wheel_slip_scalars(self, th: float) -> tuple[float, float]:
        e, (lin_r, lin_l) = self._heading_dir, self._wheel_lin
        e[0] = math.cos(th)
        e[1] = math.sin(th)
        r = self.constants.wheel_radius
        dof_r, dof_l = self.index.wheel_dofs
        qvel = self._qvel
        # the projection stays a numpy dot (BLAS rounding), as every slip value ever logged
        return float(qvel[dof_r] * r - e.dot(lin_r)), float(qvel[dof_l] * r - e.dot(lin_l))

    def _wheel_torques(self, force: float, torque: float) -> np.ndarray:
        r, b = self.constants.wheel_radius, self.constants.half_track
        return np.array([0.5 * r * (force + torque / b), 0.5 * r * (force - torque / b)])

    def _set_ctrl(self, wheel_torque: np.ndarray) -> None:
        self._set_ctrl_scalars(float(wheel_torque[0]), float(wheel_torque[1]))

    def _set_ctrl_scalars(self, torque_r: float, torque_l: float) -> None:
        """Motor commands ``tau_wheel / gear`` clipped to the actuator range (NaN passes)."""
        lim, gear = self._ctrl_lim, self._gear_nominal
        act_r, act_l = self.index.actuators
        c = torque_r / gear
        self._ctrl[act_r] = lim if c > lim else -lim if c < -lim else c
        c = torque_l / gear
        self._ctrl[act_l] = lim if c > lim else -lim if c < -lim else c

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
        self._slip_time = [0.0, 0.0]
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
        self._warn_seen = (b"", False)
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
        """Run ``n_steps`` physics steps applying ``schedule(tau)`` (held over each step).

        A schedule with ``sample`` (:class:`~harness.plants.base.SampledSchedule`) is sampled
        at all step times ``i * dt`` in one call before the first step; a plain callable is
        called at each step.

        Every step works on Python floats and preallocated views of the MuJoCo data (the
        per-step cost is a few microseconds besides ``mj_step1`` / ``mj_step2``); every
        failure condition is checked at the step it occurs.
        """
        if not (isinstance(n_steps, int | np.integer) and n_steps >= 1):
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        n = int(n_steps)
        d, m, idx = self.data, self.model, self.index
        p, dt = self.params, self.dt
        # per-step rows collected as tuples of floats, stacked once after the loop
        t: list[float] = []
        xs: list[tuple[float, float, float, float]] = []
        us: list[tuple[float, float]] = []
        qpos: list[list[float]] = []
        heading: list[float] = []
        yaw_rate: list[float] = []
        torque: list[tuple[float, float]] = []
        slip: list[tuple[float, float]] = []
        fext = np.zeros((n, 2))
        dof_r, dof_l = idx.wheel_dofs
        chassis, site = idx.chassis_body, idx.offaxis_site
        m_eff = self.constants.m_eff
        mass, inertia, la = self.flat.mass, self.flat.inertia, self.flat.la
        radius = self.constants.wheel_radius
        half_r, half_track = 0.5 * radius, self.constants.half_track
        qvel, qpos_rover, qfrc = self._qvel, self._qpos_rover, self._qfrc_actuator
        sensordata, adr = self._sensordata, self._adr
        a_pos, a_vel, a_ang = adr["offaxis_pos"], adr["offaxis_linvel"], adr["offaxis_angvel"]
        a_xax, a_zax = adr["chassis_xaxis"], adr["chassis_zaxis"]
        e, (lin_r, lin_l) = self._heading_dir, self._wheel_lin
        max_tilt, spin_rate, spin_duration = p.max_tilt, p.spin_rate, p.spin_duration
        slip_speed, slip_duration = p.slip_speed, p.slip_duration
        disturbance = self.disturbance
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        ctrl, (act_r, act_l) = self._ctrl, idx.actuators
        lim, gear = self._ctrl_lim, self._gear_nominal
        warn_numbers = self._warn_numbers
        warn_bytes = self._warned_bytes()
        cos, sin, atan2, acos, isfinite = math.cos, math.sin, math.atan2, math.acos, math.isfinite
        t0 = self._time
        failure = self.failure
        # an open-loop schedule with ``sample`` is evaluated for the whole segment at once
        u_all = sample_schedule(schedule, n, dt, 2)
        sampled = None if u_all is None else u_all.tolist()
        last = -1  # index of the last good state
        for i in range(n + 1):
            if not self._fresh:
                step1(m, d)
                self._fresh = True
            ti = t0 + i * dt
            if warn_numbers.tobytes() != warn_bytes and self._warned():  # as _warned, inlined
                failure = PlantFailure(ti, self._warning_cause())
                break
            # the measurement, as in _read_scalars
            sd = sensordata.tolist()
            px, py, vx, vy = sd[a_pos], sd[a_pos + 1], sd[a_vel], sd[a_vel + 1]
            w, tilt_cos = sd[a_ang + 2], sd[a_zax + 2]
            th = atan2(sd[a_xax + 1], sd[a_xax])
            c, s = cos(th), sin(th)
            v = c * vx + s * vy
            qv = qvel.tolist()
            # a finite sum has finite terms; only a non-finite sum needs the elementwise test
            if not isfinite(sum(qv, px + vx + py + vy)) and not (
                all(map(isfinite, (px, vx, py, vy))) and all(map(isfinite, qv))
            ):
                failure = PlantFailure(ti, "non-finite rover state")
                break
            t.append(ti)
            xs.append((px, vx, py, vy))
            heading.append(th)
            yaw_rate.append(w)
            qpos.append(qpos_rover.tolist())
            # wheel slip, as in _wheel_slip_scalars (the projection a numpy dot, BLAS rounding)
            e[0] = c
            e[1] = s
            slip_r = float(qv[dof_r] * radius - e.dot(lin_r))
            slip_l = float(qv[dof_l] * radius - e.dot(lin_l))
            slip.append((slip_r, slip_l))
            last = i
            if failure is not None:  # a failure carried over from reset
                break
            # physical failures: flip, wheels spinning in place, chassis spinning
            tilt = acos(max(-1.0, min(1.0, tilt_cos)))
            if tilt > max_tilt:
                failure = PlantFailure(ti, _flip_cause(tilt, max_tilt))
                break
            st_r, st_l = self._slip_time
            if i > 0:
                st_r = st_r + dt if abs(slip_r) > slip_speed else 0.0
                st_l = st_l + dt if abs(slip_l) > slip_speed else 0.0
                self._slip_time = [st_r, st_l]
                self._spin_time = self._spin_time + dt if abs(w) > spin_rate else 0.0
            if st_r > slip_duration or st_l > slip_duration:
                failure = PlantFailure(ti, _slip_cause(max(abs(slip_r), abs(slip_l)), p))
                break
            if self._spin_time > spin_duration:
                failure = PlantFailure(ti, _spin_cause(w, p))
                break
            if i == n:
                break
            if sampled is None:
                u = schedule(i * dt)
                if not (type(u) is np.ndarray and u.dtype == np.float64 and u.shape == (2,)):
                    u = np.asarray(u, dtype=float).reshape(2)
                u1, u2 = u.tolist()
            else:
                u1, u2 = sampled[i]
            us.append((u1, u2))
            force, tq = flat_input_to_wrench_scalar(u1, u2, th, v, w, mass, inertia, la)
            # motor commands as in _set_ctrl_scalars: tau_wheel / gear, clipped (NaN passes)
            c = half_r * (force + tq / half_track) / gear
            ctrl[act_r] = lim if c > lim else -lim if c < -lim else c
            c = half_r * (force - tq / half_track) / gear
            ctrl[act_l] = lim if c > lim else -lim if c < -lim else c
            if disturbance is not None:
                if sampled is not None:
                    u = np.array([u1, u2])
                x = np.array([px, vx, py, vy])
                g = np.asarray(disturbance(ti, x, u), dtype=float).reshape(4)
                f = np.array([m_eff * g[1], m_eff * g[3], 0.0])
                arm = d.site_xpos[site] - d.xipos[chassis]
                d.xfrc_applied[chassis, :3] = f
                d.xfrc_applied[chassis, 3:] = np.cross(arm, f)
                fext[i] = f[:2]
            step2(m, d)
            self._fresh = False
            qf = qfrc.tolist()
            torque.append((qf[dof_r], qf[dof_l]))
        k = last + 1  # number of good states
        nu = max(k - 1, 0)
        t_arr = np.array(t[:k], dtype=float)
        x_arr = np.array(xs[:k], dtype=float).reshape(k, 4)
        self._time = t0 + max(last, 0) * dt
        if failure is not None:
            self.failure = failure
            self._x = x_arr[last] if last >= 0 else self._x
        u_arr = np.array(us[:nu], dtype=float).reshape(nu, 2)
        vel = x_arr[:, [1, 3]]
        accel = np.diff(vel, axis=0) / dt
        extra = {
            "accel": accel,
            "g": accel - u_arr,
            "qpos": np.array(qpos[:k], dtype=float).reshape(k, ROVER_NQ),
            "heading": np.array(heading[:k], dtype=float),
            "yaw_rate": np.array(yaw_rate[:k], dtype=float),
            "wheel_torque": np.array(torque[:nu], dtype=float).reshape(nu, 2),
            "wheel_slip": np.array(slip[:k], dtype=float).reshape(k, 2),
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
        self._x = x_arr[last].copy()
        return PlantSegment(t=t_arr, x=x_arr, u=u_arr, extra=extra, failure=failure)


def _add_sensors(scene: mjcf.RootElement) -> None:
    """Add the :data:`_SENSORS` of rover ``_NAME`` to ``scene`` (they do not act on the
    dynamics)."""
    for name, kind, objtype, element, target in _SENSORS:
        obj = scene.find(element, f"{_NAME}/{target}")
        if obj is None:
            raise ValueError(f"the rover model has no {element} named {target!r}")
        scene.sensor.add(kind, name=f"{_NAME}_{name}", objtype=objtype, objname=obj)


def _flip_cause(tilt: float, max_tilt: float) -> str:
    return (
        f"chassis flipped: tilt {math.degrees(tilt):.0f} deg > max_tilt "
        f"{math.degrees(max_tilt):.0f} deg"
    )


def _slip_cause(slip: float, p: Params) -> str:
    return (
        f"wheels spinning in place: slip {slip:.2f} m/s > "
        f"slip_speed {p.slip_speed} m/s for over {p.slip_duration} s"
    )


def _spin_cause(w: float, p: Params) -> str:
    return (
        f"chassis spinning: yaw rate {abs(w):.1f} rad/s > spin_rate {p.spin_rate} "
        f"rad/s for over {p.spin_duration} s"
    )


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
