"""What the closed loop's records and summaries say, without running it: the prompt grid, the
episode records and their pooled summaries, the regrasp counters, the scenes and the light a
rollout gets, and the success intervals."""
import json
import types

import jax.numpy as jnp
import numpy as np
import pytest

from envs import episodes as episodes_lib
from envs import prompts as prompts_lib
from envs import regrasp
from envs import rollout as rollout_lib
from envs import tasks
from experiments import evaluate_policy


def test_prompt_vocabulary_keeps_training_ids_first():
  prompts, unseen = prompts_lib.prompt_vocabulary(["open the drawer, pull", "x, y"])
  assert prompts[:2] == ["open the drawer, pull", "x, y"]
  assert "open the drawer, pull" not in unseen and len(prompts) == 2 + len(unseen)
  grid = prompts_lib.prompt_id_grid(prompts)
  drawer = tasks.task_id("open_drawer")
  assert prompts[grid[drawer, 2]] == "open the drawer, pull"
  pick = tasks.task_id("pick_apple")
  assert [prompts[i] for i in grid[pick]] == ["pick up the apple, approach",
                                              "pick up the apple, grasp",
                                              "pick up the apple, lift",
                                              "pick up the apple, lift"]  # padded


def test_approach_summary_pools_steps_and_arrivals():
  records = [dict(approach_far_steps=10, approach_on_hand_steps=1, approach_arrival_miss=0.02),
             dict(approach_far_steps=30, approach_on_hand_steps=3, approach_arrival_miss=0.09),
             dict(approach_far_steps=0, approach_on_hand_steps=0, approach_arrival_miss=0.07),
             dict(approach_far_steps=5, approach_on_hand_steps=5, approach_arrival_miss=None)]
  views = [(4, 1, True), (0, 0, True), (0, 0, False), (5, 2, False)]  # blind, on hand, success
  for r, (blind, blind_on_hand, success) in zip(records, views):
    r.update(approach_blind_steps=blind, approach_blind_on_hand_steps=blind_on_hand,
             success=success)
  out = evaluate_policy.approach_summary(records)
  assert out["approach_goal_on_hand"] == pytest.approx(9 / 45)
  assert out["approach_arrivals"] == 3 and out["approach_arrivals_off"] == 2
  assert out["approach_arrival_miss"] == pytest.approx(0.07)
  assert out["approach_target_out_of_view"] == pytest.approx(9 / 45)
  assert out["approach_goal_on_hand_out_of_view"] == pytest.approx(3 / 9)
  assert out["approach_goal_on_hand_in_view"] == pytest.approx(6 / 36)
  assert out["lost_target"] == 2 and out["lost_target_solved"] == 1
  old = evaluate_policy.approach_summary([dict(success=False)])  # an older episodes.jsonl
  assert np.isnan(old["approach_goal_on_hand"]) and old["approach_arrivals"] == 0
  assert np.isnan(old["approach_arrival_miss"])
  before_views = evaluate_policy.approach_summary(  # records written before the view counters
      [{k: v for k, v in records[0].items() if "blind" not in k}])
  assert before_views["approach_goal_on_hand"] == pytest.approx(0.1)
  assert np.isnan(before_views["approach_target_out_of_view"]) and before_views["lost_target"] == 0


def test_regrasp_counts_consecutive_stall_steps_and_caps_restarts():
  """Env 0 stalls (closing, no force, aperture still) on every step; env 1 stalls but feels
  force on step 2, which resets its count."""
  state = regrasp.RegraspState.init(2)
  grip_forces = [0.0, 0.0, 5.0] + [0.0] * 8
  restarts = []
  for grip in grip_forces:
    state, restart = regrasp.update(
        state, jnp.array([True, True]), jnp.array([-0.1, -0.1]), jnp.array([0.014, 0.014]),
        jnp.array([0.0, grip]), max_regrasps=jnp.asarray(1), gripper_only=0.02)
    restarts.append(np.asarray(restart))
  restarts = np.array(restarts)
  # The first step has no previous aperture; env 0 restarts on its 5th still step, env 1 on the
  # 5th after the force reading, and neither again (max_regrasps=1).
  assert np.flatnonzero(restarts[:, 0]).tolist() == [regrasp.STALL_STEPS]
  assert np.flatnonzero(restarts[:, 1]).tolist() == [2 + regrasp.STALL_STEPS]
  assert state.regrasps.tolist() == [1, 1]
  # With no restart left, env 0's second stall (5 steps after its restart) is counted all the same.
  assert state.stalls.tolist() == [2, 1]
  for opening, moving_hand in ((0.01, -0.1), (0.0, -0.01)):  # opening; hand not held
    fresh = regrasp.update(regrasp.RegraspState.init(1), jnp.array([True]),
                           jnp.array([moving_hand]), jnp.array([0.05]), jnp.array([0.0]),
                           jnp.asarray(1), 0.02)[0]
    _, restart = regrasp.update(fresh.replace(stall_steps=jnp.array([9])), jnp.array([True]),
                                jnp.array([moving_hand]), jnp.array([0.05 + opening]),
                                jnp.array([0.0]), jnp.asarray(1), 0.02)
    assert not bool(restart[0])
  with pytest.raises(ValueError, match="max_regrasps"):
    rollout_lib.RolloutConfig(max_regrasps=-1)


