"""A device trace joined to roofline kernels: by hlo_op, by fusion kernel name, and the rest."""
import gzip
import json

import pytest

from experiments import hlo_roofline, trace_roofline

# 1 GB/s and 1 GFLOP/s: a kernel's roofline ms are its MB, or its MFLOP where it is compute bound.
_BANDWIDTH, _RATE = 1e9, 1e9


def _kernel(name, kind, category, mb=0.0, mflop=0.0):
  return hlo_roofline.Kernel(name, kind, category, 1, mb * 1e6, mflop * 1e6,
                             "jit(step)/transpose(jvp(Net))/dec/ConvTranspose_2/conv")


KERNELS = [
    _kernel("cudnn-conv.31", "conv (__cudnn$convForward)", "gemm/conv", mflop=2.0),
    _kernel("loop_add_fusion.3", "kLoop fusion", "layernorm", mb=1.0),
    _kernel("cublas-lt-matmul.7", "gemm (__cublas$lt$matmul)", "gemm/conv", mflop=3.0),
    _kernel("loop_select_fusion", "kLoop fusion", "layernorm", mb=0.5),
]


def _trace(tmp_path, events):
  path = tmp_path / "trace.json.gz"
  meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}}]
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": meta + [
        {"ph": "X", "pid": 1, "tid": 7, "ts": 10_000.0 * i, "dur": us, "name": name,
         "args": {"hlo_op": op}} for i, (name, op, us) in enumerate(events)]}, f)
  return str(path)


def test_events_join_their_kernels_and_the_rest_is_reported(tmp_path):
  path = _trace(tmp_path, [
      ("sm80_xmma_fprop_implicit_gemm", "cudnn-conv.31", 8000.0),    # named by its hlo_op
      ("loop_add_fusion_3", "command_buffer_42", 1500.0),            # inside a CUDA graph
      ("nvjet_sm90_tst_128x128", "command_buffer_42", 4000.0),       # a library call in one
      ("mystery_kernel", "fusion.9", 250.0),                         # an op the program lacks
  ])
  joined = trace_roofline.join(path, KERNELS)
  assert joined.by_kernel == {"cudnn-conv.31": 8000.0}
  assert joined.unnamed == {"in command buffers: fusions": 1500.0,
                            "in command buffers: library": 4000.0, "unknown op: other": 250.0}
  categories, top = trace_roofline.tables(joined, KERNELS, 1, _BANDWIDTH, _RATE)
  rows = {row[0]: row[1:] for row in categories}
  assert rows["gemm/conv"] == ["8.00", "2.00", "4.00", "6.00"]
  # held against what no event named: the cuBLAS call (3 ms), the two fusions (1 + 0.5 ms)
  assert rows["(in command buffers: library)"] == ["4.00", "3.00", "1.33", "1.00"]
  assert rows["(in command buffers: fusions)"] == ["1.50", "1.50", "1.00", "0.00"]
  assert rows["(unknown op: other)"] == ["0.25", "0.00", "-", "0.25"]
  assert [row[0] for row in categories][0] == "gemm/conv"  # most measured time first
  assert top == [["cudnn-conv.31", "conv (__cudnn$convForward)", "dec/ConvTranspose_2 (backward)",
                  1, "8.00", "2.00", "4.00"]]


def test_a_cpu_trace_is_refused(tmp_path):
  path = tmp_path / "trace.json.gz"
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": [
        {"ph": "M", "name": "thread_name", "pid": 5, "tid": 1, "args": {"name": "tf_XLAEigen"}},
        {"ph": "X", "pid": 5, "tid": 1, "name": "fusion", "ts": 0.0, "dur": 5.0}]}, f)
  with pytest.raises(ValueError, match="GPU trace"):
    trace_roofline.join(str(path), KERNELS)


_MODULE = """HloModule jit_step, is_scheduled=true

%fused_add (p0: f32[1000000]) -> f32[1000000] {
  %p0 = f32[1000000]{0} parameter(0)
  ROOT %add.1 = f32[1000000]{0} add(%p0, %p0)
}

ENTRY %main (a: f32[1000000]) -> f32[1000000] {
  %a = f32[1000000]{0} parameter(0)
  ROOT %loop_add_fusion.3 = f32[1000000]{0} fusion(%a), kind=kLoop, calls=%fused_add, \
metadata={op_name="jit(step)/jvp(Net)/dec/add"}
}
"""


def test_a_card_prints_the_join_and_anything_else_a_line(tmp_path, capsys):
  path = _trace(tmp_path, [("loop_add_fusion_3", "loop_add_fusion.3", 10.0)] * 3)
  trace_roofline.print_for_card(path, _MODULE, "NVIDIA H200", steps=3)
  out = capsys.readouterr().out
  # 8 MB at the H200's 4.8 TB/s is 1.67 us; the kernel took 10 us a step
  assert "| loop_add_fusion.3 | kLoop fusion | dec | 1 | 0.01 | 0.00 | 6.00 |" in out
  trace_roofline.print_for_card(path, _MODULE, "cpu", steps=3)
  assert "no roofline rates for a cpu" in capsys.readouterr().out
  trace_roofline.print_for_card(path, "HloModule broken", "NVIDIA H100 80GB HBM3", steps=3)
  assert "could not be held against the roofline: ValueError" in capsys.readouterr().out


def test_a_kept_trace_and_its_program_join_offline(tmp_path, monkeypatch, capsys):
  """bench_train keeps the card's program beside its trace; trace_roofline's command joins them
  later, on any host, as the card's own join did."""
  from experiments import device_profile
  path = _trace(tmp_path, [("loop_add_fusion_3", "loop_add_fusion.3", 10.0)] * 3)
  monkeypatch.setenv(device_profile.KEEP_TRACES_ENV, str(tmp_path / "kept"))
  kept = device_profile.keep_trace(path, _MODULE)
  assert gzip.open(device_profile.program_path(kept), "rt").read() == _MODULE
  assert device_profile.keep_trace(path).endswith("trace-01.json.gz")  # programs aren't counted
  assert len(list((tmp_path / "kept").glob("*.hlo.txt.gz"))) == 1  # none kept unless given
  trace_roofline.print_kept(kept, "NVIDIA H200")
  assert "| loop_add_fusion.3 | kLoop fusion | dec | 1 | 0.01 | 0.00 | 6.00 |" in capsys.readouterr().out
