"""Closed-loop evaluation of a trained checkpoint: batched MJX rollouts, success with Wilson intervals.

  python -m experiments.evaluate_policy --workdir=runs/tiny [--num_envs=20 --trials=10
      --tasks=all --split=seen,unseen --no_forces --advance=state_machine|model_head --videos=2
      --max_regrasps=0]

Restores `<workdir>/checkpoints/best` with the config saved in it (with --config, that config's
model must match the checkpoint's, or it is an error), builds the prompt table over the
checkpoint's dataset prompts, and runs every (split, task, trial) episode in vmapped batches (see
envs/rollout.py). Prints, per split and task, the success rate with its 95% Wilson interval, the
closed-loop RMSE between achieved and goal forces at reached keyframes, diverged envs, the
on-policy goal error (the servoed goal's fingertip distance from the scripted expert's keyframe in
the states the policy visits, envs/rollout.py) and the primitive each failed episode stopped in.
With --max_regrasps=N a grasp whose fingers closed on air restarts the approach, up to N times an
episode (envs/regrasp.py; 0, the default, is the paper's state machine). The summary counts the
episodes in which a grasp closed on air (with any --max_regrasps), those that regrasped, and how
many of them succeeded.
Writes under --out (default `<workdir>/closed_loop`): `episodes.jsonl` (one line per episode,
appended after every batch, so an interrupted run keeps what it finished), `summary.json` and
`videos/*.mp4` (the policy's view with the affordance map, fingertip targets and the applied-force
arrow) and, with --traces, `traces/*.npz` (`TraceSaver`). Episode ids fix the initial conditions,
so two runs with the same --seed (e.g. with and without --no_forces) start from identical scenes.
"""
import json
import math
import os
import sys
import time
from typing import Sequence

from fsjax import _platform  # noqa: F401  (XLA flags before jax)

import numpy as np

from fsjax import metrics


# ---------------------------------------------------------------------------------------------
# Text embeddings precomputed on a machine with the encoder, for machines without it.


class PrecomputedTextEncoder:
  """A TextEncoder over embeddings saved by `write_prompt_embeddings` (no model needed)."""

  def __init__(self, path: str, text_config=None):
    with np.load(path, allow_pickle=False) as f:
      self.prompts = [str(p) for p in f["prompts"]]
      self._tokens, self._mask = f["tokens"].astype(np.float32), f["mask"].astype(bool)
      encoder, max_length = str(f["encoder"]), int(f["max_length"])
    self.max_length, self.dim = self._tokens.shape[1], self._tokens.shape[2]
    if text_config is not None and (text_config.encoder, text_config.max_length) != (
        encoder, max_length):
      raise ValueError(f"{path} holds {encoder} embeddings of length {max_length}; the config "
                       f"asks for {text_config.encoder} of length {text_config.max_length}")
    self._index = {p: i for i, p in enumerate(self.prompts)}

  def encode(self, prompts):
    missing = [p for p in prompts if p not in self._index]
    if missing:
      raise KeyError(f"prompts not in the precomputed embeddings: {missing[:4]}; rewrite them "
                     f"with `python -m experiments.table2 --write_prompt_embeddings=FILE`")
    ids = np.asarray([self._index[p] for p in prompts], np.int64)
    return self._tokens[ids], self._mask[ids]


def write_prompt_embeddings(path: str, text_config, prompts) -> int:
  """Encodes `prompts` with the configured encoder and saves them for PrecomputedTextEncoder."""
  from fsjax.models import text  # pylint: disable=g-import-not-at-top
  prompts = list(dict.fromkeys(prompts))
  tokens, mask = text.build_text_encoder(text_config).encode(prompts)
  np.savez_compressed(path, prompts=np.asarray(prompts), tokens=tokens, mask=mask,
                      encoder=np.asarray(text_config.encoder),
                      max_length=np.asarray(text_config.max_length))
  return len(prompts)


# ---------------------------------------------------------------------------------------------
# Success rates with Wilson intervals, closed-loop force errors.


wilson_interval = metrics.wilson_interval  # re-exported: the scripts' tables use it


