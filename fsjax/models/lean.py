"""LayerNorm and softmax with hand-written VJPs that keep less for the backward pass.

Autodiff of Flax's LayerNorm in bf16 keeps three fp32 tensors of the input's size per norm
(x - mean, the normalised x, the scaled output), and of an fp32 softmax cast to bf16 it keeps the
fp32 probabilities beside the bf16 ones. In a scanned ViT-L these fp32 copies are over a third
of what each block keeps, and on a GPU every kept tensor is also zero-filled, written into the
scan's stacked buffer and read back: memory traffic, not arithmetic (experiments/PERF.md,
training). These versions compute the same forward values (bit for bit, but for the GELU's, which
are within fp32 rounding of the exact one) and keep only
- LayerNorm: its input (in its own dtype) and the per-token mean and reciprocal deviation;
- the exact GELU: its input, from which the backward recomputes the slope in fp32 (autodiff keeps
  erfc's bf16 output too: one more activation of the MLP's width to write and read back). Both
  directions use erf, not erfc: on a GPU these elementwise kernels are bound by arithmetic, and
  XLA's fp32 erfc is about three times erf's instructions (experiments/PERF.md, training);
- softmax: its output in the output dtype (bf16 under the bf16 policy), from which the backward
  recomputes what it needs in fp32. That rounds the probabilities the backward uses to bf16,
  within the bf16 policy's tolerance.
"""
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fsjax.models import fused_norm


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def layer_norm(x, scale, bias, epsilon: float, dtype: Any):
  """Flax `nn.LayerNorm(epsilon, dtype)` over the last axis, same values (fp32 statistics)."""
  return _layer_norm_fwd(x, scale, bias, epsilon, dtype)[0]


def _layer_norm_fwd(x, scale, bias, epsilon, dtype):
  x32 = x.astype(jnp.float32)
  mean, rstd = fused_norm.statistics(x32, epsilon)
  y = fused_norm.normalize(x32, mean, rstd, scale, bias)
  return y.astype(dtype), (x, mean, rstd, scale)


def _layer_norm_bwd(epsilon, dtype, saved, grad):
  del epsilon, dtype
  x, mean, rstd, scale = saved
  normed = (x.astype(jnp.float32) - mean) * rstd
  grad = grad.astype(jnp.float32)
  outer = tuple(range(grad.ndim - 1))
  d_scale, d_bias = (grad * normed).sum(outer), grad.sum(outer)
  d_x = fused_norm.input_grad(normed, grad, scale, rstd)
  return d_x.astype(x.dtype), d_scale.astype(scale.dtype), d_bias.astype(scale.dtype)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class LayerNorm(nn.Module):
  """`nn.LayerNorm(epsilon, dtype)` with its params (`scale`, `bias`, fp32) and values; the
  backward keeps the input and per-token statistics only (module docstring)."""
  epsilon: float = 1e-6
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, residual=None, residual_bias=None, uses: int = 1):
    """LayerNorm(x); with `residual`, `(s, LayerNorm(s))` for `s = x + residual (+
    residual_bias)` as one op (`fused_norm.add_layer_norm`'s Pallas kernels, once for each of
    `uses` consumers: `add_norm`)."""
    features = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones_init(), (features,), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (features,), jnp.float32)
    if residual is None:
      return layer_norm(x, scale, bias, self.epsilon, self.dtype)
    return fused_norm.add_layer_norm(x, residual, scale, bias, epsilon=self.epsilon,
                                     dtype=self.dtype, impl="pallas", y_bias=residual_bias,
                                     uses=uses)


def plain_softmax(logits, dtype: Any):
  """The fp32 softmax cast to `dtype`, as autodiff sees it (it keeps the fp32 result too)."""
  return jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(dtype)


def softmax(logits, dtype: Any):
  """`plain_softmax`'s values, keeping only the result for the backward pass."""
  return _softmax(logits, jnp.dtype(dtype), jnp.dtype(logits.dtype))


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _softmax(logits, dtype, logits_dtype):
  return _softmax_fwd(logits, dtype, logits_dtype)[0]


def _softmax_fwd(logits, dtype, logits_dtype):
  del logits_dtype
  probs = plain_softmax(logits, dtype)
  return probs, probs


def _softmax_bwd(dtype, logits_dtype, probs, grad):
  del dtype
  p, g = probs.astype(jnp.float32), grad.astype(jnp.float32)
  return ((p * (g - (g * p).sum(-1, keepdims=True))).astype(logits_dtype),)


_softmax.defvjp(_softmax_fwd, _softmax_bwd)


_SQRT_HALF = 0.5 ** 0.5
_RSQRT_2PI = (2 * 3.141592653589793) ** -0.5


@jax.custom_vjp
def gelu(x):
  """The exact (erf) GELU, computed in fp32 and rounded once to x's dtype, keeping only its input
  for the backward pass (autodiff also keeps erfc's output, in x's dtype).

  `jax.nn.gelu(x, approximate=False)` computes x * erfc(-x / sqrt 2) / 2 in x's dtype. Here it is
  x * (1 + erf(x / sqrt 2)) / 2 in fp32: the same function, within fp32 rounding. erfc keeps its
  relative precision in the far negative tail, where 1 + erf cancels, but there |GELU| is under
  1e-5 and the absolute error stays under 1e-6; in bf16 the one rounding makes this form the
  closer of the two to the exact GELU. XLA's fp32 erfc is two rational approximations and an exp
  under a select, about 80 PTX instructions an element against erf's 29, and on a GPU the GELU's
  kernels are bound by that arithmetic, not by memory (experiments/PERF.md, training).
  """
  return _gelu_fwd(x)[0]


def _half_one_plus_erf(x32):
  return 0.5 + 0.5 * jax.lax.erf(x32 * _SQRT_HALF)


