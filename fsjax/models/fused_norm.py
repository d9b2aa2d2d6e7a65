"""The residual add and the LayerNorm after it as one op, `s = x + y; h = LayerNorm(s)`, with
Pallas (Triton) kernels for a GPU.

In a pre-LN ViT every residual add is followed by a LayerNorm of the sum. XLA compiles the pair
into kernels that each read the residual stream again: on the forward a statistics kernel (that
also writes s) and a normalising one; on the backward a row kernel for the input's gradient (the
LayerNorm's, plus the cotangent that reaches s along the residual path) and, since XLA cannot
put a column reduction into a row fusion, column-reduction kernels for the scale's and the
bias's gradients that read the input and the cotangent a second time (experiments/PERF.md,
training). Here the whole pair is one custom VJP, so the backward owns that cotangent sum:
- forward, one kernel: reads x and y, writes s, h and the per-row mean and reciprocal deviation;
- backward, one kernel: reads s, the cotangents (of h and of s), writes the gradient of s
  (which is both x's and y's) and per-program partial sums of the scale's, the bias's and (for
  `y_bias`, the bias of the layer that made y, added here instead of in its gemm) y_bias's
  gradients, which small XLA reductions finish.
With `uses=2` the op returns h twice, for two consumers (a self-attention's query projection, and
its key and value ones), so that their input gradients reach the backward kernel as two
cotangents, which it sums; otherwise XLA sums them in a kernel of its own first.

`impl="xla"` is the same op in plain jax (what `lean.layer_norm` after `x + y` computes), and
is the reference the Pallas kernels are tested against (tests/test_fused_norm.py). On a backend
other than a GPU the Pallas kernels run in Pallas's interpreter: same code, slowly.
The Triton lowering needs power-of-two tile sizes, so `impl="pallas"` needs a power-of-two
feature width (ViT-L's 1024); it refuses others rather than pad the residual stream. Over a
mesh that splits the rows (the batch), each device runs the kernels on its own rows and the
column sums are summed over the devices (`row_partitioning`): no gather.
"""
from functools import partial
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from fsjax.models import row_partitioning

IMPLS = ("xla", "pallas")


class Kernels(NamedTuple):
  """The Triton kernels' launch shapes. Tile rows: the most rows a program holds at a time (the
  largest power of two up to this that divides the row count is used). The backward's programs
  each loop over their share of the tiles, so that the partial column sums are a few hundred
  rows, not one per tile (264: two per SM of an H100). Warps and pipeline stages go to Triton
  (its compiler params also pick Pallas's Triton backend on a GPU; stages None: Triton's
  default). `experiments/bench_roofline.py --add_norm_sweep` times other shapes on a card; these
  are the fastest of its sweep on an H100 (PERF.md, training, 2026-12-23 late night): forward
  0.065 ms, backward 0.114 ms at (19,200, 1,024) bf16, against 0.071 and 0.140 before."""
  forward_tile_rows: int = 8
  forward_warps: int = 8
  backward_tile_rows: int = 8
  backward_programs: int = 264
  backward_warps: int = 4
  backward_stages: Optional[int] = 3


KERNELS = Kernels()  # read when an op is traced


def check_impl(impl: str, features: int):
  if impl not in IMPLS:
    raise ValueError(f"unknown add-norm impl {impl!r} (model.add_norm_impl); expected one of "
                     f"{IMPLS}")
  if impl == "pallas" and features & (features - 1):
    raise ValueError(f"the Pallas add-norm needs a power-of-two feature width, got {features} "
                     "(the Triton lowering's tiles are powers of two); use impl='xla'")


def _tile_rows(rows: int, most: int) -> int:
  tile = most
  while rows % tile:
    tile //= 2
  return tile


def _on_any_platform(kernel_call):
  """`kernel_call(interpret)` compiled for a GPU as Triton kernels, and for any other platform
  (the CPU) in Pallas's interpreter; chosen when lowering, so that a GPU program compiled on a
  host without one (experiments/gpu_cost.py) gets the kernels."""
  def call(*args):
    return jax.lax.platform_dependent(
        *args, cuda=lambda *a: kernel_call(False)(*a), default=lambda *a: kernel_call(True)(*a))
  return call


# The LayerNorm's arithmetic, shared by lean.layer_norm, this op in plain jax and its kernels.
def statistics(x32, epsilon):
  """fp32 per-row mean and reciprocal deviation (keeping the last axis), by Flax's fast
  variance E[x^2] - mean^2."""
  mean = x32.mean(-1, keepdims=True)
  var = jnp.maximum(0.0, (x32 * x32).mean(-1, keepdims=True) - mean * mean)
  return mean, jax.lax.rsqrt(var + epsilon)


def normalize(x32, mean, rstd, scale, bias):
  return (x32 - mean) * (rstd * scale) + bias  # Flax's order of operations, so the same bits


def input_grad(normed, grad32, scale, rstd):
  """The LayerNorm's input gradient from the normalised input and the output's fp32 cotangent."""
  g = grad32 * scale
  return rstd * (g - g.mean(-1, keepdims=True) - normed * (g * normed).mean(-1, keepdims=True))


