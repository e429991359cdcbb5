<!--
  arm_chain: the cfjax arm (arm.xml) at a tabletop with a red and a blue block, a green zone
  (a floor marking), a slider (a panel on a rail with a handle on top) and a spring-loaded
  button. A CALVIN-style chain of five instructed subtasks per episode (envs/arm_chain.py).

  Contacts: nothing collides by default (contype = conaffinity = 0 everywhere); only the
  explicit pairs below are checked: finger pads - blocks (condim 4), blocks - floor,
  red - blue, finger pads - slider handle, finger pads - button cap. The zone is visual only
  (a block in it rests on the floor). The slider's panel and the button's cap move along one
  slide joint each, so gravity never moves them and they need no floor contact.
-->
<mujoco model="arm_chain">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" iterations="6" ls_iterations="8"
    cone="pyramidal" impratio="1">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric name="max_contact_points" data="12"/>
  </custom>
  <include file="arm.xml"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <default class="pad_object">
      <pair condim="4" friction="1.5 1.5 0.01 0.0001 0.0001"/>
    </default>
    <default class="push">
      <pair condim="3" friction="0.5 0.5 0.005 0.0001 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <light pos="0.8 -0.8 1.2" dir="-0.5 0.5 -0.8" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.55 0.6 0.55 1"/>
    <geom name="zone" type="box" pos="0.30 -0.30 0.0005" size="0.05 0.05 0.0005"
      rgba="0.15 0.7 0.2 1"/>
    <body name="red_block" pos="0.35 0.08 0.02">
      <freejoint name="red_block"/>
      <geom name="red_block" type="box" size="0.02 0.02 0.02" density="600"
        rgba="0.85 0.15 0.15 1"/>
    </body>
    <body name="blue_block" pos="0.35 -0.08 0.02">
      <freejoint name="blue_block"/>
      <geom name="blue_block" type="box" size="0.02 0.02 0.02" density="600"
        rgba="0.15 0.3 0.85 1"/>
    </body>
    <geom name="rail" type="box" pos="0.55 0.17 0.002" size="0.05 0.10 0.002"
      rgba="0.4 0.35 0.3 1"/>
    <body name="slider" pos="0.55 0.12 0.014">
      <joint name="slider" type="slide" axis="0 1 0" range="0 0.10" damping="30"
        frictionloss="0.5" armature="0.1"/>
      <geom name="slider_panel" type="box" size="0.045 0.03 0.01" density="400"
        rgba="0.75 0.6 0.4 1"/>
      <geom name="handle" type="box" pos="0 0 0.03" size="0.008 0.008 0.02" density="400"
        rgba="0.3 0.2 0.15 1"/>
    </body>
    <geom name="button_base" type="box" pos="0.48 -0.17 0.01" size="0.03 0.03 0.01"
      rgba="0.3 0.3 0.32 1"/>
    <body name="button" pos="0.48 -0.17 0.025">
      <joint name="button" type="slide" axis="0 0 1" range="-0.015 0" stiffness="150" armature="0.3"
        springref="0" damping="3"/>
      <geom name="button_cap" type="box" size="0.018 0.018 0.005" density="2000"
        rgba="0.95 0.85 0.1 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="pad_left" geom2="red_block" class="pad_object"/>
    <pair geom1="pad_right" geom2="red_block" class="pad_object"/>
    <pair geom1="pad_left" geom2="blue_block" class="pad_object"/>
    <pair geom1="pad_right" geom2="blue_block" class="pad_object"/>
    <pair geom1="floor" geom2="red_block" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>
    <pair geom1="floor" geom2="blue_block" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>
    <pair geom1="red_block" geom2="blue_block" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>
    <pair geom1="pad_left" geom2="handle" class="push"/>
    <pair geom1="pad_right" geom2="handle" class="push"/>
    <pair geom1="pad_left" geom2="button_cap" class="push"/>
    <pair geom1="pad_right" geom2="button_cap" class="push"/>
  </contact>
</mujoco>
