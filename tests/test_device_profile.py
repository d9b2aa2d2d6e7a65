"""The profile summary: categories, per-step times and shares, from synthetic and real traces."""
import gzip
import json

import jax
import jax.numpy as jp
import pytest

from experiments import device_profile


def test_categories_of_gpu_kernel_names():
  assert device_profile.category("sm90_xmma_gemm_bf16bf16_bf16f32") == "matmul"
  assert device_profile.category("cudnn_infer_conv2d_nhwc") == "convolution"
  assert device_profile.category("loop_multiply_fusion") == "elementwise fusion"
  assert device_profile.category("input_reduce_fusion_3") == "reduction fusion"
  assert device_profile.category("Memcpy DtoD") == "copy / transpose"
  assert device_profile.category("ncclDevKernel_AllReduce_Sum_f32") == "collective"
  assert device_profile.category("KernelLaunch") == "other"


def _write_trace(path, events):
  meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": meta + events}, f)


def test_device_events_are_summed_per_step(tmp_path):
  path = tmp_path / "perfetto_trace.json.gz"
  gemm = lambda ts: {"ph": "X", "pid": 1, "tid": 7, "name": "sm90_xmma_gemm", "ts": ts,
                     "dur": 3000.0, "args": {"hlo_op": "dot.1"}}
  fusion = lambda ts: {"ph": "X", "pid": 1, "tid": 8, "name": "loop_add_fusion", "ts": ts,
                       "dur": 1000.0}
  host = {"ph": "X", "pid": 2, "tid": 3, "name": "PjitFunction(step)", "ts": 0.0, "dur": 99999.0}
  _write_trace(path, [gemm(0.0), gemm(5000.0), fusion(3000.0), fusion(9000.0), host])
  categories, ops, source = device_profile.op_table(str(path), steps=2)
  assert source == "device streams"  # the host's dispatch event is not device time
  assert categories == [["matmul", "3.00", "75.0%"], ["elementwise fusion", "1.00", "25.0%"]]
  assert ops[0] == ["sm90_xmma_gemm (dot.1)", "matmul", "3.00", "75.0%"]
  assert ops[1] == ["loop_add_fusion", "elementwise fusion", "1.00", "25.0%"]


def test_nested_events_count_only_their_own_time(tmp_path):
  path = tmp_path / "perfetto_trace.json.gz"
  meta = [{"ph": "M", "name": "thread_name", "pid": 5, "tid": 1, "args": {"name": "tf_XLAEigen"}}]
  executor = {"ph": "X", "pid": 5, "tid": 1, "name": "ThunkExecutor::Execute", "ts": 0.0,
              "dur": 10000.0}
  conv = {"ph": "X", "pid": 5, "tid": 1, "name": "convolution.3", "ts": 1000.0, "dur": 6000.0}
  convert = {"ph": "X", "pid": 5, "tid": 1, "name": "select_convert_fusion", "ts": 7000.0,
             "dur": 2000.0}
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": meta + [executor, conv, convert]}, f)
  categories, _, source = device_profile.op_table(str(path), steps=1)
  assert source.startswith("XLA runtime threads")
  assert dict((c, ms) for c, ms, _ in categories) == {"convolution": "6.00",
                                                      "elementwise fusion": "2.00",
                                                      "other": "2.00"}


def test_a_trace_without_ops_is_a_clear_error(tmp_path):
  path = tmp_path / "perfetto_trace.json.gz"
  _write_trace(path, [])
  with pytest.raises(RuntimeError, match="no timed op"):
    device_profile.op_table(str(path), steps=1)


def test_a_real_cpu_trace_is_summarised(tmp_path):
  f = jax.jit(lambda a: jax.nn.gelu(a @ a).sum())
  a = jp.ones((256, 256))
  out = [f(a)]

  def call():
    out[0] = f(a)
  call()
  categories, ops, _ = device_profile.profile(call, lambda: jax.block_until_ready(out[0]),
                                              steps=2, log_dir=str(tmp_path))
  assert ops and categories
  assert abs(sum(float(c[2].rstrip("%")) for c in categories) - 100) < 0.5
  assert all(float(c[1]) >= 0 for c in categories)
