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
it, the heading, the wheel velocities and the applied wheel torques from sensors it adds to
the scene (:data:`_SENSORS`, evaluated inside ``mj_step1`` / ``mj_step2``).

Stepping (:meth:`MujocoRoverPlant._run_steps`, the one loop of this plant and of
:mod:`harness.plants.mujoco_unicycle`): a physics step does on Python floats only what the
next input needs (the heading, the input map, the motor commands) and copies the state's
sensor and ``qpos`` rows into the segment's arrays; the logged channels are computed from
those rows once per segment. The failure checks (MuJoCo's warnings, a non-finite state, the
flip, slip and spin rules) apply to every state: run per state as the loop goes, or, for a
segment whose inputs are sampled up front, on the whole segment afterwards, with the
segment run again checked state by state from its start when a failure cannot be ruled out
(:meth:`MujocoRoverPlant._steps`); both give the same segment, failure and MuJoCo data.

Structure (dm_control's ``Physics`` / ``Task`` split): :class:`RoverPhysics` owns MuJoCo --
the model, the data, the sensor addresses and the one home of each read and write of a
step (:meth:`~RoverPhysics.sense`, :meth:`~RoverPhysics.warned`,
:meth:`~RoverPhysics.step`, :meth:`~RoverPhysics.push`; the stepping loop inlines the
step's clip and calls for speed); :class:`MujocoRoverPlant` is the task: the input map, the
failure rules (``_FailureRules``) and the log.

Per-step channels in :attr:`PlantSegment.extra`:

| key              | shape        | unit    | meaning                                             |
|------------------|--------------|---------|-----------------------------------------------------|
| ``accel``        | (n, 2)       | m/s^2   | measured ``p''``: finite difference of the measured |
|                  |              |         | off-axis velocities over each step                  |
| ``g``            | (n, 2)       | m/s^2   | ``accel - u``: the model mismatch                   |
| ``qpos``         | (n+1, 9)     | m, -, rad | rover pose for replay (``RoverReplayScene``)      |
| ``heading``      | (n+1,)       | rad     | chassis heading ``th``                              |
| ``yaw_rate``     | (n+1,)       | rad/s   | world yaw rate ``w``                                |
| ``wheel_torque`` | (n, 2)       | N m     | applied joint torques (right, left)                 |
| ``wheel_slip``   | (n+1, 2)     | m/s     | rim speed minus wheel-centre forward speed          |
| ``external_force`` | (n, 2)     | N       | disturbance force applied at the off-axis point     |
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import acos, atan2, cos, isfinite, sin
from typing import TYPE_CHECKING, NamedTuple

import mujoco
import numpy as np

from harness.plants.base import (
    Disturbance,
    InputSchedule,
    PlantFailure,
    PlantSegment,
    check_n_steps,
    input_at,
    sample_schedule,
    stopped_segment,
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
from rhc.flat import FlatParams
from rhc.models import NominalModel

if TYPE_CHECKING:
    from dm_control import mjcf

MEASUREMENTS = ("offaxis_point", "unicycle")
"""What the plant measures and takes as input, ``Params.measurement``."""
HEADING_POLICIES = ("from_velocity", "given")
"""``from_velocity``: heading along the initial velocity, or toward the target when the
velocity is zero; ``given``: ``initial_heading``."""

_NAME = "rover"
_NODE_CHANNELS = ("qpos", "heading", "yaw_rate", "wheel_slip")  # (n+1)-row channels
_VEL_EPS = 1e-9  # m/s: below this the initial velocity counts as zero
_SENSORS = (
    # (name, sensor, objtype, element kind, element): frame sensors 3 values in the world
    # frame, joint sensors (objtype None) 1 value
    ("offaxis_pos", "framepos", "site", "site", "offaxis_point"),
    ("offaxis_linvel", "framelinvel", "site", "site", "offaxis_point"),
    ("offaxis_angvel", "frameangvel", "site", "site", "offaxis_point"),
    ("chassis_xaxis", "framexaxis", "xbody", "body", "chassis"),
    ("chassis_zaxis", "framezaxis", "xbody", "body", "chassis"),
    ("right_wheel_linvel", "framelinvel", "body", "body", "right_wheel"),
    ("left_wheel_linvel", "framelinvel", "body", "body", "left_wheel"),
    ("right_wheel_rate", "jointvel", None, "joint", "right_wheel"),
    ("left_wheel_rate", "jointvel", None, "joint", "left_wheel"),
    ("right_wheel_torque", "jointactuatorfrc", None, "joint", "right_wheel"),
    ("left_wheel_torque", "jointactuatorfrc", None, "joint", "left_wheel"),
)
"""What the plant reads every physics step, as MuJoCo sensors (computed inside ``mj_step1``
by the same ``mj_objectVelocity`` and copies of ``site_xpos`` / ``xmat`` / ``qvel`` that a
read from Python would use, so the values are identical, without a call per quantity).
Named ``"rover_<name>"``; ``"body"`` is the inertial frame (as ``mjOBJ_BODY``), ``"xbody"``
the body frame (``xmat``). The wheel torques (``qfrc_actuator`` of the wheel joints) are
acceleration-stage sensors: ``mj_step2`` writes them and the next ``mj_step1`` leaves them,
so a state's row holds the torques of the step that led to it."""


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
    measurement: str = "offaxis_point"
    """One of :data:`MEASUREMENTS`: ``"offaxis_point"`` (this module: flat input, state
    ``[p_x, v_x, p_y, v_y]``) or ``"unicycle"`` (:mod:`harness.plants.mujoco_unicycle`: input
    ``[F, tau]``, state ``[x, y, th, v, w]``, for the ``dynamic_unicycle`` nominal model)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.measurement not in MEASUREMENTS:
            raise ValueError(
                f"Params.measurement must be one of {MEASUREMENTS}, got {self.measurement!r}"
            )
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


Reading = tuple[float, float, float, float, float, float, float, float, float, float, bool]
"""One physics step's reading, :meth:`RoverPhysics.sense`: ``(p_x, v_x, p_y, v_y, th, v, w,
c33, slip_r, slip_l, finite)`` -- the off-axis point (m, m/s), heading (rad), forward speed
(m/s), world yaw rate (rad/s), the z component of the chassis z axis (cosine of the tilt),
wheel slip (right, left; m/s) and whether the point and every ``qvel`` entry are finite."""

_STEP_CHANNELS = {"accel": (2,), "g": (2,), "wheel_torque": (2,), "external_force": (2,)}
"""The (n)-row channels of a segment and the shape of one row."""


class RoverSteps(NamedTuple):
    """The raw rows of one :meth:`MujocoRoverPlant.advance` (``k`` states, ``k - 1`` steps;
    ``k = 0`` when its first state already failed): what both rover plants build their
    channels from."""

    t: np.ndarray
    """``(k,)`` state times in s."""
    sensordata: np.ndarray
    """``(k, nsensordata)`` MuJoCo ``sensordata`` of each state (the :data:`_SENSORS`)."""
    qpos: np.ndarray
    """``(k, 9)`` the rover's ``qpos`` of each state."""
    trig: np.ndarray
    """``(k, 3)`` heading ``th`` (rad), ``cos th``, ``sin th`` of each state."""
    u: np.ndarray
    """``(k - 1, 2)`` the input held over each step."""
    wheel_torque: np.ndarray
    """``(k - 1, 2)`` joint torques (right, left) in N m applied in each step."""
    external_force: np.ndarray
    """``(k - 1, 2)`` disturbance force in N at the off-axis point in each step."""
    wheel_slip: np.ndarray
    """``(k, 2)`` wheel slip (right, left) in m/s of each state."""
    failure: PlantFailure | None
    """The failure that ended the steps, or None."""


class SteppedPhysics:
    """Stepping a MuJoCo ``model`` / ``data`` pair with the one-``mj_step1``-per-state rule.

    ``fresh`` is True while ``data`` holds ``mj_step1`` of the current state (sensor reads
    belong to it); every method that moves the state clears it. Subclasses set ``model``,
    ``data`` and ``fresh = False`` in their constructor.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    fresh: bool

    def reset_data(self) -> None:
        """``mj_resetData``: the model's reference configuration, time 0, no warnings."""
        mujoco.mj_resetData(self.model, self.data)
        self.fresh = False

    def settle(self, n: int) -> None:
        """``n`` whole ``mj_step`` calls with the present controls (no reads in between)."""
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)
        self.fresh = False

    def step1(self) -> None:
        """``mj_step1`` of the current state, unless already done (:attr:`fresh`)."""
        if not self.fresh:
            mujoco.mj_step1(self.model, self.data)
            self.fresh = True


class RoverPhysics(SteppedPhysics):
    """The MuJoCo side of the rover plant: the compiled one-rover scene, its data, the sensor
    addresses, and every read from and write to them in a physics step.

    It knows nothing of the controller: the input map, the failure rules and the logging
    belong to :class:`MujocoRoverPlant` (the split of dm_control's ``Physics`` and ``Task``).
    Everything read per step comes from views bound once (``MjData`` never reallocates).

    Attributes:
        model, data: The raw MuJoCo model and data (one rover named ``"rover"``).
        index: :class:`~harness.plants.rover_model.RoverIndex` of the rover.
        constants: :class:`~harness.plants.rover_model.RoverConstants` of the compiled rover.
        qpos_rover: View of the rover's 9 ``qpos`` entries (m, unit quaternion, rad).
        fresh: True while ``data`` holds ``mj_step1`` of the current state, so that
            :meth:`sense` reads belong to it; set by :meth:`step1` and :meth:`step`, cleared
            by :meth:`settle`, :meth:`place` and :meth:`reset_data`
            (whoever steps ``data`` directly must clear it).
    """

    def __init__(self, params: Params) -> None:
        scene = build_scene(
            [params.geometry()],
            names=[_NAME],
            target=params.target,
            dt=params.dt,
            arena_half_size=params.arena_half_size,
        )
        _add_sensors(scene)
        self.model = compile_scene(scene)
        self.data = d = mujoco.MjData(self.model)
        self.index = idx = rover_index(self.model, _NAME)
        self.constants = rover_constants(self.model, _NAME)
        self.fresh = False
        adr = {name: int(self.model.sensor(_NAME + "_" + name).adr[0]) for name, *_ in _SENSORS}
        self._a_pos, self._a_vel = adr["offaxis_pos"], adr["offaxis_linvel"]
        self._a_ang, self._a_xax = adr["offaxis_angvel"], adr["chassis_xaxis"]
        self._a_zax = adr["chassis_zaxis"]
        w_r, w_l = adr["right_wheel_linvel"], adr["left_wheel_linvel"]
        self._w_r, self._w_l = w_r, w_l
        self.state_columns = [self._a_pos, self._a_vel, self._a_pos + 1, self._a_vel + 1]
        self.tilt_column, self.yaw_column = self._a_zax + 2, self._a_ang + 2
        self.rate_columns = [adr["right_wheel_rate"], adr["left_wheel_rate"]]
        self.torque_columns = [adr["right_wheel_torque"], adr["left_wheel_torque"]]
        self._sensordata = d.sensordata
        self._lin_r, self._lin_l = d.sensordata[w_r : w_r + 2], d.sensordata[w_l : w_l + 2]
        self.qpos_rover = d.qpos[idx.qpos_adr : idx.qpos_adr + ROVER_NQ]  # (9,)
        self._qvel, self._ctrl, self._qfrc = d.qvel, d.ctrl, d.qfrc_actuator
        self._dof_r, self._dof_l = idx.wheel_dofs
        self._act_r, self._act_l = idx.actuators
        self._radius = self.constants.wheel_radius
        self._ctrl_lim = params.torque_limit / params.gear  # actuator range (motor units)
        self._heading_dir = np.zeros(2)  # [cos th, sin th] for the slip projection
        self._warn_numbers = d.warning.number  # a live view of the counters
        self._warn_baseline = 0
        self._warn_ok = b""  # counter bytes known not to exceed the baseline: see warned

    # -- stepping ---------------------------------------------------------------------

    def step(self, cmd_r: float, cmd_l: float) -> tuple[float, float]:
        """One physics step from a :meth:`step1` state with the motor commands (right,
        left; N m at the motor) clipped to the actuator range (NaN passes: MuJoCo then
        warns): ``mj_step2``, then ``mj_step1`` of the new state (its reading point).

        Returns:
            The joint torques (right, left) in N m the step applied.
        """
        lim, ctrl = self._ctrl_lim, self._ctrl
        ctrl[self._act_r] = lim if cmd_r > lim else -lim if cmd_r < -lim else cmd_r
        ctrl[self._act_l] = lim if cmd_l > lim else -lim if cmd_l < -lim else cmd_l
        m, d = self.model, self.data
        mujoco.mj_step2(m, d)
        qf = self._qfrc.tolist()
        mujoco.mj_step1(m, d)
        self.fresh = True
        return qf[self._dof_r], qf[self._dof_l]

    # -- reading ----------------------------------------------------------------------

    def sense(self) -> Reading:
        """The :data:`Reading` of the current state from the step1-consistent data."""
        return self.reading(self._sensordata.tolist(), self._qvel.tolist())

    def reading(self, sd: list[float], qv: list[float]) -> Reading:
        """The :data:`Reading` of the state whose ``sensordata`` and ``qvel`` are ``sd`` and
        ``qv`` (as lists).

        The slip projection stays a numpy dot (BLAS rounding), as in every slip value
        ever logged (:meth:`wheel_slip` is the same on many states); a finite sum has
        finite terms, so only a non-finite sum needs the elementwise test.
        """
        a_pos, a_vel, a_xax = self._a_pos, self._a_vel, self._a_xax
        px, py, vx, vy = sd[a_pos], sd[a_pos + 1], sd[a_vel], sd[a_vel + 1]
        th = atan2(sd[a_xax + 1], sd[a_xax])
        c, s = cos(th), sin(th)
        e, r = self._heading_dir, self._radius
        e[0] = c
        e[1] = s
        finite = isfinite(sum(qv, px + vx + py + vy)) or (
            all(map(isfinite, (px, vx, py, vy))) and all(map(isfinite, qv))
        )
        return (
            px,
            vx,
            py,
            vy,
            th,
            c * vx + s * vy,
            sd[self._a_ang + 2],
            sd[self._a_zax + 2],
            float(qv[self._dof_r] * r - e.dot(self._lin_r)),
            float(qv[self._dof_l] * r - e.dot(self._lin_l)),
            finite,
        )

    def wheel_slip(self, sd: np.ndarray, trig: np.ndarray) -> np.ndarray:
        """Wheel slip (right, left) in m/s, ``(k, 2)``, of ``k`` states given by their
        ``sensordata`` ``(k, nsensordata)`` and ``trig`` ``(k, 3)`` (``th``, ``cos th``,
        ``sin th``): the rows :meth:`reading` gives one by one, bit for bit (the wheel rates
        are ``qvel``'s copies; the projection is a stacked matmul of 2-vectors, the same BLAS
        dot per row)."""
        e = trig[:, None, 1:3]  # (k, 1, 2)
        out = sd[:, self.rate_columns] * self._radius
        out[:, 0] -= (e @ sd[:, self._w_r : self._w_r + 2, None])[:, 0, 0]
        out[:, 1] -= (e @ sd[:, self._w_l : self._w_l + 2, None])[:, 0, 0]
        return out

    def warning_bytes(self) -> bytes:
        """MuJoCo's warning counters as bytes (a change shows that a warning was raised)."""
        return self._warn_numbers.tobytes()

    def warning_count(self) -> int:
        """Sum of MuJoCo's warning counters."""
        return int(self._warn_numbers.sum())

    def mark_warnings(self) -> None:
        """Take the present counters as the baseline of :meth:`warned`."""
        self._warn_baseline = self.warning_count()
        self._warn_ok = b""

    def warned(self) -> bool:
        """True when MuJoCo's warning counters exceed the :meth:`mark_warnings` baseline.

        Counters whose bytes were already found below it (every step of a healthy run)
        cost one byte comparison instead of a reduction.
        """
        raw = self._warn_numbers.tobytes()
        if raw == self._warn_ok:
            return False
        if self.warning_count() > self._warn_baseline:
            return True
        self._warn_ok = raw
        return False

    def warning_cause(self) -> str:
        """The warnings raised so far, as a failure cause."""
        names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(self._warn_numbers)]
        return "MuJoCo warning " + ", ".join(names) + " (MuJoCo reset or zeroed part of its state)"

    # -- writing ----------------------------------------------------------------------

    def zero_controls(self) -> None:
        """Motor commands and actuator states (lag) to zero."""
        d = self.data
        if d.act.size:
            d.act[:] = 0.0
        d.ctrl[:] = 0.0

    def push(self, fx: float, fy: float) -> None:
        """Apply the horizontal force ``(fx, fy)`` N at the off-axis point for the next step
        (a force and its moment on the chassis)."""
        d, idx = self.data, self.index
        chassis = idx.chassis_body
        f = np.array([fx, fy, 0.0])
        arm = d.site_xpos[idx.offaxis_site] - d.xipos[chassis]
        d.xfrc_applied[chassis, :3] = f
        d.xfrc_applied[chassis, 3:] = np.cross(arm, f)

    def place(
        self, axle_xy: np.ndarray, th: float, v: float, w: float, settled: np.ndarray | None = None
    ) -> None:
        """Set the planar pose (axle midpoint ``(2,)`` m, heading ``th`` rad) and a
        no-side-slip velocity (forward ``v`` m/s, yaw rate ``w`` rad/s).

        With ``settled`` (a rover ``qpos[2:7]``: height and orientation of a pose that rested
        on its wheels) the height and tilt are kept, rotated to the heading ``th``.
        """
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
        if settled is not None:
            d.qpos[q + 2] = settled[0]
            d.qpos[q + 3 : q + 7] = _quat_mul(
                np.array([math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)]), _yaw_free(settled[1:])
            )
        self.fresh = False