def summarise(records: Sequence[dict]) -> dict:
  """{split: {task | 'all': {successes, trials, rate, wilson, diverged, applied_force_rmse,
  grip_force_rmse, keyframes}}}; force RMSEs are over reached keyframes (NaN if none)."""
  out = {}
  for split in dict.fromkeys(r["split"] for r in records):
    rows = [r for r in records if r["split"] == split]
    groups = {t: [r for r in rows if r["task"] == t] for t in dict.fromkeys(r["task"] for r in rows)}
    groups["all"] = rows
    out[split] = {}
    for name, group in groups.items():
      n, k = len(group), sum(r["success"] for r in group)
      frames = sum(r["keyframes"] for r in group)
      rmse = lambda f: float(math.sqrt(sum(r[f] for r in group) / frames)) if frames else float("nan")
      out[split][name] = dict(successes=k, trials=n, rate=k / n, wilson=wilson_interval(k, n),
                              diverged=sum(r["diverged"] for r in group), keyframes=frames,
                              applied_force_rmse=rmse("applied_force_se"),
                              grip_force_rmse=rmse("grip_force_se"),
                              **goal_error_summary(group), **approach_summary(group),
                              **regrasp_summary(group))
  return out


def regrasp_summary(group: Sequence[dict]) -> dict:
  """grasp_on_air: episodes in which a grasp closed on air (envs/regrasp.py's stall);
  regrasped: episodes that restarted their approach after one (only with --max_regrasps);
  regrasped_solved: how many of those succeeded; regrasps: restarts in all."""
  counts = [r.get("regrasps", 0) for r in group]
  return dict(grasp_on_air=sum(r.get("grasp_stalls", 0) > 0 for r in group),
              regrasped=sum(c > 0 for c in counts), regrasps=sum(counts),
              regrasped_solved=sum(c > 0 and r["success"] for c, r in zip(counts, group)))


def goal_error_summary(group: Sequence[dict]) -> dict:
  """The on-policy goal error of a group of episodes, pooled over their moving steps.

  goal_fingertip_dist: m over every primitive (NaN if no step moved); by_primitive: per primitive
  index (NaN where none ran), across the group's tasks; failed_at[k]: failed episodes that had
  completed k primitives (for one task, k = its number of primitives: all done, still failed)."""
  width = max(len(r.get("goal_dist_steps", [])) for r in group)
  sums, steps, failed_at = np.zeros(width), np.zeros(width), np.zeros(width + 1, int)
  for r in group:
    n = len(r.get("goal_dist_steps", []))
    sums[:n] += r.get("goal_dist_sum", [])
    steps[:n] += r.get("goal_dist_steps", [])
    if not r["success"]:
      failed_at[min(r["primitives_done"], width)] += 1
  with np.errstate(invalid="ignore", divide="ignore"):
    by_primitive = np.where(steps > 0, sums / steps, np.nan)
  total = float(sums.sum() / steps.sum()) if steps.sum() else float("nan")
  return dict(goal_fingertip_dist=total, goal_fingertip_dist_by_primitive=by_primitive.tolist(),
              failed_at=failed_at.tolist())


ARRIVAL_OFF_M = 0.05  # an approach that ended further than this from its keyframe missed it


def approach_summary(group: Sequence[dict]) -> dict:
  """Where the approaches of a group of episodes went wrong (envs/rollout.py's module docstring).

  approach_goal_on_hand: share of the far approach steps whose goal was on the hand (NaN if no
  step was far); approach_arrivals: episodes whose approach ended; approach_arrival_miss: their
  median fingertip-to-keyframe distance (m, NaN if none); approach_arrivals_off: how many of them
  ended over ARRIVAL_OFF_M from the keyframe. approach_target_out_of_view: share of the far steps
  with the task's action point out of view; approach_goal_on_hand_in_view / _out_of_view: the
  goal-on-hand share of the far steps with it in view / out of view (NaN where there are none);
  lost_target / lost_target_solved: episodes with such a step, and how many of them succeeded
  (the shares are NaN and the counts 0 for records written before these counters)."""
  total = lambda name: sum(r.get(name, 0) for r in group)
  share = lambda part, whole: part / whole if whole else float("nan")
  far, on_hand = total("approach_far_steps"), total("approach_on_hand_steps")
  blind, blind_on_hand = total("approach_blind_steps"), total("approach_blind_on_hand_steps")
  # Records without the view counters leave the view shares unknown, not zero.
  far_seen = far if any("approach_blind_steps" in r for r in group) else 0
  misses = [r["approach_arrival_miss"] for r in group
            if r.get("approach_arrival_miss") is not None]
  lost = [r for r in group if r.get("approach_blind_steps", 0) > 0]
  return dict(approach_goal_on_hand=share(on_hand, far),
              approach_arrivals=len(misses),
              approach_arrival_miss=float(np.median(misses)) if misses else float("nan"),
              approach_arrivals_off=sum(m > ARRIVAL_OFF_M for m in misses),
              approach_target_out_of_view=share(blind, far_seen),
              approach_goal_on_hand_in_view=share(on_hand - blind_on_hand, far_seen - blind),
              approach_goal_on_hand_out_of_view=share(blind_on_hand, blind),
              lost_target=len(lost), lost_target_solved=sum(bool(r["success"]) for r in lost))


