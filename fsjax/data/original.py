"""The original ForceSight release's on-disk data, converted to the fsjax schema (`forcesight_original`).

Source layout (REFERENCE §5): one folder per primitive transition, named
`<prompt_with_underscores>_<folder>_frame_X_Y_<k>` (X = 1-based index of the primitive), holding
rgb/<i>.png, depth/<i>.png (uint16 z16), state/<i>.txt (robot status dict as text), fingertips/<i>.npz
(left, right: ArUco marker positions in that frame's camera frame, m), ft/<i>.npy (force N, torque
Nm), ft_calibration.npy (the sensor's 6-vector offset), keyframe_list.npz (keyframe_index_list,
keyframe_step_list: 0 = start frame, 1 = goal frame) and prompt.txt (the task).

Every start frame is paired with every goal frame of its folder (the original's bipartite loader).
Per pair: the goal's marker positions become contact points (2.5 cm off the markers, as the
original), then move from the goal camera frame into the start camera frame with the Stretch's
forward kinematics, p_start = T(q_start)^-1 T(q_goal) p_goal, where T is the pose of the URDF's
`egocam_link` (the original treats that link as the camera frame). Forces are ft[:3] minus the
calibration offset, in the wrist sensor's frame as the original trains on them. Pairs whose goal
centroid projects outside the 640x480 view (or lies behind the camera) are dropped.

Images: cv2 wrote the BGR8 frames, so the PNG files hold ordinary RGB and PIL decodes them to RGB
(cv2.imread would return BGR, which is what the original fed its network). Depth is z16 * 9.9999e-5
m. Both are resized from 640x480 to the configured size (rgb bilinear, depth nearest) with the
intrinsics scaled in the pixel-centre convention (`pipeline.resize_example`); lens distortion is
ignored.

Command: python -m fsjax.data.original --train=RAW/train --test=RAW/test --out_dir=DATA

Grip force: the original estimates it with a small learned MLP (gripper position, effort, fingertip
distance). Pass `grip_force_fn(status, fingertips) -> N` to use such a model; without one the grip
forces are 0 and the dataset's metadata says so.
"""
from __future__ import annotations

import ast
import dataclasses
import os
import re
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np
from absl import logging
from etils import epath
from PIL import Image

from fsjax import text_prompts
from fsjax.data import pipeline, writer

NAME = "forcesight_original"
IMAGE_WH = (640, 480)
# D405 at 640x480 (REFERENCE §5).
INTRINSICS_640 = np.array([431.125, 430.667, 311.508, 237.872], np.float64)
DEPTH_SCALE_M = 9.9999e-5
MARKER_TO_CONTACT_M = 0.025

# Primitive sequences chosen by keyword, in the original's order of checks (REFERENCE §6).
_PRIMITIVES_BY_KEYWORD = (
    (("pick", "grab", "take"), ("approach", "grasp", "lift")),
    (("place", "put", "drop"), ("approach", "ungrasp")),
    (("switch", "push", "flip", "close"), ("approach", "push")),
    (("open", "pull"), ("approach", "grasp", "pull", "ungrasp")),
)
_FOLDER_NAME = re.compile(r".*_frame_(\d+)_(\d+)_(\d+)$")

