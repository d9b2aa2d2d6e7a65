"""Simulated ForceSight dataset: batched expert episodes written in the fsjax schema (tfds).

  python -m envs.generate --out=DIR --episodes=N --tasks=all --image_size=S --seed=K [--views=V]

Each episode is a vmapped expert rollout (envs/expert.py). Its primitives' keyframes are the goals;
as in the original's multi-view folders (REFERENCE §5) every goal keyframe is paired with several
start views, frames of the arm on its way to that keyframe from a randomised (often off-nominal)
start pose, and the goal (fingertips, applied force) is expressed in each view's camera frame.
Frames are re-rendered from their recorded joint positions, so a rollout keeps no images.
Splits: `train` and `val` use seen object instances (`val` other episodes than `train`'s, for
choosing checkpoints), `test` unseen ones, so that the held-out numbers are not the ones a
checkpoint was chosen on. Examples whose goal falls outside the view are dropped (the original's filter).
Output is deterministic given --seed.
"""
import dataclasses
import os
import pathlib
import sys

import numpy as np
from absl import app
from absl import flags
from absl import logging

from fsjax import _platform  # noqa: F401  (XLA flags before jax)
from fsjax import compile_cache

DATASET_NAME = "forcesight_sim"
CHUNK_STEPS = 40  # control steps per jitted call of the expert (2.4 s of simulated time)


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
  episodes: int = 30            # train episodes
  test_episodes: int = 10       # -1: max(1, episodes // 4)
  val_episodes: int = 10        # -1: as many as test; 0: no val split
  tasks: str = "all"
  image_size: int = 64
  seed: int = 0
  views: int = 6                # start views per goal keyframe (more examples, render cost only)
  batch: int = 10               # envs per vmapped rollout
  seconds: float = 9.6          # episode length, 4 chunks (the slowest tasks may end early)
  lighting_jitter: float = 0.0  # per-episode light (EnvConfig.lighting_jitter); 0: one light


# Each split's episode ids start here (an id names its initial conditions, env.episode_rngs), up
# to 10M episodes each. The closed loop's scenes are ids 20M-22M (envs.episodes.EPISODE_ID_BASE),
# so no rollout starts from a scene of the dataset.
FIRST_EPISODE_ID = {"train": 0, "test": 10_000_000, "val": 30_000_000}
SPLIT_ID_SPAN = 10_000_000

# The default small CPU dataset used by `python train.py` (about 4 minutes on 2 cores).
DEFAULT = GenerateConfig()
DEFAULT_CACHE = pathlib.Path(os.environ.get("FSJAX_CACHE", "~/.cache/fsjax")).expanduser()


def parse_tasks(spec: str) -> list[str]:
  from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  names = list(tasks_lib.TASK_NAMES) if spec == "all" else [
      t.strip() for t in spec.split(",") if t.strip()]
  unknown = [t for t in names if t not in tasks_lib.TASK_NAMES]
  if unknown or not names:
    raise ValueError(f"unknown task(s) {unknown or spec!r}; use 'all' or a comma-separated "
                     f"subset of: {', '.join(tasks_lib.TASK_NAMES)}")
  return names


def check_config(config: GenerateConfig) -> None:
  if not isinstance(config.image_size, int) or not 16 <= config.image_size <= 640:
    raise ValueError(f"image_size must be an int in [16, 640], got {config.image_size!r}")
  for name in ("episodes", "views", "batch"):
    if getattr(config, name) < 1:
      raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
  for name in ("episodes", "test_episodes", "val_episodes"):
    if getattr(config, name) >= SPLIT_ID_SPAN:
      raise ValueError(f"{name} must be under {SPLIT_ID_SPAN:,} (each split's episode ids), got "
                       f"{getattr(config, name)}")
  for name in ("test_episodes", "val_episodes"):
    if getattr(config, name) < -1:
      raise ValueError(f"{name} must be >= -1 (-1: the default count), got "
                       f"{getattr(config, name)}")
  parse_tasks(config.tasks)
  from envs import camera  # pylint: disable=g-import-not-at-top
  camera.check_lighting_jitter(config.lighting_jitter, "lighting_jitter")


