"""Oracle check of the simulator: expert goals through the servo controller, with and without forces.

The privileged expert (envs/expert.py) produces every primitive's visual-force goal from the true
scene state, and the same controller the learned model uses executes it. Run once with the force
goals and once with them ignored (`use_forces=False`, the paper's "w/o forces"), from the same
seeds, and print the per-task success rate with 95% Wilson intervals. Forces should matter on the
contact-critical tasks (paperclip, keys, hand, drawer, switch) and barely elsewhere.

  python -m experiments.oracle --quick          # 2 episodes per task, a couple of minutes on CPU
  python -m experiments.oracle --episodes=20 --split=test
"""
import sys
import time

from absl import app
from absl import flags

from fsjax import _platform  # noqa: F401  (XLA flags before jax)

FLAGS = flags.FLAGS
flags.DEFINE_integer("episodes", 10, "Episodes per task.")
flags.DEFINE_string("tasks", "all", "Comma-separated task names or 'all'.")
flags.DEFINE_enum("split", "test", ["train", "test"], "Seen (train) or unseen (test) instances.")
flags.DEFINE_integer("seed", 0, "Seed shared by both arms of the comparison.")
flags.DEFINE_integer("batch", 0, "Envs per vmapped batch (0 = every episode of a task at once).")
flags.DEFINE_bool("quick", False, "2 episodes per task: a smoke run of the whole check.")


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
  """95% Wilson score interval (fsjax.metrics), imported late so that --help stays fast."""
  from fsjax import metrics  # pylint: disable=g-import-not-at-top
  return metrics.wilson_interval(successes, trials)


def format_table(results: dict[str, dict[str, tuple[int, int]]]) -> str:
  """results[task][arm] = (successes, trials) -> a fixed-width table, one row per task."""
  arms = list(next(iter(results.values())).keys()) if results else []
  width = max([len(t) for t in results] + [len("task"), len("all")])
  lines = ["task".ljust(width) + "".join(f" | {arm:>26s}" for arm in arms)]
  lines.append("-" * len(lines[0]))
  totals = {arm: [0, 0] for arm in arms}
  for task, row in results.items():
    cells = []
    for arm in arms:
      s, n = row[arm]
      totals[arm][0] += s
      totals[arm][1] += n
      lo, hi = wilson_interval(s, n)
      cells.append(f" | {s:3d}/{n:<3d} {100 * s / max(n, 1):5.1f}% [{100 * lo:4.0f},{100 * hi:4.0f}]")
    lines.append(task.ljust(width) + "".join(cells))
  lines.append("-" * len(lines[0]))
  cells = []
  for arm in arms:
    s, n = totals[arm]
    lo, hi = wilson_interval(s, n)
    cells.append(f" | {s:3d}/{n:<3d} {100 * s / max(n, 1):5.1f}% [{100 * lo:4.0f},{100 * hi:4.0f}]")
  lines.append("all".ljust(width) + "".join(cells))
  return "\n".join(lines)


def run_oracle(task_names, episodes: int, split: str, seed: int, batch: int = 0):
  """Returns results[task]['forces' | 'no forces'] = (successes, trials)."""
  import numpy as np  # pylint: disable=g-import-not-at-top
  from envs import controller as ctl  # pylint: disable=g-import-not-at-top
  from envs import expert  # pylint: disable=g-import-not-at-top
  from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top

  split_id = 0 if split == "train" else 1
  results = {}
  runners = {arm: expert.EpisodeRunner(ctl.ControllerConfig(use_forces=use))
             for arm, use in (("forces", True), ("no forces", False))}
  for name in task_names:
    task_id = tasks_lib.task_id(name)
    row = {}
    for arm, runner in runners.items():
      successes = 0
      size = batch or episodes
      for start in range(0, episodes, size):
        count = min(size, episodes - start)
        out = runner.run(seed, np.full(count, task_id), np.full(count, split_id),
                         episode_ids=np.arange(start, start + count) + 1000 * task_id)
        successes += int(np.asarray(out.success).sum())
      row[arm] = (successes, episodes)
    results[name] = row
    print(f"{name}: " + ", ".join(f"{a} {s}/{n}" for a, (s, n) in row.items()), flush=True)
  return results


def main(argv):
  del argv
  from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  episodes = 2 if FLAGS.quick else FLAGS.episodes
  names = [t.name for t in tasks_lib.TASKS] if FLAGS.tasks == "all" else [
      t.strip() for t in FLAGS.tasks.split(",") if t.strip()]
  known = {t.name for t in tasks_lib.TASKS}
  unknown = [t for t in names if t not in known]
  if unknown:
    sys.exit(f"unknown task(s) {unknown}; known: {sorted(known)}")
  start = time.time()
  results = run_oracle(names, episodes, FLAGS.split, FLAGS.seed, FLAGS.batch)
  print(f"\nOracle success on the {FLAGS.split} split, {episodes} episodes per task, seed "
        f"{FLAGS.seed} (95% Wilson intervals), {time.time() - start:.0f} s:")
  print(format_table(results))


if __name__ == "__main__":
  app.run(main)
