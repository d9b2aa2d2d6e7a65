"""Oracle check of the simulator: expert goals through the servo controller, with and without forces.

The privileged expert (envs/expert.py) produces every primitive's visual-force goal from the true
scene state, and the same controller the learned model uses executes it. Run once with the force
goals and once with them ignored (`use_forces=False`, the paper's "w/o forces"), from the same
seeds, and print the per-task success rate with 95% Wilson intervals. Forces should matter on the
contact-critical tasks (paperclip, keys, hand, drawer, switch) and barely elsewhere.

Each `--goal_errors` value adds a pair of columns: the expert's keyframes made too high or too low
by a per-primitive N(0, error) height offset (the same offsets in both arms). The exact keyframes
(error 0) put the pads on the table and the object on the palm, so a position-only goal succeeds
where a learned model's goal, off by centimetres, would not; the error columns show what the force
goals buy against such errors (envs/expert.py, `Expert.goal_height_offsets`).

  python -m experiments.oracle --quick          # 2 episodes per task, exact keyframes only
  python -m experiments.oracle --episodes=20 --mix_tasks       # exact and 1 cm error; GPU: minutes
"""
import sys
import time

from absl import app
from absl import flags

from fsjax import _platform  # noqa: F401  (XLA flags before jax)
from fsjax import compile_cache

FLAGS = flags.FLAGS
compile_cache.define_flag()
flags.DEFINE_integer("episodes", 10, "Episodes per task.")
flags.DEFINE_string("tasks", "all", "Comma-separated task names or 'all'.")
flags.DEFINE_enum("split", "test", ["train", "test"], "Seen (train) or unseen (test) instances.")
flags.DEFINE_integer("seed", 0, "Seed shared by both arms of the comparison.")
flags.DEFINE_integer("batch", 0, "Envs per vmapped batch (0 = every episode of a task at once, or "
                     "of every task with --mix_tasks).")
flags.DEFINE_bool("mix_tasks", False, "Batches mix the tasks (one batch of tasks x episodes on a "
                  "GPU); the scenes are the same as per task.")
flags.DEFINE_bool("quick", False, "2 episodes per task, exact keyframes: a smoke run.")
flags.DEFINE_list("goal_errors", ["0", "0.01"], "Keyframe height-error stds (m); each adds a "
                  "forces / no forces pair of columns (0: the exact keyframes).")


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


def arm_names(goal_error: float) -> tuple[str, str]:
  """Column names of the forces / no-forces pair at one keyframe height error (m)."""
  suffix = "" if goal_error == 0 else f", {100 * goal_error:g} cm err"
  return "forces" + suffix, "no forces" + suffix


def run_oracle(task_names, episodes: int, split: str, seed: int, batch: int = 0,
               goal_errors=(0.0,), mix_tasks: bool = False):
  """Returns results[task][arm] = (successes, trials), arms as `arm_names` per goal error.

  Episode e of task t is always seed `seed`, episode id 1000 t + e, whatever the batching, so a
  mixed-task GPU batch and per-task CPU batches run the same scenes.
  """
  import numpy as np  # pylint: disable=g-import-not-at-top
  from envs import controller as ctl  # pylint: disable=g-import-not-at-top
  from envs import expert  # pylint: disable=g-import-not-at-top
  from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top

  split_id = 0 if split == "train" else 1
  plan_task = np.repeat([tasks_lib.task_id(n) for n in task_names], episodes)
  plan_episode = np.tile(np.arange(episodes), len(task_names)) + 1000 * plan_task
  # (progress label, episode indices) per batch group: all tasks at once, or one task each.
  groups = ([("all tasks", np.arange(len(plan_task)))] if mix_tasks else
            list(zip(task_names, np.split(np.arange(len(plan_task)), len(task_names)))))
  runners = [expert.EpisodeRunner(ctl.ControllerConfig(use_forces=use)) for use in (True, False)]
  success = {}
  for error in goal_errors:
    for arm, runner in zip(arm_names(error), runners):
      success[arm] = np.zeros(len(plan_task), bool)
      for label, group in groups:
        for chunk in np.array_split(group, -(-len(group) // (batch or len(group)))):
          out = runner.run(seed, plan_task[chunk], np.full(len(chunk), split_id),
                           episode_ids=plan_episode[chunk], goal_error=error)
          success[arm][chunk] = np.asarray(out.success)
        print(f"{label}, {arm}: {success[arm][group].sum()}/{len(group)}", flush=True)
  return {name: {arm: (int(ok[i * episodes:(i + 1) * episodes].sum()), episodes)
                 for arm, ok in success.items()}
          for i, name in enumerate(task_names)}


def main(argv):
  del argv
  compile_cache.enable()
  from envs import tasks as tasks_lib  # pylint: disable=g-import-not-at-top
  episodes = 2 if FLAGS.quick else FLAGS.episodes
  names = [t.name for t in tasks_lib.TASKS] if FLAGS.tasks == "all" else [
      t.strip() for t in FLAGS.tasks.split(",") if t.strip()]
  known = {t.name for t in tasks_lib.TASKS}
  unknown = [t for t in names if t not in known]
  if unknown:
    sys.exit(f"unknown task(s) {unknown}; known: {sorted(known)}")
  if not 1 <= episodes <= 1000 or FLAGS.batch < 0:
    sys.exit(f"--episodes must be in [1, 1000] and --batch >= 0, got {episodes}, {FLAGS.batch}")
  try:
    goal_errors = [0.0] if FLAGS.quick else [float(e) for e in FLAGS.goal_errors]
  except ValueError:
    sys.exit(f"--goal_errors must be numbers (m), got {FLAGS.goal_errors}")
  if not goal_errors or any(not e >= 0 for e in goal_errors):
    sys.exit(f"--goal_errors must be one or more stds >= 0 m, got {FLAGS.goal_errors}")
  start = time.time()
  results = run_oracle(names, episodes, FLAGS.split, FLAGS.seed, FLAGS.batch, goal_errors,
                       FLAGS.mix_tasks)
  print(f"\nOracle success on the {FLAGS.split} split, {episodes} episodes per task, seed "
        f"{FLAGS.seed} (95% Wilson intervals), {time.time() - start:.0f} s:")
  print(format_table(results))


if __name__ == "__main__":
  app.run(main)
