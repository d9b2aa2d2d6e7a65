r"""Does `EnvConfig.max_geom_pairs` ever cull a pair in contact? Expert episodes, both ways.

  .venv/bin/python experiments/check_broad_phase.py --episodes_per_task=2 --chunks=4   # CPU, ~8 min

Runs the scripted expert on every task (seen and unseen instances alternating) twice from the
same seeds: with every candidate pair (`max_geom_pairs=-1`) and with the cap (`--max_geom_pairs`,
default EnvConfig's). From the uncapped run, sampled after every control step, it prints the most
box-box pairs in contact at once and the worst rank, by MJX's bounding-sphere distance, of a pair
in contact: the cap keeps every contact while that rank stays below it. Then both runs' success
and their largest qpos difference (which grows over an episode from solver round-off, as any
reordering of the contact rows would). Rerun it after changing the scene's geoms.
"""
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from fsjax import _platform  # noqa: E402,F401  (XLA flags before jax)

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs import env as env_lib  # noqa: E402
from envs import expert as expert_lib  # noqa: E402
from envs import generate  # noqa: E402
from envs import tasks  # noqa: E402

_PER_TASK = flags.DEFINE_integer("episodes_per_task", 2, "episodes of each of the ten tasks")
_CHUNKS = flags.DEFINE_integer("chunks", 4, f"chunks of {generate.CHUNK_STEPS} control steps")
_MAX_PAIRS = flags.DEFINE_integer("max_geom_pairs", None, "the cap to check (default EnvConfig's)")
_SEED = flags.DEFINE_integer("seed", 7, "episode seed")


def run_expert(max_geom_pairs: int, rngs, task_ids, split_ids, chunks: int):
  """(env, final state, per-step contact dist, contact geoms, geom_xpos, qpos) as numpy."""
  env = env_lib.StretchEnv(env_lib.EnvConfig(image_height=16, image_width=16,
                                             max_geom_pairs=max_geom_pairs))
  expert = expert_lib.Expert(env)

  def chunk(state):
    def body(s, _):
      s, _ = expert.step(s)
      contact = s.data._impl.contact  # pylint: disable=protected-access
      return s, (contact.dist, contact.geom, s.data.geom_xpos, s.data.qpos)
    return jax.lax.scan(body, state, None, length=generate.CHUNK_STEPS)

  chunk = jax.jit(jax.vmap(chunk))
  state = jax.jit(jax.vmap(env.reset))(rngs, task_ids, split_ids)
  records = []
  for _ in range(chunks):
    state, record = chunk(state)
    records.append(jax.device_get(record))
  stacked = [np.concatenate([r[i] for r in records], axis=1) for i in range(4)]
  return env, jax.device_get(state), *stacked


def box_box_ranks(mj_model, dist, geom, xpos):
  """(pairs in contact per env and step, rank of each pair in contact by sphere distance)."""
  box = mujoco.mjtGeom.mjGEOM_BOX
  slots = geom[0, 0]  # the slots' geom pairs are static
  is_box_box = (mj_model.geom_type[slots[:, 0]] == box) & (mj_model.geom_type[slots[:, 1]] == box)
  pairs = np.array(sorted({tuple(p) for p in slots[is_box_box].tolist()}))
  rbound = mj_model.geom_rbound  # as MJX's broad phase: the model's, not the instance's
  sphere = (np.linalg.norm(xpos[:, :, pairs[:, 0]] - xpos[:, :, pairs[:, 1]], axis=-1)
            - rbound[pairs[:, 0]] - rbound[pairs[:, 1]])
  rank = np.argsort(np.argsort(sphere, axis=-1), axis=-1)
  touching = np.stack([(dist[..., (slots[:, 0] == a) & (slots[:, 1] == b)] < 0).any(-1)
                       for a, b in pairs], axis=-1)
  return len(pairs), touching.sum(-1), rank[touching]


def main(argv):
  del argv
  cap = env_lib.EnvConfig().max_geom_pairs if _MAX_PAIRS.value is None else _MAX_PAIRS.value
  if cap < 1:
    raise app.UsageError(f"--max_geom_pairs must be a cap >= 1 to compare with every pair, "
                         f"got {cap}")
  n = tasks.NUM_TASKS * _PER_TASK.value
  ids = jp.arange(n)
  rngs = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(_SEED.value), i))(ids)
  task_ids, split_ids = ids % tasks.NUM_TASKS, (ids // tasks.NUM_TASKS) % 2
  runs = {}
  for k in (-1, cap):
    start = time.perf_counter()
    runs[k] = run_expert(k, rngs, task_ids, split_ids, _CHUNKS.value)
    print(f"max_geom_pairs={k}: {time.perf_counter() - start:.0f} s with compiles", flush=True)
  env, full_state, dist, geom, xpos, full_qpos = runs[-1]
  _, capped_state, _, _, _, capped_qpos = runs[cap]
  num_pairs, touching, ranks = box_box_ranks(env.mj_model, dist, geom, xpos)
  steps = dist.shape[1]
  print(f"\n{n} episodes x {steps} control steps, {num_pairs} box-box candidate pairs, cap {cap}")
  print(f"most box-box pairs in contact at once: {touching.max()}")
  worst = int(ranks.max()) if ranks.size else -1
  print(f"worst rank of a pair in contact (0 = nearest): {worst}  "
        f"({'every contact kept' if worst < cap else 'THE CAP CULLED A CONTACT'})")
  print(f"contacts in contact at once, most: {(dist < 0).sum(-1).max()} of {dist.shape[-1]}")
  success = lambda state: np.asarray(env.success(state))
  print(f"success: every pair {success(full_state).sum()}/{n}, capped "
        f"{success(capped_state).sum()}/{n}, same episodes: "
        f"{bool((success(full_state) == success(capped_state)).all())}")
  gap = np.abs(capped_qpos - full_qpos).max(axis=(0, 2))
  print("largest qpos difference (m or rad) after control step: " + ", ".join(
      f"{t}: {gap[t - 1]:.1e}" for t in (1, 10, 40, 80, steps) if t <= steps))


if __name__ == "__main__":
  app.run(main)
