"""The MuJoCo differential-drive rover, composed with ``dm_control.mjcf``.

``mjcf/rover.xml`` holds the default rover and ``mjcf/arena.xml`` the ground, light,
overhead camera and target marker. This module rewrites every rover parameter from a
frozen :class:`RoverGeometry`, attaches one or several rovers to the arena (each under its
own namespace ``"<name>/"`` on a free joint), compiles the scene, and reads the effective
nominal parameters back from the *compiled* model, so that "no mismatch" means none.

Body frame of a rover: x forward, y left, z up; the chassis origin is the axle midpoint.
A rover's ``qpos`` block is ``[x, y, z, qw, qx, qy, qz, phi_right, phi_left]`` (m, unit
quaternion, rad); the free joint sits on the attachment frame, whose origin is the axle
midpoint projected on the ground.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

with warnings.catch_warnings():
    # dm_control probes its own (windowed) GLFW renderer at import and warns when there is no
    # display. Only its MJCF composer is used here; offscreen rendering goes through
    # harness.video.render, so the warning is noise.
    warnings.simplefilter("ignore")
    from dm_control import mjcf

MJCF_DIR = Path(str(resources.files("harness.plants") / "mjcf"))
"""Folder of the MJCF files: package data of ``harness.plants``, so an installed wheel has them."""

ROVER_XML = MJCF_DIR / "rover.xml"
ARENA_XML = MJCF_DIR / "arena.xml"

ROVER_NQ = 9
"""Position coordinates of one rover (free joint 7 + two wheel hinges)."""

PALETTE: tuple[tuple[float, float, float, float], ...] = (
    (0.20, 0.45, 0.80, 1.0),
    (0.85, 0.35, 0.15, 1.0),
    (0.20, 0.65, 0.30, 1.0),
    (0.60, 0.30, 0.70, 1.0),
    (0.85, 0.70, 0.10, 1.0),
    (0.25, 0.70, 0.75, 1.0),
)
"""Default chassis colours (RGBA) of the rovers of a scene, in order."""


@dataclass(frozen=True)
class RoverGeometry:
    """Physical parameters of one rover (what MuJoCo simulates, not what the controller knows).

    Defaults reproduce ``mjcf/rover.xml``: a 4.5 kg rover whose centre of mass lies on the
    axle, frictionless ball casters, no bearing losses and an ideal (lag-free) motor.
    """

    chassis_mass: float = 2.5
    """Chassis box mass in kg."""
    chassis_half_size: tuple[float, float, float] = (0.2, 0.15, 0.04)
    """Chassis box half extents (x, y, z) in m."""
    ballast_mass: float = 1.5
    """Ballast block mass in kg (sits on the chassis top)."""
    ballast_x: float = 0.0
    """Ballast position ahead of the axle in m (negative: behind); moves the centre of mass."""
    wheel_radius: float = 0.06
    """Wheel radius ``r`` in m (also the axle height)."""
    wheel_half_width: float = 0.012
    """Half width of the (visual) wheel disc in m."""
    wheel_mass: float = 0.25
    """Mass of one wheel in kg (solid disc inertia)."""
    half_track: float = 0.17
    """Half the distance between the wheel contact points, ``b``, in m."""
    la: float = 0.2
    """Distance ``La`` of the tracked off-axis point ahead of the axle midpoint in m."""
    caster_radius: float = 0.02
    """Ball caster radius in m."""
    caster_x: float = 0.16
    """Front/rear caster distance from the axle in m (casters at +caster_x and -caster_x)."""
    caster_gap: float = 0.0
    """Gap between caster and ground at rest in m. With a gap the chassis rocks between
    the casters under the motors' reaction torque (impacts up to 0.4 m/s^2 in ``g``)."""
    caster_timeconst: float = 0.1
    """Contact time constant of the casters in s (a soft, sprung caster: it stops the pitch
    rocking yet leaves about 96 % of the weight on the wheels; MuJoCo's default 0.02 s puts
    73 % on the casters)."""
    wheel_friction: float = 1.0
    """Wheel/ground sliding friction coefficient (dimensionless; the wheel has priority)."""
    caster_friction: float = 0.0
    """Caster/ground sliding friction coefficient; 0 makes a frictionless contact (condim 1)."""
    wheel_damping: float = 0.0
    """Viscous bearing damping of each wheel hinge in N m s/rad."""
    wheel_frictionloss: float = 0.0
    """Coulomb bearing friction (rolling resistance) of each wheel hinge in N m."""
    actuator_lag: float = 0.0
    """First-order motor lag time constant in s (0: no actuator dynamics)."""
    gear: float = 1.0
    """Motor-to-wheel gear ratio (dimensionless): wheel torque = gear * motor command."""
    torque_limit: float = 0.6
    """Largest wheel torque of each motor in N m (the command range is +-torque_limit/gear)."""

    def __post_init__(self) -> None:
        positive = (
            "chassis_mass",
            "wheel_radius",
            "wheel_half_width",
            "wheel_mass",
            "half_track",
            "la",
            "caster_radius",
            "caster_x",
            "caster_timeconst",
            "gear",
            "torque_limit",
        )
        nonneg = (
            "ballast_mass",
            "caster_gap",
            "wheel_friction",
            "caster_friction",
            "wheel_damping",
            "wheel_frictionloss",
            "actuator_lag",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"RoverGeometry.{name} must be a finite number > 0, got {v!r}")
        for name in nonneg:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"RoverGeometry.{name} must be a finite number >= 0, got {v!r}")
        size = tuple(float(s) for s in self.chassis_half_size)
        if len(size) != 3 or min(size) <= 0:
            raise ValueError(
                f"RoverGeometry.chassis_half_size must be three positive half extents in m, "
                f"got {self.chassis_half_size!r}"
            )
        object.__setattr__(self, "chassis_half_size", size)
        if self.half_track - self.wheel_half_width <= size[1]:
            raise ValueError(
                f"wheels overlap the chassis: half_track {self.half_track} m - wheel_half_width "
                f"{self.wheel_half_width} m must exceed the chassis half width {size[1]} m"
            )
        if self.caster_radius + self.caster_gap >= self.wheel_radius:
            raise ValueError(
                f"caster_radius + caster_gap ({self.caster_radius + self.caster_gap} m) must be "
                f"below the axle height wheel_radius ({self.wheel_radius} m)"
            )


