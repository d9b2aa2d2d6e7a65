"""Softmax self-attention as jax's Pallas (Triton) flash-attention kernels (`model.attention_impl=
'pallas'`): `jax.experimental.pallas.ops.gpu.attention.mha`, forward and backward.

Those kernels need the tokens to be a multiple of their tiles, and ViT's 197 (or the padded
stream's 200) are not: q, k and v are padded to the next multiple of the largest tile, and the
padding is a segment of its own, so no real token attends to it and the padded queries' rows
(attending to the padding alone, finite) are sliced off. On a platform other than a GPU the
kernels run in Pallas's interpreter: the same code, slowly (the CPU tests).

A Pallas call is opaque to XLA's partitioner, which over a data-parallel mesh would gather the
whole batch's q, k and v onto every device (three all-gathers a block). So the forward and
backward kernels are each wrapped in `row_partitioning.over_rows`, under a `custom_vjp` of this
module's, and each device runs them on its own images. The kernels are `mha`'s own: its forward
with the residuals it returns (`return_residuals`) and its backward rule (`mha.bwd`).
"""
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.experimental.pallas.ops.gpu import attention as pallas_mha

from fsjax.models import row_partitioning

# The kernels' tiles: (block_q, block_k) for the forward, and the dK/dV and dQ kernels' own
# (q, kv) tiles for the backward, which runs as one fused kernel when the two agree.
BLOCKS = pallas_mha.BlockSizes(block_q=64, block_k=64, block_q_dkv=64, block_kv_dkv=64,
                               block_q_dq=64, block_kv_dq=64)


def padded_length(tokens: int, blocks: pallas_mha.BlockSizes = BLOCKS) -> int:
  tile = max(b for b in (blocks.block_q, blocks.block_k, blocks.block_q_dkv, blocks.block_kv_dkv,
                         blocks.block_q_dq, blocks.block_kv_dq) if b is not None)
  return -(-tokens // tile) * tile


def attention(q, k, v, valid_tokens: Optional[int] = None,
              blocks: pallas_mha.BlockSizes = BLOCKS, num_warps: Optional[int] = None,
              num_stages: int = 2):
  """Attention over (B, T, H, D) q, k, v, scaled by D^-0.5; the same as
  `vit.dot_product_attention(..., 'xla')`. `valid_tokens`: only the first this many tokens are
  real keys (a padded stream); the other rows of the output are finite values nobody reads."""
  b, t, _, d = q.shape
  if k.shape != q.shape or v.shape != q.shape:
    raise ValueError(f"pallas attention needs q, k, v of one shape, got {q.shape}, {k.shape}, "
                     f"{v.shape}")
  valid = t if valid_tokens is None else valid_tokens
  if not 0 < valid <= t:
    raise ValueError(f"valid_tokens must be in 1..{t}, got {valid_tokens}")
  length = padded_length(t, blocks)
  widths = ((0, 0), (0, length - t), (0, 0), (0, 0))
  q, k, v = (jnp.pad(x, widths) for x in (q, k, v))
  segments = jnp.broadcast_to((jnp.arange(length) < valid).astype(jnp.int32), (b, length))
  out = _flash_attention(q, k, v, segments, _Kernels(d ** -0.5, blocks, num_warps, num_stages))
  return out[:, :t]


class _Kernels(NamedTuple):
  """mha's static arguments (hashable: the partitioned ops are built once for each)."""
  sm_scale: float
  blocks: pallas_mha.BlockSizes
  num_warps: Optional[int]
  num_stages: int


def _on_platform(kernel, *args):
  # Chosen when lowering (as fsjax.models.fused_norm's kernels), so that a GPU program compiled
  # on a host without one (experiments/gpu_cost.py) gets the Triton kernels.
  return jax.lax.platform_dependent(*args, cuda=functools.partial(kernel, interpret=False),
                                    default=functools.partial(kernel, interpret=True))


def _forward_rows(q, k, v, segments, *, kernels: _Kernels):
  """(out, lse) of the forward kernel over these images."""
  def kernel(q, k, v, segments, interpret):
    return pallas_mha.mha(q, k, v, segments, sm_scale=kernels.sm_scale,
                          block_sizes=kernels.blocks, num_warps=kernels.num_warps,
                          num_stages=kernels.num_stages, interpret=interpret,
                          return_residuals=True)
  return _on_platform(kernel, q, k, v, segments)


def _backward_rows(q, k, v, segments, out, lse, g, *, kernels: _Kernels):
  """(dq, dk, dv) of the backward kernels over these images: mha's own backward rule."""
  def kernel(q, k, v, segments, out, lse, g, interpret):
    dq, dk, dv, _ = pallas_mha.mha.bwd(
        kernels.sm_scale, False, kernels.blocks, "triton", kernels.num_warps,
        kernels.num_stages, None, interpret, False, False, (q, k, v, segments, out, lse), g)
    return dq.astype(q.dtype), dk.astype(k.dtype), dv.astype(v.dtype)
  return _on_platform(kernel, q, k, v, segments, out, lse, g)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _flash_attention(q, k, v, segments, kernels: _Kernels):
  return _flash_forward(q, k, v, segments, kernels)[0]


def _flash_forward(q, k, v, segments, kernels):
  out, lse = row_partitioning.over_rows(_forward_rows, "rrrr", "rr", kernels=kernels)(
      q, k, v, segments)
  return out, (q, k, v, segments, out, lse)


def _flash_backward(kernels, residuals, g):
  dq, dk, dv = row_partitioning.over_rows(_backward_rows, "rrrrrrr", "rrr", kernels=kernels)(
      *residuals, g)
  return dq, dk, dv, None


_flash_attention.defvjp(_flash_forward, _flash_backward)
