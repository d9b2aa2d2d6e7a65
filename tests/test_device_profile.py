"""The profile summary: categories, per-step times and shares, from synthetic and real traces."""
import gzip
import json

import jax
import jax.numpy as jp
import pytest

from experiments import device_profile


def test_categories_of_gpu_kernel_names():
  assert device_profile.category("sm90_xmma_gemm_bf16bf16_bf16f32") == "matmul"
  assert device_profile.category("nvjet_sm90_tst_128x288_64x4_2x1_v_bz_coopA_TNT") == "matmul"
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
  categories, ops, source, scopes, kept, _ = device_profile.op_table(str(path), steps=2)
  assert kept == ""  # op_table only reads
  assert scopes == []  # no program text given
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
  categories, _, source, _, _, _ = device_profile.op_table(str(path), steps=1)
  assert source.startswith("XLA runtime threads")
  assert dict((c, ms) for c, ms, _ in categories) == {"convolution": "6.00",
                                                      "elementwise fusion": "2.00",
                                                      "other": "2.00"}


def test_a_trace_without_ops_is_a_clear_error(tmp_path):
  path = tmp_path / "perfetto_trace.json.gz"
  _write_trace(path, [])
  with pytest.raises(RuntimeError, match="no timed op"):
    device_profile.op_table(str(path), steps=1)


def test_op_names_map_to_model_scopes():
  name = "jit(step)/transpose(jvp(Net))/Transformer/encoderblock/while/body/MlpBlock_0/Dense_0/dot"
  assert device_profile.scope(name, depth=3) == "Transformer/encoderblock/MlpBlock_0 (backward)"
  assert device_profile.scope("jit(step)/jvp(Net)/head/Dense_0/add", depth=1) == "head"
  assert device_profile.scope("jit(step)/add").startswith("(outside the model")
  text = """ENTRY %main {
  %p = f32[2]{0} parameter(0)
  ROOT %loop_add_fusion.3 = f32[2]{0} fusion(%p), kind=kLoop, metadata={op_name="jit(f)/jvp(Net)/dec/ConvTranspose_1/add" source_file="x.py"}
}"""
  assert device_profile.hlo_scopes(text) == {"loop_add_fusion.3": "dec/ConvTranspose_1"}


def test_kernels_inside_a_command_buffer_are_named_by_their_category(tmp_path):
  path = tmp_path / "perfetto_trace.json.gz"
  in_buffer = lambda name, ts: {"ph": "X", "pid": 1, "tid": 7, "name": name, "ts": ts,
                                "dur": 1000.0, "args": {"hlo_op": "command_buffer_42"}}
  outside = {"ph": "X", "pid": 1, "tid": 7, "name": "k", "ts": 9e3, "dur": 1e3,
             "args": {"hlo_op": "loop_add_fusion.3"}}
  _write_trace(path, [in_buffer("loop_add_fusion_3", 0.0), in_buffer("nvjet_sm90_tst_NNT", 2e3),
                      outside])
  _, _, _, by_scope, _, _ = device_profile.op_table(
      str(path), steps=1, scopes={"loop_add_fusion.3": "dec/ConvTranspose_1"})
  assert sorted(row[0] for row in by_scope) == [
      "(in a command buffer: elementwise fusion)", "(in a command buffer: matmul)",
      "dec/ConvTranspose_1"]


def test_a_real_cpu_trace_is_summarised(tmp_path):
  import flax.linen as nn

  model = nn.Dense(256, name="head")
  a = jp.ones((256, 256))
  params = model.init(jax.random.PRNGKey(0), a)
  f = jax.jit(lambda p, a: jax.nn.gelu(model.apply(p, a)))  # one fusion, rooted in the Dense
  compiled = f.lower(params, a).compile()
  out = [compiled(params, a)]

  def call():
    out[0] = compiled(params, a)
  call()
  tables = device_profile.profile(call, lambda: jax.block_until_ready(out[0]), steps=2,
                                  log_dir=str(tmp_path), hlo_text=compiled.as_text())
  assert tables.ops and tables.categories
  for rows in (tables.categories, tables.scopes):
    assert abs(sum(float(r[-1].rstrip("%")) for r in rows) - 100) < 0.5
    assert all(float(r[1]) >= 0 for r in rows)
  assert "head" in [r[0] for r in tables.scopes]  # the Dense's own kernels, traced to its scope


def test_traces_are_kept_numbered_only_when_asked(tmp_path, monkeypatch):
  trace = tmp_path / "perfetto_trace.json.gz"
  _write_trace(trace, [])
  monkeypatch.delenv(device_profile.KEEP_TRACES_ENV, raising=False)
  assert device_profile.keep_trace(str(trace)) == ""
  monkeypatch.setenv(device_profile.KEEP_TRACES_ENV, str(tmp_path / "kept"))
  first, second = (device_profile.keep_trace(str(trace)) for _ in range(2))
  assert [first, second] == [str(tmp_path / "kept" / f"trace-{n:02d}.json.gz") for n in (0, 1)]
  assert open(second, "rb").read() == trace.read_bytes()
