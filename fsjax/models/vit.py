"""Vision Transformer (big_vision style) with an RGB-D patch embedding and per-block cross-attention.

Parameter names mirror the Google AugReg `.npz` checkpoints (`embedding`, `cls`,
`Transformer/posembed_input/pos_embedding`, `Transformer/encoderblock_{i}/...`,
`Transformer/encoder_norm`), so a loader maps them almost 1:1. The text cross-attention of each
block lives beside the ViT layers as `encoderblock_{i}/CrossAttention_0`, which the `.npz` does not
have and leaves at its initial value.

With `scan=True` the blocks are one `nn.scan` over `Transformer/encoderblock` whose params carry a
leading `depth` axis; `stack_block_params` / `unstack_block_params` convert between the layouts.
`unroll_scan=True` keeps that layout but runs the blocks unrolled, as the plain layout does: the
same function as either, with the plain program's kernels and the scanned layout's 24x fewer
parameter leaves for the optimizer (`Encoder._unrolled_over_stacked`).
"""
import functools
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsjax.configs import common
from fsjax.models import cross_attention
from fsjax.models import lean
from fsjax.models import pallas_attention
from fsjax.models.dense import BiasLaterDense, HeadsDense

LN_EPS = 1e-6
ATTENTION_IMPLS = ("xla", "cudnn", "pallas")
# model.remat_policy: what a rematerialised block keeps for its backward pass, by the name of its
# `jax.checkpoint_policies.<name>_saveable`. "nothing" recomputes the whole block, matmuls
# included (a third more FLOPs); "dots" keeps the matmul outputs and recomputes only the
# elementwise work (LayerNorm, GELU, softmax), whose saved fp32 copies are most of a plain block's
# residuals; "dots_with_no_batch_dims" also recomputes attention's two batched matmuls.
REMAT_POLICIES = ("nothing", "dots", "dots_with_no_batch_dims")
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def parse_variant(variant: str) -> dict:
  """'L/16' -> dict(width, depth, mlp_dim, num_heads, patch_size) from `common.VIT_VARIANTS`."""
  try:
    name, patch = variant.split("/")
    width, depth, mlp_dim, num_heads = common.VIT_VARIANTS[name]
    patch_size = int(patch)
  except (ValueError, KeyError) as e:
    raise ValueError(f"Unknown ViT variant {variant!r}; expected '<name>/<patch>' with name in "
                     f"{sorted(common.VIT_VARIANTS)}") from e
  return dict(width=width, depth=depth, mlp_dim=mlp_dim, num_heads=num_heads, patch_size=patch_size)


def compute_dtype(name: str):
  if name not in DTYPES:
    raise ValueError(f"model.dtype must be one of {sorted(DTYPES)}, got {name!r}")
  return DTYPES[name]


def rgbd_kernel_init(base_init=nn.initializers.lecun_normal()):
  """Patch-embedding init whose 4th (depth) input channel is the mean of the three RGB kernels.

  This is how the original seeds the depth channel from a pretrained RGB kernel; doing the same at
  random init keeps the two starts alike.
  """

  def init(key, shape, dtype=jnp.float32):
    if shape[-2] != 4:
      return base_init(key, shape, dtype)
    rgb = base_init(key, shape[:-2] + (3, shape[-1]), dtype)
    return jnp.concatenate([rgb, rgb.mean(axis=-2, keepdims=True)], axis=-2)

  return init


# cuDNN's fused attention runs with the tokens padded to a multiple of this and the padding masked
# by sequence lengths. jax (0.10-0.11) passes an empty placeholder bias to the cuDNN training rule,
# whose check then rejects odd lengths as if there were a bias ("Unsupported sequence length Q 197,
# KV 197" for ViT's 196 patches + CLS); a padding mask adds no bias.
CUDNN_TOKEN_MULTIPLE = cross_attention.CUDNN_MULTIPLE


