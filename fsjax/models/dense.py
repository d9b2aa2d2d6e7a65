"""Dense layers with Flax's params, init and values, laid out for what XLA's GPU compile does
with their biases (experiments/PERF.md, training)."""
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def _drawn_flat(fan_in: int, fan_out: int):
  """DenseGeneral's kernel init: lecun_normal drawn as (fan_in, fan_out), reshaped to the
  kernel's shape, so that the values match Flax's."""
  def init(key, shape, dtype):
    return nn.initializers.lecun_normal()(key, (fan_in, fan_out), dtype).reshape(shape)
  return init


class HeadsDense(nn.Module):
  """`nn.DenseGeneral((heads, head_dim))`: the same params (`kernel` (D, heads, head_dim), `bias`
  (heads, head_dim)), init and values, with the bias added as a 1-D vector to the output
  flattened to heads * head_dim.

  On a GPU, XLA folds a 1-D bias into cuBLAS's epilogue. DenseGeneral adds its 2-D bias to the
  4-D output, which XLA instead broadcasts into the output buffer for the gemm to accumulate onto:
  one more write and read of the projection's output, three per block (experiments/PERF.md,
  training, 2026-12-23 evening). The matmul keeps the 3-D kernel, as DenseGeneral's: against the
  kernel reshaped to 2-D, XLA lays the weight gradient out transposed and splits the optimizer's
  update of each q/k/v kernel into three kernels to transpose it back."""
  features: tuple
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    width, flat = x.shape[-1], math.prod(self.features)
    kernel = self.param("kernel", _drawn_flat(width, flat), (width,) + tuple(self.features),
                        jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), tuple(self.features), jnp.float32)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    y = jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
    return (y.reshape(x.shape[:-1] + (flat,)) + bias.reshape(flat)).reshape(y.shape)


class BiasLaterDense(nn.Module):
  """`nn.DenseGeneral(features, axis=(-contract, ..., -1))` (`nn.Dense` for `contract=1`): the same
  params (`kernel` (*contracted, features), `bias` (features,)), init and values, but it returns
  `(x @ kernel, bias)` for a fused residual add and LayerNorm to add the bias (`lean.add_norm`),
  whose backward kernel then sums the bias's gradient with its own instead of XLA in a column
  reduction of its own."""
  features: int
  contract: int = 1
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    contracted = x.shape[x.ndim - self.contract:]
    kernel = self.param("kernel", _drawn_flat(math.prod(contracted), self.features),
                        contracted + (self.features,), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
    x, kernel = nn.dtypes.promote_dtype(x, kernel, dtype=self.dtype)
    axes = (tuple(range(x.ndim - self.contract, x.ndim)), tuple(range(self.contract)))
    return jax.lax.dot_general(x, kernel, (axes, ((), ()))), bias
