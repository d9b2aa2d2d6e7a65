"""The trainer end to end on a small learnable dataset (CPU, a 64 px Mu/16 model).

One reference run of train.py is shared by most tests: resume after SIGKILL, the 2-device run,
the NaN stop and fsjax.evaluate all compare against it. Every subprocess shares one persistent
XLA compilation cache, so only the first run of each program pays for compiling it.
"""
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fsjax import text_prompts
from fsjax.data import writer

sys.path.insert(0, os.path.dirname(__file__))
import data_fixtures  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
IMAGE_SIZE = 64
NUM_STEPS = 40
CHECKPOINT_EVERY = 10
LEARN_STEPS = 1000
TASKS = {"pick up the apple": ("approach", "grasp", "lift"),
         "open the drawer": ("approach", "grasp", "pull", "ungrasp")}


def blob_example(rng: np.random.Generator, index: int) -> dict:
  """A red disc near the image centre marks the goal; the depth image holds the goal z on it.

  The goal's distance (0.25-0.75 m) is read off the input, which the train-mean baseline cannot
  do; the disc stays near the centre so that a short run localises it well enough.
  """
  s = IMAGE_SIZE
  fx = fy = 431.125 * s / 640.0
  cx = cy = (s - 1) / 2.0
  z = rng.uniform(0.25, 0.75)
  pixel = rng.uniform(0.42 * s, 0.58 * s, 2)
  centre = np.array([(pixel[0] - cx) * z / fx, (pixel[1] - cy) * z / fy, z], np.float32)
  yy, xx = np.mgrid[0:s, 0:s]
  disc = (xx - pixel[0]) ** 2 + (yy - pixel[1]) ** 2 <= (0.07 * s) ** 2
  rgb = rng.integers(40, 120, (s, s, 3)).astype(np.uint8)
  rgb[disc] = (230, 30, 30)
  depth = np.full((s, s), 0.9, np.float32)
  depth[disc] = z
  task = list(TASKS)[index % len(TASKS)]
  primitive_index = (index // len(TASKS)) % len(TASKS[task])
  half = np.array([0.03, 0.0, 0.0], np.float32)
  tips = np.stack([centre - half, centre + half]).astype(np.float32)
  return {
      "rgb": rgb, "depth": depth,
      "prompt": text_prompts.primitive_prompt(task, TASKS[task][primitive_index]),
      "task": task,
      "primitive": TASKS[task][primitive_index], "primitive_index": np.int32(primitive_index),
      "goal_fingertips": tips, "goal_applied_force": np.zeros(3, np.float32) + primitive_index,
      "goal_grip_force": np.float32(2.0 * primitive_index), "fingertips": tips,
      "applied_force": np.zeros(3, np.float32), "grip_force": np.float32(0.0),
      "intrinsics": np.array([fx, fy, cx, cy], np.float32),
      "episode_id": np.int64(index), "scene_seed": np.int64(index),
  }


def write_blob_dataset(directory, num_train: int, num_test: int, seed: int = 0):
  """Splits train, val and test (num_test examples each of the last two), each its own draw."""
  def split(name, n):
    rng = np.random.default_rng([seed, data_fixtures.SPLIT_STREAMS[name]])
    return lambda: [(f"{name}_{i:04d}", blob_example(rng, i)) for i in range(n)]
  return writer.write_dataset(directory, "forcesight_sim",
                              {"train": split("train", num_train), "val": split("val", num_test),
                               "test": split("test", num_test)},
                              IMAGE_SIZE, description="learnable blob test data")


def train_flags(data_dir, workdir, **overrides):
  values = {
      "model.image_size": IMAGE_SIZE, "model.decoder_channels": "(48,24,12)",
      "loss.affordance_radius_px": 40.0, "data.batch_size": 8, "data.num_threads": 1,
      "train.num_steps": NUM_STEPS, "train.log_every": 1, "train.eval_every": 20, "eval.rollouts_per_task": 0,
      "train.checkpoint_every": CHECKPOINT_EVERY, "data.data_dir": str(data_dir),
      # The trainer's mechanics (resume, devices) compare runs of different lengths: a cosine
      # schedule would give each length its own rates.
      "train.schedule": "constant",
  }
  values.update(overrides)
  return [f"--workdir={workdir}"] + [f"--config.{k}={v}" for k, v in values.items()]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
  cache = tmp_path_factory.mktemp("xla_cache")
  return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
              JAX_COMPILATION_CACHE_DIR=str(cache))


