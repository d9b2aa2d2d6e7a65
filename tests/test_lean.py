"""fsjax.models.lean: Flax's LayerNorm and the fp32 softmax, same values, a smaller backward."""
import copy

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erfc

from experiments import bench_common, train_cost
from fsjax.models import forcesight, lean


def _relative_error(got, want):
  got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
  return np.abs(got - want).max() / np.abs(want).max()


# Gradients differ from autodiff's by summation order, and in bf16 by the final rounding (one
# bf16 step is 2^-8 relative) or, for softmax, by using the bf16 probabilities.
GRAD_TOLERANCE = {jnp.float32: 1e-5, jnp.bfloat16: 1e-2}


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_layer_norm_is_flax_layer_norm(dtype):
  keys = jax.random.split(jax.random.PRNGKey(0), 4)
  x = (3 * jax.random.normal(keys[0], (3, 7, 64)) + 1).astype(dtype)
  cotangent = jax.random.normal(keys[1], x.shape).astype(dtype)
  flax_norm, lean_norm = nn.LayerNorm(1e-6, dtype=dtype), lean.LayerNorm(1e-6, dtype=dtype)
  params = flax_norm.init(keys[2], x)
  assert jax.tree.map(jnp.shape, lean_norm.init(keys[2], x)) == jax.tree.map(jnp.shape, params)
  params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(keys[3], p.shape), params)

  @jax.jit
  def both(params, x):
    results = []
    for module in (flax_norm, lean_norm):
      y, vjp = jax.vjp(module.apply, params, x)
      results.append((y, *vjp(cotangent)))
    return results

  (y, d_params, d_x), (lean_y, lean_d_params, lean_d_x) = both(params, x)
  assert lean_y.dtype == y.dtype == dtype and lean_d_x.dtype == dtype
  np.testing.assert_array_equal(np.asarray(lean_y, np.float32), np.asarray(y, np.float32))
  assert _relative_error(lean_d_x, d_x) < GRAD_TOLERANCE[dtype]
  for name in ("scale", "bias"):
    assert _relative_error(lean_d_params["params"][name], d_params["params"][name]) < 1e-5


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_softmax_is_the_fp32_softmax_cast(dtype):
  logits = 4 * jax.random.normal(jax.random.PRNGKey(0), (2, 3, 9, 9))
  cotangent = jax.random.normal(jax.random.PRNGKey(1), logits.shape).astype(dtype)
  plain = lambda x: jax.nn.softmax(x.astype(jnp.float32), axis=-1).astype(dtype)
  (y, vjp), (lean_y, lean_vjp) = (jax.vjp(f, logits)
                                  for f in (plain, lambda x: lean.softmax(x, dtype)))
  np.testing.assert_array_equal(np.asarray(lean_y, np.float32), np.asarray(y, np.float32))
  (d_logits,), (lean_d_logits,) = vjp(cotangent), lean_vjp(cotangent)
  assert lean_d_logits.dtype == logits.dtype
  assert _relative_error(lean_d_logits, d_logits) < GRAD_TOLERANCE[dtype]


def _exact_gelu(x64):
  return 0.5 * x64 * erfc(-x64 / np.sqrt(2))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_gelu_is_the_exact_gelu(dtype):
  x = (3 * jax.random.normal(jax.random.PRNGKey(0), (4, 9, 33))).astype(dtype)
  x = jnp.concatenate([x.ravel(), jnp.linspace(-12, 6, 301, dtype=dtype)])  # and the far tail
  cotangent = jax.random.normal(jax.random.PRNGKey(1), x.shape).astype(dtype)
  (y, vjp), (lean_y, lean_vjp) = (jax.vjp(f, x) for f in (
      lambda v: jax.nn.gelu(v, approximate=False), lean.gelu))
  assert lean_y.dtype == dtype
  x64, g64 = np.asarray(x, np.float64), np.asarray(cotangent, np.float64)
  # Forward: within fp32 rounding of the exact GELU everywhere, tail included (erf's 1 + erf
  # cancels there, where |GELU| < 1e-5), and in bf16 no further from it than jax.nn's, which
  # rounds erfc's output and the product to bf16 on the way.
  exact = _exact_gelu(x64)
  lean_error = np.abs(np.asarray(lean_y, np.float64) - exact)
  half_step = np.abs(exact) * float(jnp.finfo(dtype).eps) / 2  # the final rounding's bound
  assert (lean_error <= half_step * 1.0001 + 1e-6).all()
  if dtype == jnp.bfloat16:
    assert lean_error.mean() < np.abs(np.asarray(y, np.float64) - exact).mean()
  # Backward (fp32 inside) against the fp64 derivative: no further from it than autodiff's, which
  # in bf16 works in bf16.
  (d_x,), (lean_d_x,) = vjp(cotangent), lean_vjp(cotangent)
  assert lean_d_x.dtype == dtype
  exact = g64 * (0.5 * erfc(-x64 / np.sqrt(2)) + x64 * np.exp(-0.5 * x64 ** 2) / np.sqrt(2 * np.pi))
  assert _relative_error(lean_d_x, exact) <= max(_relative_error(d_x, exact), 1e-6)
  assert _relative_error(lean_d_x, d_x) < GRAD_TOLERANCE[dtype]


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_add_batch_shared_is_the_broadcast_add(dtype):
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  x = jax.random.normal(keys[0], (5, 7, 16)).astype(dtype)
  shared = jax.random.normal(keys[1], (1, 7, 16)).astype(dtype)
  cotangent = jax.random.normal(keys[2], x.shape).astype(dtype)
  (y, vjp), (lean_y, lean_vjp) = (jax.vjp(f, x, shared)
                                  for f in (jnp.add, lean.add_batch_shared))
  np.testing.assert_array_equal(np.asarray(lean_y, np.float32), np.asarray(y, np.float32))
  (d_x, d_shared), (lean_d_x, lean_d_shared) = vjp(cotangent), lean_vjp(cotangent)
  np.testing.assert_array_equal(np.asarray(lean_d_x, np.float32), np.asarray(d_x, np.float32))
  assert lean_d_shared.shape == shared.shape and lean_d_shared.dtype == dtype
  exact = np.asarray(cotangent, np.float64).sum(0, keepdims=True)
  assert _relative_error(lean_d_shared, exact) < GRAD_TOLERANCE[dtype]
  assert _relative_error(lean_d_shared, d_shared) < GRAD_TOLERANCE[dtype]


