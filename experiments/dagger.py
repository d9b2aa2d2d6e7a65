"""One DAgger round on a trained policy: the expert labels the states it visits, and the same
config, trained again on the dataset plus those labels, is compared with it in closed loop.

  python -m experiments.dagger --policy=RUN --out=DIR [--episodes=50 --every=15 \
      --label_steps=90 --repeat=3 --trials=5 --num_envs=50 --max_seconds=10 --collect_regrasps=0]
  python -m experiments.dagger --policy=RUN --out=DIR --quick    # plumbing only, minutes

Steps (each reused if its output exists under --out, so a stopped run resumes):
1. roll the policy out on the first --episodes train scenes of its (simulated) dataset, keep the
   state every --every control steps, and label each with the expert's keyframe of its primitive
   (envs/dagger.py); the labelled states, --repeat times each, join the train split (out/data).
   With --collect_regrasps=N a grasp that closes on air restarts the approach (envs/regrasp.py)
   while collecting, so the states of those second approaches are labelled too;
2. train the policy's own config on that dataset from scratch, for as many steps (out/run;
   --steps to change them);
3. roll both out on the same unseen-instance episodes (the closed-loop plan of Table II) and pair
   them: successes, the on-policy goal error, and the exact sign test.
Writes `table.md` and `results.json` under --out. A further round starts from this one's policy
and dataset: `--policy=OUT/run --data_dir=OUT/data/forcesight_sim/1.0.0 --out=OUT2` (the
dataset's metadata lists every round, `dagger_rounds`). Runtime on a 2-core CPU with the tiny config
at 64 px and the defaults: about 50 min (collect 15, train 10, two closed loops 10 each).
"""
import collections
import json
import os
import sys
import time

from fsjax import _platform  # noqa: F401  (XLA flags before jax)

from absl import app, flags, logging

from fsjax import compile_cache


