<!--
  One scene for all ten tasks: the Stretch 3, a table, the task's object (the one free body, which
  takes the shape of any of the six object classes), a static copy of each class (distractors) and
  four fixtures (mocap bodies: trash can, human hand, light switch panel, drawer cabinet). A task
  moves its target in front of the robot and parks or scatters the rest, so every task shares
  this model.

  The table's collision surface is an infinite plane at the table height (cheap, and it also
  carries the parked objects far away); the visible table is a box without collision.
  Collision bits and geom groups are documented in stretch3.xml.
  Objects without a collision-friendly shape (bottle, cup) collide as a box of their footprint
  (group 3, never rendered) and are drawn as cylinders (group 2, no collision).
-->
<mujoco model="stretch3_scene">
  <include file="stretch3.xml"/>

  <!-- MJX's contact caps (-1: none). max_geom_pairs: the broad phase, each collision function
       (box-box has 25 candidate pairs here) tests only its N pairs of nearest bounding spheres.
       max_contact_points: of the contacts computed, only the N most penetrating reach the solver.
       scene.load_mj_model sets them from EnvConfig. -->
  <custom>
    <numeric name="max_geom_pairs" data="-1"/>
    <numeric name="max_contact_points" data="-1"/>
  </custom>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>

  <default>
    <default class="object">
      <geom group="2" contype="2" conaffinity="9" condim="3" friction="0.8 0.01 0.001"
            solref="0.01 1"/>
      <default class="object_collider">
        <geom group="3" type="box" rgba="0 0 0 0"/>
      </default>
      <default class="object_visual">
        <geom contype="0" conaffinity="0" density="0"/>
      </default>
    </default>
    <default class="distractor">
      <geom group="2" contype="2" conaffinity="0" condim="3" friction="0.8 0.01 0.001"
            solref="0.01 1"/>
      <default class="distractor_collider">
        <geom group="3" type="box" rgba="0 0 0 0"/>
      </default>
    </default>
    <default class="fixture">
      <geom group="0" contype="0" conaffinity="0" density="0"/>
      <!-- The can's walls are drawn only: a released object falls onto the table plane inside
           them, and leaving out wall contacts saves 24 box pairs per step. -->
      <default class="receptacle">
        <geom type="box" rgba="0.25 0.45 0.3 1"/>
      </default>
      <default class="finger_fixture">
        <geom type="box" contype="16" condim="3" friction="0.9 0.01 0.001"/>
      </default>
      <default class="support">
        <geom type="box" contype="1" condim="3" friction="0.9 0.01 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" group="0" contype="0" conaffinity="0"
          rgba="0.45 0.45 0.47 1"/>
    <geom name="table_top" type="box" size="0.55 0.45 0.02" pos="0 0 0.72" group="0"
          contype="0" conaffinity="0" rgba="0.62 0.48 0.33 1"/>
    <geom name="table_plane" type="plane" size="0 0 0.05" pos="0 0 0.74" group="3" contype="1"
          conaffinity="0" condim="3" friction="0.6 0.01 0.001" rgba="0 0 0 0"/>

    <!-- The task's object: one free body, the only one in the scene. It carries a geom of each
         shape the object classes need, and at reset (envs/tasks.py) the env's class gets its
         instance size, colour, mass, inertia and joint properties while the other geoms shrink to
         half a millimetre at the centre, inside any object. Six free objects made 36 of the 49
         dofs, and MJX's step costs about twice as much with them (experiments/PERF.md). The
         inertial here is a placeholder: every env sets its own. Each geom's size is the largest
         instance of its classes: MuJoCo C bounds a body by the box compiled from these sizes
         and tests no pair outside it (a smaller box missed the pads around a large apple). -->
    <body name="object" pos="4.0 4.0 0.8" childclass="object">
      <joint name="object" type="free"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
      <geom name="object_sphere" type="sphere" size="0.044" rgba="0.8 0.1 0.1 1"/>
      <geom name="object_box" type="box" size="0.0345 0.022 0.072" rgba="0.3 0.6 0.9 1"/>
      <geom name="object_footprint" class="object_collider" size="0.0403 0.0403 0.054"/>
      <geom name="object_cylinder" class="object_visual" type="cylinder" size="0.0403 0.054"
            rgba="0.9 0.9 0.85 1"/>
    </body>

    <!-- One static copy of each object class: a distractor scattered on the table, or parked far
         away (mocap bodies; poses are set at reset). They hold each class's nominal size and
         mass, which the task's object takes from them. The pads bump into them (contype 2), but
         neither the table plane nor the task's object does (conaffinity 0): they never move. -->
    <body name="apple" mocap="true" pos="4.0 5.0 0.8" childclass="distractor">
      <geom name="apple" type="sphere" size="0.04" mass="0.18" rgba="0.8 0.1 0.1 1"/>
    </body>
    <body name="medicine_bottle" mocap="true" pos="4.3 5.0 0.8" childclass="distractor">
      <geom name="medicine_bottle" class="distractor_collider" size="0.022 0.022 0.045" mass="0.12"/>
      <geom name="medicine_bottle_body" class="object_visual" type="cylinder" size="0.022 0.045"
            rgba="0.85 0.5 0.1 1"/>
    </body>
    <!-- 4 mm thick, more than a wire clip: squeezed across its width, the clip rolls about its
         long axis (the fingers' axis, where the pad contacts line up) unless the side faces it
         is held by are tall enough; at 2.4 mm it rolled out during the lift in 2 of 10 episodes. -->
    <body name="keys" mocap="true" pos="4.6 5.0 0.8" childclass="distractor">
      <geom name="keys" type="box" size="0.028 0.012 0.003" mass="0.04" rgba="0.75 0.72 0.5 1"/>
    </body>
    <body name="paperclip" mocap="true" pos="4.9 5.0 0.8" childclass="distractor">
      <geom name="paperclip" type="box" size="0.017 0.005 0.002" mass="0.005"
            rgba="0.75 0.75 0.8 1"/>
    </body>
    <body name="hand_sanitizer" mocap="true" pos="5.2 5.0 0.8" childclass="distractor">
      <geom name="hand_sanitizer" type="box" size="0.03 0.02 0.06" mass="0.35"
            rgba="0.3 0.6 0.9 1"/>
    </body>
    <body name="cup" mocap="true" pos="5.5 5.0 0.8" childclass="distractor">
      <geom name="cup" class="distractor_collider" size="0.035 0.035 0.045" mass="0.15"/>
      <geom name="cup_body" class="object_visual" type="cylinder" size="0.035 0.045"
            rgba="0.9 0.9 0.85 1"/>
    </body>

    <!-- Fixtures: mocap bodies. Local frame: origin on the table surface, +y faces the robot.
         Every fixture is turned by yaw pi (quat 0 0 0 1) in the model and in mocap_quat alike:
         MJX places a mocap body's children (the drawer, the rocker) from the model's body_quat,
         and a per-env body_quat makes every physics step about 3x slower, so the robot's heading
         is what is randomised relative to the fixture (envs/tasks.py). -->
    <body name="trash_can" mocap="true" pos="-4 4 0.74" quat="0 0 0 1" childclass="fixture">
      <geom name="trash_can_wall_front" class="receptacle" size="0.11 0.005 0.08" pos="0 0.105 0.08"/>
      <geom name="trash_can_wall_back" class="receptacle" size="0.11 0.005 0.08" pos="0 -0.105 0.08"/>
      <geom name="trash_can_wall_left" class="receptacle" size="0.005 0.1 0.08" pos="-0.105 0 0.08"/>
      <geom name="trash_can_wall_right" class="receptacle" size="0.005 0.1 0.08" pos="0.105 0 0.08"/>
      <geom name="trash_can_bottom" type="box" size="0.1 0.1 0.002" pos="0 0 0.002"
            rgba="0.2 0.35 0.25 1"/>
    </body>
    <body name="human_hand" mocap="true" pos="-4 5 0.9" quat="0 0 0 1" childclass="fixture">
      <geom name="palm" class="support" size="0.045 0.05 0.012" rgba="0.87 0.7 0.58 1"/>
      <!-- What the person feels: normal force on the palm's top face (the handover's check). -->
      <site name="palm_touch" type="box" size="0.046 0.051 0.006" pos="0 0 0.012" rgba="0 0 1 0"/>
      <geom name="hand_finger_0" type="capsule" size="0.009 0.03" pos="-0.033 0.08 0.006"
            quat="0.707107 0.707107 0 0" rgba="0.87 0.7 0.58 1"/>
      <geom name="hand_finger_1" type="capsule" size="0.009 0.034" pos="-0.011 0.085 0.006"
            quat="0.707107 0.707107 0 0" rgba="0.87 0.7 0.58 1"/>
      <geom name="hand_finger_2" type="capsule" size="0.009 0.032" pos="0.011 0.084 0.006"
            quat="0.707107 0.707107 0 0" rgba="0.87 0.7 0.58 1"/>
      <geom name="hand_finger_3" type="capsule" size="0.008 0.026" pos="0.033 0.078 0.006"
            quat="0.707107 0.707107 0 0" rgba="0.87 0.7 0.58 1"/>
      <geom name="hand_thumb" type="capsule" size="0.01 0.025" pos="0.065 -0.005 0.006"
            quat="0.653281 0.270598 0.653281 0.270598" rgba="0.87 0.7 0.58 1"/>
      <geom name="forearm" type="capsule" size="0.03 0.15" pos="0 -0.2 -0.01"
            quat="0.707107 0.707107 0 0" rgba="0.3 0.35 0.5 1"/>
    </body>
    <body name="switch_panel" mocap="true" pos="-4 6 0.74" quat="0 0 0 1" childclass="fixture">
      <geom name="switch_stand" type="box" size="0.1 0.01 0.15" pos="0 -0.02 0.15"
            rgba="0.85 0.85 0.8 1"/>
      <geom name="switch_plate" class="finger_fixture" size="0.045 0.006 0.065" pos="0 -0.004 0.2"
            rgba="0.95 0.95 0.95 1"/>
      <!-- A snap-action rocker: the negative stiffness pushes it away from the middle, so it
           rests against whichever stop is nearer and, once pressed past the middle and the
           friction's dead band (0.002 / 0.15 = 0.013 rad), flips the rest of the way by itself.
           Off the "on" stop it takes 0.047 N m, about 3 N on the upper half (0.015 m up). -->
      <body name="light_switch" pos="0 0.008 0.2">
        <joint name="light_switch" type="hinge" axis="1 0 0" range="-0.3 0.3" damping="0.005"
               stiffness="-0.15" springref="0" frictionloss="0.002" armature="0.001"/>
        <geom name="light_switch_rocker" class="finger_fixture" size="0.016 0.007 0.03"
              pos="0 0.003 0" mass="0.02" rgba="0.9 0.9 0.9 1"/>
      </body>
    </body>
    <body name="drawer_cabinet" mocap="true" pos="-4 7 0.74" quat="0 0 0 1" childclass="fixture">
      <geom name="cabinet_shell" type="box" size="0.16 0.15 0.09" pos="0 0 0.09"
            rgba="0.55 0.55 0.6 1"/>
      <!-- Friction on the slide: a grip that only closes to the handle's width slips off the
           smooth handle (friction 0.5 against the pads); the expert's 14 N squeeze holds 14 N. -->
      <body name="drawer" pos="0 0 0.09">
        <joint name="drawer" type="slide" axis="0 1 0" range="0 0.25" damping="8"
               frictionloss="7" armature="0.05"/>
        <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
        <geom name="drawer_front" class="finger_fixture" size="0.14 0.008 0.07" pos="0 0.158 0"
              rgba="0.7 0.7 0.75 1"/>
        <geom name="drawer_handle" class="finger_fixture" size="0.006 0.006 0.035"
              pos="0 0.192 0" priority="2" friction="0.5 0.01 0.001" solref="0.01 1"
              solimp="0.95 0.99 0.001" rgba="0.1 0.1 0.1 1"/>
        <geom name="drawer_handle_mount" type="box" size="0.004 0.013 0.004" pos="0 0.176 0.03"
              rgba="0.1 0.1 0.1 1"/>
        <geom name="drawer_handle_mount_low" type="box" size="0.004 0.013 0.004"
              pos="0 0.176 -0.03" rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>
  </worldbody>

  <sensor>
    <touch name="palm_touch" site="palm_touch"/>
  </sensor>
</mujoco>
