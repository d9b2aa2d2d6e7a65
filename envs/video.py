"""Videos through MuJoCo's OpenGL renderer, and an mp4 writer with optional overlays.

The ray caster (envs/camera.py) is what the policy sees; this path is for people: nicer pictures
of rollouts, from the wrist camera or any other, and the depth cross-check in the tests. Set
`MUJOCO_GL=egl` (or `osmesa`) before importing mujoco on a headless machine.

A MuJoCo camera gets the ray camera's pinhole intrinsics through `match_intrinsics`. MuJoCo's
convention, checked against its depth buffer: with sensor size s and resolution (W, H), the
principal point is an offset from the image centre measured from pixel edges, so OpenCV's
(cx, cy) maps to principalpixel (W/2 - 0.5 - cx, H/2 - 0.5 - cy).
"""
import copy
import warnings
from typing import Iterable, Optional, Sequence

import mujoco
import numpy as np

_PIXEL_PITCH = 1e-5  # any sensor pitch works: MuJoCo only uses focal / sensor-size ratios


def match_intrinsics(mj_model: mujoco.MjModel, camera: str, intrinsics: Sequence[float],
                     height: int, width: int) -> None:
  """Give a MuJoCo camera the pinhole (fx, fy, cx, cy) of an H x W image, in place."""
  cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  if cam_id < 0:
    raise ValueError(f"no camera named {camera!r} in the model")
  fx, fy, cx, cy = (float(x) for x in intrinsics)
  mj_model.cam_sensorsize[cam_id] = (width * _PIXEL_PITCH, height * _PIXEL_PITCH)
  mj_model.cam_resolution[cam_id] = (width, height)
  mj_model.cam_intrinsic[cam_id] = np.array(
      [fx, fy, width / 2 - 0.5 - cx, height / 2 - 0.5 - cy]) * _PIXEL_PITCH


class GLCamera:
  """`mujoco.Renderer` on one camera: `rgb(data)` and `depth(data)` (z-depth, m; far = 0).

  `all_groups` shows every geom group, as the ray camera does by default.
  """

  def __init__(self, mj_model: mujoco.MjModel, camera: str, height: int, width: int,
               intrinsics: Optional[Sequence[float]] = None, all_groups: bool = True):
    if intrinsics is not None:
      mj_model = copy.deepcopy(mj_model)
      match_intrinsics(mj_model, camera, intrinsics, height, width)
    if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
      raise ValueError(f"no camera named {camera!r} in the model")
    self.model, self.camera = mj_model, camera
    self._renderer = mujoco.Renderer(mj_model, height, width)
    self._option = mujoco.MjvOption()
    if all_groups:
      self._option.geomgroup[:] = 1
    self._far = mj_model.vis.map.zfar * mj_model.stat.extent

  def rgb(self, data: mujoco.MjData) -> np.ndarray:
    self._renderer.disable_depth_rendering()
    self._renderer.update_scene(data, self.camera, scene_option=self._option)
    return self._renderer.render().copy()

  def depth(self, data: mujoco.MjData) -> np.ndarray:
    self._renderer.enable_depth_rendering()
    self._renderer.update_scene(data, self.camera, scene_option=self._option)
    depth = self._renderer.render().copy()
    self._renderer.disable_depth_rendering()
    # The far plane is where nothing was drawn: report no return, as the ray camera does.
    return np.where(depth >= 0.999 * self._far, 0.0, depth).astype(np.float32)

  def close(self) -> None:
    self._renderer.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def overlay(frame: np.ndarray, text: Sequence[str] = (),
            points: Optional[np.ndarray] = None, point_rgb=(255, 40, 40),
            radius: int = 3) -> np.ndarray:
  """Draw text lines (top-left) and pixel markers (N, 2) as (u, v) on a copy of an RGB frame."""
  from PIL import Image, ImageDraw  # pillow is a dependency; imported here to keep envs light
  image = Image.fromarray(np.asarray(frame, np.uint8))
  draw = ImageDraw.Draw(image)
  for u, v in (np.asarray(points).reshape(-1, 2) if points is not None else ()):
    draw.ellipse([u - radius, v - radius, u + radius, v + radius], outline=tuple(point_rgb),
                 width=2)
  for i, line in enumerate(text):
    draw.text((4 + 1, 3 + 12 * i + 1), line, fill=(0, 0, 0))
    draw.text((4, 3 + 12 * i), line, fill=(255, 255, 255))
  return np.asarray(image)


def write_mp4(path: str, frames: Iterable[np.ndarray], fps: float = 15.0,
              texts: Optional[Sequence[Sequence[str]]] = None,
              points: Optional[Sequence[np.ndarray]] = None) -> int:
  """Write RGB uint8 frames to an H.264 mp4 (imageio-ffmpeg); returns the frame count.

  `texts[i]` (lines) and `points[i]` ((N, 2) pixels) are drawn on frame i when given.
  """
  import imageio.v2 as imageio
  count = 0
  with warnings.catch_warnings(), imageio.get_writer(
      path, fps=fps, codec="libx264", quality=7, macro_block_size=1) as writer:
    # ffmpeg starts by fork and exec, and its child runs no Python: jax's warning that a fork
    # from its threads may deadlock does not apply
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                            category=RuntimeWarning)
    for i, frame in enumerate(frames):
      frame = np.asarray(frame)
      if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame {i} must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
      if texts is not None or points is not None:
        frame = overlay(frame, texts[i] if texts is not None else (),
                        points[i] if points is not None else None)
      writer.append_data(frame)
      count += 1
  return count


def render_rollout(mj_model: mujoco.MjModel, datas: Iterable[mujoco.MjData], camera: str,
                   height: int, width: int,
                   intrinsics: Optional[Sequence[float]] = None) -> np.ndarray:
  """RGB frames (T, H, W, 3) of a sequence of MjData (e.g. from `mjx.get_data` per step)."""
  with GLCamera(mj_model, camera, height, width, intrinsics) as cam:
    return np.stack([cam.rgb(d) for d in datas])
