"""fsjax.goals: geometry round trips, projection, the affordance label and decoding."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import goals
from fsjax.models.forcesight import ForceSightOutputs as Outputs

D405_224 = np.array([431.125 * 224 / 640, 430.667 * 224 / 480, 311.508 * 224 / 640,
                     237.872 * 224 / 480], np.float32)


def make_outputs(batch=2, size=16, num_primitives=4, seed=0):
  rng = np.random.default_rng(seed)
  f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
  return Outputs(affordance_logits=f(batch, size, size), depth=f(batch, size, size) + 1.0,
                 applied_force=f(batch, 3), grip_force=f(batch), width=jnp.abs(f(batch)),
                 yaw=f(batch), primitive_logits=f(batch, num_primitives))


def test_fingertips_to_goal_hand_computed():
  tips = jnp.array([[0.0, 0.1, 0.5], [0.1, 0.1, 0.6]])
  centroid, width, yaw = goals.fingertips_to_goal(tips)
  np.testing.assert_allclose(centroid, [0.05, 0.1, 0.55], atol=1e-7)
  np.testing.assert_allclose(width, np.sqrt(0.02), rtol=1e-6)
  np.testing.assert_allclose(yaw, np.pi / 4, rtol=1e-6)


def test_goal_to_fingertips_hand_computed():
  tips = goals.goal_to_fingertips(jnp.array([0.0, 0.0, 1.0]), 0.1, np.pi / 2)
  np.testing.assert_allclose(tips, [[0.0, 0.0, 0.95], [0.0, 0.0, 1.05]], atol=1e-7)


def test_round_trips_both_directions():
  rng = np.random.default_rng(1)
  centroid = rng.normal(size=(5, 3)).astype(np.float32)
  width = rng.uniform(0.01, 0.2, 5).astype(np.float32)
  yaw = rng.uniform(-3.0, 3.0, 5).astype(np.float32)
  c2, w2, y2 = goals.fingertips_to_goal(goals.goal_to_fingertips(centroid, width, yaw))
  np.testing.assert_allclose(c2, centroid, atol=1e-6)
  np.testing.assert_allclose(w2, width, rtol=1e-5)
  np.testing.assert_allclose(y2, yaw, atol=1e-5)
  # Fingertips whose difference lies in the x-z plane come back exactly.
  left = rng.normal(size=(5, 3)).astype(np.float32)
  right = left + np.stack([rng.normal(size=5), np.zeros(5), rng.normal(size=5)], -1)
  tips = np.stack([left, right], 1).astype(np.float32)
  np.testing.assert_allclose(goals.goal_to_fingertips(*goals.fingertips_to_goal(tips)), tips,
                             atol=1e-5)


def test_project_hand_computed_and_behind_camera():
  intr = jnp.array([100.0, 200.0, 50.0, 40.0])
  px = goals.project(jnp.array([[0.1, -0.2, 0.5], [0.0, 0.0, -1.0]]), intr)
  np.testing.assert_allclose(px[0], [100 * 0.2 + 50, 200 * -0.4 + 40], rtol=1e-6)
  assert np.all(np.isnan(px[1]))


def test_unproject_inverts_project():
  rng = np.random.default_rng(2)
  points = np.stack([rng.uniform(-0.2, 0.2, 8), rng.uniform(-0.2, 0.2, 8),
                     rng.uniform(0.2, 1.5, 8)], -1).astype(np.float32)
  pixel = goals.project(points, D405_224)
  back = goals.unproject_ray_distance(pixel, np.linalg.norm(points, axis=-1), D405_224)
  np.testing.assert_allclose(back, points, rtol=1e-5, atol=1e-6)
  # The principal point at distance r is (0, 0, r).
  np.testing.assert_allclose(goals.unproject_ray_distance(D405_224[2:], 0.3, D405_224),
                             [0, 0, 0.3], atol=1e-7)


def test_affordance_label_ellipse_radii():
  size = 224
  rx, ry = goals.label_radii(size, 10.0)
  assert rx == pytest.approx(3.5) and ry == pytest.approx(224 / 48)
  label = np.asarray(goals.affordance_label(jnp.array([100.0, 120.0]), size, 10.0))
  assert label.shape == (size, size) and label.dtype == np.float32
  rows, cols = np.nonzero(label)
  # Pixel centres within the ellipse: columns 100 +- 3, rows 120 +- 4.
  assert (cols.min(), cols.max()) == (97, 103)
  assert (rows.min(), rows.max()) == (116, 124)
  expected = sum(2 * np.floor(rx * np.sqrt(1 - (dy / ry) ** 2)) + 1
                 for dy in range(-4, 5))
  assert label.sum() == expected
  # Its nearest-pixel peak is the projected centroid's pixel.
  assert label[120, 100] == 1 and label[120, 104] == 0 and label[125, 100] == 0


def test_affordance_label_matches_original_resize_roughly():
  """Drawing at 640x480 then nearest-resizing gives about the same pixel set."""
  centre_640 = np.array([333.0, 200.0])
  yy, xx = np.mgrid[0:480, 0:640]
  canvas = ((xx - centre_640[0]) ** 2 + (yy - centre_640[1]) ** 2 <= 100).astype(np.float32)
  size = 112
  src_rows = np.floor((np.arange(size) + 0.5) * 480 / size).astype(int)
  src_cols = np.floor((np.arange(size) + 0.5) * 640 / size).astype(int)
  resized = canvas[src_rows][:, src_cols]
  centre = (centre_640 + 0.5) * np.array([size / 640, size / 480]) - 0.5
  ours = np.asarray(goals.affordance_label(centre, size, 10.0))
  assert abs(ours.sum() - resized.sum()) <= 4
  assert (ours * resized).sum() >= 0.7 * resized.sum()


def test_affordance_label_marks_nearest_pixel_when_tiny():
  label = np.asarray(goals.affordance_label(jnp.array([7.31, 5.18]), 16, 10.0))
  assert label.sum() == 1 and label[5, 7] == 1


def test_affordance_label_clips_centre_and_batches():
  label = np.asarray(goals.affordance_label(jnp.array([[-50.0, 5.0], [5.0, 500.0]]), 32, 10.0))
  assert label.shape == (2, 32, 32)
  assert label[0, 5, 0] == 1 and label[0, :, 3:].sum() == 0
  assert label[1, 31, 5] == 1


def test_decode_hand_built_outputs():
  size = 16
  out = make_outputs(batch=2, size=size)
  logits = np.full((2, size, size), -5.0, np.float32)
  logits[0, 4, 9] = 5.0
  logits[1, 0, 0] = 3.0  # corner: the depth window is clipped to 2x2
  depth = np.full((2, size, size), 0.5, np.float32)
  depth[0, 3:6, 8:11] = 0.8
  depth[1, 0, 0] = 0.2
  out = out.replace(affordance_logits=jnp.asarray(logits), depth=jnp.asarray(depth))
  intr = jnp.array([[20.0, 20.0, 8.0, 8.0]] * 2)
  goal = goals.decode(out, intr, window=3)
  np.testing.assert_array_equal(goal.pixel, [[9, 4], [0, 0]])
  np.testing.assert_allclose(goal.ray_distance, [0.8, (0.2 + 3 * 0.5) / 4], rtol=1e-6)
  z = np.exp(5.0) + (size * size - 1) * np.exp(-5.0)
  np.testing.assert_allclose(goal.confidence[0], np.exp(5.0) / z, rtol=1e-5)
  np.testing.assert_allclose(np.linalg.norm(goal.position, axis=-1), goal.ray_distance, rtol=1e-5)
  np.testing.assert_allclose(goals.project(goal.position, intr), goal.pixel, atol=1e-4)
  np.testing.assert_allclose(goal.fingertips,
                             goals.goal_to_fingertips(goal.position, out.width, out.yaw))
  np.testing.assert_array_equal(goal.primitive, np.argmax(out.primitive_logits, -1))
  np.testing.assert_array_equal(goal.applied_force, out.applied_force)
  # Original units: the depth head predicts r / 6.5535; decode converts back in one place.
  scale = 1 / 6.5535
  orig = goals.decode(out.replace(depth=out.depth * scale), intr, window=3,
                      depth_output_scale=scale)
  np.testing.assert_allclose(orig.position, goal.position, rtol=1e-5)


def test_decode_jit_vmap_and_errors():
  out = make_outputs(batch=3, size=8)
  intr = jnp.tile(jnp.array([10.0, 10.0, 4.0, 4.0]), (3, 1))
  eager = goals.decode(out, intr)
  jitted = jax.jit(goals.decode, static_argnames="window")(out, intr)
  np.testing.assert_allclose(jitted.position, eager.position, rtol=1e-6)
  vmapped = jax.vmap(goals.goal_to_fingertips)(eager.position, eager.width, eager.yaw)
  np.testing.assert_allclose(vmapped, eager.fingertips, rtol=1e-6)
  with pytest.raises(ValueError, match="odd"):
    goals.decode(out, intr, window=4)


def test_unproject_gradients_finite():
  def f(pixel, r):
    return jnp.sum(goals.unproject_ray_distance(pixel, r, D405_224))
  grads = jax.grad(f, argnums=(0, 1))(jnp.array([10.0, 200.0]), 0.4)
  assert all(np.all(np.isfinite(g)) for g in grads)