def test_regrasp_summary_counts_episodes():
  records = [dict(success=False, grasp_stalls=2, regrasps=1),
             dict(success=True, grasp_stalls=1, regrasps=1),
             dict(success=False, grasp_stalls=1, regrasps=0),
             dict(success=True)]  # an older episodes.jsonl
  assert evaluate_policy.regrasp_summary(records) == dict(
      grasp_on_air=3, regrasped=2, regrasps=2, regrasped_solved=1)


def test_goal_error_summary_pools_steps_across_tasks():
  records = [dict(success=False, primitives_done=1, goal_dist_sum=[0.2, 0.1],
                  goal_dist_steps=[4, 2]),
             dict(success=True, primitives_done=1, goal_dist_sum=[0.3], goal_dist_steps=[3]),
             dict(success=False, primitives_done=2, goal_dist_sum=[0.0, 0.0],
                  goal_dist_steps=[0, 0])]
  out = evaluate_policy.goal_error_summary(records)
  assert out["goal_fingertip_dist"] == pytest.approx(0.6 / 9)
  np.testing.assert_allclose(out["goal_fingertip_dist_by_primitive"], [0.5 / 7, 0.1 / 2])
  assert out["failed_at"] == [0, 1, 1]
  old = evaluate_policy.goal_error_summary([dict(success=False, primitives_done=0)])
  assert np.isnan(old["goal_fingertip_dist"]) and old["failed_at"] == [1]


def test_episode_record_is_json_values_of_one_env():
  stats = dict(success=np.array([True, False]), keyframes=np.array([3, 1], np.int32),
               applied_force_se=np.array([0.5, 2.0], np.float32),
               approach_arrival_miss=np.array([np.nan, 0.03], np.float32),
               goal_dist_sum=np.array([[0.2, 0.1, 9.0], [0.0, 0.0, 0.0]], np.float32),
               goal_dist_steps=np.array([[2, 2, 7], [0, 0, 0]], np.int32))
  first = episodes_lib.episode_record(stats, 0, primitives=2)  # the third column is padding
  assert first.pop("goal_dist_sum") == pytest.approx([0.2, 0.1])
  assert first.pop("goal_fingertip_dist") == pytest.approx(0.075)
  assert first == dict(success=True, keyframes=3, applied_force_se=0.5, approach_arrival_miss=None,
                       goal_dist_steps=[2, 2])
  assert type(first["keyframes"]) is int and type(first["success"]) is bool
  second = episodes_lib.episode_record(stats, 1, primitives=2)
  assert second["goal_fingertip_dist"] is None
  assert second["approach_arrival_miss"] == pytest.approx(0.03)
  json.dumps(first), json.dumps(second)  # plain JSON, no NaN


def test_rollout_env_renders_as_the_dataset_was_made():
  """A simulated dataset's lighting jitter carries to the closed loop; others get one light."""
  info = lambda metadata: types.SimpleNamespace(image_size=(32, 32), metadata=metadata)
  config = episodes_lib.env_config_for(info({"generate_config": {"lighting_jitter": 0.3}}))
  assert (config.image_height, config.image_width, config.lighting_jitter) == (32, 32, 0.3)
  assert episodes_lib.env_config_for(info({})).lighting_jitter == 0.0


def test_rollout_scenes_are_none_of_the_datasets():
  """Closed-loop episode ids (which fix the scenes) never fall in a dataset split's id range."""
  from envs import generate
  plan = episodes_lib.plan_episodes(tasks.TASK_NAMES, tasks.SPLITS, 1000)
  ids = np.array([p["episode_id"] for p in plan])
  assert len(np.unique(ids)) == len(ids)
  for first in generate.FIRST_EPISODE_ID.values():
    assert not ((ids >= first) & (ids < first + generate.SPLIT_ID_SPAN)).any()
  with pytest.raises(ValueError, match="trials must be in"):
    episodes_lib.plan_episodes(tasks.TASK_NAMES, ["unseen"], 1001)
  with pytest.raises(ValueError, match="under 10,000,000"):
    generate.check_config(generate.GenerateConfig(val_episodes=10_000_000))


def test_wilson_interval_known_values():
  lo, hi = evaluate_policy.wilson_interval(81, 100)
  assert lo == pytest.approx(0.7222, abs=1e-3) and hi == pytest.approx(0.8750, abs=1e-3)
  assert evaluate_policy.wilson_interval(0, 10)[0] == 0.0
  assert evaluate_policy.wilson_interval(10, 10)[1] == 1.0
