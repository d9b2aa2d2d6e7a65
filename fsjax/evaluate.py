"""Offline evaluation: the paper's Table II offline columns, per task and overall, vs a baseline.

Command:
  python -m fsjax.evaluate --workdir=runs/tiny [--data_dir=DIR] [--split=test] [--config=FILE]

Restores the best checkpoint of `--workdir` with the config saved inside it, runs the model over
the split and prints average fingertip distance (m), applied- and grip-force RMSE (N), width (m)
and yaw (rad) RMSE and primitive accuracy, each next to the predict-the-training-mean baseline.
With `--config`, the checkpoint must have been trained with that config's model, or it is an error.
"""
from __future__ import annotations

import os
import sys
from typing import Dict, Mapping, Sequence

from fsjax import _platform  # noqa: F401  (XLA flags, before jax is imported)

import numpy as np

# (summary key, column title, format) in the order of the paper's Table II, then the extras.
COLUMNS = (
    ("fingertip_distance", "fingertip dist (m)", "{:.4f}"),
    ("applied_force_rmse", "applied F RMSE (N)", "{:.3f}"),
    ("grip_force_rmse", "grip F RMSE (N)", "{:.3f}"),
    ("width_rmse", "width RMSE (m)", "{:.4f}"),
    ("yaw_rmse", "yaw RMSE (rad)", "{:.3f}"),
    ("primitive_correct", "primitive acc", "{:.1%}"),
)


def summarise(per_example: Mapping[str, np.ndarray], task_ids: np.ndarray,
              tasks: Sequence[str]) -> Dict[str, Dict[str, float]]:
  """fsjax.metrics.aggregate grouped by task name: {'all': ..., task: ...}."""
  from fsjax import metrics
  return metrics.aggregate(per_example, [tasks[int(i)] for i in task_ids])


def train_targets(config) -> Dict[str, np.ndarray]:
  """The target fields of every training example (one pass, stored order)."""
  from fsjax import train_lib
  from fsjax.data import pipeline
  batches, _ = pipeline.batches(config, config.data.train_split, train=False)
  rows: Dict[str, list] = {k: [] for k in train_lib.TARGET_FIELDS}
  for batch in batches:
    valid = np.asarray(batch["valid"], bool)
    for k in rows:
      rows[k].append(np.asarray(batch[k])[valid])
  return {k: np.concatenate(v) for k, v in rows.items()}


def offline_report(config, result, info, train_fields=None) -> dict:
  """{'model': summary by task, 'baseline': the same for the train-mean prediction}.

  result: a train_lib.EvalResult over the evaluation split; info: its DatasetInfo.
  """
  from fsjax import metrics
  train_fields = train_targets(config) if train_fields is None else train_fields
  baseline_goal = metrics.mean_baseline(train_fields)
  baseline = {k: np.asarray(v) for k, v in metrics.per_example(baseline_goal,
                                                                result.targets).items()}
  return {"model": summarise(result.per_example, result.task_ids, info.tasks),
          "baseline": summarise(baseline, result.task_ids, info.tasks)}


def format_report(report: Mapping[str, Mapping]) -> str:
  """A fixed-width table: one row per task and 'all', each cell 'model / baseline'."""
  model, baseline = report["model"], report["baseline"]
  groups = [g for g in model if g != "all"] + ["all"]
  name_width = max(len("task"), *(len(g) for g in groups))
  cell = lambda key, fmt, g: f"{fmt.format(model[g][key])} / {fmt.format(baseline[g][key])}"
  widths = [max(len(title), *(len(cell(k, f, g)) for g in groups)) for k, title, f in COLUMNS]
  header = [f"{'task':<{name_width}}  {'n':>5}"] + [
      f"{title:>{w}}" for (_, title, _), w in zip(COLUMNS, widths)]
  lines = ["  ".join(header), "-" * len("  ".join(header))]
  for g in groups:
    row = [f"{g:<{name_width}}  {model[g]['count']:>5}"] + [
        f"{cell(k, f, g):>{w}}" for (k, _, f), w in zip(COLUMNS, widths)]
    lines.append("  ".join(row))
  lines.append("(each cell: model / predict-the-training-mean baseline)")
  return "\n".join(lines)


def evaluate_checkpoint(workdir: str, split: str = "test", data_dir: str = "",
                        requested_config=None, which: str = "best") -> dict:
  """Restores `which` checkpoint of `workdir` and returns its offline report on `split`."""
  import jax

  from fsjax import checkpoints, train_lib
  from fsjax.data import pipeline
  from fsjax.models import forcesight, text

  config, params, step = checkpoints.load_trained(workdir, requested_config, data_dir, which)
  mesh = train_lib.make_mesh()
  repl, data_sharding = train_lib.replicated(mesh), train_lib.batch_sharding(mesh)
  dataset, info = pipeline.load_split(config, split, train=False)
  table = text.PromptTable(text.build_text_encoder(config.text), info.prompts)
  eval_step = jax.jit(train_lib.make_eval_step(forcesight.build_model(config), config,
                                               table.tokens, table.mask),
                      in_shardings=(repl, data_sharding), out_shardings=repl)
  result = train_lib.evaluate(eval_step, jax.device_put(params, repl),
                              pipeline.iterate(dataset, config), data_sharding)
  report = offline_report(config, result, info)
  report["step"], report["split"] = step, split
  return report


def main(argv):
  from absl import flags
  from fsjax import compile_cache, train_lib
  del argv
  compile_cache.enable()
  f = flags.FLAGS
  try:
    report = evaluate_checkpoint(f.workdir, f.split, f.data_dir,
                                 f.config if "config" in f and f["config"].present else None)
  except (ValueError, FileNotFoundError, train_lib.NonFiniteLossError) as e:
    print(f"fsjax.evaluate: error: {e}", file=sys.stderr)
    sys.exit(1)
  print(f"Offline evaluation of {os.path.join(f.workdir, 'checkpoints', 'best')} "
        f"(step {report['step']}) on split '{report['split']}':")
  print(format_report(report))


def _define_flags_and_run():
  from absl import app, flags
  from ml_collections import config_flags
  from fsjax import compile_cache
  compile_cache.define_flag()
  flags.DEFINE_string("workdir", None, "Training workdir holding checkpoints/best.", required=True)
  flags.DEFINE_string("data_dir", "", "Dataset folder; '' = the one saved in the checkpoint.")
  flags.DEFINE_string("split", "test", "Split to evaluate.")
  config_flags.DEFINE_config_file("config", None, "Optional config the checkpoint must match.",
                                  lock_config=False)

  def parse(argv):
    try:
      return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, OSError, ImportError) as e:
      print(f"fsjax.evaluate: error: {str(e).splitlines()[0] if str(e) else repr(e)}",
            file=sys.stderr)
      sys.exit(2)

  app.run(main, flags_parser=parse)


if __name__ == "__main__":
  _define_flags_and_run()
