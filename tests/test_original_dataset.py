"""fsjax.data.original: Stretch kinematics, marker contacts and the converter on a written fixture."""
import numpy as np
import pytest
import tensorflow_datasets as tfds
from PIL import Image

from fsjax.data import original

SIZE = 32
START = {"x": 0.0, "y": 0.25, "z": 0.8, "roll": 0.0, "pitch": -0.3, "yaw": 0.1, "gripper": 20.0}
LIFT_DELTA = 0.12
GOAL = dict(START, z=START["z"] + LIFT_DELTA)          # only the lift moves
FAR_GOAL = dict(START, x=0.3, yaw=1.2, pitch=-1.0)     # another goal, markers put behind the camera
GOAL_MARKERS = {"left": np.array([-0.05, 0.06, 0.3]), "right": np.array([0.05, 0.07, 0.32])}
START_MARKERS = {"left": np.array([-0.04, 0.05, 0.2]), "right": np.array([0.04, 0.05, 0.2])}
OFFSET = np.array([1.0, -2.0, 0.5, 0.1, 0.1, 0.1])
FOLDER = "pick_up_the_apple_7_frame_2_3_0"


def _state(robot):
  return original.state_from_status({k: v for k, v in robot.items()})


def write_frame(folder, i, robot, markers, ft, colour=(10, 120, 250), depth_z16=3000):
  for sub in ("rgb", "depth", "state", "fingertips", "ft"):
    (folder / sub).mkdir(parents=True, exist_ok=True)
  Image.fromarray(np.full((480, 640, 3), colour, np.uint8)).save(folder / "rgb" / f"{i}.png")
  Image.fromarray(np.full((480, 640), depth_z16, np.uint16)).save(folder / "depth" / f"{i}.png")
  (folder / "state" / f"{i}.txt").write_text(repr(robot))
  np.savez(folder / "fingertips" / f"{i}.npz", **markers)
  np.save(folder / "ft" / f"{i}.npy", np.asarray(ft, np.float64))


@pytest.fixture
def raw(tmp_path):
  folder = tmp_path / "raw" / "train" / FOLDER
  write_frame(folder, 0, START, START_MARKERS, OFFSET + [0, 0, 1, 0, 0, 0])
  write_frame(folder, 1, START, START_MARKERS, OFFSET, colour=(200, 0, 0))
  write_frame(folder, 5, GOAL, GOAL_MARKERS, OFFSET + [0.5, 0, -3.0, 0, 0, 0])
  behind = {k: v * np.array([1, 1, -1]) for k, v in GOAL_MARKERS.items()}
  write_frame(folder, 6, START, behind, OFFSET)
  np.savez(folder / "keyframe_list.npz", keyframe_index_list=np.array([0, 1, 5, 6]),
           keyframe_step_list=np.array([0, 0, 1, 1]))
  np.save(folder / "ft_calibration.npy", OFFSET)
  (folder / "prompt.txt").write_text("pick up the apple\n")
  return tmp_path / "raw", folder


def test_forward_kinematics_moves_along_the_robot_axes():
  base = original.camera_pose(_state(START))
  def moved(**change):
    return original.camera_pose(_state(dict(START, **change)))[:3, 3] - base[:3, 3]
  np.testing.assert_allclose(moved(z=START["z"] + 0.1), [0, 0, 0.1], atol=2e-3)  # lift: up
  np.testing.assert_allclose(moved(x=0.2), [0.2, 0, 0], atol=1e-12)              # base: forward
  arm = moved(y=START["y"] + 0.1)                                                  # arm: sideways
  np.testing.assert_allclose(np.linalg.norm(arm), 0.1, rtol=1e-9)
  assert abs(arm[2]) < 2e-3 and abs(arm[1]) > 0.099
  rotation = base[:3, :3]
  np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
  # Wrist joints only rotate the camera about the wrist: the camera stays within 20 cm.
  assert np.linalg.norm(moved(yaw=1.0, pitch=0.3, roll=0.5)) < 0.2


def test_goal_to_start_frame_round_trip_and_rigidity():
  start, goal = _state(START), _state(FAR_GOAL)
  points = np.array([[0.1, 0.0, 0.4], [-0.2, 0.1, 0.3]])
  there = original.goal_to_start_frame(points, start, goal)
  np.testing.assert_allclose(original.goal_to_start_frame(there, goal, start), points, atol=1e-12)
  np.testing.assert_allclose(np.linalg.norm(there[0] - there[1]),
                             np.linalg.norm(points[0] - points[1]), rtol=1e-12)
  np.testing.assert_allclose(original.goal_to_start_frame(points, start, start), points, atol=1e-12)


