"""Table II --quick end to end on a synthetic 32 px dataset: every row, the table, the plot."""
import json
import os
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [REPO, os.path.join(REPO, "tests")]  # train.py and the test data helpers
import data_fixtures  # noqa: E402
from envs import env as env_lib
from experiments import table2


# The rows of ForceSight's architecture: a second architecture would cost a second MJX rollout
# compile (minutes on CI). Which rows share a rollout is checked below; the depth-free and text-free
# models are covered by test_models.
QUICK_VARIANTS = ("ForceSight", "w/o forces", "w/o augmentation", "w/o pre-training")


@pytest.fixture(scope="module")
def quick_table(tmp_path_factory):
  root = tmp_path_factory.mktemp("table2")
  data_dir = data_fixtures.write_tiny_run_dataset(root / "data")
  run = data_fixtures.TINY_RUN  # test_rollout's run: its train step and rollout are in the cache
  settings = dict(table2.QUICK, model_config="", data_dir=os.fspath(data_dir),
                  tasks="pick_apple,open_drawer", steps=run["train_steps"],
                  batch_size=run["batch_size"], trials=2, num_envs=run["num_envs"],
                  max_seconds=run["rollout_steps"] * env_lib.EnvConfig().ctrl_dt, seed=0,
                  videos=run["videos"], pretrained_npz="", prompt_embeddings="",
                  variants=",".join(QUICK_VARIANTS))
  out = os.fspath(root / "out")
  rows = table2.run(out, quick=True, settings=settings)
  return out, rows


def test_every_row_and_column(quick_table):
  out, rows = quick_table
  names = [r["variant"] for r in rows]
  assert names == list(QUICK_VARIANTS) + ["train-mean baseline"]
  for r in rows[:-1]:
    assert r["closed_loop"]["trials"] == 2 * 2  # trials x tasks
    lo, hi = r["closed_loop"]["wilson"]
    assert 0.0 <= lo <= r["closed_loop"]["rate"] <= hi <= 1.0
    assert r["offline"]["fingertip_distance"] > 0 and r["init"] == "random"
    assert r["closed_loop"]["goal_fingertip_dist"] > 0  # every step moved, none is the expert
  # "w/o forces" is the ForceSight model: identical offline columns.
  assert rows[0]["offline"] == rows[1]["offline"]
  # Without an .npz, "w/o pre-training" is ForceSight's config: its run and rollouts, reused.
  fs, no_pretraining = rows[0], rows[names.index("w/o pre-training")]
  assert no_pretraining["same_as"] == "ForceSight" and fs["same_as"] is None
  assert no_pretraining["closed_loop"] == fs["closed_loop"]
  assert no_pretraining["offline"] == fs["offline"]
  assert not os.path.exists(os.path.join(out, "runs", "no_pretraining"))
  table = open(os.path.join(out, "table.md")).read()
  table_lines = [l for l in table.splitlines() if l.startswith("| ")]
  assert len(table_lines) == len(rows) + 1 and "randomly initialised" in table  # header + rows
  assert os.path.getsize(os.path.join(out, "table2.png")) > 1000
  results = json.load(open(os.path.join(out, "results.json")))
  assert results["paired_forces"]["episodes"] == 4
  assert rows[0]["paired_with_forcesight"] is None and rows[-1]["paired_with_forcesight"] is None
  for r in rows[1:-1]:
    p = r["paired_with_forcesight"]
    assert p["episodes"] == 4 and p["both"] + p["only_first"] == rows[0]["closed_loop"]["successes"]
    assert p["both"] + p["only_second"] == r["closed_loop"]["successes"]
  assert "sign test p" in table and "on-policy goal dist" in table
  videos = os.listdir(os.path.join(out, "closed_loop", "ForceSight", "videos"))
  assert len([v for v in videos if v.endswith(".mp4")]) == 2