def run_train(args, env, check=True, **kw):
  proc = subprocess.run([sys.executable, "train.py", *args], cwd=REPO, env=env,
                        capture_output=True, text=True, **kw)
  if check and proc.returncode != 0:
    raise AssertionError(f"train.py failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
  return proc


def logged_losses(workdir) -> dict:
  """{step: train/loss}, the last value logged for each step (a resumed run re-logs some)."""
  losses = {}
  path = pathlib.Path(workdir) / "metrics.jsonl"
  for line in path.read_text().splitlines() if path.exists() else []:
    record = json.loads(line)
    if "train/loss" in record:
      losses[record["step"]] = record["train/loss"]
  return losses


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  return write_blob_dataset(tmp_path_factory.mktemp("blob_data"), num_train=96, num_test=32)


@pytest.fixture(scope="module")
def reference_run(dataset, env, tmp_path_factory):
  workdir = tmp_path_factory.mktemp("runs") / "reference"
  proc = run_train(train_flags(dataset, workdir), env)
  return workdir, proc


def test_reference_run_logs_every_step_and_saves_its_config(reference_run):
  workdir, proc = reference_run
  assert "model / predict-the-training-mean baseline" in proc.stdout
  assert "Closed-loop evaluation skipped" in proc.stdout  # rollouts_per_task=0
  assert sorted(logged_losses(workdir)) == list(range(1, NUM_STEPS + 1))
  assert json.loads((workdir / "config.json").read_text())["model"]["image_size"] == IMAGE_SIZE
  assert sorted(p.name for p in (workdir / "checkpoints" / "latest").iterdir()) == [str(NUM_STEPS)]
  assert (workdir / "checkpoints" / "best").is_dir()
  assert list((workdir / "tensorboard").iterdir())


def test_checkpoints_are_chosen_on_val_and_reported_on_test(reference_run, env, tmp_path):
  workdir, proc = reference_run
  assert "best checkpoint by 'val' loss, reported on 'test'" in proc.stdout
  logged = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in logged if "val/total" in r] == [20, NUM_STEPS]
  assert not [k for r in logged for k in r if k.startswith("eval/")]
  rng = np.random.default_rng(0)
  no_val = writer.write_dataset(
      tmp_path / "data", "forcesight_sim",
      {s: (lambda s=s: [(f"{s}_{i}", blob_example(rng, i)) for i in range(8)]) for s in
       ("train", "test")}, IMAGE_SIZE)
  failed = run_train(train_flags(no_val, tmp_path / "run"), env, check=False)
  assert failed.returncode == 1
  error = failed.stderr.strip().splitlines()[-1]
  assert "split 'val' is not in" in error and "--config.data.val_split=test" in error, error


def test_learns_beyond_the_train_mean_baseline(dataset, env, tmp_path):
  workdir = tmp_path / "learn"
  # The blob's width and yaw are constants, so the original's weights on them: with tiny's 20, a
  # 600-step run at a constant rate spends its start fitting two constants and ends above the
  # baseline (0.141 vs 0.123 m measured).
  run_train(train_flags(dataset, workdir, **{
      "train.num_steps": LEARN_STEPS, "train.log_every": 50, "train.eval_every": LEARN_STEPS,
      "train.checkpoint_every": LEARN_STEPS, "loss.width": 0.2, "loss.yaw": 0.2}), env)
  report = json.loads((workdir / "offline_report.json").read_text())
  model, baseline = report["model"]["all"], report["baseline"]["all"]
  assert model["count"] == 32
  # A short CPU run that localises the disc only roughly, so float-level changes to the model
  # (summation order) move its end point: three such variants ended 0.095-0.120 m against the
  # baseline's 0.141 at 1000 steps, and 0.119-0.142 at 600, one of them above it.
  assert model["fingertip_distance"] < baseline["fingertip_distance"], report


