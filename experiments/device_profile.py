"""Where a jitted step spends its device time: a jax.profiler trace, summed per op and category.

The benchmarks' stage tables say which stage dominates; this says which kernels inside one step
do, from the trace that `jax.profiler.trace` writes (its Perfetto JSON, so no TensorBoard plugin
is needed on the device machine). On a GPU the events are the device streams' kernels; on the
CPU, where there is no device stream, they are the XLA runtime threads' ops. Given the compiled
program's text, each kernel's HLO instruction is traced back to the model scope that emitted it
(its `op_name` metadata: `Transformer/encoderblock/MlpBlock_0`, `affordance_decoder/...`), forward
and backward apart.
"""
import collections
import glob
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
from typing import Callable, NamedTuple

# Kernel or HLO name fragments -> category, first match wins (lower case). Convolutions come before
# matmuls: cuDNN names its convolution kernels "...fprop_implicit_gemm...". cuBLAS's Hopper gemms
# are "nvjet_sm90_...".
CATEGORIES = (
    ("collective", ("nccl", "all_reduce", "all-reduce", "all_gather", "all-gather",
                    "reduce_scatter", "reduce-scatter")),
    ("attention", ("flash", "fmha", "attention")),
    ("convolution", ("convolution", "conv_", "conv2d", "cudnn", "implicit_gemm", "fprop", "dgrad",
                     "wgrad")),
    ("matmul", ("gemm", "cublas", "nvjet", "xmma", "cutlass", "dot", "matmul")),
    ("copy / transpose", ("memcpy", "memset", "copy", "transpose")),
    ("reduction fusion", ("reduce", "reduction", "input_fusion")),
    ("elementwise fusion", ("fusion", "loop_", "ynn")),
)


# Path parts of an op_name that are transformations or control flow, not model scopes.
_WRAPPERS = ("while", "body", "cond", "closed_call", "checkpoint", "remat", "rematted_computation",
             "scan", "branch")
_INSTRUCTION = re.compile(
    r'^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?metadata=\{[^}\n]*?op_name="([^"]+)"', re.M)


class Profile(NamedTuple):
  categories: list  # [category, ms/step, share]
  ops: list         # [op (HLO op), category, ms/step, share], the `top` largest
  source: str       # which trace events were summed
  scopes: list      # [model scope, ms/step, share]; empty without the program's text
  kept: str = ""    # where the trace was kept (`KEEP_TRACES_ENV`), or ""
  path: str = ""    # the trace read


# Set to a folder, this keeps each profile's trace there (trace-NN.json.gz, numbered in order), so
# that a device run brings its traces back for a closer look than the tables give.
KEEP_TRACES_ENV = "FSJAX_KEEP_TRACES"


def scope(op_name: str, depth: int = 4) -> str:
  """'jit(step)/transpose(jvp(Net))/Transformer/encoderblock/MlpBlock_0/Dense_0/dot_general' ->
  'Transformer/encoderblock/MlpBlock_0/Dense_0 (backward)': the module path, at most `depth`
  modules deep."""
  parts = [p for p in op_name.split("/")
           if p and "(" not in p and p not in _WRAPPERS]
  modules = parts[:-1][:depth]
  label = "/".join(modules) if modules else "(outside the model: loss, optimizer, inputs)"
  return label + (" (backward)" if "transpose(" in op_name else "")


def hlo_scopes(hlo_text: str, depth: int = 4) -> dict:
  """{HLO instruction name: `scope` of its op_name} for every instruction of a compiled program's
  text (`compiled.as_text()`) that carries op_name metadata."""
  return {m.group(1): scope(m.group(2), depth) for m in _INSTRUCTION.finditer(hlo_text)}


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


def own_times(trace_path: str):
  """(a list of (event, its own us), which events they are): the trace's device kernels, or on
  the CPU its XLA runtime threads' ops, each with `_self_times`'s own time."""
  events, source = _events(trace_path)
  return list(_self_times(events)), source


