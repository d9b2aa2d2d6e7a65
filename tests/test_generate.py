"""A tiny dataset generation: written, read back through tfds, validated; deterministic."""
import pathlib

import numpy as np
import pytest
import tensorflow_datasets as tfds

from envs import generate
from envs import tasks
from fsjax.data import schema

TINY = generate.GenerateConfig(episodes=2, test_episodes=2, val_episodes=2,
                               tasks="pick_apple,turn_off_switch", image_size=16, views=2, batch=2,
                               seconds=4.5, seed=3)


def test_bad_arguments_fail_clearly():
  with pytest.raises(ValueError, match="unknown task"):
    generate.check_config(generate.GenerateConfig(tasks="pick_moon"))
  with pytest.raises(ValueError, match="image_size"):
    generate.check_config(generate.GenerateConfig(image_size=4))
  with pytest.raises(ValueError, match="val_episodes"):
    generate.check_config(generate.GenerateConfig(val_episodes=-2))
  with pytest.raises(ValueError, match="lighting_jitter"):
    generate.check_config(generate.GenerateConfig(lighting_jitter=1.0))


def test_fingerprint_covers_what_generation_runs_and_only_that():
  root = pathlib.Path(generate.__file__).resolve().parents[1]
  names = {str(p.relative_to(root)) for p in generate.generation_sources()}
  # Every module on the generation path, through function-level imports too.
  assert {"envs/generate.py", "envs/env.py", "envs/expert.py", "envs/scene.py", "envs/tasks.py",
          "envs/camera.py", "envs/controller.py", "fsjax/data/writer.py",
          "fsjax/data/schema.py"} <= names
  # Modules that only consume the data: an edit to them keeps the cached default dataset.
  assert not names & {"envs/rollout.py", "envs/episodes.py", "envs/dagger.py", "envs/video.py",
                      "fsjax/train_lib.py"}
  assert generate.sim_fingerprint() == generate.sim_fingerprint()
  assert len(generate.sim_fingerprint()) == 12


@pytest.fixture(scope="module")
def generator():
  return generate.Generator(TINY)


@pytest.fixture(scope="module")
def train_examples(generator):
  """The train split's two episodes, generated once for the tests that read them."""
  return generator.examples(0, 2, 0)


def test_examples_are_deterministic(generator, train_examples):
  a = train_examples
  b = generator.examples(0, 2, 0)
  assert [k for k, _ in a] == [k for k, _ in b]
  for (_, x), (_, y) in zip(a, b):
    for field in ("rgb", "depth", "goal_fingertips", "goal_applied_force", "fingertips"):
      np.testing.assert_array_equal(x[field], y[field])


def test_tiny_dataset_roundtrip(tmp_path, generator):
  path = generate.generate(tmp_path, TINY, generator=generator)
  builder = tfds.builder_from_directory(str(path))
  assert set(builder.info.splits) == {"train", "val", "test"}
  episodes = {}
  for split in ("train", "val", "test"):
    source = builder.as_data_source(split)
    assert len(source) > 0
    for i in range(len(source)):
      example = schema.validate_example(source[i], i, image_size=16)
      assert example["prompt"].startswith(example["task"])
      assert example["goal_fingertips"][:, 2].min() > 0
    episodes[split] = {int(source[i]["episode_id"]) for i in range(len(source))}
  # val holds other episodes than train (of the same seen instances); none is shared.
  assert not episodes["val"] & (episodes["train"] | episodes["test"])


def test_an_empty_split_is_a_clear_error(tmp_path, generator):
  class NoTest(generate.Generator):  # the compiled generator, with every test episode failing
    def __init__(self, inner):
      self.__dict__.update(inner.__dict__)

    def examples(self, split_id, count, offset, progress=None):
      return [] if split_id == 1 else super().examples(split_id, count, offset, progress)
  with pytest.raises(RuntimeError, match="no example for the 'test' split"):
    generate.generate(tmp_path, TINY, generator=NoTest(generator))
  assert not list(tmp_path.iterdir())  # nothing half-written


# ---------------------------------------------------------------------------------------------
# DAgger labels (envs/dagger.py): the dataset's labelling rule on states the caller chooses.


@pytest.fixture(scope="module")
def labeller(generator):
  from envs import dagger
  return dagger.Labeller(generator.env, label_steps=generator.num_steps)


@pytest.fixture(scope="module")
def apple_reset(generator):
  """Episodes 0 (pick_apple) and 1 of the train split reset as generation resets them (its
  compiled program): episode 0's is the first start view of the dataset."""
  task_ids, state = generator.start_states(0, [0, 1])
  episodes = [dict(task_id=int(t), episode_id=i) for i, t in enumerate(task_ids)]
  assert episodes[0]["task_id"] == tasks.task_id("pick_apple")
  return episodes, state