def test_marker_contacts_hand_computed():
  left, right = np.array([-0.05, 0.0, 0.3]), np.array([0.05, 0.0, 0.3])
  # normal = left x right = (0, 0.03, 0); left x normal ~ (-0.3, 0, -0.05) and right x normal ~
  # (-0.3, 0, 0.05), scaled to 2.5 cm: both contacts move 2.5 cm inwards (and slightly away).
  direction = np.array([-0.3, 0.0, -0.05]) / np.hypot(0.3, 0.05)
  contacts = original.marker_contacts(left, right)
  np.testing.assert_allclose(contacts[0], left - 0.025 * direction, atol=1e-12)
  np.testing.assert_allclose(contacts[1], right + 0.025 * (direction * [1, 1, -1]), atol=1e-12)
  np.testing.assert_allclose(np.linalg.norm(contacts - [left, right], axis=-1), 0.025)


def test_state_from_nested_status():
  status = {"base": {"x": 0.1}, "lift": {"pos": 0.8}, "arm": {"pos": 0.2},
            "end_of_arm": {"wrist_roll": {"pos": 0.0}, "wrist_pitch": {"pos": -0.3},
                           "wrist_yaw": {"pos": 0.1}, "stretch_gripper": {"pos_pct": 5}}}
  assert original.state_from_status(status) == {"x": 0.1, "lift": 0.8, "arm": 0.2, "roll": 0.0,
                                                "pitch": -0.3, "yaw": 0.1}


def test_build_converts_pairs_with_known_geometry(raw, tmp_path):
  root, _ = raw
  path = original.build({"train": root}, tmp_path / "out", image_size=SIZE)
  builder = tfds.builder_from_directory(str(path))
  source = builder.as_data_source("train")
  assert len(source) == 2   # 2 start frames x 1 in-view goal (the goal behind the camera is dropped)
  assert builder.info.metadata["tasks"] == ["pick up the apple"]
  by_key = sorted((source[i] for i in range(2)), key=lambda e: int(e["rgb"][0, 0, 0]))
  first, second = by_key
  # The goal differs from the start by a lift of LIFT_DELTA only, and the lift moves the camera
  # straight up: goal contacts shift by LIFT_DELTA along world-up seen from the start camera.
  up_in_start_camera = original.camera_pose(_state(START))[:3, :3].T @ np.array([0.0, 0.0, 1.0])
  goal_contacts = original.marker_contacts(GOAL_MARKERS["left"], GOAL_MARKERS["right"])
  expected = goal_contacts + LIFT_DELTA * up_in_start_camera
  np.testing.assert_allclose(first["goal_fingertips"], expected, atol=5e-4)
  np.testing.assert_allclose(second["goal_fingertips"], first["goal_fingertips"])
  np.testing.assert_allclose(first["fingertips"],
                             original.marker_contacts(START_MARKERS["left"],
                                                      START_MARKERS["right"]), atol=1e-6)
  np.testing.assert_allclose(first["goal_applied_force"], [0.5, 0, -3.0], atol=1e-6)
  np.testing.assert_allclose(first["applied_force"], [0, 0, 1], atol=1e-6)
  np.testing.assert_allclose(second["applied_force"], [0, 0, 0], atol=1e-6)
  assert first["prompt"].decode() == "pick up the apple, grasp" and first["primitive_index"] == 1
  assert first["rgb"].shape == (SIZE, SIZE, 3)
  np.testing.assert_array_equal(first["rgb"][5, 5], [10, 120, 250])
  np.testing.assert_array_equal(second["rgb"][5, 5], [200, 0, 0])
  np.testing.assert_allclose(first["depth"], 3000 * 9.9999e-5, rtol=1e-6)
  s = SIZE
  np.testing.assert_allclose(first["intrinsics"], [431.125 * s / 640, 430.667 * s / 480,
                                                   (311.508 + 0.5) * s / 640 - 0.5,
                                                   (237.872 + 0.5) * s / 480 - 0.5], rtol=1e-6)
  assert first["goal_grip_force"] == 0.0


@pytest.mark.parametrize("damage, named", [
    ("corrupt_rgb", "rgb/1.png"),
    ("missing_ft", "ft/5.npy"),
    ("missing_prompt", "prompt.txt"),
])
def test_bad_files_name_folder_and_file_and_leave_nothing(raw, tmp_path, damage, named):
  root, folder = raw
  if damage == "corrupt_rgb":
    (folder / "rgb" / "1.png").write_bytes(b"not a png")
  elif damage == "missing_ft":
    (folder / "ft" / "5.npy").unlink()
  else:
    (folder / "prompt.txt").unlink()
  out = tmp_path / "out"
  with pytest.raises(original.OriginalDataError, match=f"{FOLDER}.*{named}"):
    original.build({"train": root}, out, image_size=SIZE)
  leftovers = list(out.iterdir()) if out.exists() else []
  assert leftovers == [], leftovers
