"""Text conditioning: the multi-query cross-attention after every ViT block and the text projection.

Follows classifier-free-guidance-pytorch 0.2.2 as the original uses it:
  x + W_o Attn(q = W_q LN(x), k, v = W_kv LN_ctx(text))
with `heads` query heads, ONE key/value head shared by all of them (multi-query), one learned null
key/value prepended to the text (never masked, so no row is ever fully masked), no biases, scale
head_dim^-0.5 and LayerNorm eps 1e-5 (PyTorch's default). Parameter names follow the original
(`norm`, `context_norm`, `to_q`, `to_kv`, `to_out`, `null_kv`) for checkpoint conversion; `to_kv`
holds [key | value] along its output axis, as the original's `chunk(2)`.
"""
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsjax.models import lean, pallas_cross_attention

LN_EPS = 1e-5
IMPLS = ("xla", "cudnn", "pallas")
# cuDNN's fused attention wants sequence lengths in multiples of 8, here and in the ViT's
# self-attention (vit.CUDNN_TOKEN_MULTIPLE, which is this).
CUDNN_MULTIPLE = 8


def fused_attention(q, k, v, keep, implementation: str = "cudnn"):
  """Multi-query attention as `jax.nn.dot_product_attention`: q (B, T, H, d), one key/value head
  k, v (B, S, d) and `keep` (B, S) bool. The keys are padded to a multiple of 8 (masked), the
  queries too where they are not already; the mask goes in whole, so any mask works."""
  b, t = q.shape[:2]
  pad_q, pad_k = -t % CUDNN_MULTIPLE, -k.shape[1] % CUDNN_MULTIPLE
  q = jnp.pad(q, ((0, 0), (0, pad_q), (0, 0), (0, 0)))
  k, v = (jnp.pad(a, ((0, 0), (0, pad_k), (0, 0)))[:, :, None, :] for a in (k, v))
  keep = jnp.pad(keep, ((0, 0), (0, pad_k)))
  # cuDNN takes the mask as a bias of the full (B, 1, T, S) shape, not broadcast over queries.
  mask = jnp.broadcast_to(keep[:, None, None, :], (b, 1, t + pad_q, keep.shape[1]))
  out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)
  return out[:, :t]