# The op on (rows, features): in plain jax (impl="xla") over all rows, and in the kernels over
# each tile of rows.
def _forward_rows(x, y, y_bias, scale, bias, epsilon, dtype):
  if y_bias is not None:
    y = y + y_bias.astype(y.dtype)
  s = x + y
  s32 = s.astype(jnp.float32)
  mean, rstd = statistics(s32, epsilon)
  h = normalize(s32, mean, rstd, scale, bias)
  return s, h.astype(dtype), mean[:, 0], rstd[:, 0]


def _backward_rows(s, mean, rstd, scale, g_hs, g_s):
  """s's gradient (in s's dtype) and the column sums of the scale's, the bias's and y_bias's,
  for `g_hs` the cotangents of h's uses."""
  normed = (s.astype(jnp.float32) - mean[:, None]) * rstd[:, None]
  g_h = sum(g.astype(jnp.float32) for g in g_hs)
  inner = input_grad(normed, g_h, scale, rstd[:, None])
  d_s = (inner + g_s.astype(jnp.float32)).astype(s.dtype)
  return d_s, (g_h * normed).sum(0), g_h.sum(0), d_s.astype(jnp.float32).sum(0)


def _forward_kernel(x_ref, y_ref, y_bias_ref, scale_ref, bias_ref,
                    s_ref, h_ref, mean_ref, rstd_ref, *, epsilon):
  y_bias = None if y_bias_ref is None else y_bias_ref[...]
  s_ref[...], h_ref[...], mean_ref[...], rstd_ref[...] = _forward_rows(
      x_ref[...], y_ref[...], y_bias, scale_ref[...], bias_ref[...], epsilon, h_ref.dtype)


def _backward_kernel(s_ref, mean_ref, rstd_ref, scale_ref, g_s_ref, *refs, tile, tiles,
                     programs):
  *g_h_refs, d_s_ref, d_scale_ref, d_bias_ref, d_y_bias_ref = refs
  program = pl.program_id(0)
  first = program * tiles // programs
  last = (program + 1) * tiles // programs
  scale = scale_ref[...]
  features = scale.shape[-1]

  def body(t, sums):
    rows = pl.ds(pl.multiple_of(t * tile, tile), tile)
    d_s, *tile_sums = _backward_rows(s_ref[rows, :], mean_ref[rows], rstd_ref[rows], scale,
                                     [g[rows, :] for g in g_h_refs], g_s_ref[rows, :])
    d_s_ref[rows, :] = d_s
    return tuple(total + part for total, part in zip(sums, tile_sums))

  zeros = jnp.zeros((features,), jnp.float32)
  d_scale, d_bias, d_y_bias = jax.lax.fori_loop(first, last, body, (zeros, zeros, zeros))
  d_scale_ref[0, :] = d_scale
  d_bias_ref[0, :] = d_bias
  d_y_bias_ref[0, :] = d_y_bias


def _pallas_forward(x, y, y_bias, scale, bias, epsilon, dtype):
  """The forward kernel, each device over its own rows of a mesh (row_partitioning)."""
  vectors = ((y_bias,) if y_bias is not None else ()) + (scale, bias)
  return row_partitioning.over_rows(_pallas_forward_rows, "rr" + "v" * len(vectors), "rrrr",
                                    epsilon=epsilon, dtype=dtype)(x, y, *vectors)


