"""Closed-loop rollouts with a tiny trained checkpoint: records, videos, divergence, config errors.

One checkpoint (a few train steps on a synthetic 32 px dataset, whose end-of-run hook already runs
the closed loop) and one compiled rollout (2 envs, 4 control steps) are shared by every test here.
"""
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tensorflow_datasets as tfds

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [REPO, os.path.join(REPO, "tests")]  # train.py and the test data helpers
import data_fixtures  # noqa: E402
import train  # noqa: E402
from envs import episodes as episodes_lib
from envs import regrasp
from envs import rollout as rollout_lib
from envs import tasks
from experiments import evaluate_policy, table2
from fsjax import checkpoints
from fsjax import goals


def tiny_config(data_dir):
  config = table2.base_config("", quick=True)
  config.data.data_dir = os.fspath(data_dir)
  run = data_fixtures.TINY_RUN
  config.data.batch_size = run["batch_size"]
  config.train.num_steps = run["train_steps"]
  config.train.eval_every = config.train.checkpoint_every = run["train_steps"]
  config.eval.rollouts_per_task = 1
  config.eval.num_envs, config.eval.max_steps = run["num_envs"], run["rollout_steps"]
  return config


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  root = tmp_path_factory.mktemp("rollout")
  data_dir = data_fixtures.write_tiny_run_dataset(root / "data")
  config = tiny_config(data_dir)
  workdir = os.fspath(root / "run")
  report = train.train_and_evaluate(config, workdir)
  params, _ = checkpoints.load_params(workdir, config)
  return config, params, workdir, report


@pytest.fixture(scope="module")
def batch(trained, tmp_path_factory):
  """One run of 2 envs (pick_apple seen, open_drawer unseen) with env 0 made to diverge."""
  config, params, _, _ = trained
  rollout, table = episodes_lib.rollout_for(config, episodes_lib.closed_loop_rollout_config(config))
  plan = episodes_lib.plan_episodes(["pick_apple"], ["seen"], 1) + episodes_lib.plan_episodes(
      ["open_drawer"], ["unseen"], 1)
  rngs = jax.vmap(jax.random.PRNGKey)(jnp.asarray([e["episode_id"] for e in plan]))
  rs = rollout.reset(rngs, jnp.asarray([e["task_id"] for e in plan]),
                     jnp.asarray([e["split_id"] for e in plan]))
  start = jax.device_get(rs)
  # Env 0 gets an exploding joint speed: the env must freeze and flag it, and env 1 go on.
  qvel = rs.env.data.qvel.at[0].set(1e4)
  rs = rs.replace(env=rs.env.replace(data=rs.env.data.replace(qvel=qvel)))
  final, frames = rollout.run(params, table.tokens, table.mask, rs)
  out = tmp_path_factory.mktemp("videos")
  saver = evaluate_policy.VideoSaver(os.fspath(out), data_fixtures.TINY_RUN["videos"],
                                     rollout.env.config.ctrl_dt)
  saver(plan, frames)
  return rollout, table, plan, start, jax.device_get(final), frames, saver


def test_diverged_env_is_reported_and_the_batch_goes_on(batch):
  rollout, _, _, start, final, _, _ = batch
  stats = episodes_lib.episode_stats(final)
  assert stats["diverged"].tolist() == [True, False]
  assert not stats["success"][0]
  assert int(final.step) == 4
  # The healthy env moved on: its simulated clock ran 4 control steps, the frozen one's did not.
  np.testing.assert_allclose(final.env.time, [0.0, 4 * rollout.env.config.ctrl_dt], atol=1e-6)
  assert np.all(np.isfinite(final.env.data.qpos[1]))
  assert not np.allclose(final.env.data.qpos[1], start.env.data.qpos[1])


