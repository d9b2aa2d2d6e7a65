r"""Do EnvConfig's contact caps ever cull a contact? Expert episodes, with and without them.

  .venv/bin/python experiments/check_broad_phase.py --episodes_per_task=2 --chunks=4   # CPU, ~8 min

Runs the scripted expert on every task (seen and unseen instances alternating) twice from the
same seeds: with no cap (every candidate pair, every contact to the solver) and with the caps
(`--max_geom_pairs`, `--max_contact_points`, default EnvConfig's). From the uncapped run, sampled
after every control step, it prints the most box-box pairs in contact at once and the worst rank,
by MJX's bounding-sphere distance, of a pair in contact (the broad phase keeps every contact while
that rank stays below `max_geom_pairs`), and the most contacts touching at once (the solver gets
every one while that stays within `max_contact_points`). Then both runs' success and their
largest qpos difference (which grows over an episode from solver round-off, as any reordering of
the contact rows would). Rerun it after changing the scene's geoms.
"""
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from fsjax import _platform  # noqa: E402,F401  (XLA flags before jax)

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs import generate  # noqa: E402
from experiments import bench_common  # noqa: E402

_PER_TASK = flags.DEFINE_integer("episodes_per_task", 2, "episodes of each of the ten tasks")
_CHUNKS = flags.DEFINE_integer("chunks", 4, f"chunks of {generate.CHUNK_STEPS} control steps")
_MAX_PAIRS = flags.DEFINE_integer("max_geom_pairs", None, "the broad phase to check (default "
                                  "EnvConfig's)")
_MAX_POINTS = flags.DEFINE_integer("max_contact_points", None, "the solver's contacts to check "
                                   "(default EnvConfig's)")
_SEED = flags.DEFINE_integer("seed", 7, "episode seed")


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
  caps = bench_common.contact_caps(_MAX_PAIRS, _MAX_POINTS)
  for name, value in caps.items():
    if value < 1:
      raise app.UsageError(f"--{name} must be a cap >= 1 to compare with no cap, got {value}")
  pairs_cap, points_cap = caps["max_geom_pairs"], caps["max_contact_points"]
  ids, task_ids, split_ids = bench_common.expert_batch(_PER_TASK.value)
  n = len(ids)
  runs = []
  for run_caps in ({name: -1 for name in caps}, caps):
    start = time.perf_counter()
    runs.append(bench_common.record_expert_episodes(run_caps, _SEED.value, ids, task_ids, split_ids,
                                                    _CHUNKS.value))
    print(f"{run_caps}: {time.perf_counter() - start:.0f} s with compiles", flush=True)
  env, full_state, dist, geom, xpos, full_qpos = runs[0]
  _, capped_state, _, _, _, capped_qpos = runs[1]
  num_pairs, touching, ranks = box_box_ranks(env.mj_model, dist, geom, xpos)
  steps = dist.shape[1]
  print(f"\n{n} episodes x {steps} control steps, {num_pairs} box-box candidate pairs, "
        f"broad phase {pairs_cap}")
  print(f"most box-box pairs in contact at once: {touching.max()}")
  worst = int(ranks.max()) if ranks.size else -1
  print(f"worst rank of a pair in contact (0 = nearest): {worst}  "
        f"({'every contact kept' if worst < pairs_cap else 'THE CAP CULLED A CONTACT'})")
  most = int((dist < 0).sum(-1).max())
  print(f"contacts touching at once, most: {most} of {dist.shape[-1]}, cap {points_cap}  "
        f"({'every contact solved' if most <= points_cap else 'THE CAP DROPPED A CONTACT'})")
  success = lambda state: np.asarray(env.success(state))
  print(f"success: no cap {success(full_state).sum()}/{n}, capped "
        f"{success(capped_state).sum()}/{n}, same episodes: "
        f"{bool((success(full_state) == success(capped_state)).all())}")
  gap = np.abs(capped_qpos - full_qpos).max(axis=(0, 2))
  print("largest qpos difference (m or rad) after control step: " + ", ".join(
      f"{t}: {gap[t - 1]:.1e}" for t in sorted({1, 10, 40, 80, steps}) if t <= steps))


if __name__ == "__main__":
  app.run(main)