def padded_dot_product_attention(q, k, v, multiple: int = CUDNN_TOKEN_MULTIPLE,
                                 implementation: Optional[str] = "cudnn",
                                 valid_tokens: Optional[int] = None):
  """`jax.nn.dot_product_attention` over tokens padded to `multiple`; the padded keys are masked
  (sequence lengths) and the padded queries sliced off, so it equals attention over the T tokens.
  `valid_tokens`: only the first this many of the T are real (a padded stream), masked alike."""
  b, t = q.shape[:2]
  pad = -t % multiple
  valid = t if valid_tokens is None else valid_tokens
  if not pad and valid == t:
    return jax.nn.dot_product_attention(q, k, v, implementation=implementation)
  widths = ((0, 0), (0, pad), (0, 0), (0, 0))
  q, k, v = (jnp.pad(x, widths) for x in (q, k, v))
  lengths = jnp.full((b,), valid, jnp.int32)
  out = jax.nn.dot_product_attention(q, k, v, query_seq_lengths=lengths,
                                     key_value_seq_lengths=lengths, implementation=implementation)
  return out[:, :t]


def remat_policy(name: str):
  """The `jax.checkpoint` policy named by `model.remat_policy` (see REMAT_POLICIES)."""
  if name not in REMAT_POLICIES:
    raise ValueError(f"model.remat_policy must be one of {REMAT_POLICIES}, got {name!r}")
  return getattr(jax.checkpoint_policies, f"{name}_saveable")


