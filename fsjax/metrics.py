"""Goal metrics: per example (so they can be grouped by task), aggregates, and a mean baseline.

Per-example values (all shape (N,)):
- fingertip_distance: 0.5 (|l^ - l| + |r^ - r|), m (the paper's "average fingertip distance").
- applied_force_se: squared error summed over the 3 axes / 3, N^2, so that
  sqrt(mean over examples) is the RMSE over all 3N force terms.
- grip_force_se (N^2), width_se (m^2), yaw_se (rad^2): squared errors. Yaw is compared unwrapped,
  as the loss does (goal yaws live well inside (-pi, pi)).
- primitive_correct: 1.0 where the predicted primitive index equals the target.
`aggregate` turns them into {group: {name: value}} with RMSEs for the squared errors and means
otherwise. Aggregation runs on the host over a whole evaluation set, so it is numpy.
"""
import math
from typing import Dict, Mapping, Optional, Sequence

import jax.numpy as jnp
import numpy as np

from fsjax import goals

SQUARED_ERRORS = ("applied_force_se", "grip_force_se", "width_se", "yaw_se")
MEANS = ("fingertip_distance", "primitive_correct")


def fingertip_distance(predicted: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
  """0.5 (|l^ - l| + |r^ - r|) over (..., 2, 3) fingertip pairs (left, right) -> (...)."""
  return jnp.mean(jnp.linalg.norm(predicted - target, axis=-1), axis=-1)


def per_example(goal: goals.VisualForceGoal, batch: Mapping[str, jnp.ndarray]) -> Dict[str, jnp.ndarray]:
  """Predicted goal vs the dataset's goal fields -> dict of (N,) metrics.

  `goal` may have a batch of 1 (e.g. `mean_baseline`), which broadcasts against the N targets.
  """
  target_tips = jnp.asarray(batch["goal_fingertips"], jnp.float32)
  n = target_tips.shape[0]
  _, target_width, target_yaw = goals.fingertips_to_goal(target_tips)
  force_error = goal.applied_force - jnp.asarray(batch["goal_applied_force"], jnp.float32)
  grip_error = goal.grip_force - jnp.asarray(batch["goal_grip_force"], jnp.float32)
  correct = goal.primitive == jnp.asarray(batch["primitive_index"], jnp.int32)
  values = {
      "fingertip_distance": fingertip_distance(goal.fingertips, target_tips),
      "applied_force_se": jnp.mean(force_error ** 2, axis=-1),
      "grip_force_se": grip_error ** 2,
      "width_se": (goal.width - target_width) ** 2,
      "yaw_se": (goal.yaw - target_yaw) ** 2,
      "primitive_correct": correct.astype(jnp.float32),
  }
  return {k: jnp.broadcast_to(v, (n,)) for k, v in values.items()}


def _summarise(values: Mapping[str, np.ndarray], select: np.ndarray) -> Dict[str, float]:
  out = {"count": int(np.sum(select))}
  for name in MEANS:
    out[name] = float(np.mean(values[name][select]))
  for name in SQUARED_ERRORS:
    out[name.replace("_se", "_rmse")] = float(np.sqrt(np.mean(values[name][select])))
  return out


def aggregate(per_example_values: Mapping[str, np.ndarray],
              groups: Optional[Sequence] = None) -> Dict[str, Dict[str, float]]:
  """{metric: (N,)} (concatenated over batches) -> {'all': summary, <group>: summary, ...}.

  A summary holds count, fingertip_distance (mean, m), primitive_correct (accuracy) and
  applied_force_rmse, grip_force_rmse, width_rmse, yaw_rmse. `groups` is an (N,) sequence of
  labels (e.g. task names); groups are reported under str(label).
  """
  values = {k: np.asarray(v, np.float64) for k, v in per_example_values.items()}
  missing = [k for k in MEANS + SQUARED_ERRORS if k not in values]
  if missing:
    raise ValueError(f"per-example metrics lack {missing}")
  n = len(values["fingertip_distance"])
  if n == 0:
    raise ValueError("cannot aggregate metrics over zero examples")
  for k, v in values.items():
    if v.shape != (n,):
      raise ValueError(f"per-example metric {k!r} has shape {v.shape}, expected ({n},)")
  result = {"all": _summarise(values, np.ones(n, bool))}
  if groups is not None:
    labels = np.asarray([str(g) for g in groups])
    if labels.shape != (n,):
      raise ValueError(f"groups has {labels.shape[0]} labels for {n} examples")
    for label in sorted(set(labels.tolist())):
      result[label] = _summarise(values, labels == label)
  return result


def mean_baseline(train: Mapping[str, np.ndarray]) -> goals.VisualForceGoal:
  """Predict-the-training-mean goal (batch of 1) from the training split's dataset fields.

  Mean left and right fingertips (width and yaw follow from them), mean applied and grip force,
  and the most frequent primitive index. Pass the result to `per_example` like any prediction.
  """
  tips = np.asarray(train["goal_fingertips"], np.float64)
  if tips.ndim != 3 or tips.shape[0] == 0:
    raise ValueError(f"mean_baseline needs (N>0, 2, 3) goal_fingertips, got {tips.shape}")
  mean_tips = jnp.asarray(tips.mean(axis=0, keepdims=True), jnp.float32)
  centroid, width, yaw = goals.fingertips_to_goal(mean_tips)
  primitive = np.bincount(np.asarray(train["primitive_index"], np.int64)).argmax()
  f32 = lambda k: jnp.asarray(np.asarray(train[k], np.float64).mean(axis=0)[None], jnp.float32)
  return goals.VisualForceGoal(
      pixel=jnp.full((1, 2), jnp.nan, jnp.float32),
      confidence=jnp.ones((1,), jnp.float32),
      ray_distance=jnp.linalg.norm(centroid, axis=-1),
      position=centroid,
      width=width,
      yaw=yaw,
      fingertips=mean_tips,
      applied_force=f32("goal_applied_force"),
      grip_force=f32("goal_grip_force"),
      primitive=jnp.asarray([primitive], jnp.int32),
  )


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
  """95% Wilson score interval of a binomial proportion (exactly 0 and 1 at the extremes)."""
  if trials <= 0:
    return 0.0, 1.0
  p = successes / trials
  denom = 1 + z * z / trials
  centre = (p + z * z / (2 * trials)) / denom
  half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
  low = 0.0 if successes <= 0 else max(0.0, centre - half)
  high = 1.0 if successes >= trials else min(1.0, centre + half)
  return float(low), float(high)