def op_table(trace_path: str, steps: int, top: int = 12, scopes: dict = None) -> Profile:
  """The trace of `steps` steps summed per category, per op and (given `hlo_scopes` of the
  program) per model scope: ms per step and share."""
  timed, source = own_times(trace_path)
  by_op, by_category, by_scope = (collections.Counter() for _ in range(3))
  for e, own in timed:
    args = e.get("args") or {}
    op = args.get("hlo_op") or e["name"]
    label = f"{e['name'][:48]} ({op})" if op != e["name"] else e["name"][:60]
    by_op[label] += own
    by_category[category(f"{e['name']} {op}")] += own
    if scopes:
      by_scope[scopes.get(op) or scopes.get(e["name"]) or _unnamed(e["name"], op)] += own
  total = sum(by_category.values())
  if not total:
    raise RuntimeError(f"the trace {trace_path} holds no timed op")
  per_step = lambda us: f"{us / 1e3 / steps:.2f}"
  share = lambda us: f"{100 * us / total:.1f}%"
  rows = lambda counter, n=None: [[k, per_step(us), share(us)] for k, us in counter.most_common(n)]
  ops = [[name, category(name), per_step(us), share(us)] for name, us in by_op.most_common(top)]
  return Profile(rows(by_category), ops, source, rows(by_scope, 2 * top))


def _unnamed(kernel: str, op: str) -> str:
  """The scope row of a kernel that no instruction names: inside a command buffer (a CUDA graph)
  a kernel's `hlo_op` is only the buffer, and a fusion's kernel name is no key either (XLA names
  a kernel shared by identical fusions after the first), so it is known only by its category."""
  where = "in a command buffer" if op.startswith("command_buffer") else "no HLO instruction named"
  return f"({where}: {category(kernel)})"


def profile(call: Callable[[], None], sync: Callable[[], None], steps: int = 3,
            log_dir: str = "", top: int = 12, hlo_text: str = "",
            keep_program: bool = False) -> Profile:
  """Traces `steps` calls (warm them up first) and returns `op_table` of the trace; `hlo_text`
  (the compiled program's `as_text()`) adds the per-scope table, and with `keep_program` it is
  kept beside a kept trace (`keep_trace`)."""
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
  tables = op_table(paths[-1], steps, top, hlo_scopes(hlo_text) if hlo_text else None)
  kept = keep_trace(paths[-1], hlo_text if keep_program else "")
  return tables._replace(kept=kept, path=paths[-1])


def keep_trace(path: str, hlo_text: str = "") -> str:
  """Copies a trace into the `KEEP_TRACES_ENV` folder as its next trace-NN.json.gz, with the
  program the card compiled (`hlo_text`, if given) as trace-NN.hlo.txt.gz: the two join offline
  kernel by kernel (`python -m experiments.trace_roofline`). "" if the variable is unset."""
  folder = os.environ.get(KEEP_TRACES_ENV, "")
  if not folder:
    return ""
  os.makedirs(folder, exist_ok=True)
  number = len(glob.glob(os.path.join(folder, "trace-*.json.gz")))
  kept = os.path.join(folder, f"trace-{number:02d}.json.gz")
  shutil.copyfile(path, kept)
  if hlo_text:
    with gzip.open(program_path(kept), "wt") as f:
      f.write(hlo_text)
  return kept


def program_path(kept_trace: str) -> str:
  """Where `keep_trace` keeps the program of the trace it kept at `kept_trace`."""
  return re.sub(r"\.json\.gz$", ".hlo.txt.gz", kept_trace)


def print_profile(title: str, tables: Profile) -> None:
  from experiments import bench_common as bc
  print(f"\nDevice time of {title}, from {tables.source}, ms per step"
        + (f" (trace kept as {tables.kept})" if tables.kept else ""))
  print(bc.markdown_table(["category", "ms/step", "share"], tables.categories))
  print(bc.markdown_table(["op (HLO op)", "category", "ms/step", "share"], tables.ops))
  if tables.scopes:
    print(bc.markdown_table(["model scope (from op_name)", "ms/step", "share"], tables.scopes))
  sys.stdout.flush()