# Stretch RE1 kinematic chain from the base to the wrist camera, from the original's URDF
# (robot/stretch_robot.urdf, generated from stretch_description): (name, type, xyz, rpy, axis, q).
# The original prepends a prismatic x joint for base translation and splits the arm extension
# equally over the four telescoping joints.
_CHAIN = (
    ("joint_fake_x", "prismatic", (0, 0, 0), (0, 0, 0), (1, 0, 0), "x"),
    ("joint_mast", "fixed", (-0.07, 0.134999999999998, 0.0284000000000001),
     (1.5707963267949, 0, 0.00925318926571245), None, None),
    ("joint_lift", "prismatic", (-0.0369217062323472, 0.165471199999996, -0.000341653286793524),
     (-1.57079632679552, 1.5615431375292, -6.2942004366467e-13), (0, 0, 1), "lift"),
    ("joint_arm_l4", "fixed", (-0.25471, 0, 0), (1.5708, -3.1019e-16, -1.5708), None, None),
    ("joint_arm_l3", "prismatic", (0, 0, 0.013), (3.5742e-16, 3.2123e-16, -2.4565e-16), (0, 0, 1),
     "arm/4"),
    ("joint_arm_l2", "prismatic", (0, 0, 0.013),
     (2.91385731014123e-16, 4.44300759504684e-17, 3.25691080516352e-16), (0, 0, 1), "arm/4"),
    ("joint_arm_l1", "prismatic", (0, 0, 0.013),
     (7.41596560408007e-17, 1.33876788296791e-16, -2.44545873596083e-16), (0, 0, 1), "arm/4"),
    ("joint_arm_l0", "prismatic", (0, 0, -0.0137499999999938),
     (-3.05317390622457e-16, -4.23236224076729e-16, -2.68425135229209e-17), (0, 0, 1), "arm/4"),
    ("joint_wrist_yaw", "revolute", (0.083, -0.03075, 0), (1.5708, 4.2595e-14, 2.6415e-15),
     (0, 0, -1), "yaw"),
    ("joint_wrist_yaw_bottom", "fixed", (0, 0, 0),
     (-3.14159265358979, 1.13367999021379e-14, 1.57079632679489), None, None),
    ("joint_wrist_pitch", "revolute", (0, -0.0195500000000002, -0.0247499999999984),
     (1.5707963267949, -8.12895570882604e-15, -3.14159265358979), (0, 0, -1), "pitch"),
    ("joint_wrist_roll", "revolute", (-0.0188587444076125, -0.0239999999998942, 0.01955),
     (3.14159265358979, 1.5707963267949, 0), (0, 0, 1), "roll"),
    ("joint_straight_gripper", "fixed", (0, 0, 0.0455),
     (3.54987407349455e-30, 3.24021254484265e-20, -3.14159265358979), None, None),
    ("joint_egocam_straight_gripper", "fixed", (0.0, 0.095, 0.02), (-0.1745, 0, 3.14), None, None),
)
STATE_KEYS = ("x", "lift", "arm", "roll", "pitch", "yaw")


class OriginalDataError(ValueError):
  """A transition folder is missing a file, or holds one that cannot be read or makes no sense."""


def _rotation(axis, angle) -> np.ndarray:
  axis = np.asarray(axis, np.float64)
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _origin(xyz, rpy) -> np.ndarray:
  """URDF origin: fixed-axis roll, pitch, yaw, i.e. R = Rz(yaw) Ry(pitch) Rx(roll)."""
  roll, pitch, yaw = rpy
  m = np.eye(4)
  m[:3, :3] = (_rotation((0, 0, 1), yaw) @ _rotation((0, 1, 0), pitch)
               @ _rotation((1, 0, 0), roll))
  m[:3, 3] = xyz
  return m


def camera_pose(state: Mapping[str, float]) -> np.ndarray:
  """4x4 pose of the wrist camera (egocam_link) in the base's odometry frame, for STATE_KEYS."""
  pose = np.eye(4)
  for _, kind, xyz, rpy, axis, q_name in _CHAIN:
    pose = pose @ _origin(xyz, rpy)
    if kind == "fixed":
      continue
    q = state["arm"] / 4.0 if q_name == "arm/4" else state[q_name]
    motion = np.eye(4)
    if kind == "prismatic":
      motion[:3, 3] = np.asarray(axis, np.float64) * q
    else:
      motion[:3, :3] = _rotation(axis, q)
    pose = pose @ motion
  return pose


def goal_to_start_frame(points_goal: np.ndarray, start_state, goal_state) -> np.ndarray:
  """Points (..., 3) in the goal frame's camera frame -> the start frame's camera frame."""
  relative = np.linalg.inv(camera_pose(start_state)) @ camera_pose(goal_state)
  return points_goal @ relative[:3, :3].T + relative[:3, 3]


