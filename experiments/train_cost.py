"""XLA's cost model of the training step: FLOPs and bytes per step, and the roofline they imply.

Runs on any backend without a device to time on (the step is compiled from abstract shapes, never
run). On the CPU, XLA counts every op, dots included, so its FLOPs check the hand count that MFU
uses; its bytes accessed (after the CPU's fusion) estimate the step's memory traffic. Two or more
batches split the bytes into a fixed part (parameters, gradients, Adam) and a part per image, and
the roofline time at `--predict_batch` is bytes / bandwidth + hand FLOPs / matmul rate.

  python -m experiments.train_cost --config=forcesight --batches=8,16 --predict_batch=96

About 1.5 min per batch for ViT-L on 2 CPU cores. Keep `--scan_blocks` off: XLA's cost analysis
counts a loop body once, so a scanned step undercounts by the depth.

`--remat_policies=none,dots,...` adds what the backward pass keeps per image under each
`model.remat_policy` ('none': no remat), from the traced vjp alone (seconds, no compile, the same
on any backend): the activation memory that bounds the batch.

  python -m experiments.train_cost --config=forcesight --batches= --remat_policies=none,dots,dots_with_no_batch_dims,nothing
"""
import copy

from absl import app
from absl import flags
import numpy as np

from experiments import bench_common as bc

_NUM_PROMPTS = 16


def step_cost(config, batch_size: int, compile_step: bool = True) -> dict:
  """XLA's FLOPs and bytes accessed of one train step, its temp bytes, and the hand FLOPs.

  compile_step=False reads the cost of the lowered (unoptimised) program instead, in seconds
  rather than a compile: the same FLOPs, but bytes before fusion and no temp size.
  """
  import jax

  from fsjax import train_lib
  from fsjax.models import forcesight
  tokens, mask = bc.random_text_table(_NUM_PROMPTS, config.text.max_length,
                                      forcesight.text_encoder_dim(config))
  optimizer = train_lib.make_optimizer(config)
  state = jax.eval_shape(lambda: train_lib.create_state(config, optimizer))
  batch = jax.eval_shape(
      lambda: train_lib.device_batch(bc.random_batch(config, batch_size, _NUM_PROMPTS), None))
  step = jax.jit(train_lib.make_train_step(forcesight.build_model(config), optimizer, config,
                                           tokens, mask), donate_argnums=0)
  program = step.lower(state, batch)
  temp = np.nan
  if compile_step:
    program = program.compile()
    temp = float(getattr(program.memory_analysis(), "temp_size_in_bytes", np.nan))
  cost = bc.xla_cost(program)
  hand = bc.train_flops_per_step(config, batch_size)
  return {"flops": float(cost.get("flops", np.nan)),
          "bytes": float(cost.get("bytes accessed", np.nan)), "temp": temp, "hand": hand}


def saved_bytes_per_image(config, remat_policy: str = "none") -> float:
  """Bytes the model's vjp keeps for the backward pass per image ('none': no remat), from the
  traced vjp of batches 1 and 2 (their difference, so parameters and their casts drop out)."""
  import jax
  import jax.numpy as jnp

  from fsjax.models import forcesight, summary
  config = copy.deepcopy(config)
  config.model.scan_blocks = True  # the trainer's layout; a loop's kept values are stacked
  config.model.remat = remat_policy != "none"
  if config.model.remat:
    config.model.remat_policy = remat_policy
  model = forcesight.build_model(config)
  params = jax.eval_shape(lambda: forcesight.init_params(config, jax.random.PRNGKey(0)))

  def kept(batch_size):
    inputs = forcesight.dummy_inputs(config, batch_size)
    loss = lambda p: sum(jnp.sum(y) for y in jax.tree.leaves(model.apply({"params": p}, *inputs)))
    return summary.backward_residual_bytes(loss, params)

  return float(kept(2) - kept(1))


def split_bytes(batches, byte_counts):
  """(fixed bytes per step, bytes per image): a least-squares line through (batch, bytes)."""
  if len(set(batches)) < 2:
    raise ValueError("need two or more distinct batches to split fixed and per-image bytes")
  per_image, fixed = np.polyfit(np.asarray(batches, float), np.asarray(byte_counts, float), 1)
  return float(fixed), float(per_image)


def _define_flags():
  """Flags live here, not at import: tests import this module beside train.py's flags."""
  flags.DEFINE_string("config", "forcesight", "Config name or file.")
  flags.DEFINE_list("batches", ["8", "16"], "Batch sizes to compile (none: skip the compiles).")
  flags.DEFINE_string("dtype", "bfloat16", "Model compute dtype.")
  flags.DEFINE_bool("scan_blocks", False, "nn.scan over the blocks (undercounts, see above).")
  flags.DEFINE_integer("predict_batch", 96, "Batch of the roofline estimate.")
  flags.DEFINE_float("bandwidth_tbs", 4.8, "Memory bandwidth, TB/s (H200 datasheet).")
  flags.DEFINE_float("matmul_tflops", 732.0, "Matmul rate, TFLOP/s (PERF.md, measured).")
  flags.DEFINE_list("remat_policies", [], "Also print the bytes kept per image for the backward "
                    "pass under these model.remat_policy values ('none': no remat).")


def main(argv):
  del argv
  import jax
  opts = flags.FLAGS
  config = copy.deepcopy(bc.load_config(opts.config))
  m = config.model
  m.dtype, m.scan_blocks, m.remat = opts.dtype, opts.scan_blocks, False
  batches = [int(b) for b in opts.batches]
  rows, costs = [], []
  for b in batches:
    c = step_cost(config, b)
    costs.append(c)
    rows.append([b, f"{c['hand'] / 1e9:.4g}", f"{c['flops'] / 1e9:.4g}",
                 f"{c['flops'] / c['hand']:.3f}", f"{c['bytes'] / 1e9:.4g}",
                 f"{c['temp'] / 1e9:.4g}"])
    print(rows[-1], flush=True)
  described = (f"config={opts.config} ({config.model.variant}, {config.model.image_size}px, "
               f"{opts.dtype}), backend={jax.default_backend()}")
  if rows:
    print(f"\nTraining step cost model, {described}")
    print(bc.markdown_table(["batch", "hand GFLOP", "XLA GFLOP", "XLA / hand", "XLA GB accessed",
                             "temp GB"], rows))
  if opts.remat_policies:
    kept = {p: saved_bytes_per_image(config, p) for p in opts.remat_policies}
    base = kept.get("none")
    print(f"\nKept for the backward pass per image (scanned blocks), {described}")
    print(bc.markdown_table(
        ["remat_policy", "GB per image", "x no remat"],
        [[p, f"{v / 1e9:.4g}", f"{v / base:.3f}" if base else ""] for p, v in kept.items()]))
  if len(set(batches)) >= 2:
    fixed, per_image = split_bytes(batches, [c["bytes"] for c in costs])
    b = opts.predict_batch
    hand = costs[0]["hand"] / batches[0] * b
    memory_ms = (fixed + per_image * b) / (opts.bandwidth_tbs * 1e12) * 1e3
    matmul_ms = hand / (opts.matmul_tflops * 1e12) * 1e3
    print(f"bytes per step = {fixed / 1e9:.4g} GB + {per_image / 1e9:.4g} GB x batch; at batch "
          f"{b}: memory {memory_ms:.3g} ms at {opts.bandwidth_tbs} TB/s + matmul {matmul_ms:.3g} ms "
          f"at {opts.matmul_tflops:.0f} TFLOP/s = {memory_ms + matmul_ms:.3g} ms per step, no overlap")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