def geometry_from(obj: object) -> RoverGeometry:
    """Extract the :class:`RoverGeometry` fields of any object having them (e.g. plant Params)."""
    return RoverGeometry(**{f.name: getattr(obj, f.name) for f in fields(RoverGeometry)})


def _disc_inertia(mass: float, radius: float, half_width: float) -> list[float]:
    """Diagonal inertia of a solid disc whose axis is the body y axis, kg m^2."""
    spin = 0.5 * mass * radius**2
    across = mass * (3.0 * radius**2 + (2.0 * half_width) ** 2) / 12.0
    return [across, spin, across]


def rover_mjcf(
    geometry: RoverGeometry = RoverGeometry(),
    name: str = "rover",
    color: Sequence[float] | None = None,
) -> mjcf.RootElement:
    """Load ``mjcf/rover.xml`` and rewrite its parameters from ``geometry``.

    Args:
        geometry: The rover's physical parameters.
        name: Model name; becomes the namespace ``"<name>/"`` once attached.
        color: Chassis RGBA (4,), or None for the file's colour.

    Returns:
        The rover's MJCF root (no free joint; :func:`build_scene` adds it on attachment).
    """
    if not name or "/" in name:
        raise ValueError(f"rover name must be non-empty without '/', got {name!r}")
    g = geometry
    root = mjcf.from_path(str(ROVER_XML))
    root.model = name
    r, hx, hy, hz = g.wheel_radius, *g.chassis_half_size
    chassis = root.find("body", "chassis")
    chassis.pos = [0.0, 0.0, r]
    cg = root.find("geom", "chassis_geom")
    cg.size, cg.mass, cg.pos = [hx, hy, hz], g.chassis_mass, [0.0, 0.0, 0.0]
    if color is not None:
        rgba = [float(c) for c in color]
        if len(rgba) != 4:
            raise ValueError(f"color must be RGBA (4 numbers in [0, 1]), got {color!r}")
        cg.rgba = rgba
    bg = root.find("geom", "ballast_geom")
    bs = bg.size
    bg.pos = [g.ballast_x, 0.0, hz + float(bs[2])]
    if g.ballast_mass > 0:
        bg.mass = g.ballast_mass
    else:  # a massless ballast is drawn but weighs nothing
        bg.mass, bg.contype, bg.conaffinity = 0.0, 0, 0
    # casters: bottom ``caster_gap`` above the ground at rest
    cz = -r + g.caster_radius + g.caster_gap
    for side, sign in (("front", 1.0), ("rear", -1.0)):
        c = root.find("geom", f"{side}_caster_geom")
        c.pos, c.size = [sign * g.caster_x, 0.0, cz], [g.caster_radius]
        if g.caster_friction > 0:
            c.condim, c.friction = 3, [g.caster_friction, 0.0, 0.0]
        else:
            c.condim, c.friction = 1, [0.0, 0.0, 0.0]
        c.solref = [g.caster_timeconst, 1.0]
    root.find("site", "offaxis_point").pos = [g.la, 0.0, 0.0]
    inertia = _disc_inertia(g.wheel_mass, r, g.wheel_half_width)
    for side, sign in (("right", -1.0), ("left", 1.0)):
        body = root.find("body", f"{side}_wheel")
        body.pos = [0.0, sign * g.half_track, 0.0]
        body.inertial.mass, body.inertial.diaginertia = g.wheel_mass, inertia
        col = root.find("geom", f"{side}_wheel_geom")
        col.size = [r]
        col.friction = [g.wheel_friction, 0.005, 0.0001]
        root.find("geom", f"{side}_wheel_visual").size = [r, g.wheel_half_width]
        jnt = root.find("joint", f"{side}_wheel")
        jnt.damping, jnt.frictionloss = g.wheel_damping, g.wheel_frictionloss
        act = root.find("actuator", f"{side}_motor")
        act.gear = [g.gear]
        act.ctrlrange = [-g.torque_limit / g.gear, g.torque_limit / g.gear]
        if g.actuator_lag > 0:
            act.dyntype, act.dynprm = "filter", [g.actuator_lag]
        else:
            act.dyntype = "none"
    return root


