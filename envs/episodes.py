"""Batches of closed-loop episodes: the plan, the runs (JSON lines), and the trainer's summary.

A plan lists one dict per episode; its `episode_id` fixes the initial conditions, so every
variant of an experiment (Table II's rows, with and without forces) runs the same scenes.
`run_episodes` runs a plan through an `envs.rollout.Rollout` in padded batches and appends each
batch's records to a JSON-lines file as soon as it ends, so an interrupted evaluation keeps what
it finished. `rollout_for` builds (and caches) the rollout of a trained config.
"""
from typing import Optional, Sequence

import jax
import jax.numpy as jp
import numpy as np

from envs import env as env_lib
from envs import prompts as prompts_lib
from envs import rollout as rollout_lib
from envs import tasks as tasks_lib

# Rollout scenes are ids 20M + split * 1M + task * 1000 + trial, apart from every dataset split's
# ids (envs.generate.FIRST_EPISODE_ID), so no rollout reuses a dataset episode's scene.
EPISODE_ID_BASE = 20_000_000


def plan_episodes(task_names: Sequence[str], splits: Sequence[str], trials: int) -> list:
  """One dict per episode; the id fixes its initial conditions (paired across variants)."""
  if not 1 <= trials <= 1000:
    raise ValueError(f"trials must be in [1, 1000] (the episode ids of one task), got {trials}")
  plan = []
  for split in splits:
    for name in task_names:
      t, s = tasks_lib.task_id(name), tasks_lib.split_id(split)
      for trial in range(trials):
        plan.append(dict(task=tasks_lib.TASKS[t].name, task_id=t, split=split, split_id=s,
                         trial=trial, episode_id=EPISODE_ID_BASE + s * 1_000_000 + t * 1000 + trial))
  return plan


# RolloutState's per-env counters, recorded under their own names (see rollout.RolloutState).
_COUNTERS = ("finish_step", "applied_force_se", "grip_force_se", "keyframes",
             "low_confidence_steps", "approach_far_steps", "approach_on_hand_steps",
             "approach_blind_steps", "approach_blind_on_hand_steps", "approach_arrival_miss")


def episode_stats(rs: rollout_lib.RolloutState) -> dict:
  """Per env outcome of one batch: {name: numpy array with the batch on axis 0}.

  (B,) arrays become one field each of the episode record; goal_dist_sum and goal_dist_steps
  are (B, MAX_PRIMITIVES). Grasp stalls and regrasps come from envs/regrasp.py.
  """
  rs = jax.device_get(rs)
  s = rs.env
  stats = dict(success=s.succeeded & ~s.diverged, diverged=s.diverged,
               primitives_done=s.primitive_index, steps=np.full(s.diverged.shape, int(rs.step)),
               goal_dist_sum=rs.goal_dist_sum, goal_dist_steps=rs.goal_dist_steps,
               grasp_stalls=rs.regrasp.stalls, regrasps=rs.regrasp.regrasps)
  stats |= {name: getattr(rs, name) for name in _COUNTERS}
  return {name: np.asarray(value) for name, value in stats.items()}


def _json_value(x):
  """A numpy scalar as JSON: bool, int, or float (None where not finite, e.g. a NaN miss)."""
  if np.issubdtype(x.dtype, np.bool_):
    return bool(x)
  if np.issubdtype(x.dtype, np.integer):
    return int(x)
  return float(x) if np.isfinite(x) else None


def episode_record(stats: dict, i: int, primitives: int) -> dict:
  """Env `i`'s outcome as JSON values: each (B,) stat, and the goal error of its `primitives`."""
  row = {name: _json_value(value[i]) for name, value in stats.items() if value.ndim == 1}
  dist_sum = stats["goal_dist_sum"][i, :primitives].astype(float)
  dist_steps = stats["goal_dist_steps"][i, :primitives].astype(int)
  return row | dict(goal_dist_sum=dist_sum.tolist(), goal_dist_steps=dist_steps.tolist(),
                    goal_fingertip_dist=(float(dist_sum.sum() / dist_steps.sum())
                                         if dist_steps.sum() else None))


def run_episodes(rollout: rollout_lib.Rollout, params, prompt_tokens, prompt_mask, plan: Sequence[dict],
                 num_envs: int, seed: int = 0, jsonl_path: Optional[str] = None,
                 extra: Optional[dict] = None, on_frames=None, progress=None,
                 use_forces: Optional[bool] = None) -> list:
  """Runs `plan` in batches of `num_envs` (the last one padded); returns one record per episode.

  Each batch's records are appended to `jsonl_path` as soon as it ends. `on_frames(batch_plan,
  frames)` receives the recorded frames of each batch (when rollout_config.video_envs > 0).
  """
  import json  # pylint: disable=g-import-not-at-top
  if num_envs < 1:
    raise ValueError(f"num_envs must be >= 1, got {num_envs}")
  records = []
  for start in range(0, len(plan), num_envs):
    batch = list(plan[start:start + num_envs])
    padded = batch + [batch[-1]] * (num_envs - len(batch))  # one compiled batch size
    rngs = env_lib.episode_rngs(seed, [e["episode_id"] for e in padded])
    rs = rollout.reset(rngs, jp.asarray([e["task_id"] for e in padded], jp.int32),
                       jp.asarray([e["split_id"] for e in padded], jp.int32))
    rs, frames = rollout.run(params, prompt_tokens, prompt_mask, rs, progress, use_forces)
    stats = episode_stats(rs)
    rows = [dict(episode, **(extra or {}), seed=seed,
                 **episode_record(stats, i, len(tasks_lib.TASKS[episode["task_id"]].primitives)))
            for i, episode in enumerate(batch)]
    if jsonl_path:
      with open(jsonl_path, "a") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    if on_frames is not None and frames is not None:
      on_frames(batch, frames)
    records += rows
  return records