def test_lean_model_is_the_plain_model_and_keeps_less():
  """The tiny ForceSight with Flax's norms and softmax and the position embedding's reduce, and
  with lean's: one param tree, the same gradients in fp32, gradients as close to fp32's in bf16,
  and less kept for the backward pass."""
  configs = {}
  for dtype in ("float32", "bfloat16"):
    for lean_backward in (True, False):
      c = copy.deepcopy(bench_common.load_config("tiny"))
      c.model.dtype, c.model.lean_backward = dtype, lean_backward
      c.model.pos_grad_matmul = lean_backward
      configs[dtype, lean_backward] = c
  params = forcesight.init_params(configs["float32", True], jax.random.PRNGKey(0))
  inputs = forcesight.dummy_inputs(configs["float32", True], 2)
  inputs = (jax.random.uniform(jax.random.PRNGKey(1), inputs[0].shape), *inputs[1:])

  def loss(config):
    model = forcesight.build_model(config)
    return lambda p: sum(jnp.sum(y.astype(jnp.float32) ** 2)
                         for y in jax.tree.leaves(model.apply({"params": p}, *inputs)))

  # One program for the four gradients: one compile instead of four.
  grads = dict(zip(configs, jax.jit(lambda p: [jax.grad(loss(c))(p) for c in configs.values()])(
      params)))
  flat = {k: np.concatenate([np.ravel(np.asarray(g, np.float64)) for g in jax.tree.leaves(v)])
          for k, v in grads.items()}
  reference = flat["float32", False]
  scale = np.abs(reference).max()  # some leaves' gradients are summation noise around zero
  np.testing.assert_allclose(flat["float32", True], reference, rtol=1e-4, atol=1e-6 * scale)
  error = {lean_backward: np.linalg.norm(flat["bfloat16", lean_backward] - reference)
           / np.linalg.norm(reference) for lean_backward in (True, False)}
  assert error[True] < 1.5 * error[False] + 1e-3, error
  kept = [train_cost.saved_bytes_per_image(configs["bfloat16", lean_backward])
          for lean_backward in (True, False)]
  assert 0 < kept[0] < 0.8 * kept[1], kept


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_residual_add_is_the_add_with_a_barrier_only_when_differentiated(dtype):
  x, y = (jax.random.normal(jax.random.PRNGKey(i), (3, 5, 8), dtype) for i in (0, 1))
  np.testing.assert_array_equal(lean.residual_add(x, y), x + y)
  cotangent = jax.random.normal(jax.random.PRNGKey(2), x.shape, dtype)
  out, vjp = jax.vjp(lean.residual_add, x, y)
  np.testing.assert_array_equal(out, x + y)
  for grad in vjp(cotangent):
    np.testing.assert_array_equal(grad, cotangent)
  # Inference keeps the plain add (XLA may fold it into the gemm); the differentiated forward
  # keeps the block's output whole.
  assert "optimization_barrier" not in str(jax.make_jaxpr(lean.residual_add)(x, y))
  assert "optimization_barrier" in str(jax.make_jaxpr(lambda a, b: jax.vjp(
      lean.residual_add, a, b)[0])(x, y))
  with pytest.raises(ValueError, match="one shape and dtype"):
    lean.residual_add(x, y[:1])
  with pytest.raises(ValueError, match="one shape and dtype"):
    jax.grad(lambda a: jnp.sum(lean.residual_add(a, y.astype(jnp.float16))))(x)


def test_residual_barrier_is_the_same_model():
  """The tiny ForceSight with and without `model.residual_barrier`: the same outputs and
  gradients."""
  configs = []
  for barrier in (True, False):
    c = copy.deepcopy(bench_common.load_config("tiny"))
    c.model.residual_barrier = barrier
    configs.append(c)
  params = forcesight.init_params(configs[0], jax.random.PRNGKey(0))
  inputs = forcesight.dummy_inputs(configs[0], 2)
  inputs = (jax.random.uniform(jax.random.PRNGKey(1), inputs[0].shape), *inputs[1:])

  def loss(config):
    model = forcesight.build_model(config)
    return lambda p: sum(jnp.sum(y.astype(jnp.float32) ** 2)
                         for y in jax.tree.leaves(model.apply({"params": p}, *inputs)))

  (with_barrier, without) = jax.jit(lambda p: [jax.value_and_grad(loss(c))(p) for c in configs])(
      params)
  np.testing.assert_allclose(with_barrier[0], without[0], rtol=1e-6)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
               with_barrier[1], without[1])
