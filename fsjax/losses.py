"""Training targets and the ForceSight loss.

L = w_aff L_aff + w_depth L_depth + w_force L_force + w_grip L_grip + w_prim L_prim
    + w_width L_width + w_yaw L_yaw, with the weights in config.loss:
- L_aff: per-pixel sigmoid BCE on the raw logits with pos_weight 100 against the binary circle
  map, mean over all B*H*W pixels (torch BCEWithLogitsLoss(pos_weight=...)).
- L_depth: mean over all B*H*W pixels of |pred * mask - gt|, mask = the circle map, gt = the goal's
  ray distance on the mask and 0 elsewhere. Off the mask both terms vanish, so it is a masked MAE
  divided by the whole image area (as the original), not by the mask area.
- L_force, L_grip, L_width, L_yaw: MSE in N, N, m, rad (mean over elements).
- L_prim: sigmoid focal loss (alpha, gamma from config) on the one-hot primitive index, mean over
  B*P elements (torchvision.ops.sigmoid_focal_loss, reduction='mean').

Depth units and the depth weight. fsjax predicts ray distance in metres
(config.model.depth_output_scale = 1). The original predicts r / 6.5535, i.e. r in units of
1e-4 m divided by 65535 (0.3 m -> 0.0458), with weight 50000. Since the L1 term is linear in the
scale, 50000 * L1(p / 6.5535, r / 6.5535) = (50000 / 6.5535) * L1(p, r): the SI weight
config.loss.depth = 50000 / 6.5535 ~ 7629.6 keeps the original's effective weight exactly. To
train in the original's units instead, set depth_output_scale = 1/6.5535 and loss.depth = 50000.
Forces (N), width (m) and yaw (rad) are SI in the original already; their weights carry over.
"""
from typing import Dict, Mapping, Tuple

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from fsjax import goals

LOSS_PARTS = ("affordance", "depth", "applied_force", "grip_force", "primitive", "width", "yaw")


@flax.struct.dataclass
class Targets:
  """Per-batch training targets, all derived on device from the dataset fields."""
  centroid: jax.Array         # (B, 3) m, camera frame
  width: jax.Array            # (B,) m
  yaw: jax.Array              # (B,) rad
  pixel: jax.Array            # (B, 2) continuous (x, y) of the projected centroid, model pixels
  affordance: jax.Array       # (B, S, S) float32 {0, 1}
  ray_distance: jax.Array     # (B,) |centroid|, in depth-head units (m * depth_output_scale)
  depth: jax.Array            # (B, S, S) ray_distance on the affordance mask, 0 elsewhere
  applied_force: jax.Array    # (B, 3) N
  grip_force: jax.Array       # (B,) N
  primitive_index: jax.Array  # (B,) int32


def compute_targets(batch: Mapping[str, jax.Array], config: ml_collections.ConfigDict) -> Targets:
  """Dataset batch (goal fingertips, forces, intrinsics at the model size) -> Targets. Jit-able."""
  size = config.model.image_size
  fingertips = jnp.asarray(batch["goal_fingertips"], jnp.float32)
  if fingertips.ndim != 3 or fingertips.shape[1:] != (2, 3):
    raise ValueError(f"goal_fingertips must be (B, 2, 3), got {fingertips.shape}")
  for key in ("rgb", "depth"):
    if key in batch and tuple(batch[key].shape[1:3]) != (size, size):
      raise ValueError(f"batch[{key!r}] is {batch[key].shape[1:3]}, but config.model.image_size "
                       f"is {size}: resize the batch before computing targets")
  intrinsics = jnp.asarray(batch["intrinsics"], jnp.float32)
  centroid, width, yaw = goals.fingertips_to_goal(fingertips)
  pixel = goals.project(centroid, intrinsics)
  affordance = goals.affordance_label(pixel, size, config.loss.affordance_radius_px)
  ray_distance = jnp.linalg.norm(centroid, axis=-1) * config.model.depth_output_scale
  return Targets(
      centroid=centroid,
      width=width,
      yaw=yaw,
      pixel=pixel,
      affordance=affordance,
      ray_distance=ray_distance,
      depth=affordance * ray_distance[:, None, None],
      applied_force=jnp.asarray(batch["goal_applied_force"], jnp.float32),
      grip_force=jnp.asarray(batch["goal_grip_force"], jnp.float32),
      primitive_index=jnp.asarray(batch["primitive_index"], jnp.int32),
  )


def weighted_bce_with_logits(logits: jax.Array, labels: jax.Array, pos_weight: float) -> jax.Array:
  """Elementwise -(pos_weight * y log sigmoid(x) + (1 - y) log(1 - sigmoid(x)))."""
  # softplus(-x) = -log sigmoid(x) and softplus(x) = -log(1 - sigmoid(x)), both stable.
  return pos_weight * labels * jax.nn.softplus(-logits) + (1.0 - labels) * jax.nn.softplus(logits)


def sigmoid_focal_loss(logits: jax.Array, labels: jax.Array, alpha: float,
                       gamma: float) -> jax.Array:
  """Elementwise focal loss of torchvision.ops.sigmoid_focal_loss (reduction='none')."""
  prob = jax.nn.sigmoid(logits)
  ce = weighted_bce_with_logits(logits, labels, 1.0)
  p_t = prob * labels + (1.0 - prob) * (1.0 - labels)
  loss = ce * (1.0 - p_t) ** gamma
  if alpha >= 0:
    loss = (alpha * labels + (1.0 - alpha) * (1.0 - labels)) * loss
  return loss


def loss_fn(outputs, targets: Targets,
            config: ml_collections.ConfigDict) -> Tuple[jax.Array, Dict[str, jax.Array]]:
  """ForceSightOutputs and Targets -> (weighted total, {part: unweighted value, 'total': total})."""
  lc = config.loss
  f32 = lambda x: jnp.asarray(x, jnp.float32)  # outputs may be bfloat16
  logits = f32(outputs.affordance_logits)
  if logits.shape != targets.affordance.shape:
    raise ValueError(f"affordance_logits {logits.shape} do not match the targets "
                     f"{targets.affordance.shape}")
  mask = targets.affordance
  primitive_logits = f32(outputs.primitive_logits)
  one_hot = jax.nn.one_hot(targets.primitive_index, primitive_logits.shape[-1])
  parts = {
      "affordance": jnp.mean(weighted_bce_with_logits(logits, mask, lc.affordance_pos_weight)),
      "depth": jnp.mean(jnp.abs(f32(outputs.depth) * mask - targets.depth)),
      "applied_force": jnp.mean((f32(outputs.applied_force) - targets.applied_force) ** 2),
      "grip_force": jnp.mean((f32(outputs.grip_force) - targets.grip_force) ** 2),
      "primitive": jnp.mean(sigmoid_focal_loss(primitive_logits, one_hot, lc.focal_alpha,
                                               lc.focal_gamma)),
      "width": jnp.mean((f32(outputs.width) - targets.width) ** 2),
      "yaw": jnp.mean((f32(outputs.yaw) - targets.yaw) ** 2),
  }
  total = sum(lc[name] * parts[name] for name in LOSS_PARTS)
  parts["total"] = total
  return total, parts
