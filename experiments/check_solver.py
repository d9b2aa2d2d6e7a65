r"""Do fewer solver iterations change what the expert achieves? Expert episodes at two solver caps.

  .venv/bin/python experiments/check_solver.py --solver=6:2 --episodes_per_task=2 --chunks=4   # CPU, ~8 min
  .venv/bin/python experiments/check_solver.py --solver=6:6 --impl=warp   # MuJoCo Warp (warp-lang)

Runs the scripted expert on every task (seen and unseen instances alternating) from the same seeds
twice: with EnvConfig's solver (`solver_iterations`, `ls_iterations`, default 6:6) and with
`--solver` (iterations:ls_iterations). Prints each run's successes, whether the same episodes
succeed, the largest qpos difference after chosen control steps (it grows over an episode from any
change in the solve, as round-off does: compare with experiments/check_broad_phase.py's), and the
largest joint speed, which flags a solve that no longer converges. bench_physics.py measures what
the caps cost on a GPU. `--impl=warp` runs the second setting on MuJoCo Warp
(`EnvConfig.physics_impl`), the first staying MJX-JAX's default: a different engine, so the qpos
differences are a drift, and the successes are what to compare.
"""
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from fsjax import _platform  # noqa: E402,F401  (XLA flags before jax)

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import numpy as np  # noqa: E402

from envs import env as env_lib  # noqa: E402
from envs import generate  # noqa: E402
from experiments import bench_common  # noqa: E402

_SOLVER = flags.DEFINE_string("solver", "6:2", "iterations:ls_iterations to check")
_PER_TASK = flags.DEFINE_integer("episodes_per_task", 2, "episodes of each of the ten tasks")
_CHUNKS = flags.DEFINE_integer("chunks", 4, f"chunks of {generate.CHUNK_STEPS} control steps")
_SEED = flags.DEFINE_integer("seed", 7, "episode seed")
_IMPL = flags.DEFINE_enum("impl", "jax", list(env_lib.PHYSICS_IMPLS),
                          "physics engine of the --solver run")


def main(argv):
  del argv
  try:
    (iterations, ls_iterations), = bench_common.parse_solvers([_SOLVER.value])
  except ValueError as e:
    raise app.UsageError(f"--solver: {e}") from e
  default = env_lib.EnvConfig()
  checked = dict(solver_iterations=iterations, ls_iterations=ls_iterations,
                 physics_impl=_IMPL.value)
  settings = {"default": dict(solver_iterations=default.solver_iterations,
                              ls_iterations=default.ls_iterations),
              f"{_IMPL.value} {_SOLVER.value}": checked}
  ids, task_ids, split_ids = bench_common.expert_batch(_PER_TASK.value)
  n = len(ids)
  runs = {}
  for name, solver in settings.items():
    start = time.perf_counter()
    env, state, _, _, _, qpos = bench_common.record_expert_episodes(
        solver, _SEED.value, ids, task_ids, split_ids, _CHUNKS.value)
    runs[name] = (np.asarray(env.success(state)), qpos, np.abs(np.asarray(state.data.qvel)).max())
    print(f"{name} {solver}: {time.perf_counter() - start:.0f} s with compiles, successes "
          f"{runs[name][0].sum()}/{n}, largest |qvel| at the end {runs[name][2]:.1f}", flush=True)
  (base_success, base_qpos, _), (success, qpos, _) = runs.values()
  print(f"same episodes succeed: {bool((base_success == success).all())} "
        f"(differ: {np.flatnonzero(base_success != success).tolist()})")
  steps = qpos.shape[1]
  gap = np.abs(qpos - base_qpos).max(axis=(0, 2))
  print("largest qpos difference (m or rad) after control step: " + ", ".join(
      f"{t}: {gap[t - 1]:.1e}" for t in sorted({1, 10, 40, 80, steps}) if t <= steps))


if __name__ == "__main__":
  app.run(main)
