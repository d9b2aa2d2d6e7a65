"""Table II in simulation: ForceSight and its ablations, offline and closed loop.

  python -m experiments.table2 --quick --out=DIR        # CPU smoke run, a few minutes
  python -m experiments.table2 --out=DIR --model_config=fsjax/configs/small.py --steps=20000 \
      --episodes=400 --image_size=112 --trials=10 --num_envs=100 \
      --prompt_embeddings=prompts.npz [--pretrained_npz=augreg.npz]
  python -m experiments.table2 --write_prompt_embeddings=prompts.npz   # on a machine with MiniLM

One command: generates the dataset (unless --data_dir; each episode under its own light, see
DEFAULT_LIGHTING_JITTER), trains every variant (resuming finished ones), evaluates the offline
columns on the test split (unseen instances) and runs closed-loop rollouts on unseen instances,
--trials per task over every task, all variants from the same initial conditions (same seeds). Rows:
ForceSight, w/o forces (the same model, the controller ignores force goals), w/o augmentation, w/o
depth, w/o pre-training (random init), w/o text conditioning, and the predict-the-training-mean
baseline (offline only). Writes `table.md`, `results.json` and `table2.png` under --out, plus every
run's workdir and episode JSON lines.

Pre-training: without --pretrained_npz no AugReg weights exist here, so the ForceSight row is
randomly initialised too, and the table says so; "w/o pre-training" then has ForceSight's config
exactly, and reuses its training and closed loop instead of repeating them.
Text: the frozen encoder runs once per process and is shared by every variant; with
--prompt_embeddings the embeddings come from a file, so the machine needs no text encoder.
"""
import contextlib
import json
import math
import os
import sys
import time

from fsjax import _platform  # noqa: F401  (XLA flags before jax)

from absl import app, flags

from fsjax import compile_cache

# (row, workdir name, config overrides); "w/o forces" reuses ForceSight's model.
VARIANTS = (
    ("ForceSight", "forcesight", {}),
    ("w/o forces", "forcesight", {}),
    ("w/o augmentation", "no_augmentation", {"data.augment": False}),
    ("w/o depth", "no_depth", {"model.use_depth": False}),
    ("w/o pre-training", "no_pretraining", {"model.pretrained_npz": ""}),
    ("w/o text cond.", "no_text", {"model.text_conditioning": False}),
)
# The generated dataset varies the light between episodes, as the paper's real scenes do: under
# one light the colour-jitter augmentation only costs, and the table's ordering does not hold
# (experiments/RESULTS.md, the CPU tables at 300 episodes).
DEFAULT_LIGHTING_JITTER = 0.5
QUICK = dict(episodes=10, image_size=32, steps=30, batch_size=8, trials=1, num_envs=10,
             max_seconds=1.2)


def quick_model(config) -> None:
  """A ViT 'Mu/8' at 32 px: small enough to train and roll out in seconds on a CPU."""
  config.model.variant, config.model.image_size = "Mu/8", 32
  config.model.decoder_channels = (24, 12)
  config.train.eval_every = config.train.checkpoint_every = config.train.log_every = 10 ** 9


def base_config(path: str, quick: bool):
  import importlib.util  # pylint: disable=g-import-not-at-top
  path = path or os.path.join(os.path.dirname(__file__), "..", "fsjax", "configs", "tiny.py")
  spec = importlib.util.spec_from_file_location("table2_base_config", path)
  if spec is None or not os.path.isfile(path):
    raise FileNotFoundError(f"no config file {path}")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config()
  if quick:
    quick_model(config)
  return config


def apply_overrides(config, overrides: dict) -> None:
  for dotted, value in overrides.items():
    node = config
    *parents, leaf = dotted.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = value


@contextlib.contextmanager
def shared_text_encoder(encoder):
  """Every `text.build_text_encoder` call inside returns `encoder`.

  train.py builds its encoder from the config; sharing one instance across six trainings avoids
  reloading it, and lets a precomputed table stand in where the encoder is not installed.
  """
  from fsjax.models import text  # pylint: disable=g-import-not-at-top
  original = text.build_text_encoder
  text.build_text_encoder = lambda text_config: encoder
  try:
    yield
  finally:
    text.build_text_encoder = original