def marker_contacts(left_marker: np.ndarray, right_marker: np.ndarray) -> np.ndarray:
  """Fingertip ArUco marker centres -> (2, 3) contact points, each 2.5 cm off its marker within
  the plane through the camera centre and both markers (as the original's loader)."""
  normal = np.cross(left_marker, right_marker)
  offsets = [np.cross(m, normal) for m in (left_marker, right_marker)]
  norms = [np.linalg.norm(o) for o in offsets]
  if min(norms) < 1e-12:
    raise ValueError("fingertip markers are collinear with the camera centre")
  left = left_marker - offsets[0] * MARKER_TO_CONTACT_M / norms[0]
  right = right_marker + offsets[1] * MARKER_TO_CONTACT_M / norms[1]
  return np.stack([left, right])


def state_from_status(status: Mapping) -> dict[str, float]:
  """A robot status dict (stretch_body's nested form or stretch_remote's compact one) -> joints."""
  if "lift" in status and isinstance(status["lift"], Mapping):
    eoa = status["end_of_arm"]
    state = {"x": status["base"]["x"], "lift": status["lift"]["pos"], "arm": status["arm"]["pos"],
             "roll": eoa["wrist_roll"]["pos"], "pitch": eoa["wrist_pitch"]["pos"],
             "yaw": eoa["wrist_yaw"]["pos"]}
  else:  # compact: z = lift, y = arm extension.
    state = {"x": status["x"], "lift": status["z"], "arm": status["y"], "roll": status["roll"],
             "pitch": status["pitch"], "yaw": status["yaw"]}
  return {k: float(v) for k, v in state.items()}


def primitive_sequence(task: str) -> tuple[str, ...]:
  for keywords, primitives in _PRIMITIVES_BY_KEYWORD:
    if any(k in task for k in keywords):
      return primitives
  raise ValueError(f"no primitive sequence for task {task!r} (no known keyword)")


@dataclasses.dataclass(frozen=True)
class Transition:
  folder: epath.Path
  task: str
  primitive_index: int
  primitive: str
  start_frames: tuple[int, ...]
  goal_frames: tuple[int, ...]
  ft_offset: np.ndarray


def _fail(folder, name, why) -> OriginalDataError:
  return OriginalDataError(f"{folder}: {name}: {why}")


def _read(folder: epath.Path, name: str, loader: Callable):
  path = folder / name
  if not path.exists():
    raise _fail(folder, name, "missing")
  try:
    return loader(path)
  except Exception as e:  # Readers raise many types for corrupt data; name the file instead.
    raise _fail(folder, name, f"unreadable ({type(e).__name__}: {e})") from e


def _load_npy(path):
  with path.open("rb") as f:
    return np.load(f, allow_pickle=False)


def _load_npz(path):
  with path.open("rb") as f, np.load(f, allow_pickle=False) as data:
    return {k: data[k] for k in data.files}


def _load_image(path, mode):
  with path.open("rb") as f, Image.open(f) as image:
    image.load()
    array = np.asarray(image.convert("RGB") if mode == "rgb" else image)
  if array.shape[:2] != IMAGE_WH[::-1]:
    raise ValueError(f"shape {array.shape}, expected {IMAGE_WH[1]}x{IMAGE_WH[0]}")
  if mode == "depth" and (array.ndim != 2 or array.dtype.kind not in "ui"):
    raise ValueError(f"depth must be a single-channel 16-bit PNG, got {array.dtype} {array.shape}")
  return array


def _load_status(path):
  return ast.literal_eval(path.read_text())