def arena_mjcf(
    target: Sequence[float] = (0.0, 0.0),
    half_size: float = 4.0,
    dt: float = 0.002,
    floor_friction: float = 1.0,
) -> mjcf.RootElement:
    """Load ``mjcf/arena.xml`` with the target at ``target`` (x, y) m and a floor of
    ``half_size`` m; ``dt`` is the physics step in s. The overhead camera is raised so
    that its field of view covers the whole floor."""
    if not (dt > 0 and half_size > 0):
        raise ValueError(f"arena needs dt > 0 s and half_size > 0 m, got {dt}, {half_size}")
    tx, ty = (float(v) for v in target)
    arena = mjcf.from_path(str(ARENA_XML))
    arena.option.timestep = dt
    floor = arena.find("geom", "floor")
    floor.size = [half_size, half_size, 0.05]
    floor.friction = [floor_friction, 0.005, 0.0001]
    arena.find("site", "target").pos = [tx, ty, 0.001]
    cam = arena.find("camera", "overhead")
    fovy = float(cam.fovy)
    cam.pos = [0.0, 0.0, 1.05 * half_size / math.tan(math.radians(fovy) / 2.0)]
    return arena


def build_scene(
    rovers: Sequence[RoverGeometry],
    names: Sequence[str] | None = None,
    target: Sequence[float] = (0.0, 0.0),
    colors: Sequence[Sequence[float]] | None = None,
    dt: float = 0.002,
    arena_half_size: float = 4.0,
) -> mjcf.RootElement:
    """Compose an arena with one or several rovers.

    Args:
        rovers: One geometry per rover.
        names: Namespaces, one per rover (default ``"rover"`` for one rover, else
            ``"rover0"``, ``"rover1"``, ...). Elements are then named ``"<name>/chassis"``.
        target: Target marker position (x, y) in m.
        colors: Chassis RGBA per rover (default :data:`PALETTE`).
        dt: Physics step in s.
        arena_half_size: Floor half size in m.

    Returns:
        The scene's MJCF root; compile it with :func:`compile_scene`.
    """
    rovers = list(rovers)
    if not rovers:
        raise ValueError("build_scene needs at least one RoverGeometry, got none")
    if names is None:
        names = ["rover"] if len(rovers) == 1 else [f"rover{i}" for i in range(len(rovers))]
    names = list(names)
    if len(names) != len(rovers) or len(set(names)) != len(names):
        raise ValueError(f"names must be {len(rovers)} distinct strings, got {names!r}")
    if colors is None:
        colors = [PALETTE[i % len(PALETTE)] for i in range(len(rovers))]
    if len(colors) != len(rovers):
        raise ValueError(f"colors must have one RGBA per rover ({len(rovers)}), got {colors!r}")
    arena = arena_mjcf(target=target, half_size=arena_half_size, dt=dt)
    for i, (geom, name, color) in enumerate(zip(rovers, names, colors, strict=True)):
        frame = arena.attach(rover_mjcf(geom, name=name, color=color))
        frame.pos = [0.0, 1.0 * i, 0.0]  # spread out; the caller sets qpos anyway
        frame.add("freejoint", name="root")
    return arena


