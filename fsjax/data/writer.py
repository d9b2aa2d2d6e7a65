"""Writes datasets in the fsjax schema as tfds array_record, atomically.

Everything is built under a private `.incomplete-<name>-<pid>-<uuid>` folder beside the target and
renamed to `<out_dir>/<name>/<version>` only after every split has been written, so a dataset
folder that exists is always complete. A writer that is killed leaves its private folder behind;
readers never look at dot-folders, and the next write of the same name removes folders whose
process is gone.

Besides tfds's own files, `metadata.json` (tfds MetadataDict) holds the caller's `metadata` plus
`prompts` and `tasks` (the vocabularies: the caller's lists first, then any other value seen in any
split, sorted), `image_size` [H, W], `num_examples` per split and `schema`.
"""
from __future__ import annotations

import os
import re
import shutil
import uuid
from typing import Any, Callable, Iterable

import tensorflow_datasets as tfds
from absl import logging
from etils import epath

from fsjax.data import schema

SCHEMA_VERSION = 1
ExampleStream = Callable[[], Iterable[tuple[Any, dict]]]
_INCOMPLETE = ".incomplete-"


def _process_alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


def _remove_abandoned(out_dir: epath.Path, name: str) -> None:
  """Removes private folders left by killed writers of `name` (their process no longer exists)."""
  pattern = re.compile(re.escape(f"{_INCOMPLETE}{name}-") + r"(\d+)-[0-9a-f]+$")
  for child in out_dir.iterdir():
    match = pattern.match(child.name)
    if match and int(match.group(1)) != os.getpid() and not _process_alive(int(match.group(1))):
      logging.info("Removing an abandoned partial dataset: %s", child)
      shutil.rmtree(child, ignore_errors=True)


def _merged_vocabulary(given, seen: set[str]) -> list[str]:
  given = [str(v) for v in (given or [])]
  return given + sorted(seen - set(given))


class _LocalDatasetInfo(tfds.core.DatasetInfo):
  """A DatasetInfo that never looks for the dataset on GCS.

  tfds calls `initialize_from_bucket` whenever a builder's folder holds no dataset yet, as every
  write's does, and that method makes a `tempfile.mkdtemp("tfds")` folder it never removes: one
  empty folder left in the temp dir per write. These datasets are local only.
  """

  def initialize_from_bucket(self) -> None:
    pass


def _make_builder_class(name, version, image_size, description, splits, metadata, seen):
  """A GeneratorBasedBuilder for this one write; unregistered, so any number may be made."""
  hw = schema.image_hw(image_size)

  def generate(split_name, stream):
    for key, example in stream():
      example = schema.validate_example(example, f"{split_name}/{key}", image_size=hw)
      seen["prompts"].add(example["prompt"])
      seen["tasks"].add(example["task"])
      example["rgb"] = schema.encode_png(example["rgb"])
      yield key, example

  with tfds.core.registered.skip_registration():

    class Builder(tfds.core.GeneratorBasedBuilder):
      VERSION = tfds.core.Version(version)

      def _info(self):
        return _LocalDatasetInfo(
            builder=self, description=description, features=schema.features(hw),
            metadata=tfds.core.MetadataDict(metadata))

      def _split_generators(self, dl_manager):
        del dl_manager  # Nothing to download.
        return {s: self._generate_examples(s, fn) for s, fn in splits.items()}

      def _generate_examples(self, split_name, stream):
        return generate(split_name, stream)

  Builder.name = name
  Builder.__name__ = Builder.__qualname__ = f"{name}_builder"
  return Builder


def write_dataset(out_dir, name: str, splits: dict[str, ExampleStream], image_size,
                  description: str = "", version: str = "1.0.0",
                  metadata: dict | None = None, overwrite: bool = False) -> epath.Path:
  """Writes `splits` (split name -> callable returning (key, example) pairs) as one tfds dataset.

  Keys must be unique within a split (str or int). Examples follow `schema.validate_example`, rgb as
  uint8 (H, W, 3) numpy or PNG bytes at `image_size` (int or (height, width)). `metadata` must be
  JSON-serialisable. Returns `<out_dir>/<name>/<version>`, the folder that
  `tfds.builder_from_directory` reads. Raises FileExistsError if it exists and not `overwrite`.
  """
  if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
    raise ValueError(f"dataset name {name!r} must be snake_case (tfds builder names)")
  if not splits:
    raise ValueError("write_dataset needs at least one split")
  out_dir = epath.Path(out_dir)
  final = out_dir / name / version
  if final.exists() and not overwrite:
    raise FileExistsError(f"{final} already exists (pass overwrite=True to replace it)")
  out_dir.mkdir(parents=True, exist_ok=True)
  _remove_abandoned(out_dir, name)

  metadata = dict(metadata or {})
  seen = {"prompts": set(), "tasks": set()}
  builder_cls = _make_builder_class(name, version, image_size, description, splits, metadata, seen)
  private = out_dir / f"{_INCOMPLETE}{name}-{os.getpid()}-{uuid.uuid4().hex}"
  try:
    builder = builder_cls(data_dir=os.fspath(private))
    builder.download_and_prepare(
        download_dir=os.fspath(private / "downloads"), file_format="array_record")
    info = builder.info
    info.metadata.update({
        "prompts": _merged_vocabulary(metadata.get("prompts"), seen["prompts"]),
        "tasks": _merged_vocabulary(metadata.get("tasks"), seen["tasks"]),
        "image_size": list(schema.image_hw(image_size)),
        "num_examples": {s: int(info.splits[s].num_examples) for s in splits},
        "schema": SCHEMA_VERSION,
    })
    info.metadata.save_metadata(builder.data_dir)
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():  # overwrite: move the old copy aside first, so `final` is never partial.
      os.rename(final, private / "replaced")
    os.rename(builder.data_dir, final)
  finally:
    shutil.rmtree(private, ignore_errors=True)
  logging.info("Wrote dataset %s (%s)", final, dict(info.metadata["num_examples"]))
  return final
