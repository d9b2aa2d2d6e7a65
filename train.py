"""Trains ForceSight, evaluates it offline and prints a summary next to the train-mean baseline.

Command (the embedded default: the tiny config on the default simulated dataset, CPU):
  python train.py
Other configs and overrides:
  python train.py --config=fsjax/configs/small.py --workdir=runs/small \
      --config.data.data_dir=DATA --config.train.num_steps=20000

A run resumes from `<workdir>/checkpoints/latest` when there is one, with the same data order, so a
killed run restarted with the same flags continues exactly where it left off. TensorBoard logs go
to `<workdir>/tensorboard`, every logged scalar also to `<workdir>/metrics.jsonl`.
"""
import json
import logging as std_logging
import os
import sys

from fsjax import _platform  # noqa: F401  (XLA flags, before jax is imported)

from absl import app, flags, logging
from ml_collections import config_flags

from fsjax import compile_cache



def _exit_with_flag_error(argv, error: Exception):
  """Prints one line naming the bad flag or config key and exits with status 2."""
  if isinstance(error, (AttributeError, KeyError)):  # ml_collections: a key that is not there
    keys = [a.split("=")[0] for a in argv[1:] if a.startswith("--config.")]
    message = f"unknown config key in {' '.join(keys) or argv[1:]} ({error})"
  else:
    lines = [l.strip() for l in str(error).splitlines() if l.strip()] or [repr(error)]
    message = lines[0] if len(lines) == 1 else f"{lines[0]} ... {lines[-1]}"
  print(f"{os.path.basename(argv[0])}: error: {message}", file=sys.stderr)
  sys.exit(2)


try:  # The config file is loaded, and --config.* overrides applied, as the flag is defined.
  _CONFIG = config_flags.DEFINE_config_file(
      "config", "fsjax/configs/tiny.py", "Config file; override fields with --config.a.b=value.",
      lock_config=True)
except (AttributeError, KeyError, ValueError, TypeError) as e:
  _exit_with_flag_error(sys.argv, e)
_WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "Checkpoints, logs and the saved config.")
compile_cache.define_flag()


def closed_loop_summary(config, params, workdir):
  """Closed-loop success per task from batched MJX rollouts (envs.episodes); None when
  config.eval.rollouts_per_task is 0."""
  if config.eval.rollouts_per_task <= 0:
    return None
  from envs import episodes
  return episodes.closed_loop_summary(config, params, workdir)


def resolve_data_dir(config) -> None:
  """An empty config.data.data_dir means the default simulated dataset, generated on first use."""
  if config.data.data_dir:
    return
  try:
    from envs import generate
  except ImportError:
    raise SystemExit("train.py: error: config.data.data_dir is empty and envs/generate.py (the "
                     "simulated dataset generator) is not available yet; pass "
                     "--config.data.data_dir=DIR") from None
  with config.unlocked():
    config.data.data_dir = os.fspath(generate.ensure_default_dataset())