def test_frames_and_videos(batch):
  rollout, _, _, _, _, frames, saver = batch
  s, size = rollout.render_size, rollout.size
  assert frames.rgb.shape == (4, 2, s, s, 3) and frames.rgb.dtype == np.uint8
  assert frames.affordance.shape == (4, 2, size, size)
  np.testing.assert_allclose(frames.affordance[:, 1].sum(axis=(-1, -2)), 1.0, rtol=1e-4)
  assert frames.tips_px.shape == (4, 2, 2, 2) and np.all(np.isfinite(frames.tips_px[:, 1]))
  assert len(saver.paths) == 2 and all(os.path.getsize(p) > 0 for p in saver.paths)
  for name in ("fingertips", "goal_fingertips", "expert_fingertips"):
    assert getattr(frames, name).shape == (4, 2, 2, 3)
    assert np.all(np.isfinite(getattr(frames, name)[:, 1]))
  assert frames.target_point.shape == (4, 2, 3)
  assert frames.servo.hand.shape == frames.servo.gripper.shape == (4, 2)
  assert frames.servo.width.shape == frames.servo.grip_force.shape == (4, 2, 2)
  # The measured width is the servo's "now" width, and |h| is a norm.
  np.testing.assert_allclose(frames.servo.width[:, 1, 0],
                             np.linalg.norm(frames.fingertips[:, 1, 1] - frames.fingertips[:, 1, 0],
                                            axis=-1), atol=1e-5)
  assert np.all(frames.servo.hand[:, 1] >= 0)


def test_on_policy_goal_error_sums_the_recorded_steps(batch):
  """Env 1 moved every step: its summed goal error is the frames' servoed-vs-expert distance."""
  _, _, _, _, final, frames, _ = batch
  per_step = 0.5 * np.linalg.norm(frames.goal_fingertips[:, 1] - frames.expert_fingertips[:, 1],
                                  axis=-1).sum(-1)
  assert int(final.goal_dist_steps[1].sum()) == 4
  np.testing.assert_allclose(final.goal_dist_sum[1].sum(), per_step.sum(), rtol=1e-5)
  assert np.all(per_step > 0)  # an untrained model is not the expert