def read_transition(folder) -> Transition:
  """Parses a transition folder's name, prompt, keyframe list and calibration (no frames yet)."""
  folder = epath.Path(folder)
  match = _FOLDER_NAME.match(folder.name)
  if not match:
    raise _fail(folder, "folder name", "does not end in _frame_X_Y_<k>")
  task = _read(folder, "prompt.txt", lambda p: p.read_text().strip())
  if not task:
    raise _fail(folder, "prompt.txt", "empty")
  try:
    primitives = primitive_sequence(task)
  except ValueError as e:
    raise _fail(folder, "prompt.txt", str(e)) from e
  index = int(match.group(1)) - 1
  if not 0 <= index < len(primitives):
    raise _fail(folder, "folder name", f"primitive {index + 1} is outside {primitives}")
  keyframes = _read(folder, "keyframe_list.npz", _load_npz)
  if {"keyframe_index_list", "keyframe_step_list"} - set(keyframes):
    raise _fail(folder, "keyframe_list.npz", f"has {sorted(keyframes)}, expected "
                "keyframe_index_list and keyframe_step_list")
  frames = np.asarray(keyframes["keyframe_index_list"]).astype(np.int64)
  steps = np.asarray(keyframes["keyframe_step_list"])
  if frames.shape != steps.shape or frames.ndim != 1:
    raise _fail(folder, "keyframe_list.npz", f"index {frames.shape} and step {steps.shape} lists "
                "differ in shape")
  offset = _read(folder, "ft_calibration.npy", _load_npy).astype(np.float64).reshape(-1)
  if offset.shape != (6,):
    raise _fail(folder, "ft_calibration.npy", f"shape {offset.shape}, expected (6,)")
  return Transition(folder, task, index, primitives[index], tuple(frames[steps == 0].tolist()),
                    tuple(frames[steps == 1].tolist()), offset)


def _read_frame(folder: epath.Path, i: int) -> dict:
  markers = _read(folder, f"fingertips/{i}.npz", _load_npz)
  if {"left", "right"} - set(markers):
    raise _fail(folder, f"fingertips/{i}.npz", f"has {sorted(markers)}, expected left and right")
  ft = _read(folder, f"ft/{i}.npy", _load_npy).astype(np.float64).reshape(-1)
  if ft.shape != (6,):
    raise _fail(folder, f"ft/{i}.npy", f"shape {ft.shape}, expected (6,)")
  status = _read(folder, f"state/{i}.txt", _load_status)
  try:
    state = state_from_status(status)
    contacts = marker_contacts(np.asarray(markers["left"], np.float64).reshape(3),
                               np.asarray(markers["right"], np.float64).reshape(3))
  except (KeyError, TypeError, ValueError) as e:
    raise _fail(folder, f"state/{i}.txt or fingertips/{i}.npz", f"{type(e).__name__}: {e}") from e
  return {"status": status, "state": state, "ft": ft, "contacts": contacts}


def _in_view(point: np.ndarray) -> bool:
  fx, fy, cx, cy = INTRINSICS_640
  if point[2] <= 0:
    return False
  u, v = fx * point[0] / point[2] + cx, fy * point[1] / point[2] + cy
  return 0 <= u <= IMAGE_WH[0] and 0 <= v <= IMAGE_WH[1]


def transition_examples(t: Transition, image_size: int, episode_id: int,
                        grip_force_fn=None) -> Iterator[tuple[str, dict]]:
  """(key, example) for every start x goal pair of one transition whose goal is in view."""
  grip = grip_force_fn or (lambda status, fingertips: 0.0)
  goals = {g: _read_frame(t.folder, g) for g in t.goal_frames}
  for s in t.start_frames:
    start = _read_frame(t.folder, s)
    rgb = depth = None  # decoded only if some goal of this start frame is in view
    for g, goal in goals.items():
      tips = goal_to_start_frame(goal["contacts"], start["state"], goal["state"])
      if not _in_view(tips.mean(axis=0)):
        continue
      if rgb is None:
        rgb = _read(t.folder, f"rgb/{s}.png", lambda p: _load_image(p, "rgb"))
        depth = _read(t.folder, f"depth/{s}.png", lambda p: _load_image(p, "depth"))
      example = {
          "rgb": rgb,
          "depth": (depth.astype(np.float64) * DEPTH_SCALE_M).astype(np.float32),
          "prompt": text_prompts.primitive_prompt(t.task, t.primitive),
          "task": t.task,
          "primitive": t.primitive,
          "primitive_index": np.int32(t.primitive_index),
          "goal_fingertips": tips.astype(np.float32),
          "goal_applied_force": (goal["ft"][:3] - t.ft_offset[:3]).astype(np.float32),
          "goal_grip_force": np.float32(grip(goal["status"], tips)),
          "fingertips": start["contacts"].astype(np.float32),
          "applied_force": (start["ft"][:3] - t.ft_offset[:3]).astype(np.float32),
          "grip_force": np.float32(grip(start["status"], start["contacts"])),
          "intrinsics": INTRINSICS_640.astype(np.float32),
          "episode_id": np.int64(episode_id),
          "scene_seed": np.int64(-1),  # real robot data: no simulated scene
      }
      yield f"{t.folder.name}/{s}_{g}", pipeline.resize_example(example, image_size)