# ---------------------------------------------------------------------------------------------
# Compiled rollouts per trained config, and the trainer's closed-loop hook.

_ROLLOUTS = {}  # compiled rollouts by (model config, rollout config, dataset): reused in-process


def architecture_key(model_config) -> str:
  """The model config without its initial weights: configs with equal keys share one rollout."""
  import json  # pylint: disable=g-import-not-at-top
  model = model_config.to_dict()
  model.pop("pretrained_npz", None)  # weights are an argument of the rollout, not part of it
  return json.dumps(model, sort_keys=True, default=str)


def env_config_for(info) -> env_lib.EnvConfig:
  """The env that renders scenes as the dataset's were: its image size and, for a simulated
  dataset, the lighting jitter it was generated with (other datasets: one light)."""
  generated = dict(info.metadata.get("generate_config") or {})
  return env_lib.EnvConfig(image_height=info.image_size[0], image_width=info.image_size[1],
                           lighting_jitter=float(generated.get("lighting_jitter", 0.0)))


def rollout_for(config, rollout_config: rollout_lib.RolloutConfig, encoder=None):
  """(Rollout, prompt table) for a trained config; the table covers the dataset's prompts.

  Rollouts are cached per (architecture, rollout config, encoder) and what the rollout takes from
  the dataset (its prompts, image size and env), so a second call skips compiling: another
  variant with the same architecture, the trainer's hook after a test, or a policy retrained on
  a dataset that added no prompt (a DAgger round).
  """
  import json  # pylint: disable=g-import-not-at-top
  from fsjax.data import pipeline  # pylint: disable=g-import-not-at-top
  from fsjax.models import text  # pylint: disable=g-import-not-at-top
  _, info = pipeline.open_dataset(config)
  if info.image_size[0] != info.image_size[1]:
    raise ValueError(f"rollouts render square images; the dataset is {info.image_size}")
  env_config = env_config_for(info)
  key = (architecture_key(config.model), rollout_config, tuple(info.prompts), env_config,
         json.dumps(config.text.to_dict(), sort_keys=True), id(encoder))
  if key not in _ROLLOUTS:
    prompts, unseen = prompts_lib.prompt_vocabulary(info.prompts)
    if unseen:
      print(f"Note: {len(unseen)} rollout prompt(s) never appear in the training data: "
            f"{unseen[:4]}{'...' if len(unseen) > 4 else ''}")
    table = text.PromptTable(encoder or text.build_text_encoder(config.text), prompts)
    env = env_lib.StretchEnv(env_config)
    _ROLLOUTS[key] = rollout_lib.Rollout(config, rollout_config,
                                         prompts_lib.prompt_id_grid(table.prompts),
                                         info.image_size[0], env=env, table=table)
  rollout = _ROLLOUTS[key]
  return rollout, rollout.table


def closed_loop_rollout_config(config) -> rollout_lib.RolloutConfig:
  """The trainer hook's rollouts: config.eval.max_steps in one scan, 2 envs recorded."""
  steps = int(config.eval.max_steps)
  return rollout_lib.RolloutConfig(max_steps=steps, chunk_steps=steps,
                                   video_envs=min(2, int(config.eval.num_envs)))


def closed_loop_summary(config, params, workdir: str) -> Optional[dict]:
  """Success rate per task on unseen instances, `config.eval.rollouts_per_task` episodes each.

  Quick by design (the trainer's end-of-run check); `experiments.evaluate_policy` is the full
  evaluation. Episodes go to `<workdir>/closed_loop.jsonl`, the first two as mp4 to
  `<workdir>/videos/`. None when rollouts_per_task is 0.
  """
  import os  # pylint: disable=g-import-not-at-top
  from experiments import evaluate_policy  # pylint: disable=g-import-not-at-top
  trials = int(config.eval.rollouts_per_task)
  if trials <= 0:
    return None
  rc = closed_loop_rollout_config(config)
  rollout, table = rollout_for(config, rc)
  plan = plan_episodes(tasks_lib.TASK_NAMES, ["unseen"], trials)
  path = os.path.join(workdir, "closed_loop.jsonl")
  open(path, "w").close()
  saver = evaluate_policy.VideoSaver(os.path.join(workdir, "videos"), rc.video_envs,
                                     rollout.env.config.ctrl_dt)
  records = run_episodes(rollout, params, table.tokens, table.mask, plan,
                         num_envs=min(int(config.eval.num_envs), len(plan)), seed=config.seed,
                         jsonl_path=path, on_frames=saver)
  rates = {t: float(np.mean([r["success"] for r in records if r["task"] == t]))
           for t in tasks_lib.TASK_NAMES}
  return rates | {"all": float(np.mean([r["success"] for r in records]))}