def dot_product_attention(q, k, v, impl: str = "xla", lean_backward: bool = True,
                          valid_tokens: Optional[int] = None):
  """Softmax attention over (B, T, H, D) tensors; 'xla' is a plain einsum with an fp32 softmax
  (`lean_backward`: fsjax.models.lean's), 'cudnn' the fused kernel (bf16/fp16 only, on a GPU),
  'pallas' jax's Pallas flash-attention kernels (fsjax.models.pallas_attention).

  `valid_tokens`: the tokens are a padded stream whose first `valid_tokens` are real: the rest are
  masked as keys, and their rows of the output are finite values that nothing should read.
  """
  t = q.shape[1]
  padded = valid_tokens is not None and valid_tokens < t
  if impl == "xla":
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("bqhd,bkhd->bhqk", q * scale, k)
    if padded:
      logits = jnp.where(jnp.arange(t) < valid_tokens, logits, jnp.finfo(logits.dtype).min)
    weights = lean.softmax_fn(lean_backward)(logits, v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", weights, v)
  if impl == "cudnn":
    return padded_dot_product_attention(q, k, v, valid_tokens=valid_tokens if padded else None)
  if impl == "pallas":
    return pallas_attention.attention(q, k, v, valid_tokens if padded else None)
  raise ValueError(f"model.attention_impl must be one of {ATTENTION_IMPLS}, got {impl!r}")


class MultiHeadDotProductAttention(nn.Module):
  """Self-attention with biased q/k/v/out projections, laid out as (D, heads, head_dim)."""
  num_heads: int
  dtype: Any = jnp.float32
  attention_impl: str = "xla"
  lean_backward: bool = True  # fsjax.models.lean's softmax
  valid_tokens: Optional[int] = None  # a padded token stream's real tokens (dot_product_attention)
  bias_later: bool = False  # return (y, out's bias) for the next add-norm (BiasLaterDense)

  @nn.compact
  def __call__(self, x):
    """x: the tokens, or a pair of the same tokens, one for the query projection and one for the
    key and value ones (`lean.add_norm`'s uses)."""
    x_query, x_key_value = x if isinstance(x, tuple) else (x, x)
    width = x_query.shape[-1]
    if width % self.num_heads:
      raise ValueError(f"width {width} is not divisible by {self.num_heads} heads")
    dense = lambda name: HeadsDense((self.num_heads, width // self.num_heads), self.dtype, name=name)
    q, k, v = dense("query")(x_query), dense("key")(x_key_value), dense("value")(x_key_value)
    out = dot_product_attention(q, k, v, self.attention_impl, self.lean_backward,
                                self.valid_tokens)
    if self.bias_later:
      return BiasLaterDense(width, 2, self.dtype, name="out")(out)
    return nn.DenseGeneral(width, axis=(-2, -1), dtype=self.dtype, name="out")(out)


class MlpBlock(nn.Module):
  mlp_dim: int
  dtype: Any = jnp.float32
  lean_backward: bool = True  # fsjax.models.lean's GELU
  bias_later: bool = False  # return (y, Dense_1's bias) for the next add-norm (BiasLaterDense)

  @nn.compact
  def __call__(self, x):
    width = x.shape[-1]
    x = nn.Dense(self.mlp_dim, dtype=self.dtype, name="Dense_0")(x)
    x = lean.gelu_fn(self.lean_backward)(x)  # exact erf GELU, as timm / PyTorch nn.GELU
    if self.bias_later:
      return BiasLaterDense(width, 1, self.dtype, name="Dense_1")(x)
    return nn.Dense(width, dtype=self.dtype, name="Dense_1")(x)


class Encoder1DBlock(nn.Module):
  """Pre-LN transformer block, then (optionally) text cross-attention.

  Returns `(x, None)` so that the same class serves as an `nn.scan` body. With
  `defer_residual`, it takes and returns `(x, pending)` instead: the stream without the last
  residual branch, which the next LayerNorm adds (`lean.add_norm`); `pending=None` for none.
  """
  mlp_dim: int
  num_heads: int
  dtype: Any = jnp.float32
  attention_impl: str = "xla"
  cross_attn_heads: int = 0  # 0: no cross-attention
  cross_attn_head_dim: int = 64
  lean_backward: bool = True  # fsjax.models.lean's LayerNorm, softmax and GELU
  valid_tokens: Optional[int] = None  # a padded token stream's real tokens (Encoder)
  cross_attn_impl: str = "xla"  # CrossAttention.impl (model.cross_attention_impl)
  residual_barrier: bool = False  # lean.residual_add for the residual adds (model.residual_barrier)
  add_norm_impl: str = "xla"  # lean.add_norm (model.add_norm_impl)
  defer_residual: bool = False

  @nn.compact
  def __call__(self, x, context=None, context_mask=None, pending=None, context_kv=None):
    """`context_kv`: the cross-attention's keys and values of the text, made outside
    (`cross_attention.context_keys_values`; Encoder with `unroll_scan`)."""
    norm = lean.norm_layer(self.lean_backward)

    def add_norm(name, x, pending, uses=1):
      return lean.add_norm(norm(epsilon=LN_EPS, dtype=self.dtype, name=name), x, pending,
                           self.add_norm_impl, self.residual_barrier, uses)

    bias_later = self.add_norm_impl == "pallas"  # each add-norm op adds the bias before it
    # Two uses: the query's input gradient and the key's and value's reach the Pallas op apart.
    x, y = add_norm("LayerNorm_0", x, pending, uses=2 if bias_later else 1)
    y = MultiHeadDotProductAttention(self.num_heads, self.dtype, self.attention_impl,
                                     self.lean_backward, self.valid_tokens, bias_later,
                                     name="MultiHeadDotProductAttention_0")(y)
    x, y = add_norm("LayerNorm_2", x, y)
    pending = MlpBlock(self.mlp_dim, self.dtype, self.lean_backward, bias_later,
                       name="MlpBlock_0")(y)
    if self.cross_attn_heads and context is not None:
      x, pending = cross_attention.CrossAttention(
          self.cross_attn_heads, self.cross_attn_head_dim, dtype=self.dtype,
          lean_backward=self.lean_backward, impl=self.cross_attn_impl,
          residual_barrier=self.residual_barrier, add_norm_impl=self.add_norm_impl,
          defer_residual=True, name="CrossAttention_0")(x, context, context_mask, pending,
                                                        context_kv)
    if self.defer_residual:
      return x, pending
    return lean.residual_add_fn(self.residual_barrier)(x, lean.settle(pending)), None


class PatchEmbedding(nn.Module):
  """The patch embedding `nn.Conv(width, (p, p), strides=p, use_bias=False)` as a patchify and one
  matmul: the same `kernel` (p, p, C, width) and map. A 4-channel input is an odd shape for
  cuDNN's convolution kernels (PERF.md measures both); this is a dense (B N, p p C) x
  (p p C, width) matmul."""
  width: int
  patch_size: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, image):
    p, (b, h, w, c) = self.patch_size, image.shape
    kernel = self.param("kernel", rgbd_kernel_init(), (p, p, c, self.width), jnp.float32)
    patches = image.reshape(b, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    patches, kernel = nn.dtypes.promote_dtype(patches, kernel, dtype=self.dtype)
    return jnp.einsum("bijyxc,yxcd->bijd", patches, kernel)  # (B, H/p, W/p, width)


class AddPositionEmbs(nn.Module):
  """x + the learned (1, T, width) embedding; `grad_as_matmul`: its batch-summed gradient as a
  matmul (`lean.add_batch_shared`), which keeps a GPU's residual stream batch-major."""
  grad_as_matmul: bool = True

  @nn.compact
  def __call__(self, x):
    pos = self.param("pos_embedding", nn.initializers.normal(stddev=0.02), (1,) + x.shape[1:])
    if self.grad_as_matmul:
      return lean.add_batch_shared(x, pos.astype(x.dtype))
    return x + pos.astype(x.dtype)


class Encoder(nn.Module):
  """Position embedding, `depth` blocks and the final LayerNorm."""
  depth: int
  mlp_dim: int
  num_heads: int
  dtype: Any = jnp.float32
  attention_impl: str = "xla"
  cross_attn_heads: int = 0
  cross_attn_head_dim: int = 64
  scan: bool = False
  remat: bool = False
  remat_policy: str = "nothing"
  lean_backward: bool = True
  pos_grad_matmul: bool = True
  # Pad the token stream once to a multiple of this (0: never), for cuDNN attention: each
  # attention then masks the padding by lengths instead of padding its q, k, v and slicing its
  # output (four copies of the stream per block forward, four more backward).
  token_multiple: int = 0
  cross_attn_impl: str = "xla"
  residual_barrier: bool = False
  add_norm_impl: str = "xla"
  # With scan: the stacked params, the blocks unrolled (`_unrolled_over_stacked`) but at init.
  unroll_scan: bool = False

  @nn.compact
  def __call__(self, x, context=None, context_mask=None):
    x = AddPositionEmbs(self.pos_grad_matmul, name="posembed_input")(x)
    tokens = x.shape[1]
    pad = -tokens % self.token_multiple if self.token_multiple else 0
    if pad:  # padded rows mix into no real token: per-token layers, and masked as keys
      x = jnp.pad(x, ((0, 0), (0, pad), (0, 0)))
    block_kwargs = dict(mlp_dim=self.mlp_dim, num_heads=self.num_heads, dtype=self.dtype,
                        attention_impl=self.attention_impl, cross_attn_heads=self.cross_attn_heads,
                        cross_attn_head_dim=self.cross_attn_head_dim,
                        lean_backward=self.lean_backward, valid_tokens=tokens if pad else None,
                        cross_attn_impl=self.cross_attn_impl,
                        residual_barrier=self.residual_barrier, add_norm_impl=self.add_norm_impl)
    block = Encoder1DBlock
    if self.remat:
      # Inside scan the loop already stops CSE from undoing the rematerialisation.
      block = nn.remat(block, prevent_cse=not self.scan or self.unroll_scan,
                       policy=remat_policy(self.remat_policy))
    if self.scan and self.unroll_scan and not self.is_initializing():
      x = self._unrolled_over_stacked(block, block_kwargs, x, context, context_mask)
    elif self.scan:
      scanned = nn.scan(block, variable_axes={"params": 0}, split_rngs={"params": True},
                        in_axes=(nn.broadcast, nn.broadcast), length=self.depth)
      x, _ = scanned(name="encoderblock", **block_kwargs)(x, context, context_mask)
    else:
      x = self._in_sequence([block(name=f"encoderblock_{i}", defer_residual=True, **block_kwargs)
                             for i in range(self.depth)], x, context, context_mask)
    x = x[:, :tokens]
    return lean.norm_layer(self.lean_backward)(epsilon=LN_EPS, dtype=self.dtype,
                                               name="encoder_norm")(x)

  def _unrolled_over_stacked(self, block, block_kwargs, x, context, context_mask):
    """The blocks one after another in the program, each on its slice of the scanned layout's
    stacked params (which `nn.scan` made at init): the unscanned program's kernels, with a
    parameter tree of the scanned layout's few leaves, so the optimizer takes a kernel or two a
    stacked leaf, where the unscanned layout has one a block. The slices are one `unstack` a
    leaf, whose transpose is one `stack` of the blocks' gradients, which XLA fuses into the
    leaf's Adam kernels. Slicing each block's own (`p[i]`) would transpose to 24 pads summed,
    a bounds test and an add per block for every element of the gradient: 4.9 ms of a batch-256
    step on an H200 (experiments/PERF.md, 2026-12-25 evening). The text's keys and values,
    which depend on no block's input, are made for all blocks at once over the stacked params."""
    stacked = self.variables["params"]["encoderblock"]
    leaves, treedef = jax.tree.flatten(stacked)
    by_leaf = [jax.lax.unstack(leaf) for leaf in leaves]
    context_kv = [None] * self.depth
    if self.cross_attn_heads and context is not None:  # the text's keys and values, all blocks'
      context_kv = jax.lax.unstack(jax.vmap(functools.partial(
          cross_attention.context_keys_values, context=context,
          head_dim=self.cross_attn_head_dim, dtype=self.dtype,
          lean_backward=self.lean_backward))(stacked["CrossAttention_0"]))
    unbound = block(parent=None, defer_residual=True, **block_kwargs)

    def run(i, x, context, context_mask, pending):
      params = {"params": treedef.unflatten([b[i] for b in by_leaf])}
      return unbound.apply(params, x, context, context_mask, pending, context_kv[i])
    return self._in_sequence([functools.partial(run, i) for i in range(self.depth)], x, context,
                             context_mask)

  def _in_sequence(self, blocks, x, context, context_mask):
    """Each of `blocks` ((x, context, mask, pending) -> (x, pending)) in turn: each leaves its
    last residual branch to the next block's first LayerNorm, and the last one's is added here."""
    pending = None
    for run in blocks:
      x, pending = run(x, context, context_mask, pending)
    if pending is None:
      return x
    return lean.residual_add_fn(self.residual_barrier)(x, lean.settle(pending))


class ViT(nn.Module):
  """Patch embedding (no bias), CLS token, encoder. Returns normalised tokens (B, 1 + N, width)."""
  width: int
  depth: int
  mlp_dim: int
  num_heads: int
  patch_size: int
  dtype: Any = jnp.float32
  attention_impl: str = "xla"
  cross_attn_heads: int = 0
  cross_attn_head_dim: int = 64
  scan: bool = False
  remat: bool = False
  remat_policy: str = "nothing"
  conv_impl: str = "lax"  # or "matmul": the patch embedding as `PatchEmbedding`
  lean_backward: bool = True  # lean's LayerNorm, softmax and GELU (model.lean_backward)
  pos_grad_matmul: bool = True  # AddPositionEmbs.grad_as_matmul (model.pos_grad_matmul)
  token_multiple: int = 0  # Encoder.token_multiple (cuDNN attention and model.pad_token_stream)
  cross_attn_impl: str = "xla"  # CrossAttention.impl (model.cross_attention_impl)
  residual_barrier: bool = False  # Encoder1DBlock.residual_barrier (model.residual_barrier)
  add_norm_impl: str = "xla"  # lean.add_norm (model.add_norm_impl)
  unroll_scan: bool = False  # Encoder.unroll_scan (model.unroll_scan)

  @nn.compact
  def __call__(self, image, context=None, context_mask=None):
    p = self.patch_size
    if image.shape[1] % p or image.shape[2] % p:
      raise ValueError(f"image size {image.shape[1:3]} is not a multiple of the patch size {p}")
    if self.conv_impl == "matmul":
      x = PatchEmbedding(self.width, p, self.dtype, name="embedding")(image.astype(self.dtype))
    elif self.conv_impl == "lax":
      x = nn.Conv(self.width, (p, p), strides=(p, p), padding="VALID", use_bias=False,
                  kernel_init=rgbd_kernel_init(), dtype=self.dtype, name="embedding")(
                      image.astype(self.dtype))
    else:
      raise ValueError(f"model.conv_impl must be 'lax' or 'matmul', got {self.conv_impl!r}")
    b, gh, gw, c = x.shape
    x = x.reshape(b, gh * gw, c)  # row-major patch order, as timm's flatten(2)
    cls = self.param("cls", nn.initializers.zeros, (1, 1, c))
    x = jnp.concatenate([jnp.broadcast_to(cls.astype(x.dtype), (b, 1, c)), x], axis=1)
    return Encoder(self.depth, self.mlp_dim, self.num_heads, self.dtype, self.attention_impl,
                   self.cross_attn_heads, self.cross_attn_head_dim, self.scan, self.remat,
                   self.remat_policy, self.lean_backward, self.pos_grad_matmul,
                   self.token_multiple, self.cross_attn_impl, self.residual_barrier,
                   self.add_norm_impl, self.unroll_scan, name="Transformer")(
                       x, context, context_mask)


def stack_block_params(params: dict, depth: int) -> dict:
  """Plain layout (`Transformer/encoderblock_{i}`) -> scanned layout (`Transformer/encoderblock`)."""
  transformer = dict(params["Transformer"])
  blocks = [transformer.pop(f"encoderblock_{i}") for i in range(depth)]
  transformer["encoderblock"] = jax.tree.map(lambda *xs: jnp.stack(xs), *blocks)
  return {**params, "Transformer": transformer}


def unstack_block_params(params: dict, depth: int) -> dict:
  """Scanned layout -> plain layout; the inverse of `stack_block_params`."""
  transformer = dict(params["Transformer"])
  stacked = transformer.pop("encoderblock")
  for i in range(depth):
    transformer[f"encoderblock_{i}"] = jax.tree.map(lambda x, i=i: x[i], stacked)
  return {**params, "Transformer": transformer}


def vit_from_config(model_config, cross_attention_enabled: Optional[bool] = None, **overrides) -> ViT:
  """The ViT described by a `model` ConfigDict (variant, dtype, attention, scan/remat, text)."""
  m = model_config
  enabled = m.text_conditioning if cross_attention_enabled is None else cross_attention_enabled
  kwargs = dict(parse_variant(m.variant), dtype=compute_dtype(m.dtype),
                attention_impl=m.attention_impl, cross_attn_heads=m.cross_attn_heads if enabled else 0,
                cross_attn_head_dim=m.cross_attn_head_dim, scan=m.scan_blocks, remat=m.remat,
                remat_policy=m.get("remat_policy", "nothing"), conv_impl=m.get("conv_impl", "lax"),
                lean_backward=m.get("lean_backward", True),
                pos_grad_matmul=m.get("pos_grad_matmul", True),
                token_multiple=CUDNN_TOKEN_MULTIPLE if (m.attention_impl == "cudnn" and m.get(
                    "pad_token_stream", True)) else 0,
                cross_attn_impl=m.get("cross_attention_impl", "xla"),
                residual_barrier=m.get("residual_barrier", False),
                add_norm_impl=m.get("add_norm_impl", "xla"),
                unroll_scan=m.get("unroll_scan", False))
  if m.attention_impl not in ATTENTION_IMPLS:
    raise ValueError(f"model.attention_impl must be one of {ATTENTION_IMPLS}, got {m.attention_impl!r}")
  kwargs.update(overrides)
  if kwargs["unroll_scan"] and not kwargs["scan"]:
    raise ValueError("model.unroll_scan runs the scanned layout's stacked params block by block: "
                     "it needs model.scan_blocks=True")
  remat_policy(kwargs["remat_policy"])  # a bad name fails here, even with remat off
  return ViT(**kwargs)
