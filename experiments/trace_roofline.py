"""A device trace against the roofline of the program it ran, kernel by kernel: which kernels run
furthest under theirs.

`experiments.device_profile` keeps what the card's kernels took; `experiments.hlo_roofline`
prices every kernel of a compiled program. A trace event names its instruction in `hlo_op`, so
the two join exactly when the roofline is read from the program the card ran (bench_train's
profile does this on the card). Two limits:
  - inside a command buffer (a CUDA graph) `hlo_op` is only the buffer. Those events are summed
    per kind, library kernels (cuBLAS, cuDNN) apart from XLA's fusions, and held against the
    roofline of the instructions no event named. `XLA_FLAGS=--xla_gpu_enable_command_buffer=`
    (empty) launches every kernel on its own, so all of them join (run 20 of
    run_gpu_benchmarks.sh; it also times the step without command buffers).
  - a fusion's kernel name is no key: XLA compiles identical fusions once and names the kernel
    after the first, so 24 blocks' fusions share one name.
The deviceless compile (`experiments.gpu_cost --trace`) numbers its library calls as the card's
compile does (`cudnn-conv.31` is the same decoder convolution in both), but not all its fusions,
where the card's autotuning chose differently, so against it only the library calls are exact.
bench_train's profile keeps the card's program beside the trace (`device_profile.keep_trace`), so a
kept trace joins exactly on any host later:
  python -m experiments.trace_roofline --trace=trace-00.json.gz --card="NVIDIA H200" --top=40
"""
import collections
from typing import NamedTuple

from experiments import device_profile
from experiments import hlo_roofline

IN_BUFFERS = "in command buffers: "


class Joined(NamedTuple):
  by_kernel: dict   # roofline kernel name -> measured us over all steps
  unnamed: dict     # 'in command buffers: library' or '...: fusions', 'unknown op: <category>'
                    # -> measured us of the events no kernel of the program names


def _is_library(kernel_name: str) -> bool:
  return device_profile.category(kernel_name) in ("matmul", "convolution", "attention")


def join(trace_path: str, kernel_list) -> Joined:
  """Sums each device event's own time onto the roofline kernel its `hlo_op` names."""
  timed, source = device_profile.own_times(trace_path)
  if source != "device streams":
    raise ValueError(f"{trace_path} holds no device streams ({source}): a GPU trace is needed")
  names = {k.name for k in kernel_list}
  by_kernel, unnamed = collections.Counter(), collections.Counter()
  for e, own in timed:
    op = (e.get("args") or {}).get("hlo_op", "")
    if op in names:
      by_kernel[op] += own
    elif op.startswith("command_buffer"):
      unnamed[IN_BUFFERS + ("library" if _is_library(e["name"]) else "fusions")] += own
    else:
      unnamed[f"unknown op: {device_profile.category(e['name'])}"] += own
  return Joined(dict(by_kernel), dict(unnamed))


def tables(joined: Joined, kernel_list, steps: int, bandwidth: float, rate: float, top: int = 15):
  """(rows per roofline category of the joined kernels plus one per unnamed kind, top rows): ms
  per step measured and at the roofline; top rows are the `top` joined kernels furthest past
  their roofline."""
  roofline = lambda k: hlo_roofline.seconds(k, bandwidth, rate) * k.launches * 1e3
  measured = lambda k: joined.by_kernel.get(k.name, 0.0) / 1e3 / steps
  joined_kernels = [k for k in kernel_list if k.name in joined.by_kernel]
  by_category = collections.defaultdict(lambda: [0.0, 0.0])
  for k in joined_kernels:
    by_category[k.category][0] += measured(k)
    by_category[k.category][1] += roofline(k)
  left = [k for k in kernel_list if k.name not in joined.by_kernel]
  left_library = sum(roofline(k) for k in left if hlo_roofline.is_matmul(k.kind))
  left_rest = sum(roofline(k) for k in left if not hlo_roofline.is_matmul(k.kind))
  for label, us in joined.unnamed.items():
    guess = (left_library if label == IN_BUFFERS + "library" else
             left_rest if label == IN_BUFFERS + "fusions" else 0.0)
    by_category[f"({label})"] = [us / 1e3 / steps, guess]
  ratio = lambda m, r: f"{m / r:.2f}" if r else "-"
  category_rows = [[c, f"{m:.2f}", f"{r:.2f}", ratio(m, r), f"{m - r:.2f}"]
                   for c, (m, r) in sorted(by_category.items(), key=lambda kv: -kv[1][0])
                   if max(m, r) >= 0.005]  # rows that would print as 0.00 on both sides
  ranked = sorted(joined_kernels, key=lambda k: roofline(k) - measured(k))[:top]
  top_rows = [[k.name, k.kind, device_profile.scope(k.op_name) if k.op_name else "(no op_name)",
               k.launches, f"{measured(k):.2f}", f"{roofline(k):.2f}",
               ratio(measured(k), roofline(k))] for k in ranked]
  return category_rows, top_rows


