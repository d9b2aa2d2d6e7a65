"""Dataset schema, atomic writer and grain reader (fsjax/data/); colour jitter: test_augment.py."""
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest
from PIL import Image

from fsjax import text_prompts
from fsjax.configs import tiny
from fsjax.data import pipeline, schema, writer

sys.path.insert(0, os.path.dirname(__file__))
import data_fixtures  # noqa: E402

TRAIN_32, TRAIN_64 = 30, 12


def _written(num_examples, size, seed=0):
  """(split, scene_seed) -> example as written, for every split of a synthetic dataset."""
  out = {}
  held_out = data_fixtures.eval_split_size(num_examples)
  for split, n in (("train", num_examples), ("val", held_out), ("test", held_out)):
    for _, ex in data_fixtures.split_examples(split, n, size, seed):
      out[(split, int(ex["scene_seed"]))] = ex
  return out


@pytest.fixture(scope="module")
def ds32(tmp_path_factory):
  return data_fixtures.write_synthetic_dataset(tmp_path_factory.mktemp("d32"), TRAIN_32, 32, seed=0)


@pytest.fixture(scope="module")
def ds64(tmp_path_factory):
  return data_fixtures.write_synthetic_dataset(tmp_path_factory.mktemp("d64"), TRAIN_64, 64, seed=1)


def _config(data_dir, image_size, batch_size=4, seed=0):
  c = tiny.get_config()
  c.data.data_dir = os.fspath(data_dir)
  c.model.image_size = image_size
  c.data.batch_size = batch_size
  c.data.num_threads = 2
  c.seed = seed
  return c


def _rows(batch):
  n = len(batch["valid"])
  return [{k: v[i] for k, v in batch.items()} for i in range(n) if batch["valid"][i]]


# ----------------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("fixture,num_examples,size,seed", [("ds32", TRAIN_32, 32, 0),
                                                           ("ds64", TRAIN_64, 64, 1)])
def test_read_back_exactly(request, fixture, num_examples, size, seed):
  config = _config(request.getfixturevalue(fixture), size)
  expected = _written(num_examples, size, seed)
  for split in ("train", "val", "test"):
    dataset, info = pipeline.load_split(config, split, train=False)
    rows = [r for b in pipeline.iterate(dataset, config) for r in _rows(b)]
    assert len(rows) == info.num_examples[split] == sum(s == split for s, _ in expected)
    assert len({int(r["scene_seed"]) for r in rows}) == len(rows)
    for row in rows:
      ex = expected[(split, int(row["scene_seed"]))]
      np.testing.assert_array_equal(row["rgb"], ex["rgb"])  # PNG is lossless
      for k in schema.NUMERIC_FIELDS:
        np.testing.assert_array_equal(row[k], ex[k], err_msg=k)
        assert row[k].dtype == schema.NUMERIC_FIELDS[k][2], k
      assert info.prompts[row["prompt_id"]] == ex["prompt"]
      assert info.tasks[row["task_id"]] == ex["task"]


def test_dataset_info_and_metadata(ds32):
  _, info = pipeline.open_dataset(_config(ds32, 32))
  expected = _written(TRAIN_32, 32)
  assert info.prompts == tuple(sorted({e["prompt"] for e in expected.values()}))
  assert info.tasks == tuple(sorted(data_fixtures.TASK_PRIMITIVES))
  held_out = data_fixtures.eval_split_size(TRAIN_32)
  assert info.num_examples == {"train": TRAIN_32, "val": held_out, "test": held_out}
  assert info.image_size == (32, 32)
  assert info.metadata["unseen_tasks"] == ["turn off the light switch"]
  assert info.metadata["generator"] == "tests.data_fixtures"


def test_batch_shapes_and_dtypes(ds32):
  config = _config(ds32, 32, batch_size=5)
  batch = next(pipeline.iterate(pipeline.load_split(config, "train")[0], config))
  shapes = {"rgb": ((5, 32, 32, 3), np.uint8), "depth": ((5, 32, 32), np.float32),
            "intrinsics": ((5, 4), np.float32), "prompt_id": ((5,), np.int32),
            "task_id": ((5,), np.int32), "primitive_index": ((5,), np.int32),
            "goal_fingertips": ((5, 2, 3), np.float32), "goal_applied_force": ((5, 3), np.float32),
            "goal_grip_force": ((5,), np.float32), "fingertips": ((5, 2, 3), np.float32),
            "applied_force": ((5, 3), np.float32), "grip_force": ((5,), np.float32),
            "episode_id": ((5,), np.int64), "scene_seed": ((5,), np.int64), "valid": ((5,), bool)}
  assert {k: (v.shape, v.dtype) for k, v in batch.items()} == {
      k: (s, np.dtype(d)) for k, (s, d) in shapes.items()}
  assert batch["valid"].all()


