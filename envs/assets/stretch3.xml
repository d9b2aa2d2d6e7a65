<!--
  Hello Robot Stretch 3, MJX-friendly: primitive geoms only, no self-collision, gravity-compensated
  arm and gripper (every moving body, the camera and fingers included), position actuators with
  finite gains (a target pushed into a surface yields a force that grows with the penetration:
  lift/arm/base about 1 N per mm).

  Dimensions, joint ranges and masses follow the real robot (link offsets of the Stretch 3 proxy:
  lift at (-0.104, 0.135, 0.2), arm 0.28 m out along -y, wrist yaw/pitch/roll offsets, grasp
  centre 0.23 m from the roll joint, D405 above the gripper tilted 10 degrees down).

  Base frame: x forward (drive direction), y left, z up; the arm extends along -y.
  Gripper frame (body `gripper`, also the frame of site `wrist_ft`): x right in the image,
  y down, z along the approach direction, i.e. the D405's optical frame up to its 10 degree tilt.
  Fingers open along x; `left_finger`/`right_finger` are each finger's outward travel (m), so the
  aperture between the pad faces is their sum (tendon `gripper_aperture`).

  Collision bits (contype / conaffinity), shared with scene.xml:
    1 support (table plane, palm)   2 movable object   4 finger pad
    8 receptacle (trash can)        16 fixture touched only by fingers (switch, drawer handle)
  Pads: contype 4, conaffinity 1|2|16. Objects: contype 2, conaffinity 1|8.
  Geom groups: 0 world, 1 robot visuals, 2 object visuals, 3 collision-only (never rendered).