def _gelu_fwd(x):
  x32 = x.astype(jnp.float32)
  return (x32 * _half_one_plus_erf(x32)).astype(x.dtype), x


def _gelu_bwd(x, grad):
  x32 = x.astype(jnp.float32)
  slope = _half_one_plus_erf(x32) + x32 * _RSQRT_2PI * jnp.exp(-0.5 * x32 * x32)
  return ((grad.astype(jnp.float32) * slope).astype(x.dtype),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)


@jax.custom_vjp
def add_batch_shared(x, shared):
  """`x + shared` for `shared` (1, ...) broadcast over x's batch; same values and gradients, but
  the gradient for `shared`, a sum over the batch, is a matmul against ones.

  As a reduce, that sum is the one op on a ViT's residual stream that XLA's GPU layout assignment
  lays out by itself: it puts the batch minor-most for it, and every residual add and LayerNorm of
  every block then transposes between that layout and the matmuls' batch-major rows (with the
  LayerNorm weight gradients' fp32 products written out transposed). A matmul's operand is
  batch-major, so the stream stays batch-major (experiments/PERF.md, training).
  """
  return x + shared


def _add_batch_shared_fwd(x, shared):
  return x + shared, None


def _add_batch_shared_bwd(_, grad):
  b = grad.shape[0]
  ones = jnp.ones((1, b), grad.dtype)  # a (1, B) matrix: a vector would become a reduce again
  summed = jnp.einsum("kb,bn->kn", ones, grad.reshape(b, -1),
                      preferred_element_type=jnp.float32)
  return grad, summed.reshape((1,) + grad.shape[1:]).astype(grad.dtype)


add_batch_shared.defvjp(_add_batch_shared_fwd, _add_batch_shared_bwd)


@jax.custom_vjp
def residual_add(x, y):
  """`x + y` for a residual stream x and a block's output y; the same values and gradients.

  Differentiated, the forward keeps y whole (an optimization barrier) so that XLA cannot fold
  the add into the gemm that made y. Folded, the gemm accumulates onto x's buffer in place
  (cuBLAS's beta = 1), and since the next LayerNorm's backward still reads x, XLA first copies
  the stream: one more write and read of it per residual add, three per ViT block. Unfolded, the
  add joins the next LayerNorm's statistics kernel, which reads x anyway (experiments/PERF.md,
  training, 2026-12-23 evening). Without differentiation (inference) nothing keeps x, so the
  add stays folded and free. On an H100 the step measured 0.9% slower with it than folded
  (PERF.md, training, 2026-12-23 night), so `model.residual_barrier` is off by default."""
  _check_residual(x, y)
  return x + y


def _check_residual(x, y):
  if x.shape != y.shape or x.dtype != y.dtype:  # a broadcast or a promotion: not a residual add
    raise ValueError(f"residual_add takes two arrays of one shape and dtype, got "
                     f"{x.shape} {x.dtype} and {y.shape} {y.dtype}")


def _residual_add_fwd(x, y):
  _check_residual(x, y)
  return x + jax.lax.optimization_barrier(y), None


def _residual_add_bwd(_, grad):
  return grad, grad


residual_add.defvjp(_residual_add_fwd, _residual_add_bwd)


def norm_layer(lean: bool):
  """The LayerNorm class a model builds: this module's (`model.lean_backward`) or Flax's."""
  return LayerNorm if lean else nn.LayerNorm


def gelu_fn(lean: bool):
  """x -> the exact GELU: this module's (`model.lean_backward`) or jax.nn's."""
  return gelu if lean else (lambda x: jax.nn.gelu(x, approximate=False))


def residual_add_fn(barrier: bool):
  """(x, y) -> x + y for the residual adds: `residual_add` (`model.residual_barrier`) or jnp's."""
  return residual_add if barrier else jnp.add


def softmax_fn(lean: bool):
  """(logits, dtype) -> probabilities in dtype: this module's softmax or `plain_softmax`."""
  return softmax if lean else plain_softmax


def add_norm(norm: nn.Module, x, pending, impl: str, barrier: bool, uses: int = 1):
  """`(s, norm(s))` for the residual stream `s = x + pending` (just x for `pending=None`); with
  `uses` > 1, `(s, (norm(s),) * uses)`, one for each consumer.

  A ViT's residual adds are each deferred to the LayerNorm that follows them, so that with
  `impl="pallas"` (`model.add_norm_impl`; this module's LayerNorm only) the pair is one op whose
  backward owns the cotangent sum at s (`fused_norm`). There `pending` may be `(y, bias)`, the
  output of a layer whose bias the op adds, so that the bias's gradient comes out of the same
  kernel. With `impl="xla"` it is the add (`residual_add_fn(barrier)`) and then the norm, as they
  were before deferral: the same program. Several uses matter to the Pallas op only: its
  backward then takes each consumer's cotangent and sums them itself (`fused_norm`).
  """
  fused_norm.check_impl(impl, x.shape[-1])
  copies = lambda h: h if uses == 1 else (h,) * uses
  if pending is None:
    return x, copies(norm(x))
  if impl == "pallas":
    if not isinstance(norm, LayerNorm):
      raise ValueError("model.add_norm_impl='pallas' needs model.lean_backward (its LayerNorm)")
    y, bias = pending if isinstance(pending, tuple) else (pending, None)
    return norm(x, y, bias, uses)
  s = residual_add_fn(barrier)(x, pending)
  return s, copies(norm(s))


def settle(pending):
  """A pending residual branch as one array: `y + bias` for `(y, bias)` (as a Dense adds it)."""
  if isinstance(pending, tuple):
    y, bias = pending
    return y + bias.astype(y.dtype)
  return pending
