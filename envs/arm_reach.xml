<!--
  arm_reach: the cfjax arm (arm.xml) reaching a target point. No contacts at all: the floor
  is visual only and the target is a mocap body whose pose lives in mjx.Data.mocap_pos.
  timestep x substeps (set by the env config, default 0.01 s x 10) gives the 10 Hz control step.
  Constraints are disabled (there are no contacts, and the servo targets are clipped to the
  joint ranges, so joint-limit constraints would only cost solver time: with random actions
  they made MJX ~3x slower).
-->
<mujoco model="arm_reach">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" iterations="4" ls_iterations="8">
    <flag eulerdamp="disable" constraint="disable"/>
  </option>
  <include file="arm.xml"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.55 0.6 0.55 1"/>
    <body name="target" mocap="true" pos="0.4 0 0.2">
      <geom name="target_geom" type="sphere" size="0.015" rgba="1 0.2 0.2 0.6"/>
    </body>
  </worldbody>
</mujoco>