class _FailureRules:
    """The rover's physical failure rules (flip, wheels spinning in place, chassis spin)
    with the timers of the last two."""

    def __init__(self, params: Params) -> None:
        self.params = params
        self._dt, self._max_tilt = params.dt, params.max_tilt
        self._slip_speed, self._slip_duration = params.slip_speed, params.slip_duration
        self._spin_rate, self._spin_duration = params.spin_rate, params.spin_duration
        # tilt cosines at or above this are surely no flip (1e-9 clear of cos(max_tilt), far
        # beyond the rounding of acos); no cosine is a flip when max_tilt >= pi
        self._tilt_clear = (
            math.cos(params.max_tilt) + 1e-9 if params.max_tilt < math.pi else -math.inf
        )
        self.reset()

    def reset(self) -> None:
        """Timers to zero (a new run)."""
        self.slip_time = (0.0, 0.0)  # s above slip_speed, (right, left)
        self.spin_time = 0.0  # s above spin_rate

    def check(
        self, t: float, elapsed: bool, tilt_cos: float, slip_r: float, slip_l: float, w: float
    ) -> PlantFailure | None:
        """The failure at the state read at time ``t`` s, or None.

        Args:
            t: Time of the state in s.
            elapsed: Whether one physics step passed since the last check (the timers count
                it); False for a segment's first state, which ended the previous segment.
            tilt_cos, slip_r, slip_l, w: From the state's :data:`Reading`.
        """
        tilt = acos(max(-1.0, min(1.0, tilt_cos)))
        if tilt > self._max_tilt:
            return PlantFailure(t, _flip_cause(tilt, self._max_tilt))
        st_r, st_l = self.slip_time
        if elapsed:
            dt, slip_speed = self._dt, self._slip_speed
            st_r = st_r + dt if abs(slip_r) > slip_speed else 0.0
            st_l = st_l + dt if abs(slip_l) > slip_speed else 0.0
            self.slip_time = (st_r, st_l)
            self.spin_time = self.spin_time + dt if abs(w) > self._spin_rate else 0.0
        if st_r > self._slip_duration or st_l > self._slip_duration:
            return PlantFailure(t, _slip_cause(max(abs(slip_r), abs(slip_l)), self.params))
        if self.spin_time > self._spin_duration:
            return PlantFailure(t, _spin_cause(w, self.params))
        return None

    def clear(self, tilt_cos: np.ndarray, slip: np.ndarray, w: np.ndarray) -> bool:
        """Whether :meth:`check` finds no failure at any of ``k`` consecutive states (the
        first one ended the previous segment, so its step is counted already); if so, the
        timers advance over them exactly as :meth:`check` state by state would leave them.

        False means "maybe" (the timers then stay as they were): a tilt cosine within 1e-9
        of ``cos(max_tilt)`` or a non-finite value counts as a possible flip.

        Args:
            tilt_cos: ``(k,)`` cosines of the chassis tilt.
            slip: ``(k, 2)`` wheel slip (right, left) in m/s.
            w: ``(k,)`` world yaw rates in rad/s.
        """
        if not tilt_cos.min() >= self._tilt_clear:  # (a NaN compares False: maybe)
            return False
        (st_r, st_l), st_w = self.slip_time, self.spin_time
        if max(st_r, st_l) > self._slip_duration or st_w > self._spin_duration:
            return False
        if len(w) == 1:  # no step: the timers stay
            return True
        slip_abs, w_abs = np.abs(slip[1:]), np.abs(w[1:])
        if slip_abs.max() <= self._slip_speed:  # no wheel above the threshold (nor a NaN)
            slip_time = (0.0, 0.0)
        else:
            st_r = self._advance_timer(slip_abs[:, 0], st_r, self._slip_speed, self._slip_duration)
            st_l = self._advance_timer(slip_abs[:, 1], st_l, self._slip_speed, self._slip_duration)
            if st_r is None or st_l is None:
                return False
            slip_time = (st_r, st_l)
        if w_abs.max() <= self._spin_rate:
            spin_time = 0.0
        else:
            spin_time = self._advance_timer(w_abs, st_w, self._spin_rate, self._spin_duration)
            if spin_time is None:
                return False
        self.slip_time, self.spin_time = slip_time, spin_time
        return True

    def _advance_timer(
        self, values: np.ndarray, start: float, threshold: float, duration: float
    ) -> float | None:
        """The timer after the steps to states with ``values`` ``(m,)`` (absolute slip or
        yaw rate), from ``start`` s, added up as :meth:`check` adds it; None when it exceeds
        ``duration`` on the way."""
        dt, timer = self._dt, start
        for value in values.tolist():
            timer = timer + dt if value > threshold else 0.0
            if timer > duration:
                return None
        return timer