def format_summary(summary: dict) -> str:
  lines = []
  for split, rows in summary.items():
    width = max(len(t) for t in rows)
    lines.append(f"{split} instances:")
    lines.append(f"  {'task':<{width}}  success            95% Wilson    applied RMSE (N)  "
                 f"grip RMSE (N)  diverged  goal dist (m)  approach goal on hand  "
                 f"arrival miss (m), >{100 * ARRIVAL_OFF_M:g} cm  target out of view (lost, "
                 f"solved)  grasp on air  "
                 f"regrasped (solved)  failed in primitive 0, 1, ...")
    for task, r in rows.items():
      lo, hi = r["wilson"]
      lines.append(f"  {task:<{width}}  {r['successes']:3d}/{r['trials']:<3d} {r['rate']:6.1%}"
                   f"   [{lo:5.1%}, {hi:5.1%}]  {r['applied_force_rmse']:16.3f}  "
                   f"{r['grip_force_rmse']:13.3f}  {r['diverged']:8d}  "
                   f"{r['goal_fingertip_dist']:13.4f}  {r['approach_goal_on_hand']:21.1%}  "
                   f"{r['approach_arrival_miss']:16.3f}, {r['approach_arrivals_off']:2d} of "
                   f"{r['approach_arrivals']:<3d}  {r['approach_target_out_of_view']:18.1%} "
                   f"({r['lost_target']:3d}, {r['lost_target_solved']:3d})  "
                   f"{r['grasp_on_air']:12d}  {r['regrasped']:12d} "
                   f"({r['regrasped_solved']:3d})  {r['failed_at']}")
  return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Videos.