def test_resize_path(ds64):
  config = _config(ds64, 32)
  dataset, info = pipeline.load_split(config, "train", train=False)
  assert info.image_size == (64, 64)
  expected = _written(TRAIN_64, 64, seed=1)
  for row in _rows(next(pipeline.iterate(dataset, config))):
    ex = expected[("train", int(row["scene_seed"]))]
    assert row["rgb"].shape == (32, 32, 3) and row["depth"].shape == (32, 32)
    ref_rgb = np.asarray(Image.fromarray(ex["rgb"]).resize((32, 32), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(row["rgb"], ref_rgb)
    # Nearest at half-pixel centres: output pixel i samples input pixel 2i + 1, holes stay 0.
    np.testing.assert_array_equal(row["depth"], ex["depth"][1::2, 1::2])
    fx, fy, cx, cy = ex["intrinsics"]
    np.testing.assert_allclose(row["intrinsics"], [fx / 2, fy / 2, (cx + .5) / 2 - .5,
                                                   (cy + .5) / 2 - .5], rtol=1e-6)
  # A point seen at pixel-centre u in the 64 image lands at the centre of the block it maps into.
  ex = {"rgb": np.zeros((64, 64, 3), np.uint8), "depth": np.ones((64, 64), np.float32),
        "intrinsics": np.array([50., 50., 31.5, 31.5], np.float32)}
  small = pipeline.resize_example(ex, 32)
  np.testing.assert_allclose(small["intrinsics"][2:], [15.5, 15.5])  # the image centre both times
  big = pipeline.resize_example(ex, 128)
  assert big["rgb"].shape == (128, 128, 3) and big["depth"].shape == (128, 128)
  # Non-square storage (e.g. 640x480 originals) is squashed; each axis scales on its own.
  wide = {"rgb": np.zeros((48, 64, 3), np.uint8), "depth": np.ones((48, 64), np.float32),
          "intrinsics": np.array([64., 48., 31.5, 23.5], np.float32)}
  square = pipeline.resize_example(wide, 16)
  assert square["rgb"].shape == (16, 16, 3) and square["depth"].shape == (16, 16)
  np.testing.assert_allclose(square["intrinsics"], [16., 16., 7.5, 7.5])


# ----------------------------------------------------------------------------------- validation
def _good_example():
  return data_fixtures.synthetic_example(np.random.default_rng(0), 0, 16)


@pytest.mark.parametrize("field,value,message", [
    ("goal_fingertips", np.zeros((3, 2), np.float32), "shape"),
    ("applied_force", np.array([0.0, np.nan, 1.0], np.float32), "non-finite"),
    ("grip_force", np.float32(np.inf), "non-finite"),
    ("depth", np.zeros((16, 15), np.float32), "shape"),
    ("depth", -np.ones((16, 16), np.float32), "negative"),
    ("rgb", np.zeros((16, 16, 3), np.float32), "dtype"),
    ("rgb", np.zeros((16, 16), np.uint8), "shape"),
    ("episode_id", 1.5, "dtype"),
    ("intrinsics", np.zeros(4, np.float32), "focal"),
    ("prompt", "", "empty"),
    ("prompt", "pick up the apple, lift", "is not its task and primitive"),
])
def test_validation_names_example_and_field(field, value, message):
  example = _good_example()
  example[field] = value
  with pytest.raises(ValueError, match=rf"example 'ep3/7', field '{field}': .*{message}"):
    schema.validate_example(example, "ep3/7")


def test_validation_missing_unknown_and_size():
  example = _good_example()
  del example["goal_grip_force"]
  with pytest.raises(ValueError, match=r"example 'k', field 'goal_grip_force': missing"):
    schema.validate_example(example, "k")
  with pytest.raises(ValueError, match=r"field 'extra': unknown"):
    schema.validate_example(dict(_good_example(), extra=1), "k")
  with pytest.raises(ValueError, match=r"field 'rgb': shape \(16, 16, 3\), expected \(32, 32, 3\)"):
    schema.validate_example(_good_example(), "k", image_size=32)
  out = schema.validate_example(dict(_good_example(), grip_force=2.0, episode_id=3,
                                     rgb=schema.encode_png(_good_example()["rgb"])), "k")
  assert out["grip_force"].dtype == np.float32 and out["episode_id"].dtype == np.int64
  np.testing.assert_array_equal(out["rgb"], _good_example()["rgb"])


def test_primitive_prompt_is_the_originals_format():
  assert text_prompts.primitive_prompt("pick up the apple", "grasp") == "pick up the apple, grasp"
  example = _good_example()
  assert example["prompt"] == f"{example['task']}, {example['primitive']}"


def test_writer_rejects_bad_example_before_writing(tmp_path):
  examples = data_fixtures.split_examples("train", 4, 16, 0)
  examples[2][1]["fingertips"][0, 1] = np.nan
  with pytest.raises(ValueError, match=r"example 'train/train_00002', field 'fingertips'"):
    writer.write_dataset(tmp_path, "bad", {"train": lambda: examples}, 16)
  assert [p.name for p in tmp_path.iterdir()] == []


# ----------------------------------------------------------------------------------- atomicity
def test_crash_mid_split_leaves_no_dataset(tmp_path):
  def crashing():
    yield from data_fixtures.split_examples("train", 5, 16, 0)
    raise RuntimeError("simulated crash")
  splits = {"test": lambda: data_fixtures.split_examples("test", 3, 16, 0), "train": crashing}
  with pytest.raises(RuntimeError, match="simulated crash"):
    writer.write_dataset(tmp_path, "forcesight_sim", splits, 16)
  assert list(tmp_path.iterdir()) == []
  with pytest.raises(FileNotFoundError, match="no complete tfds dataset"):
    pipeline.resolve_dataset_dir(os.fspath(tmp_path), "forcesight_sim")


def test_killed_writer_leftovers_are_ignored_then_removed(tmp_path):
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  leftover = tmp_path / f".incomplete-forcesight_sim-{dead.pid}-abc123"
  (leftover / "forcesight_sim" / "1.0.0").mkdir(parents=True)
  (leftover / "forcesight_sim" / "1.0.0" / "dataset_info.json").write_text("{}")
  with pytest.raises(FileNotFoundError):
    pipeline.resolve_dataset_dir(os.fspath(tmp_path), "forcesight_sim")
  path = data_fixtures.write_synthetic_dataset(tmp_path, 4, 16)
  assert not leftover.exists()
  assert pipeline.resolve_dataset_dir(os.fspath(tmp_path), "forcesight_sim") == path
  with pytest.raises(FileExistsError):
    data_fixtures.write_synthetic_dataset(tmp_path, 4, 16)


def test_write_leaves_nothing_in_the_temp_dir(tmp_path, monkeypatch):
  temp = tmp_path / "temp"
  temp.mkdir()
  monkeypatch.setattr(tempfile, "tempdir", os.fspath(temp))
  data_fixtures.write_synthetic_dataset(tmp_path / "out", 4, 16)
  assert list(temp.iterdir()) == []


def test_overwrite_replaces_the_dataset(tmp_path):
  data_fixtures.write_synthetic_dataset(tmp_path, 4, 16, seed=0)
  config = _config(tmp_path, 16)
  assert pipeline.open_dataset(config)[1].num_examples["train"] == 4
  splits = {"train": lambda: data_fixtures.split_examples("train", 6, 16, 0)}
  path = writer.write_dataset(tmp_path, "forcesight_sim", splits, 16, overwrite=True)
  assert sorted(p.name for p in tmp_path.iterdir()) == ["forcesight_sim"]
  assert sorted(p.name for p in path.parent.iterdir()) == ["1.0.0"]
  assert pipeline.open_dataset(config)[1].num_examples == {"train": 6}


def test_missing_dir_and_split_messages(ds32, tmp_path):
  with pytest.raises(FileNotFoundError, match=r"does not exist; .* holds: "):
    pipeline.load_split(_config(tmp_path / "nope", 32), "train")
  (tmp_path / "other").mkdir()
  with pytest.raises(FileNotFoundError, match=r"holds: other"):
    pipeline.load_split(_config(tmp_path, 32), "train")
  with pytest.raises(ValueError,
                     match=r"split 'validation' .* splits \['test', 'train', 'val'\]"):
    pipeline.load_split(_config(ds32, 32), "validation")
  with pytest.raises(ValueError, match="data_dir is empty"):
    pipeline.load_split(_config("", 32), "train")


# ----------------------------------------------------------------------------------- order
def _seeds(config, steps, start_step=0):
  dataset, _ = pipeline.load_split(config, "train")
  it = pipeline.iterate(dataset, config, start_step)
  return [next(it)["scene_seed"].tolist() for _ in range(steps)]


def test_shuffle_is_seeded_and_reshuffles_every_epoch(ds32):
  steps_per_epoch = TRAIN_32 // 5
  config = _config(ds32, 32, batch_size=5, seed=3)
  order = _seeds(config, 2 * steps_per_epoch)
  assert order == _seeds(config, 2 * steps_per_epoch)
  epoch0 = sum(order[:steps_per_epoch], [])
  epoch1 = sum(order[steps_per_epoch:], [])
  assert sorted(epoch0) == sorted(epoch1) == list(range(1000, 1000 + TRAIN_32))
  assert epoch0 != epoch1
  assert epoch0 != sorted(epoch0)
  assert order != _seeds(_config(ds32, 32, batch_size=5, seed=4), 2 * steps_per_epoch)


def test_resume_sees_the_same_batches(ds32):
  config = _config(ds32, 32, batch_size=4, seed=7)
  uninterrupted = _seeds(config, 12)
  assert _seeds(config, 5, start_step=7) == uninterrupted[7:]
  # grain's own iterator state round-trips too.
  dataset, _ = pipeline.load_split(config, "train")
  it = pipeline.iterate(dataset, config)
  for _ in range(4):
    next(it)
  state = it.get_state()
  resumed = pipeline.iterate(dataset, config)
  resumed.set_state(state)
  assert [next(resumed)["scene_seed"].tolist() for _ in range(3)] == uninterrupted[4:7]


def test_worker_processes_read_the_same_batches_in_order(ds32):
  config = _config(ds32, 32, batch_size=4, seed=7)
  threads_only = _seeds(config, 9)
  dataset, _ = pipeline.load_split(config, "train")
  it = pipeline.iterate(dataset, config, start_step=2, worker_processes=2)
  try:
    batches = [next(it) for _ in range(7)]
  finally:
    it.close()
  assert [b["scene_seed"].tolist() for b in batches] == threads_only[2:]
  reference = pipeline.iterate(dataset, config, start_step=2)
  for got, want in zip(batches, (next(reference) for _ in range(7))):
    assert got.keys() == want.keys()
    for k in want:
      np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  with pytest.raises(ValueError, match="worker_processes must be >= 0"):
    pipeline.iterate(dataset, config, worker_processes=-1)


def test_last_eval_batch_is_padded_with_valid_mask(ds32):
  config = _config(ds32, 32, batch_size=4)
  dataset, info = pipeline.load_split(config, "test")
  batches = list(pipeline.iterate(dataset, config))
  count = info.num_examples["test"]
  assert len(batches) == -(-count // 4)
  assert all(b["rgb"].shape == (4, 32, 32, 3) for b in batches)
  valid = np.concatenate([b["valid"] for b in batches])
  assert valid.sum() == count and valid[:count].all()
  last = batches[-1]
  real = count % 4
  assert last["valid"].tolist() == [True] * real + [False] * (4 - real)
  for k, v in last.items():
    if k != "valid":
      np.testing.assert_array_equal(v[real:], np.broadcast_to(v[real - 1], v[real:].shape))


def test_input_benchmark_prints_a_row_per_setting(ds32):
  out = subprocess.run(
      [sys.executable, "-m", "experiments.bench_input", f"--data_dir={ds32}", "--batch_size=4",
       "--worker_processes=0,2", "--threads=1,2", "--device_prefetch=0,2", "--batches=3",
       "--warmup=1", "--repeats=1"],
      cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), capture_output=True,
      text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  rows = [line.split("|")[1:-1] for line in out.stdout.splitlines() if line.startswith("| ")][1:]
  assert [tuple(int(x) for x in r[:3]) for r in rows] == [
      (p, t, d) for p in (0, 2) for t in (1, 2) for d in (0, 2)]
  assert all(float(r[3].replace(",", "")) > 0 for r in rows), out.stdout
