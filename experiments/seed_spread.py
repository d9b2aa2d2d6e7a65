r"""How much does a trained model's held-out error vary with the seed? train.py at several seeds.

  .venv/bin/python experiments/seed_spread.py                # the main command, seeds 0-2
  .venv/bin/python experiments/seed_spread.py --seeds=0,1,2,3 --max_ratio=0.6 -- \
      --config.train.num_steps=1600                          # what follows -- goes to train.py

Runs `train.py --config.seed=S --workdir=WORKDIR/seed_S` once per seed, in turn, with the closed
loop off unless `--closed_loop`, reads each run's offline_report.json and prints the held-out
metric against the predict-the-training-mean baseline, per seed and as mean, standard deviation,
min and max (with `--closed_loop`, also each run's closed-loop successes, from its
closed_loop.jsonl). On the 2-core CPU each seed of the main command takes about 2.5 minutes once
the default dataset exists (the first seed generates it, 2.5 more). The `tiny` config's fingertip
distance spans 0.039-0.041 m over seeds 0-2 against a 0.094 m baseline (0.041-0.046 m before its
width and yaw loss weights rose; experiments/RESULTS.md, 2026-12-18), so one run cannot tell a
regression of a few millimetres from the seed.

`--max_ratio` makes it a regression check: exit status 1 when the mean of model / baseline over
the seeds is above it. A seed whose run fails is reported with the end of its stderr and also
makes the exit status 1, after the other seeds have run. A seed's folder that already holds a run
is resumed by train.py from its latest checkpoint, so an interrupted sweep goes on where it
stopped; pass a new `--workdir` to start afresh. The table and every seed's numbers are also
written to WORKDIR/seed_spread.json.
"""
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from absl import app  # noqa: E402
from absl import flags  # noqa: E402

from fsjax import evaluate  # noqa: E402

# The offline report's metrics where lower is better, so that model / baseline < 1 means better.
METRICS = tuple(key for key, _, _ in evaluate.COLUMNS if key != "primitive_correct")
STDERR_TAIL = 2000


def parse_seeds(values) -> list:
  """Distinct non-negative integer seeds, in the given order."""
  try:
    seeds = [int(v) for v in values]
  except ValueError:
    raise ValueError(f"seeds must be integers, got {','.join(values)}") from None
  if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
    raise ValueError(f"seeds must be distinct integers >= 0, got {seeds}")
  return seeds


def train_command(seed: int, workdir: pathlib.Path, train_args, closed_loop: bool) -> list:
  """train.py's argv for one seed; the seed and folder are this script's to set."""
  for arg in train_args:
    if arg.split("=")[0] in ("--workdir", "--config.seed"):
      raise ValueError(f"{arg.split('=')[0]} is set per seed by seed_spread.py; pass "
                       f"--workdir/--seeds to it instead")
  args = [sys.executable, str(REPO / "train.py"), *train_args, f"--config.seed={seed}",
          f"--workdir={workdir}"]
  return args if closed_loop else args + ["--config.eval.rollouts_per_task=0"]


def read_report(workdir: pathlib.Path, metric: str, closed_loop: bool) -> dict:
  """The 'all' row's metric for the model and the baseline, the checkpoint it came from and, with
  `closed_loop`, the episodes of train.py's closed-loop check and how many succeeded."""
  report = json.loads((workdir / "offline_report.json").read_text())
  row = {"model": float(report["model"]["all"][metric]),
         "baseline": float(report["baseline"]["all"][metric]),
         "best_step": report.get("best_step"), "successes": None, "episodes": None}
  if closed_loop:
    episodes = [json.loads(l) for l in (workdir / "closed_loop.jsonl").read_text().splitlines()]
    row |= {"successes": sum(bool(e["success"]) for e in episodes), "episodes": len(episodes)}
  return row


def summarise(rows: list) -> dict:
  """Mean, sample standard deviation, min and max of the model's metric and of model / baseline."""
  if not rows:
    return {}
  values = [r["model"] for r in rows]
  return {"runs": len(rows), "mean": statistics.mean(values),
          "std": statistics.stdev(values) if len(values) > 1 else 0.0,
          "min": min(values), "max": max(values),
          "mean_baseline": statistics.mean(r["baseline"] for r in rows),
          "mean_ratio": statistics.mean(r["model"] / r["baseline"] for r in rows)}


