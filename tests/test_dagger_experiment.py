"""experiments/dagger.py end to end on a tiny generated dataset: collect, aggregate, retrain, pair.

The states the policy visits need the scenes and the expert of envs.generate, so this module
generates its own (two scenes per split, 16 px) and trains the quick Table II model on it.
"""
import json
import os
import sys

import pytest
import tensorflow_datasets as tfds

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [REPO, os.path.join(REPO, "tests")]  # train.py and the test data helpers
import train  # noqa: E402
from envs import generate, tasks
from experiments import dagger, table2

SIM = generate.GenerateConfig(episodes=2, test_episodes=2, val_episodes=2,
                              tasks="pick_apple,turn_off_switch", image_size=16, views=2, batch=2,
                              seconds=4.5, seed=3)
SETTINGS = dict(dagger.QUICK, data_dir="", seed=0, collect_regrasps=0, quick=True)


@pytest.fixture(scope="module")
def dagger_round(tmp_path_factory):
  root = tmp_path_factory.mktemp("dagger")
  data_dir = os.fspath(generate.generate(root / "data", SIM))
  config = table2.base_config("", quick=True)
  config.data.data_dir = data_dir
  config.data.batch_size = 4
  config.train.num_steps = config.train.eval_every = config.train.checkpoint_every = 4
  config.eval.rollouts_per_task = 0
  workdir = os.fspath(root / "policy")
  train.train_and_evaluate(config, workdir)
  out = os.fspath(root / "round")
  return data_dir, workdir, out, dagger.run(workdir, out, dict(SETTINGS))


def _records(out, name):
  return [json.loads(l) for l in open(os.path.join(out, "closed_loop", name, "episodes.jsonl"))]


def _split_sizes(data_dir):
  builder = tfds.builder_from_directory(data_dir)
  return {name: split.num_examples for name, split in builder.info.splits.items()}


def test_labelled_states_join_the_train_split_only(dagger_round):
  data_dir, _, _, results = dagger_round
  base, round_sizes = _split_sizes(data_dir), _split_sizes(results["data_dir"])
  metadata = json.load(open(os.path.join(results["data_dir"], "metadata.json")))
  (record,) = metadata["dagger_rounds"]
  assert record["round"] == 1 and record["labelled_states"] > 0
  assert sum(record["labelled_by_primitive"].values()) == record["labelled_states"]
  assert record["added_examples"] == record["labelled_states"] * SETTINGS["repeat"]
  assert round_sizes == dict(base, train=base["train"] + record["added_examples"])
  assert metadata["generate_config"] == json.load(
      open(os.path.join(data_dir, "metadata.json")))["generate_config"]  # a further round can run


def test_both_policies_run_the_same_paired_episodes(dagger_round):
  _, _, out, results = dagger_round
  policy, retrained = results["rows"]
  assert [policy["variant"], retrained["variant"]] == ["policy", "policy + DAgger"]
  episodes = len(tasks.TASK_NAMES) * SETTINGS["trials"]
  for row in results["rows"]:
    cl = row["closed_loop"]
    assert cl["trials"] == episodes and 0 <= cl["successes"] <= episodes
    assert row["offline"]["fingertip_distance"] > 0
  pair = results["paired"]
  assert pair["episodes"] == episodes and 0.0 <= pair["sign_test_p"] <= 1.0
  ids = [sorted(r["episode_id"] for r in _records(out, name))
         for name in ("policy", "policy_DAgger")]
  assert ids[0] == ids[1] and len(ids[0]) == episodes
  table = open(os.path.join(out, "table.md")).read()
  assert table.count("\n| policy") == 2 and "sign test p" in table
  assert json.load(open(os.path.join(out, "results.json")))["paired"] == pair


def test_a_second_run_reuses_the_collected_dataset(dagger_round, monkeypatch):
  _, workdir, out, results = dagger_round
  monkeypatch.setattr(dagger, "_collect", lambda *a: pytest.fail("collected again"))
  again = dagger.run(workdir, out, dict(SETTINGS))
  assert again["data_dir"] == results["data_dir"]
  assert again["seconds"]["collect"] < 5