class MujocoRoverPlant:
    """A MuJoCo diff-drive rover behind the :class:`~harness.plants.base.Plant` protocol.

    The plant is the task side of the rover: the input map (flat map with the nominal
    ``M``, ``J``, the wheel split, the nominal gear), the failure rules and the per-step
    log; :attr:`physics` owns MuJoCo.

    Attributes:
        dt: Physics step in s.
        nx, nu: 4 and 2 (the double integrator's dimensions).
        params: The parameters it was built with.
        physics: The :class:`RoverPhysics` (MuJoCo model, data, reads and writes).
        model, data, index, constants: Those of :attr:`physics`.
        flat: The nominal flat-map parameters (``M``, ``J`` with the mismatch factors).
        failure: The failure that stopped the plant, or None.
    """

    nx = 4
    nu = 2
    flat_input = True
    """The input is the flat ``u = p''`` mapped with the measured state (False: the input is
    the wrench ``(F, tau)`` itself, :mod:`harness.plants.mujoco_unicycle`)."""
    fast_path = True
    """Run a segment's steps unchecked and check them afterwards, re-running them checked
    when in doubt (see :meth:`_steps`); False runs every step checked (the reference)."""

    def __init__(self, params: Params, disturbance: Disturbance | None = None) -> None:
        self.params = params
        self.dt = float(params.dt)
        self.disturbance = disturbance
        self.physics = RoverPhysics(params)
        self.model, self.data = self.physics.model, self.physics.data
        self._spare = mujoco.MjData(self.model)  # a segment's start, for a checked re-run
        self.index, self.constants = self.physics.index, self.physics.constants
        c = self.constants
        self.flat = FlatParams(
            mass=params.mass_factor * c.m_eff,
            inertia=params.inertia_factor * c.j_eff,
            la=c.la,
        )
        self._half_r, self._half_track = 0.5 * c.wheel_radius, c.half_track
        self._gear_nominal = params.gear * params.nominal_gear_factor
        self._rules = _FailureRules(params)
        self._time = 0.0
        self.failure: PlantFailure | None = None
        self._x = np.zeros(4)
        self.reset(np.zeros(4), np.random.default_rng(0))

    # -- the input map ----------------------------------------------------------------

    def _motor_commands(self, force: float, torque: float) -> tuple[float, float]:
        """Wrench ``(F, tau)`` (N, N m) -> wheel torques ``r/2 (F +- tau/b)`` -> motor
        commands ``tau_wheel / gear`` with the nominal gear (right, left)."""
        half_r, b, gear = self._half_r, self._half_track, self._gear_nominal
        return half_r * (force + torque / b) / gear, half_r * (force - torque / b) / gear

    # -- Plant protocol ---------------------------------------------------------------

    @property
    def time(self) -> float:
        """Current simulated time in s."""
        return self._time

    @property
    def heading(self) -> float:
        """Current chassis heading in rad (internal state the double integrator lacks)."""
        return self._read()[1]

    def measure(self) -> np.ndarray:
        """Off-axis point ``[p_x, v_x, p_y, v_y]`` (m, m/s), shape ``(4,)``; after a failure
        the last good state."""
        if self.failure is not None:
            return self._x.copy()
        return self._read()[0]

    def _read(self) -> tuple[np.ndarray, float, float, float]:
        """``(x (4,), th, v, w)`` of the current state (runs ``mj_step1`` if needed)."""
        self.physics.step1()
        px, vx, py, vy, th, v, w, *_ = self.physics.sense()
        return np.array([px, vx, py, vy]), th, v, w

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
        p, la, physics = self.params, self.constants.la, self.physics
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
        physics.reset_data()
        axle = np.array([x0[0] - la * math.cos(th_goal), x0[2] - la * math.sin(th_goal)])
        physics.place(axle, th, 0.0, 0.0)
        physics.settle(int(round(p.settle_time / self.dt)))
        self.failure = None
        if p.align_time > 0:
            self._align(th_goal)
        else:
            s = np.array([x0[0], x0[1], x0[2], x0[3]])
            v = math.cos(th) * s[1] + math.sin(th) * s[3]
            w = (-math.sin(th) * s[1] + math.cos(th) * s[3]) / la
            axle = np.array([x0[0] - la * math.cos(th), x0[2] - la * math.sin(th)])
            physics.place(axle, th, v, w, settled=np.array(physics.qpos_rover[2:7]))
            physics.zero_controls()
        self.data.time = 0.0
        physics.fresh = False
        self._time = 0.0
        self._rules.reset()
        physics.step1()
        px, vx, py, vy, th, _, w, _, slip_r, slip_l, _ = physics.sense()
        self._x = np.array([px, vx, py, vy])
        self._last_node = {
            "qpos": np.array(physics.qpos_rover),
            "heading": np.array(th),
            "yaw_rate": np.array(w),
            "wheel_slip": np.array([slip_r, slip_l]),
        }
        physics.mark_warnings()
        if self.failure is None and physics.warning_count() > 0:
            self.failure = PlantFailure(0.0, physics.warning_cause() + " during reset")

    def _align(self, th_goal: float) -> None:
        """Turn on the spot toward ``th_goal`` for ``align_time`` with a PD yaw law (true
        ``M_eff``, ``J_eff``)."""
        p, physics = self.params, self.physics
        m, j = self.constants.m_eff, self.constants.j_eff
        physics.step1()
        for _ in range(int(round(p.align_time / self.dt))):
            _, _, _, _, th, v, w, *_ = physics.sense()
            force = -m * p.align_kd * v
            torque = j * (p.align_kp * _wrap(th_goal - th) - p.align_kd * w)
            physics.step(*self._motor_commands(force, torque))
        self.data.ctrl[:] = 0.0
        if not np.all(np.isfinite(self.data.qpos)) or physics.warning_count() > 0:
            self.failure = PlantFailure(0.0, "alignment phase diverged: " + physics.warning_cause())

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps applying ``schedule(tau)`` (held over each step).

        The steps are :meth:`_steps` (the loop both rover plants share); a failed plant
        returns :func:`~harness.plants.base.stopped_segment`.
        """
        n = check_n_steps(n_steps)
        if self.failure is not None:
            return self._stopped(self.failure)
        return self._segment(self._steps(schedule, n))

    def _steps(self, schedule: InputSchedule, n: int) -> RoverSteps:
        """The ``n`` physics steps of one :meth:`advance`, every failure rule applied at the
        state it concerns.

        A schedule with ``sample`` (:class:`~harness.plants.base.SampledSchedule`) is sampled
        at all step times ``i * dt`` in one call before the first step; a plain callable is
        called at each step. With :attr:`fast_path`, no disturbance and a sampled schedule,
        the steps first run without per-state checks (``checked=False``) and the checks run
        on the whole segment's rows afterwards: MuJoCo's warning counters unchanged, the
        first state's ``qvel`` and every state's sensors finite (a later state with a
        non-finite ``qpos``, ``qvel`` or ``qacc`` raises a MuJoCo warning in its own step),
        and :meth:`_FailureRules.clear`. When they cannot rule out every failure, MuJoCo's
        data (a copy taken after the first state's ``mj_step1``) and the timers are put back
        and the steps run again checked, stopping at the failure exactly where it happens.
        Both ways give the same rows; the checked one is the reference
        (``tests/test_rover_fast_path.py``).
        """
        u_all = sample_schedule(schedule, n, self.dt, 2)
        if not (self.fast_path and u_all is not None and self.disturbance is None):
            return self._run_steps(schedule, u_all, n, checked=True)
        physics, rules = self.physics, self._rules
        warnings = physics.warning_bytes()  # before the first state's mj_step1 (it may warn)
        physics.step1()
        if not isfinite(sum(physics._qvel.tolist())):  # the first state's check, at once
            return self._run_steps(schedule, u_all, n, checked=True)
        mujoco.mj_copyData(self._spare, self.model, self.data)
        timers = (rules.slip_time, rules.spin_time)
        steps = self._run_steps(schedule, u_all, n, checked=False)
        if physics.warning_bytes() == warnings and self._segment_clear(steps):
            return steps
        mujoco.mj_copyData(self.data, self.model, self._spare)
        physics.fresh = True
        rules.slip_time, rules.spin_time = timers
        return self._run_steps(schedule, u_all, n, checked=True)

    def _segment_clear(self, steps: RoverSteps) -> bool:
        """Whether an unchecked segment (``steps`` of every state) is free of every failure
        the per-state checks detect: finite states and no rule firing
        (:meth:`_FailureRules.clear`, which then advances the timers). False when in doubt."""
        physics, sd = self.physics, steps.sensordata
        if not isfinite(float(sd.sum())):  # all finite, or maybe not
            return False
        return self._rules.clear(
            sd[:, physics.tilt_column], steps.wheel_slip, sd[:, physics.yaw_column]
        )

    def _run_steps(
        self, schedule: InputSchedule, u_all: np.ndarray | None, n: int, checked: bool
    ) -> RoverSteps:
        """The stepping loop of both rover plants: up to ``n`` physics steps from the
        present (step1) state, each the input (``u_all[i]``, else ``schedule(i dt)``), the
        input map (the flat map with the measured ``th``, ``v``, ``w`` when
        :attr:`flat_input`, else the input is the wrench ``(F, tau)``), the motor commands and
        the step (as :meth:`RoverPhysics.step`); every state's raw rows are copied into
        arrays allocated for the segment.

        With ``checked`` each state first gets the warning check, the finiteness check and
        the failure rules (and the disturbance acts, which needs ``checked``), and the loop
        stops at the first failure; without, it runs all ``n`` steps and checks nothing.
        """
        physics, rules, dt = self.physics, self._rules, self.dt
        m_, d_ = physics.model, physics.data
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        sensordata, qpos = physics._sensordata, physics.qpos_rover
        read_sd, read_qv = sensordata.tolist, physics._qvel.tolist
        ctrl, act_r, act_l, lim = physics._ctrl, physics._act_r, physics._act_l, physics._ctrl_lim
        a_x, a_v, a_w = physics._a_xax, physics._a_vel, physics._a_ang + 2
        flat = self.flat_input
        mass, inertia, la = self.flat.mass, self.flat.inertia, self.flat.la
        half_r, b, gear = self._half_r, self._half_track, self._gear_nominal
        disturbance, m_eff = self.disturbance, self.constants.m_eff
        if disturbance is not None and not checked:
            raise ValueError("a disturbance acts only on checked steps")
        sd_rows = np.empty((n + 1, len(sensordata)))
        q_rows = np.empty((n + 1, ROVER_NQ))
        ths: list[float] = []
        coss: list[float] = []
        sins: list[float] = []
        us: list[tuple[float, float]] = []
        fext = np.zeros((n, 2)) if disturbance is not None else None
        inputs = None if u_all is None else u_all.tolist()
        t0, failure = self._time, None
        physics.step1()  # then each step ends with the next state's mj_step1
        for i in range(n + 1):
            sd = read_sd()
            if checked:
                ti = t0 + i * dt
                if physics.warned():
                    failure = PlantFailure(ti, physics.warning_cause())
                    break
                px, vx, py, vy, _, _, _, tilt_cos, slip_r, slip_l, finite = physics.reading(
                    sd, read_qv()
                )
                if not finite:
                    failure = PlantFailure(ti, "non-finite rover state")
                    break
            sd_rows[i] = sensordata
            q_rows[i] = qpos
            th = atan2(sd[a_x + 1], sd[a_x])
            c, s = cos(th), sin(th)
            ths.append(th)
            coss.append(c)
            sins.append(s)
            if checked:
                failure = rules.check(ti, i > 0, tilt_cos, slip_r, slip_l, sd[a_w])
                if failure is not None:
                    break
            if i == n:
                break
            if inputs is None:
                u1, u2 = input_at(schedule, i * dt, 2).tolist()
                us.append((u1, u2))
            else:
                u1, u2 = inputs[i]
            if flat:  # rhc.flat.flat_input_to_wrench_scalar, inlined (same operations)
                w = sd[a_w]
                v = c * sd[a_v] + s * sd[a_v + 1]
                force = mass * (la * (w * w) + c * u1 + s * u2)
                tq = inertia * (-v * w - s * u1 + c * u2) / la
            else:
                force, tq = u1, u2
            if fext is not None:
                g = disturbance(ti, np.array([px, vx, py, vy]), np.array([u1, u2]))
                g = np.asarray(g, dtype=float).reshape(4)
                fext[i] = (m_eff * g[1], m_eff * g[3])
                physics.push(m_eff * g[1], m_eff * g[3])
            cmd_r = half_r * (force + tq / b) / gear  # as _motor_commands
            cmd_l = half_r * (force - tq / b) / gear
            ctrl[act_r] = lim if cmd_r > lim else -lim if cmd_r < -lim else cmd_r
            ctrl[act_l] = lim if cmd_l > lim else -lim if cmd_l < -lim else cmd_l
            step2(m_, d_)
            step1(m_, d_)
        physics.fresh = True
        k = len(ths)
        m = max(k - 1, 0)
        if u_all is None:
            u = np.array(us[:m], dtype=float).reshape(m, 2)
        else:
            u = u_all[:m].copy()
        trig = np.array([ths, coss, sins]).T.reshape(k, 3)
        return RoverSteps(
            t=t0 + np.arange(k) * dt,
            sensordata=sd_rows[:k],
            qpos=q_rows[:k],
            trig=trig,
            u=u,
            wheel_torque=sd_rows[1:k, physics.torque_columns],  # the step into each state
            external_force=np.zeros((m, 2)) if fext is None else fext[:m].copy(),
            wheel_slip=physics.wheel_slip(sd_rows[:k], trig),
            failure=failure,
        )

    def _segment(self, steps: RoverSteps) -> PlantSegment:
        """The flat plant's segment from the rows of :meth:`_steps`; the plant's time, state,
        failure and last node set from its last state."""
        k, failure = len(steps.t), steps.failure
        if k == 0:  # nothing valid this segment: the last known state, no steps
            self.failure = failure
            return self._stopped(failure)
        physics, sd = self.physics, steps.sensordata
        x_arr = sd[:, physics.state_columns]
        vel = x_arr[:, 1::2]  # v_x, v_y
        accel = (vel[1:] - vel[:-1]) / self.dt  # numpy.diff's subtraction
        extra = {
            "accel": accel,
            "g": accel - steps.u,
            "qpos": steps.qpos,
            "heading": steps.trig[:, 0].copy(),
            "yaw_rate": sd[:, physics.yaw_column].copy(),
            "wheel_torque": steps.wheel_torque,
            "wheel_slip": steps.wheel_slip,
            "external_force": steps.external_force,
        }
        self._commit(steps, x_arr[-1], extra)
        return PlantSegment(t=steps.t, x=x_arr, u=steps.u, extra=extra, failure=failure)

    def _commit(self, steps: RoverSteps, x_last: np.ndarray, extra: dict[str, np.ndarray]) -> None:
        """The plant's time, failure, last state ``x_last`` and last node after a segment."""
        self._time = float(steps.t[-1])
        self.failure = steps.failure
        self._last_node = {key: np.array(extra[key][-1]) for key in _NODE_CHANNELS}
        self._x = np.array(x_last)

    def _stopped(self, failure: PlantFailure | None) -> PlantSegment:
        return stopped_segment(self._time, self._x, 2, failure, self._last_node, _STEP_CHANNELS)


def _add_sensors(scene: mjcf.RootElement) -> None:
    """Add the :data:`_SENSORS` of rover ``_NAME`` to ``scene`` (they do not act on the
    dynamics)."""
    for name, kind, objtype, element, target in _SENSORS:
        obj = scene.find(element, f"{_NAME}/{target}")
        if obj is None:
            raise ValueError(f"the rover model has no {element} named {target!r}")
        if objtype is None:
            scene.sensor.add(kind, name=f"{_NAME}_{name}", joint=obj)
        else:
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
    """Build the rover plant for a double-integrator nominal model (``nx = 4, nu = 2``), or
    with ``measurement = "unicycle"`` for the dynamic unicycle (``nx = 5, nu = 2``)."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be mujoco_rover.Params, got {type(params).__name__}")
    if params.measurement == "unicycle":
        if nominal.nx != 5 or nominal.nu != 2:
            raise ValueError(
                f"plant.measurement = 'unicycle' drives the dynamic unicycle (nx = 5, nu = 2); "
                f"nominal model {nominal.name!r} has nx = {nominal.nx}, nu = {nominal.nu}"
            )
        if disturbance is not None:
            raise ValueError("plant.measurement = 'unicycle' takes no disturbances")
        from harness.plants.mujoco_unicycle import MujocoUnicyclePlant

        return MujocoUnicyclePlant(params)
    if nominal.nx != 4 or nominal.nu != 2:
        raise ValueError(
            f"the rover plant drives a 2D double integrator (nx = 4, nu = 2); nominal model "
            f"{nominal.name!r} has nx = {nominal.nx}, nu = {nominal.nu}"
        )
    return MujocoRoverPlant(params, disturbance)
