<!--
  Multi-stage Meta-World scene for duskill_mjx, written for this project.

  A Sawyer 7-DoF arm (Sawyer link offsets and joint ranges) whose hand follows a
  mocap target through a weld, a two-finger gripper, a table whose top is z = 0,
  and the four objects of the paper's sub-tasks laid out so that each is reachable
  and none blocks another:

      x = -0.45 .. -0.20   door (hinge at its left edge, opens towards the robot)
      x ~ -0.07            button (pressed along +y)
      x ~  0.12            drawer (starts pulled out, closed along +y)
      x ~  0.35            puck, slid along +y into its goal region

  The bases of the drawer, the button and the door are fixed bodies whose positions
  (body_pos) envs.MultiStageEnv sets per lane from the layout drawn at reset, in the
  model it hands to every mjx.kinematics and mjx.step. They are not mocap bodies:
  MJX 3.17's kinematics places a mocap body's children by the model's body_pos, not by
  mocap_pos, so a drawer on a mocap base would stay where the file puts it.
  Collisions: every geom has contype = conaffinity = 0 and only the
  explicit <pair>s below are computed (fingers against each object part they push).
  The puck slides on the table through two slide joints whose dry friction
  (frictionloss = mu m g) stands for the puck-table contact.
  Physics options (timestep, solver iterations) are overridden by envs.EnvConfig.
