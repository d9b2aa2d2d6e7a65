"""Dataset aggregation (DAgger): the scripted expert labels the states a trained policy visits.

The offline metric sees only the expert's own states, and a policy that errs drifts off them
(experiments/RESULTS.md, "where the closed loop fails"). One round here:

1. `collect` rolls the policy out on training scenes and keeps the state every chunk of
   control steps starts from (`Rollout.run(on_chunk=...)`).
2. `Labeller` runs the expert from each kept state (its own controller history, the state's
   primitive) until that primitive's keyframe, exactly as `envs.generate` labels a start view:
   the keyframe's fingertips, applied force and grip force, in the kept state's camera frame.
   A state whose primitive the expert does not finish within `label_steps` gets no label, nor
   does a diverged or finished one, or one whose goal is out of view (the dataset's filter).
3. `aggregate` writes a new dataset: the base dataset's splits, with the labelled states added
   to its train split. Val and test stay as they were, so checkpoints are chosen and reported as
   before.

Both label through `envs.generate.start_view_example`; tests/test_generate.py checks that a reset
state's label is the generated dataset's own.
"""
from typing import Optional, Sequence

import jax
import jax.numpy as jp
import numpy as np
from flax import struct

from envs import controller as ctl
from envs import env as env_lib
from envs import expert as expert_lib
from envs import tasks as tasks_lib

KEY_PREFIX = "dagger"


@struct.dataclass
class Label:
  """The expert's keyframe from one state; world frame except where said."""
  valid: jax.Array            # () bool
  tips_world: jax.Array       # (2, 3)
  force_world: jax.Array      # (3,) applied force at the keyframe
  grip_force: jax.Array       # ()


class Labeller:
  """Jitted, vmapped expert runs from a batch of states to their primitive's keyframe."""

  def __init__(self, env: env_lib.StretchEnv, label_steps: int):
    if label_steps < 1:
      raise ValueError(f"label_steps must be >= 1, got {label_steps}")
    self.env, self.label_steps = env, int(label_steps)
    self.expert = expert_lib.Expert(env)
    num_primitives = jp.asarray(env.num_primitives)

    def label(state: env_lib.EnvState) -> Label:
      primitive = state.primitive_index
      start = state.replace(controller=ctl.ControllerState.init(self.expert.controller))
      _, rec = jax.lax.scan(lambda s, _: self.expert.step(s), start, None,
                            length=self.label_steps)
      done = rec.primitive_done & (rec.primitive_index == primitive)
      key = jp.argmax(done)
      valid = (done.any() & ~state.diverged
               & (primitive < num_primitives[state.task.task_id]))
      return Label(valid=valid, tips_world=rec.fingertips_world[key],
                   force_world=rec.camera_rot[key] @ rec.applied_force[key],
                   grip_force=rec.grip_force[key])

    self._label = jax.jit(jax.vmap(label))
    self._observe = jax.jit(jax.vmap(lambda s: (env.observe(s), env.camera.camera_pose(s.data))))

  def examples(self, states: env_lib.EnvState, episodes: Sequence[dict], step: int,
               seed: int) -> list:
    """(key, example dict) of every labelled state of a batch; episodes[i] describes env i
    (its task_id and episode_id), `step` is the control step the states were kept at."""
    from envs import generate  # pylint: disable=g-import-not-at-top
    label = jax.device_get(self._label(states))
    obs, (cam_pos, cam_rot) = jax.device_get(self._observe(states))
    primitive = np.asarray(jax.device_get(states.primitive_index))
    out = []
    for i, episode in enumerate(episodes):
      if not label.valid[i]:
        continue
      k = int(primitive[i])
      example = generate.start_view_example(
          self.env, episode["task_id"], k, obs.rgb[i], obs.depth[i], label.tips_world[i],
          label.force_world[i], label.grip_force[i], cam_pos[i], cam_rot[i], obs.fingertips[i],
          obs.applied_force[i], obs.grip_force[i], episode["episode_id"], seed)
      if example is not None:
        out.append((f"{KEY_PREFIX}_{episode['episode_id']}_{k}_{step}", example))
    return out


