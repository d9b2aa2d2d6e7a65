"""Names and fixed numbers of the simulated Stretch 3 and its scene (envs/assets/*.xml)."""
import pathlib

ASSETS_DIR = pathlib.Path(__file__).parent / "assets"
ROBOT_XML = ASSETS_DIR / "stretch3.xml"
SCENE_XML = ASSETS_DIR / "scene.xml"

# Base pose joints, randomised at reset (not actuated).
BASE_POSE_JOINTS = ("base_x", "base_y", "base_yaw")
ARM_JOINTS = ("base_translate", "lift", "arm", "wrist_yaw", "wrist_pitch", "wrist_roll")
FINGER_JOINTS = ("left_finger", "right_finger")
# Position actuators in actuator-id order; `gripper` drives the aperture (m) between the pads.
ACTUATORS = ("base_translate", "lift", "arm", "wrist_yaw", "wrist_pitch", "wrist_roll", "gripper")
GRIPPER_TENDON = "gripper_aperture"

CAMERA = "d405"
# Bodies whose geoms the wrist camera must not see (its own housing).
CAMERA_EXCLUDE_BODIES = ("d405",)
WRIST_FT_SITE = "wrist_ft"
FINGERTIP_SITES = ("left_fingertip", "right_fingertip")
PAD_TOUCH_SITES = ("left_pad_touch", "right_pad_touch")
GRASP_CENTER_SITE = "grasp_center"
SENSOR_WRIST_FORCE = "wrist_force"
SENSOR_WRIST_TORQUE = "wrist_torque"
SENSOR_PAD_TOUCH = ("left_pad_touch", "right_pad_touch")
SENSOR_PALM_TOUCH = "palm_touch"
GRAVITY = 9.81  # m/s^2, the scene's (MuJoCo default)

# Geom groups: 0 world/fixtures, 1 robot, 2 objects, 3 collision-only proxies (never rendered).
RENDER_GEOM_GROUPS = (1, 1, 1, 0, 0, 0)  # mjx.ray geomgroup mask over groups 0..5
COLLISION_ONLY_GROUP = 3
# Collision bits (contype): objects collide with supports, receptacles and pads; pads with
# supports, objects and finger fixtures; nothing else collides.
BIT_SUPPORT, BIT_OBJECT, BIT_PAD, BIT_RECEPTACLE, BIT_FINGER_FIXTURE = 1, 2, 4, 8, 16
# (bit 8 is reserved for receptacle walls; the trash can currently draws its walls only.)

TABLE_HEIGHT = 0.74  # m, the collision plane `table_plane`
TABLE_HALF_EXTENT = (0.55, 0.45)  # m, the visible table top around the world origin

# Object classes. Each has a static copy in the scene (a mocap distractor body with a main,
# collision geom of the same name), which also holds the class's nominal size and mass.
OBJECTS = ("apple", "medicine_bottle", "keys", "paperclip", "hand_sanitizer", "cup")
# Extra geoms drawn with an object (no collision), scaled with its instance.
OBJECT_VISUAL_GEOMS = {"medicine_bottle": ("medicine_bottle_body",), "cup": ("cup_body",)}
# The task's object: the scene's one free body, shaped per env as one of OBJECTS.
OBJECT_BODY = OBJECT_JOINT = "object"
# Its geom standing in for each class's main geom, and for each class's drawn geoms.
OBJECT_SLOT_GEOM = {"apple": "object_sphere", "medicine_bottle": "object_footprint",
                    "keys": "object_box", "paperclip": "object_box",
                    "hand_sanitizer": "object_box", "cup": "object_footprint"}
OBJECT_SLOT_VISUAL = {"medicine_bottle": ("object_cylinder",), "cup": ("object_cylinder",)}
# Half size (m) of the object's geoms that the env's class does not use: inside every class's
# extents (the paperclip's half height is 2 mm), so they touch nothing.
UNUSED_GEOM_HALF_SIZE = 5e-4
# Joint properties of the object's free joint, per class (all six dofs).
# The thin objects carry armature (negligible against their mass): their roll inertia about the
# long axis is tiny (keys 2e-6 kg m^2, clip 5e-8), so between the stiff pads one 5 ms step of
# friction torque spun them at tens of rad/s on MuJoCo C and Warp, out of the grip
# (experiments/PERF.md, MuJoCo C as the reference).
OBJECT_ARMATURE = {"keys": 3e-5, "paperclip": 3e-6}
# A true sphere never stops rolling (condim 3 has no rolling friction): released on the palm the
# apple rolled off. The damping stands in for a real apple's rolling resistance at no solver cost
# (condim 6 would add 20 constraint rows); on the linear dofs it is negligible (0.01/s).
OBJECT_DAMPING = {"apple": 0.002}
# Mocap fixtures. Local frame: origin on the table surface, +y faces the robot.
FIXTURES = ("trash_can", "human_hand", "switch_panel", "drawer_cabinet")
SWITCH_JOINT = "light_switch"
DRAWER_JOINT = "drawer"
PALM_GEOM = "palm"
PALM_HEIGHT_RANGE = (0.12, 0.22)  # m above the table, where the human hand is held
TRASH_CAN_INNER_HALF = 0.1  # m, inner half width of the can
TRASH_CAN_HEIGHT = 0.16  # m, rim above the table

# Switch states (rad on `light_switch`): starts on (upper half sticking out), off past +0.1.
SWITCH_ON_ANGLE = -0.25
SWITCH_OFF_THRESHOLD = 0.1
DRAWER_OPEN_DISTANCE = 0.10  # m of slide travel counted as opened

# D405 colour intrinsics at 640x480 (fx, fy, cx, cy).
D405_INTRINSICS_640x480 = (431.125, 430.667, 311.508, 237.872)
