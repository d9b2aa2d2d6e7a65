"""Where a jitted step spends its device time: a jax.profiler trace, summed per op and category.

The benchmarks' stage tables say which stage dominates; this says which kernels inside one step
do, from the trace that `jax.profiler.trace` writes (its Perfetto JSON, so no TensorBoard plugin
is needed on the device machine). On a GPU the events are the device streams' kernels; on the
CPU, where there is no device stream, they are the XLA runtime threads' ops.
"""
import collections
import glob
import gzip
import json
import os
import tempfile
from typing import Callable

# Kernel or HLO name fragments -> category, first match wins (lower case). Convolutions come before
# matmuls: cuDNN names its convolution kernels "...fprop_implicit_gemm...".
CATEGORIES = (
    ("collective", ("nccl", "all_reduce", "all-reduce", "all_gather", "all-gather",
                    "reduce_scatter", "reduce-scatter")),
    ("attention", ("flash", "fmha", "attention")),
    ("convolution", ("convolution", "conv_", "conv2d", "cudnn", "implicit_gemm", "fprop", "dgrad",
                     "wgrad")),
    ("matmul", ("gemm", "cublas", "xmma", "cutlass", "dot", "matmul")),
    ("copy / transpose", ("memcpy", "memset", "copy", "transpose")),
    ("reduction fusion", ("reduce", "reduction", "input_fusion")),
    ("elementwise fusion", ("fusion", "loop_", "ynn")),
)


def category(name: str) -> str:
  lowered = name.lower()
  for label, fragments in CATEGORIES:
    if any(f in lowered for f in fragments):
      return label
  return "other"


def _events(trace_path: str):
  with gzip.open(trace_path, "rt") as f:
    trace = json.load(f)
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  processes = {e["pid"]: e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
  threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
  timed = [e for e in events if e.get("ph") == "X" and e.get("dur") is not None]
  device = [e for e in timed if "/device:" in processes.get(e["pid"], "")]
  if device:
    return device, "device streams"
  # A runtime thread's "wait for completion" events are idle time, not work.
  runtime = [e for e in timed if threads.get((e["pid"], e["tid"]), "").startswith("tf_XLA")
             and "wait for" not in e["name"].lower()]
  return runtime, "XLA runtime threads (no device stream in this trace)"


def _self_times(events):
  """Each event's own time: its duration less that of the events nested in it on its thread
  (the CPU runtime's executor events enclose its ops; GPU kernels do not nest)."""
  by_thread = collections.defaultdict(list)
  for e in events:
    by_thread[(e["pid"], e["tid"])].append(e)
  for thread in by_thread.values():
    thread.sort(key=lambda e: (e["ts"], -e["dur"]))
    stack = []  # [event, end, self time]
    for e in thread:
      while stack and e["ts"] >= stack[-1][1]:
        yield stack[-1][0], stack.pop()[2]
      if stack:
        stack[-1][2] -= min(e["dur"], stack[-1][1] - e["ts"])
      stack.append([e, e["ts"] + e["dur"], e["dur"]])
    while stack:
      yield stack[-1][0], stack.pop()[2]


def op_table(trace_path: str, steps: int, top: int = 12):
  """(category rows, top-op rows, source) from one trace of `steps` steps: ms per step, share."""
  events, source = _events(trace_path)
  by_op, by_category = collections.Counter(), collections.Counter()
  for e, own in _self_times(events):
    args = e.get("args") or {}
    op = args.get("hlo_op") or e["name"]
    label = f"{e['name'][:48]} ({op})" if op != e["name"] else e["name"][:60]
    by_op[label] += own
    by_category[category(f"{e['name']} {op}")] += own
  total = sum(by_category.values())
  if not total:
    raise RuntimeError(f"the trace {trace_path} holds no timed op")
  per_step = lambda us: f"{us / 1e3 / steps:.2f}"
  share = lambda us: f"{100 * us / total:.1f}%"
  categories = [[c, per_step(us), share(us)] for c, us in by_category.most_common()]
  ops = [[name, category(name), per_step(us), share(us)] for name, us in by_op.most_common(top)]
  return categories, ops, source


def profile(call: Callable[[], None], sync: Callable[[], None], steps: int = 3,
            log_dir: str = "", top: int = 12):
  """Traces `steps` calls (warm them up first) and returns `op_table` of the trace."""
  import jax
  log_dir = log_dir or tempfile.mkdtemp(prefix="fsjax-profile-")
  with jax.profiler.trace(log_dir, create_perfetto_trace=True):
    for _ in range(steps):
      call()
    sync()
  paths = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True),
                 key=os.path.getmtime)
  if not paths:
    raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {log_dir}")
  return op_table(paths[-1], steps, top)


def print_profile(title: str, tables) -> None:
  from experiments import bench_common as bc
  categories, ops, source = tables
  print(f"\nDevice time of {title}, from {source}, ms per step")
  print(bc.markdown_table(["category", "ms/step", "share"], categories))
  print(bc.markdown_table(["op (HLO op)", "category", "ms/step", "share"], ops), flush=True)