class Generator:
  """Runs expert episodes in batches and turns their records into dataset examples."""

  def __init__(self, config: GenerateConfig):
    import jax  # pylint: disable=g-import-not-at-top
    import jax.numpy as jp  # pylint: disable=g-import-not-at-top
    from mujoco import mjx  # pylint: disable=g-import-not-at-top
    from envs import env as env_lib  # pylint: disable=g-import-not-at-top
    from envs import expert as expert_lib  # pylint: disable=g-import-not-at-top
    from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
    check_config(config)
    self.config, self.tasks_lib = config, tasks_lib
    self.task_ids = [tasks_lib.task_id(t) for t in parse_tasks(config.tasks)]
    s = config.image_size
    self.env = env_lib.StretchEnv(env_lib.EnvConfig(image_height=s, image_width=s,
                                                    lighting_jitter=config.lighting_jitter))
    self.expert = expert_lib.Expert(self.env)
    self.num_steps = expert_lib.episode_steps(self.env.config, config.seconds)
    env, expert, steps = self.env, self.expert, self.num_steps

    # Episodes run in chunks of control steps, so a batch stops once every episode in it has
    # finished its primitives (or diverged): most tasks end long before the slowest one.
    self.chunk = min(CHUNK_STEPS, steps)
    self._reset = jax.jit(jax.vmap(env.reset))
    self._chunk = jax.jit(jax.vmap(
        lambda state: jax.lax.scan(lambda s, _: expert.step(s), state, None, length=self.chunk)))

    def render(task_params, mocap_pos, mocap_quat, qpos):
      model = env.instance_model(task_params)
      data = env._data0.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)  # pylint: disable=protected-access
      data = mjx.camlight(model, mjx.kinematics(model, data))
      return env.camera.render(model, data, task_params.lighting)
    self._render = jax.jit(jax.vmap(render))
    self._jax, self._jp, self._episode_rngs = jax, jp, env_lib.episode_rngs

  def start_states(self, split_id: int, episode_ids):
    """(task ids, reset states) of episodes `episode_ids` of a split, as generation starts them:
    a batch of `config.batch` ids runs the compiled reset program."""
    ids = np.asarray(episode_ids)
    task_ids = np.array([self.task_ids[i % len(self.task_ids)] for i in ids], np.int32)
    state = self._reset(self._episode_rngs(self.config.seed, ids), self._jp.asarray(task_ids),
                        self._jp.full(len(ids), split_id, self._jp.int32))
    return task_ids, state

  def _episodes(self, split_id: int, count: int, offset: int):
    """Yields (episode_id, task_id, final state, records) as numpy, in batches."""
    jax, c = self._jax, self.config
    for start in range(0, count, c.batch):
      ids = np.arange(start, min(start + c.batch, count)) + offset
      pad = c.batch - len(ids)  # keep one compiled shape
      run_ids = np.concatenate([ids, np.repeat(ids[-1:], pad)])
      task_ids, state = self.start_states(split_id, run_ids)
      chunks = []
      for _ in range(-(-self.num_steps // self.chunk)):
        state, records = self._chunk(state)
        chunks.append(jax.device_get(records))
        if not bool(jax.device_get(self.expert.active(state).any())):
          break
      final = jax.device_get(state)
      records = jax.tree_util.tree_map(lambda *x: np.concatenate(x, axis=1), *chunks)
      for b, episode_id in enumerate(ids):
        one = lambda x, b=b: x[b]
        yield int(episode_id), int(task_ids[b]), jax.tree_util.tree_map(one, final), \
            jax.tree_util.tree_map(one, records)

  def _pairs(self, records, rng):
    """(view frame, keyframe, primitive index) triples of one episode."""
    done = np.flatnonzero(records.primitive_done)
    pairs, start = [], 0
    for key in done:
      k = int(records.primitive_index[key])
      frames = np.arange(start, key + 1)
      chosen = [frames[0]] + list(rng.choice(frames[1:], min(self.config.views - 1,
                                                             len(frames) - 1), replace=False))
      pairs += [(int(t), int(key), k) for t in sorted(chosen)]
      start = key + 1
    return pairs

  def examples(self, split_id: int, count: int, offset: int, progress=None):
    """All examples of one split as (key, example dict)."""
    c = self.config
    out = []
    for episode_id, task_id, final, rec in self._episodes(split_id, count, offset):
      if progress is not None:
        progress.update(1)
      if final.diverged:
        continue
      rng = np.random.default_rng([c.seed, episode_id])
      pairs = self._pairs(rec, rng)
      if not pairs:
        continue
      frames = np.array([t for t, _, _ in pairs])
      # One render shape for every episode (views x the longest primitive sequence), so the
      # renderer compiles once instead of once per distinct number of frames.
      n = c.views * self.tasks_lib.MAX_PRIMITIVES
      frames = np.concatenate([frames, np.repeat(frames[-1:], n - len(frames))])
      tile = lambda x: np.broadcast_to(x, (n,) + np.shape(x))
      params = self._jax.tree_util.tree_map(tile, final.task)
      rgb, depth = self._jax.device_get(self._render(
          params, tile(final.data.mocap_pos), tile(final.data.mocap_quat), rec.qpos[frames]))
      for i, (t, key, k) in enumerate(pairs):
        pos, rot = rec.camera_pos[t], rec.camera_rot[t]
        example = start_view_example(
            self.env, task_id, k, rgb[i], depth[i], rec.fingertips_world[key],
            rec.camera_rot[key] @ rec.applied_force[key], rec.grip_force[key], pos, rot,
            (rec.fingertips_world[t] - pos) @ rot, rec.applied_force[t], rec.grip_force[t],
            episode_id, c.seed)
        if example is not None:
          out.append((f"{episode_id}_{k}_{t}", example))
    return out


def start_view_example(env, task_id: int, primitive: int, rgb, depth, key_tips_world,
                       key_force_world, key_grip_force, camera_pos, camera_rot, fingertips,
                       applied_force, grip_force, episode_id: int, seed: int):
  """One example: a keyframe (fingertips and applied force in the world, grip force) as the goal
  of a start view (its image, camera pose and camera-frame readings). None when the goal is out
  of view, the original's filter. envs.generate and envs.dagger both label with this."""
  from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  from fsjax import text_prompts  # pylint: disable=g-import-not-at-top
  goal_tips = (key_tips_world - camera_pos) @ camera_rot
  if np.any(goal_tips[:, 2] <= 0.01) or not _inside(goal_tips.mean(0), env, rgb.shape[:2]):
    return None
  task = tasks_lib.TASKS[task_id]
  return {
      "rgb": rgb, "depth": depth,
      "prompt": text_prompts.primitive_prompt(task.prompt, task.primitives[primitive]),
      "task": task.prompt,
      "primitive": task.primitives[primitive], "primitive_index": np.int32(primitive),
      "goal_fingertips": goal_tips.astype(np.float32),
      "goal_applied_force": (key_force_world @ camera_rot).astype(np.float32),
      "goal_grip_force": np.float32(key_grip_force),
      "fingertips": np.asarray(fingertips).astype(np.float32),
      "applied_force": np.asarray(applied_force).astype(np.float32),
      "grip_force": np.float32(grip_force),
      "intrinsics": np.asarray(env.camera.intrinsics, np.float32),
      "episode_id": np.int64(episode_id),
      "scene_seed": np.int64(seed * 1_000_003 + episode_id)}


def _inside(point, env, image_hw) -> bool:
  fx, fy, cx, cy = env.camera.intrinsics
  u, v = fx * point[0] / point[2] + cx, fy * point[1] / point[2] + cy
  h, w = image_hw
  return bool(0 <= u < w and 0 <= v < h)


def generate(out_dir, config: GenerateConfig = DEFAULT, overwrite: bool = False,
             generator: "Generator | None" = None):
  """Generates and writes the dataset; returns the tfds folder (`<out>/<name>/<version>`).

  `generator` (built for `config`) reuses already compiled rollouts.
  """
  import tqdm  # pylint: disable=g-import-not-at-top
  from fsjax.data import writer  # pylint: disable=g-import-not-at-top
  gen = generator or Generator(config)
  test = config.test_episodes if config.test_episodes >= 0 else max(1, config.episodes // 4)
  val = config.val_episodes if config.val_episodes >= 0 else test
  # (split, seen 0 / unseen 1 instances, episodes, first episode id): disjoint episode ids.
  plan = [("train", 0, config.episodes, FIRST_EPISODE_ID["train"]),
          ("val", 0, val, FIRST_EPISODE_ID["val"]), ("test", 1, test, FIRST_EPISODE_ID["test"])]
  plan = [p for p in plan if p[0] != "val" or p[2] > 0]  # val_episodes=0: no val split
  splits = {}
  with tqdm.tqdm(total=sum(p[2] for p in plan), desc="expert episodes", unit="ep") as bar:
    for split, split_id, count, offset in plan:
      splits[split] = gen.examples(split_id, count, offset, bar)
  for split, examples in splits.items():
    if not examples:
      raise RuntimeError(f"no example for the '{split}' split: no expert episode completed a "
                         f"primitive with its goal in view; nothing was written. Use more "
                         f"--episodes (or a longer GenerateConfig.seconds)")
  return writer.write_dataset(
      out_dir, DATASET_NAME, {name: (lambda e=e: iter(e)) for name, e in splits.items()},
      image_size=config.image_size,
      description="Simulated Stretch 3 ForceSight demonstrations (scripted expert, MJX).",
      metadata={"generate_config": dataclasses.asdict(config)}, overwrite=overwrite)


def _local_module_file(root: pathlib.Path, dotted: str):
  """The file of module `dotted` under `root` (a module or a package's __init__), or None."""
  base = root.joinpath(*dotted.split("."))
  for candidate in (base.with_suffix(".py"), base / "__init__.py"):
    if candidate.is_file():
      return candidate
  return None


def generation_sources() -> list[pathlib.Path]:
  """The project's source files that generation can run: envs/generate.py and, transitively,
  every `envs` or `fsjax` module it imports (function-level imports included), read statically.

  Modules that only consume the data (rollout, episodes, dagger, video) are not among them, so an
  edit to those keeps the cached default dataset.
  """
  import ast  # pylint: disable=g-import-not-at-top
  root = pathlib.Path(__file__).resolve().parent.parent
  local = ("envs", "fsjax")
  pending, seen = [pathlib.Path(__file__).resolve()], set()
  while pending:
    source = pending.pop()
    if source in seen:
      continue
    seen.add(source)
    for node in ast.walk(ast.parse(source.read_text(), str(source))):
      if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
      elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
        # `from envs import camera` names module envs.camera; `from envs.x import y`, envs.x.
        names = [f"{node.module}.{alias.name}" for alias in node.names] + [node.module]
      else:
        continue
      for name in names:
        if name.split(".")[0] in local:
          found = _local_module_file(root, name)
          if found is not None:
            pending.append(found)
  return sorted(seen)


def sim_fingerprint() -> str:
  """Hash of everything that decides what the generator writes (its sources, assets, defaults).

  The default dataset's cache folder carries it, so a changed expert, scene or task regenerates
  the data instead of silently reusing a stale copy.
  """
  import hashlib  # pylint: disable=g-import-not-at-top
  root = pathlib.Path(__file__).resolve().parent.parent
  digest = hashlib.sha256(repr(dataclasses.asdict(DEFAULT)).encode())
  for source in generation_sources() + sorted((root / "envs" / "assets").glob("*.xml")):
    digest.update(str(source.relative_to(root)).encode() + source.read_bytes())
  return digest.hexdigest()[:12]


def ensure_default_dataset(path=None) -> pathlib.Path:
  """The default small dataset, generated once under `path` (default ~/.cache/fsjax).

  Without `path` it lives in a folder named after `sim_fingerprint()`.
  """
  root = (pathlib.Path(path).expanduser() if path
          else DEFAULT_CACHE / "datasets" / f"default-{sim_fingerprint()}")
  found = sorted((root / DATASET_NAME).glob("*/dataset_info.json"))
  if found:
    return found[-1].parent
  logging.info("Generating the default simulated dataset under %s (once)", root)
  return pathlib.Path(str(generate(root, DEFAULT)))


def _define_flags():
  """Flags exist only when run as a script (other entry points import this module)."""
  compile_cache.define_flag()
  flags.DEFINE_string("out", None, "Output folder (the dataset lands in <out>/forcesight_sim/<v>).")
  flags.DEFINE_integer("episodes", DEFAULT.episodes, "Train episodes (test: a quarter).")
  flags.DEFINE_integer("test_episodes", -1, "Test episodes (-1: a quarter of --episodes).")
  flags.DEFINE_integer("val_episodes", -1, "Validation episodes, seen instances (-1: as many as "
                       "test; 0: no val split).")
  flags.DEFINE_string("tasks", "all", "'all' or comma-separated task names.")
  flags.DEFINE_integer("image_size", DEFAULT.image_size, "Square render size in pixels.")
  flags.DEFINE_integer("seed", 0, "Seed; the output is deterministic given it.")
  flags.DEFINE_integer("views", DEFAULT.views, "Start views per goal keyframe.")
  flags.DEFINE_integer("batch", DEFAULT.batch, "Episodes per vmapped batch.")
  flags.DEFINE_float("lighting_jitter", DEFAULT.lighting_jitter, "Per-episode lighting variation "
                     "in [0, 1): brightness, ambient share and tint (0: one light).")
  flags.DEFINE_bool("overwrite", False, "Replace an existing dataset of the same version.")


def main(argv):
  del argv
  FLAGS = flags.FLAGS
  compile_cache.enable()
  if not FLAGS.out:
    sys.exit("--out is required")
  config = GenerateConfig(episodes=FLAGS.episodes, test_episodes=FLAGS.test_episodes,
                          val_episodes=FLAGS.val_episodes,
                          tasks=FLAGS.tasks, image_size=FLAGS.image_size, seed=FLAGS.seed,
                          views=FLAGS.views, batch=FLAGS.batch,
                          lighting_jitter=FLAGS.lighting_jitter)
  try:
    check_config(config)
  except ValueError as e:
    sys.exit(f"error: {e}")
  print(generate(FLAGS.out, config, FLAGS.overwrite))


if __name__ == "__main__":
  _define_flags()
  app.run(main)