def test_approach_counters_match_the_recorded_steps(batch):
  """Env 1's far and goal-on-hand approach steps, recomputed from its frames."""
  _, _, _, _, final, frames, _ = batch
  before = np.concatenate([[0], frames.primitive[:-1, 1]])  # frames hold the index after a step
  hand = frames.fingertips[:, 1].mean(1)
  away = np.linalg.norm(frames.expert_fingertips[:, 1].mean(1) - hand, axis=-1)
  goal_near = np.linalg.norm(frames.goal_fingertips[:, 1].mean(1) - hand, axis=-1)
  far = (before == 0) & (away > rollout_lib.APPROACH_FAR_M)
  assert far.sum() >= 1  # the drawer's handle is out of reach at reset
  assert int(final.approach_far_steps[1]) == far.sum()
  on_hand = far & (goal_near < rollout_lib.GOAL_ON_HAND_M)
  assert int(final.approach_on_hand_steps[1]) == on_hand.sum()
  # The action point's view, by the pinhole model written out here.
  camera = batch[0].env.camera
  fx, fy, cx, cy = camera.intrinsics
  point = frames.target_point[:, 1]
  u, v = fx * point[:, 0] / point[:, 2] + cx, fy * point[:, 1] / point[:, 2] + cy
  seen = (point[:, 2] > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
  assert int(final.approach_blind_steps[1]) == (far & ~seen).sum()
  assert int(final.approach_blind_on_hand_steps[1]) == (on_hand & ~seen).sum()
  ended = np.flatnonzero((before == 0) & (frames.primitive[:, 1] > 0))
  if ended.size:  # the miss is taken on the step the approach ended
    np.testing.assert_allclose(final.approach_arrival_miss[1], away[ended[0]], rtol=1e-5)
  else:
    assert np.isnan(final.approach_arrival_miss[1])


def test_run_hands_each_chunks_start_state_to_on_chunk(trained, batch):
  _, params, _, _ = trained
  rollout, table, _, start, final, _, _ = batch
  kept = []
  again, _ = rollout.run(params, table.tokens, table.mask, start,
                         on_chunk=lambda rs: kept.append(jax.device_get(rs)))
  assert [int(rs.step) for rs in kept] == [0]  # one chunk: the trainer hook's config
  np.testing.assert_array_equal(kept[0].env.data.qpos, start.env.data.qpos)
  # Env 1 runs as it did beside the diverging env 0 (here env 0 starts healthy).
  np.testing.assert_allclose(jax.device_get(again).env.data.qpos[1], final.env.data.qpos[1],
                             atol=1e-5)
  # A next chunk starts from `again` and the first from a reset state: one sharding for both
  # keeps one compiled scan, though the params were restored on the training mesh.
  assert {type(x.sharding).__name__ for x in jax.tree_util.tree_leaves(params)} == {
      "NamedSharding"}
  reset = rollout.reset(jax.random.split(jax.random.PRNGKey(0), 2), jnp.zeros(2, jnp.int32),
                        jnp.zeros(2, jnp.int32))
  shardings = lambda tree: {x.sharding for x in jax.tree_util.tree_leaves(tree)}
  assert shardings(again) == shardings(reset)


def test_dagger_collect_labels_the_states_the_policy_started_chunks_from(trained, batch):
  """The trainer hook's rollout runs one chunk, so the kept states are the reset states, from
  which the expert reaches each task's approach keyframe."""
  from envs import dagger
  _, params, _, _ = trained
  rollout, table, plan, _, _, _, _ = batch
  labeller = dagger.Labeller(rollout.env, label_steps=150)
  examples = dagger.collect(rollout, labeller, params, table.tokens, table.mask, plan[:1],
                            num_envs=2, seed=0)  # one episode, padded to the compiled batch
  assert [k for k, _ in examples] == [f"dagger_{plan[0]['episode_id']}_0_0"]
  example = examples[0][1]
  assert example["prompt"] == "pick up the apple, approach"
  assert example["goal_fingertips"][:, 2].min() > 0.01 and example["rgb"].shape == (32, 32, 3)
  # The label is the approach keyframe: ahead of the fingertips, which stay where they are.
  assert np.linalg.norm(example["goal_fingertips"].mean(0) - example["fingertips"].mean(0)) > 0.05


@pytest.mark.slow  # about 5 min on a 2-core CPU: its own rollout, labeller and retraining
def test_dagger_round_end_to_end(trained, tmp_path, monkeypatch):
  """experiments/dagger.py --quick on the trained policy: the labelled states join the train split
  only, both policies run the same paired episodes, and a second run reuses the collected data.
  The scenes come from the dataset's generate_config (here a synthetic dataset that has one)."""
  from experiments import dagger as dagger_experiment
  _, _, workdir, _ = trained
  tasks_run = "pick_apple,open_drawer"
  data_dir = os.fspath(data_fixtures.write_synthetic_dataset(
      tmp_path / "sim", data_fixtures.TINY_RUN["num_examples"],
      data_fixtures.TINY_RUN["image_size"],
      metadata={"generate_config": dict(episodes=2, tasks=tasks_run, seed=0,
                                        lighting_jitter=0.0)}))
  settings = dict(dagger_experiment.QUICK, data_dir=data_dir, seed=0, collect_regrasps=0,
                  quick=True)
  out = os.fspath(tmp_path / "round")
  rollouts_before = len(episodes_lib._ROLLOUTS)  # pylint: disable=protected-access
  results = dagger_experiment.run(workdir, out, dict(settings))

  sizes = lambda d: {k: v.num_examples
                     for k, v in tfds.builder_from_directory(d).info.splits.items()}
  metadata = json.load(open(os.path.join(results["data_dir"], "metadata.json")))
  (record,) = metadata["dagger_rounds"]
  assert record["round"] == 1 and record["labelled_states"] > 0  # the reset states' approaches
  assert sum(record["labelled_by_primitive"].values()) == record["labelled_states"]
  assert record["added_examples"] == record["labelled_states"] * settings["repeat"]
  base = sizes(data_dir)
  assert sizes(results["data_dir"]) == dict(base, train=base["train"] + record["added_examples"])
  assert metadata["generate_config"] == json.load(
      open(os.path.join(data_dir, "metadata.json")))["generate_config"]  # a further round can run

  episodes = len(tasks.TASK_NAMES) * settings["trials"]
  assert [r["variant"] for r in results["rows"]] == ["policy", "policy + DAgger"]
  for row in results["rows"]:
    assert row["closed_loop"]["trials"] == episodes
    assert 0 <= row["closed_loop"]["successes"] <= episodes
    assert row["offline"]["fingertip_distance"] > 0
  pair = results["paired"]
  assert pair["episodes"] == episodes and 0.0 <= pair["sign_test_p"] <= 1.0
  assert json.load(open(os.path.join(out, "results.json")))["paired"] == pair
  ids = [sorted(json.loads(l)["episode_id"]
                for l in open(os.path.join(out, "closed_loop", name, "episodes.jsonl")))
         for name in ("policy", "policy_DAgger")]
  assert ids[0] == ids[1] and len(ids[0]) == episodes
  table = open(os.path.join(out, "table.md")).read()
  assert table.count("\n| policy") == 2 and "sign test p" in table
  # The labels added no prompt, so collecting and both closed loops ran in one compiled rollout.
  assert len(episodes_lib._ROLLOUTS) == rollouts_before + 1  # pylint: disable=protected-access

  monkeypatch.setattr(dagger_experiment, "_collect", lambda *a: pytest.fail("collected again"))
  again = dagger_experiment.run(workdir, out, dict(settings))
  assert again["data_dir"] == results["data_dir"] and again["seconds"]["collect"] < 5


class _CloseOnAir(rollout_lib.Rollout):
  """A scripted policy: a 9 N grasp of nothing, where the hand is, whatever the primitive."""

  def _policy(self, params, tokens, mask, obs, state):
    b = obs.fingertips.shape[0]
    centre, zero = obs.fingertips.mean(axis=1), jnp.zeros((b,))
    half = jnp.array([0.025, 0.0, 0.0])
    goal = goals.VisualForceGoal(
        pixel=jnp.zeros((b, 2)), confidence=zero + 1.0, ray_distance=zero, position=centre,
        width=zero + 0.05, yaw=zero, fingertips=jnp.stack([centre - half, centre + half], 1),
        applied_force=jnp.zeros((b, 3)), grip_force=zero + 9.0,
        primitive=jnp.zeros((b,), jnp.int32))
    return goal, jnp.zeros((b, self.size, self.size))


def test_grasp_closed_on_air_restarts_the_approach(trained, batch):
  """Both envs start in their grasp with the hand in the air, so the fingers close on nothing.
  The paper's state machine (max_regrasps=0) stays in the grasp to the timeout; with one regrasp
  each env goes back to its approach after STALL_STEPS stall steps, as its frames show.
  The 45 steps run in chunks of 20, the last one skipping its 15 steps past the timeout."""
  _, params, _, _ = trained
  rollout, table, _, start, _, _, _ = batch
  rc = rollout_lib.RolloutConfig(max_steps=45, chunk_steps=20, video_envs=2)
  scripted = _CloseOnAir(rollout.config, rc, np.asarray(rollout.prompt_ids),
                         rollout.render_size, env=rollout.env, table=table)
  in_grasp = start.replace(env=start.env.replace(primitive_index=np.ones(2, np.int32)))
  runs = {n: scripted.run(params, table.tokens, table.mask, in_grasp, max_regrasps=n)
          for n in (0, 1)}
  paper, frames = jax.device_get(runs[0][0]), runs[0][1]
  assert int(paper.step) == 45 and frames.primitive.shape == (45, 2)
  assert list(scripted._scans) == [(20, 2, False)]  # pylint: disable=protected-access
  assert np.all(frames.primitive == 1) and paper.regrasp.regrasps.tolist() == [0, 0]
  assert paper.regrasp.stalls.tolist() == [1, 1]  # counted once, without a restart
  # The stall: the gripper closed to its limit on nothing and holds the hand still.
  assert np.all(frames.servo.grip_force[-1, :, 0] < regrasp.AIR_GRIP_N)
  assert np.all(frames.servo.gripper[-1] <= -scripted.controller.gripper_only)
  np.testing.assert_allclose(frames.servo.width[-1, :, 0], frames.servo.width[-2, :, 0],
                             atol=regrasp.STILL_WIDTH_M)
  assert np.all(paper.regrasp.stall_steps > regrasp.STALL_STEPS)
  final, frames = jax.device_get(runs[1][0]), runs[1][1]
  assert final.regrasp.regrasps.tolist() == final.regrasp.stalls.tolist() == [1, 1]
  for env in range(2):
    restart = np.flatnonzero(frames.primitive[:, env] == 0)[0]  # frames hold the index after
    assert np.all(frames.primitive[restart:, env] == 0)  # the approach never arrives here
    width = frames.servo.width[:, env, 0]
    stalled = (np.abs(np.diff(width)) < regrasp.STILL_WIDTH_M) & (
        frames.servo.gripper[1:, env] <= -scripted.controller.gripper_only)
    assert np.all(stalled[restart - regrasp.STALL_STEPS:restart])
    assert not np.all(stalled[restart - regrasp.STALL_STEPS - 1:restart])


def test_traces_hold_each_episodes_servo_record(batch, tmp_path):
  _, _, plan, _, _, frames, _ = batch
  saver = evaluate_policy.TraceSaver(os.fspath(tmp_path / "traces"), 1)
  saver(plan, frames)
  saver(plan, frames)  # the count is spent: nothing more is written
  assert len(saver.paths) == 1
  trace = np.load(saver.paths[0])
  assert json.loads(str(trace["episode"]))["task"] == plan[0]["task"]
  np.testing.assert_array_equal(trace["expert_fingertips"], frames.expert_fingertips[:, 0])
  np.testing.assert_array_equal(trace["servo_width"], frames.servo.width[:, 0])
  assert trace["primitive"].shape == (4,)


def test_episodes_written_as_json_lines_and_summarised(trained, batch, tmp_path):
  _, params, _, _ = trained
  rollout, table, plan, _, _, _, _ = batch
  path = os.fspath(tmp_path / "episodes.jsonl")
  records = episodes_lib.run_episodes(rollout, params, table.tokens, table.mask, plan, 2,
                                     jsonl_path=path, extra={"variant": "test"})
  lines = [json.loads(l) for l in open(path)]
  assert lines == records and len(lines) == 2
  assert {r["task"] for r in lines} == {"pick_apple", "open_drawer"}
  assert all(r["variant"] == "test" and not r["diverged"] for r in lines)
  summary = evaluate_policy.summarise(records)
  assert set(summary) == {"seen", "unseen"}
  for split in summary.values():
    lo, hi = split["all"]["wilson"]
    assert 0.0 <= lo <= split["all"]["rate"] <= hi <= 1.0
  assert "Wilson" in evaluate_policy.format_summary(summary)
  for r in lines:  # every step moved (no confidence gate), so each primitive's steps add up
    primitives = len(tasks.TASKS[r["task_id"]].primitives)
    assert len(r["goal_dist_sum"]) == len(r["goal_dist_steps"]) == primitives
    assert sum(r["goal_dist_steps"]) == r["steps"] and r["goal_fingertip_dist"] > 0
    assert 0 <= r["approach_on_hand_steps"] <= r["approach_far_steps"] <= r["steps"]
    assert 0 <= r["approach_blind_on_hand_steps"] <= r["approach_blind_steps"]
    assert r["approach_blind_steps"] <= r["approach_far_steps"]
    assert r["grasp_stalls"] == r["regrasps"] == 0 and r["finish_step"] >= -1
  assert "approach goal on hand" in evaluate_policy.format_summary(summary)


def test_mismatched_checkpoint_config_is_a_clear_error(trained):
  config, _, workdir, _ = trained
  other = config.copy_and_resolve_references()
  other.model.use_depth = False
  with pytest.raises(ValueError, match="does not match the requested model: model.use_depth"):
    checkpoints.load_trained(workdir, other)


def test_trainer_hook_ran_the_closed_loop(trained):
  _, _, workdir, report = trained
  rates = report["closed_loop"]
  assert set(rates) == set(tasks.TASK_NAMES) | {"all"}
  assert all(0.0 <= r <= 1.0 for r in rates.values())
  lines = [json.loads(l) for l in open(os.path.join(workdir, "closed_loop.jsonl"))]
  assert sorted(r["task"] for r in lines) == sorted(tasks.TASK_NAMES)
  assert all(r["split"] == "unseen" and r["steps"] <= 4 for r in lines)
  assert len(os.listdir(os.path.join(workdir, "videos"))) == 2