def _pallas_forward_rows(x, y, *vectors, epsilon, dtype):
  y_bias, scale, bias = vectors if len(vectors) == 3 else (None,) + vectors
  rows, features = x.shape
  tile = _tile_rows(rows, KERNELS.forward_tile_rows)
  row_block = pl.BlockSpec((tile, features), lambda i: (i, 0))
  vector = pl.BlockSpec((features,), lambda i: (0,))
  stat_block = pl.BlockSpec((tile,), lambda i: (i,))
  args = (x, y) + ((y_bias,) if y_bias is not None else ()) + (scale, bias)
  in_specs = [row_block, row_block] + ([vector] if y_bias is not None else []) + [vector, vector]

  def kernel(*refs):
    if y_bias is None:
      refs = refs[:2] + (None,) + refs[2:]
    _forward_kernel(*refs, epsilon=epsilon)

  return _on_any_platform(lambda interpret: pl.pallas_call(
      kernel, grid=(rows // tile,), in_specs=in_specs,
      out_specs=[row_block, row_block, stat_block, stat_block],
      out_shape=[jax.ShapeDtypeStruct((rows, features), x.dtype),
                 jax.ShapeDtypeStruct((rows, features), dtype),
                 jax.ShapeDtypeStruct((rows,), jnp.float32),
                 jax.ShapeDtypeStruct((rows,), jnp.float32)],
      compiler_params=pl_triton.CompilerParams(num_warps=KERNELS.forward_warps),
      interpret=interpret, name="fused_add_norm_fwd"))(*args)


def _pallas_backward(s, mean, rstd, scale, g_hs, g_s):
  """The backward kernel, each device over its own rows of a mesh, its column sums summed over
  the devices (row_partitioning)."""
  return row_partitioning.over_rows(_pallas_backward_rows, "rrrvr" + "r" * len(g_hs), "rvvv")(
      s, mean, rstd, scale, g_s, *g_hs)


def _pallas_backward_rows(s, mean, rstd, scale, g_s, *g_hs):
  rows, features = s.shape
  tile = _tile_rows(rows, KERNELS.backward_tile_rows)
  tiles = rows // tile
  programs = min(KERNELS.backward_programs, tiles)
  kernel = partial(_backward_kernel, tile=tile, tiles=tiles, programs=programs)
  # Whole arrays: each program loops over its own tiles (the partial sums stay in registers).
  full = lambda shape: pl.BlockSpec(shape, lambda i: (0,) * len(shape))
  # Three partial-sum arrays, not one (programs, 3, features): unpacking that took three slice
  # kernels an op (a few microseconds each on a GPU, 357 launches a ViT-L step).
  partial_sums = pl.BlockSpec((1, features), lambda i: (i, 0))
  d_s, *partials = _on_any_platform(lambda interpret: pl.pallas_call(
      kernel, grid=(programs,),
      in_specs=[full((rows, features)), full((rows,)), full((rows,)), full((features,))]
               + [full((rows, features))] * (1 + len(g_hs)),
      out_specs=[full((rows, features)), partial_sums, partial_sums, partial_sums],
      out_shape=[jax.ShapeDtypeStruct((rows, features), s.dtype)]
                + [jax.ShapeDtypeStruct((programs, features), jnp.float32)] * 3,
      compiler_params=pl_triton.CompilerParams(num_warps=KERNELS.backward_warps,
                                               num_stages=KERNELS.backward_stages),
      interpret=interpret, name="fused_add_norm_bwd"))(s, mean, rstd, scale, g_s, *g_hs)
  d_scale, d_bias, d_y_bias = (p.sum(0) for p in partials)
  return d_s, d_scale, d_bias, d_y_bias


@partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8))
def _add_norm_2d(x, y, y_bias, scale, bias, epsilon, dtype, impl, uses):
  return _add_norm_fwd(x, y, y_bias, scale, bias, epsilon, dtype, impl, uses)[0]


def _add_norm_fwd(x, y, y_bias, scale, bias, epsilon, dtype, impl, uses):
  forward = _pallas_forward if impl == "pallas" else _forward_rows
  s, h, mean, rstd = forward(x, y, y_bias, scale, bias, epsilon, dtype)
  return (s,) + (h,) * uses, (s, mean, rstd, scale, y_bias)


def _add_norm_bwd(epsilon, dtype, impl, uses, saved, grads):
  del epsilon, dtype, uses
  s, mean, rstd, scale, y_bias = saved
  g_s, *g_hs = grads
  backward = _pallas_backward if impl == "pallas" else _backward_rows
  d_s, d_scale, d_bias, d_y_bias = backward(s, mean, rstd, scale, g_hs, g_s)
  d_y_bias = None if y_bias is None else d_y_bias.astype(y_bias.dtype)
  return (d_s, d_s, d_y_bias, d_scale.astype(scale.dtype),
          d_bias.astype(scale.dtype))


_add_norm_2d.defvjp(_add_norm_fwd, _add_norm_bwd)


def add_layer_norm(x, y, scale, bias, *, epsilon: float, dtype: Any, impl: str = "xla",
                   y_bias: Optional[jax.Array] = None, uses: int = 1):
  """`s = x + (y + y_bias)` in x's dtype and `h = LayerNorm(s)` (fp32 statistics, as
  `lean.layer_norm`, in `dtype`), over the last axis; returns `(s, h)`, or with `uses` > 1
  `(s, (h, ...))`, h once for each of its consumers (module docstring)."""
  if x.shape != y.shape:
    raise ValueError(f"add_layer_norm adds arrays of one shape, got {x.shape} and {y.shape}")
  features = x.shape[-1]
  check_impl(impl, features)
  if scale.shape != (features,) or bias.shape != (features,):
    raise ValueError(f"scale and bias must be ({features},), got {scale.shape}, {bias.shape}")
  if y_bias is not None and y_bias.shape != (features,):
    raise ValueError(f"y_bias must be ({features},), got {y_bias.shape}")
  if not isinstance(uses, int) or uses < 1:
    raise ValueError(f"uses must be a positive int, got {uses!r}")
  flat = lambda a: a.reshape(-1, features)
  # y in x's dtype outside the custom VJP, so that its cotangent is cast back by autodiff.
  s, *hs = _add_norm_2d(flat(x), flat(y.astype(x.dtype)), y_bias, scale, bias, epsilon,
                        jnp.dtype(dtype), impl, uses)
  hs = tuple(h.reshape(x.shape) for h in hs)
  return s.reshape(x.shape), hs[0] if uses == 1 else hs
