"""Training batches per second from the host input pipeline alone: can it feed the GPU step?

Command (any dataset written by envs.generate or fsjax.data.original; here one at 224 px):
  python -m envs.generate --out=/tmp/data224 --episodes=10 --test_episodes=1 --val_episodes=0 \
      --image_size=224
  python -m experiments.bench_input --data_dir=/tmp/data224/forcesight_sim/1.0.0 --batch_size=96

What it times is what `train.py` takes from the loader each step: grain's worker threads (in
`--worker_processes` spawned processes, or this one) reading array_record, decoding the PNG,
checking and stacking the fields (`fsjax.data.pipeline`), then `train_lib.prefetch_to_device`
copying the batch to the device. Colour jitter runs inside the jitted step, so it is not here. A
row is the median of `--repeats` windows of `--batches` batches, after `--warmup` batches.
Compare its img/s with the step's (PERF.md): the step waits for input only where the pipeline is
slower.
"""
import os

from fsjax import _platform  # noqa: F401

from absl import app, flags

from experiments import bench_common as bc

_DATA = flags.DEFINE_string("data_dir", None, "The dataset's version folder.", required=True)
_SPLIT = flags.DEFINE_string("split", "train", "Split to read (the shuffled, repeating stream).")
_BATCH = flags.DEFINE_integer("batch_size", 96, "Examples per batch.")
_THREADS = flags.DEFINE_list("threads", ["1", "2", "4", "8"], "grain worker thread counts.")
_PROCESSES = flags.DEFINE_list("worker_processes", ["0"],
                               "grain worker process counts (0: threads in this process; each "
                               "process runs the row's threads).")
_PREFETCH = flags.DEFINE_list("device_prefetch", ["2"], "Batches copied to the device ahead.")
_BATCHES = flags.DEFINE_integer("batches", 20, "Batches per timed window.")
_WARMUP = flags.DEFINE_integer("warmup", 5, "Untimed batches first.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed windows per row.")


def batch_seconds(config, split: str, device_prefetch: int, batches: int, warmup: int,
                  repeats: int, worker_processes: int = 0) -> float:
  """Median seconds per batch of `split` that the step would receive, on the device."""
  import jax  # pylint: disable=g-import-not-at-top
  from fsjax import train_lib  # pylint: disable=g-import-not-at-top
  from fsjax.data import pipeline  # pylint: disable=g-import-not-at-top
  host, _ = pipeline.batches(config, split, worker_processes=worker_processes)
  stream = train_lib.prefetch_to_device(host, None, device_prefetch)
  try:
    # Each batch is waited for as the step would wait for it, so a window needs no sync at its end.
    return bc.time_calls(lambda: jax.block_until_ready(next(stream)), lambda: None, batches,
                         warmup, repeats)
  finally:
    host.close()


def main(argv):
  del argv
  import jax  # pylint: disable=g-import-not-at-top
  from fsjax.configs import tiny  # pylint: disable=g-import-not-at-top
  from fsjax.data import pipeline  # pylint: disable=g-import-not-at-top
  config = tiny.get_config()
  config.data.data_dir, config.data.batch_size = _DATA.value, _BATCH.value
  _, info = pipeline.open_dataset(config)
  if info.image_size[0] != info.image_size[1]:
    raise app.UsageError(f"the pipeline feeds square images; the dataset is {info.image_size}")
  config.model.image_size = info.image_size[0]  # no resize: the dataset is stored at model size
  rows = []
  for processes in (int(p) for p in _PROCESSES.value):
    for threads in (int(t) for t in _THREADS.value):
      for prefetch in (int(p) for p in _PREFETCH.value):
        config.data.num_threads = threads
        seconds = batch_seconds(config, _SPLIT.value, prefetch, _BATCHES.value, _WARMUP.value,
                                _REPEATS.value, processes)
        rows.append([processes, threads, prefetch, f"{_BATCH.value / seconds:,.0f}",
                     f"{1e3 * seconds:.1f}"])
  print(f"\nInput pipeline, {info.data_dir} ({info.image_size[0]} px, split {_SPLIT.value!r}, "
        f"{info.num_examples[_SPLIT.value]} examples), batch {_BATCH.value}, "
        f"{os.cpu_count()} host CPUs, device {bc.card_name()} ({jax.devices()[0].platform}):")
  print(bc.markdown_table(["worker processes", "grain threads", "device prefetch", "img/s",
                           "ms/batch"], rows))


if __name__ == "__main__":
  app.run(main)