def training_plan(generate_config: dict, episodes: int) -> list:
  """The first `episodes` train-split scenes of a generated dataset, as a rollout plan (seen
  instances, the generator's episode ids and task assignment), so that the policy revisits the
  scenes it was trained on and never a val, test or closed-loop one."""
  from envs import generate  # pylint: disable=g-import-not-at-top
  available = int(generate_config["episodes"])
  if not 1 <= episodes <= available:
    raise ValueError(f"episodes must be in [1, {available}] (the dataset's train episodes), "
                     f"got {episodes}")
  task_ids = [tasks_lib.task_id(t) for t in generate.parse_tasks(generate_config["tasks"])]
  first = generate.FIRST_EPISODE_ID["train"]
  plan = []
  for n in range(episodes):
    t = task_ids[(first + n) % len(task_ids)]
    plan.append(dict(task=tasks_lib.TASKS[t].name, task_id=t, split="seen",
                     split_id=tasks_lib.split_id("seen"), trial=n, episode_id=first + n))
  return plan


def collect(rollout, labeller: Labeller, params, prompt_tokens, prompt_mask, plan: Sequence[dict],
            num_envs: int, seed: int, progress=None) -> list:
  """Rolls `plan` out in batches of `num_envs` and labels the state every chunk starts from."""
  examples = []
  for start in range(0, len(plan), num_envs):
    batch = list(plan[start:start + num_envs])
    padded = batch + [batch[-1]] * (num_envs - len(batch))
    rs = rollout.reset(env_lib.episode_rngs(seed, [e["episode_id"] for e in padded]),
                       jp.asarray([e["task_id"] for e in padded], jp.int32),
                       jp.asarray([e["split_id"] for e in padded], jp.int32))
    kept = []
    rollout.run(params, prompt_tokens, prompt_mask, rs, progress,
                on_chunk=lambda r: kept.append((int(r.step), r.env)))
    from tqdm import tqdm  # pylint: disable=g-import-not-at-top
    for step, states in tqdm(kept, desc="expert labels", disable=progress is None):
      examples += labeller.examples(states, batch, step, seed)  # not the padding's repeats
  return examples


def read_split(data_dir: str, split: str) -> list:
  """(key, example dict) of one split of a written dataset, in its stored order."""
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  source = tfds.builder_from_directory(data_dir).as_data_source(split=split)
  out = []
  for i in range(len(source)):
    example = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in source[i].items()}
    out.append((f"base_{i}", example))
  return out


def aggregate(base_dir: str, extra: Sequence, out_dir: str, info: Optional[dict] = None):
  """Writes base_dir's splits with `extra` examples added to train; returns the tfds folder.

  The metadata's `dagger_rounds` lists every round that built the dataset, this one last."""
  import json  # pylint: disable=g-import-not-at-top
  import os  # pylint: disable=g-import-not-at-top
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  from envs import generate  # pylint: disable=g-import-not-at-top
  from fsjax.data import writer  # pylint: disable=g-import-not-at-top
  builder = tfds.builder_from_directory(base_dir)
  with open(os.path.join(base_dir, "metadata.json")) as f:
    metadata = json.load(f)
  splits = {}
  for split in builder.info.splits:
    rows = read_split(base_dir, split)
    if split == "train":
      rows = rows + list(extra)
    splits[split] = lambda rows=rows: iter(rows)
  image_size = builder.info.features["rgb"].shape[:2]
  # A base that is itself aggregated keeps its rounds' records: round n+1 appends to them.
  rounds = list(metadata.get("dagger_rounds", []))
  rounds.append(dict(info or {}, round=len(rounds) + 1, base_dir=os.fspath(base_dir),
                     added_examples=len(extra)))
  metadata["dagger_rounds"] = rounds
  description = builder.info.description.split(" Plus DAgger round")[0]
  return writer.write_dataset(out_dir, generate.DATASET_NAME, splits, image_size=tuple(image_size),
                              description=f"{description} Plus DAgger round {len(rounds)}.",
                              metadata=metadata)