def print_tables(joined: Joined, kernel_list, steps: int, bandwidth: float, rate: float,
                 top: int = 15) -> None:
  from experiments import bench_common as bc
  categories, tops = tables(joined, kernel_list, steps, bandwidth, rate, top)
  print(f"\nThe trace ({steps} steps) against the roofline at {bandwidth:.3g} B/s and {rate:.3g} "
        "FLOP/s, ms per step (unnamed rows: against the roofline of the kernels no event named)")
  print(bc.markdown_table(["category", "measured ms", "roofline ms", "x roofline", "excess ms"],
                          categories))
  print(bc.markdown_table(["kernel", "kind", "model scope", "launches", "measured ms",
                           "roofline ms", "x roofline"], tops))


def print_for_card(trace_path: str, hlo_text: str, device_kind: str, steps: int,
                   top: int = 15) -> None:
  """`print_tables` of a trace against the program the card ran (its `compiled.as_text()`), at
  the card's bandwidth and matmul rate (`gpu_cost.TARGETS`); a line instead for a device without
  them, or where the join fails: it diagnoses a timing already taken, which must not be lost."""
  from experiments import gpu_cost  # which imports this module
  card = next((t for name, t in gpu_cost.TARGETS.items() if name in device_kind), None)
  if card is None:
    print(f"(no roofline rates for a {device_kind}: the trace is not held against one)")
    return
  try:
    kernels = hlo_roofline.kernels(hlo_text)
    print_tables(join(trace_path, kernels), kernels, steps, card.bandwidth, card.matmul_rate, top)
  except (ValueError, KeyError, RuntimeError) as e:
    print(f"(the trace could not be held against the roofline: {type(e).__name__}: {e})")


def print_kept(trace_path: str, device_kind: str, program: str = "", steps: int = 3,
               top: int = 40) -> None:
  """`print_for_card` of a kept trace and the program kept beside it (or `program`, a text file,
  gzipped or not): the command line's work."""
  import gzip
  program = program or device_profile.program_path(trace_path)
  with gzip.open(program, "rt") if program.endswith(".gz") else open(program) as f:
    hlo_text = f.read()
  print_for_card(trace_path, hlo_text, device_kind, steps, top)


def main(argv):
  del argv
  from absl import flags
  opts = flags.FLAGS
  print_kept(opts.trace, opts.card, opts.program, opts.steps, opts.top)


if __name__ == "__main__":
  from absl import app, flags
  flags.DEFINE_string("trace", None, "A kept trace (trace-NN.json.gz).", required=True)
  flags.DEFINE_string("program", "", "The program the card ran, as text (.gz or not); default: "
                      "the one kept beside the trace.")
  flags.DEFINE_string("card", None, "The card's device kind, e.g. 'NVIDIA H200'.", required=True)
  flags.DEFINE_integer("steps", 3, "How many steps the trace holds.")
  flags.DEFINE_integer("top", 40, "How many kernels to list, furthest under their roofline first.")
  app.run(main)