-->
<mujoco model="duskill_multistage">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.00625" integrator="Euler" cone="pyramidal" jacobian="dense"
          solver="Newton" iterations="4" ls_iterations="8" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>
  <size nuser_actuator="0"/>

  <visual>
    <global offwidth="640" offheight="480" azimuth="90" elevation="-35"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001"
          solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="link">
      <geom type="capsule" rgba="0.55 0.08 0.08 1"/>
      <joint type="hinge" axis="0 0 1" damping="10" armature="0.1"/>
    </default>
    <default class="finger">
      <geom type="capsule" size="0.01" rgba="0.2 0.2 0.2 1"/>
      <joint type="slide" axis="-1 0 0" damping="1000" armature="100"/>
    </default>
    <default class="visual">
      <geom rgba="0.7 0.7 0.7 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.35 0.25" rgb2="0.5 0.4 0.3"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 4"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.9 0.9 1" rgb2="0.5 0.6 0.7"
             width="64" height="64"/>
  </asset>

  <worldbody>
    <light pos="0 0.4 1.5" dir="0 0.3 -1" diffuse="0.6 0.6 0.6"/>
    <body name="scene_center" pos="-0.02 0.74 0.05"/>
    <camera name="front" mode="targetbody" target="scene_center" pos="0.85 0.05 0.75"/>
    <camera name="top" pos="0 0.65 1.6" xyaxes="1 0 0 0 1 0"/>

    <!-- table: visual only (nothing but the puck touches it, and the puck rides on slides) -->
    <geom name="table" type="box" pos="0 0.70 -0.025" size="0.65 0.40 0.025" material="table"/>
    <geom name="pedestal" type="cylinder" pos="0 0.05 -0.40" size="0.12 0.40" rgba="0.2 0.2 0.2 1"/>

    <!-- Sawyer arm: link offsets and joint ranges of the Sawyer URDF / Meta-World xyz_base -->
    <body name="right_arm_base_link" pos="0 0.05 0">
      <inertial pos="0 0 0.05" mass="2.0" diaginertia="0.01 0.01 0.01"/>
      <geom class="link" fromto="0 0 0 0 0 0.08" size="0.08"/>
      <body name="right_l0" pos="0 0 0.08" gravcomp="1">
        <inertial pos="0.024 0.01 0.15" mass="5.3" diaginertia="0.07 0.06 0.02"/>
        <joint name="right_j0" class="link" range="-3.0503 3.0503"/>
        <geom class="link" fromto="0 0 0 0 0 0.25" size="0.07"/>
        <geom class="link" fromto="0 0 0.237 0.081 0 0.237" size="0.06"/>
        <body name="right_l1" pos="0.081 0.05 0.237" quat="0.5 -0.5 0.5 0.5" gravcomp="1">
          <inertial pos="0 -0.05 0.1" mass="4.5" diaginertia="0.04 0.04 0.01"/>
          <joint name="right_j1" class="link" range="-3.8 -0.5"/>
          <geom class="link" fromto="0 0 0 0 -0.14 0.1425" size="0.06"/>
          <body name="right_l2" pos="0 -0.14 0.1425" quat="0.707107 0.707107 0 0" gravcomp="1">
            <inertial pos="0 -0.02 0.13" mass="1.7" diaginertia="0.03 0.03 0.003"/>
            <joint name="right_j2" class="link" range="-3.0426 3.0426"/>
            <geom class="link" fromto="0 0 0 0 -0.042 0.26" size="0.055"/>
            <body name="right_l3" pos="0 -0.042 0.26" quat="0.707107 -0.707107 0 0" gravcomp="1">
              <inertial pos="0 -0.06 -0.06" mass="2.5" diaginertia="0.02 0.02 0.005"/>
              <joint name="right_j3" class="link" range="-3.0439 3.0439"/>
              <geom class="link" fromto="0 0 0 0 -0.125 -0.1265" size="0.055"/>
              <body name="right_l4" pos="0 -0.125 -0.1265" quat="0.707107 0.707107 0 0" gravcomp="1">
                <inertial pos="0 0.01 0.14" mass="1.1" diaginertia="0.03 0.03 0.002"/>
                <joint name="right_j4" class="link" range="-2.9761 2.9761"/>
                <geom class="link" fromto="0 0 0 0 0.031 0.275" size="0.045"/>
                <body name="right_l5" pos="0 0.031 0.275" quat="0.707107 -0.707107 0 0" gravcomp="1">
                  <inertial pos="0 -0.05 0.05" mass="1.6" diaginertia="0.005 0.005 0.003"/>
                  <joint name="right_j5" class="link" range="-2.9761 2.9761"/>
                  <geom class="link" fromto="0 0 0 0 -0.11 0.1053" size="0.045"/>
                  <body name="right_l6" pos="0 -0.11 0.1053" quat="0.0616248 0.0616248 -0.704416 0.704416" gravcomp="1">
                    <inertial pos="0 0 0.02" mass="0.3" diaginertia="0.0004 0.0004 0.0004"/>
                    <joint name="right_j6" class="link" range="-4.7124 4.7124"/>
                    <geom class="link" fromto="0 0 0 0 0 0.03" size="0.04"/>
                    <!-- hand: origin at the tool centre point between the fingertips, world-aligned
                         when the gripper points down (the weld holds that orientation) -->
                    <body name="hand" pos="0 0 0.16" quat="0 1 0 0" gravcomp="1">
                      <inertial pos="0 0 0.08" mass="0.5" diaginertia="0.001 0.001 0.001"/>
                      <geom name="hand_palm" type="box" pos="0 0 0.085" size="0.055 0.02 0.015" rgba="0.2 0.2 0.2 1"/>
                      <geom type="cylinder" pos="0 0 0.12" size="0.03 0.025" rgba="0.3 0.3 0.3 1"/>
                      <site name="tcp" pos="0 0 0" size="0.008" rgba="1 1 0 1"/>
                      <body name="right_finger" pos="0.045 0 0" gravcomp="1">
                        <inertial pos="0 0 0.03" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                        <joint name="r_close" class="finger" range="0 0.035"/>
                        <geom name="right_pad" class="finger" fromto="0 0 0 0 0 0.07"/>
                      </body>
                      <body name="left_finger" pos="-0.045 0 0" gravcomp="1">
                        <inertial pos="0 0 0.03" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                        <joint name="l_close" class="finger" range="-0.035 0"/>
                        <geom name="left_pad" class="finger" fromto="0 0 0 0 0 0.07"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- mocap target of the hand (Meta-World's control) -->
    <body name="mocap" mocap="true" pos="0 0.6 0.2">
      <geom type="sphere" size="0.005" rgba="0 1 0 0.3"/>
    </body>

    <!-- slide puck: the puck rides on two slide joints on the table (z fixed) -->
    <body name="puck" pos="0 0 0.015">
      <inertial pos="0 0 0" mass="0.1" diaginertia="0.00004 0.00004 0.00006"/>
      <joint name="puck_x" type="slide" axis="1 0 0" damping="0.5" frictionloss="0.3"/>
      <joint name="puck_y" type="slide" axis="0 1 0" damping="0.5" frictionloss="0.3"/>
      <geom name="puck" type="cylinder" size="0.035 0.015" rgba="0.1 0.3 0.9 1"/>
      <site name="puck" pos="0 0 0" size="0.005"/>
    </body>
    <!-- puck goal region (visual; its radius is the success threshold 0.07) -->
    <body name="puck_goal" mocap="true" pos="0.35 0.82 0">
      <geom type="cylinder" size="0.07 0.001" rgba="0.1 0.8 0.1 0.35"/>
    </body>

    <!-- drawer: cabinet on a base placed per lane; the drawer slides along -y when opened -->
    <body name="drawer_base" pos="0.12 0.90 0">
      <geom class="visual" type="box" pos="0 0 0.06" size="0.1 0.08 0.06" rgba="0.55 0.4 0.25 1"/>
      <body name="drawer" pos="0 -0.08 0">
        <inertial pos="0 0.07 0.05" mass="0.5" diaginertia="0.002 0.002 0.002"/>
        <joint name="drawer_slide" type="slide" axis="0 -1 0" range="0 0.16" damping="2"/>
        <geom class="visual" type="box" pos="0 0.075 0.05" size="0.085 0.075 0.04" rgba="0.75 0.6 0.4 1"/>
        <geom class="visual" type="box" pos="0 -0.002 0.05" size="0.092 0.004 0.045" rgba="0.7 0.55 0.35 1"/>
        <geom name="drawer_handle" type="capsule" fromto="-0.06 -0.03 0.06 0.06 -0.03 0.06" size="0.012" rgba="0.2 0.2 0.2 1"/>
        <geom class="visual" type="capsule" fromto="-0.05 -0.03 0.06 -0.05 0 0.06" size="0.006"/>
        <geom class="visual" type="capsule" fromto="0.05 -0.03 0.06 0.05 0 0.06" size="0.006"/>
        <site name="drawer_handle" pos="0 -0.03 0.06" size="0.005"/>
      </body>
    </body>

    <!-- button: a box on a base placed per lane; the cap is pressed along +y against a spring -->
    <body name="button_base" pos="-0.07 0.93 0">
      <geom class="visual" type="box" pos="0 0 0.1" size="0.06 0.04 0.1" rgba="0.8 0.75 0.1 1"/>
      <body name="button" pos="0 -0.04 0.115">
        <inertial pos="0 -0.02 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
        <joint name="button_slide" type="slide" axis="0 1 0" range="0 0.05" stiffness="2" damping="1"/>
        <geom name="button_cap" type="box" pos="0 -0.025 0" size="0.025 0.025 0.025" rgba="0.9 0.1 0.1 1"/>
        <site name="button_cap" pos="0 -0.05 0" size="0.005"/>
      </body>
    </body>

    <!-- door: hinge at the left edge on a base placed per lane; opening is a negative angle -->
    <body name="door_base" pos="-0.45 0.90 0">
      <geom class="visual" type="box" pos="0 0.02 0.15" size="0.015 0.015 0.15" rgba="0.4 0.3 0.2 1"/>
      <body name="door" pos="0 0 0">
        <inertial pos="0.12 0 0.15" mass="1.0" diaginertia="0.02 0.02 0.02"/>
        <joint name="door_hinge" type="hinge" axis="0 0 1" range="-2 0" damping="2"/>
        <geom class="visual" type="box" pos="0.125 0 0.15" size="0.125 0.01 0.14" rgba="0.6 0.45 0.3 1"/>
        <geom name="door_handle" type="capsule" fromto="0.22 -0.05 0.10 0.22 -0.05 0.20" size="0.012" rgba="0.2 0.2 0.2 1"/>
        <geom class="visual" type="capsule" fromto="0.22 -0.05 0.11 0.22 0 0.11" size="0.006"/>
        <geom class="visual" type="capsule" fromto="0.22 -0.05 0.19 0.22 0 0.19" size="0.006"/>
        <site name="door_handle" pos="0.22 -0.05 0.15" size="0.005"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <pair geom1="right_pad" geom2="puck"/>
    <pair geom1="left_pad" geom2="puck"/>
    <pair geom1="right_pad" geom2="drawer_handle"/>
    <pair geom1="left_pad" geom2="drawer_handle"/>
    <pair geom1="right_pad" geom2="button_cap"/>
    <pair geom1="left_pad" geom2="button_cap"/>
    <pair geom1="right_pad" geom2="door_handle"/>
    <pair geom1="left_pad" geom2="door_handle"/>
  </contact>

  <equality>
    <weld name="hand_weld" body1="mocap" body2="hand" relpose="0 0 0 1 0 0 0" solref="0.02 1"/>
  </equality>

  <actuator>
    <position name="r_close" joint="r_close" kp="400" ctrlrange="-1 1"/>
    <position name="l_close" joint="l_close" kp="400" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