def test_a_few_steps_lower_the_loss_on_a_fixed_batch(dataset):
  import jax
  from fsjax import train_lib
  from fsjax.configs import tiny
  from fsjax.data import pipeline
  from fsjax.models import forcesight, text
  config = tiny.get_config()
  config.model.image_size, config.model.decoder_channels = IMAGE_SIZE, (48, 24, 12)
  config.data.data_dir, config.data.batch_size, config.data.num_threads = str(dataset), 8, 1
  config.train.schedule = "constant"  # the step itself, at the full rate from step 0
  batches, info = pipeline.batches(config, "train")
  batch = train_lib.device_batch(next(batches), None)
  table = text.PromptTable(text.build_text_encoder(config.text), info.prompts)
  optimizer = train_lib.make_optimizer(config)
  state = train_lib.create_state(config, optimizer)
  step = jax.jit(train_lib.make_train_step(forcesight.build_model(config), optimizer, config,
                                           table.tokens, table.mask), donate_argnums=0)
  losses = []
  for _ in range(8):
    state, metrics = step(state, batch)
    losses.append(float(metrics["train/loss"]))
  assert int(state.step) == 8
  assert all(np.isfinite(losses)) and losses[-1] < 0.7 * losses[0], losses
  assert float(metrics["train/grad_norm"]) > 0
  assert all(x.dtype == np.float32 for x in jax.tree.leaves(state.params))


def test_device_prefetch_keeps_order_and_runs_ahead_by_its_size():
  import jax
  from fsjax import train_lib
  taken = []

  def host_batches(n):
    for i in range(n):
      taken.append(i)
      yield {"x": np.full((2, 3), i, np.float32), "prompt": np.array(["a", "b"])}

  for size in (0, 2):
    taken.clear()
    device = train_lib.prefetch_to_device(host_batches(5), None, size)
    first = next(device)
    assert isinstance(first["x"], jax.Array) and sorted(first) == ["x"]  # numeric fields only
    assert taken == list(range(size + 1))  # the ones in flight were already sent
    rest = [int(b["x"][0, 0]) for b in device]
    assert [int(first["x"][0, 0])] + rest == [0, 1, 2, 3, 4]
  with pytest.raises(ValueError, match="device prefetch size must be >= 0"):
    next(train_lib.prefetch_to_device(host_batches(1), None, -1))


def test_resume_after_sigkill_matches_an_uninterrupted_run(dataset, env, reference_run,
                                                           tmp_path):
  workdir = tmp_path / "killed"
  args = train_flags(dataset, workdir)
  # stderr goes to a file: an unread pipe blocks the run once its 64 KiB buffer fills (verbose
  # jax logging does that well before the kill).
  stderr_path = tmp_path / "killed_stderr.txt"
  stderr = stderr_path.open("wb")
  proc = subprocess.Popen([sys.executable, "train.py", *args], cwd=REPO, env=env,
                          stdout=subprocess.DEVNULL, stderr=stderr)
  first_checkpoint = workdir / "checkpoints" / "latest" / str(CHECKPOINT_EVERY)
  deadline = time.time() + 300
  try:
    # Kill once the first checkpoint is committed and a few later steps have run.
    while (max(logged_losses(workdir), default=0) < CHECKPOINT_EVERY + 3
           or not first_checkpoint.is_dir()):
      assert proc.poll() is None, stderr_path.read_text(errors="replace")[-3000:]
      assert time.time() < deadline, "the run to be killed did not get far enough"
      time.sleep(0.02)
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stderr.close()
  assert max(logged_losses(workdir)) < NUM_STEPS
  resumed = run_train(args, env)
  assert f"Resumed from step {CHECKPOINT_EVERY}" in resumed.stdout
  expected, got = logged_losses(reference_run[0]), logged_losses(workdir)
  assert sorted(got) == list(range(1, NUM_STEPS + 1))
  np.testing.assert_allclose([got[s] for s in range(CHECKPOINT_EVERY + 1, NUM_STEPS + 1)],
                             [expected[s] for s in range(CHECKPOINT_EVERY + 1, NUM_STEPS + 1)],
                             rtol=1e-6)


