"""Output heads on the ViT tokens: two transposed-conv decoders and the MLP heads.

Each ConvTranspose is PyTorch's ConvTranspose2d(k=3, s=2, padding=1, output_padding=1), which
doubles the grid. In lax terms that is a stride-dilated input padded by (k-1-p, k-1-p+op) = (1, 2)
and a spatially flipped kernel with in/out swapped, i.e. flax `ConvTranspose(padding=((1, 2),
(1, 2)), transpose_kernel=True)`. Its kernel is (kh, kw, out, in): a PyTorch weight (in, out, kh, kw)
converts with `transpose(2, 3, 1, 0)`, no flip.
"""
from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

# PyTorch padding=1, output_padding=1 for kernel 3, stride 2 (see the module docstring).
TORCH_CONVT_PADDING = ((1, 2), (1, 2))


def torch_conv_transpose(features: int, dtype: Any = jnp.float32, name: str = None):
  """The flax equivalent of torch.nn.ConvTranspose2d(in, features, 3, 2, 1, output_padding=1)."""
  return nn.ConvTranspose(features, (3, 3), strides=(2, 2), padding=TORCH_CONVT_PADDING,
                          transpose_kernel=True, dtype=dtype, name=name)


class ConvDecoder(nn.Module):
  """Patch tokens (B, N, C) -> a (B, H, W) map via ConvT/ReLU stages and a final 1-channel ConvT."""
  channels: Sequence[int]
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, tokens):
    b, n, c = tokens.shape
    g = int(round(n ** 0.5))
    if g * g != n:
      raise ValueError(f"{n} patch tokens do not form a square grid")
    x = tokens.reshape(b, g, g, c)  # row-major, as the original's view(B, C, g, g) of token order
    for i, features in enumerate(self.channels):
      x = nn.relu(torch_conv_transpose(features, self.dtype, name=f"ConvTranspose_{i}")(x))
    x = torch_conv_transpose(1, self.dtype, name=f"ConvTranspose_{len(self.channels)}")(x)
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
