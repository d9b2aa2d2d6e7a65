"""StretchEnv on the CPU: one batch of all ten tasks (conftest's, shared with test_expert)."""
import dataclasses
import functools

import jax
import jax.numpy as jp
import numpy as np
import pytest
from mujoco import mjx

from envs import env as env_lib
from envs import instances
from envs import stretch_constants as sc
from envs import tasks

H, W = 24, 32  # conftest.ALL_TASKS_IMAGE


@pytest.fixture(scope="module")
def env(all_tasks_env):
  assert (all_tasks_env.config.image_height, all_tasks_env.config.image_width) == (H, W)
  return all_tasks_env


@pytest.fixture(scope="module")
def fns(env):
  return jax.jit(jax.vmap(env.step)), jax.jit(jax.vmap(env.observe))


@pytest.fixture(scope="module")
def start(all_tasks_start):
  return all_tasks_start


def _hold(state):
  return jax.vmap(env_lib.Command.hold)(state)


def test_reset_is_finite_and_settled(start):
  assert not np.asarray(start.diverged).any()
  assert np.isfinite(np.asarray(start.data.qpos)).all()
  assert np.abs(np.asarray(start.data.qvel)).max() < 1.0
  assert np.asarray(start.task.task_id).tolist() == list(range(tasks.NUM_TASKS))


def test_every_task_target_in_view_and_near(env, start):
  points = np.asarray(jax.vmap(env.target_in_camera)(start))
  fx, fy, cx, cy = env.camera.intrinsics
  for task, p in zip(tasks.TASK_NAMES, points):
    u, v = fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy
    assert 0.05 < p[2] and np.linalg.norm(p) < 1.0, (task, p)
    assert 0 <= u < W and 0 <= v < H, (task, u, v)


def test_observation_shapes_and_values(env, start, fns):
  obs = fns[1](start)
  n = tasks.NUM_TASKS
  assert obs.rgb.shape == (n, H, W, 3) and obs.rgb.dtype == jp.uint8
  assert obs.depth.shape == (n, H, W) and obs.depth.dtype == jp.float32
  assert obs.intrinsics.shape == (n, 4) and obs.fingertips.shape == (n, 2, 3)
  assert obs.applied_force.shape == (n, 3) and obs.grip_force.shape == (n,)
  for leaf in jax.tree_util.tree_leaves(obs):
    assert np.isfinite(np.asarray(leaf, np.float32)).all()
  depth = np.asarray(obs.depth)
  assert (depth > 0).mean() > 0.5 and depth.max() < 3.0
  tips = np.asarray(obs.fingertips)
  assert (tips[:, :, 2] > 0.1).all() and (tips[:, 0, 0] < tips[:, 1, 0]).all()
  # At rest the applied force is the reading minus itself: near zero.
  assert np.abs(np.asarray(obs.applied_force)).max() < 1.0
  # Place tasks start with the object squeezed between the pads.
  grip = np.asarray(obs.grip_force)
  place = [tasks.task_id("place_in_trash"), tasks.task_id("place_in_hand")]
  assert (grip[place] > 1.0).all(), grip


def test_the_object_takes_its_class_shape(env, start):
  # One free body is every task's object: its geom of the class's shape has the instance's size
  # (that of the class's static copy), the rest shrink inside it, and the copy is parked.
  idx, size = env.index, np.asarray(start.task.geom_size)
  mass, inertia = np.asarray(start.task.body_mass), np.asarray(start.task.body_inertia)
  checked = 0
  for i in range(tasks.NUM_TASKS):
    cls = int(start.task.target_object[i])
    if cls < 0:
      continue
    used = (idx.slot_geom[cls],) + idx.slot_visual_geoms[cls]
    copies = (idx.distractor_geom[cls],) + idx.distractor_visual_geoms[cls]
    np.testing.assert_allclose(size[i, list(used)], size[i, list(copies)])
    unused = [g for g in idx.object_geoms if g not in used]
    np.testing.assert_allclose(size[i, unused], sc.UNUSED_GEOM_HALF_SIZE)
    assert np.linalg.norm(np.asarray(start.data.mocap_pos[i, idx.distractor_mocap[cls], :2])) > 3
    nominal = env.mj_model.body_mass[idx.distractor_body[cls]]
    assert 0.7 * nominal < mass[i, idx.object_body] < 1.5 * nominal
    assert (inertia[i, idx.object_body] > 0).all()
    checked += 1
  assert checked == 8  # the six picks and the two places


