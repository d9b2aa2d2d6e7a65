r"""Does the expert succeed on MuJoCo C, the reference engine, as on MJX-JAX? Per-task successes.

  .venv/bin/python experiments/check_engines.py                       # jax and c; CPU, ~2 min
  .venv/bin/python experiments/check_engines.py --engines=jax,c,warp  # + MuJoCo Warp, ~4 min

Runs the scripted expert on every task (seen and unseen instances alternating), from the same
seeds, on each engine: `jax` (MJX-JAX, the default), `warp` (MuJoCo Warp through MJX) and `c`
(MuJoCo's C engine on the host, envs/mujoco_c.py). Prints the successes per task and engine, the
episodes that differ from the first engine, and those that diverged. MJX approximates C: it caps
the contacts it computes and solves (EnvConfig.max_geom_pairs, max_contact_points), and runs
every solver iteration of a batch. A task that succeeds on MJX but not on C depends on those
approximations, so the same seeds on C are the check of a scene or expert change.
"""
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from fsjax import _platform  # noqa: E402,F401  (XLA flags before jax)

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import numpy as np  # noqa: E402

from envs import expert as expert_lib  # noqa: E402
from envs import mujoco_c  # noqa: E402
from envs import tasks  # noqa: E402
from experiments import bench_common  # noqa: E402
from fsjax import compile_cache  # noqa: E402

ENGINES = mujoco_c.ENGINES
_ENGINES = flags.DEFINE_list("engines", ["jax", "c"], f"engines to compare, of {ENGINES}")
compile_cache.define_flag()
_PER_TASK = flags.DEFINE_integer("episodes_per_task", 2, "episodes of each of the ten tasks")
_STEPS = flags.DEFINE_integer("steps", 160, "control steps per episode")
_SEED = flags.DEFINE_integer("seed", 7, "episode seed")


def expert_episodes(engine: str, seed: int, episodes_per_task: int, steps: int):
  """(task ids, successes, diverged) of the expert's episodes on `engine`, as numpy."""
  ids, task_ids, split_ids = bench_common.expert_batch(episodes_per_task)
  n = len(ids)
  # 16 px renders: the expert reads the state, not the image.
  env = mujoco_c.engine_env(engine, n, image_height=16, image_width=16)
  runner = expert_lib.EpisodeRunner(env=env, seconds=steps * env.config.ctrl_dt)
  result = runner.run(seed, task_ids, split_ids, ids)
  return task_ids, np.asarray(result.success), np.asarray(result.diverged)


def main(argv):
  del argv
  compile_cache.enable()
  engines = _ENGINES.value
  unknown = [e for e in engines if e not in ENGINES]
  if unknown or not engines:
    raise app.UsageError(f"--engines: want some of {ENGINES}, got {engines}")
  results = {}
  for engine in engines:
    start = time.perf_counter()
    results[engine] = expert_episodes(engine, _SEED.value, _PER_TASK.value, _STEPS.value)
    task_ids, success, diverged = results[engine]
    print(f"{engine}: {success.sum()}/{len(success)} succeed, {diverged.sum()} diverged "
          f"({time.perf_counter() - start:.0f} s with compiles)", flush=True)
  print("\n| task | " + " | ".join(engines) + " |")
  print("|---|" + "---:|" * len(engines))
  for t, name in enumerate(tasks.TASK_NAMES):
    cells = [f"{results[e][1][task_ids == t].sum()}/{(task_ids == t).sum()}" for e in engines]
    print(f"| {name} | " + " | ".join(cells) + " |")
  first = engines[0]
  for engine in engines[1:]:
    differ = np.flatnonzero(results[engine][1] != results[first][1]).tolist()
    print(f"{engine} against {first}: episodes that differ {differ}, diverged on {engine} "
          f"{np.flatnonzero(results[engine][2]).tolist()}")


if __name__ == "__main__":
  app.run(main)
