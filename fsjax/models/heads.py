"""Output heads on the ViT tokens: two transposed-conv decoders and the MLP heads.

Each ConvTranspose is PyTorch's ConvTranspose2d(k=3, s=2, padding=1, output_padding=1), which
doubles the grid. In lax terms that is a stride-dilated input padded by (k-1-p, k-1-p+op) = (1, 2)
and a spatially flipped kernel with in/out swapped, i.e. flax `ConvTranspose(padding=((1, 2),
(1, 2)), transpose_kernel=True)`. Its kernel is (kh, kw, out, in): a PyTorch weight (in, out, kh, kw)
converts with `transpose(2, 3, 1, 0)`, no flip.

`model.conv_impl = "matmul"` computes the same map without a transposed convolution: output
pixel (2m + a, 2n + b) of phase (a, b) sums the input at (m, n) and its +1 neighbours through the
kernel taps that reach it (PyTorch: o = 2i - 1 + k, so even rows take tap 1 at i = m, odd rows tap
2 at i = m and tap 0 at i = m + 1). That is one matmul of the four shifted inputs (4 Cin) against a
(4 Cin, 4 Cout) matrix of the taps, then a depth-to-space. It has the same parameters, so
checkpoints load either way; it exists because the lhs-dilated convolution a ConvT lowers to is a
cuDNN special case, while this is a dense matmul.

Either way the decoders' last layer (1 channel at full resolution) runs as
`overlap_add_conv_transpose`: one matmul to its nine taps, then their overlap-add. A ConvT there
would move a zero-dilated copy of its input, and the sub-pixel form four shifted ones.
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


# Per axis, the kernel tap that takes output phase a (row 2m + a) from input row m + offset.
_SUBPIXEL_TAPS = {(0, 0): 1, (1, 0): 2, (1, 1): 0}


def subpixel_conv_transpose(x, kernel, bias=None):
  """`torch_conv_transpose` of x (B, H, W, Cin) with a flax kernel (3, 3, Cout, Cin) as one matmul.

  Returns (B, 2H, 2W, Cout), equal to the ConvT up to float summation order.
  """
  b, h, w, cin = x.shape
  cout = kernel.shape[2]
  padded = jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0)))
  shifted = jnp.concatenate([padded[:, dy:dy + h, dx:dx + w] for dy in (0, 1) for dx in (0, 1)],
                            axis=-1)                                       # (B, H, W, 4 Cin)
  zero = jnp.zeros((cin, cout), kernel.dtype)

  def tap(a, dy, b_, dx):
    if (a, dy) not in _SUBPIXEL_TAPS or (b_, dx) not in _SUBPIXEL_TAPS:
      return zero
    return kernel[_SUBPIXEL_TAPS[(a, dy)], _SUBPIXEL_TAPS[(b_, dx)]].T     # (Cin, Cout)

  rows = [jnp.concatenate([tap(a, dy, b_, dx) for a in (0, 1) for b_ in (0, 1)], axis=-1)
          for dy in (0, 1) for dx in (0, 1)]
  matrix = jnp.concatenate(rows, axis=0)                                    # (4 Cin, 4 Cout)
  y = jnp.einsum("bhwi,io->bhwo", shifted, matrix).reshape(b, h, w, 2, 2, cout)
  y = y.transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * w, cout)
  return y if bias is None else y + bias


def overlap_add_conv_transpose(x, kernel, bias=None):
  """`torch_conv_transpose` of x (B, H, W, Cin) with a flax kernel (3, 3, Cout, Cin) as one matmul
  to all nine taps at the input's resolution, then their overlap-add (PyTorch: o = 2i - 1 + k).

  Its intermediate is 9 Cout channels per input pixel, so for a narrow layer (the decoders' last,
  Cout = 1) it moves a fraction of what the ConvT's zero-dilated input (4 Cin) or the sub-pixel
  form's shifted copies (4 Cin) do. Returns (B, 2H, 2W, Cout), accumulated in float32.
  """
  b, h, w, _ = x.shape
  cout = kernel.shape[2]
  taps = jnp.einsum("bhwi,yxoi->bhwyxo", x, kernel, preferred_element_type=jnp.float32)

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


MATMUL_FORMS = {"subpixel": subpixel_conv_transpose, "overlap_add": overlap_add_conv_transpose}


class MatmulConvTranspose(nn.Module):
  """`torch_conv_transpose` with the same params (`kernel` (3, 3, out, in), `bias`), as matmuls:
  `form` is 'subpixel' (`subpixel_conv_transpose`) or 'overlap_add'."""
  features: int
  dtype: Any = jnp.float32
  form: str = "subpixel"

  @nn.compact
  def __call__(self, x):
    if self.form not in MATMUL_FORMS:
      raise ValueError(f"form must be one of {tuple(MATMUL_FORMS)}, got {self.form!r}")
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (3, 3, self.features, x.shape[-1]), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    return MATMUL_FORMS[self.form](x, kernel, bias)


class ConvDecoder(nn.Module):
  """Patch tokens (B, N, C) -> a (B, H, W) map via ConvT/ReLU stages and a final 1-channel ConvT."""
  channels: Sequence[int]
  dtype: Any = jnp.float32
  impl: str = "lax"  # or "matmul": the same function and params, as sub-pixel matmuls

  @nn.compact
  def __call__(self, tokens):
    b, n, c = tokens.shape
    g = int(round(n ** 0.5))
    if g * g != n:
      raise ValueError(f"{n} patch tokens do not form a square grid")
    if self.impl not in CONV_IMPLS:
      raise ValueError(f"model.conv_impl must be one of {CONV_IMPLS}, got {self.impl!r}")
    layer = torch_conv_transpose if self.impl == "lax" else (
        lambda features, dtype, name: MatmulConvTranspose(features, dtype, name=name))
    x = tokens.reshape(b, g, g, c)  # row-major, as the original's view(B, C, g, g) of token order
    for i, features in enumerate(self.channels):
      x = nn.relu(layer(features, self.dtype, name=f"ConvTranspose_{i}")(x))
    # The 1-channel layer at full resolution: either impl would move 4x its input (a zero-dilated
    # or a shifted copy), where the overlap-add's nine taps per pixel are a fraction of it.
    x = MatmulConvTranspose(1, self.dtype, "overlap_add",
                            name=f"ConvTranspose_{len(self.channels)}")(x)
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
