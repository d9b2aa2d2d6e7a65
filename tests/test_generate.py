"""A tiny dataset generation: written, read back through tfds, validated; deterministic."""
import numpy as np
import pytest
import tensorflow_datasets as tfds

from envs import generate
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


@pytest.fixture(scope="module")
def generator():
  return generate.Generator(TINY)


def test_examples_are_deterministic(generator):
  a = generator.examples(0, 2, 0)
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
