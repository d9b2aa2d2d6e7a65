"""Output heads on the ViT tokens: two transposed-conv decoders and the MLP heads.

Each ConvTranspose is PyTorch's ConvTranspose2d(k=3, s=2, padding=1, output_padding=1), which
doubles the grid. In lax terms that is a stride-dilated input padded by (k-1-p, k-1-p+op) = (1, 2)
and a spatially flipped kernel with in/out swapped, i.e. flax `ConvTranspose(padding=((1, 2),
(1, 2)), transpose_kernel=True)`. Its kernel is (kh, kw, out, in): a PyTorch weight (in, out, kh, kw)
converts with `transpose(2, 3, 1, 0)`, no flip.

`model.conv_impl = "matmul"` computes the same map without a transposed convolution
(`overlap_add_conv_transpose`): one matmul from each input pixel to its nine kernel taps, then
their overlap-add into the doubled grid (PyTorch: output row o = 2i - 1 + k). It has the same
parameters, so checkpoints load either way. It exists because the weight gradient of the
lhs-dilated convolution a ConvT lowers to is a convolution over a zero-dilated copy of the input,
a cuDNN special case that an H200 ran at 2-8x its roofline (experiments/PERF.md, 2026-12-21
night), while these are dense gemms of exactly the ConvT's FLOPs. (A sub-pixel form, one matmul
of four shifted inputs against a (4 Cin, 4 Cout) matrix of the taps, computes 16 taps for the 9
that exist; its compiled roofline is 4% above this one's for the training step and 10% above for
the closed loop's model stage.)

Either way the decoders' last layer (1 channel at full resolution) is the overlap-add: a ConvT
there would move a zero-dilated copy of its input, where the nine taps per pixel are a fraction.
"""
from typing import Any, Sequence

import flax.linen as nn
from jax import lax
import jax.numpy as jnp

CONV_IMPLS = ("lax", "matmul")  # model.conv_impl: lax convolutions (cuDNN on a GPU) or matmuls

# PyTorch padding=1, output_padding=1 for kernel 3, stride 2 (see the module docstring).
TORCH_CONVT_PADDING = ((1, 2), (1, 2))


def torch_conv_transpose(features: int, dtype: Any = jnp.float32, name: str = None):
  """The flax equivalent of torch.nn.ConvTranspose2d(in, features, 3, 2, 1, output_padding=1)."""
  return nn.ConvTranspose(features, (3, 3), strides=(2, 2), padding=TORCH_CONVT_PADDING,
                          transpose_kernel=True, dtype=dtype, name=name)


def overlap_add_conv_transpose(x, kernel, bias=None):
  """`torch_conv_transpose` of x (B, H, W, Cin) with a flax kernel (3, 3, Cout, Cin) as one matmul
  to all nine taps at the input's resolution, then their overlap-add (PyTorch: o = 2i - 1 + k).

  It computes exactly the ConvT's multiply-adds, with no zero-dilated or shifted copy of the
  input; its intermediate is 9 Cout channels per input pixel (2.25x the output). The taps are
  summed in float32 and the result returned in x's dtype: (B, 2H, 2W, Cout).
  """
  b, h, w, _ = x.shape
  cout = kernel.shape[2]
  # The taps stay in the compute dtype (the gemm accumulates in float32 either way), so that the
  # backward's gemms take bf16 cotangents: with float32 taps (preferred_element_type), jax's
  # transpose of the einsum gives each backward gemm a float32 operand.
  taps = jnp.einsum("bhwi,yxoi->bhwyxo", x, kernel).astype(jnp.float32)

  def phases(t, axis):
    """(even, odd) output rows along spatial `axis` from the tap axis 3: even row 2m takes tap 1
    at m; odd row 2m + 1 takes tap 2 at m and tap 0 at m + 1 (nothing past the edge)."""
    tap = lambda k: jnp.take(t, k, axis=3)
    widths = [(0, 0)] * (t.ndim - 1)
    widths[axis] = (0, 1)
    later = jnp.pad(lax.slice_in_dim(tap(0), 1, None, axis=axis), widths)
    return tap(1), tap(2) + later

  rows = phases(taps, 1)                                        # each (B, H, W, 3, Cout)
  grid = [phases(r, 2) for r in rows]                           # [a][b]: (B, H, W, Cout)
  y = jnp.stack([jnp.stack(grid[a], axis=3) for a in (0, 1)], axis=2)   # (B, H, 2, W, 2, Cout)
  y = y.reshape(b, 2 * h, 2 * w, cout)
  y = y if bias is None else y + bias.astype(jnp.float32)
  return y.astype(x.dtype)


class MatmulConvTranspose(nn.Module):
  """`torch_conv_transpose` with the same params (`kernel` (3, 3, out, in), `bias`), as
  `overlap_add_conv_transpose`."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (3, 3, self.features, x.shape[-1]), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    return overlap_add_conv_transpose(x, kernel, bias)


class ConvDecoder(nn.Module):
  """Patch tokens (B, N, C) -> a (B, H, W) map via ConvT/ReLU stages and a final 1-channel ConvT."""
  channels: Sequence[int]
  dtype: Any = jnp.float32
  impl: str = "lax"  # or "matmul": the same function and params, as overlap-add matmuls

  @nn.compact
  def __call__(self, tokens):
    b, n, c = tokens.shape
    g = int(round(n ** 0.5))
    if g * g != n:
      raise ValueError(f"{n} patch tokens do not form a square grid")
    if self.impl not in CONV_IMPLS:
      raise ValueError(f"model.conv_impl must be one of {CONV_IMPLS}, got {self.impl!r}")
    layer = torch_conv_transpose if self.impl == "lax" else MatmulConvTranspose
    x = tokens.reshape(b, g, g, c)  # row-major, as the original's view(B, C, g, g) of token order
    for i, features in enumerate(self.channels):
      x = nn.relu(layer(features, self.dtype, name=f"ConvTranspose_{i}")(x))
    # The 1-channel layer at full resolution: a ConvT would move a zero-dilated copy of its
    # input (4x), where the overlap-add's nine taps per pixel are a fraction of it.
    x = MatmulConvTranspose(1, self.dtype, name=f"ConvTranspose_{len(self.channels)}")(x)
    return x[..., 0].astype(jnp.float32)


class MlpHead(nn.Module):
  """Dense(hidden) ReLU Dense(out) on the pooled feature; float32 (B, out)."""
  hidden: int
  out: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = nn.relu(nn.Dense(self.hidden, dtype=self.dtype, name="Dense_0")(x))
    return nn.Dense(self.out, dtype=self.dtype, name="Dense_1")(x).astype(jnp.float32)


def decoder_upsampling(channels: Sequence[int]) -> int:
  """How much a `ConvDecoder` with these channels enlarges the patch grid (2 per ConvT)."""
  return 2 ** (len(channels) + 1)
