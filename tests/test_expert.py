"""Expert keyframes on freshly reset scenes (conftest's batch of all ten tasks)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import expert as expert_lib
from envs import tasks


@pytest.fixture(scope="module")
def setup(all_tasks_env, all_tasks_start):
  return all_tasks_env, expert_lib.Expert(all_tasks_env), all_tasks_start


def test_goals_are_finite_and_consistent(setup):
  env, expert, states = setup
  world = jax.jit(jax.vmap(expert.world_goal))(states)
  goal = jax.jit(jax.vmap(expert.goal))(states)
  assert goal.fingertips.shape == (tasks.NUM_TASKS, 2, 3)
  for leaf in jax.tree_util.tree_leaves((world, goal)):
    assert np.all(np.isfinite(leaf))
  # Camera-frame goal has the world goal's width and force magnitude.
  width = np.linalg.norm(goal.fingertips[:, 1] - goal.fingertips[:, 0], axis=-1)
  np.testing.assert_allclose(width, world.width, atol=1e-5)
  np.testing.assert_allclose(np.linalg.norm(goal.applied_force, axis=-1),
                             np.linalg.norm(world.applied_force, axis=-1), atol=1e-4)
  # The goal lies in front of the camera.
  assert np.all(goal.fingertips[..., 2] > 0)


def test_thin_objects_are_pressed_onto_the_table(setup):
  _, expert, states = setup
  world = jax.jit(jax.vmap(expert.world_goal))(states)
  # The press starts once the pads are over the object (not at reset, 0.1-0.3 m away) and holds
  # through the grasp.
  grasp = jax.jit(jax.vmap(expert.world_goal))(
      states.replace(primitive_index=jnp.ones_like(states.primitive_index)))
  for name in ("pick_keys", "pick_paperclip"):
    i = tasks.task_id(name)
    assert world.applied_force[i, 2] == 0.0
    assert grasp.applied_force[i, 2] == pytest.approx(expert.config.press_force)
  for name in ("pick_apple", "pick_cup"):
    assert world.applied_force[tasks.task_id(name), 2] == 0.0
  # Approach opens wider than the object; the switch is approached with closed fingers.
  assert world.width[tasks.task_id("turn_off_switch")] == pytest.approx(0.01)


def test_grasp_keyframe_follows_the_pads_along_the_fingers(setup):
  _, expert, states = setup
  approach = jax.jit(jax.vmap(expert.world_goal))(states)
  grasp = jax.jit(jax.vmap(expert.world_goal))(
      states.replace(primitive_index=jnp.ones_like(states.primitive_index)))
  tips_xy = np.asarray(states.data.site_xpos[:, expert._tips].mean(1)[:, :2])
  slack = expert.config.grasp_slack
  for name in ("pick_apple", "pick_cup"):  # tips 0.1-0.3 m away at reset: the slack is used up
    i = tasks.task_id(name)
    shift = np.asarray(grasp.centroid[i] - approach.centroid[i])
    assert np.linalg.norm(shift[:2]) == pytest.approx(slack, abs=1e-5) and shift[2] == 0.0
    assert np.dot(shift[:2], tips_xy[i] - np.asarray(approach.centroid[i, :2])) > 0
  for name in ("pick_keys", "pick_paperclip"):  # a thin object is held where it lies
    i = tasks.task_id(name)
    np.testing.assert_array_equal(grasp.centroid[i, :2], approach.centroid[i, :2])


def test_goal_height_offsets_move_only_the_keyframe_height(setup):
  env, expert, states = setup
  rngs = jax.vmap(jax.random.PRNGKey)(jnp.arange(tasks.NUM_TASKS))
  offsets = jax.vmap(lambda r: expert.goal_height_offsets(r, 0.01))(rngs)
  assert offsets.shape == (tasks.NUM_TASKS, int(env.num_primitives.max()), 3)
  np.testing.assert_array_equal(offsets[..., :2], 0.0)
  assert 0.003 < float(np.std(offsets[..., 2])) < 0.03
  exact = jax.jit(jax.vmap(expert.goal))(states)
  zero = jax.jit(jax.vmap(lambda s: expert.goal(s, None, jnp.zeros((offsets.shape[1], 3)))))(states)
  np.testing.assert_array_equal(zero.fingertips, exact.fingertips)
  moved = jax.jit(jax.vmap(lambda s, o: expert.goal(s, None, o)))(states, offsets)
  # Both fingertips move by the current primitive's offset (world +z seen from the camera);
  # widths and forces are untouched.
  _, cam_rot = jax.vmap(env.camera.camera_pose)(states.data)
  shift = np.einsum("bi,bij->bj", np.asarray(offsets[:, 0]), np.asarray(cam_rot))
  for tip in range(2):
    np.testing.assert_allclose(moved.fingertips[:, tip] - exact.fingertips[:, tip], shift,
                               atol=1e-5)
  np.testing.assert_array_equal(moved.applied_force, exact.applied_force)
