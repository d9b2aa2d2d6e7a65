"""Reads an fsjax tfds dataset into static-shape numpy batches through grain.

    dataset, info = load_split(config, "train")
    for batch in iterate(dataset, config): ...

Pipeline: array_record source -> decode / validate / resize / ids (per example) -> [train: shuffle
(config.seed, reshuffled every epoch) -> repeat forever] -> batch (train drops nothing because it
never ends; eval keeps the final partial batch, padded to batch_size by repeating its last example
with `valid` False) -> worker threads (config.data.num_threads) with a prefetch buffer of
config.data.prefetch batches -> [optionally: `worker_processes` spawned processes, each reading
every N-th batch with its own threads, taken in turn, so the stream is the same batches in the
same order].

Resuming is by step: the batched dataset is a grain MapDataset, so batch k is a pure function of
(dataset files, config.seed, batch_size, k). `iterate(dataset, config, start_step=k)` yields exactly
the batches an uninterrupted run sees from step k on. The iterator's `get_state()`/`set_state()`
(grain's checkpointable state) work as well, but the step alone is enough.

Batch keys: rgb uint8 (B,S,S,3); depth f32 (B,S,S); intrinsics f32 (B,4) at size S; prompt_id,
task_id, primitive_index int32 (B,); goal_fingertips, fingertips f32 (B,2,3); goal_applied_force,
applied_force f32 (B,3); goal_grip_force, grip_force f32 (B,); episode_id, scene_seed int64 (B,);
valid bool (B,). S = config.model.image_size.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import re
from typing import Any, Iterator

import grain
import numpy as np
import tensorflow_datasets as tfds
from absl import logging
from etils import epath
from PIL import Image

from fsjax.data import schema

_VERSION = re.compile(r"\d+\.\d+\.\d+")


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
  """What a reader needs to know without decoding examples. ids index `prompts` and `tasks`."""
  data_dir: str
  prompts: tuple[str, ...]
  tasks: tuple[str, ...]
  num_examples: dict[str, int]
  image_size: tuple[int, int]          # stored (height, width)
  metadata: dict[str, Any]

  def prompt_id(self, prompt: str) -> int:
    return _lookup(self.prompts, prompt, "prompt")

  def task_id(self, task: str) -> int:
    return _lookup(self.tasks, task, "task")


def _lookup(vocabulary, value, what):
  try:
    return vocabulary.index(value)
  except ValueError:
    raise ValueError(f"{what} {value!r} is not in the dataset's {what} vocabulary "
                     f"({len(vocabulary)} entries: {list(vocabulary)[:8]}...)") from None


def _listing(path: epath.Path) -> str:
  names = sorted(p.name for p in path.iterdir() if not p.name.startswith("."))
  return ", ".join(names) if names else "(nothing)"


def resolve_dataset_dir(data_dir: str, name: str) -> epath.Path:
  """The tfds version folder for `data_dir`, which may be that folder, `<root>/<name>` or `<root>`.

  The newest version wins. Folders starting with '.' (a writer's unfinished work) are ignored.
  """
  if not data_dir:
    raise ValueError("config.data.data_dir is empty: generate the simulated dataset first "
                     "(python -m envs.generate) or set it to a dataset folder")
  root = epath.Path(os.path.expanduser(os.fspath(data_dir)))
  if not root.is_dir():
    parent = root.parent
    there = _listing(parent) if parent.is_dir() else "(no such folder either)"
    raise FileNotFoundError(f"dataset folder {root} does not exist; {parent} holds: {there}")
  if (root / "dataset_info.json").exists():
    return root
  for folder in (root / name, root):
    if not folder.is_dir():
      continue
    versions = [v for v in folder.iterdir()
                if _VERSION.fullmatch(v.name) and (v / "dataset_info.json").exists()]
    if versions:
      return max(versions, key=lambda v: tuple(int(x) for x in v.name.split(".")))
  raise FileNotFoundError(f"no complete tfds dataset {name!r} under {root} (looked for "
                          f"{root / name}/<version>/dataset_info.json); {root} holds: "
                          f"{_listing(root)}")


def _scan_vocabularies(builder) -> tuple[list[str], list[str]]:
  """Vocabularies of a dataset whose metadata lacks them (not written by fsjax): decodes it all."""
  logging.warning("%s has no prompt/task vocabulary in metadata.json; scanning every example",
                  builder.data_dir)
  prompts, tasks = set(), set()
  for split in builder.info.splits:
    for example in builder.as_data_source(split):
      prompts.add(example["prompt"].decode())
      tasks.add(example["task"].decode())
  return sorted(prompts), sorted(tasks)


@functools.lru_cache(maxsize=8)
def _open(dataset_dir: str, info_mtime_ns: int):
  del info_mtime_ns  # Part of the cache key only: a dataset rewritten in place is reopened.
  builder = tfds.builder_from_directory(dataset_dir)
  metadata = dict(builder.info.metadata or {})
  if "prompts" in metadata and "tasks" in metadata:
    prompts, tasks = metadata["prompts"], metadata["tasks"]
  else:
    prompts, tasks = _scan_vocabularies(builder)
  rgb_shape = builder.info.features["rgb"].shape
  info = DatasetInfo(
      data_dir=dataset_dir, prompts=tuple(prompts), tasks=tuple(tasks),
      num_examples={s: int(v.num_examples) for s, v in builder.info.splits.items()},
      image_size=(int(rgb_shape[0]), int(rgb_shape[1])), metadata=metadata)
  return builder, info


def open_dataset(config) -> tuple[Any, DatasetInfo]:
  """The tfds builder and DatasetInfo for config.data (cached per folder)."""
  path = resolve_dataset_dir(config.data.data_dir, config.data.name)
  return _open(os.fspath(path), os.stat(path / "dataset_info.json").st_mtime_ns)


def resize_example(example: dict, size: int) -> dict:
  """Resizes rgb (bilinear, antialiased when shrinking) and depth (nearest) to size x size.

  Intrinsics follow the pixel-centre convention (pixel i covers [i-0.5, i+0.5]): f' = f*s and
  c' = (c+0.5)*s - 0.5 per axis, which is exact for both resamplers used here.
  """
  height, width = example["depth"].shape
  if (height, width) == (size, size):
    return example
  out = dict(example)
  out["rgb"] = np.asarray(Image.fromarray(example["rgb"]).resize(
      (size, size), resample=Image.Resampling.BILINEAR))
  rows = np.minimum(((np.arange(size) + 0.5) * height / size).astype(np.int64), height - 1)
  cols = np.minimum(((np.arange(size) + 0.5) * width / size).astype(np.int64), width - 1)
  out["depth"] = example["depth"][rows[:, None], cols[None, :]]
  fx, fy, cx, cy = example["intrinsics"]
  sx, sy = size / width, size / height
  out["intrinsics"] = np.array([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5],
                               np.float32)
  return out


def _prepare(index: int, raw: dict, *, split: str, info: DatasetInfo, size: int) -> dict:
  """One stored example -> one batch row (decoded, validated, resized, text replaced by ids)."""
  if isinstance(raw["rgb"], (bytes, bytearray)):
    raw = dict(raw, rgb=schema.decode_png(raw["rgb"]))
  example = schema.validate_example(raw, f"{split}[{index}]", image_size=info.image_size)
  example = resize_example(example, size)
  row = {k: example[k] for k in schema.NUMERIC_FIELDS}
  row["rgb"] = example["rgb"]
  row["prompt_id"] = np.int32(info.prompt_id(example["prompt"]))
  row["task_id"] = np.int32(info.task_id(example["task"]))
  return row


def _stack_padded(rows, batch_size: int) -> dict[str, np.ndarray]:
  """Stacks rows into one batch of exactly batch_size; padding repeats the last row, valid=False.

  Repeating a real row (rather than zeros) keeps padded rows finite under any loss or metric.
  """
  rows = list(rows)
  count = len(rows)
  rows += [rows[-1]] * (batch_size - count)
  batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
  batch["valid"] = np.arange(batch_size) < count
  return batch


def load_split(config, split: str, train: bool | None = None):
  """(grain.MapDataset of batches, DatasetInfo) for one split of config.data's dataset.

  `train` (default: split == config.data.train_split) gives the infinite shuffled stream; else one
  pass in stored order with a padded final batch. Raises ValueError listing the splits there are.
  """
  builder, info = open_dataset(config)
  if split not in info.num_examples:
    raise ValueError(f"split {split!r} is not in {info.data_dir}; it has splits "
                     f"{sorted(info.num_examples)}")
  if train is None:
    train = split == config.data.train_split
  batch_size = int(config.data.batch_size)
  count = info.num_examples[split]
  if count == 0 or (train and count < batch_size):
    raise ValueError(f"split {split!r} of {info.data_dir} has {count} examples; training needs "
                     f"at least batch_size={batch_size}")
  prepare = functools.partial(_prepare, split=split, info=info,
                              size=int(config.model.image_size))
  dataset = grain.MapDataset.source(builder.as_data_source(split)).map_with_index(prepare)
  stack = functools.partial(_stack_padded, batch_size=batch_size)
  if train:
    if config.data.shuffle:
      dataset = dataset.shuffle(seed=int(config.seed))  # a new permutation every epoch
    dataset = dataset.repeat().batch(batch_size, drop_remainder=True, batch_fn=stack)
  else:
    dataset = dataset.batch(batch_size, drop_remainder=False, batch_fn=stack)
  return dataset, info


def iterate(dataset, config, start_step: int = 0,
            worker_processes: int = 0) -> Iterator[dict[str, np.ndarray]]:
  """A checkpointable grain iterator over `dataset`'s batches from batch `start_step` on.

  `worker_processes` > 0 reads in that many spawned processes (grain's `mp_prefetch`): tfds's
  per-feature decoding is Python that holds the GIL, so threads alone stop scaling on a host with
  many cores (experiments/PERF.md, input pipeline). Workers take seconds to start, so train.py
  uses them for the training stream only; close the iterator (`.close()`) to stop them.
  """
  if worker_processes < 0:
    raise ValueError(f"worker_processes must be >= 0, got {worker_processes}")
  if start_step:
    dataset = dataset[int(start_step):]
  read_options = grain.ReadOptions(num_threads=int(config.data.num_threads),
                                   prefetch_buffer_size=int(config.data.prefetch))
  stream = dataset.to_iter_dataset(read_options)
  if worker_processes:
    stream = stream.mp_prefetch(grain.MultiprocessingOptions(
        num_workers=int(worker_processes), per_worker_buffer_size=int(config.data.prefetch)))
  return iter(stream)


def batches(config, split: str, start_step: int = 0, train: bool | None = None,
            worker_processes: int = 0):
  """(iterator of numpy batch dicts, DatasetInfo): `load_split` then `iterate`."""
  dataset, info = load_split(config, split, train=train)
  return iterate(dataset, config, start_step, worker_processes), info
