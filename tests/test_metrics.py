"""fsjax.metrics: per-example values on hand-built goals, aggregation by group, mean baseline."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import goals, metrics


def make_goal(fingertips, applied_force, grip_force, primitive):
  fingertips = jnp.asarray(fingertips, jnp.float32)
  centroid, width, yaw = goals.fingertips_to_goal(fingertips)
  n = fingertips.shape[0]
  return goals.VisualForceGoal(
      pixel=jnp.zeros((n, 2)), confidence=jnp.ones(n), ray_distance=jnp.linalg.norm(centroid, axis=-1),
      position=centroid, width=width, yaw=yaw, fingertips=fingertips,
      applied_force=jnp.asarray(applied_force, jnp.float32),
      grip_force=jnp.asarray(grip_force, jnp.float32), primitive=jnp.asarray(primitive, jnp.int32))


def make_batch():
  return {
      "goal_fingertips": np.array([[[0, 0, 0.5], [0.1, 0, 0.5]],
                                   [[0, 0, 1.0], [0, 0, 1.1]]], np.float32),
      "goal_applied_force": np.array([[1, 2, 3], [0, 0, 0]], np.float32),
      "goal_grip_force": np.array([2.0, 4.0], np.float32),
      "primitive_index": np.array([1, 2], np.int32),
  }


def test_per_example_hand_computed():
  batch = make_batch()
  # Example 0: left off by 3 cm in x, right exact; force off by (1, 1, 1); grip off by 1; wrong class.
  # Example 1: both tips off by (0, 0.04, 0) -> 4 cm; same width and yaw; right class.
  pred_tips = batch["goal_fingertips"].copy()
  pred_tips[0, 0, 0] += 0.03
  pred_tips[1, :, 1] += 0.04
  goal = make_goal(pred_tips, [[2, 3, 4], [0, 0, 0]], [3.0, 4.0], [0, 2])
  values = metrics.per_example(goal, batch)
  np.testing.assert_allclose(values["fingertip_distance"], [0.015, 0.04], rtol=1e-5)
  np.testing.assert_allclose(values["applied_force_se"], [1.0, 0.0], rtol=1e-6)
  np.testing.assert_allclose(values["grip_force_se"], [1.0, 0.0])
  np.testing.assert_allclose(values["width_se"], [0.03 ** 2, 0.0], atol=1e-9)
  np.testing.assert_allclose(values["yaw_se"], [0.0, 0.0], atol=1e-9)
  np.testing.assert_array_equal(values["primitive_correct"], [0.0, 1.0])
  jitted = jax.jit(metrics.per_example)(goal, batch)
  np.testing.assert_allclose(jitted["fingertip_distance"], values["fingertip_distance"])


def test_aggregate_overall_and_groups():
  per = {
      "fingertip_distance": np.array([0.01, 0.03, 0.05]),
      "applied_force_se": np.array([1.0, 4.0, 16.0]),
      "grip_force_se": np.array([0.0, 9.0, 0.0]),
      "width_se": np.array([0.0, 0.0, 0.0]),
      "yaw_se": np.array([1.0, 1.0, 1.0]),
      "primitive_correct": np.array([1.0, 0.0, 1.0]),
  }
  result = metrics.aggregate(per, groups=["apple", "apple", "drawer"])
  assert set(result) == {"all", "apple", "drawer"}
  overall = result["all"]
  assert overall["count"] == 3
  assert overall["fingertip_distance"] == pytest.approx(0.03)
  assert overall["applied_force_rmse"] == pytest.approx(np.sqrt(7.0))
  assert overall["grip_force_rmse"] == pytest.approx(np.sqrt(3.0))
  assert overall["yaw_rmse"] == pytest.approx(1.0)
  assert overall["primitive_correct"] == pytest.approx(2 / 3)
  assert result["apple"]["applied_force_rmse"] == pytest.approx(np.sqrt(2.5))
  assert result["drawer"]["count"] == 1 and result["drawer"]["fingertip_distance"] == 0.05
  with pytest.raises(ValueError, match="labels"):
    metrics.aggregate(per, groups=["a"])
  with pytest.raises(ValueError, match="lack"):
    metrics.aggregate({"fingertip_distance": np.zeros(3)})


def test_applied_force_rmse_is_over_all_axis_terms():
  rng = np.random.default_rng(0)
  batch = make_batch()
  force = rng.normal(size=(2, 3)).astype(np.float32)
  goal = make_goal(batch["goal_fingertips"], force, batch["goal_grip_force"], [1, 2])
  result = metrics.aggregate(metrics.per_example(goal, batch))["all"]
  expected = np.sqrt(np.mean((force - batch["goal_applied_force"]) ** 2))
  assert result["applied_force_rmse"] == pytest.approx(expected, rel=1e-5)
  assert result["fingertip_distance"] == 0.0 and result["primitive_correct"] == 1.0


def test_mean_baseline():
  rng = np.random.default_rng(3)
  train = {
      "goal_fingertips": rng.normal(size=(50, 2, 3)).astype(np.float32),
      "goal_applied_force": rng.normal(size=(50, 3)).astype(np.float32),
      "goal_grip_force": rng.uniform(0, 5, 50).astype(np.float32),
      "primitive_index": np.array([0] * 10 + [2] * 30 + [1] * 10, np.int32),
  }
  base = metrics.mean_baseline(train)
  np.testing.assert_allclose(base.fingertips[0], train["goal_fingertips"].mean(0), rtol=1e-5)
  np.testing.assert_allclose(base.applied_force[0], train["goal_applied_force"].mean(0), rtol=1e-5)
  assert int(base.primitive[0]) == 2
  values = metrics.per_example(base, train)
  assert values["fingertip_distance"].shape == (50,)
  # The mean minimises the squared error: shifting the force prediction can only make it worse.
  shifted = base.replace(applied_force=base.applied_force + 0.1)
  assert (np.mean(metrics.per_example(shifted, train)["applied_force_se"])
          > np.mean(values["applied_force_se"]))
  np.testing.assert_allclose(np.mean(values["primitive_correct"]), 0.6)
  with pytest.raises(ValueError):
    metrics.mean_baseline({**train, "goal_fingertips": np.zeros((0, 2, 3))})
