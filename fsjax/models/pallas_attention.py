"""Softmax self-attention as jax's Pallas (Triton) flash-attention kernels (`model.attention_impl=
'pallas'`): `jax.experimental.pallas.ops.gpu.attention.mha`, forward and backward.

Those kernels need the tokens to be a multiple of their tiles, and ViT's 197 (or the padded
stream's 200) are not: q, k and v are padded to the next multiple of the largest tile, and the
padding is a segment of its own, so no real token attends to it and the padded queries' rows
(attending to the padding alone, finite) are sliced off. On a platform other than a GPU the
kernels run in Pallas's interpreter: the same code, slowly (the CPU tests).
"""
import functools
from typing import Optional

import jax
import jax.numpy as jnp
from jax.experimental.pallas.ops.gpu import attention as pallas_mha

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
  kernel = lambda interpret: functools.partial(
      pallas_mha.mha, sm_scale=d ** -0.5, block_sizes=blocks, num_warps=num_warps,
      num_stages=num_stages, interpret=interpret)
  # Chosen when lowering (as fsjax.models.fused_norm's kernels), so that a GPU program compiled
  # on a host without one (experiments/gpu_cost.py) gets the Triton kernels.
  out = jax.lax.platform_dependent(q, k, v, segments, cuda=kernel(False), default=kernel(True))
  return out[:, :t]
