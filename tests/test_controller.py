"""The servo law on hand-made observations and goals (no physics)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs import controller as ctl

IDENTITY = jnp.eye(3)  # tests state errors directly in the base frame


@struct.dataclass
class Obs:
  fingertips: jax.Array
  applied_force: jax.Array
  grip_force: jax.Array


def tips(centroid, width):
  return ctl.fingertips_from_centroid(jnp.asarray(centroid, jnp.float32), jnp.float32(width),
                                      jnp.float32(0.0))


def obs(centroid=(0, 0, 0), width=0.05, force=(0, 0, 0), grip=0.0):
  return Obs(tips(centroid, width), jnp.asarray(force, jnp.float32), jnp.float32(grip))


def goal(centroid=(0, 0, 0), width=0.05, force=(0, 0, 0), grip=0.0):
  return ctl.Goal(tips(centroid, width), jnp.asarray(force, jnp.float32), jnp.float32(grip))


def step(o, g, config=ctl.ControllerConfig(), state=None, rot=IDENTITY):
  state = ctl.ControllerState.init(config) if state is None else state
  return ctl.control(state, o, g, config, rot)


def hand(cmd):
  """The base-frame hand increment recovered from the joint increments."""
  return np.array([cmd.base_translate, -cmd.arm, cmd.lift])


def test_centroid_width_yaw_roundtrip():
  c, w, y = jnp.array([0.01, -0.02, 0.3]), jnp.float32(0.07), jnp.float32(0.4)
  c2, w2, y2 = ctl.centroid_width_yaw(ctl.fingertips_from_centroid(c, w, y))
  np.testing.assert_allclose(c2, c, atol=1e-6)
  np.testing.assert_allclose([w2, y2], [w, y], atol=1e-6)


def test_nominal_rotation_is_proper():
  r = ctl.NOMINAL_BASE_FROM_CAMERA
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
  assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("err,expected_step", [
    (0.10, 0.01), (0.15, 0.02), (0.30, 0.04)])
def test_hand_step_sizes(err, expected_step):
  # Error along the lift axis only: one axis, so the step is the whole increment.
  cmd, _, done = step(obs(), goal(centroid=(0, 0, err)))
  np.testing.assert_allclose(hand(cmd), [0, 0, expected_step], atol=1e-6)
  assert not done


def test_direction_and_clip():
  cmd, _, _ = step(obs(), goal(centroid=(0.03, 0.0, 0.04)))
  np.testing.assert_allclose(hand(cmd), [0.006, 0, 0.008], atol=1e-6)
  # |h| = 0.5 -> 4 x 0.01 along h: 0.04 on a single axis stays within the clip.
  cmd, _, _ = step(obs(), goal(centroid=(0.5, 0.0, 0.0)))
  np.testing.assert_allclose(hand(cmd), [0.04, 0, 0], atol=1e-6)


def test_arm_waits_until_base_and_lift_align():
  cmd, _, _ = step(obs(), goal(centroid=(0.05, 0.08, 0.0)))
  assert float(cmd.arm) == 0.0 and float(cmd.base_translate) > 0
  cmd, _, _ = step(obs(), goal(centroid=(0.03, 0.08, 0.0)))
  assert float(cmd.arm) < 0  # +y base (left) is arm retraction


def test_force_term_pushes_until_goal_force():
  # On target kinematically, but the goal asks for 4 N of upward reaction (pressing down).
  o, g = obs(force=(0, 0, 0)), goal(force=(0, 0, 4.0))
  cmd, _, done = step(o, g)
  assert float(cmd.lift) == pytest.approx(-0.01) and not done
  # The same goal without forces is already reached.
  cmd, _, done = step(o, g, ctl.ControllerConfig(use_forces=False))
  assert float(cmd.lift) == 0.0 and bool(done)
  # Goal force reached: done.
  _, _, done = step(obs(force=(0, 0, 4.0)), g)
  assert bool(done)


def test_position_goal_stops_short_within_tolerance():
  _, _, done = step(obs(), goal(centroid=(0, 0, -0.014)))
  assert bool(done)
  _, _, done = step(obs(), goal(centroid=(0, 0, -0.016)))
  assert not bool(done)


def test_gripper_law():
  # Goal 3 cm narrower: g = -0.035 -> close one step, and only the gripper moves.
  cmd, _, _ = step(obs(width=0.08), goal(width=0.05, centroid=(0.0, 0.0, 0.03)))
  assert float(cmd.gripper) == pytest.approx(-0.005)
  np.testing.assert_allclose(hand(cmd), 0.0)
  # Goal 5 cm wider: g = 0.045 -> open three steps.
  cmd, _, _ = step(obs(width=0.05), goal(width=0.10))
  assert float(cmd.gripper) == pytest.approx(0.015)
  # Width reached but 5 N short of the grip goal: g = 0.013*(-5) - 0.005 = -0.07 -> squeeze.
  cmd, _, done = step(obs(grip=0.0), goal(grip=5.0))
  assert float(cmd.gripper) == pytest.approx(-0.005) and not done
  cmd, _, done = step(obs(grip=0.0), goal(grip=5.0), ctl.ControllerConfig(use_forces=False))
  assert float(cmd.gripper) == 0.0 and bool(done)  # g = -0.005 is inside the dead band


def test_servo_errors_are_what_the_arrival_tests_read():
  config = ctl.ControllerConfig()
  o, g = obs(width=0.08, grip=1.0), goal(width=0.05, centroid=(0.0, 0.0, 0.03), grip=3.0)
  cmd, state, done, errors = ctl.control_with_errors(ctl.ControllerState.init(config), o, g,
                                                     config, IDENTITY)
  plain = step(o, g, config)
  for a, b in zip(jax.tree_util.tree_leaves((cmd, state, done)), jax.tree_util.tree_leaves(plain)):
    np.testing.assert_array_equal(a, b)
  assert float(errors.hand) == pytest.approx(0.03, abs=1e-6)
  assert float(errors.gripper) == pytest.approx(-0.03 + 0.013 * (1.0 - 3.0) - 0.005, abs=1e-6)
  np.testing.assert_allclose(errors.width, [0.08, 0.05], atol=1e-6)
  np.testing.assert_allclose(errors.grip_force, [1.0, 3.0])
  # Arrived exactly when both errors are inside their tolerances.
  _, _, done, errors = ctl.control_with_errors(ctl.ControllerState.init(config), obs(),
                                               goal(centroid=(0, 0, -0.014)), config, IDENTITY)
  assert bool(done) and float(errors.hand) < config.hand_done
  assert abs(float(errors.gripper)) < config.gripper_done


def test_small_gripper_error_moves_hand_too():
  cmd, _, _ = step(obs(width=0.05), goal(width=0.04, centroid=(0, 0, 0.05)))
  assert float(cmd.gripper) == pytest.approx(-0.005)  # g = -0.015
  assert float(cmd.lift) > 0


def test_history_average_and_reset():
  config = ctl.ControllerConfig()
  state = ctl.ControllerState.init(config)
  g = goal(centroid=(0, 0, 0.1))
  # Four frames with errors 0.1, 0, 0, 0 on z: the mean error 0.025 keeps the hand moving.
  cmd, state, done = step(obs(), g, config, state)
  for _ in range(3):
    cmd, state, done = step(obs(centroid=(0, 0, 0.1)), g, config, state)
  assert not done and int(state.count) == 4
  # The fifth frame pushes the first out: mean 0 -> done, history cleared.
  cmd, state, done = step(obs(centroid=(0, 0, 0.1)), g, config, state)
  assert bool(done) and int(state.count) == 0
  np.testing.assert_allclose(state.errors, 0.0)


def test_rotation_maps_camera_error_to_joints():
  # Goal 5 cm further along the optical axis at the nominal pose: mostly arm extension, down.
  cmd, _, _ = step(obs(), goal(centroid=(0, 0, 0.05)), rot=None)
  assert float(cmd.arm) > 0 and float(cmd.lift) < 0
  assert abs(float(cmd.base_translate)) < 1e-6
  # Goal to the image right = the robot's backward direction.
  cmd, _, _ = step(obs(), goal(centroid=(0.03, 0, 0)), rot=None)
  assert float(cmd.base_translate) < 0


def test_wrist_targets_and_vmap():
  config = ctl.ControllerConfig()
  batch = 5
  o = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), obs())
  g = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), goal(centroid=(0, 0, 0.1)))
  states = jax.vmap(lambda _: ctl.ControllerState.init(config))(jnp.arange(batch))
  cmd, new, done = jax.jit(jax.vmap(lambda s, o, g: ctl.control(s, o, g, config)))(states, o, g)
  assert cmd.lift.shape == (batch,) and done.shape == (batch,)
  np.testing.assert_allclose(cmd.wrist_pitch, -0.3)
  np.testing.assert_allclose(cmd.wrist_yaw, 0.0)
  assert new.errors.shape == (batch, 4, 8)


def test_nominal_rotation_matches_the_robot_model():
  import mujoco  # pylint: disable=g-import-not-at-top
  from envs import stretch_constants as sc  # pylint: disable=g-import-not-at-top
  model = mujoco.MjModel.from_xml_path(str(sc.ROBOT_XML))
  data = mujoco.MjData(model)
  data.qpos[model.jnt_qposadr[model.joint("base_yaw").id]] = 0.8  # any base heading
  data.qpos[model.jnt_qposadr[model.joint("wrist_pitch").id]] = -0.3
  mujoco.mj_forward(model, data)
  world_from_base = data.xmat[model.body("base").id].reshape(3, 3)
  world_from_optical = data.cam_xmat[model.camera(sc.CAMERA).id].reshape(3, 3) @ np.diag(
      [1.0, -1.0, -1.0])
  np.testing.assert_allclose(ctl.base_from_camera(world_from_base, world_from_optical),
                             ctl.NOMINAL_BASE_FROM_CAMERA, atol=1e-4)
