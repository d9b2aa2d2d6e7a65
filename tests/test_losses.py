"""fsjax.losses: targets from a batch, each loss term against torch, SI vs original units."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from experiments import torch_reference
from fsjax import goals, losses
from fsjax.configs import common
from fsjax.models.forcesight import ForceSightOutputs as Outputs

SIZE = 32
ORIGINAL_DEPTH_SCALE = 1 / 6.5535


def make_config(size=SIZE):
  c = common.base_config()
  c.model.image_size = size
  return c


def make_batch(batch=3, size=SIZE, seed=0):
  rng = np.random.default_rng(seed)
  intr = np.array([431.125 * size / 640, 430.667 * size / 480, 311.508 * size / 640,
                   237.872 * size / 480], np.float32)
  centroid = np.stack([rng.uniform(-0.05, 0.05, batch), rng.uniform(-0.05, 0.05, batch),
                       rng.uniform(0.2, 0.6, batch)], -1)
  width = rng.uniform(0.02, 0.1, batch)
  yaw = rng.uniform(-0.5, 0.5, batch)
  return {
      "rgb": np.zeros((batch, size, size, 3), np.uint8),
      "depth": np.ones((batch, size, size), np.float32),
      "intrinsics": np.tile(intr, (batch, 1)),
      "goal_fingertips": np.asarray(goals.goal_to_fingertips(centroid, width, yaw), np.float32),
      "goal_applied_force": rng.normal(size=(batch, 3)).astype(np.float32),
      "goal_grip_force": rng.uniform(0, 5, batch).astype(np.float32),
      "primitive_index": rng.integers(0, 4, batch).astype(np.int32),
  }


def make_outputs(batch=3, size=SIZE, seed=1):
  rng = np.random.default_rng(seed)
  f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
  return Outputs(affordance_logits=3 * f(batch, size, size), depth=0.4 + 0.1 * f(batch, size, size),
                 applied_force=f(batch, 3), grip_force=f(batch), width=0.05 + 0.01 * f(batch),
                 yaw=0.3 * f(batch), primitive_logits=2 * f(batch, 4))


def t(x):
  return torch.tensor(np.asarray(x, np.float64))


def torch_sigmoid_focal_loss(inputs, targets, alpha, gamma):
  """torchvision.ops.sigmoid_focal_loss(reduction='mean'), written out in torch."""
  p = torch.sigmoid(inputs)
  ce = torch.nn.functional.binary_cross_entropy_with_logits(inputs, targets, reduction="none")
  p_t = p * targets + (1 - p) * (1 - targets)
  loss = ce * ((1 - p_t) ** gamma)
  alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
  return (alpha_t * loss).mean()


def test_compute_targets_values():
  config, batch = make_config(), make_batch()
  tg = losses.compute_targets(batch, config)
  centroid, width, yaw = goals.fingertips_to_goal(batch["goal_fingertips"])
  np.testing.assert_allclose(tg.centroid, centroid)
  np.testing.assert_allclose(tg.width, width)
  np.testing.assert_allclose(tg.yaw, yaw)
  np.testing.assert_allclose(tg.ray_distance, np.linalg.norm(centroid, axis=-1), rtol=1e-6)
  np.testing.assert_allclose(tg.pixel, goals.project(centroid, batch["intrinsics"]))
  assert tg.affordance.shape == (3, SIZE, SIZE)
  for i in range(3):
    # The circle contains the projected centroid's nearest pixel; depth target lives on the mask.
    x, y = np.round(np.asarray(tg.pixel[i])).astype(int)
    assert tg.affordance[i, y, x] == 1
    np.testing.assert_allclose(tg.depth[i], tg.affordance[i] * tg.ray_distance[i])


def test_compute_targets_jit_and_errors():
  config, batch = make_config(), make_batch()
  jitted = jax.jit(lambda b: losses.compute_targets(b, config))(batch)
  np.testing.assert_allclose(jitted.affordance, losses.compute_targets(batch, config).affordance)
  with pytest.raises(ValueError, match="image_size"):
    losses.compute_targets(batch, make_config(size=64))
  with pytest.raises(ValueError, match="goal_fingertips"):
    losses.compute_targets({**batch, "goal_fingertips": batch["goal_fingertips"][:, 0]}, config)


def test_loss_parts_match_torch():
  config, batch = make_config(), make_batch()
  tg = losses.compute_targets(batch, config)
  out = make_outputs()
  total, parts = losses.loss_fn(out, tg, config)
  bce = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(100.0, dtype=torch.float64))
  mask = t(tg.affordance)
  expected = {
      "affordance": bce(t(out.affordance_logits), mask),
      "depth": torch.mean(torch.abs(t(out.depth) * mask - t(tg.ray_distance)[:, None, None] * mask)),
      "applied_force": torch.nn.functional.mse_loss(t(out.applied_force), t(tg.applied_force)),
      "grip_force": torch.nn.functional.mse_loss(t(out.grip_force), t(tg.grip_force)),
      "width": torch.nn.functional.mse_loss(t(out.width), t(tg.width)),
      "yaw": torch.nn.functional.mse_loss(t(out.yaw), t(tg.yaw)),
      "primitive": torch_sigmoid_focal_loss(
          t(out.primitive_logits),
          torch.nn.functional.one_hot(torch.tensor(batch["primitive_index"]).long(), 4).double(),
          0.25, 2.0),
  }
  for name, value in expected.items():
    np.testing.assert_allclose(parts[name], value.item(), rtol=2e-5, err_msg=name)
  weights = {"affordance": 1.0, "depth": 50000 / 6.5535, "applied_force": 0.2, "grip_force": 0.2,
             "primitive": 0.1, "width": 0.2, "yaw": 0.2}
  np.testing.assert_allclose(total, sum(weights[k] * expected[k].item() for k in weights),
                             rtol=2e-5)
  np.testing.assert_allclose(parts["total"], total)


def test_focal_and_bce_hand_computed():
  # Logit 0: p = 0.5, ce = log 2, (1 - p_t)^2 = 1/4; alpha_t = 0.25 (positive), 0.75 (negative).
  focal = losses.sigmoid_focal_loss(jnp.zeros(2), jnp.array([1.0, 0.0]), 0.25, 2.0)
  np.testing.assert_allclose(focal, np.log(2) / 4 * np.array([0.25, 0.75]), rtol=1e-6)
  bce = losses.weighted_bce_with_logits(jnp.zeros(2), jnp.array([1.0, 0.0]), 100.0)
  np.testing.assert_allclose(bce, [100 * np.log(2), np.log(2)], rtol=1e-6)
  # Stable at large logits.
  big = losses.weighted_bce_with_logits(jnp.array([80.0, -80.0]), jnp.array([0.0, 1.0]), 100.0)
  np.testing.assert_allclose(big, [80.0, 8000.0], rtol=1e-6)


def test_si_loss_equals_original_units_loss():
  batch, out = make_batch(), make_outputs()
  si = make_config()
  total_si, parts_si = losses.loss_fn(out, losses.compute_targets(batch, si), si)
  original = make_config()
  original.model.depth_output_scale = ORIGINAL_DEPTH_SCALE
  original.loss.depth = 50000.0
  tg = losses.compute_targets(batch, original)
  # The original's depth target: ray distance in 1e-4 m, / 65535 (0.3 m -> 0.0458).
  np.testing.assert_allclose(tg.ray_distance, np.linalg.norm(tg.centroid, axis=-1) * 1e4 / 65535,
                             rtol=1e-6)
  total_orig, parts_orig = losses.loss_fn(out.replace(depth=out.depth * ORIGINAL_DEPTH_SCALE), tg,
                                          original)
  np.testing.assert_allclose(total_orig, total_si, rtol=1e-5)
  np.testing.assert_allclose(50000.0 * parts_orig["depth"], si.loss.depth * parts_si["depth"],
                             rtol=1e-5)


def test_loss_gradients_finite_and_jit():
  config, batch = make_config(), make_batch()
  tg = losses.compute_targets(batch, config)
  out = make_outputs()
  loss = jax.jit(lambda o, tg: losses.loss_fn(o, tg, config)[0])
  grads = jax.grad(loss)(out, tg)
  leaves = jax.tree_util.tree_leaves(grads)
  assert all(np.all(np.isfinite(g)) for g in leaves)
  assert np.any(np.asarray(grads.depth) != 0) and np.any(np.asarray(grads.primitive_logits) != 0)
  # bfloat16 outputs are promoted, not rejected.
  bf16 = jax.tree_util.tree_map(lambda x: x.astype(jnp.bfloat16), out)
  assert np.isfinite(losses.loss_fn(bf16, tg, config)[0])


def test_si_loss_equals_original_torch_loss():
  """fsjax's SI loss equals the original's loss (torch reference) on original-unit tensors."""
  config, batch, out = make_config(), make_batch(), make_outputs()
  tg = losses.compute_targets(batch, config)
  total, _ = losses.loss_fn(out, tg, config)
  pred = dict(affordance=t(out.affordance_logits), depth=t(out.depth) * ORIGINAL_DEPTH_SCALE,
              force=t(out.applied_force), grip_force=t(out.grip_force)[:, None],
              timestep=t(out.primitive_logits), width=t(out.width)[:, None],
              yaw=t(out.yaw)[:, None])
  target = dict(affordance=t(tg.affordance), depth=t(tg.depth) * ORIGINAL_DEPTH_SCALE,
                force=t(tg.applied_force), grip_force=t(tg.grip_force)[:, None],
                timestep=torch.tensor(batch["primitive_index"]), width=t(tg.width)[:, None],
                yaw=t(tg.yaw)[:, None])
  total_original, _ = torch_reference.original_loss(pred, target)
  np.testing.assert_allclose(total, total_original.item(), rtol=2e-5)
