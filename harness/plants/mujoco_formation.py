"""N MuJoCo differential-drive rovers in one world: the "real" plant of formation control.

The scene is composed with :func:`harness.plants.rover_model.build_scene` from the one rover
model: ``n_rovers`` copies named ``"rover0"``, ``"rover1"``, ..., each with its own colour
and its own parameter draw, on a floor sized to ``N``. One ``mj_step`` advances all rovers;
rover-rover contacts are on (MuJoCo's default collision masks), and every physics step the
plant counts the rover pairs in contact (channel ``rover_contacts``) and keeps the first
contact of each pair in :attr:`MujocoFormationPlant.collisions`: a collision marks the run,
it does not stop it.

Per-rover draws (from ``draw_seed`` when the plant is built, so the compiled world is fixed
for a scenario; rover ``i``'s draw does not depend on ``N``):

* wheel friction ``wheel_friction * (1 + friction_spread * U(-1, 1))``;
* actuator lag ``actuator_lag + lag_spread * U(0, 1)`` s;
* nominal mass factor of the input map ``mass_factor * (1 + mass_spread * U(-1, 1))``.

State and input are the stacked per-rover ones: ``x = [x_0, ..., x_{N-1}]`` with
``x_i = [p_x, v_x, p_y, v_y]`` of rover ``i``'s off-axis point (``nx = 4 N``), and
``u = [u_0, ..., u_{N-1}]`` with ``u_i = p_i''`` desired (``nu = 2 N``). The input path of each
rover is that of :mod:`harness.plants.mujoco_rover` (the same flat map
``rhc.flat._input_to_wrench``, wheel split, nominal gear and actuator clip), evaluated for all
rovers in one numpy call per physics step; the failure rules are the single rover's (flip,
wheels spinning in place, chassis spin), vectorised, and the cause names the rover.

Per-step channels in :attr:`PlantSegment.extra` (``N`` rovers):

| key              | shape        | unit    | meaning                                             |
|------------------|--------------|---------|-----------------------------------------------------|
| ``accel``        | (n, 2N)      | m/s^2   | measured ``p_i''`` (finite difference per step)     |
| ``g``            | (n, 2N)      | m/s^2   | ``accel - u``: the model mismatch per rover         |
| ``qpos``         | (n+1, 9N)    | m, -, rad | every rover's pose (replay)                       |
| ``heading``      | (n+1, N)     | rad     | chassis headings                                    |
| ``yaw_rate``     | (n+1, N)     | rad/s   | world yaw rates                                     |
| ``wheel_torque`` | (n, 2N)      | N m     | applied joint torques (right, left per rover)       |
| ``wheel_slip``   | (n+1, 2N)    | m/s     | rim speed minus wheel-centre forward speed          |
| ``min_separation`` | (n+1,)     | m       | smallest distance between two off-axis points       |
| ``rover_contacts`` | (n+1,)     | -       | rover pairs in contact at the state                 |
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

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
from harness.plants.mujoco_rover import (
    _SENSORS,
    SteppedPhysics,
    _flip_cause,
    _quat_mul,
    _slip_cause,
    _spin_cause,
    _yaw_free,
)
from harness.plants.mujoco_rover import Params as RoverParams
from harness.plants.rover_model import (
    PALETTE,
    ROVER_NQ,
    RoverConstants,
    RoverGeometry,
    build_scene,
    compile_scene,
    rover_constants,
    rover_index,
)
from rhc.flat import _input_to_wrench
from rhc.models import NominalModel

if TYPE_CHECKING:
    from dm_control import mjcf

MAX_ROVERS = 64
"""Largest ``n_rovers`` (the scene, and the per-step pair distances, grow with ``N^2``)."""

_WHEEL_SIGN = np.array([[1.0], [-1.0]])
"""``tau_r, tau_l = r/2 (F +- tau/b)``: the sign of the yaw torque per wheel row."""
_NODE_CHANNELS = ("qpos", "heading", "yaw_rate", "wheel_slip", "min_separation", "rover_contacts")
_VEL_EPS = 1e-9  # m/s: below this the initial velocity counts as zero
_ROWS = (
    ("offaxis_linvel", 0),
    ("offaxis_linvel", 1),
    ("chassis_xaxis", 0),
    ("chassis_xaxis", 1),
    ("offaxis_angvel", 2),
    ("chassis_zaxis", 2),
    ("right_wheel_linvel", 0),
    ("left_wheel_linvel", 0),
    ("right_wheel_linvel", 1),
    ("left_wheel_linvel", 1),
)
"""The sensor values read per rover and step besides the state (sensor, component): ``v_x,
v_y``, the chassis x axis (x, y), the yaw rate, the chassis z axis' z, the wheel centres'
velocities (right x, left x, right y, left y)."""


@dataclass(frozen=True)
class Params(RoverParams):
    """Formation plant parameters: one rover's (:class:`harness.plants.mujoco_rover.Params`,
    the base of every rover's draw) plus the number of rovers, the spreads of the per-rover
    draws and the arena's growth with ``N``.

    ``target`` is the point a resting rover faces at reset (``heading_policy =
    "from_velocity"``); ``align_time`` must be 0.
    """

    n_rovers: int = 2
    """Number of rovers ``N``, 2..:data:`MAX_ROVERS`."""
    draw_seed: int = 0
    """Seed of the per-rover parameter draws (made once, when the plant is built)."""
    friction_spread: float = 0.0
    """Relative half width of the uniform wheel-friction draw (dimensionless, in [0, 1))."""
    lag_spread: float = 0.0
    """Width in s of the uniform actuator-lag draw added to ``actuator_lag`` (which must then
    be at least ``dt``: MuJoCo's explicit motor filter diverges for a lag below ``dt / 2``)."""
    mass_spread: float = 0.0
    """Relative half width of the uniform draw of the input map's mass factor (in [0, 1))."""
    arena_growth: float = 1.0
    """Floor half size growth in m per ``sqrt(N)``: the half size is
    ``arena_half_size + arena_growth * sqrt(N)``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.n_rovers
        if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= MAX_ROVERS:
            raise ValueError(f"Params.n_rovers must be an integer in [2, {MAX_ROVERS}], got {n!r}")
        if isinstance(self.draw_seed, bool) or not isinstance(self.draw_seed, int):
            raise ValueError(f"Params.draw_seed must be an integer, got {self.draw_seed!r}")
        for name in ("friction_spread", "mass_spread"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0 <= v < 1):
                raise ValueError(f"Params.{name} must be a number in [0, 1), got {v!r}")
        for name in ("lag_spread", "arena_growth"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Params.{name} must be a finite number >= 0, got {v!r}")
        if self.lag_spread > 0 and self.actuator_lag < self.dt:
            raise ValueError(
                f"Params.actuator_lag must be >= dt = {self.dt} s when lag_spread > 0, got "
                f"{self.actuator_lag!r}: MuJoCo integrates the motor filter explicitly, and a "
                "lag below dt / 2 diverges"
            )
        if self.align_time != 0:
            raise ValueError(
                f"Params.align_time must be 0 for a formation (no alignment turn), "
                f"got {self.align_time!r}"
            )

    @property
    def floor_half_size(self) -> float:
        """The floor half size in m for ``n_rovers``."""
        return self.arena_half_size + self.arena_growth * math.sqrt(self.n_rovers)


@dataclass(frozen=True)
class RoverDraw:
    """One rover's drawn parameters: its geometry (friction, lag) and input-map mass factor."""

    geometry: RoverGeometry
    mass_factor: float


def draw_rovers(params: Params) -> list[RoverDraw]:
    """The per-rover draws of ``params`` (three uniforms per rover, rover by rover, from
    ``draw_seed``: rover ``i``'s draw is the same for every ``N > i``)."""
    rng = np.random.default_rng(params.draw_seed)
    base = params.geometry()
    draws = []
    for _ in range(params.n_rovers):
        a, b, c = rng.uniform(-1.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(-1.0, 1.0)
        geometry = replace(
            base,
            wheel_friction=base.wheel_friction * (1.0 + params.friction_spread * a),
            actuator_lag=base.actuator_lag + params.lag_spread * b,
        )
        draws.append(RoverDraw(geometry, params.mass_factor * (1.0 + params.mass_spread * c)))
    return draws


def rover_names(n: int) -> list[str]:
    """The namespaces of ``n`` rovers: ``"rover0"``, ``"rover1"``, ..."""
    return [f"rover{i}" for i in range(n)]


def rover_colors(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` distinct chassis colours: :data:`PALETTE`, then evenly spaced hues."""
    if n <= len(PALETTE):
        return list(PALETTE[:n])
    import colorsys

    return [(*colorsys.hsv_to_rgb(i / n, 0.75, 0.85), 1.0) for i in range(n)]


def _add_sensors(scene: mjcf.RootElement, names: list[str]) -> None:
    """The single rover's frame sensors (:data:`harness.plants.mujoco_rover._SENSORS`) for
    every rover, named ``"<rover>_<sensor>"``."""
    for rover in names:
        for name, kind, objtype, element, target in _SENSORS:
            obj = scene.find(element, f"{rover}/{target}")
            if obj is None:
                raise ValueError(f"the rover model has no {element} named {target!r}")
            if objtype is None:  # a joint sensor
                scene.sensor.add(kind, name=f"{rover}_{name}", joint=obj)
            else:
                scene.sensor.add(kind, name=f"{rover}_{name}", objtype=objtype, objname=obj)


class FormationPhysics(SteppedPhysics):
    """The MuJoCo side of the formation: the compiled N-rover scene, its data, the index
    arrays of every rover's sensors, dofs and actuators, and the vectorised reads and writes.

    Attributes:
        model, data: The raw MuJoCo model and data.
        names: Rover namespaces; indices, constants: per rover.
        n: Number of rovers.
        fresh: True while ``data`` holds ``mj_step1`` of the current state.
    """

    def __init__(self, params: Params, draws: list[RoverDraw]) -> None:
        n = params.n_rovers
        self.n = n
        self.names = names = rover_names(n)
        scene = build_scene(
            [d.geometry for d in draws],
            names=names,
            target=params.target,
            colors=rover_colors(n),
            dt=params.dt,
            arena_half_size=params.floor_half_size,
        )
        _add_sensors(scene, names)
        self.model = m = compile_scene(scene)
        self.data = d = mujoco.MjData(m)
        self.indices = [rover_index(m, name) for name in names]
        self.constants: list[RoverConstants] = [rover_constants(m, name) for name in names]
        self.fresh = False

        def adr(sensor: str, k: int) -> np.ndarray:
            return np.array([int(m.sensor(f"{r}_{sensor}").adr[0]) + k for r in names])

        # one gather per step: rows of :data:`_ROWS`, one column per rover (the wheel rows
        # (2, N) each: right, left), and the stacked state
        self._gather = np.stack([adr(sensor, k) for sensor, k in _ROWS])
        self._x_idx = np.stack(
            [adr("offaxis_pos", 0), adr("offaxis_linvel", 0), adr("offaxis_pos", 1)]
            + [adr("offaxis_linvel", 1)],
            axis=1,
        ).ravel()
        self._dof_r = np.array([i.wheel_dofs[0] for i in self.indices])
        self._dof_l = np.array([i.wheel_dofs[1] for i in self.indices])
        self._wheel_dofs = np.stack((self._dof_r, self._dof_l))
        self._act_r = np.array([i.actuators[0] for i in self.indices])
        self._act_l = np.array([i.actuators[1] for i in self.indices])
        self._acts = np.stack((self._act_r, self._act_l))
        self._qpos_idx = np.concatenate(
            [np.arange(i.qpos_adr, i.qpos_adr + ROVER_NQ) for i in self.indices]
        )
        self.radius = np.array([c.wheel_radius for c in self.constants])
        self._ctrl_lim = np.array([d_.geometry.torque_limit / d_.geometry.gear for d_ in draws])
        self._sd, self._qvel, self._qpos = d.sensordata, d.qvel, d.qpos
        self._ctrl, self._qfrc = d.ctrl, d.qfrc_actuator
        self._warn = d.warning.number
        self._warn_baseline = 0
        self._warn_ok = b""
        # geom -> rover (-1: the world), for the rover-rover contact test
        rover_of_body = np.full(m.nbody, -1)
        for k, idx in enumerate(self.indices):
            for b in range(m.nbody):
                if b == idx.frame_body or _descends(m, b, idx.frame_body):
                    rover_of_body[b] = k
        self.geom_rover = rover_of_body[m.geom_bodyid]
        self.reach = max(_reach(k.geometry) for k in draws)
        """Largest distance in m from a rover's off-axis point to any of its collision geoms
        (plus a 5 cm margin)."""

    def sense(self) -> tuple[np.ndarray, ...]:
        """All rovers' reading of the current (step1) state: ``x`` the stacked off-axis
        states ``(4 N,)``, then ``(th, v, w, tilt_cos)`` each ``(N,)`` and ``slip`` ``(2, N)``
        (right, left): the single rover's :data:`~harness.plants.mujoco_rover.Reading`
        without the finiteness flag."""
        sd = self._sd
        x = sd[self._x_idx]
        g = sd[self._gather]
        vx, vy, xx, xy, w, zz = g[:6]
        wx, wy = g[6:8], g[8:10]
        th = np.arctan2(xy, xx)
        c, s = np.cos(th), np.sin(th)
        slip = self._qvel[self._wheel_dofs] * self.radius - (c * wx + s * wy)
        return x, th, c * vx + s * vy, w, zz, slip

    def finite(self) -> bool:
        """Whether every ``qvel`` and sensor value is finite."""
        return bool(np.isfinite(self._qvel.sum() + self._sd.sum()))

    def qpos_all(self) -> np.ndarray:
        """Every rover's 9 ``qpos`` entries, ``(9 N,)``."""
        return self._qpos[self._qpos_idx]

    def step(self, cmd: np.ndarray) -> np.ndarray:
        """One physics step with the motor commands ``cmd`` ``(2, N)`` (right, left rows; N m
        at the motor) clipped to the actuator ranges: ``mj_step2``, then ``mj_step1`` of the
        new state.

        Returns:
            The applied joint torques ``(2, N)`` (right, left) in N m.
        """
        lim = self._ctrl_lim
        self._ctrl[self._acts] = np.minimum(np.maximum(cmd, -lim), lim)
        mujoco.mj_step2(self.model, self.data)
        qf = self._qfrc[self._wheel_dofs]
        mujoco.mj_step1(self.model, self.data)
        self.fresh = True
        return qf

    def contact_pairs(self) -> set[tuple[int, int]]:
        """The rover pairs ``(i, j)``, ``i < j``, with a contact at the current state."""
        ncon = self.data.ncon
        if ncon == 0:
            return set()
        geoms = self.data.contact.geom
        owners = self.geom_rover[geoms]
        hit = (owners[:, 0] >= 0) & (owners[:, 1] >= 0) & (owners[:, 0] != owners[:, 1])
        if not hit.any():
            return set()
        pairs = np.sort(owners[hit], axis=1)
        return {(int(a), int(b)) for a, b in pairs}

    def warned(self) -> bool:
        """True when MuJoCo's warning counters exceed the baseline (counter bytes already
        found below it cost one comparison, as in ``RoverPhysics.warned``)."""
        raw = self._warn.tobytes()
        if raw == self._warn_ok:
            return False
        if int(self._warn.sum()) > self._warn_baseline:
            return True
        self._warn_ok = raw
        return False

    def mark_warnings(self) -> None:
        """Take the present counters as the baseline of :meth:`warned`."""
        self._warn_baseline = int(self._warn.sum())
        self._warn_ok = b""

    def warning_cause(self) -> str:
        """The warnings raised so far, as a failure cause."""
        names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(self._warn)]
        return "MuJoCo warning " + ", ".join(names) + " (MuJoCo reset or zeroed part of its state)"

    def zero_controls(self) -> None:
        """Motor commands and actuator states to zero."""
        if self.data.act.size:
            self.data.act[:] = 0.0
        self.data.ctrl[:] = 0.0

    def push(self, k: int, fx: float, fy: float) -> None:
        """Horizontal force ``(fx, fy)`` N at rover ``k``'s off-axis point for the next step."""
        d, idx = self.data, self.indices[k]
        f = np.array([fx, fy, 0.0])
        arm = d.site_xpos[idx.offaxis_site] - d.xipos[idx.chassis_body]
        d.xfrc_applied[idx.chassis_body, :3] = f
        d.xfrc_applied[idx.chassis_body, 3:] = np.cross(arm, f)

    def place(
        self, k: int, axle_xy: np.ndarray, th: float, v: float, w: float, settled: np.ndarray | None
    ) -> None:
        """Rover ``k``'s planar pose and no-side-slip velocity, as
        :meth:`harness.plants.mujoco_rover.RoverPhysics.place`."""
        d, idx, c = self.data, self.indices[k], self.constants[k]
        q, dof = idx.qpos_adr, idx.dof_adr
        quat = np.array([math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)])
        d.qpos[q : q + 2] = axle_xy
        d.qpos[q + 3 : q + 7] = quat
        d.qvel[dof : dof + 3] = [v * math.cos(th), v * math.sin(th), 0.0]
        d.qvel[dof + 3 : dof + 6] = [0.0, 0.0, w]
        d.qvel[idx.wheel_dofs[0]] = (v + c.half_track * w) / c.wheel_radius
        d.qvel[idx.wheel_dofs[1]] = (v - c.half_track * w) / c.wheel_radius
        if settled is not None:
            d.qpos[q + 2] = settled[0]
            d.qpos[q + 3 : q + 7] = _quat_mul(quat, _yaw_free(settled[1:]))
        self.fresh = False


def _reach(g: RoverGeometry) -> float:
    """An upper bound in m on the horizontal distance from the off-axis point to any point
    of the rover's collision geoms (chassis box, ballast on it, wheels, casters), plus 5 cm."""
    hx, hy, _ = g.chassis_half_size
    back = g.la + max(hx, g.caster_x + g.caster_radius, g.wheel_radius, abs(g.ballast_x) + hx)
    side = max(hy, g.half_track + g.wheel_radius)
    return math.hypot(back, side) + 0.05


def _descends(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        body = int(model.body_parentid[body])
        if body == ancestor:
            return True
    return False


class _FailureRules:
    """The single rover's failure rules (flip, wheels spinning in place, chassis spin) for
    ``N`` rovers, evaluated on a whole segment's states at once.

    The timers count physics steps (a duration ``D`` is exceeded after more than
    ``D / dt`` consecutive steps above the threshold, to 1e-9 of a step); they carry over
    from one segment to the next.
    """

    def __init__(self, params: Params, names: list[str]) -> None:
        self.params, self.names = params, names
        self._cos_max_tilt = math.cos(params.max_tilt)
        self._slip_steps = params.slip_duration / params.dt + 1e-9
        self._spin_steps = params.spin_duration / params.dt + 1e-9
        self.reset()

    def reset(self) -> None:
        """Timers to zero."""
        n = len(self.names)
        self.slip_count = np.zeros((2, n), dtype=np.int64)  # steps above slip_speed
        self.spin_count = np.zeros(n, dtype=np.int64)  # steps above spin_rate

    def first_failure(
        self, t: np.ndarray, tilt_cos: np.ndarray, slip: np.ndarray, w: np.ndarray
    ) -> tuple[int, PlantFailure | None]:
        """The first state of a segment at which a rule fires, and its failure.

        Args:
            t: State times ``(k,)`` in s; row 0 ended the previous segment (its timers are
                counted already).
            tilt_cos: ``(k, N)`` cosines of the chassis tilts; slip: ``(k, 2, N)`` wheel slip
                (right, left) in m/s; w: ``(k, N)`` yaw rates in rad/s.

        Returns:
            ``(k, None)`` when no rule fires (the timers then advanced over the segment), else
            the row and the failure naming the first failing rover (timers left as they were:
            a failed plant is reset before it runs again).
        """
        p, k = self.params, t.size
        slip_run = _runs(np.abs(slip[1:]) > p.slip_speed, self.slip_count)
        spin_run = _runs(np.abs(w[1:]) > p.spin_rate, self.spin_count)
        flipped = tilt_cos < self._cos_max_tilt
        slipping = np.zeros((k, len(self.names)), dtype=bool)
        spinning = np.zeros_like(slipping)
        slipping[1:] = (slip_run > self._slip_steps).any(axis=1)
        slipping[0] = (self.slip_count > self._slip_steps).any(axis=0)
        spinning[1:] = spin_run > self._spin_steps
        spinning[0] = self.spin_count > self._spin_steps
        bad = flipped | slipping | spinning
        if not bad.any():
            if k > 1:
                self.slip_count, self.spin_count = slip_run[-1], spin_run[-1]
            return k, None
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        rover = int(np.flatnonzero(bad[row])[0])
        if flipped[row, rover]:
            tilt = math.acos(max(-1.0, min(1.0, float(tilt_cos[row, rover]))))
            cause = _flip_cause(tilt, p.max_tilt)
        elif slipping[row, rover]:
            cause = _slip_cause(float(np.abs(slip[row, :, rover]).max()), p)
        else:
            cause = _spin_cause(float(w[row, rover]), p)
        return row, PlantFailure(float(t[row]), f"{self.names[rover]}: {cause}")


def _runs(above: np.ndarray, carry: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True ending at each row of ``above`` ``(m, ...)`` (0 where
    False), a run at the start continuing ``carry`` (the count before row 0)."""
    m = above.shape[0]
    if m == 0:
        return np.zeros((0, *carry.shape), dtype=np.int64)
    idx = np.arange(m).reshape((m,) + (1,) * carry.ndim)
    last_false = np.maximum.accumulate(np.where(above, -1, idx), axis=0)
    run = idx - last_false
    return np.where(last_false < 0, run + carry, run) * above


class MujocoFormationPlant:
    """``N`` MuJoCo rovers behind the :class:`~harness.plants.base.Plant` protocol.

    Attributes:
        dt: Physics step in s.
        nx, nu: ``4 N`` and ``2 N`` (stacked per-rover double-integrator states and inputs).
        n_rovers: ``N``.
        params, draws: The parameters and the per-rover draws.
        physics: The :class:`FormationPhysics`.
        collisions: ``(t, i, j)`` of the first contact of each rover pair in this run
            (t in s), in order of occurrence.
        failure: The failure that stopped the plant, or None.
    """

    def __init__(self, params: Params, disturbance: Disturbance | None = None) -> None:
        self.params = params
        self.dt = float(params.dt)
        self.n_rovers = n = params.n_rovers
        self.nx, self.nu = 4 * n, 2 * n
        self.disturbance = disturbance
        self.draws = draw_rovers(params)
        self.physics = FormationPhysics(params, self.draws)
        self.model, self.data = self.physics.model, self.physics.data
        c = self.physics.constants
        self._mass = np.array([d.mass_factor * k.m_eff for d, k in zip(self.draws, c, strict=True)])
        self._inertia = params.inertia_factor * np.array([k.j_eff for k in c])
        self._la = np.array([k.la for k in c])
        self._half_r = 0.5 * np.array([k.wheel_radius for k in c])
        self._half_track = np.array([k.half_track for k in c])
        self._gear_nominal = np.array(
            [d.geometry.gear * params.nominal_gear_factor for d in self.draws]
        )
        self._m_eff = np.array([k.m_eff for k in c])
        self._rules = _FailureRules(params, self.physics.names)
        self._off_diag = ~np.eye(n, dtype=bool)
        self.collisions: list[tuple[float, int, int]] = []
        self._time = 0.0
        self.failure: PlantFailure | None = None
        self._x = np.zeros(self.nx)
        self.reset(self.default_start(), np.random.default_rng(0))

    def default_start(self) -> np.ndarray:
        """A resting start ``(4 N,)``: the rovers on a square grid 1 m apart, centred."""
        n = self.n_rovers
        side = math.ceil(math.sqrt(n))
        k = np.arange(n)
        x0 = np.zeros(self.nx)
        x0[0::4] = k // side - 0.5 * (side - 1)
        x0[2::4] = k % side - 0.5 * (side - 1)
        return x0

    @property
    def time(self) -> float:
        """Current simulated time in s."""
        return self._time

    def measure(self) -> np.ndarray:
        """Stacked off-axis states ``(4 N,)``; after a failure the last good state."""
        if self.failure is not None:
            return self._x.copy()
        self.physics.step1()
        return self.physics.sense()[0]

    def _headings(self, x0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        p = self.params
        th = np.empty(self.n_rovers)
        for k, (px, vx, py, vy) in enumerate(x0.reshape(-1, 4)):
            if p.heading_policy == "given":
                th[k] = p.initial_heading
            elif math.hypot(vx, vy) > _VEL_EPS:
                th[k] = math.atan2(vy, vx)
            else:
                dx, dy = p.target[0] - px, p.target[1] - py
                th[k] = math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-12 else 0.0
        if p.heading_noise > 0:
            th += p.heading_noise * rng.standard_normal(self.n_rovers)
        return th

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Place every rover's off-axis point at ``(x0[4k], x0[4k+2])`` moving at
        ``(x0[4k+1], x0[4k+3])`` (as the single rover's reset), time 0.

        Raises:
            ValueError: ``x0`` is not a finite ``(4 N,)``, or a rover starts off the floor.
        """
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (self.nx,) or not np.all(np.isfinite(x0)):
            raise ValueError(
                f"x0 must be the finite stacked [p_x, v_x, p_y, v_y] of {self.n_rovers} rovers, "
                f"shape ({self.nx},), got shape {x0.shape}"
            )
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        half = self.params.floor_half_size
        off = np.flatnonzero(np.abs(x0.reshape(-1, 4)[:, [0, 2]]).max(axis=1) > half - 0.3)
        if off.size:
            raise ValueError(
                f"rover{off[0]} starts at {x0[4 * off[0]]:.3g}, {x0[4 * off[0] + 2]:.3g} m, "
                f"off the floor of half size {half:.3g} m (raise arena_half_size)"
            )
        th = self._headings(x0, rng)
        if self.disturbance is not None:
            self.disturbance.reset(rng)
        physics = self.physics
        physics.reset_data()
        for k, (px, _, py, _) in enumerate(x0.reshape(-1, 4)):
            la = self._la[k]
            axle = np.array([px - la * math.cos(th[k]), py - la * math.sin(th[k])])
            physics.place(k, axle, th[k], 0.0, 0.0, None)
        physics.settle(int(round(self.params.settle_time / self.dt)))
        for k, (px, vx, py, vy) in enumerate(x0.reshape(-1, 4)):
            la, c, s = self._la[k], math.cos(th[k]), math.sin(th[k])
            q = physics.indices[k].qpos_adr
            settled = np.array(self.data.qpos[q + 2 : q + 7])
            axle = np.array([px - la * c, py - la * s])
            physics.place(k, axle, th[k], c * vx + s * vy, (-s * vx + c * vy) / la, settled)
        physics.zero_controls()
        self.data.time = 0.0
        self._time = 0.0
        self.failure = None
        self._rules.reset()
        self.collisions = []
        physics.step1()
        reading = physics.sense()
        self._x = reading[0]
        self._last_node = self._node(reading)
        self._seen: set[tuple[int, int]] = set()
        self._note_contacts(0.0, float(self._last_node["min_separation"]))
        physics.mark_warnings()

    def _node(self, reading: tuple[np.ndarray, ...]) -> dict[str, np.ndarray]:
        """The (n+1)-row channels' values of one reading."""
        x, th, _, w, _, slip = reading
        return {
            "qpos": self.physics.qpos_all(),
            "heading": th.copy(),
            "yaw_rate": w.copy(),
            "wheel_slip": slip.T.ravel(),
            "min_separation": np.array(_min_separation(x[0::4], x[2::4])),
            "rover_contacts": np.array(float(len(self.physics.contact_pairs()))).reshape(()),
        }

    def _note_contacts(self, t: float, separation: float) -> int:
        """Record the pairs in contact now that were not before; the number in contact.

        Two rovers whose off-axis points are farther apart than twice the reach of a rover
        (:attr:`FormationPhysics.reach`) cannot touch, so the contact list is read only when
        ``separation`` (the smallest distance, m) is below that.
        """
        if separation > 2.0 * self.physics.reach:
            return 0
        pairs = self.physics.contact_pairs()
        for i, j in sorted(pairs - self._seen):
            self.collisions.append((t, i, j))
        self._seen |= pairs
        return len(pairs)

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps applying ``schedule(tau)`` ``(2 N,)`` (held over each
        step), all rovers in each ``mj_step``; see the contract in :mod:`harness.plants.base`.

        A physics step does only what the next input needs (one gather of the sensor values,
        the heading and speed, the vectorised input map, the motor commands) and what cannot
        wait (MuJoCo's warnings, the contact test); the failure rules and the logged channels
        are evaluated on the whole segment's gathered rows afterwards. A failure found there
        ends the segment at the state where its rule fired (the steps MuJoCo ran after it are
        discarded: the failure sticks, so they are never seen).
        """
        n = check_n_steps(n_steps)
        if self.failure is not None:
            return self._stopped(self.failure)
        physics, dt, nr = self.physics, self.dt, self.n_rovers
        mass, inertia, la = self._mass, self._inertia, self._la
        half_r, track, gear = self._half_r, self._half_track, self._gear_nominal
        disturbance = self.disturbance
        t0 = self._time
        u_all = sample_schedule(schedule, n, dt, self.nu)
        n_good = n
        if u_all is not None:
            bad_u = np.flatnonzero(~np.isfinite(u_all).all(axis=1))
            n_good = int(bad_u[0]) if bad_u.size else n
        sd, gather, x_idx = physics._sd, physics._gather, physics._x_idx
        qvel, wheel_dofs, qpos, qpos_idx = (
            physics._qvel,
            physics._wheel_dofs,
            physics._qpos,
            physics._qpos_idx,
        )
        warned, step, reach2 = physics.warned, physics.step, 2.0 * physics.reach
        sign = _WHEEL_SIGN
        rows: list[np.ndarray] = []
        xs: list[np.ndarray] = []
        wheel_rates: list[np.ndarray] = []
        poses: list[np.ndarray] = []
        us: list[np.ndarray] = []
        torque: list[np.ndarray] = []
        contacts: list[float] = []
        fext = np.zeros((n, 2 * nr))
        failure = None
        physics.step1()
        for i in range(n + 1):
            ti = t0 + i * dt
            if warned():
                failure = PlantFailure(ti, physics.warning_cause())
                break
            g, x = sd[gather], sd[x_idx]
            rows.append(g)
            xs.append(x)
            wheel_rates.append(qvel[wheel_dofs])
            poses.append(qpos[qpos_idx])
            z = x[0::4] + 1j * x[2::4]
            sep = float(np.abs(z[:, None] - z[None, :]).min(initial=np.inf, where=self._off_diag))
            contacts.append(0.0 if sep > reach2 else float(self._note_contacts(ti, sep)))
            if i == n:
                break
            if i >= n_good:
                u = u_all[i]
                failure = PlantFailure(ti, f"input not finite at t = {ti:.6g} s: u = {u.tolist()}")
                break
            if u_all is None:
                u = input_at(schedule, i * dt, self.nu)
                if not np.isfinite(u).all():
                    failure = PlantFailure(
                        ti, f"input not finite at t = {ti:.6g} s: u = {u.tolist()}"
                    )
                    break
            else:
                u = u_all[i]
            us.append(u)
            th = np.arctan2(g[3], g[2])
            c, s_ = np.cos(th), np.sin(th)
            v, w = c * g[0] + s_ * g[1], g[4]
            force, tq = _input_to_wrench(np, u[0::2], u[1::2], th, v, w, mass, inertia, la)
            if disturbance is not None:
                for k in range(nr):
                    gk = np.asarray(disturbance(ti, x[4 * k : 4 * k + 4], u[2 * k : 2 * k + 2]))
                    gk = gk.reshape(4)
                    fx, fy = self._m_eff[k] * gk[1], self._m_eff[k] * gk[3]
                    fext[i, 2 * k : 2 * k + 2] = fx, fy
                    physics.push(k, fx, fy)
            torque.append(step(half_r * (force + sign * (tq / track)) / gear))
        return self._segment(t0, rows, xs, wheel_rates, poses, us, torque, contacts, fext, failure)

    def _segment(
        self,
        t0: float,
        rows: list[np.ndarray],
        xs: list[np.ndarray],
        wheel_rates: list[np.ndarray],
        poses: list[np.ndarray],
        us: list[np.ndarray],
        torque: list[np.ndarray],
        contacts: list[float],
        fext: np.ndarray,
        failure: PlantFailure | None,
    ) -> PlantSegment:
        """The segment from the gathered per-state rows: the non-finite check, the failure
        rules, the channels; the plant's state set to the last good row."""
        dt, nr = self.dt, self.n_rovers
        k = len(xs)
        t = t0 + np.arange(k) * dt
        if k:
            g = np.array(rows)  # (k, 10, N)
            x_arr = np.array(xs)
            qv = np.array(wheel_rates)  # (k, 2, N)
            finite = np.isfinite(x_arr).all(axis=1) & np.isfinite(g).all(axis=(1, 2))
            finite &= np.isfinite(qv).all(axis=(1, 2))
            if not finite.all():
                k = int(np.flatnonzero(~finite)[0])
                failure = PlantFailure(float(t0 + k * dt), "non-finite rover state")
                g, x_arr, qv, t = g[:k], x_arr[:k], qv[:k], t[:k]
        if k == 0:
            self.failure = failure
            return self._stopped(failure)
        th = np.arctan2(g[:, 3], g[:, 2])
        c, s = np.cos(th), np.sin(th)
        slip = qv * self.physics.radius - (c[:, None] * g[:, 6:8] + s[:, None] * g[:, 8:10])
        row, rule = self._rules.first_failure(t, g[:, 5], slip, g[:, 4])
        if rule is not None:
            k, failure = row + 1, rule
            x_arr, g, th, slip, t = x_arr[:k], g[:k], th[:k], slip[:k], t[:k]
            self.collisions = [c_ for c_ in self.collisions if c_[0] <= t[-1]]
        m = k - 1
        u_arr = np.array(us[:m], dtype=float).reshape(m, self.nu)
        vel = np.empty((k, 2 * nr))
        vel[:, 0::2], vel[:, 1::2] = x_arr[:, 1::4], x_arr[:, 3::4]
        accel = np.diff(vel, axis=0) / dt
        pos = x_arr[:, 0::4] + 1j * x_arr[:, 2::4]
        sep = np.abs(pos[:, :, None] - pos[:, None, :]).min(
            axis=(1, 2), initial=np.inf, where=self._off_diag
        )
        extra = {
            "accel": accel,
            "g": accel - u_arr,
            "wheel_torque": np.array(torque[:m], dtype=float)
            .reshape(m, 2, nr)
            .transpose(0, 2, 1)
            .reshape(m, 2 * nr),
            "external_force": fext[:m].copy(),
            "qpos": np.array(poses[:k], dtype=float),
            "heading": th,
            "yaw_rate": g[:, 4].copy(),
            "wheel_slip": slip.transpose(0, 2, 1).reshape(k, 2 * nr),
            "min_separation": sep,
            "rover_contacts": np.array(contacts[:k], dtype=float),
        }
        self._time = float(t[-1])
        self.failure = failure
        self._last_node = {key: extra[key][-1].copy() for key in _NODE_CHANNELS}
        self._x = x_arr[-1].copy()
        return PlantSegment(t=t, x=x_arr, u=u_arr, extra=extra, failure=failure)

    def _stopped(self, failure: PlantFailure | None) -> PlantSegment:
        nr = self.n_rovers
        steps = {key: (2 * nr,) for key in ("accel", "g", "wheel_torque", "external_force")}
        return stopped_segment(self._time, self._x, self.nu, failure, self._last_node, steps)


def _min_separation(px: np.ndarray, py: np.ndarray) -> float:
    """The smallest distance in m between two of the points ``(px[k], py[k])`` (as complex
    numbers, the same arithmetic as the per-step test in ``advance``)."""
    z = px + 1j * py
    off = ~np.eye(z.size, dtype=bool)
    return float(np.abs(z[:, None] - z[None, :]).min(initial=np.inf, where=off))


def build(
    params: Params, nominal: NominalModel, disturbance: Disturbance | None = None
) -> MujocoFormationPlant:
    """Build the formation plant; ``nominal`` is the per-rover double integrator (``nx = 4``,
    ``nu = 2``) or its ``N``-fold stack (``nx = 4 N``, ``nu = 2 N``). A disturbance acts on
    each rover (``g(t, x_k, u_k)`` in the rover's coordinates, one object for all)."""
    if not isinstance(params, Params):
        raise TypeError(f"params must be mujoco_formation.Params, got {type(params).__name__}")
    n = params.n_rovers
    if (nominal.nx, nominal.nu) not in ((4, 2), (4 * n, 2 * n)):
        raise ValueError(
            f"the formation plant drives {n} 2D double integrators (nx = 4, nu = 2 per rover, "
            f"or {4 * n}, {2 * n} stacked); nominal model {nominal.name!r} has nx = "
            f"{nominal.nx}, nu = {nominal.nu}"
        )
    return MujocoFormationPlant(params, disturbance)