def compile_scene(scene: mjcf.RootElement) -> mujoco.MjModel:
    """Compile an MJCF root to a raw ``mujoco.MjModel``."""
    return mujoco.MjModel.from_xml_string(scene.to_xml_string(), scene.get_assets())


@dataclass(frozen=True)
class RoverIndex:
    """Indices of one named rover inside a compiled scene (``prefix`` = ``"<name>/"``)."""

    prefix: str
    qpos_adr: int
    """First of the rover's 9 qpos entries (free joint 7, right wheel, left wheel)."""
    dof_adr: int
    """First of its 8 dofs (free joint 6, right wheel, left wheel)."""
    frame_body: int
    chassis_body: int
    wheel_bodies: tuple[int, int]
    """(right, left) body ids."""
    wheel_joints: tuple[int, int]
    wheel_dofs: tuple[int, int]
    actuators: tuple[int, int]
    """(right, left) actuator ids."""
    offaxis_site: int
    axle_site: int


def rover_index(model: mujoco.MjModel, name: str = "rover") -> RoverIndex:
    """Look up the elements of rover ``name`` in a compiled scene by name."""
    p = f"{name}/"
    try:
        free = model.joint(p + "root/")
        wj = (model.joint(p + "right_wheel"), model.joint(p + "left_wheel"))
        return RoverIndex(
            prefix=p,
            qpos_adr=int(free.qposadr[0]),
            dof_adr=int(free.dofadr[0]),
            frame_body=int(model.body(p).id),
            chassis_body=int(model.body(p + "chassis").id),
            wheel_bodies=(model.body(p + "right_wheel").id, model.body(p + "left_wheel").id),
            wheel_joints=(int(wj[0].id), int(wj[1].id)),
            wheel_dofs=(int(wj[0].dofadr[0]), int(wj[1].dofadr[0])),
            actuators=(model.actuator(p + "right_motor").id, model.actuator(p + "left_motor").id),
            offaxis_site=int(model.site(p + "offaxis_point").id),
            axle_site=int(model.site(p + "axle_center").id),
        )
    except KeyError as err:
        raise ValueError(f"no rover named {name!r} in the compiled model ({err})") from None


