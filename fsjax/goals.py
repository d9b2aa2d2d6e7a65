"""Visual-force goals: fingertip geometry, camera projection, the affordance label and decoding.

Everything here is pure jnp and works under jit and vmap; leading batch dimensions broadcast.

Pixel convention (used by `project`, `affordance_label` and `decode` alike): OpenCV's, where the
integer coordinate (x, y) = (column, row) is the *centre* of that pixel. `project` returns
continuous coordinates in that convention; the label marks the pixels whose centres fall inside
the circle; `decode` unprojects the integer coordinates of the argmax pixel. So a prediction that
matches the label peaks at the pixel nearest to the projected point.

Frames and units: OpenCV optical camera frame (x right, y down, z forward), metres, radians.
Intrinsics are (fx, fy, cx, cy) at the image size they are used with (no lens distortion).
"""
from typing import Tuple

import flax.struct
import jax
import jax.numpy as jnp

# The original draws its label on the D405's 640x480 canvas and nearest-resizes it to the model
# size, so a circle of radius r there is an ellipse of radii (r*S/640, r*S/480) on an SxS input.
ORIGINAL_IMAGE_WH = (640, 480)


@flax.struct.dataclass
class VisualForceGoal:
  """A decoded goal, one per example, in the camera frame of the image it was predicted from."""
  pixel: jax.Array           # (B, 2) float (x, y) of the affordance peak, model-image pixels
  confidence: jax.Array      # (B,) peak of the softmax over all pixels
  ray_distance: jax.Array    # (B,) m, distance from the camera centre to the goal point
  position: jax.Array        # (B, 3) m, goal centroid
  width: jax.Array           # (B,) m
  yaw: jax.Array             # (B,) rad
  fingertips: jax.Array      # (B, 2, 3) m, (left, right)
  applied_force: jax.Array   # (B, 3) N
  grip_force: jax.Array      # (B,) N
  primitive: jax.Array       # (B,) int32, argmax of the primitive logits


def fingertips_to_goal(fingertips: jax.Array) -> Tuple[jax.Array, jax.Array, jax.Array]:
  """(..., 2, 3) (left, right) -> centroid (..., 3), width (...,), yaw (...,).

  Yaw is the angle of (right - left) in the camera's x-z plane; its y component is ignored, so
  only points whose difference lies in that plane survive a round trip exactly.
  """
  fingertips = jnp.asarray(fingertips)
  left, right = fingertips[..., 0, :], fingertips[..., 1, :]
  delta = right - left
  centroid = 0.5 * (left + right)
  width = jnp.linalg.norm(delta, axis=-1)
  yaw = jnp.arctan2(delta[..., 2], delta[..., 0])
  return centroid, width, yaw


def goal_to_fingertips(centroid: jax.Array, width: jax.Array, yaw: jax.Array) -> jax.Array:
  """centroid (..., 3), width (...,), yaw (...,) -> (..., 2, 3): c -/+ (w/2)[cos yaw, 0, sin yaw]."""
  centroid = jnp.asarray(centroid)
  yaw = jnp.asarray(yaw, centroid.dtype)
  direction = jnp.stack([jnp.cos(yaw), jnp.zeros_like(yaw), jnp.sin(yaw)], axis=-1)
  half = 0.5 * jnp.asarray(width, centroid.dtype)[..., None] * direction
  return jnp.stack([centroid - half, centroid + half], axis=-2)


def project(points: jax.Array, intrinsics: jax.Array) -> jax.Array:
  """Camera-frame points (..., 3) -> continuous pixel coordinates (..., 2) (x, y).

  Points at or behind the camera (z <= 0) have no image; they come back as NaN so that callers
  (the dataset filter) can drop them rather than use a mirrored pixel.
  """
  points = jnp.asarray(points)
  intrinsics = jnp.asarray(intrinsics, points.dtype)
  fx, fy, cx, cy = (intrinsics[..., i] for i in range(4))
  z = points[..., 2]
  safe_z = jnp.where(z > 0, z, 1.0)
  x = fx * points[..., 0] / safe_z + cx
  y = fy * points[..., 1] / safe_z + cy
  pixel = jnp.stack([x, y], axis=-1)
  return jnp.where((z > 0)[..., None], pixel, jnp.nan)


def unproject_ray_distance(pixel: jax.Array, ray_distance: jax.Array,
                           intrinsics: jax.Array) -> jax.Array:
  """Pixel (..., 2) and distance along its ray (...,) -> camera-frame point (..., 3).

  u = (x - cx)/fx, v = (y - cy)/fy, z = sqrt(r^2 / (1 + u^2 + v^2)), point = (u z, v z, z).
  """
  pixel = jnp.asarray(pixel)
  intrinsics = jnp.asarray(intrinsics, pixel.dtype)
  ray_distance = jnp.asarray(ray_distance, pixel.dtype)
  fx, fy, cx, cy = (intrinsics[..., i] for i in range(4))
  u = (pixel[..., 0] - cx) / fx
  v = (pixel[..., 1] - cy) / fy
  z = ray_distance / jnp.sqrt(1.0 + u * u + v * v)
  return jnp.stack([u * z, v * z, z], axis=-1)