def test_dagger_label_of_a_reset_state_is_the_datasets_first_view(labeller, apple_reset,
                                                                   train_examples):
  """A reset state is every episode's first start view, so its label is the generated one."""
  episodes, state = apple_reset
  labels = dict(labeller.examples(state, episodes, step=0, seed=TINY.seed))
  key, label = "dagger_0_0_0", labels["dagger_0_0_0"]
  reference = dict(train_examples)["0_0_0"]  # episode 0, primitive 0, frame 0
  for field in ("goal_fingertips", "goal_applied_force", "goal_grip_force", "fingertips",
                "applied_force", "grip_force", "intrinsics"):
    np.testing.assert_allclose(label[field], reference[field], atol=1e-4, err_msg=field)
  for field in ("prompt", "task", "primitive", "primitive_index", "episode_id", "scene_seed"):
    assert label[field] == reference[field], field
  # The generator renders from the recorded joint positions, the labeller from the state.
  assert np.abs(label["rgb"].astype(int) - reference["rgb"]).mean() < 2.0
  np.testing.assert_allclose(label["depth"], reference["depth"], atol=0.01)
  schema.validate_example(label, key, image_size=TINY.image_size)


def test_dagger_gives_no_label_to_finished_or_diverged_states(labeller, apple_reset):
  import jax.numpy as jnp
  episodes, state = apple_reset
  finished = state.replace(primitive_index=jnp.full(2, tasks.MAX_PRIMITIVES, jnp.int32))
  diverged = state.replace(diverged=jnp.asarray([True, True]))
  for bad in (finished, diverged):
    assert labeller.examples(bad, episodes, step=0, seed=TINY.seed) == []


def test_dagger_training_plan_revisits_the_train_scenes():
  from envs import dagger
  config = {"episodes": 4, "tasks": "pick_apple,turn_off_switch"}
  plan = dagger.training_plan(config, 3)
  assert [e["episode_id"] for e in plan] == [0, 1, 2]
  assert [e["task"] for e in plan] == ["pick_apple", "turn_off_switch", "pick_apple"]
  assert {e["split"] for e in plan} == {"seen"}
  with pytest.raises(ValueError, match="train episodes"):
    dagger.training_plan(config, 5)


def test_dagger_aggregate_adds_to_train_only(tmp_path):
  import json
  import os
  import sys
  sys.path.insert(0, os.path.dirname(__file__))
  import data_fixtures
  from envs import dagger
  base = data_fixtures.write_synthetic_dataset(tmp_path / "base", num_examples=6, image_size=16)
  extra = [(f"dagger_{i}", data_fixtures.synthetic_example(np.random.default_rng(i), i, 16))
           for i in range(2)]
  out = dagger.aggregate(base, extra, tmp_path / "out", info={"labelled_states": 2})
  new, old = tfds.builder_from_directory(str(out)), tfds.builder_from_directory(str(base))
  assert new.info.splits["train"].num_examples == old.info.splits["train"].num_examples + 2
  for split in ("val", "test"):
    assert new.info.splits[split].num_examples == old.info.splits[split].num_examples
  # tfds orders examples by their keys' hashes, so compare the splits as multisets.
  fingerprint = lambda e: (int(e["scene_seed"]), int(e["rgb"].astype(np.int64).sum()),
                           float(e["goal_fingertips"].sum()))
  new_train, old_train = new.as_data_source("train"), old.as_data_source("train")
  assert sorted(fingerprint(new_train[i]) for i in range(len(new_train))) == sorted(
      [fingerprint(old_train[i]) for i in range(len(old_train))] + [fingerprint(e)
                                                                    for _, e in extra])
  with open(os.path.join(out, "metadata.json")) as f:
    metadata = json.load(f)
  assert metadata["dagger_rounds"] == [dict(labelled_states=2, round=1, base_dir=str(base),
                                             added_examples=2)]
  assert metadata["seed"] == 0  # the base dataset's metadata is kept
  # A second round on the aggregated dataset keeps the first round's record and its examples.
  again = dagger.aggregate(out, extra[:1], tmp_path / "out2", info={"labelled_states": 1})
  with open(os.path.join(again, "metadata.json")) as f:
    rounds = json.load(f)["dagger_rounds"]
  assert [r["round"] for r in rounds] == [1, 2] and rounds[1]["base_dir"] == str(out)
  assert tfds.builder_from_directory(str(again)).info.splits["train"].num_examples == (
      new.info.splits["train"].num_examples + 1)