def test_commands_move_their_joints(env, start, fns):
  step = fns[0]
  index = env.index.qpos
  # Weak-typed fills: Command makes them float32, so the held steps below reuse this program.
  command = _hold(start).replace(lift=jp.full(tasks.NUM_TASKS, 0.02),
                                 arm=jp.full(tasks.NUM_TASKS, 0.01))
  state = step(start, command)
  for _ in range(4):
    state = step(state, _hold(state))
  q0, q1 = np.asarray(start.data.qpos), np.asarray(state.data.qpos)
  lift, arm = q1[:, index["lift"]] - q0[:, index["lift"]], q1[:, index["arm"]] - q0[:, index["arm"]]
  free = [tasks.task_id(t) for t in ("pick_apple", "pick_cup", "place_in_trash")]
  # Targets lead their joints by at most max_target_lead, so the 2 cm lift command is cut to it.
  lead = env.config.max_target_lead
  assert (lift[free] > 0.3 * lead).all() and (lift[free] < lead + 5e-4).all(), lift[free]
  assert (arm[free] > 0.3 * 0.01).all() and (arm[free] < 0.01 + 5e-4).all(), arm[free]
  base = q1[:, index["base_translate"]] - q0[:, index["base_translate"]]
  assert np.abs(base).max() < 1e-3
  assert not np.asarray(state.diverged).any()
  np.testing.assert_allclose(np.asarray(state.time), 5 * env.config.ctrl_dt, rtol=1e-5)


def test_divergence_freezes_only_that_env(env, start, fns):
  step = fns[0]
  qvel = start.data.qvel.at[0, 3].set(jp.nan)
  broken = start.replace(data=start.data.replace(qvel=qvel))
  state = step(broken, _hold(broken))
  diverged = np.asarray(state.diverged)
  assert diverged[0] and not diverged[1:].any()
  np.testing.assert_array_equal(np.asarray(state.data.qpos[0]), np.asarray(start.data.qpos[0]))
  assert float(state.time[0]) == 0.0 and (np.asarray(state.time[1:]) > 0).all()
  assert np.isfinite(np.asarray(state.data.qpos[1:])).all()
  assert not bool(jax.vmap(env.success)(state)[0])


def test_success_checks_match_task_state(env, start):
  # Force each task's goal state directly into the data and evaluate the condition.
  cond = jax.vmap(lambda s: tasks.success_condition(s.task, s.data, env.index, s.press_felt))
  assert not np.asarray(cond(start)).any()
  q = np.asarray(start.data.qpos).copy()
  q[:, env.index.qpos["light_switch"]] = 0.2
  q[:, env.index.qpos["drawer"]] = 0.15
  q[:, env.index.object_qpos + 2] += 0.08
  moved = start.replace(data=start.data.replace(qpos=jp.asarray(q)))
  moved = moved.replace(data=jax.vmap(mjx.kinematics, in_axes=(None, 0))(env.model, moved.data))
  holds = np.asarray(cond(moved))
  for name in ("pick_apple", "pick_keys", "turn_off_switch", "open_drawer"):
    assert holds[tasks.task_id(name)], name


def test_switch_snaps_to_the_nearer_stop(env, start, fns):
  # The rocker's negative stiffness: left alone just past the middle it flips all the way (off),
  # and at the "on" angle it rests on its stop instead of creeping under the pads' last push.
  step = fns[0]
  q = np.asarray(start.data.qpos).copy()
  switch = env.index.qpos[sc.SWITCH_JOINT]
  q[0, switch], q[1, switch] = 0.03, -0.03
  state = start.replace(data=start.data.replace(qpos=jp.asarray(q)))
  for _ in range(5):
    state = step(state, _hold(state))
  angle = np.asarray(state.data.qpos[:, switch])
  assert angle[0] > sc.SWITCH_OFF_THRESHOLD, angle[0]
  assert (angle[1:] < -0.25).all(), angle
  assert np.asarray(start.data.qpos[:, switch]).max() < sc.SWITCH_ON_ANGLE


def test_a_rolling_apple_comes_to_rest(env, start, fns):
  # The apple is a true sphere without rolling friction: only its joint damping stops it. Set
  # sliding at 0.1 m/s on the table, it would roll on at 5/7 of that.
  step = fns[0]
  i, dof = tasks.task_id("pick_apple"), env.index.object_dof
  qvel = start.data.qvel.at[i, dof:dof + 2].set(jp.array([0.06, 0.08]))
  state = start.replace(data=start.data.replace(qvel=qvel))
  for _ in range(10):  # 0.6 s
    state = step(state, _hold(state))
  speed = np.linalg.norm(np.asarray(state.data.qvel[i, dof:dof + 3]))
  assert speed < 0.2 * (5 / 7 * 0.1), speed  # undamped it rolls on at 0.071 m/s