-->
<mujoco model="stretch3">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" iterations="6"
          ls_iterations="6"/>

  <asset>
    <!-- mjx.ray reads material alpha, so the model needs at least one material. -->
    <material name="matte" rgba="1 1 1 1"/>
  </asset>

  <default>
    <default class="stretch">
      <geom contype="0" conaffinity="0" group="1" density="0" rgba="0.12 0.12 0.12 1"/>
      <joint armature="0.01"/>
      <default class="pad">
        <geom type="box" contype="4" conaffinity="19" group="1" condim="3" priority="1"
              friction="1.2 0.02 0.002" solref="0.01 1" solimp="0.95 0.99 0.001"
              rgba="0.2 0.2 0.22 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base_link" childclass="stretch">
      <!-- The base pose is set at reset; high damping and friction keep contact pushes from
           sliding it. -->
      <joint name="base_x" type="slide" axis="1 0 0" damping="10000" frictionloss="60" armature="5"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="10000" frictionloss="60" armature="5"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="3000" frictionloss="30" armature="2"/>
      <inertial pos="0 0 0.05" mass="1" diaginertia="0.01 0.01 0.01"/>
      <body name="base">
        <joint name="base_translate" type="slide" axis="1 0 0" range="-2 2" damping="5"/>
        <inertial pos="-0.108 0.002 0.093" mass="25" diaginertia="0.38 0.23 0.22"/>
        <geom name="base_shell" type="box" size="0.17 0.16 0.07" pos="-0.06 0 0.09"/>
        <geom name="mast" type="box" size="0.03 0.05 0.56" pos="-0.067 0.135 0.72"
              rgba="0.15 0.15 0.15 1"/>
        <body name="lift" pos="-0.1044 0.135 0.2" gravcomp="1">
          <joint name="lift" type="slide" axis="0 0 1" range="0 1.1" damping="10"/>
          <inertial pos="-0.03 0.036 0.006" mass="3" diaginertia="0.017 0.015 0.006"/>
          <geom name="lift_carriage" type="box" size="0.06 0.07 0.05" pos="0.03 0 0"/>
          <body name="arm" pos="0 -0.28 0" gravcomp="1">
            <joint name="arm" type="slide" axis="0 -1 0" range="0 0.52" damping="10"/>
            <inertial pos="0 0.12 0" mass="0.92" diaginertia="0.005 0.0005 0.005"/>
            <geom name="arm_tube" type="box" size="0.018 0.14 0.018" pos="0.02 0.14 0"/>
            <body name="wrist_yaw" pos="0.083 0 -0.0307" gravcomp="1">
              <joint name="wrist_yaw" type="hinge" axis="0 0 -1" range="-1.39 4.42" damping="0.5"/>
              <inertial pos="0 0 -0.019" mass="0.145" diaginertia="2e-5 2e-5 1.1e-5"/>
              <geom name="wrist_yaw_link" type="box" size="0.015 0.015 0.019" pos="0 0 -0.019"/>
              <body name="wrist_pitch" pos="-0.0194 0 -0.0305" gravcomp="1">
                <joint name="wrist_pitch" type="hinge" axis="-1 0 0" range="-1.57 0.56"
                       damping="0.5"/>
                <inertial pos="0.003 -0.019 0.019" mass="0.117" diaginertia="6.5e-5 5.7e-5 3.4e-5"/>
                <geom name="wrist_pitch_link" type="box" size="0.023 0.02 0.02" pos="0.01 -0.015 0"/>
                <!-- Rotation (x,y,z)_gripper = (-x, -z, -y)_pitch: z points out along -y. -->
                <body name="gripper" pos="0.0195 -0.0398 -0.0241" quat="0 0 0.707107 -0.707107"
                      gravcomp="1">
                  <joint name="wrist_roll" type="hinge" axis="0 0 1" range="-3.14 3.14"
                         damping="0.2"/>
                  <inertial pos="0 0 0.05" mass="0.29" diaginertia="4.4e-4 3.9e-4 1.6e-4"/>
                  <site name="wrist_ft" size="0.01" rgba="1 0 0 0"/>
                  <geom name="gripper_housing" type="box" size="0.035 0.022 0.04" pos="0 0 0.05"/>
                  <site name="grasp_center" pos="0 0 0.205" size="0.005" rgba="0 1 0 0"/>
                  <body name="d405" pos="0 -0.062 0.06" gravcomp="1">
                    <inertial pos="0 0 -0.011" mass="0.29" diaginertia="8e-5 5.3e-5 5.3e-5"/>
                    <geom name="d405_housing" type="box" size="0.021 0.012 0.012" pos="0 0 -0.014"
                          rgba="0.3 0.3 0.3 1"/>
                    <!-- MuJoCo cameras look along -z with +y up: 180 deg about x gives the optical
                         frame, then 10 deg down-tilt: rotation of 170 deg about x. fovy of the
                         D405 at 640x480 (fy 430.667). -->
                    <camera name="d405" quat="0.0871557 0.996195 0 0" fovy="58.2"/>
                  </body>
                  <body name="left_finger_link" gravcomp="1">
                    <joint name="left_finger" type="slide" axis="-1 0 0" range="-0.005 0.07"
                           damping="2"/>
                    <inertial pos="-0.01 0 0.14" mass="0.1" diaginertia="1.5e-4 1.5e-4 5e-6"/>
                    <geom name="left_finger_shaft" type="box" size="0.006 0.01 0.045"
                          pos="-0.012 0 0.13"/>
                    <geom name="left_pad" class="pad" size="0.008 0.012 0.022" pos="-0.008 0 0.195"
                          euler="0.3 0 0"/>
                    <site name="left_fingertip" pos="0 0 0.195" size="0.004" rgba="0 0 1 0"/>
                    <!-- The pad is tilted 0.3 rad about the opening axis, the held wrist pitch
                         (envs/controller.py), so its bottom face meets the table flat: a tilted
                         pad touches it only at the tip's edge and wedges over a thin object's
                         top edge as the fingers close. -->
                    <!-- Touch zones enclose the whole pad with 1 mm to spare: box contacts sit on
                         the pad's edges and corners. A pad pressed on the table reads too, as a real
                         pad sensor would. -->
                    <site name="left_pad_touch" type="box" size="0.009 0.013 0.023"
                          pos="-0.008 0 0.195" euler="0.3 0 0" rgba="0 0 1 0"/>
                  </body>
                  <body name="right_finger_link" gravcomp="1">
                    <joint name="right_finger" type="slide" axis="1 0 0" range="-0.005 0.07"
                           damping="2"/>
                    <inertial pos="0.01 0 0.14" mass="0.1" diaginertia="1.5e-4 1.5e-4 5e-6"/>
                    <geom name="right_finger_shaft" type="box" size="0.006 0.01 0.045"
                          pos="0.012 0 0.13"/>
                    <geom name="right_pad" class="pad" size="0.008 0.012 0.022" pos="0.008 0 0.195"
                          euler="0.3 0 0"/>
                    <site name="right_fingertip" pos="0 0 0.195" size="0.004" rgba="0 0 1 0"/>
                    <site name="right_pad_touch" type="box" size="0.009 0.013 0.023"
                          pos="0.008 0 0.195" euler="0.3 0 0" rgba="0 0 1 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="gripper_aperture">
      <joint joint="left_finger" coef="1"/>
      <joint joint="right_finger" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <!-- The real gripper is one motor driving both fingers. -->
    <joint joint1="left_finger" joint2="right_finger" polycoef="0 1 0 0 0" solref="0.01 1"/>
  </equality>

  <actuator>
    <position name="base_translate" joint="base_translate" kp="2000" kv="600"
              ctrlrange="-2 2" forcerange="-200 200"/>
    <position name="lift" joint="lift" kp="1000" kv="150" ctrlrange="0 1.1" forcerange="-70 70"/>
    <position name="arm" joint="arm" kp="1000" kv="80" ctrlrange="0 0.52" forcerange="-56 56"/>
    <position name="wrist_yaw" joint="wrist_yaw" kp="20" kv="1" ctrlrange="-1.39 4.42"/>
    <position name="wrist_pitch" joint="wrist_pitch" kp="50" kv="2" ctrlrange="-1.57 0.56"/>
    <position name="wrist_roll" joint="wrist_roll" kp="20" kv="0.5" ctrlrange="-3.14 3.14"/>
    <!-- Target aperture in m; closing below an object's width squeezes it with ~250 N/m
         (down to -0.05 m: up to 15 N on the 12 mm drawer handle). -->
    <position name="gripper" tendon="gripper_aperture" kp="250" kv="10" ctrlrange="-0.05 0.14"
              forcerange="-25 25"/>
  </actuator>

  <sensor>
    <force name="wrist_force" site="wrist_ft"/>
    <torque name="wrist_torque" site="wrist_ft"/>
    <touch name="left_pad_touch" site="left_pad_touch"/>
    <touch name="right_pad_touch" site="right_pad_touch"/>
  </sensor>
</mujoco>