def sign_test_p(only_first: int, only_second: int) -> float:
  """Exact two-sided sign (McNemar) test of a paired comparison's discordant episodes: the chance
  that a fair coin splits only_first + only_second at least as unevenly."""
  n, k = only_first + only_second, min(only_first, only_second)
  if n == 0:
    return 1.0
  return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def paired(records_a, records_b) -> dict:
  """Outcome pairs of two arms over the same episode ids, with the sign test's p-value."""
  b = {r["episode_id"]: r["success"] for r in records_b}
  pairs = [(r["success"], b[r["episode_id"]]) for r in records_a if r["episode_id"] in b]
  only_first = sum(x and not y for x, y in pairs)
  only_second = sum(y and not x for x, y in pairs)
  return {"both": sum(x and y for x, y in pairs), "only_first": only_first,
          "only_second": only_second, "neither": sum(not (x or y) for x, y in pairs),
          "episodes": len(pairs), "sign_test_p": sign_test_p(only_first, only_second)}


def format_table(rows, machine: str, pretrained: bool) -> str:
  """Markdown: offline columns (test split), closed-loop success with its 95% Wilson interval."""
  from envs import rollout as rollout_lib  # pylint: disable=g-import-not-at-top
  lines = ["| Variant | Avg fingertip dist (m) | RMSE applied (N) | RMSE grip (N) | "
           "Closed-loop success [95% Wilson] | only ForceSight / only this row (sign test p) | "
           "on-policy goal dist (m) | approach goal on hand | init |",
           "|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    cl = r.get("closed_loop")
    success = (f"{cl['successes']}/{cl['trials']} ({cl['rate']:.0%}) "
               f"[{cl['wilson'][0]:.0%}, {cl['wilson'][1]:.0%}]" if cl else "-")
    p = r.get("paired_with_forcesight")
    versus = (f"{p['only_first']} / {p['only_second']} (p = {p['sign_test_p']:.2f})" if p
              else "-")
    finite = lambda key, spec: (format(cl[key], spec)
                                if cl and math.isfinite(cl.get(key, math.nan)) else "-")
    on_policy = finite("goal_fingertip_dist", ".4f")
    on_hand = finite("approach_goal_on_hand", ".1%")
    off = r["offline"]
    lines.append(f"| {r['variant']} | {off['fingertip_distance']:.4f} | "
                 f"{off['applied_force_rmse']:.3f} | {off['grip_force_rmse']:.3f} | {success} | "
                 f"{versus} | {on_policy} | {on_hand} | {r['init']} |")
  note = ("" if pretrained else " No AugReg .npz was given, so every row (ForceSight included) is "
          "randomly initialised: 'w/o pre-training' is ForceSight's own run, reused.")
  lines.append(f"\nOffline columns: the test split (unseen instances). Closed loop: unseen "
               f"instances, the same initial conditions for every variant. On-policy goal dist: "
               f"the servoed goal's fingertip distance from the scripted expert's keyframe in "
               f"the states the closed loop visited. Approach goal on hand: the share of "
               f"approach steps, with the expert's keyframe over "
               f"{100 * rollout_lib.APPROACH_FAR_M:g} cm away, whose goal was within "
               f"{100 * rollout_lib.GOAL_ON_HAND_M:g} cm of the fingertips. "
               f"Machine: {machine}." + note)
  return "\n".join(lines)


def bar_plot(rows, path: str) -> None:
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  rows = [r for r in rows if r.get("closed_loop")]
  names = [r["variant"] for r in rows]
  rates = [r["closed_loop"]["rate"] for r in rows]
  err = [[r["closed_loop"]["rate"] - r["closed_loop"]["wilson"][0] for r in rows],
         [r["closed_loop"]["wilson"][1] - r["closed_loop"]["rate"] for r in rows]]
  fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
  a.bar(names, rates, yerr=err, capsize=4, color="tab:blue")
  a.set_ylim(0, 1)
  a.set_ylabel("closed-loop success (95% Wilson)")
  b.bar(names, [r["offline"]["fingertip_distance"] for r in rows], color="tab:orange")
  b.set_ylabel("avg fingertip distance (m)")
  for ax in (a, b):
    ax.tick_params(axis="x", rotation=30)
    for label in ax.get_xticklabels():
      label.set_ha("right")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def machine_description() -> str:
  import platform  # pylint: disable=g-import-not-at-top
  import jax  # pylint: disable=g-import-not-at-top
  d = jax.devices()[0]
  kind = d.device_kind if d.platform != "cpu" else f"CPU ({os.cpu_count()} cores)"
  return f"{jax.device_count()} x {kind}, {platform.node() or 'host'}"


def run(out: str, quick: bool, settings: dict) -> list:
  """The whole table; returns its rows (also written under `out`)."""
  import train  # pylint: disable=g-import-not-at-top
  from envs import generate  # pylint: disable=g-import-not-at-top
  from envs import episodes as episodes_lib  # pylint: disable=g-import-not-at-top
  from envs import rollout as rollout_lib  # pylint: disable=g-import-not-at-top
  from envs import env as env_lib  # pylint: disable=g-import-not-at-top
  from experiments import evaluate_policy  # pylint: disable=g-import-not-at-top
  from fsjax import checkpoints  # pylint: disable=g-import-not-at-top
  from fsjax.models import text  # pylint: disable=g-import-not-at-top
  s = settings
  os.makedirs(out, exist_ok=True)
  base = base_config(s["model_config"], quick)
  with base.unlocked():
    if s["steps"]:
      base.train.num_steps = s["steps"]
    if s["batch_size"]:
      base.data.batch_size = s["batch_size"]
    base.train.eval_every = min(base.train.eval_every, base.train.num_steps)
    base.train.checkpoint_every = min(base.train.checkpoint_every, base.train.num_steps)
    base.eval.rollouts_per_task = 0  # the closed loop runs below, for every variant alike
    base.model.pretrained_npz = s["pretrained_npz"]
    if s["data_dir"]:
      if s.get("lighting_jitter") is not None:
        raise ValueError("--lighting_jitter applies to a generated dataset; --data_dir's own "
                         "(its metadata) decides how the closed loop is lit")
      base.data.data_dir = s["data_dir"]
    else:
      size = s["image_size"] or base.model.image_size
      jitter = s.get("lighting_jitter")
      gen = generate.GenerateConfig(episodes=s["episodes"], image_size=size, seed=0,
                                    lighting_jitter=DEFAULT_LIGHTING_JITTER if jitter is None
                                    else float(jitter))
      root = os.path.join(out, "data")
      base.data.data_dir = os.fspath(_generate_once(generate, root, gen))
  encoder = (evaluate_policy.PrecomputedTextEncoder(s["prompt_embeddings"], base.text)
             if s["prompt_embeddings"] else text.build_text_encoder(base.text))
  chosen = [v for v in VARIANTS if s["variants"] == "all" or v[0] in s["variants"].split(",")]
  rc = rollout_lib.RolloutConfig(
      max_steps=max(1, int(round(s["max_seconds"] / env_lib.EnvConfig().ctrl_dt))),
      chunk_steps=0 if quick else 40, video_envs=min(s["videos"], s["num_envs"]))
  tasks = generate.parse_tasks(s["tasks"])
  rows, reports, records = [], {}, {}
  trained = {}      # resolved config -> workdir name: a row whose config repeats one reuses it
  closed_loops = {}  # (resolved config, use_forces) -> (row name, summary)
  with shared_text_encoder(encoder):
    for name, workdir_name, overrides in chosen:
      config = base.copy_and_resolve_references()
      apply_overrides(config, overrides)
      config_key = config.to_json_best_effort(sort_keys=True)
      # Without an AugReg .npz, "w/o pre-training" is ForceSight's config exactly, so the same
      # (deterministic) training and rollouts: it reuses them instead of repeating them.
      workdir_name = trained.setdefault(config_key, workdir_name)
      workdir = os.path.join(out, "runs", workdir_name)
      if workdir_name not in reports:
        print(f"\n=== {name}: training in {workdir}", flush=True)
        reports[workdir_name] = train.train_and_evaluate(config, workdir)
      report = reports[workdir_name]
      use_forces = name != "w/o forces"
      init = ("AugReg npz" if config.model.pretrained_npz else "random")
      same = closed_loops.get((config_key, use_forces))
      if same:
        print(f"=== {name}: the same config as {same[0]}; its closed loop is reused", flush=True)
        summary, records[name] = same[1], records[same[0]]
      else:
        params, _ = checkpoints.load_params(workdir, config, "best")
        rollout = episodes_lib.rollout_for(config, rc, encoder)[0]  # one per architecture
        print(f"=== {name}: closed loop, {s['trials']} trial(s) x {len(tasks)} task(s)", flush=True)
        folder = name.replace("/", "").replace(" ", "_")
        summary, records[name] = evaluate_policy.evaluate(
            config, params, os.path.join(out, "closed_loop", folder),
            rc, tasks, ("unseen",), s["trials"], s["num_envs"], s["seed"], videos=s["videos"],
            rollout=rollout, extra={"variant": name}, use_forces=use_forces, quiet=quick)
        closed_loops[(config_key, use_forces)] = (name, summary)
      rows.append(dict(variant=name, offline=report["model"]["all"], init=init,
                       closed_loop=summary["unseen"]["all"], per_task=summary["unseen"],
                       same_as=same[0] if same else None))
    if "forcesight" in reports:
      rows.append(dict(variant="train-mean baseline", offline=reports["forcesight"]["baseline"]["all"],
                       init="-", closed_loop=None))
  # Every row's closed loop against ForceSight's on the same initial conditions: the episodes
  # only one of the two solved decide the comparison (a row reusing ForceSight's has none).
  for row in rows:
    name = row["variant"]
    row["paired_with_forcesight"] = (
        paired(records["ForceSight"], records[name])
        if name != "ForceSight" and "ForceSight" in records and name in records else None)
  results = {"rows": rows, "machine": machine_description(), "quick": quick, "settings": s}
  forces_row = next((r for r in rows if r["variant"] == "w/o forces"), None)
  if forces_row and forces_row["paired_with_forcesight"]:
    results["paired_forces"] = forces_row["paired_with_forcesight"]
  table = format_table(rows, results["machine"], bool(s["pretrained_npz"]))
  if "paired_forces" in results:
    p = results["paired_forces"]
    table += (f"\nPaired (same initial conditions), with vs without force goals: "
              f"{p['both'] + p['only_first']}/{p['episodes']} vs "
              f"{p['both'] + p['only_second']}/{p['episodes']} (only with forces: "
              f"{p['only_first']}, only without: {p['only_second']}; sign test p = "
              f"{p['sign_test_p']:.2f}).")
  with open(os.path.join(out, "table.md"), "w") as f:
    f.write(table + "\n")
  with open(os.path.join(out, "results.json"), "w") as f:
    json.dump(results, f, indent=2, default=float)
  bar_plot(rows, os.path.join(out, "table2.png"))
  print("\n" + table)
  return rows


def _generate_once(generate, root, gen_config):
  """The dataset under `root`, generated on first use (a finished one is reused)."""
  import pathlib  # pylint: disable=g-import-not-at-top
  import dataclasses  # pylint: disable=g-import-not-at-top
  found = sorted((pathlib.Path(root) / generate.DATASET_NAME).glob("*/dataset_info.json"))
  if found:
    with open(found[-1].parent / "metadata.json") as f:
      made_with = json.load(f).get("generate_config") or {}
    # A setting added since the dataset was made had its default then.
    made_with = {**dataclasses.asdict(generate.GenerateConfig()), **made_with}
    wanted = dataclasses.asdict(gen_config)
    if made_with != wanted:
      changed = sorted(k for k in set(wanted) | set(made_with)
                       if made_with.get(k) != wanted.get(k))
      raise ValueError(f"{found[-1].parent} was generated with other settings ({changed}); "
                       f"remove it or use another --out")
    return found[-1].parent
  return generate.generate(root, gen_config)


def _define_flags():
  """Flags live here, not at import: train.py (imported by run) defines its own."""
  compile_cache.define_flag()  # train.py's, where it is imported first
  flags.DEFINE_string("out", "runs/table2", "Output folder.")
  flags.DEFINE_bool("quick", False, "Tiny everything: a CPU smoke run of the whole table.")
  flags.DEFINE_string("model_config", "", "Base config file ('' = fsjax/configs/tiny.py).")
  flags.DEFINE_string("data_dir", "", "Existing dataset; '' = generate one under --out/data.")
  flags.DEFINE_integer("episodes", 40, "Train episodes to generate (test: a quarter).")
  flags.DEFINE_integer("image_size", 0, "Render size of the generated dataset (0 = model size).")
  flags.DEFINE_float("lighting_jitter", None, "Per-episode lighting of the generated dataset and "
                     "its closed loop, in [0, 1) (envs.camera.sample_lighting; 0: one light). "
                     f"Default {DEFAULT_LIGHTING_JITTER}; not with --data_dir.")
  flags.DEFINE_integer("steps", 0, "Train steps per variant (0 = the config's).")
  flags.DEFINE_integer("batch_size", 0, "Train batch size (0 = the config's).")
  flags.DEFINE_integer("trials", 10, "Closed-loop episodes per task (unseen instances).")
  flags.DEFINE_string("tasks", "all", "'all' or comma-separated task names for the rollouts.")
  flags.DEFINE_integer("num_envs", 50, "Envs per vmapped rollout batch.")
  flags.DEFINE_float("max_seconds", 14.0, "Rollout timeout, simulated seconds.")
  flags.DEFINE_integer("seed", 0, "Seed of the rollouts' initial conditions.")
  flags.DEFINE_integer("videos", 0, "Episodes per variant saved as mp4 under "
                       "closed_loop/<variant>/videos (the first envs of each batch).")
  flags.DEFINE_string("pretrained_npz", "", "AugReg .npz for every row but 'w/o pre-training'.")
  flags.DEFINE_string("prompt_embeddings", "", "Precomputed text embeddings (.npz).")
  flags.DEFINE_string("write_prompt_embeddings", "", "Write the embeddings of every prompt to this "
                      ".npz and exit.")
  flags.DEFINE_string("variants", "all", "'all' or comma-separated row names (e.g. to split runs).")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  compile_cache.enable()
  from envs import prompts as prompts_lib  # pylint: disable=g-import-not-at-top
  from experiments import evaluate_policy  # pylint: disable=g-import-not-at-top
  FLAGS = flags.FLAGS
  settings = {k: FLAGS[k].value for k in (
      "model_config", "data_dir", "episodes", "image_size", "lighting_jitter", "steps",
      "batch_size", "trials", "tasks", "num_envs", "max_seconds", "seed", "videos",
      "pretrained_npz", "prompt_embeddings", "variants")}
  if FLAGS.quick:
    settings.update({k: v for k, v in QUICK.items() if not FLAGS[k].present})
  start = time.time()
  try:
    if FLAGS.write_prompt_embeddings:
      config = base_config(FLAGS.model_config, FLAGS.quick)
      n = evaluate_policy.write_prompt_embeddings(FLAGS.write_prompt_embeddings, config.text,
                                                  prompts_lib.task_prompts())
      print(f"Wrote {n} prompt embeddings ({config.text.encoder}) to "
            f"{FLAGS.write_prompt_embeddings}")
      return
    run(FLAGS.out, FLAGS.quick, settings)
  except (ValueError, FileNotFoundError, KeyError) as e:
    print(f"table2: error: {e}", file=sys.stderr)
    sys.exit(1)
  print(f"\nTable II done in {time.time() - start:.0f} s; results under {FLAGS.out}")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