def einsum_attention(q, k, v, keep, lean_backward: bool = True):
  """The multi-query core as XLA's einsums: q (B, T, H, d), k, v (B, S, d), keep (B, S) bool."""
  # The scale goes on the (B, S, d) keys, not the (B, T, H, d) queries: XLA leaves that multiply
  # unfused, and for a power-of-two head_dim ** -0.5 (64: 1/8) it is exact either way. Logits
  # stay (B, T, H, S), the queries' own layout, so neither einsum needs a transpose.
  k = k * jnp.asarray(q.shape[-1] ** -0.5, k.dtype)
  logits = jnp.einsum("bqhd,bkd->bqhk", q, k).astype(jnp.float32)
  logits = jnp.where(keep[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
  weights = lean.softmax_fn(lean_backward)(logits, v.dtype)
  return jnp.einsum("bqhk,bkd->bqhd", weights, v)


def attention_core(q, k, v, keep, impl: str = "xla", lean_backward: bool = True):
  """softmax(q k^T / sqrt(d), masked) v over one key/value head, as `impl` computes it."""
  if impl not in IMPLS:
    raise ValueError(f"model.cross_attention_impl must be one of {IMPLS}, got {impl!r}")
  if impl == "cudnn":
    return fused_attention(q, k, v, keep)
  if impl == "pallas":
    return pallas_cross_attention.multi_query_attention(q, k, v, keep)
  return einsum_attention(q, k, v, keep, lean_backward)


def _context_layers(head_dim: int, dtype: Any, lean_backward: bool, names=(None, None)):
  """The text's LayerNorm and its [key | value] projection: one definition for `CrossAttention`
  (its `context_norm` and `to_kv`, `names`) and `context_keys_values`."""
  return (lean.norm_layer(lean_backward)(epsilon=LN_EPS, dtype=dtype, name=names[0]),
          nn.Dense(2 * head_dim, use_bias=False, dtype=dtype, name=names[1]))


def context_keys_values(params, context, head_dim: int, dtype: Any = jnp.float32,
                        lean_backward: bool = True):
  """[key | value] (B, L, 2 head_dim) of the text, as `CrossAttention` makes them (its
  `context_norm` and `to_kv`), from its `params`: one block's, or under `jax.vmap` the stacked
  blocks' all at once (vit.Encoder with `unroll_scan`), which is one batched matmul for the 24
  blocks where each block's own is a small matmul forward and two backward."""
  norm, to_kv = _context_layers(head_dim, dtype, lean_backward)
  ctx = norm.apply({"params": params["context_norm"]}, context)
  return to_kv.apply({"params": params["to_kv"]}, ctx)


class CrossAttention(nn.Module):
  """Residual multi-query cross-attention from image tokens (B, T, D) to text (B, L, C)."""
  num_heads: int
  head_dim: int
  dtype: Any = jnp.float32
  lean_backward: bool = True  # fsjax.models.lean's LayerNorm and softmax
  impl: str = "xla"  # model.cross_attention_impl: `attention_core`'s impl
  residual_barrier: bool = False  # lean.residual_add (model.residual_barrier)
  add_norm_impl: str = "xla"  # lean.add_norm (model.add_norm_impl)
  # Take the stream as (x, pending), its last residual branch not yet added, and return it so
  # (the attention's output as pending), for the LayerNorms to add (lean.add_norm).
  defer_residual: bool = False

  @nn.compact
  def __call__(self, x, context, context_mask: Optional[jax.Array] = None, pending=None,
               context_kv: Optional[jax.Array] = None):
    """`context_kv`: this block's `context_keys_values`, made outside (the params of
    `context_norm` and `to_kv` then go unused here)."""
    b, _, width = x.shape
    if context.ndim != 3 or context.shape[0] != b:
      raise ValueError(f"context must be (B={b}, L, C), got {context.shape}")
    if context_mask is None:
      context_mask = jnp.ones(context.shape[:2], bool)
    if context_mask.shape != context.shape[:2]:
      raise ValueError(f"context_mask {context_mask.shape} does not match context {context.shape}")

    norm = lean.norm_layer(self.lean_backward)
    x, h = lean.add_norm(norm(epsilon=LN_EPS, dtype=self.dtype, name="norm"), x, pending,
                         self.add_norm_impl, self.residual_barrier)
    q = nn.DenseGeneral((self.num_heads, self.head_dim), use_bias=False, dtype=self.dtype,
                        name="to_q")(h)                                   # (B, T, H, d)
    if context_kv is None:
      context_norm, to_kv = _context_layers(self.head_dim, self.dtype, self.lean_backward,
                                            ("context_norm", "to_kv"))
      context_kv = to_kv(context_norm(context))
    elif context_kv.shape != context.shape[:2] + (2 * self.head_dim,):
      raise ValueError(f"context_kv must be (B, L, 2 head_dim) = "
                       f"{context.shape[:2] + (2 * self.head_dim,)}, got {context_kv.shape}")
    k, v = jnp.split(context_kv, 2, axis=-1)                              # (B, L, d) each

    null_kv = self.param("null_kv", nn.initializers.normal(stddev=1.0), (2, 1, self.head_dim))
    null_k, null_v = (jnp.broadcast_to(n.astype(k.dtype), (b, 1, self.head_dim)) for n in null_kv)
    k = jnp.concatenate([null_k, k], axis=1)                              # (B, 1 + L, d)
    v = jnp.concatenate([null_v, v], axis=1)
    mask = jnp.concatenate([jnp.ones((b, 1), bool), context_mask.astype(bool)], axis=1)
    out = attention_core(q, k, v, mask, self.impl, self.lean_backward)
    out = nn.DenseGeneral(width, axis=(-2, -1), use_bias=False, dtype=self.dtype, name="to_out")(out)
    if self.defer_residual:
      return x, out.astype(x.dtype)
    return lean.residual_add_fn(self.residual_barrier)(x, out.astype(x.dtype))


class TextProjection(nn.Module):
  """Zero padded rows, Dense(encoder_dim -> features, bias), zero padded rows again (as the original)."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, tokens, mask):
    if tokens.ndim != 3 or mask.shape != tokens.shape[:2]:
      raise ValueError(f"text tokens must be (B, L, D) with a (B, L) mask, got {tokens.shape} and "
                       f"{mask.shape}")
    keep = mask.astype(bool)[..., None]
    x = jnp.where(keep, tokens, 0).astype(self.dtype)
    x = nn.Dense(self.features, dtype=self.dtype, name="Dense_0")(x)
    return jnp.where(keep, x, 0)