def draw_frame(frames, t: int, env: int, prompt: str, scale: int) -> np.ndarray:
  """One annotated video frame: the policy's RGB with the affordance map, tips and force arrow."""
  from PIL import Image, ImageDraw  # pylint: disable=g-import-not-at-top
  from envs import video  # pylint: disable=g-import-not-at-top
  rgb = frames.rgb[t, env].astype(np.float32) / 255.0
  heat = frames.affordance[t, env]
  h = rgb.shape[0]
  rows = np.minimum((np.arange(h) * heat.shape[0]) // h, heat.shape[0] - 1)
  heat = heat[rows[:, None], rows[None, :]]
  heat = heat / max(float(heat.max()), 1e-12)
  image = 0.6 * rgb
  image[..., 0] = np.clip(image[..., 0] + 0.8 * heat, 0, 1)
  image = (np.repeat(np.repeat(image, scale, 0), scale, 1) * 255).astype(np.uint8)
  canvas = Image.fromarray(image)
  (u0, v0), (u1, v1) = (frames.arrow_px[t, env] + 0.5) * scale
  if np.all(np.isfinite([u0, v0, u1, v1])):
    ImageDraw.Draw(canvas).line([u0, v0, u1, v1], fill=(255, 220, 0), width=2)
  tips = (frames.tips_px[t, env] + 0.5) * scale
  text = [prompt, f"step {t}  conf {frames.confidence[t, env]:.3f}  primitive "
          f"{frames.primitive[t, env]}" + ("  SUCCESS" if frames.success[t, env] else "")]
  return video.overlay(np.asarray(canvas), text, tips[np.all(np.isfinite(tips), -1)],
                       point_rgb=(40, 255, 40))


class VideoSaver:
  """`on_frames` callback of episodes.run_episodes: writes the first `count` episodes as mp4."""

  def __init__(self, folder: str, count: int, ctrl_dt: float):
    self.folder, self.left, self.fps = folder, count, 1.0 / ctrl_dt
    self.paths = []

  def __call__(self, batch, frames):
    from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
    from envs import video  # pylint: disable=g-import-not-at-top
    from fsjax import text_prompts  # pylint: disable=g-import-not-at-top
    if self.left <= 0:
      return
    os.makedirs(self.folder, exist_ok=True)
    scale = max(1, 256 // frames.rgb.shape[2])
    for env in range(min(self.left, frames.rgb.shape[1], len(batch))):
      e = batch[env]
      task = tasks_lib.TASKS[e["task_id"]]
      path = os.path.join(self.folder, f"{e['split']}_{e['task']}_{e['trial']}.mp4")
      out = []
      for t in range(frames.rgb.shape[0]):
        k = min(int(frames.primitive[t, env]), len(task.primitives) - 1)
        prompt = text_prompts.primitive_prompt(task.prompt, task.primitives[k])
        out.append(draw_frame(frames, t, env, prompt, scale))
      video.write_mp4(path, out, fps=self.fps)
      self.paths.append(path)
    self.left -= min(self.left, len(batch))


TRACE_FIELDS = ("primitive", "confidence", "success", "fingertips", "goal_fingertips",
                "expert_fingertips", "target_point")


class TraceSaver:
  """`on_frames` callback: the first `count` episodes' per-step servo record as npz (no images).

  Per control step: the primitive index, the affordance peak, success, the measured, servoed and
  expert fingertips and the task's action point (camera frame, m), and the controller's |h|, g,
  width (now, goal) and grip force (now, goal): what says where and why an episode stalled."""

  def __init__(self, folder: str, count: int):
    self.folder, self.left, self.paths = folder, count, []

  def __call__(self, batch, frames):
    if self.left <= 0:
      return
    os.makedirs(self.folder, exist_ok=True)
    for env in range(min(self.left, frames.primitive.shape[1], len(batch))):
      e = batch[env]
      path = os.path.join(self.folder, f"{e['split']}_{e['task']}_{e['trial']}.npz")
      record = {k: np.asarray(getattr(frames, k))[:, env] for k in TRACE_FIELDS}
      record |= {f"servo_{k}": np.asarray(getattr(frames.servo, k))[:, env]
                 for k in ("hand", "gripper", "width", "grip_force")}
      np.savez(path, episode=json.dumps(e), **record)
      self.paths.append(path)
    self.left -= min(self.left, len(batch))


def _both(*callbacks):
  def call(batch, frames):
    for c in callbacks:
      c(batch, frames)
  return call


# ---------------------------------------------------------------------------------------------
# Checkpoint -> rollouts.


def evaluate(config, params, out_dir: str, rollout_config, tasks="all", splits=("unseen",),
             trials: int = 10, num_envs: int = 20, seed: int = 0, videos: int = 0,
             encoder=None, rollout=None, extra=None, quiet: bool = False, use_forces=None,
             traces: int = 0):
  """Runs the closed-loop evaluation; returns (summary, records). `rollout` reuses a compiled one.

  videos, traces: how many episodes of each batch's first envs to save as mp4 and as npz traces
  (`TraceSaver`), counted over the whole plan."""
  import dataclasses  # pylint: disable=g-import-not-at-top
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  from envs import episodes as episodes_lib  # pylint: disable=g-import-not-at-top
  from envs import generate  # pylint: disable=g-import-not-at-top
  names = generate.parse_tasks(tasks) if isinstance(tasks, str) else list(tasks)
  if videos < 0 or traces < 0:
    raise ValueError(f"videos and traces must be >= 0, got {videos} and {traces}")
  if videos or traces:
    rollout_config = dataclasses.replace(rollout_config,
                                         video_envs=min(max(videos, traces), num_envs))
  if rollout is None:
    rollout, _ = episodes_lib.rollout_for(config, rollout_config, encoder)
  table = rollout.table
  plan = episodes_lib.plan_episodes(names, splits, trials)
  os.makedirs(out_dir, exist_ok=True)
  jsonl = os.path.join(out_dir, "episodes.jsonl")
  open(jsonl, "w").close()
  saver = VideoSaver(os.path.join(out_dir, "videos"), videos, rollout.env.config.ctrl_dt)
  tracer = TraceSaver(os.path.join(out_dir, "traces"), traces)
  on_frames = _both(saver, tracer) if (videos or traces) else None
  num_envs = min(num_envs, len(plan))
  steps = rollout_config.max_steps * -(-len(plan) // num_envs)
  with tqdm(total=steps, desc="rollout steps", disable=quiet, dynamic_ncols=True) as bar:
    records = episodes_lib.run_episodes(rollout, params, table.tokens, table.mask, plan, num_envs,
                                       seed, jsonl, extra, on_frames, bar, use_forces)
  summary = summarise(records)
  with open(os.path.join(out_dir, "summary.json"), "w") as f:
    json.dump({"summary": summary, "videos": saver.paths, "traces": tracer.paths,
               "use_forces": use_forces,
               "rollout_config": dataclasses.asdict(rollout_config)}, f, indent=2)
  return summary, records


def main(argv):
  del argv
  from absl import flags  # pylint: disable=g-import-not-at-top
  from envs import env as env_lib  # pylint: disable=g-import-not-at-top
  from envs import rollout as rollout_lib  # pylint: disable=g-import-not-at-top
  from fsjax import checkpoints, compile_cache  # pylint: disable=g-import-not-at-top
  f = flags.FLAGS
  compile_cache.enable()
  try:
    requested = f.config if f["config"].present else None
    config, params, _ = checkpoints.load_trained(f.workdir, requested, f.data_dir, f.which)
    encoder = (PrecomputedTextEncoder(f.prompt_embeddings, config.text)
               if f.prompt_embeddings else None)
    rc = rollout_lib.RolloutConfig(
        max_steps=max(1, int(round(f.max_seconds / env_lib.EnvConfig().ctrl_dt))), chunk_steps=f.chunk_steps,
        min_confidence=f.min_confidence, low_confidence=f.low_confidence, advance=f.advance,
        use_forces=not f.no_forces, max_regrasps=f.max_regrasps)
    splits = [s.strip() for s in f.split.split(",") if s.strip()]
    out = f.out or os.path.join(f.workdir, "closed_loop")
    start = time.time()
    summary, _ = evaluate(config, params, out, rc, f.tasks, splits,
                          f.trials or config.eval.rollouts_per_task,
                          f.num_envs or config.eval.num_envs, f.seed, f.videos, encoder,
                          traces=f.traces)
  except (ValueError, FileNotFoundError, KeyError) as e:
    print(f"evaluate_policy: error: {e}", file=sys.stderr)
    sys.exit(1)
  print(f"\nClosed-loop evaluation of {f.workdir} ({'no force goals' if f.no_forces else 'forces'},"
        f" advance={f.advance}, max_regrasps={f.max_regrasps}, {time.time() - start:.0f} s); "
        f"results in {out}:")
  print(format_summary(summary))


def _define_flags_and_run():
  from absl import app, flags  # pylint: disable=g-import-not-at-top
  from ml_collections import config_flags  # pylint: disable=g-import-not-at-top
  from fsjax import compile_cache  # pylint: disable=g-import-not-at-top
  compile_cache.define_flag()
  flags.DEFINE_string("workdir", None, "Training workdir holding checkpoints/.", required=True)
  config_flags.DEFINE_config_file("config", None, "Optional config the checkpoint must match.",
                                  lock_config=False)
  flags.DEFINE_string("which", "best", "Checkpoint: best or latest.")
  flags.DEFINE_string("data_dir", "", "Dataset (for its prompt vocabulary and image size); '' = "
                      "the checkpoint's.")
  flags.DEFINE_string("prompt_embeddings", "", "Precomputed text embeddings (.npz) instead of "
                      "running the text encoder.")
  flags.DEFINE_string("out", "", "Output folder; '' = <workdir>/closed_loop.")
  flags.DEFINE_integer("num_envs", 0, "Envs per vmapped batch (0 = config.eval.num_envs).")
  flags.DEFINE_integer("trials", 0, "Episodes per task and split (0 = config.eval.rollouts_per_task).")
  flags.DEFINE_string("tasks", "all", "'all' or comma-separated task names.")
  flags.DEFINE_string("split", "seen,unseen", "Instance splits: seen, unseen or both.")
  flags.DEFINE_bool("no_forces", False, "The controller ignores force goals (w/o forces).")
  flags.DEFINE_enum("advance", "state_machine", ["state_machine", "model_head"],
                    "How primitives advance.")
  flags.DEFINE_float("min_confidence", 0.0, "Affordance-peak confidence gate.")
  flags.DEFINE_enum("low_confidence", "hold", ["hold", "stop"],
                    "Below the gate: hold the last confident goal, or stop moving.")
  flags.DEFINE_integer("max_regrasps", 0, "Approaches restarted after a grasp closes on air, per "
                       "episode (envs/regrasp.py); 0 = the paper's state machine.", lower_bound=0)
  flags.DEFINE_float("max_seconds", 14.0, "Episode timeout, simulated seconds.")
  flags.DEFINE_integer("chunk_steps", 40, "Control steps per jitted scan call (progress bar).")
  flags.DEFINE_integer("videos", 2, "Episodes saved as mp4.")
  flags.DEFINE_integer("traces", 0, "Episodes whose per-step servo record is saved as npz "
                       "(traces/; the first envs of each batch).")
  flags.DEFINE_integer("seed", 0, "Seed of the initial conditions.")

  def parse(argv):
    try:
      return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, OSError, ImportError) as e:
      print(f"evaluate_policy: error: {str(e).splitlines()[0] if str(e) else repr(e)}",
            file=sys.stderr)
      sys.exit(2)

  app.run(main, flags_parser=parse)


if __name__ == "__main__":
  _define_flags_and_run()
