"""experiments/bench_infer.py's fsjax timing: latencies, the host's dispatch and the arrays a call
passes, on the tiny config (CPU)."""
import jax
import numpy as np

from experiments import bench_common, bench_infer
from fsjax.models import forcesight


def _arrays_passed(scan_blocks: bool) -> int:
  config = bench_common.load_config("tiny")
  config.model.scan_blocks = scan_blocks
  latencies, dispatch, arrays = bench_infer.fsjax_latencies(config, calls=5, warmup=1)
  assert latencies.shape == dispatch.shape == (5,)
  assert np.all(np.isfinite(latencies)) and np.all(latencies > 0) and np.all(dispatch > 0)
  params = jax.eval_shape(lambda: forcesight.init_params(config, jax.random.PRNGKey(0)))
  assert arrays == len(jax.tree.leaves(params)) + 4  # rgb, depth, prompt id, intrinsics
  return arrays


def test_fsjax_latencies_time_each_call_and_count_its_arrays():
  # scanned, each kind of a block's params is one array stacked over the blocks
  assert _arrays_passed(scan_blocks=True) < _arrays_passed(scan_blocks=False)