@dataclass(frozen=True)
class RoverConstants:
    """Nominal constants of a rover read from the compiled model.

    Attributes:
        mass: Total mass ``M`` in kg.
        yaw_inertia: Yaw inertia ``Jz`` of the whole rover about the vertical axis through
            the axle midpoint, kg m^2.
        spin_inertia: Spin inertia ``I_spin`` of one wheel about its axle (plus armature).
        wheel_radius: ``r`` in m; half_track: ``b`` in m; la: ``La`` in m.
        com_offset: Centre of mass ahead of the axle in m (0 for the ideal rover).
        m_eff: ``M + 2 I_spin / r^2`` in kg; j_eff: ``Jz + 2 I_spin b^2 / r^2`` in kg m^2.
    """

    mass: float
    yaw_inertia: float
    spin_inertia: float
    wheel_radius: float
    half_track: float
    la: float
    com_offset: float
    m_eff: float
    j_eff: float


def rover_constants(model: mujoco.MjModel, name: str = "rover") -> RoverConstants:
    """Compute :class:`RoverConstants` from the compiled ``model`` (rover at a level rest pose)."""
    idx = rover_index(model, name)
    data = mujoco.MjData(model)
    q = idx.qpos_adr
    data.qpos[q : q + 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    data.qpos[q + 7 : q + 9] = 0.0
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    bodies = [
        b
        for b in range(model.nbody)
        if b == idx.frame_body or _has_ancestor(model, b, idx.frame_body)
    ]
    axle = data.site_xpos[idx.axle_site]
    mass = float(sum(model.body_mass[b] for b in bodies))
    jz = 0.0
    for b in bodies:
        rot = data.ximat[b].reshape(3, 3)
        inertia_world = rot @ np.diag(model.body_inertia[b]) @ rot.T
        dxy = data.xipos[b, :2] - axle[:2]
        jz += inertia_world[2, 2] + model.body_mass[b] * float(dxy @ dxy)
    spins = []
    for body, jnt, dof in zip(idx.wheel_bodies, idx.wheel_joints, idx.wheel_dofs, strict=True):
        rot = data.ximat[body].reshape(3, 3)
        inertia_world = rot @ np.diag(model.body_inertia[body]) @ rot.T
        axis = data.xaxis[jnt]
        spins.append(float(axis @ inertia_world @ axis) + float(model.dof_armature[dof]))
    i_spin = float(np.mean(spins))
    geom_r = model.geom(idx.prefix + "right_wheel_geom").id
    r = float(model.geom_size[geom_r, 0])
    wheel_y = [float(data.xpos[b, 1] - axle[1]) for b in idx.wheel_bodies]
    b_half = 0.5 * (abs(wheel_y[0]) + abs(wheel_y[1]))
    la = float(data.site_xpos[idx.offaxis_site, 0] - axle[0])
    com_x = float(data.subtree_com[idx.frame_body, 0] - axle[0])
    return RoverConstants(
        mass=mass,
        yaw_inertia=float(jz),
        spin_inertia=i_spin,
        wheel_radius=r,
        half_track=b_half,
        la=la,
        com_offset=com_x,
        m_eff=mass + 2.0 * i_spin / r**2,
        j_eff=float(jz) + 2.0 * i_spin * b_half**2 / r**2,
    )


def _has_ancestor(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        body = int(model.body_parentid[body])
        if body == ancestor:
            return True
    return False


def effective_parameters(model: mujoco.MjModel, name: str = "rover") -> tuple[float, float]:
    """``(M_eff, J_eff)`` of rover ``name`` from the compiled model, in kg and kg m^2.

    ``M_eff = M + 2 I_spin / r^2`` and ``J_eff = Jz + 2 I_spin b^2 / r^2``: the mass and yaw
    inertia the wheel torques see, including the wheels' spin inertia.
    """
    c = rover_constants(model, name)
    return c.m_eff, c.j_eff