def _collect(config, params, s, out_data):
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  # pylint: disable=g-import-not-at-top
  from envs import dagger
  from envs import episodes as episodes_lib
  from envs import rollout as rollout_lib
  from fsjax.data import pipeline  # pylint: disable=g-import-not-at-top
  _, info = pipeline.open_dataset(config)
  generated = info.metadata.get("generate_config")
  if not generated:
    raise ValueError(f"{info.data_dir} is not a simulated dataset (no generate_config in its "
                     f"metadata): DAgger needs the scenes and the expert of envs.generate")
  plan = dagger.training_plan(generated, s["episodes"])
  steps = _episode_steps(s)
  rc = rollout_lib.RolloutConfig(max_steps=steps, chunk_steps=s["every"],
                                 max_regrasps=s["collect_regrasps"])
  rollout, table = episodes_lib.rollout_for(config, rc)
  labeller = dagger.Labeller(rollout.env, s["label_steps"])
  num_envs = min(s["num_envs"], len(plan))
  with tqdm(total=steps * -(-len(plan) // num_envs), desc="policy steps (collect)") as bar:
    labelled = dagger.collect(rollout, labeller, params, table.tokens, table.mask, plan,
                              num_envs, int(generated["seed"]), bar)
  by_primitive = dict(collections.Counter(int(e["primitive_index"]) for _, e in labelled))
  extra = [(f"{k}_r{r}", e) for r in range(s["repeat"]) for k, e in labelled]
  folder = dagger.aggregate(info.data_dir, extra, out_data,
                            info=dict(s, labelled_states=len(labelled),
                                      labelled_by_primitive=by_primitive))
  print(f"DAgger: {len(labelled)} labelled states (by primitive {by_primitive}), x{s['repeat']} "
        f"into {folder}", flush=True)
  return folder


def _episode_steps(s) -> int:
  from envs import env as env_lib  # pylint: disable=g-import-not-at-top
  from envs import expert  # pylint: disable=g-import-not-at-top
  return max(1, expert.episode_steps(env_lib.EnvConfig(), s["max_seconds"]))


def _closed_loop(config, params, s, out, name):
  from envs import rollout as rollout_lib  # pylint: disable=g-import-not-at-top
  from experiments import evaluate_policy  # pylint: disable=g-import-not-at-top
  steps = _episode_steps(s)
  rc = rollout_lib.RolloutConfig(max_steps=steps, chunk_steps=steps)
  folder = os.path.join(out, "closed_loop", name)
  summary, records = evaluate_policy.evaluate(config, params, folder, rc, "all", ("unseen",),
                                              s["trials"], s["num_envs"], s["seed"],
                                              extra={"variant": name}, quiet=s["quick"])
  return summary["unseen"]["all"], records


def run(workdir: str, out: str, s: dict) -> dict:
  import train  # pylint: disable=g-import-not-at-top
  from experiments import table2  # pylint: disable=g-import-not-at-top
  from fsjax import checkpoints  # pylint: disable=g-import-not-at-top
  config, params, _ = checkpoints.load_trained(workdir, None, s["data_dir"], "best")
  os.makedirs(out, exist_ok=True)
  start = time.time()
  found = [r for r, _, files in os.walk(os.path.join(out, "data")) if "dataset_info.json" in files]
  data_dir = os.path.normpath(found[0] if found else _collect(config, params, s,
                                                             os.path.join(out, "data")))
  collected = time.time()

  retrained = config.copy_and_resolve_references()
  retrained.data.data_dir = data_dir
  retrained.eval.rollouts_per_task = 0  # step 3 runs the closed loop of both
  if s["steps"]:
    tc = retrained.train
    tc.num_steps = s["steps"]
    tc.eval_every, tc.checkpoint_every = (min(tc.eval_every, tc.num_steps),
                                          min(tc.checkpoint_every, tc.num_steps))
  run_dir = os.path.join(out, "run")
  report = train.train_and_evaluate(retrained, run_dir)
  new_params, _ = checkpoints.load_params(run_dir, retrained, "best")
  trained = time.time()

  base_offline = _offline(workdir)
  rows = []
  records = {}
  for name, cfg, p, offline in (("policy", config, params, base_offline),
                                ("policy + DAgger", retrained, new_params, report["model"]["all"])):
    cl, records[name] = _closed_loop(cfg, p, s, out, name.replace(" + ", "_").replace(" ", "_"))
    rows.append(dict(variant=name, offline=offline, closed_loop=cl))
  pair = table2.paired(records["policy + DAgger"], records["policy"])
  results = dict(rows=rows, paired=pair, settings=s, workdir=workdir, data_dir=data_dir,
                 seconds=dict(collect=collected - start, train=trained - collected,
                              closed_loops=time.time() - trained))
  table = format_table(rows, pair)
  with open(os.path.join(out, "table.md"), "w") as f:
    f.write(table + "\n")
  with open(os.path.join(out, "results.json"), "w") as f:
    json.dump(results, f, indent=2, default=float)
  print("\n" + table)
  return results


def _offline(workdir: str) -> dict:
  with open(os.path.join(workdir, "offline_report.json")) as f:
    return json.load(f)["model"]["all"]


def format_table(rows, pair) -> str:
  from experiments import evaluate_policy  # pylint: disable=g-import-not-at-top
  lines = ["| Variant | Avg fingertip dist, test (m) | Closed-loop success [95% Wilson] | "
           "on-policy goal dist (m) | by primitive (m) | approach goal on hand | approach "
           f"arrivals over {100 * evaluate_policy.ARRIVAL_OFF_M:g} cm off (median miss) | "
           "far approach steps with the target out of view (episodes that lose it, solved) |",
           "|---|---|---|---|---|---|---|---|"]
  for r in rows:
    cl, off = r["closed_loop"], r["offline"]
    by = ", ".join("-" if x != x else f"{x:.3f}" for x in cl["goal_fingertip_dist_by_primitive"])
    lines.append(f"| {r['variant']} | {off['fingertip_distance']:.4f} | {cl['successes']}/"
                 f"{cl['trials']} ({cl['rate']:.0%}) [{cl['wilson'][0]:.0%}, "
                 f"{cl['wilson'][1]:.0%}] | {cl['goal_fingertip_dist']:.4f} | {by} | "
                 f"{cl['approach_goal_on_hand']:.1%} | {cl['approach_arrivals_off']} of "
                 f"{cl['approach_arrivals']} ({cl['approach_arrival_miss']:.3f} m) | "
                 f"{cl['approach_target_out_of_view']:.1%} ({cl['lost_target']}, "
                 f"{cl['lost_target_solved']}) |")
  lines.append(f"\nPaired on the same initial conditions: only with DAgger {pair['only_first']}, "
               f"only without {pair['only_second']} of {pair['episodes']} (sign test p = "
               f"{pair['sign_test_p']:.2f}).")
  return "\n".join(lines)


# Episodes of 4 control steps in one chunk, so that collecting and the closed loops share one
# compiled rollout; 150 expert steps reach the approach keyframe from a reset state.
QUICK = dict(episodes=2, every=4, label_steps=150, repeat=1, trials=1, num_envs=2,
             max_seconds=0.24, steps=2)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  f = flags.FLAGS
  compile_cache.enable()
  s = {k: f[k].value for k in ("data_dir", "episodes", "every", "label_steps", "repeat", "trials",
                               "num_envs", "max_seconds", "seed", "steps", "collect_regrasps",
                               "quick")}
  if f.quick:
    s.update(QUICK)
  if not f["verbosity"].present:
    logging.set_verbosity(logging.WARNING)  # orbax and tfds are chatty at INFO
  for k in ("episodes", "every", "label_steps", "repeat", "trials", "num_envs"):
    if s[k] < 1:
      print(f"dagger: error: --{k} must be >= 1, got {s[k]}", file=sys.stderr)
      sys.exit(2)
  try:
    run(f.policy, f.out, s)
  except (ValueError, FileNotFoundError) as e:
    print(f"dagger: error: {e}", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
  compile_cache.define_flag()
  flags.DEFINE_string("policy", None, "The trained policy's run folder.", required=True)
  flags.DEFINE_string("out", None, "Output folder.", required=True)
  flags.DEFINE_string("data_dir", "", "The policy's dataset; '' = the checkpoint's.")
  flags.DEFINE_integer("episodes", 50, "Train scenes the policy is rolled out on.")
  flags.DEFINE_integer("every", 15, "Control steps between labelled states.")
  flags.DEFINE_integer("label_steps", 90, "Expert steps allowed to reach a state's keyframe.")
  flags.DEFINE_integer("repeat", 3, "Copies of each labelled state in the train split.")
  flags.DEFINE_integer("trials", 5, "Closed-loop episodes per task (unseen instances).")
  flags.DEFINE_integer("num_envs", 50, "Envs per batch (collect and closed loop).")
  flags.DEFINE_float("max_seconds", 10.0, "Episode timeout, simulated seconds.")
  flags.DEFINE_integer("seed", 0, "Seed of the closed-loop initial conditions.")
  flags.DEFINE_integer("collect_regrasps", 0, "Approaches restarted after a grasp closes on air "
                       "while collecting (envs/regrasp.py); the closed loops use the paper's 0.",
                       lower_bound=0)
  flags.DEFINE_integer("steps", 0, "Training steps of the retrained policy; 0 = its config's.")
  flags.DEFINE_bool("quick", False, "Tiny settings: checks the plumbing in minutes.")
  app.run(main)