def test_four_devices_give_the_same_losses(dataset, env, reference_run, tmp_path):
  four = dict(env, XLA_FLAGS=env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
  workdir = tmp_path / "four_devices"
  proc = run_train(train_flags(dataset, workdir, **{"train.num_steps": 4}), four)
  assert "Devices: 4 x cpu" in proc.stdout  # batch 8 split 2 per device
  expected, got = logged_losses(reference_run[0]), logged_losses(workdir)
  np.testing.assert_allclose([got[s] for s in range(1, 5)], [expected[s] for s in range(1, 5)],
                             rtol=2e-4)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(dataset, env, reference_run,
                                                                  tmp_path):
  workdir = tmp_path / "nan"
  shutil.copytree(reference_run[0], workdir)
  steps = NUM_STEPS + 2 * CHECKPOINT_EVERY
  proc = run_train(train_flags(dataset, workdir, **{"train.num_steps": steps,
                                                    "train.learning_rate": 1e30}), env,
                   check=False)
  assert proc.returncode == 1, proc.stderr[-3000:]
  error = proc.stderr.strip().splitlines()[-1]
  assert "non-finite loss" in error and f"at step {NUM_STEPS + 2}" in error, error
  kept = sorted(p.name for p in (workdir / "checkpoints" / "latest").iterdir())
  assert kept == [str(NUM_STEPS)], kept


def test_evaluate_prints_the_table_and_rejects_another_model(reference_run, env):
  workdir = reference_run[0]
  proc = subprocess.run([sys.executable, "-m", "fsjax.evaluate", f"--workdir={workdir}"],
                        cwd=REPO, env=env, capture_output=True, text=True)
  assert proc.returncode == 0, proc.stderr[-3000:]
  lines = proc.stdout.splitlines()
  assert any(l.startswith("task") and "fingertip dist (m)" in l and "primitive acc" in l
             for l in lines)
  for task in list(TASKS) + ["all"]:
    assert any(l.startswith(task) for l in lines), (task, proc.stdout)
  other = subprocess.run([sys.executable, "-m", "fsjax.evaluate", f"--workdir={workdir}",
                          "--config=fsjax/configs/tiny.py", "--config.model.image_size=96"],
                         cwd=REPO, env=env, capture_output=True, text=True)
  assert other.returncode == 1
  assert "does not match the requested model" in other.stderr
  assert "model.image_size: checkpoint 64 vs requested 96" in other.stderr


@pytest.mark.parametrize("flag", ["--config.train.no_such_key=1", "--config.train.num_steps=abc",
                                  "--no_such_flag=1", "--config=no_such_config.py"])
def test_bad_flags_give_a_one_line_error(flag, env, tmp_path):
  proc = run_train([flag, f"--workdir={tmp_path}"], env, check=False, timeout=120)
  assert proc.returncode == 2
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("train.py: error:"), proc.stderr
  assert "Traceback" not in proc.stderr


def test_flat_optimizer_gives_the_tree_optimizers_updates_and_norms():
  """train.flat_optimizer: optax.flatten's Adam over one raveled vector makes the same updates as
  Adam over the tree (Adam is elementwise), step after step; the raveled norm is tree_norm."""
  import jax
  import jax.numpy as jnp
  from fsjax import train_lib
  from fsjax.configs import tiny
  keys = jax.random.split(jax.random.PRNGKey(0), 6)
  params = {"dense": {"kernel": jax.random.normal(keys[0], (5, 3)),
                      "bias": jax.random.normal(keys[1], (3,))},
            "norm": {"scale": jax.random.normal(keys[2], (7,))}}
  config = tiny.get_config()
  config.train.update(learning_rate=1e-2, schedule="constant")
  results = {}
  for flat in (False, True):
    config.train.flat_optimizer = flat
    optimizer = train_lib.make_optimizer(config)
    state, current = optimizer.init(params), params
    for key in keys[3:]:
      grads = jax.tree.map(lambda p: jax.random.normal(key, p.shape), current)
      updates, state = optimizer.update(grads, state, current)
      current = jax.tree.map(jnp.add, current, updates)
    results[flat] = current
  for tree, flat in zip(jax.tree.leaves(results[False]), jax.tree.leaves(results[True])):
    np.testing.assert_allclose(flat, tree, rtol=1e-6, atol=1e-7)
  assert not np.allclose(results[True]["norm"]["scale"], params["norm"]["scale"])
  np.testing.assert_allclose(train_lib.raveled_norm(params), train_lib.tree_norm(params),
                             rtol=1e-6)


def test_learning_rate_schedules():
  from fsjax import train_lib
  from fsjax.configs import tiny
  config = tiny.get_config()
  config.train.update(learning_rate=1e-3, num_steps=100, warmup_fraction=0.1, schedule="constant")
  constant = train_lib.learning_rate_schedule(config)
  assert [float(constant(s)) for s in (0, 50, 100)] == pytest.approx([1e-3] * 3)
  config.train.schedule = "cosine"
  cosine = train_lib.learning_rate_schedule(config)
  assert float(cosine(0)) == 0.0
  assert float(cosine(10)) == pytest.approx(1e-3)
  assert float(cosine(55)) == pytest.approx(5e-4, rel=1e-3)  # half way through the decay
  assert float(cosine(100)) == pytest.approx(0.0, abs=1e-9)
  for key, value in (("schedule", "linear"), ("warmup_fraction", 1.0), ("learning_rate", -1.0)):
    bad = tiny.get_config()
    bad.train.update(num_steps=100, warmup_fraction=0.1, schedule="cosine")
    bad.train[key] = value
    with pytest.raises(ValueError, match=key):
      train_lib.learning_rate_schedule(bad)


def test_seed_spread_reports_each_seed_and_gates_on_their_mean(dataset, env, reference_run,
                                                               tmp_path):
  root = tmp_path / "spread"
  shutil.copytree(reference_run[0], root / "seed_0")  # seed 0's run, resumed and not retrained
  script = [sys.executable, "experiments/seed_spread.py", f"--workdir={root}"]
  train_args = ["--", *train_flags(dataset, root)[1:]]
  spread = lambda *flags, extra=(): subprocess.run([*script, *flags, *train_args, *extra],
                                                   cwd=REPO, env=env, capture_output=True,
                                                   text=True)
  proc = spread("--seeds=0,1", "--max_ratio=100")
  assert proc.returncode == 0, proc.stderr[-3000:]
  result = json.loads((root / "seed_spread.json").read_text())
  rows = {r["seed"]: r for r in result["rows"]}
  assert sorted(rows) == [0, 1] and result["passed"] is True and not result["failures"]
  reference = json.loads((reference_run[0] / "offline_report.json").read_text())
  assert rows[0]["model"] == pytest.approx(reference["model"]["all"]["fingertip_distance"])
  assert rows[0]["baseline"] == rows[1]["baseline"]
  assert rows[1]["model"] != rows[0]["model"]  # another seed trains another model
  assert result["summary"]["mean"] == pytest.approx((rows[0]["model"] + rows[1]["model"]) / 2)
  assert "| 1 |" in proc.stdout and ": pass" in proc.stdout

  gated = spread("--seeds=0,1", "--max_ratio=0.001")  # both resumed: evaluation only
  assert gated.returncode == 1 and ": FAIL" in gated.stdout, gated.stderr[-3000:]
  failed = spread("--seeds=2", extra=["--config.train.no_such_key=1"])
  assert failed.returncode == 1 and "| 2 | failed |" in failed.stdout
  assert "unknown config key" in failed.stderr
  assert json.loads((root / "seed_spread.json").read_text())["failures"].keys() == {"2"}


def test_seed_spread_counts_closed_loop_successes_and_summarises(tmp_path):
  from experiments import seed_spread
  report = {"model": {"all": {"fingertip_distance": 0.04}},
            "baseline": {"all": {"fingertip_distance": 0.08}}, "best_step": 800}
  (tmp_path / "offline_report.json").write_text(json.dumps(report))
  (tmp_path / "closed_loop.jsonl").write_text(
      "\n".join(json.dumps({"success": s}) for s in (True, False, True)))
  row = seed_spread.read_report(tmp_path, "fingertip_distance", closed_loop=True)
  assert row == {"model": 0.04, "baseline": 0.08, "best_step": 800, "successes": 2,
                 "episodes": 3}
  offline_only = seed_spread.read_report(tmp_path, "fingertip_distance", closed_loop=False)
  assert offline_only["episodes"] is None
  rows = [row | {"seed": 0, "minutes": 1.0},
          offline_only | {"seed": 1, "model": 0.06, "minutes": 1.0}]
  summary = seed_spread.summarise(rows)
  assert summary["mean"] == pytest.approx(0.05) and summary["std"] == pytest.approx(0.01 * 2 ** 0.5)
  assert summary["mean_ratio"] == pytest.approx(0.625)
  table = seed_spread.format_table("fingertip_distance", rows, {2: "boom"}, summary)
  assert "| 0 | 0.0400 | 0.0800 | 0.500 | 800 | 2/3 |" in table
  assert "| 1 | 0.0600 | 0.0800 | 0.750 | 800 | - |" in table and "| 2 | failed |" in table
  assert "closed loop: 2 of 3 episodes succeeded" in table
  with pytest.raises(ValueError, match="distinct"):
    seed_spread.parse_seeds(["1", "1"])
  with pytest.raises(ValueError, match="set per seed"):
    seed_spread.train_command(0, tmp_path, ["--config.seed=3"], closed_loop=False)