def format_table(metric: str, rows: list, failures: dict, summary: dict) -> str:
  lines = [f"| seed | {metric} | baseline | model / baseline | best step | closed loop | minutes |",
           "|---:|---:|---:|---:|---:|---:|---:|"]
  for r in rows:
    loop = f"{r['successes']}/{r['episodes']}" if r["episodes"] is not None else "-"
    lines.append(f"| {r['seed']} | {r['model']:.4f} | {r['baseline']:.4f} | "
                 f"{r['model'] / r['baseline']:.3f} | {r['best_step']} | {loop} | "
                 f"{r['minutes']:.1f} |")
  for seed in failures:
    lines.append(f"| {seed} | failed | | | | | |")
  if summary:
    lines.append(f"\nover {summary['runs']} seeds: mean {summary['mean']:.4f}, std "
                 f"{summary['std']:.4f}, min {summary['min']:.4f}, max {summary['max']:.4f} "
                 f"(baseline {summary['mean_baseline']:.4f}); mean model / baseline "
                 f"{summary['mean_ratio']:.3f}")
    loops = [r for r in rows if r["episodes"] is not None]
    if loops:
      lines.append(f"closed loop: {sum(r['successes'] for r in loops)} of "
                   f"{sum(r['episodes'] for r in loops)} episodes succeeded")
  return "\n".join(lines)


def _define_flags():
  """Flags exist only when run as a script, so that tests can import the functions."""
  flags.DEFINE_list("seeds", ["0", "1", "2"], "config.seed of each run")
  flags.DEFINE_string("workdir", "runs/seed_spread", "one seed_S folder per seed")
  flags.DEFINE_enum("metric", "fingertip_distance", METRICS,
                    "held-out metric of the 'all' row of the offline report")
  flags.DEFINE_float("max_ratio", None, "exit 1 when the mean model / baseline ratio is above this")
  flags.DEFINE_bool("closed_loop", False, "keep train.py's closed-loop evaluation (config.eval)")


def main(argv):
  FLAGS = flags.FLAGS
  train_args = argv[1:]  # what followed `--`
  root = pathlib.Path(FLAGS.workdir).resolve()
  try:
    workdirs = {s: root / f"seed_{s}" for s in parse_seeds(FLAGS.seeds)}
    commands = {s: train_command(s, w, train_args, FLAGS.closed_loop) for s, w in workdirs.items()}
  except ValueError as e:
    raise app.UsageError(str(e)) from e
  root.mkdir(parents=True, exist_ok=True)
  rows, failures = [], {}
  for seed, command in commands.items():
    print(f"seed {seed}: {' '.join(command[1:])}", flush=True)
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, env=dict(os.environ))
    minutes = (time.perf_counter() - start) / 60
    workdir = workdirs[seed]
    try:
      if proc.returncode != 0:
        raise RuntimeError(f"train.py exited with status {proc.returncode}")
      row = read_report(workdir, FLAGS.metric, FLAGS.closed_loop) | {"seed": seed,
                                                                     "minutes": minutes}
    except (RuntimeError, OSError, KeyError, ValueError) as e:
      failures[seed] = f"{e}\n{proc.stderr[-STDERR_TAIL:]}"
      print(f"seed {seed} failed after {minutes:.1f} min: {failures[seed]}", file=sys.stderr,
            flush=True)
      continue
    rows.append(row)
    print(f"seed {seed}: {FLAGS.metric} {row['model']:.4f} (baseline {row['baseline']:.4f}) "
          f"in {minutes:.1f} min", flush=True)
  summary = summarise(rows)
  print(format_table(FLAGS.metric, rows, failures, summary))
  verdict = None
  if FLAGS.max_ratio is not None and summary:
    verdict = summary["mean_ratio"] <= FLAGS.max_ratio
    print(f"mean model / baseline {summary['mean_ratio']:.3f} "
          f"{'<=' if verdict else '>'} --max_ratio={FLAGS.max_ratio}: "
          f"{'pass' if verdict else 'FAIL'}")
  (root / "seed_spread.json").write_text(json.dumps(
      {"metric": FLAGS.metric, "train_args": train_args, "rows": rows, "summary": summary,
       "failures": failures, "max_ratio": FLAGS.max_ratio, "passed": verdict}, indent=2))
  if failures or verdict is False or not rows:
    sys.exit(1)


if __name__ == "__main__":
  _define_flags()
  app.run(main)
