"""A small synthetic dataset in the fsjax schema, for tests of anything that reads datasets.

`write_synthetic_dataset(dir, num_examples, image_size, seed)` writes split 'train' with
`num_examples` examples and splits 'val' and 'test' with max(2, num_examples // 3) each, named
'forcesight_sim' (the default `config.data.name`), and returns the dataset folder.
`synthetic_example(rng, i, ...)` makes one example, so tests can compare what they read with what
was written.

`TINY_RUN` is the one tiny train-then-roll-out run that test_rollout and test_table2 both make.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from fsjax import text_prompts
from fsjax.data import writer

TASK_PRIMITIVES = {
    "pick up the apple": ("approach", "grasp", "lift"),
    "open the drawer": ("approach", "grasp", "pull", "ungrasp"),
    "turn off the light switch": ("approach", "push"),
}
DATASET_NAME = "forcesight_sim"

# Dataset, batch, train steps, envs, control steps and videos of the tiny run. Both modules must
# use exactly these, so that the second one's train step and closed-loop rollout come from the
# run's compilation cache: each takes one to two minutes to compile on CI.
TINY_RUN = dict(num_examples=12, image_size=32, batch_size=4, train_steps=6, num_envs=2,
                rollout_steps=4, videos=2)


def write_tiny_run_dataset(directory):
  return write_synthetic_dataset(directory, num_examples=TINY_RUN["num_examples"],
                                 image_size=TINY_RUN["image_size"])


def synthetic_example(rng: np.random.Generator, index: int, image_size: int) -> dict:
  """One example with plausible ranges: a textured image, depth 0.1-1 m with holes, forces in N."""
  task = list(TASK_PRIMITIVES)[index % len(TASK_PRIMITIVES)]
  primitives = TASK_PRIMITIVES[task]
  primitive_index = (index // len(TASK_PRIMITIVES)) % len(primitives)
  s = image_size
  yy, xx = np.mgrid[0:s, 0:s]
  rgb = np.stack([(xx * 255) // max(s - 1, 1), (yy * 255) // max(s - 1, 1),
                  rng.integers(0, 256, (s, s))], axis=-1).astype(np.uint8)
  depth = rng.uniform(0.1, 1.0, (s, s)).astype(np.float32)
  depth[rng.random((s, s)) < 0.05] = 0.0
  centre = rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.6]).astype(np.float32)
  half = np.array([0.04, 0.0, 0.0], np.float32)
  scale = s / 640.0  # D405 640x480 intrinsics, squashed to a square image.
  return {
      "rgb": rgb,
      "depth": depth,
      "prompt": text_prompts.primitive_prompt(task, primitives[primitive_index]),
      "task": task,
      "primitive": primitives[primitive_index],
      "primitive_index": np.int32(primitive_index),
      "goal_fingertips": np.stack([centre - half, centre + half]),
      "goal_applied_force": rng.normal(0, 2, 3).astype(np.float32),
      "goal_grip_force": np.float32(rng.uniform(0, 10)),
      "fingertips": np.stack([centre - half, centre + half]) + np.float32(0.02),
      "applied_force": rng.normal(0, 1, 3).astype(np.float32),
      "grip_force": np.float32(rng.uniform(0, 5)),
      "intrinsics": np.array([431.125 * scale, 430.667 * s / 480.0, 311.508 * scale,
                              237.872 * s / 480.0], np.float32),
      "episode_id": np.int64(index // 3),
      "scene_seed": np.int64(1000 + index),
  }


SPLIT_STREAMS = {"train": 0, "test": 1, "val": 2}  # each split's own random stream


def split_examples(split: str, num_examples: int, image_size: int, seed: int) -> list[tuple]:
  """The (key, example) pairs of one split, reproducible from (split, seed)."""
  rng = np.random.default_rng([seed, SPLIT_STREAMS[split]])
  return [(f"{split}_{i:05d}", synthetic_example(rng, i, image_size)) for i in range(num_examples)]


def eval_split_size(num_examples: int) -> int:
  return max(2, num_examples // 3)


def write_synthetic_dataset(directory, num_examples: int, image_size: int, seed: int = 0,
                            metadata: Optional[dict] = None):
  """`metadata` joins the dataset's (e.g. a `generate_config`, for code that needs one)."""
  sizes = {"train": num_examples, "val": eval_split_size(num_examples),
           "test": eval_split_size(num_examples)}
  splits = {name: (lambda name=name, n=n: split_examples(name, n, image_size, seed))
            for name, n in sizes.items()}
  return writer.write_dataset(
      directory, DATASET_NAME, splits, image_size, description="synthetic test data",
      metadata={"generator": "tests.data_fixtures", "seed": seed,
                "unseen_tasks": ["turn off the light switch"], **(metadata or {})})
