<!--
  arm_insert: the cfjax arm (arm.xml) picks a block and inserts it into one of three tight
  fixtures (red, green, blue square pockets). Fixtures are mocap bodies (their poses live in
  mjx.Data.mocap_pos / mocap_quat, so the env can place or randomise them per episode).
  The sizes below are the defaults; the env rewrites block size, wall positions (clearance)
  and wall height from its config before compiling.

  Contacts: nothing collides by default (contype = conaffinity = 0 everywhere); only the
  explicit pairs below are checked: finger pads - block (condim 4), block - floor,
  block - fixture walls. max_geom_pairs keeps the 4 nearest block-wall pairs per step and
  max_contact_points caps the contacts per condim group (MJX custom numerics).
-->
<mujoco model="arm_insert">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" iterations="6" ls_iterations="8"
    cone="pyramidal" impratio="1">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric name="max_geom_pairs" data="4"/>
    <numeric name="max_contact_points" data="12"/>
  </custom>
  <include file="arm.xml"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <default class="wall">
      <geom type="box"/>
    </default>
    <default class="block_wall">
      <pair condim="3" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    </default>
    <default class="pad_block">
      <pair condim="4" friction="1.5 1.5 0.01 0.0001 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.55 0.6 0.55 1"/>
    <body name="block" pos="0.35 0 0.03">
      <freejoint name="block"/>
      <geom name="block" type="box" size="0.02 0.02 0.03" density="600"
        rgba="0.9 0.75 0.3 1"/>
    </body>
    <body name="red_fixture" mocap="true" pos="0.35 0.3 0">
      <geom name="red_base" type="box" pos="0 0 0.0005" size="0.034 0.034 0.0005"
        rgba="0.85 0.15 0.15 1"/>
      <geom name="red_wall0" class="wall" pos="0.026 0 0.0125" size="0.004 0.03 0.0125" rgba="0.85 0.15 0.15 1"/>
      <geom name="red_wall1" class="wall" pos="-0.026 0 0.0125" size="0.004 0.03 0.0125" rgba="0.85 0.15 0.15 1"/>
      <geom name="red_wall2" class="wall" pos="0 0.026 0.0125" size="0.03 0.004 0.0125" rgba="0.85 0.15 0.15 1"/>
      <geom name="red_wall3" class="wall" pos="0 -0.026 0.0125" size="0.03 0.004 0.0125" rgba="0.85 0.15 0.15 1"/>
    </body>
    <body name="green_fixture" mocap="true" pos="0.35 -0.3 0">
      <geom name="green_base" type="box" pos="0 0 0.0005" size="0.034 0.034 0.0005"
        rgba="0.15 0.7 0.2 1"/>
      <geom name="green_wall0" class="wall" pos="0.026 0 0.0125" size="0.004 0.03 0.0125" rgba="0.15 0.7 0.2 1"/>
      <geom name="green_wall1" class="wall" pos="-0.026 0 0.0125" size="0.004 0.03 0.0125" rgba="0.15 0.7 0.2 1"/>
      <geom name="green_wall2" class="wall" pos="0 0.026 0.0125" size="0.03 0.004 0.0125" rgba="0.15 0.7 0.2 1"/>
      <geom name="green_wall3" class="wall" pos="0 -0.026 0.0125" size="0.03 0.004 0.0125" rgba="0.15 0.7 0.2 1"/>
    </body>
    <body name="blue_fixture" mocap="true" pos="0.56 0.0 0">
      <geom name="blue_base" type="box" pos="0 0 0.0005" size="0.034 0.034 0.0005"
        rgba="0.15 0.3 0.85 1"/>
      <geom name="blue_wall0" class="wall" pos="0.026 0 0.0125" size="0.004 0.03 0.0125" rgba="0.15 0.3 0.85 1"/>
      <geom name="blue_wall1" class="wall" pos="-0.026 0 0.0125" size="0.004 0.03 0.0125" rgba="0.15 0.3 0.85 1"/>
      <geom name="blue_wall2" class="wall" pos="0 0.026 0.0125" size="0.03 0.004 0.0125" rgba="0.15 0.3 0.85 1"/>
      <geom name="blue_wall3" class="wall" pos="0 -0.026 0.0125" size="0.03 0.004 0.0125" rgba="0.15 0.3 0.85 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="pad_left" geom2="block" class="pad_block"/>
    <pair geom1="pad_right" geom2="block" class="pad_block"/>
    <pair geom1="floor" geom2="block" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>
    <pair geom1="block" geom2="red_wall0" class="block_wall"/>
    <pair geom1="block" geom2="red_wall1" class="block_wall"/>
    <pair geom1="block" geom2="red_wall2" class="block_wall"/>
    <pair geom1="block" geom2="red_wall3" class="block_wall"/>
    <pair geom1="block" geom2="green_wall0" class="block_wall"/>
    <pair geom1="block" geom2="green_wall1" class="block_wall"/>
    <pair geom1="block" geom2="green_wall2" class="block_wall"/>
    <pair geom1="block" geom2="green_wall3" class="block_wall"/>
    <pair geom1="block" geom2="blue_wall0" class="block_wall"/>
    <pair geom1="block" geom2="blue_wall1" class="block_wall"/>
    <pair geom1="block" geom2="blue_wall2" class="block_wall"/>
    <pair geom1="block" geom2="blue_wall3" class="block_wall"/>
  </contact>
</mujoco>
