"""A planar differential-drive rover simulated as a pymunk rigid body (top view).

The second physics engine of the testbed: light and fast, for sweeps, and a cross-check that
conclusions do not hinge on MuJoCo. The rover is one rigid body in a gravity-free pymunk space
seen from above; the ground acts through the two wheels:

* **wheel traction** -- each wheel pushes along the heading with its motor torque divided by the
  wheel radius, bounded by Coulomb traction ``wheel_friction * N_wheel``;
* **no sideslip** -- a lateral friction impulse at the axle, applied inside the body's velocity
  callback after every integration step, removes the axle's sideways velocity, bounded by
  ``wheel_friction * N_wheels * dt`` (the rover skids when it asks for more);
* **unmodelled effects** (what makes up ``g``): linear and angular body damping, viscous wheel
  damping, rolling resistance, first-order actuator lag, per-wheel torque limits, a centre of mass
  off the axle, and a nominal mass/inertia that differs from the true one.

Input path (identical to the MuJoCo rover): the controller's ``u`` is the desired acceleration
``p''`` (m/s^2) of the off-axis point ``p`` a distance ``La`` ahead of the axle midpoint. The flat
map with the *measured* heading ``th``, axle speed ``v`` and yaw rate ``w`` and the *nominal*
``M, J`` gives ``[F/M, La tau/J] = [La w^2, -v w] + R(th)^T u``; ``(F, tau)`` is split into wheel
forces ``F_r = F/2 + tau/(2b)``, ``F_l = F/2 - tau/(2b)`` and wheel torques ``r_w F``.

Measurement: ``[p_x, v_x, p_y, v_y]`` of the off-axis point (m, m/s), the double integrator's
coordinates. Per-step channels in :attr:`PlantSegment.extra`:

| key | shape | unit | meaning |
|---|---|---|---|
| ``g`` | (n, 2) | m/s^2 | measured ``p''`` over the step minus the commanded ``u`` |
| ``accel`` | (n, 2) | m/s^2 | measured ``p''`` (finite difference of ``p'`` over the step) |
| ``wheel_torque`` | (n, 2) | N m | applied (lagged, limited) torques ``[right, left]`` |
| ``pose`` | (n+1, 3) | m, m, rad | axle midpoint ``(x, y)`` and heading ``th`` |
| ``qpos`` | (n+1, 3) | m, m, rad | the same pose, under the rovers' replay-channel name |

An additive disturbance ``g(t, x, u)`` in nominal coordinates ``(4,)`` acts as follows: its
acceleration components ``(g[1], g[3])`` are an external force and torque on the chassis (not
through the motors) that change ``p''`` by exactly that amount on an ideal rover; its velocity
components ``(g[0], g[2])`` drift the rover over the ground (``p' += (g[0], g[2])`` in position
only), as ``x1' = x2 + a1`` does on the ODE plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import pymunk

from harness.plants.base import (
    Disturbance,
    InputSchedule,
    PlantFailure,
    PlantSegment,
    check_n_steps,
    input_at,
    input_failure,
    sample_schedule,
    stopped_segment,
)
from rhc.flat import flat_input_to_wrench_scalar
from rhc.models import NominalModel

_INF = math.inf
_STEP_CHANNELS = {"g": (2,), "accel": (2,), "wheel_torque": (2,)}
"""The (n)-row channels of a segment and the shape of one row."""


@dataclass(frozen=True)
class Params:
    """Physical parameters of the pymunk rover. Every field is a scenario parameter.

    The defaults are a realistic mix of unmodelled effects for a 4.8 kg rover (the size of the
    MuJoCo rover); :meth:`ideal` gives the rover on which the flat map is exact.
    """

    dt: float = 0.002
    """Physics step in s; the control period must be a whole multiple of it."""
    mass: float = 4.8
    """True total mass ``M`` in kg."""
    inertia: float = 0.09
    """True yaw inertia about the centre of mass in kg m^2."""
    la: float = 0.2
    """Distance ``La`` of the off-axis (tracked) point ahead of the axle midpoint in m."""
    half_track: float = 0.17
    """Half the distance between the wheels ``b`` in m."""
    wheel_radius: float = 0.06
    """Wheel radius ``r_w`` in m (converts wheel force to motor torque)."""
    com_offset: float = 0.01
    """Distance of the centre of mass behind the axle midpoint in m (negative: ahead)."""
    nominal_mass_scale: float = 1.1
    """Nominal ``M`` used by the flat map, as a multiple of the true mass (1 = exact)."""
    nominal_inertia_scale: float = 0.9
    """Nominal ``J`` used by the flat map, as a multiple of the true inertia (1 = exact)."""
    wheel_friction: float = 0.8
    """Coulomb friction coefficient wheel--ground, dimensionless (``inf``: never slips)."""
    wheel_load_fraction: float = 0.85
    """Share of the weight carried by the two driven wheels (the rest by frictionless casters)."""
    gravity: float = 9.81
    """Gravitational acceleration in m/s^2 (sets the wheels' normal load only)."""
    linear_damping: float = 0.2
    """Viscous drag on the chassis' centre-of-mass velocity in N s/m."""
    angular_damping: float = 0.005
    """Viscous drag on the yaw rate in N m s/rad."""
    wheel_damping: float = 0.1
    """Viscous bearing damping per wheel, referred to its ground speed, in N s/m."""
    rolling_resistance: float = 0.01
    """Rolling-resistance coefficient ``c_rr``, dimensionless: force ``c_rr N_wheel`` per wheel."""
    rolling_speed_scale: float = 0.01
    """Speed in m/s over which rolling resistance rises to its full value (``tanh`` smoothing)."""
    actuator_lag: float = 0.02
    """Time constant of the first-order motor torque lag in s (0: no lag)."""
    torque_limit: float = 0.6
    """Motor torque limit per wheel in N m (``inf``: unlimited)."""
    initial_heading: float | None = None
    """Initial heading in rad; ``None``: along the initial velocity of ``p`` (0 at rest)."""
    spin_rate_limit: float = 10.0
    """Yaw rate in rad/s above which the rover counts as spinning in place."""
    spin_time_limit: float = 2.0
    """A spin longer than this (s) is a plant failure."""
    max_speed: float = 100.0
    """Speed of ``p`` in m/s above which the simulation counts as diverged."""

    def __post_init__(self) -> None:
        positive = ("dt", "mass", "inertia", "la", "half_track", "wheel_radius", "gravity")
        positive += ("nominal_mass_scale", "nominal_inertia_scale", "rolling_speed_scale")
        positive += ("wheel_friction", "torque_limit", "spin_rate_limit", "spin_time_limit")
        positive += ("max_speed",)
        nonneg = ("linear_damping", "angular_damping", "wheel_damping", "rolling_resistance")
        nonneg += ("actuator_lag",)
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "initial_heading" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"pymunk_rover Params.{f.name} must be a number, got {value!r}")
            if math.isnan(value):
                raise ValueError(f"pymunk_rover Params.{f.name} must not be NaN")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"pymunk_rover Params.{name} must be > 0, got {getattr(self, name)!r}"
                )
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ValueError(
                    f"pymunk_rover Params.{name} must be >= 0, got {getattr(self, name)!r}"
                )
        for name in ("dt", "mass", "inertia", "la", "half_track", "wheel_radius", "com_offset"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(
                    f"pymunk_rover Params.{name} must be finite, got {getattr(self, name)!r}"
                )
        if not 0 < self.wheel_load_fraction <= 1:
            raise ValueError(
                "pymunk_rover Params.wheel_load_fraction must be in (0, 1], "
                f"got {self.wheel_load_fraction!r}"
            )
        if self.initial_heading is not None and not math.isfinite(self.initial_heading):
            raise ValueError(
                f"pymunk_rover Params.initial_heading must be finite or None, "
                f"got {self.initial_heading!r}"
            )

    @classmethod
    def ideal(cls, **overrides: float) -> Params:
        """The rover with no unmodelled effect: the flat map is exact and ``p'' = u``.

        No damping, no rolling resistance, no lag, unlimited torque and traction, the centre of
        mass on the axle and the nominal ``M, J`` equal to the true ones. Fields in
        ``overrides`` replace these values (e.g. ``Params.ideal(linear_damping=1.0)``).
        """
        base = {
            "com_offset": 0.0,
            "nominal_mass_scale": 1.0,
            "nominal_inertia_scale": 1.0,
            "wheel_friction": _INF,
            "linear_damping": 0.0,
            "angular_damping": 0.0,
            "wheel_damping": 0.0,
            "rolling_resistance": 0.0,
            "actuator_lag": 0.0,
            "torque_limit": _INF,
        }
        base.update(overrides)
        return cls(**base)

    @classmethod
    def like_mujoco_rover(
        cls,
        actuator_lag: float = 0.05,
        bearing_damping: float = 0.001,
        bearing_frictionloss: float = 0.005,
        **overrides: float,
    ) -> Params:
        """The pymunk rover whose only unmodelled effects are those of the MuJoCo rover scenarios.

        The MuJoCo rover of ``rover_ch4_delay_v1`` has exact nominal ``M_eff = 4.817 kg``,
        ``J_eff = 0.0804 kg m^2`` and its ``g`` comes from a motor lag and the wheel bearings
        only. The bearing losses are converted to the ground: viscous
        ``bearing_damping`` (N m s/rad) acts at the contact as ``bearing_damping / r_w^2``
        (N s/m); Coulomb ``bearing_frictionloss`` (N m) as the force ``frictionloss / r_w``,
        i.e. a rolling-resistance coefficient ``frictionloss / (r_w N_wheel)``. No chassis
        damping, no CoM offset, no mass mismatch, wheel friction 1 (MuJoCo's), torque limit
        0.6 N m. Fields in ``overrides`` replace these values.

        Args:
            actuator_lag: Motor lag time constant in s.
            bearing_damping: MuJoCo joint damping of each wheel in N m s/rad.
            bearing_frictionloss: MuJoCo joint friction loss of each wheel in N m.
        """
        for name, value in (
            ("actuator_lag", actuator_lag),
            ("bearing_damping", bearing_damping),
            ("bearing_frictionloss", bearing_frictionloss),
        ):
            if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
                raise ValueError(f"like_mujoco_rover: {name} must be a number >= 0, got {value!r}")
        proto = cls()
        r_w = float(overrides.get("wheel_radius", proto.wheel_radius))
        mass = float(overrides.get("mass", 4.817))
        load = float(overrides.get("wheel_load_fraction", proto.wheel_load_fraction))
        n_wheel = mass * float(overrides.get("gravity", proto.gravity)) * load / 2.0
        base = {
            "mass": mass,
            "inertia": 0.0804,
            "com_offset": 0.0,
            "nominal_mass_scale": 1.0,
            "nominal_inertia_scale": 1.0,
            "wheel_friction": 1.0,
            "linear_damping": 0.0,
            "angular_damping": 0.0,
            "wheel_damping": bearing_damping / r_w**2,
            "rolling_resistance": bearing_frictionloss / (r_w * n_wheel),
            "actuator_lag": actuator_lag,
            "torque_limit": 0.6,
        }
        base.update(overrides)
        return cls(**base)

    @property
    def nominal_mass(self) -> float:
        """``M`` in kg the flat map uses."""
        return self.nominal_mass_scale * self.mass

    @property
    def nominal_inertia(self) -> float:
        """``J`` in kg m^2 the flat map uses."""
        return self.nominal_inertia_scale * self.inertia


class PymunkRoverPlant:
    """The pymunk rover behind the :class:`~harness.plants.base.Plant` protocol.

    Built by :func:`build`. ``nx = 4`` (``[p_x, v_x, p_y, v_y]``), ``nu = 2`` (``p''`` in m/s^2).
    """

    nx = 4
    nu = 2

    def __init__(self, params: Params, disturbance: Disturbance | None = None) -> None:
        self.params = params
        self.dt = params.dt
        self.disturbance = disturbance
        p = params
        self._m_nom = p.nominal_mass
        self._j_nom = p.nominal_inertia
        load = p.wheel_load_fraction * p.mass * p.gravity
        self._n_wheel = 0.5 * load  # normal force per driven wheel, N
        self._traction = p.wheel_friction * self._n_wheel  # max longitudinal force per wheel, N
        self._lateral_max = p.wheel_friction * load  # max lateral friction force at the axle, N
        d = p.com_offset
        # Effective mass of the axle point in the lateral direction (impulse per unit velocity).
        self._m_lat = 1.0 / (1.0 / p.mass + d * d / p.inertia)
        self._lag_gain = 1.0 if p.actuator_lag == 0 else -math.expm1(-p.dt / p.actuator_lag)
        self._space: pymunk.Space | None = None
        self._body: pymunk.Body | None = None
        self._steps = 0
        self._torque = [0.0, 0.0]
        self._spin_time = 0.0
        self._drift = (0.0, 0.0)
        self.failure: PlantFailure | None = None
        """The failure that stopped the plant, or None."""
        self._stopped_at: tuple[np.ndarray, np.ndarray] | None = None  # (x, pose) at a failure

    # -- Plant protocol ------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Current simulated time in s."""
        return self._steps * self.dt

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Restart with the off-axis point at ``x0 = [p_x, v_x, p_y, v_y]`` (m, m/s), time 0.

        The heading is ``Params.initial_heading`` or, when that is None, the direction of the
        initial velocity of ``p`` (0 rad at rest); the yaw rate is then whatever makes ``p'``
        equal ``x0``'s velocity (zero when the heading follows the velocity).
        """
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (4,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"pymunk_rover reset needs a finite x0 of shape (4,), got {x0!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"pymunk_rover reset needs a numpy Generator, got {type(rng)!r}")
        p = self.params
        px, vx, py, vy = (float(v) for v in x0)
        if p.initial_heading is not None:
            th = float(p.initial_heading)
        elif math.hypot(vx, vy) > 1e-9:
            th = math.atan2(vy, vx)
        else:
            th = 0.0
        c, s = math.cos(th), math.sin(th)
        v = c * vx + s * vy
        w = (-s * vx + c * vy) / p.la

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        body = pymunk.Body(p.mass, p.inertia)
        body.center_of_gravity = (-p.com_offset, 0.0)
        body.angle = th
        body.position = (px - p.la * c, py - p.la * s)
        # Velocity of the centre of mass = axle velocity + w x (cog - axle).
        d = p.com_offset
        body.velocity = (v * c - w * (-d * s), v * s + w * (-d * c))
        body.angular_velocity = w
        body.velocity_func = self._integrate_velocity
        space.add(body)
        self._space, self._body = space, body
        self._steps = 0
        self._torque = [0.0, 0.0]
        self._spin_time = 0.0
        self._drift = (0.0, 0.0)
        self.failure = None
        self._stopped_at = None
        if self.disturbance is not None:
            self.disturbance.reset(rng)

    def measure(self) -> np.ndarray:
        """Off-axis point ``[p_x, v_x, p_y, v_y]`` (m, m/s); after a failure the last good
        state."""
        if self._stopped_at is not None:
            return self._stopped_at[0].copy()
        px, vx, py, vy = self._point_state()
        return np.array([px, vx, py, vy])

    def pose(self) -> np.ndarray:
        """Axle midpoint and heading ``(x, y, th)`` (m, m, rad)."""
        return np.array(self._pose())

    def unicycle_state(self) -> np.ndarray:
        """The unicycle's state ``[x, y, th, v, w]`` (m, m, rad, m/s, rad/s) at the axle."""
        body = self._require_body()
        x, y = body.position
        th, v, w = self._heading_speed_rate()
        return np.array([x, y, th, v, w])

    def advance(self, schedule: InputSchedule, n_steps: int) -> PlantSegment:
        """Run ``n_steps`` physics steps, ``u = schedule(i dt)`` held over step ``i``.

        A schedule with ``sample`` (:class:`~harness.plants.base.SampledSchedule`) is sampled
        at all step times in one call before the first step; a plain callable per step.

        Returns the segment; on a non-finite input, divergence (non-finite state, runaway
        speed) or a spin in place the arrays end at the last good step and ``failure`` says
        when and why; a failed plant returns :func:`~harness.plants.base.stopped_segment`.
        """
        n_steps = check_n_steps(n_steps)
        body = self._require_body()
        if self._stopped_at is not None:
            x_last, pose_last = self._stopped_at
            node = {"pose": pose_last, "qpos": pose_last}
            return stopped_segment(self.time, x_last, 2, self.failure, node, _STEP_CHANNELS)
        space = self._space
        dt = self.dt
        t = np.empty(n_steps + 1)
        x = np.empty((n_steps + 1, 4))
        u = np.empty((n_steps, 2))
        accel = np.empty((n_steps, 2))
        torque = np.empty((n_steps, 2))
        pose = np.empty((n_steps + 1, 3))
        t[0] = self.time
        x[0] = self._point_state()
        pose[0] = self._pose()
        failure: PlantFailure | None = None
        done = 0
        # an open-loop schedule with ``sample`` is evaluated for the whole segment at once
        u_all = sample_schedule(schedule, n_steps, dt, 2)
        sampled = None if u_all is None else u_all.tolist()
        for i in range(n_steps):
            if sampled is None:
                u1, u2 = input_at(schedule, i * dt, 2).tolist()
            else:
                u1, u2 = sampled[i]
            failure = input_failure(self.time, (u1, u2))
            if failure is not None:
                break
            self._apply_forces(u1, u2, x[i])
            tq = self._torque
            space.step(dt)
            self._steps += 1
            if self._drift != (0.0, 0.0):
                bx, by = body.position
                body.position = (bx + self._drift[0] * dt, by + self._drift[1] * dt)
            xi = self._point_state()
            cause = self._check(xi)
            if cause is not None:
                failure = PlantFailure(self.time, cause)
                self._steps -= 1  # time and measure() stay at the last good state
                break
            x[i + 1] = xi
            t[i + 1] = self.time
            pose[i + 1] = self._pose()
            u[i] = (u1, u2)
            accel[i] = ((xi[1] - x[i, 1]) / dt, (xi[3] - x[i, 3]) / dt)
            torque[i] = tq
            done += 1
        if failure is not None:
            self.failure = failure
            self._stopped_at = (x[done].copy(), pose[done].copy())
        g = accel[:done] - u[:done]
        extra = {
            "g": g,
            "accel": accel[:done].copy(),
            "wheel_torque": torque[:done].copy(),
            "pose": pose[: done + 1].copy(),
            "qpos": pose[: done + 1].copy(),
        }
        return PlantSegment(
            t=t[: done + 1].copy(),
            x=x[: done + 1].copy(),
            u=u[:done].copy(),
            extra=extra,
            failure=failure,
        )

    # -- internals -----------------------------------------------------------------------------

    def _require_body(self) -> pymunk.Body:
        if self._body is None:
            raise RuntimeError("pymunk_rover: call reset(x0, rng) before using the plant")
        return self._body

    def _pose(self) -> tuple[float, float, float]:
        """Axle midpoint and heading ``(x, y, th)`` (m, m, rad)."""
        body = self._require_body()
        x, y = body.position
        return x, y, body.angle

    def _heading_speed_rate(self) -> tuple[float, float, float]:
        """Heading (rad), axle forward speed (m/s), yaw rate (rad/s)."""
        body = self._require_body()
        th = body.angle
        c, s = math.cos(th), math.sin(th)
        w = body.angular_velocity
        ax, ay = _velocity_ahead(body, w, self.params.com_offset, c, s)  # the axle
        return th, c * ax + s * ay, w

    def _point_state(self) -> tuple[float, float, float, float]:
        """The off-axis point ``(p_x, v_x, p_y, v_y)`` (m, m/s)."""
        body = self._require_body()
        th = body.angle
        c, s = math.cos(th), math.sin(th)
        lever = self.params.la + self.params.com_offset  # from the centre of mass to p
        vx, vy = _velocity_ahead(body, body.angular_velocity, lever, c, s)
        bx, by = body.position
        la = self.params.la
        return (bx + la * c, vx, by + la * s, vy)

    def _apply_forces(self, u1: float, u2: float, xk: np.ndarray) -> None:
        """Set the body's force and torque for the coming step from the input ``(u1, u2)``."""
        p = self.params
        body = self._body
        th, v, w = self._heading_speed_rate()
        c, s = math.cos(th), math.sin(th)
        f_cmd, tau_cmd = flat_input_to_wrench_scalar(
            u1, u2, th, v, w, self._m_nom, self._j_nom, p.la
        )
        b, rw = p.half_track, p.wheel_radius
        lim = p.torque_limit
        tq = self._torque
        for k, fw in enumerate((0.5 * f_cmd + 0.5 * tau_cmd / b, 0.5 * f_cmd - 0.5 * tau_cmd / b)):
            cmd = min(max(fw * rw, -lim), lim)
            tq[k] += self._lag_gain * (cmd - tq[k])
        # Ground speeds of the right (local y = -b) and left (y = +b) wheels.
        v_r, v_l = v + w * b, v - w * b
        n_w = self._n_wheel
        wheel = []
        for k, vw in enumerate((v_r, v_l)):
            fw = tq[k] / rw
            fw = min(max(fw, -self._traction), self._traction)
            fw -= p.wheel_damping * vw
            fw -= p.rolling_resistance * n_w * math.tanh(vw / p.rolling_speed_scale)
            wheel.append(fw)
        f_long = wheel[0] + wheel[1]
        tau_axle = b * (wheel[0] - wheel[1])
        # External disturbance: acceleration part as a force/torque off the motors.
        if self.disturbance is not None:
            gd = np.asarray(
                self.disturbance(self.time, np.asarray(xk, dtype=float), np.array([u1, u2])),
                dtype=float,
            ).reshape(-1)
            if gd.shape != (4,):
                raise ValueError(f"pymunk_rover disturbance must return shape (4,), got {gd.shape}")
            a_long = c * gd[1] + s * gd[3]
            a_lat = -s * gd[1] + c * gd[3]
            f_long += p.mass * a_long
            tau_axle += p.inertia * a_lat / p.la
            self._drift = (float(gd[0]), float(gd[2]))
        vcx, vcy = body.velocity
        fx = c * f_long - p.linear_damping * vcx
        fy = s * f_long - p.linear_damping * vcy
        # Longitudinal forces act on the axle line, which is d ahead of the centre of mass along
        # the heading: a force along the heading there has no moment about the centre of mass.
        body.force = (fx, fy)
        body.torque = tau_axle - p.angular_damping * w

    def _integrate_velocity(
        self, body: pymunk.Body, gravity: tuple[float, float], damping: float, dt: float
    ) -> None:
        """Velocity callback: Euler step of the forces, then the wheels' lateral friction."""
        pymunk.Body.update_velocity(body, gravity, damping, dt)
        c, s = body.rotation_vector
        vx, vy = body.velocity
        w = body.angular_velocity
        d = self.params.com_offset
        v_lat = -s * vx + c * vy + w * d  # sideways velocity of the axle midpoint
        impulse = -v_lat * self._m_lat
        bound = self._lateral_max * dt
        if impulse > bound:
            impulse = bound
        elif impulse < -bound:
            impulse = -bound
        m = self.params.mass
        body.velocity = (vx - s * impulse / m, vy + c * impulse / m)
        body.angular_velocity = w + d * impulse / self.params.inertia

    def _check(self, xi: tuple[float, float, float, float]) -> str | None:
        """Failure cause after a step, or None."""
        body = self._body
        w = body.angular_velocity
        if not all(math.isfinite(v) for v in (*xi, w, body.angle)):
            return "non-finite rover state (simulation diverged)"
        speed = math.hypot(xi[1], xi[3])
        if speed > self.params.max_speed:
            return (
                f"speed of the tracked point {speed:.3g} m/s exceeds "
                f"max_speed = {self.params.max_speed} m/s (simulation diverged)"
            )
        if abs(w) > self.params.spin_rate_limit:
            self._spin_time += self.dt
            if self._spin_time > self.params.spin_time_limit:
                return (
                    f"spinning in place: |yaw rate| > {self.params.spin_rate_limit} rad/s for "
                    f"more than {self.params.spin_time_limit} s"
                )
        else:
            self._spin_time = 0.0
        return None


def _velocity_ahead(
    body: pymunk.Body, w: float, lever: float, c: float, s: float
) -> tuple[float, float]:
    """Velocity (m/s) of the body point ``lever`` m ahead of the centre of mass along the
    heading ``(c, s) = (cos th, sin th)``: ``v_cog + w x lever (c, s)`` at yaw rate ``w``."""
    vx, vy = body.velocity
    return vx - w * lever * s, vy + w * lever * c


def build(
    params: Params, nominal: NominalModel, disturbance: Disturbance | None = None
) -> PymunkRoverPlant:
    """Build the pymunk rover for a controller designed on ``nominal``.

    Args:
        params: Rover parameters.
        nominal: The controller's model; the rover presents itself as the 2D double integrator
            of its off-axis point, so ``nominal`` must have ``nx = 4`` and ``nu = 2``.
        disturbance: Optional additive ``g(t, x, u)`` ``(4,)`` in nominal coordinates.
    """
    if not isinstance(params, Params):
        raise TypeError(f"pymunk_rover.build needs pymunk_rover.Params, got {type(params)!r}")
    if nominal.nx != 4 or nominal.nu != 2:
        raise ValueError(
            "pymunk_rover acts as the off-axis point's 2D double integrator (nx = 4, nu = 2); "
            f"nominal model {nominal.name!r} has nx = {nominal.nx}, nu = {nominal.nu}"
        )
    return PymunkRoverPlant(params, disturbance)