def test_rows_of_one_architecture_share_a_rollout():
  from envs import episodes as episodes_lib
  keys = {}
  for name, _, overrides in table2.VARIANTS:
    config = table2.base_config("", quick=True)
    config.model.pretrained_npz = "augreg.npz"  # as in a full run
    table2.apply_overrides(config, overrides)
    keys[name] = episodes_lib.architecture_key(config.model)
  shared = {n for n in keys if keys[n] == keys["ForceSight"]}
  assert shared == {"ForceSight", "w/o forces", "w/o augmentation", "w/o pre-training"}
  assert keys["w/o depth"] != keys["w/o text cond."]


def test_paired_episodes_share_initial_conditions(quick_table):
  out, _ = quick_table
  read = lambda name: [json.loads(l) for l in open(os.path.join(out, "closed_loop", name,
                                                                "episodes.jsonl"))]
  with_forces, without = read("ForceSight"), read("wo_forces")
  assert [r["episode_id"] for r in with_forces] == [r["episode_id"] for r in without]


def test_precomputed_prompt_embeddings_round_trip(tmp_path):
  from envs import prompts as prompts_lib
  from experiments import evaluate_policy
  from fsjax.models import text
  config = table2.base_config("", quick=True)
  path = os.fspath(tmp_path / "prompts.npz")
  prompts = prompts_lib.task_prompts()
  assert evaluate_policy.write_prompt_embeddings(path, config.text, prompts) == len(prompts)
  stored = evaluate_policy.PrecomputedTextEncoder(path, config.text)
  tokens, mask = stored.encode(prompts[:3])
  direct_tokens, direct_mask = text.build_text_encoder(config.text).encode(prompts[:3])
  assert (mask == direct_mask).all()
  assert abs(tokens - direct_tokens).max() < 1e-6
  with pytest.raises(KeyError, match="not in the precomputed"):
    stored.encode(["make coffee, brew"])
  other = config.copy_and_resolve_references()
  other.text.max_length = 16
  with pytest.raises(ValueError, match="length"):
    evaluate_policy.PrecomputedTextEncoder(path, other.text)


def test_a_generated_dataset_is_reused_only_with_its_settings(tmp_path):
  """--out's dataset is reused when it was made with the requested settings (one made before a
  setting existed had that setting's default), and is a clear error otherwise."""
  import dataclasses
  from envs import generate
  folder = tmp_path / generate.DATASET_NAME / "1.0.0"
  folder.mkdir(parents=True)
  (folder / "dataset_info.json").write_text("{}")
  made = dataclasses.asdict(generate.GenerateConfig(episodes=12))
  del made["lighting_jitter"]  # a dataset from before the setting
  (folder / "metadata.json").write_text(json.dumps({"generate_config": made}))
  assert table2._generate_once(generate, tmp_path, generate.GenerateConfig(episodes=12)) == folder
  with pytest.raises(ValueError, match=r"other settings \(\['lighting_jitter'\]\)"):
    table2._generate_once(generate, tmp_path,
                          generate.GenerateConfig(episodes=12, lighting_jitter=0.5))


def test_sign_test_known_values():
  assert table2.sign_test_p(0, 0) == 1.0
  assert table2.sign_test_p(0, 5) == pytest.approx(0.0625)   # 2 / 2^5
  assert table2.sign_test_p(3, 10) == pytest.approx(0.0923, abs=1e-4)
  assert table2.sign_test_p(10, 3) == table2.sign_test_p(3, 10)
  assert table2.sign_test_p(4, 4) == 1.0


def test_lighting_jitter_is_for_a_generated_dataset(tmp_path):
  settings = dict(table2.QUICK, model_config="", data_dir=os.fspath(tmp_path), lighting_jitter=0.3,
                  steps=1, batch_size=1, tasks="all", seed=0, videos=0, pretrained_npz="",
                  prompt_embeddings="", variants="ForceSight")
  with pytest.raises(ValueError, match="applies to a generated dataset"):
    table2.run(os.fspath(tmp_path / "out"), quick=True, settings=settings)
  assert 0.0 < table2.DEFAULT_LIGHTING_JITTER < 1.0
