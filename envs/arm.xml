<!--
  cfjax 6-DoF arm with a parallel-jaw gripper, built from primitive geoms only.

  Included by arm_reach.xml and arm_insert.xml (they set <option> and add the task objects).
  Kinematics (zero configuration: arm straight up, tool pointing up):
    base_yaw (z) -> shoulder (y) -> upper arm 0.35 m -> elbow (y) -> forearm 0.15 m
    -> forearm_roll (z) -> 0.15 m -> wrist_pitch (y) -> 0.06 m -> tool_roll (z) -> hand.
  Shoulder axis at z = 0.25 m. The "tcp" site sits between the finger pads, 0.145 m from the
  wrist_pitch axis; its z axis is the approach direction, its y axis the closing direction.
  Every geom here is visual only (contype = conaffinity = 0): the task files add explicit
  <pair>s for the few contacts they need (finger pads - block), so the arm itself never
  collides with anything (MJX is fast because of that).
  Bodies carry gravcomp="1" (ideal gravity compensation, as a torque-controlled arm would
  have), so the joint position servos track their targets without static sag.
-->
<mujoco model="arm">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <geom contype="0" conaffinity="0" density="800"/>
    <default class="arm">
      <joint type="hinge" damping="2" armature="0.05" limited="true"/>
      <position ctrllimited="true" forcelimited="true"/>
      <geom rgba="0.80 0.80 0.82 1"/>
    </default>
    <default class="finger">
      <joint type="slide" damping="5" armature="0.01" limited="true" range="0 0.04"/>
      <position ctrllimited="true" ctrlrange="0 0.04" forcelimited="true" forcerange="-12 12"
        kp="300" kv="8"/>
      <geom type="box" rgba="0.2 0.2 0.22 1" density="1500"/>
    </default>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0">
      <geom name="base_geom" type="capsule" fromto="0 0 0 0 0 0.12" size="0.06"
        rgba="0.3 0.3 0.32 1"/>
      <body name="link1" pos="0 0 0.12" gravcomp="1">
        <joint name="base_yaw" class="arm" axis="0 0 1" range="-2.6 2.6"/>
        <geom name="link1_geom" class="arm" type="capsule" fromto="0 0 0 0 0 0.13" size="0.05"/>
        <body name="link2" pos="0 0 0.13" gravcomp="1">
          <joint name="shoulder" class="arm" axis="0 1 0" range="-1.8 1.8"/>
          <geom name="link2_geom" class="arm" type="capsule" fromto="0 0 0 0 0 0.35" size="0.04"/>
          <body name="link3" pos="0 0 0.35" gravcomp="1">
            <joint name="elbow" class="arm" axis="0 1 0" range="-2.6 2.6"/>
            <geom name="link3_geom" class="arm" type="capsule" fromto="0 0 0 0 0 0.15"
              size="0.035"/>
            <body name="link4" pos="0 0 0.15" gravcomp="1">
              <joint name="forearm_roll" class="arm" axis="0 0 1" range="-2.6 2.6"/>
              <geom name="link4_geom" class="arm" type="capsule" fromto="0 0 0 0 0 0.15"
                size="0.03"/>
              <body name="link5" pos="0 0 0.15" gravcomp="1">
                <joint name="wrist_pitch" class="arm" axis="0 1 0" range="-2.4 2.4"/>
                <geom name="link5_geom" class="arm" type="capsule" fromto="0 0 0 0 0 0.05"
                  size="0.028"/>
                <body name="hand" pos="0 0 0.06" gravcomp="1">
                  <joint name="tool_roll" class="arm" axis="0 0 1" range="-3.0 3.0"/>
                  <geom name="palm" class="arm" type="box" pos="0 0 0.025" size="0.02 0.06 0.012"
                    rgba="0.25 0.25 0.27 1"/>
                  <site name="tcp" pos="0 0 0.085" size="0.006" rgba="1 0.5 0 1"/>
                  <body name="finger_left" pos="0 0 0.05" gravcomp="1">
                    <joint name="finger_left" class="finger" axis="0 1 0"/>
                    <geom name="pad_left" class="finger" pos="0 0.006 0.035"
                      size="0.012 0.006 0.015"/>
                    <geom name="finger_left_link" class="finger" pos="0 0.006 0.004"
                      size="0.008 0.004 0.016"/>
                  </body>
                  <body name="finger_right" pos="0 0 0.05" gravcomp="1">
                    <joint name="finger_right" class="finger" axis="0 -1 0"/>
                    <geom name="pad_right" class="finger" pos="0 -0.006 0.035"
                      size="0.012 0.006 0.015"/>
                    <geom name="finger_right_link" class="finger" pos="0 -0.006 0.004"
                      size="0.008 0.004 0.016"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="base_yaw" class="arm" joint="base_yaw" ctrlrange="-2.6 2.6"
      kp="400" kv="40" forcerange="-150 150"/>
    <position name="shoulder" class="arm" joint="shoulder" ctrlrange="-1.8 1.8"
      kp="600" kv="60" forcerange="-200 200"/>
    <position name="elbow" class="arm" joint="elbow" ctrlrange="-2.6 2.6"
      kp="400" kv="30" forcerange="-150 150"/>
    <position name="forearm_roll" class="arm" joint="forearm_roll" ctrlrange="-2.6 2.6"
      kp="100" kv="6" forcerange="-50 50"/>
    <position name="wrist_pitch" class="arm" joint="wrist_pitch" ctrlrange="-2.4 2.4"
      kp="100" kv="5" forcerange="-50 50"/>
    <position name="tool_roll" class="arm" joint="tool_roll" ctrlrange="-3.0 3.0"
      kp="60" kv="3" forcerange="-30 30"/>
    <position name="finger_left" class="finger" joint="finger_left"/>
    <position name="finger_right" class="finger" joint="finger_right"/>
  </actuator>
</mujoco>