def find_transitions(root) -> list[epath.Path]:
  """Transition folders (those holding keyframe_list.npz) under `root`, sorted."""
  root = epath.Path(root)
  if not root.is_dir():
    raise OriginalDataError(f"{root}: not a directory")
  found, pending = [], [root]
  while pending:  # breadth-first walk (epath has no recursive glob)
    folder = pending.pop()
    if (folder / "keyframe_list.npz").exists():
      found.append(folder)
    else:
      pending.extend(child for child in folder.iterdir() if child.is_dir())
  found.sort(key=os.fspath)
  if not found:
    raise OriginalDataError(f"{root}: no transition folders (none holds keyframe_list.npz)")
  return found


def build(splits: Mapping[str, str | Sequence[str]], out_dir, image_size: int = 224,
          grip_force_fn=None, overwrite: bool = False) -> epath.Path:
  """Converts original-format folders to the tfds dataset `forcesight_original` under out_dir.

  splits: split name -> a root folder (or several) searched for transition folders.
  grip_force_fn: optional (status dict, fingertips (2, 3)) -> grip force in N.
  Every folder's name, prompt, keyframe list and calibration are checked before anything is
  written; a frame file that is missing or corrupt raises OriginalDataError naming the folder and
  the file, and leaves no dataset behind (the writer only renames a complete one into place).
  Returns the dataset folder (for tfds.builder_from_directory).
  """
  transitions = {}
  for split, roots in splits.items():
    roots = [roots] if isinstance(roots, (str, os.PathLike)) else list(roots)
    folders = [f for root in roots for f in find_transitions(root)]
    transitions[split] = [read_transition(f) for f in folders]
    for t in transitions[split]:
      if not t.start_frames or not t.goal_frames:
        logging.warning("%s: no start or no goal keyframes; it contributes nothing", t.folder)

  def stream(split):
    def examples():
      for episode_id, t in enumerate(transitions[split]):
        yield from transition_examples(t, image_size, episode_id, grip_force_fn)
    return examples

  tasks = sorted({t.task for ts in transitions.values() for t in ts})
  metadata = {
      "source": "ForceSight original release format",
      "source_folders": {s: [os.fspath(t.folder) for t in ts] for s, ts in transitions.items()},
      "tasks": tasks,
      "applied_force_frame": "wrist F/T sensor (ft[:3] - ft_calibration[:3]), as the original",
      "grip_force": "grip_force_fn" if grip_force_fn else "zero: no grip-force model given",
  }
  return writer.write_dataset(out_dir, NAME, {s: stream(s) for s in transitions}, image_size,
                              description=__doc__.splitlines()[0], metadata=metadata,
                              overwrite=overwrite)


def main(argv):
  del argv
  from absl import flags  # pylint: disable=g-import-not-at-top
  f = flags.FLAGS
  splits = {name: roots for name, roots in (("train", f.train), ("val", f.val), ("test", f.test))
            if roots}
  if not splits:
    raise SystemExit("give --train, --val and/or --test: folders holding transition folders")
  print(build(splits, f.out_dir, image_size=f.image_size, overwrite=f.overwrite))


if __name__ == "__main__":
  from absl import app, flags  # pylint: disable=g-import-not-at-top
  flags.DEFINE_list("train", [], "Root folder(s) of the training transitions.")
  flags.DEFINE_list("val", [], "Root folder(s) of validation transitions (choosing checkpoints: "
                    "train with --config.data.val_split=val).")
  flags.DEFINE_list("test", [], "Root folder(s) of the test transitions.")
  flags.DEFINE_string("out_dir", "", "Where to write forcesight_original/<version>.")
  flags.DEFINE_integer("image_size", 224, "Stored (square) image size.")
  flags.DEFINE_bool("overwrite", False, "Replace an existing dataset of this version.")
  flags.mark_flag_as_required("out_dir")
  app.run(main)
