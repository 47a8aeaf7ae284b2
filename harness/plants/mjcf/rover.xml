<!--
  Differential-drive rover: the "real" plant of the MuJoCo experiments.

  This file holds the default rover; harness/rover_model.py loads it with dm_control.mjcf,
  rewrites every parameter below from a RoverGeometry and attaches one or several copies
  (each on its own free joint) to models/arena.xml. The body frame: x forward, y left,
  z up; the chassis body origin is the axle midpoint.

  | parameter            | element / attribute                           | default  | unit      |
  |======================|===============================================|==========|===========|
  | chassis half size    | geom chassis_geom size                        | .2 .15 .04 | m       |
  | chassis mass         | geom chassis_geom mass                        | 2.5      | kg        |
  | ballast mass         | geom ballast_geom mass                        | 1.5      | kg        |
  | ballast x position   | geom ballast_geom pos[0] (ahead of the axle)  | 0.0      | m         |
  | wheel radius r       | geom *_wheel_geom size[0], body z             | 0.06     | m         |
  | wheel half width     | geom *_wheel_visual size[1]                   | 0.012    | m         |
  | wheel mass           | inertial of *_wheel body                      | 0.25     | kg        |
  | half track b         | body *_wheel pos[1]                           | 0.17     | m         |
  | off-axis distance La | site offaxis_point pos[0]                     | 0.2      | m         |
  | caster radius        | geom *_caster_geom size                       | 0.02     | m         |
  | caster x position    | geom *_caster_geom pos[0] (+/-)               | 0.16     | m         |
  | caster ground gap    | geom *_caster_geom pos[2]                     | 0.0      | m         |
  | wheel friction       | geom *_wheel_geom friction[0] (priority 1)    | 1.0      | -         |
  | caster time constant | geom *_caster_geom solref[0] (sprung caster)  | 0.1      | s         |
  | caster friction      | geom *_caster_geom friction[0], condim        | 0 (condim 1) | -     |
  | bearing damping      | joint *_wheel damping                         | 0.0      | N m s/rad |
  | bearing frictionloss | joint *_wheel frictionloss                    | 0.0      | N m       |
  | actuator lag         | actuator *_motor dynprm[0] (dyntype filter)   | 0 (none) | s         |
  | gear                 | actuator *_motor gear                         | 1.0      | -         |
  | wheel torque limit   | actuator *_motor ctrlrange * gear             | 0.6      | N m       |
-->
<mujoco model="rover">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="rover">
      <geom rgba="0.20 0.45 0.80 1"/>
      <default class="wheel_collision">
        <geom type="sphere" size="0.06" priority="1" condim="3" friction="1.0 0.005 0.0001"
              rgba="0.1 0.1 0.1 0" group="3"/>
      </default>
      <default class="wheel_visual">
        <geom type="cylinder" size="0.06 0.012" euler="1.5707963267948966 0 0"
              contype="0" conaffinity="0" mass="0" group="1" rgba="0.15 0.15 0.15 1"/>
      </default>
      <default class="caster">
        <geom type="sphere" size="0.02" priority="2" condim="1" friction="0 0 0"
              solref="0.1 1" rgba="0.7 0.7 0.7 1"/>
      </default>
      <default class="wheel_joint">
        <joint type="hinge" axis="0 1 0" damping="0" frictionloss="0" armature="0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="chassis" pos="0 0 0.06" childclass="rover">
      <geom name="chassis_geom" type="box" size="0.2 0.15 0.04" pos="0 0 0.0" mass="2.5"/>
      <geom name="ballast_geom" type="box" size="0.05 0.08 0.015" pos="0 0 0.055" mass="1.5"
            rgba="0.35 0.35 0.35 1"/>
      <geom name="front_caster_geom" class="caster" pos="0.16 0 -0.04"/>
      <geom name="rear_caster_geom" class="caster" pos="-0.16 0 -0.04"/>
      <site name="offaxis_point" pos="0.2 0 0" size="0.015" rgba="1 0.8 0 1"/>
      <site name="axle_center" pos="0 0 0" size="0.01" rgba="1 1 1 1"/>
      <camera name="tracking" mode="trackcom" pos="-1.2 0 0.8" xyaxes="0 -1 0 0.6 0 0.8"/>
      <body name="right_wheel" pos="0 -0.17 0">
        <inertial pos="0 0 0" mass="0.25" diaginertia="0.000237 0.00045 0.000237"/>
        <joint name="right_wheel" class="wheel_joint"/>
        <geom name="right_wheel_geom" class="wheel_collision"/>
        <geom name="right_wheel_visual" class="wheel_visual"/>
      </body>
      <body name="left_wheel" pos="0 0.17 0">
        <inertial pos="0 0 0" mass="0.25" diaginertia="0.000237 0.00045 0.000237"/>
        <joint name="left_wheel" class="wheel_joint"/>
        <geom name="left_wheel_geom" class="wheel_collision"/>
        <geom name="left_wheel_visual" class="wheel_visual"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="right_motor" joint="right_wheel" gear="1" ctrlrange="-0.6 0.6"
             gainprm="1" biastype="none"/>
    <general name="left_motor" joint="left_wheel" gear="1" ctrlrange="-0.6 0.6"
             gainprm="1" biastype="none"/>
  </actuator>
</mujoco>