def test_handover_needs_a_felt_press(env, start):
  # place_in_hand's object at rest just above the palm, pads open: taken only once pressed.
  i = tasks.task_id("place_in_hand")
  s = jax.tree_util.tree_map(lambda x: x[i], start)
  hand = env.index.fixture_mocap[sc.FIXTURES.index("human_hand")]
  adr, dof = env.index.object_qpos, env.index.object_dof
  qpos = s.data.qpos.at[adr:adr + 3].set(s.data.mocap_pos[hand] + jp.array([0.0, 0.0, 0.04]))
  touch = [env.index.sensor_adr[n] for n in sc.SENSOR_PAD_TOUCH]
  data = s.data.replace(qpos=qpos, qvel=s.data.qvel.at[dof:dof + 6].set(0.0),
                        sensordata=s.data.sensordata.at[jp.asarray(touch)].set(0.0))
  data = mjx.kinematics(env.model, data)
  felt = lambda n: bool(tasks.success_condition(s.task, data, env.index, jp.float32(n)))
  assert not felt(0.0) and not felt(tasks.HANDOVER_PRESS - 0.1)
  assert felt(tasks.HANDOVER_PRESS + 0.1)


def test_bad_config_and_task_raise(env):
  with pytest.raises(ValueError, match="image_height"):
    env_lib.EnvConfig(image_height=0)
  with pytest.raises(ValueError, match="substeps"):
    env_lib.EnvConfig(substeps=2.5)
  with pytest.raises(ValueError, match="ctrl_dt"):
    env_lib.EnvConfig(ctrl_dt=-1.0)
  with pytest.raises(ValueError, match="EnvConfig.max_contact_points"):
    env_lib.EnvConfig(max_contact_points=0)
  with pytest.raises(ValueError, match="physics_impl must be one of"):
    env_lib.EnvConfig(physics_impl="cpp")
  with pytest.raises(ValueError, match="warp_max_contacts"):
    env_lib.EnvConfig(physics_impl="warp", warp_max_contacts=0)
  with pytest.raises(ValueError, match="EnvConfig.lighting_jitter"):
    env_lib.EnvConfig(lighting_jitter=1.5)
  with pytest.raises(ValueError, match="task_id must be in"):
    env.reset(jax.random.PRNGKey(0), 10, 0)
  with pytest.raises(ValueError, match="split_id must be in"):
    env.reset(jax.random.PRNGKey(0), 0, 2)


def test_lighting_jitter_draws_only_the_light(env):
  """A sampler with a lighting jitter draws the same scenes as the default one, each env under
  its own light; the default one lights every env alike (the neutral light)."""
  jittered = tasks.TaskSampler(env.mj_model, env.index, lighting_jitter=0.5)
  ids = jp.arange(4, dtype=jp.int32)
  rngs = env_lib.episode_rngs(0, ids)
  sample = lambda sampler: jax.jit(jax.vmap(sampler.sample_task))(rngs, ids, jp.zeros_like(ids))
  plain, varied = sample(env.sampler), sample(jittered)
  lights = (plain[0].lighting, varied[0].lighting)
  plain = (plain[0].replace(lighting=None),) + plain[1:]
  varied = (varied[0].replace(lighting=None),) + varied[1:]
  jax.tree_util.tree_map(np.testing.assert_array_equal, plain, varied)
  np.testing.assert_array_equal(np.asarray(lights[0].gain), 1.0)
  gains = np.asarray(lights[1].gain)
  assert len(np.unique(gains[:, 0])) == 4 and not np.allclose(gains, 1.0)


def test_warp_physics_needs_warp_lang():
  """Without warp-lang (not a dependency), asking for MuJoCo Warp says what to install; with it,
  experiments/check_solver.py --impl=warp checks the engine on whole expert episodes."""
  try:
    import warp  # noqa: F401  pylint: disable=import-outside-toplevel,unused-import
  except ImportError:
    with pytest.raises(ImportError, match="pip install warp-lang"):
      env_lib.StretchEnv(env_lib.EnvConfig(physics_impl="warp"))
  else:
    warp_env = env_lib.StretchEnv(env_lib.EnvConfig(physics_impl="warp", warp_max_contacts=96))
    assert warp_env.model.impl.value == "warp"


