<!--
  Arena for the rover experiments: ground plane, light, an overhead camera framing the
  motion area, and the target marker (a site: drawn, never in contact). Rovers are
  attached by harness/rover_model.py (dm_control.mjcf), each under its own namespace.

  | parameter             | element / attribute                  | default | unit |
  |=======================|======================================|=========|======|
  | physics step dt       | option timestep                      | 0.002   | s    |
  | floor half size       | geom floor size[0:2]                 | 4 4     | m    |
  | floor friction        | geom floor friction (priority 0)     | 1.0     | -    |
  | target position       | site target pos[0:2]                 | 0 0     | m    |
  | overhead camera height| camera overhead pos[2]               | 9.0     | m    |
  | overhead camera fovy  | camera overhead fovy                 | 45      | deg  |
  | gravity               | option gravity                       | 0 0 -9.81 | m/s^2 |
-->
<mujoco model="arena">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <texture name="grid_texture" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.82 0.84 0.86" rgb2="0.72 0.74 0.76"/>
    <material name="grid_material" texture="grid_texture" texrepeat="8 8" reflectance="0.05"/>
    <texture name="sky_texture" type="skybox" builtin="gradient" width="64" height="64"
             rgb1="0.6 0.7 0.8" rgb2="0.95 0.95 0.95"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 12" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"
           castshadow="true"/>
    <geom name="floor" type="plane" size="4 4 0.05" material="grid_material"
          friction="1.0 0.005 0.0001" condim="3"/>
    <site name="target" type="cylinder" pos="0 0 0.001" size="0.08 0.001"
          rgba="0.9 0.1 0.1 0.8"/>
    <camera name="overhead" mode="fixed" pos="0 0 9.0" fovy="45"/>
  </worldbody>
</mujoco>
