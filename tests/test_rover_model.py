"""The rover MJCF and its dm_control.mjcf composition: names, parameters, replay scenes."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from dm_control import mjcf

from harness.plants.rover_model import (
    ARENA_XML,
    ROVER_XML,
    RoverGeometry,
    build_scene,
    compile_scene,
    effective_parameters,
    rover_constants,
    rover_index,
    rover_mjcf,
)
from harness.video.scenes import RoverReplayScene

_NAMED_TAGS = (
    "body", "geom", "joint", "site", "camera", "light", "actuator", "texture", "material",
    "mesh", "sensor", "tendon",
)  # fmt: skip

_OBJ_COUNTS = {
    mujoco.mjtObj.mjOBJ_BODY: "nbody",
    mujoco.mjtObj.mjOBJ_JOINT: "njnt",
    mujoco.mjtObj.mjOBJ_GEOM: "ngeom",
    mujoco.mjtObj.mjOBJ_SITE: "nsite",
    mujoco.mjtObj.mjOBJ_CAMERA: "ncam",
    mujoco.mjtObj.mjOBJ_LIGHT: "nlight",
    mujoco.mjtObj.mjOBJ_ACTUATOR: "nu",
    mujoco.mjtObj.mjOBJ_TEXTURE: "ntex",
    mujoco.mjtObj.mjOBJ_MATERIAL: "nmat",
}


def _named(el: mjcf.Element) -> bool:
    """True when an element has its own name (attachment frames are named by namespace);
    dm_control gives unnamed elements identifiers like ``//unnamed_geom_0``."""
    ident = el.full_identifier
    return bool(ident) and "unnamed_" not in ident


def _two_rover_scene() -> tuple[mjcf.RootElement, mujoco.MjModel]:
    scene = build_scene(
        [RoverGeometry(), RoverGeometry(actuator_lag=0.03, caster_friction=0.2)],
        names=["unmodified", "corrected"],
        target=(0.5, -0.25),
    )
    return scene, compile_scene(scene)


def test_every_element_of_the_mjcf_tree_and_compiled_model_is_named() -> None:
    probe = mjcf.RootElement(model="probe")
    assert not _named(probe.worldbody.add("geom", size=[0.1]))  # the check can fail
    scene, model = _two_rover_scene()
    for tag in _NAMED_TAGS:
        for el in scene.find_all(tag):
            assert _named(el), f"unnamed <{tag}> in the scene tree: {el}"
    for raw in (ROVER_XML, ARENA_XML):  # the files themselves, before composition
        root = mjcf.from_path(str(raw))
        for tag in _NAMED_TAGS:
            for el in root.find_all(tag):
                assert _named(el), f"unnamed <{tag}> in {raw.name}"
    total = 0
    for obj, count in _OBJ_COUNTS.items():
        for i in range(getattr(model, count)):
            name = mujoco.mj_id2name(model, obj, i)
            if obj == mujoco.mjtObj.mjOBJ_BODY and i == 0:
                assert name == "world"
            assert name, f"unnamed {obj.name} #{i} in the compiled scene"
            total += 1
    # both rovers and the arena are present under their names
    for n in ("unmodified", "corrected"):
        rover_index(model, n)
        assert model.camera(f"{n}/tracking").id >= 0
    assert model.camera("overhead").id >= 0 and model.site("target").id >= 0
    assert total > 40


def test_target_marker_is_drawn_but_never_collides() -> None:
    _, model = _two_rover_scene()
    sid = model.site("target").id
    np.testing.assert_allclose(model.site_pos[sid][:2], [0.5, -0.25])
    # a site: MuJoCo never generates contacts for sites, so the marker cannot push a rover
    assert model.site_type[sid] == mujoco.mjtGeom.mjGEOM_CYLINDER


def test_default_geometry_reproduces_the_xml_file() -> None:
    """Rewriting rover.xml from RoverGeometry() must change nothing the file states."""
    arena = mjcf.from_path(str(ARENA_XML))
    frame = arena.attach(mjcf.from_path(str(ROVER_XML)))
    frame.add("freejoint", name="root")
    raw = compile_scene(arena)
    built = compile_scene(build_scene([RoverGeometry()], names=["rover"]))
    attrs = (
        "body_mass", "body_inertia", "body_pos", "geom_size", "geom_pos", "geom_friction",
        "geom_condim", "geom_solref", "dof_damping", "dof_frictionloss", "actuator_gear",
        "actuator_ctrlrange", "site_pos",
    )  # fmt: skip
    for attr in attrs:
        np.testing.assert_allclose(
            getattr(built, attr), getattr(raw, attr), atol=1e-12, err_msg=attr
        )