def label_radii(image_size: int, radius_px: float) -> Tuple[float, float]:
  """Radii (x, y) in model pixels of a circle of `radius_px` drawn at 640x480."""
  width, height = ORIGINAL_IMAGE_WH
  return radius_px * image_size / width, radius_px * image_size / height


def affordance_label(centroid_px: jax.Array, image_size: int, radius_px: float) -> jax.Array:
  """Binary goal map (..., S, S) float32: the original's circle, as seen at the model size.

  centroid_px: (..., 2) continuous (x, y) in model pixels. The centre is clipped into the image
  first (as the original does), so a goal just outside the view still marks its border.
  radius_px: the radius on the 640x480 canvas; it becomes an ellipse on the SxS model image.
  """
  centroid_px = jnp.asarray(centroid_px, jnp.float32)
  radius_x, radius_y = label_radii(image_size, radius_px)
  centre = jnp.clip(centroid_px, 0.0, image_size - 1.0)
  coords = jnp.arange(image_size, dtype=jnp.float32)
  dx = (coords - centre[..., 0, None]) / radius_x        # (..., S) over columns
  dy = (coords - centre[..., 1, None]) / radius_y        # (..., S) over rows
  inside = dy[..., :, None] ** 2 + dx[..., None, :] ** 2 <= 1.0
  # The pixel nearest the centre is always marked, so that images too small for the ellipse to
  # cover a pixel centre (radii < 0.5 px, below ~S=32) still get a positive at the goal.
  nearest = jnp.round(centre)
  at_x = coords == nearest[..., 0, None]
  at_y = coords == nearest[..., 1, None]
  inside = inside | (at_y[..., :, None] & at_x[..., None, :])
  return inside.astype(jnp.float32)


def _window_mean(image: jax.Array, row: jax.Array, col: jax.Array, window: int) -> jax.Array:
  """Mean of image (H, W) over the window x window block centred at (row, col), clipped."""
  half = window // 2
  rows = jnp.arange(image.shape[0])
  cols = jnp.arange(image.shape[1])
  in_rows = jnp.abs(rows - row) <= half
  in_cols = jnp.abs(cols - col) <= half
  weights = (in_rows[:, None] & in_cols[None, :]).astype(image.dtype)
  return jnp.sum(image * weights) / jnp.sum(weights)


def depth_output_to_metres(depth_output: jax.Array, depth_output_scale: float) -> jax.Array:
  """The one conversion from the depth head's units (metres * depth_output_scale) to metres."""
  return depth_output / depth_output_scale


def decode(outputs, intrinsics: jax.Array, window: int = 3,
           depth_output_scale: float = 1.0) -> VisualForceGoal:
  """Model outputs (a ForceSightOutputs batch) -> VisualForceGoal.

  The goal pixel is the argmax of the affordance logits; its confidence is the peak of the softmax
  over all H*W pixels. The ray distance is the depth map averaged over a `window` x `window` block
  around the peak (clipped at the border): the original averages a 4x4 block of its 640x480
  upsampled map, i.e. about 1.5x2 pixels at 224, so 3 is the nearest odd window at the model size.
  depth_output_scale: the depth head's units per metre (1.0 for fsjax models, which predict metres;
  1/6.5535 for a converted original checkpoint, config.model.depth_output_scale).
  """
  if window < 1 or window % 2 == 0:
    raise ValueError(f"decode window must be a positive odd number of pixels, got {window}")
  logits = outputs.affordance_logits
  if logits.ndim != 3:
    raise ValueError(f"affordance_logits must be (B, H, W), got shape {logits.shape}")
  batch, height, width = logits.shape
  flat = logits.reshape(batch, height * width)
  index = jnp.argmax(flat, axis=-1)
  row, col = index // width, index % width
  confidence = jnp.exp(jnp.max(flat, axis=-1) - jax.nn.logsumexp(flat, axis=-1))
  depth = jax.vmap(_window_mean, in_axes=(0, 0, 0, None))(outputs.depth, row, col, window)
  ray_distance = depth_output_to_metres(depth, depth_output_scale)
  pixel = jnp.stack([col, row], axis=-1).astype(jnp.float32)
  position = unproject_ray_distance(pixel, ray_distance, intrinsics)
  goal_width = outputs.width
  yaw = outputs.yaw
  return VisualForceGoal(
      pixel=pixel,
      confidence=confidence,
      ray_distance=ray_distance,
      position=position,
      width=goal_width,
      yaw=yaw,
      fingertips=goal_to_fingertips(position, goal_width, yaw),
      applied_force=outputs.applied_force,
      grip_force=outputs.grip_force,
      primitive=jnp.argmax(outputs.primitive_logits, axis=-1).astype(jnp.int32),
  )