def train_and_evaluate(config, workdir: str) -> dict:
  """The whole run; returns the offline report (see fsjax.evaluate.offline_report)."""
  import jax
  import numpy as np
  from tqdm import tqdm

  from fsjax import checkpoints, evaluate, train_lib
  from fsjax.data import pipeline
  from fsjax.models import forcesight, text

  # ----------------------------------------------------------------------------- config
  os.makedirs(workdir, exist_ok=True)
  resolve_data_dir(config)
  tc = config.train

  # ----------------------------------------------------------------------------- devices / mesh
  mesh = train_lib.make_mesh()
  train_lib.check_batch_size(config.data.batch_size, mesh)
  data_sharding = train_lib.batch_sharding(mesh)
  repl = train_lib.replicated(mesh)
  print(f"Devices: {jax.local_device_count()} x {jax.devices()[0].platform}")

  # ----------------------------------------------------------------------------- data
  train_data, info = pipeline.load_split(config, config.data.train_split)
  try:
    val_data, _ = pipeline.load_split(config, config.data.val_split, train=False)
  except ValueError as e:
    raise ValueError(f"{e}. config.data.val_split chooses the best checkpoint; pass "
                     f"--config.data.val_split={config.data.eval_split} to choose it on the "
                     f"held-out split itself") from None
  eval_data, _ = pipeline.load_split(config, config.data.eval_split, train=False)
  print(f"Data: {info.data_dir} ({info.num_examples}), {len(info.prompts)} prompts; best "
        f"checkpoint by '{config.data.val_split}' loss, reported on '{config.data.eval_split}'")

  # ----------------------------------------------------------------------------- model + text table
  model = forcesight.build_model(config)
  table = text.PromptTable(text.build_text_encoder(config.text), info.prompts)
  if table.prompts != list(info.prompts):
    raise ValueError("the dataset's prompt vocabulary has duplicates")

  # ----------------------------------------------------------------------------- optimizer
  optimizer = train_lib.make_optimizer(config)
  learning_rate = train_lib.learning_rate_schedule(config)

  # ----------------------------------------------------------------------------- state (shapes first)
  abstract_state = jax.eval_shape(lambda: train_lib.create_state(config, optimizer))
  state_sharding = jax.tree.map(lambda _: repl, abstract_state)
  abstract_state = jax.tree.map(
      lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract_state,
      state_sharding)

  # ----------------------------------------------------------------------------- checkpoint / resume
  run_checkpoints = checkpoints.Checkpoints(workdir, config)
  restored = run_checkpoints.restore_latest(abstract_state)
  if restored is None:
    state = jax.jit(lambda: train_lib.create_state(config, optimizer),
                    out_shardings=state_sharding)()
    if config.model.pretrained_npz:  # ImageNet-21k ViT; Adam's moments are zeros either way.
      from fsjax import weights
      params = weights.maybe_load_pretrained(jax.device_get(state.params), config)
      state = state.replace(params=jax.device_put(params, state_sharding.params))
      print(f"ViT initialised from {config.model.pretrained_npz}")
    start_step = 0
  else:
    state, position = restored
    start_step = int(position["batches_consumed"])
    print(f"Resumed from step {start_step} ({workdir}).")

  # ----------------------------------------------------------------------------- step functions
  train_step = jax.jit(
      train_lib.make_train_step(model, optimizer, config, table.tokens, table.mask),
      in_shardings=(state_sharding, data_sharding), out_shardings=(state_sharding, repl),
      donate_argnums=0)
  eval_step = jax.jit(train_lib.make_eval_step(model, config, table.tokens, table.mask),
                      in_shardings=(repl, data_sharding), out_shardings=repl)

  def run_eval(params, data, num_images=0):
    return train_lib.evaluate(eval_step, params, pipeline.iterate(data, config),
                              data_sharding, tc.eval_batches, num_images)

  # ----------------------------------------------------------------------------- loop
  writer = train_lib.MetricWriter(workdir)
  throughput = train_lib.Throughput(config.data.batch_size)
  host_batches = pipeline.iterate(train_data, config, start_step,
                                  worker_processes=int(config.data.worker_processes))
  batches = train_lib.prefetch_to_device(host_batches, data_sharding,
                                         int(config.data.device_prefetch))
  history = []  # (step, device metrics) since the last host check
  progress = tqdm(total=tc.num_steps, initial=start_step, desc="train", dynamic_ncols=True)
  try:
    for step in range(start_step + 1, tc.num_steps + 1):
      state, step_metrics = train_step(state, next(batches))
      history.append((step, step_metrics))
      throughput.tick()
      progress.update()
      last = step == tc.num_steps
      do_eval = last or step % tc.eval_every == 0
      do_checkpoint = last or step % tc.checkpoint_every == 0
      if not (last or do_eval or do_checkpoint or step % tc.log_every == 0):
        continue
      # One host sync per log point: every step since the last one is checked before any save.
      history = jax.device_get(history)
      bad = train_lib.first_non_finite(history)
      if bad:
        raise train_lib.NonFiniteLossError(
            f"non-finite loss ({bad[1]}) at step {bad[0]}; stopping. The last good checkpoint is "
            f"step {run_checkpoints.latest.latest_step()} in {workdir}/checkpoints/latest")
      logged = {k: float(np.mean([m[k] for _, m in history])) for k in history[-1][1]}
      logged |= {"train/img_per_s": throughput.rate(),
                 "train/learning_rate": float(learning_rate(step))}
      writer.scalars(step, logged)
      progress.set_postfix(loss=f"{logged['train/loss']:.4g}")
      history = []
      if do_eval:
        result = run_eval(state.params, val_data, num_images=4)
        summary = evaluate.summarise(result.per_example, result.task_ids, info.tasks)["all"]
        writer.scalars(step, {f"val/{k}": v for k, v in result.loss.items()}
                       | {f"val/{k}": v for k, v in summary.items() if k != "count"})
        writer.images(step, "val/affordance", train_lib.affordance_overlay(*result.images))
        run_checkpoints.save_best(step, state, {"batches_consumed": step}, result.loss["total"])
      if do_checkpoint:
        run_checkpoints.save_latest(step, state, {"batches_consumed": step})
  finally:
    progress.close()
    host_batches.close()  # stops the loader's worker processes, if any
    run_checkpoints.wait()
    writer.close()

  # ----------------------------------------------------------------------------- final eval + summary
  run_checkpoints.close()
  params, best_step = checkpoints.load_params(workdir, config, "best")
  params = jax.device_put(params, repl)
  report = evaluate.offline_report(config, run_eval(params, eval_data), info)
  print(f"\nOffline evaluation of the best checkpoint (step {best_step}) on "
        f"'{config.data.eval_split}':")
  print(evaluate.format_report(report))
  report["best_step"] = best_step
  with open(os.path.join(workdir, "offline_report.json"), "w") as f:
    json.dump(report, f, indent=2)
  closed_loop = closed_loop_summary(config, params, workdir)
  if closed_loop is None:
    print("Closed-loop evaluation skipped (no rollouts requested: eval.rollouts_per_task=0).")
  else:
    report["closed_loop"] = closed_loop
    print("\nClosed-loop success rate per task:")
    for task, rate in closed_loop.items():
      print(f"  {task:40s} {rate:6.1%}" if isinstance(rate, float) else f"  {task:40s} {rate}")
  return report


def _parse_flags(argv):
  """absl flag parsing, with every bad flag or config key reported in one line."""
  try:
    return flags.FLAGS(argv)
  except (flags.Error, AttributeError, KeyError, OSError, ImportError, SyntaxError) as e:
    _exit_with_flag_error(argv, e)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  try:
    config = _CONFIG.value
    config.keys()  # A config file that failed to load reports it here.
  except OSError as e:
    _exit_with_flag_error(argv, e)
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)  # Orbax, tfds and jax are chatty at INFO.
    std_logging.getLogger("jax").setLevel(std_logging.WARNING)
  from fsjax import train_lib
  compile_cache.enable()
  try:
    train_and_evaluate(config, _WORKDIR.value)
  except (train_lib.NonFiniteLossError, ValueError, FileNotFoundError) as e:
    logging.debug("Traceback of the error below", exc_info=True)
    print(f"train.py: error: {e}", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
  app.run(main, flags_parser=_parse_flags)