def test_effective_parameters_match_a_closed_form_computation() -> None:
    """M and Jz summed by hand from the geometry (box, disc, sphere inertias, parallel axes)."""
    g = RoverGeometry(ballast_x=-0.03)
    model = compile_scene(build_scene([g]))
    c = rover_constants(model)
    caster_m = 1000.0 * 4.0 / 3.0 * math.pi * g.caster_radius**3  # MuJoCo default density
    mass = g.chassis_mass + g.ballast_mass + 2 * g.wheel_mass + 2 * caster_m
    hx, hy, _ = g.chassis_half_size
    bx, by = 0.05, 0.08  # ballast half extents in harness/plants/mjcf/rover.xml
    r, w = g.wheel_radius, g.wheel_half_width
    jz = (
        g.chassis_mass * (hx**2 + hy**2) / 3.0
        + g.ballast_mass * ((bx**2 + by**2) / 3.0 + g.ballast_x**2)
        + 2 * g.wheel_mass * ((3 * r**2 + (2 * w) ** 2) / 12.0 + g.half_track**2)
        + 2 * caster_m * (0.4 * g.caster_radius**2 + g.caster_x**2)
    )
    i_spin = 0.5 * g.wheel_mass * r**2
    # compiled inertias are float64 of the same numbers: agreement to rounding
    assert c.mass == pytest.approx(mass, rel=1e-9)
    assert c.yaw_inertia == pytest.approx(jz, rel=1e-9)
    assert c.spin_inertia == pytest.approx(i_spin, rel=1e-9)
    assert c.com_offset == pytest.approx(g.ballast_mass * g.ballast_x / mass, rel=1e-9)
    m_eff, j_eff = effective_parameters(model)
    assert m_eff == pytest.approx(mass + 2 * i_spin / r**2, rel=1e-9)
    assert j_eff == pytest.approx(jz + 2 * i_spin * g.half_track**2 / r**2, rel=1e-9)
    assert (c.wheel_radius, c.half_track, c.la) == pytest.approx((r, g.half_track, g.la))


def test_parameter_variations_reach_the_compiled_model() -> None:
    g = RoverGeometry(
        wheel_damping=0.01, wheel_frictionloss=0.02, actuator_lag=0.05, gear=2.0,
        torque_limit=0.8, caster_friction=0.3, wheel_friction=0.7, la=0.15,
    )  # fmt: skip
    model = compile_scene(build_scene([g]))
    idx = rover_index(model)
    for dof in idx.wheel_dofs:
        assert model.dof_damping[dof] == pytest.approx(0.01)
        assert model.dof_frictionloss[dof] == pytest.approx(0.02)
    for a in idx.actuators:
        assert model.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_FILTER
        assert model.actuator_dynprm[a, 0] == pytest.approx(0.05)
        assert model.actuator_gear[a, 0] == pytest.approx(2.0)
        np.testing.assert_allclose(model.actuator_ctrlrange[a], [-0.4, 0.4])  # 0.8 N m / gear 2
    caster = model.geom("rover/front_caster_geom").id
    assert model.geom_condim[caster] == 3 and model.geom_friction[caster, 0] == pytest.approx(0.3)
    wheel = model.geom("rover/left_wheel_geom").id
    assert model.geom_friction[wheel, 0] == pytest.approx(0.7)
    assert model.geom_priority[wheel] > model.geom_priority[model.geom("floor").id]
    assert rover_constants(model).la == pytest.approx(0.15)
    assert model.na == 2  # one filter state per motor
    assert compile_scene(build_scene([RoverGeometry()])).na == 0  # no lag: no actuator state


def test_replay_scene_poses_each_rover_without_stepping() -> None:
    poses = []
    for y0, th in [(0.0, 0.0), (1.0, 0.5), (-1.0, -1.0)]:
        q = np.zeros(9)
        q[0], q[1] = 0.3, y0
        q[3], q[6] = np.cos(th / 2), np.sin(th / 2)
        q[7] = 2.0  # wheel angles are posed too
        poses.append(q)
    colors = [(1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 1.0), (0.0, 0.0, 1.0, 1.0)]
    scene = RoverReplayScene(colors)
    data = mujoco.MjData(scene.model)
    for k, q in enumerate(poses):
        scene.set_pose(data, k, q)
    mujoco.mj_forward(scene.model, data)
    la = RoverGeometry().la
    for k, q in enumerate(poses):
        th = 2 * math.atan2(q[6], q[3])
        np.testing.assert_allclose(
            data.site(f"rover{k}/offaxis_point").xpos[:2],
            [q[0] + la * math.cos(th), q[1] + la * math.sin(th)],
            atol=1e-12,
        )
    assert data.time == 0.0  # no physics was stepped
    rgba = {
        tuple(scene.model.geom_rgba[scene.model.geom(f"rover{k}/chassis_geom").id])
        for k in range(3)
    }
    assert rgba == {tuple(c) for c in colors}
    with pytest.raises(ValueError, match=r"rover qpos must have 9 entries, got 7"):
        scene.set_pose(data, 0, np.zeros(7))


def test_invalid_geometry_is_rejected_with_a_named_message() -> None:
    with pytest.raises(ValueError, match=r"RoverGeometry.wheel_radius must be .* > 0, got -0.1"):
        RoverGeometry(wheel_radius=-0.1)
    with pytest.raises(ValueError, match="wheels overlap the chassis"):
        RoverGeometry(half_track=0.15)
    with pytest.raises(ValueError, match="wheel_damping must be a finite number >= 0"):
        RoverGeometry(wheel_damping=float("nan"))
    with pytest.raises(ValueError, match="names must be 2 distinct strings"):
        build_scene([RoverGeometry(), RoverGeometry()], names=["a", "a"])
    with pytest.raises(ValueError, match="rover name must be non-empty without '/'"):
        rover_mjcf(name="a/b")
    with pytest.raises(ValueError, match="no rover named 'ghost'"):
        rover_index(compile_scene(build_scene([RoverGeometry()])), "ghost")
