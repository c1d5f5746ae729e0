<!--
  Contact task for awp_rl: wipe a row of marks off a (tiltable) whiteboard with an eraser block
  held under a wrist force/torque sensor.

  Frames (world, metres): the board centre sits at (0, 0, 0.05); its top surface is at z = 0.06
  when untilted. The tool ("ee") moves on three slide joints whose positions are the world
  coordinates of the wrist site. The eraser block hangs under the wrist ("ft" body, no joint), so
  the wrist <force>/<torque> sensors read the force the arm applies to eraser + sensor plate:
  hovering reads Fz = +m_ft g, pressing on the board drives Fz negative.

  The <touch> sensor at the pad is the env's ground truth for the wiping rule; it is not observed.
  Set at reset by awp_rl.envs.contact (do not edit by hand unless you update the env's constants):
    board body_quat (tilt about x), board geom friction, eraser body mass, mark positions/colours.
-->
<mujoco model="awp_contact_wipe">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>

  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="480" offheight="480"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
  </visual>

  <default>
    <geom contype="1" conaffinity="1" condim="3" friction="0.05 0.005 0.0001"/>
    <default class="mark">
      <geom type="cylinder" size="0.009 0.002" contype="0" conaffinity="0" rgba="0.1 0.15 0.75 1"/>
    </default>
  </default>

  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.3 0.3 0.33" width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="4 4"/>
  </asset>

  <worldbody>
    <light pos="0 -0.3 1.2" dir="0 0.2 -1" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" material="floor" contype="0" conaffinity="0"/>
    <camera name="static" pos="-0.25 -0.315 0.385" xyaxes="0.785 -0.62 0 0.389 0.492 0.779" fovy="45"/>

    <!-- The whiteboard: static body, tilt about x set through body_quat at reset. -->
    <body name="board" pos="0 0 0.05">
      <geom name="board" type="box" size="0.2 0.2 0.01" rgba="0.95 0.95 0.93 1" friction="0.5 0.005 0.0001"/>
      <geom name="board_frame" type="box" pos="0 0 -0.012" size="0.21 0.21 0.002" rgba="0.5 0.5 0.55 1" contype="0" conaffinity="0"/>
      <geom name="mark0" class="mark" pos="0 -0.07 0.011"/>
      <geom name="mark1" class="mark" pos="0 -0.05 0.011"/>
      <geom name="mark2" class="mark" pos="0 -0.03 0.011"/>
      <geom name="mark3" class="mark" pos="0 -0.01 0.011"/>
      <geom name="mark4" class="mark" pos="0 0.01 0.011"/>
      <geom name="mark5" class="mark" pos="0 0.03 0.011"/>
      <geom name="mark6" class="mark" pos="0 0.05 0.011"/>
      <geom name="mark7" class="mark" pos="0 0.07 0.011"/>
    </body>

    <!-- The Cartesian tool. Slide-joint positions = world position of the wrist site. -->
    <body name="ee" pos="0 0 0" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="-0.2 0.2" damping="2"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.2 0.2" damping="2"/>
      <joint name="z" type="slide" axis="0 0 1" range="0.02 0.35" damping="2"/>
      <inertial pos="0 0 0.03" mass="0.5" diaginertia="0.001 0.001 0.001"/>
      <geom name="arm" type="cylinder" pos="0 0 0.09" size="0.012 0.08" rgba="0.3 0.3 0.35 1" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="-0.07 -0.09 0.05" xyaxes="0.844 -0.537 0 0.305 0.479 0.823" fovy="70"/>
      <body name="ft" pos="0 0 0">
        <site name="wrist" pos="0 0 0" size="0.01" rgba="0.9 0.2 0.2 1"/>
        <geom name="plate" type="cylinder" pos="0 0 -0.005" size="0.02 0.005" mass="0.05" rgba="0.7 0.2 0.2 1" contype="0" conaffinity="0"/>
        <body name="eraser" pos="0 0 -0.03">
          <inertial pos="0 0 0" mass="0.2" diaginertia="4e-5 4e-5 4e-5"/>
          <geom name="handle" type="box" pos="0 0 0.01" size="0.01 0.01 0.015" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
          <!-- sliding friction at its floor: MuJoCo takes the larger of two geoms' frictions, so the board's
               (the friction shift) sets the contact's; the default 0.05 here made every shift below it 0.05 -->
          <geom name="pad" type="box" pos="0 0 0" size="0.016 0.016 0.01" rgba="0.95 0.8 0.2 1" mass="0"
                friction="0.0001 0.005 0.0001"/>
          <!-- volume around the pad's bottom face: the ground-truth pad normal force (not observed) -->
          <site name="pad_touch" type="box" pos="0 0 -0.01" size="0.018 0.018 0.004" rgba="0 0 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="ax" joint="x" kp="1500" dampratio="1" ctrlrange="-0.2 0.2" forcerange="-60 60"/>
    <position name="ay" joint="y" kp="1500" dampratio="1" ctrlrange="-0.2 0.2" forcerange="-60 60"/>
    <position name="az" joint="z" kp="1000" dampratio="1" ctrlrange="0.02 0.35" forcerange="-60 60"/>
  </actuator>

  <sensor>
    <force name="wrist_force" site="wrist"/>
    <torque name="wrist_torque" site="wrist"/>
    <touch name="pad_touch" site="pad_touch"/>
  </sensor>
</mujoco>
