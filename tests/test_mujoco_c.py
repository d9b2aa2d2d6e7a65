"""MuJoCo C as the env's physics (envs/mujoco_c.py) against MJX-JAX, from conftest's batch."""
import functools

import jax
import numpy as np
import pytest

from envs import env as env_lib
from envs import mujoco_c
from envs import tasks


@pytest.fixture(scope="module")
def reference_env(all_tasks_env):
  return mujoco_c.ReferenceEnv(all_tasks_env.config)


@functools.cache
def _batched_step(env):
  return jax.jit(jax.vmap(env.step))  # one compile per env for the whole module


def _held(env, state, steps):
  step = _batched_step(env)
  for _ in range(steps):
    state = step(state, jax.vmap(env_lib.Command.hold)(state))
  return state


def test_reference_physics_agrees_with_mjx_at_rest(all_tasks_env, reference_env, all_tasks_start):
  """Held still for 3 control steps (36 physics steps) from MJX-JAX's settled states, C keeps
  every task's robot and objects where MJX-JAX keeps them; place tasks' held objects included."""
  mjx_state = _held(all_tasks_env, all_tasks_start, 3)
  c_state = _held(reference_env, all_tasks_start, 3)
  assert not np.asarray(c_state.diverged).any()
  q_mjx, q_c = np.asarray(mjx_state.data.qpos), np.asarray(c_state.data.qpos)
  q_start = np.asarray(all_tasks_start.data.qpos)
  index = all_tasks_env.index
  robot = [index.qpos[n] for n in ("lift", "arm", "wrist_pitch", "left_finger", "right_finger")]
  # Measured: 3e-7 (robot) and 2e-6 (objects), float32 round-off of two engines near rest.
  np.testing.assert_allclose(q_c[:, robot], q_mjx[:, robot], atol=1e-5)
  objects = np.arange(index.object_qpos, index.object_qpos + 3)
  np.testing.assert_allclose(q_c[:, objects], q_mjx[:, objects], atol=2e-5)
  # Not a copy: C integrated its own steps (time advanced; the state moved a little).
  np.testing.assert_allclose(np.asarray(c_state.time), 3 * all_tasks_env.config.ctrl_dt, rtol=1e-5)
  assert np.abs(q_c - q_start).max() > 1e-5


def test_reference_sensors_come_from_c(all_tasks_env, reference_env, all_tasks_start):
  """The grip reading of the place tasks' squeezed objects is C's own and agrees with MJX-JAX's."""
  c_state = _held(reference_env, all_tasks_start, 1)
  mjx_state = _held(all_tasks_env, all_tasks_start, 1)
  c_grip = np.asarray(jax.jit(jax.vmap(reference_env.observe))(c_state).grip_force)
  mjx_grip = np.asarray(jax.jit(jax.vmap(all_tasks_env.observe))(mjx_state).grip_force)
  place = [tasks.task_id("place_in_trash"), tasks.task_id("place_in_hand")]
  assert (c_grip[place] > 1.0).all(), c_grip
  np.testing.assert_allclose(c_grip[place], mjx_grip[place], rtol=0.02)
  assert not np.array_equal(np.asarray(c_state.data.sensordata),
                            np.asarray(mjx_state.data.sensordata))


def test_a_blow_up_on_c_is_flagged_not_reset(all_tasks_env, reference_env, all_tasks_start):
  """C would reset a state with a huge velocity to qpos0 and go on; the env must flag it."""
  adr = all_tasks_env.index.object_dof
  qvel = all_tasks_start.data.qvel.at[0, adr].set(1e11)  # over C's mjMAXVAL (1e10)
  start = all_tasks_start.replace(data=all_tasks_start.data.replace(qvel=qvel))
  state = _held(reference_env, start, 1)
  diverged = np.asarray(state.diverged)
  assert diverged[0] and not diverged[1:].any(), diverged


def test_reference_env_wants_the_jax_layout():
  with pytest.raises(ValueError, match="physics_impl='jax'"):
    mujoco_c.ReferenceEnv(env_lib.EnvConfig(physics_impl="warp"))


def test_engine_env_picks_the_engine_and_rejects_an_unknown_one():
  assert isinstance(mujoco_c.engine_env("c", 2, image_height=16, image_width=16),
                    mujoco_c.ReferenceEnv)
  with pytest.raises(ValueError, match="known engines"):
    mujoco_c.engine_env("bullet", 2)
