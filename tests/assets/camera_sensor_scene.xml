<!-- A small test scene for the ray camera and the force sensors: a gripper held above a table,
     with the project's camera, site and sensor names, and one geom of every type the camera draws. -->
<mujoco model="camera_sensor_scene">
  <compiler angle="radian"/>
  <option timestep="0.002" iterations="8" ls_iterations="8" cone="pyramidal"/>
  <visual><map znear="0.005" zfar="10"/></visual>
  <asset>
    <material name="table_mat" rgba="0.6 0.45 0.3 1"/>
    <mesh name="wedge" vertex="0 0 0  0.05 0 0  0 0.05 0  0 0 0.04  0.05 0 0.04  0 0.05 0.04"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" contype="0" conaffinity="0" type="plane" size="0 0 0.05" rgba="0.35 0.35 0.35 1"/>
    <geom name="table" contype="0" conaffinity="0" type="box" size="0.4 0.3 0.35" pos="0 0 0.35" material="table_mat"/>
    <geom name="ball" contype="0" conaffinity="0" type="sphere" size="0.03" pos="-0.08 0.06 0.73" rgba="0.9 0.1 0.1 1"/>
    <geom name="pill" contype="0" conaffinity="0" type="capsule" size="0.015 0.04" pos="0.08 0.07 0.715" euler="0 1.57 0" rgba="0.1 0.2 0.9 1"/>
    <geom name="egg" contype="0" conaffinity="0" type="ellipsoid" size="0.03 0.02 0.015" pos="0.09 -0.06 0.715" rgba="0.9 0.8 0.1 1"/>
    <geom name="can" contype="0" conaffinity="0" type="cylinder" size="0.025 0.04" pos="-0.07 -0.07 0.74" rgba="0.1 0.8 0.2 1"/>
    <geom name="block" contype="0" conaffinity="0" type="box" size="0.02 0.02 0.02" pos="0 0.12 0.72" euler="0 0 0.5" rgba="0.8 0.3 0.8 1"/>
    <geom name="wedge" contype="0" conaffinity="0" type="mesh" mesh="wedge" pos="-0.02 -0.16 0.7" rgba="0.2 0.8 0.8 1"/>
    <!-- A post that stands between the pads, to be squeezed: the only geom the pads collide with. -->
    <geom name="post" type="box" size="0.015 0.01 0.09" pos="0 0 0.79" rgba="0.9 0.5 0.1 1"/>

    <body name="wrist" pos="0 0 1.0">
      <geom name="wrist_link" contype="0" conaffinity="0" type="box" size="0.02 0.02 0.03" pos="0 0 0.03" rgba="0.2 0.2 0.2 1" mass="0.2"/>
      <body name="gripper">
        <site name="wrist_ft" size="0.005"/>
        <geom name="gripper_palm" contype="0" conaffinity="0" type="box" size="0.05 0.02 0.01" pos="0 0 -0.01" rgba="0.25 0.25 0.25 1" mass="0.3"/>
        <body name="d405_housing" pos="0 0.035 -0.01">
          <geom name="d405_box" contype="0" conaffinity="0" type="box" size="0.02 0.01 0.01" rgba="0.1 0.1 0.1 1" mass="0.05"/>
          <!-- Looks down (MuJoCo cameras look along their -z), tilted towards the fingertips. -->
          <camera name="d405" pos="0 0 -0.011" euler="-0.3 0 0" fovy="58"/>
        </body>
        <body name="left_finger_link" pos="-0.04 0 -0.02">
          <joint name="left_finger" type="slide" axis="1 0 0" range="-0.02 0.03" damping="5"/>
          <geom name="left_finger_geom" contype="0" conaffinity="0" type="box" size="0.004 0.01 0.06" pos="0 0 -0.06" rgba="0.7 0.7 0.7 1" mass="0.05"/>
          <geom name="left_pad" type="box" size="0.003 0.009 0.012" pos="0.007 0 -0.105" rgba="0.1 0.1 0.1 1" mass="0.005" friction="1.5"/>
          <site name="left_fingertip" pos="0.01 0 -0.105" size="0.003"/>
          <site name="left_pad_site" type="box" pos="0.007 0 -0.105" size="0.0045 0.0095 0.0125"/>
        </body>
        <body name="right_finger_link" pos="0.04 0 -0.02">
          <joint name="right_finger" type="slide" axis="-1 0 0" range="-0.02 0.03" damping="5"/>
          <geom name="right_finger_geom" contype="0" conaffinity="0" type="box" size="0.004 0.01 0.06" pos="0 0 -0.06" rgba="0.7 0.7 0.7 1" mass="0.05"/>
          <geom name="right_pad" type="box" size="0.003 0.009 0.012" pos="-0.007 0 -0.105" rgba="0.1 0.1 0.1 1" mass="0.005" friction="1.5"/>
          <site name="right_fingertip" pos="-0.01 0 -0.105" size="0.003"/>
          <site name="right_pad_site" type="box" pos="-0.007 0 -0.105" size="0.0045 0.0095 0.0125"/>
        </body>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="left_finger_link" body2="right_finger_link"/>
  </contact>
  <actuator>
    <position name="left_gripper" joint="left_finger" kp="200" ctrlrange="-0.02 0.03"/>
    <position name="right_gripper" joint="right_finger" kp="200" ctrlrange="-0.02 0.03"/>
  </actuator>
  <sensor>
    <force name="wrist_force" site="wrist_ft"/>
    <torque name="wrist_torque" site="wrist_ft"/>
    <touch name="left_pad_touch" site="left_pad_site"/>
    <touch name="right_pad_touch" site="right_pad_site"/>
  </sensor>
</mujoco>
