"""The dataset example: its tfds features and the checks every example passes on write and on read.

One example is a python dict (see DESIGN.md, "Dataset example"). `validate_example` accepts it in
the writer's form (rgb as uint8 numpy or PNG bytes, text as str) and in the form that
`as_data_source` returns (decoded rgb, text as bytes, scalars as python numbers), and returns it
normalised to numpy with the canonical dtypes.
"""
from __future__ import annotations

import io
from typing import Any, Mapping

import numpy as np
import tensorflow_datasets as tfds
from PIL import Image

from fsjax.text_prompts import primitive_prompt

TEXT_FIELDS = ("prompt", "task", "primitive")

# name -> (shape, kind, canonical dtype). '?' is a size fixed by the image; kinds: 'f' any float
# dtype (cast to float32), 'i' any integer dtype.
NUMERIC_FIELDS: dict[str, tuple[tuple, str, type]] = {
    "depth": (("H", "W"), "f", np.float32),
    "primitive_index": ((), "i", np.int32),
    "goal_fingertips": ((2, 3), "f", np.float32),
    "goal_applied_force": ((3,), "f", np.float32),
    "goal_grip_force": ((), "f", np.float32),
    "fingertips": ((2, 3), "f", np.float32),
    "applied_force": ((3,), "f", np.float32),
    "grip_force": ((), "f", np.float32),
    "intrinsics": ((4,), "f", np.float32),
    "episode_id": ((), "i", np.int64),
    "scene_seed": ((), "i", np.int64),
}

FIELDS = ("rgb",) + tuple(NUMERIC_FIELDS) + TEXT_FIELDS


def image_hw(image_size) -> tuple[int, int]:
  """`image_size` as (height, width): an int means a square image."""
  if isinstance(image_size, (int, np.integer)):
    return int(image_size), int(image_size)
  height, width = (int(s) for s in image_size)
  return height, width


def features(image_size) -> tfds.features.FeaturesDict:
  """The tfds features of one example at the stored `image_size` (int or (height, width))."""
  height, width = image_hw(image_size)
  f = tfds.features
  spec = {
      "rgb": f.Image(shape=(height, width, 3), dtype=np.uint8, encoding_format="png"),
      "depth": f.Tensor(shape=(height, width), dtype=np.float32, encoding="zlib"),
  }
  for name, (shape, _, dtype) in NUMERIC_FIELDS.items():
    if name != "depth":
      spec[name] = f.Tensor(shape=shape, dtype=dtype)
  for name in TEXT_FIELDS:
    spec[name] = f.Text()
  return f.FeaturesDict(spec)


def decode_png(data: bytes) -> np.ndarray:
  with Image.open(io.BytesIO(data)) as image:
    return np.asarray(image.convert("RGB"))


def encode_png(rgb: np.ndarray) -> bytes:
  buffer = io.BytesIO()
  Image.fromarray(rgb, mode="RGB").save(buffer, format="PNG")
  return buffer.getvalue()


def _fail(key, field, message):
  raise ValueError(f"example {key!r}, field {field!r}: {message}")


def _check_rgb(key, value, image_size):
  if isinstance(value, (bytes, bytearray)):
    try:
      value = decode_png(bytes(value))
    except Exception as e:  # PIL raises several types for corrupt data.
      _fail(key, "rgb", f"bytes are not a readable PNG ({e})")
  value = np.asarray(value)
  if value.dtype != np.uint8:
    _fail(key, "rgb", f"dtype {value.dtype}, expected uint8")
  if value.ndim != 3 or value.shape[-1] != 3:
    _fail(key, "rgb", f"shape {value.shape}, expected (H, W, 3)")
  if image_size is not None and value.shape[:2] != image_hw(image_size):
    _fail(key, "rgb", f"shape {value.shape}, expected {image_hw(image_size) + (3,)}")
  return value


def _check_numeric(key, name, value, hw):
  shape, kind, dtype = NUMERIC_FIELDS[name]
  shape = tuple(hw[0] if s == "H" else hw[1] if s == "W" else s for s in shape)
  array = np.asarray(value)
  if array.dtype.kind != kind and not (kind == "i" and array.dtype.kind == "u"):
    _fail(key, name, f"dtype {array.dtype}, expected {'a float' if kind == 'f' else 'an integer'}"
          f" type ({np.dtype(dtype).name})")
  if array.shape != shape:
    _fail(key, name, f"shape {array.shape}, expected {shape}")
  if kind == "f":
    bad = ~np.isfinite(array)
    if bad.any():
      _fail(key, name, f"{int(bad.sum())} non-finite value(s) (NaN/Inf)")
  else:
    info = np.iinfo(dtype)
    if array.size and (array.min() < info.min or array.max() > info.max):
      _fail(key, name, f"value out of range for {np.dtype(dtype).name}")
  return array.astype(dtype)


def validate_example(example: Mapping[str, Any], key, image_size=None) -> dict[str, Any]:
  """Checks one example and returns it with canonical numpy dtypes (rgb decoded, text as str).

  Raises ValueError naming `key` and the offending field for a missing or unknown field, a wrong
  shape or dtype, a NaN/Inf value, negative depth, non-positive focal lengths, empty text or a
  prompt that is not `primitive_prompt(task, primitive)`.
  `image_size` (int or (height, width)), when given, is the exact stored size to expect.
  """
  if not isinstance(example, Mapping):
    raise ValueError(f"example {key!r}: expected a dict, got {type(example).__name__}")
  missing = [f for f in FIELDS if f not in example]
  if missing:
    _fail(key, missing[0], f"missing (all missing fields: {missing})")
  unknown = sorted(set(example) - set(FIELDS))
  if unknown:
    _fail(key, unknown[0], f"unknown field (expected only {list(FIELDS)})")

  out = {"rgb": _check_rgb(key, example["rgb"], image_size)}
  hw = out["rgb"].shape[:2]
  for name in NUMERIC_FIELDS:
    out[name] = _check_numeric(key, name, example[name], hw)
  if (out["depth"] < 0).any():
    _fail(key, "depth", "negative values (depth is z in metres, 0 = no return)")
  if (out["intrinsics"][:2] <= 0).any():
    _fail(key, "intrinsics", f"focal lengths must be positive, got {out['intrinsics'][:2]}")
  if out["primitive_index"] < 0:
    _fail(key, "primitive_index", f"negative ({out['primitive_index']})")
  for name in TEXT_FIELDS:
    value = example[name]
    if isinstance(value, (bytes, np.bytes_)):
      value = bytes(value).decode("utf-8")
    if not isinstance(value, str):
      _fail(key, name, f"expected text, got {type(value).__name__}")
    if not value:
      _fail(key, name, "empty text")
    out[name] = value
  expected = primitive_prompt(out["task"], out["primitive"])
  if out["prompt"] != expected:
    _fail(key, "prompt", f"{out['prompt']!r} is not its task and primitive, {expected!r}")
  return out