def test_contact_caps_drop_no_contact(env, start):
  """The default EnvConfig.max_geom_pairs and max_contact_points cull only contacts out of touch:
  the same contacts as testing every pair, held objects in the pads included
  (experiments/check_broad_phase.py checks whole expert episodes of every task)."""
  full = env_lib.StretchEnv(dataclasses.replace(env.config, max_geom_pairs=-1,
                                                max_contact_points=-1))
  assert env.config.max_geom_pairs > 0 and env.config.max_contact_points > 0
  numeric = lambda name: env.mj_model.numeric(name).data.tolist()
  assert numeric("max_geom_pairs") == [env.config.max_geom_pairs]
  assert numeric("max_contact_points") == [env.config.max_contact_points]

  def active(model, state):
    contact = mjx.collision(instances.apply_instance(model, state.task), state.data)._impl.contact
    return contact.dist, contact.geom

  contacts = lambda e: jax.device_get(jax.jit(jax.vmap(functools.partial(active, e.model)))(start))
  capped, every = contacts(env), contacts(full)
  assert capped[0].shape[1] == env.config.max_contact_points < every[0].shape[1]
  touching = lambda found, i: sorted((tuple(g.tolist()), round(float(d), 7))
                                     for d, g in zip(found[0][i], found[1][i]) if d < 0)
  pads = {env.mj_model.geom(name).id for name in ("left_pad", "right_pad")}
  for i in range(tasks.NUM_TASKS):
    assert touching(capped, i) == touching(every, i), tasks.TASK_NAMES[i]
    if tasks.TASKS[i].kind == tasks.PLACE:  # the held object is in the pads' contacts
      in_pads = {g for pair, _ in touching(every, i) if set(pair) & pads for g in pair} - pads
      assert env.index.slot_geom[int(start.task.target_object[i])] in in_pads
  # Each cap can cull: two contacts drop some of an env's touching ones (a box's four corners on
  # the table, a held box's corners on both pads), and one pair per collision function misses a
  # held object's second pad.
  few = contacts(env_lib.StretchEnv(dataclasses.replace(env.config, max_contact_points=2)))
  crowded = [i for i in range(tasks.NUM_TASKS) if len(touching(every, i)) > 2]
  assert len(crowded) >= 5 and all(touching(few, i) != touching(every, i) for i in crowded)
  one = contacts(env_lib.StretchEnv(dataclasses.replace(env.config, max_geom_pairs=1)))
  place = [i for i, t in enumerate(tasks.TASKS) if t.kind == tasks.PLACE]
  assert all(touching(one, i) != touching(every, i) for i in place)


def test_an_episode_id_names_the_same_reset_key_in_any_batch():
  alone = np.asarray(env_lib.episode_rngs(7, [5]))
  among = np.asarray(env_lib.episode_rngs(7, np.array([3, 5, 9])))
  np.testing.assert_array_equal(among[1], alone[0])
  other_seed = np.asarray(env_lib.episode_rngs(8, [5]))
  assert not np.array_equal(other_seed, alone)


def test_commands_are_strong_float32_however_written():
  written = env_lib.Command(base_translate=0.0, lift=jp.full(3, 0.02), arm=jp.asarray(1),
                            gripper=np.zeros(3, np.float32), wrist_yaw=jp.zeros(3, jp.bfloat16),
                            wrist_pitch=jp.zeros(3), wrist_roll=jp.zeros(3))
  for name in ("base_translate", "lift", "arm", "wrist_pitch"):
    value = getattr(written, name)
    assert value.dtype == jp.float32 and not value.weak_type, name
  assert written.wrist_yaw.dtype == jp.bfloat16  # a chosen dtype is the caller's
  assert isinstance(written.gripper, np.ndarray)  # jit takes numpy as strong float32 already
  # Tree utilities rebuild Commands from any leaves: vmap's axis specs, None, sentinels.
  rebuilt = jax.tree_util.tree_map(lambda _: object(), written)
  assert type(rebuilt.lift) is object
  np.testing.assert_array_equal(jax.vmap(lambda c: c.lift)(written.replace(
      base_translate=jp.zeros(3), arm=jp.zeros(3))), np.full(3, 0.02, np.float32))


class _SensorsEveryPhysicsStep(env_lib.StretchEnv):
  """The env as `mjx.step` alone would run it: the sensors computed in every physics step."""

  def _physics(self, model, data, steps):
    return jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, None, length=steps)[0]


def test_sensors_only_in_the_last_physics_step_change_nothing(env, start, fns):
  """StretchEnv._physics skips the sensors in all but the last physics step of a control step:
  every leaf of the state it returns equals mjx.step's, the wrist's and the pads' readings too.

  Equal to float32 rounding, not bit for bit: the two are different XLA programs, and on some
  hosts' CPUs (an AMD EPYC here) their fusions round a few accelerations differently in the last
  bit (2 of 1,440, 1e-10 apart), where on others they agree exactly."""
  step, _ = fns
  command = jax.vmap(lambda s: env_lib.Command.hold(s).replace(lift=0.01, gripper=-0.01))(start)
  got = jax.device_get(step(start, command))
  want = jax.device_get(jax.jit(jax.vmap(_SensorsEveryPhysicsStep(env.config).step))(start,
                                                                                     command))
  leaves = jax.tree_util.tree_leaves_with_path(got)
  assert len(leaves) == len(jax.tree_util.tree_leaves(want))
  for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(want)):
    if np.issubdtype(np.asarray(a).dtype, np.floating):
      np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9, err_msg=jax.tree_util.keystr(path))
    else:
      np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
  # The readings are this control step's, not the start's: the lift pulls on the wrist.
  assert not np.array_equal(got.data.sensordata, np.asarray(start.data.sensordata))
