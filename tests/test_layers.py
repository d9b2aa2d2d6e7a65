"""The model's layers against references: self- and cross-attention (numpy, the padded and cuDNN
forms), the transposed convolutions and decoders (torch, the overlap-add matmuls), the patch
embedding as a matmul and the heads' projection."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax.models import cross_attention, heads, vit


def shapes(tree):
  return jax.tree.map(lambda x: x.shape, tree)


def test_self_attention_matches_a_numpy_reference():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, 5, 12)).astype(np.float32)
  module = vit.MultiHeadDotProductAttention(num_heads=3)
  params = module.init(jax.random.PRNGKey(0), x)["params"]
  got = np.asarray(module.apply({"params": params}, x))
  p = jax.tree.map(np.asarray, params)
  proj = lambda n: np.einsum("btd,dhk->bthk", x, p[n]["kernel"]) + p[n]["bias"]
  q, k, v = proj("query"), proj("key"), proj("value")
  logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(4)
  w = np.exp(logits - logits.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  ref = np.einsum("bhqk,bkhd->bqhd", w, v)
  ref = np.einsum("bthk,hkd->btd", ref, p["out"]["kernel"]) + p["out"]["bias"]
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
  jq, jk, jv = (jnp.asarray(t) for t in (q, k, v))
  np.testing.assert_allclose(vit.dot_product_attention(jq, jk, jv, "xla"),
                             jax.nn.dot_product_attention(jq, jk, jv, implementation="xla"),
                             rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match="attention_impl"):
    vit.dot_product_attention(jq, jk, jv, "flash")


def test_padded_attention_equals_attention_over_the_unpadded_tokens():
  # The cuDNN path's padding and masking, checked with XLA's kernel (cuDNN needs a GPU); an odd
  # token count as ViT's patches + CLS (13 here, padded to 16).
  q, k, v = (jax.random.normal(key, (2, 13, 3, 8)) for key in jax.random.split(
      jax.random.PRNGKey(0), 3))
  padded = jax.jit(lambda q, k, v: vit.padded_dot_product_attention(q, k, v, implementation="xla"))
  plain = jax.jit(lambda q, k, v: vit.dot_product_attention(q, k, v, "xla"))
  np.testing.assert_allclose(padded(q, k, v), plain(q, k, v), rtol=1e-5, atol=1e-5)
  loss = lambda f: lambda *a: jnp.sum(jnp.sin(f(*a)))
  grads = lambda f: jax.jit(jax.grad(loss(f), (0, 1, 2)))(q, k, v)  # one program, not op by op
  for got, want in zip(grads(padded), grads(plain)):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
  even = q[:, :8]  # a multiple already: no padding, no lengths
  np.testing.assert_allclose(vit.padded_dot_product_attention(even, even, even, implementation="xla"),
                             plain(even, even, even), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("scan", [False, True])
def test_padded_token_stream_is_the_unpadded_encoder(scan):
  """Encoder.token_multiple pads the tokens once (5 -> 8) and masks them as keys in every block:
  the real tokens' outputs and every gradient are the unpadded encoder's."""
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(2, 5, 16)), jnp.float32)
  context = jnp.asarray(rng.normal(size=(2, 3, 12)), jnp.float32)
  mask = jnp.asarray([[1, 1, 0], [1, 0, 0]], bool)
  encoder = lambda multiple: vit.Encoder(depth=2, mlp_dim=32, num_heads=2, cross_attn_heads=2,
                                         cross_attn_head_dim=8, scan=scan,
                                         token_multiple=multiple)
  params = jax.jit(encoder(0).init)(jax.random.PRNGKey(0), x, context, mask)
  assert shapes(jax.eval_shape(encoder(8).init, jax.random.PRNGKey(0), x, context, mask)) == \
      shapes(params)

  @jax.jit
  def outputs_and_grads(params, x):
    results = []
    for module in (encoder(0), encoder(8)):
      f = lambda p, x, module=module: module.apply(p, x, context, mask)
      results.append((f(params, x), jax.grad(lambda p, x: jnp.sum(jnp.sin(f(p, x))), (0, 1))(
          params, x)))
    return results

  (plain, plain_grads), (padded, padded_grads) = outputs_and_grads(params, x)
  assert padded.shape == plain.shape == x.shape
  np.testing.assert_allclose(padded, plain, rtol=1e-5, atol=1e-5)
  for got, want in zip(jax.tree.leaves(padded_grads), jax.tree.leaves(plain_grads)):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def _layer_norm(x, p, eps):
  mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def test_cross_attention_matches_a_numpy_reference_with_mask_and_null_kv():
  rng = np.random.default_rng(1)
  heads_, head_dim, width, ctx_dim = 3, 4, 10, 6
  x = rng.normal(size=(2, 5, width)).astype(np.float32)
  ctx = rng.normal(size=(2, 4, ctx_dim)).astype(np.float32)
  mask = np.array([[True, True, True, True], [True, True, False, False]])
  module = cross_attention.CrossAttention(heads_, head_dim)
  params = module.init(jax.random.PRNGKey(0), x, ctx, mask)["params"]
  p = jax.tree.map(np.asarray, params)
  assert p["null_kv"].shape == (2, 1, head_dim)
  got = np.asarray(module.apply({"params": params}, x, ctx, mask))

  ref = np.empty_like(x)
  for b in range(2):
    h = _layer_norm(x[b], p["norm"], 1e-5)
    c = _layer_norm(ctx[b][mask[b]], p["context_norm"], 1e-5)  # drop the padded tokens
    kv = c @ p["to_kv"]["kernel"]
    k = np.concatenate([p["null_kv"][0], kv[:, :head_dim]])
    v = np.concatenate([p["null_kv"][1], kv[:, head_dim:]])
    heads_out = []
    for i in range(heads_):
      q = h @ p["to_q"]["kernel"][:, i]
      s = q @ k.T * head_dim ** -0.5
      w = np.exp(s - s.max(-1, keepdims=True))
      heads_out.append((w / w.sum(-1, keepdims=True)) @ v)
    out = np.stack(heads_out, 1)  # (T, H, d)
    ref[b] = x[b] + np.einsum("thd,hdo->to", out, p["to_out"]["kernel"])
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
  assert not any("bias" in k for k in ("to_q", "to_kv", "to_out") for k in p[k])
  # The text's keys and values made outside (vit.Encoder with unroll_scan): the same layer.
  kv = cross_attention.context_keys_values(params, ctx, head_dim)
  np.testing.assert_array_equal(module.apply({"params": params}, x, ctx, mask, None, kv), got)
  with pytest.raises(ValueError, match="context_kv must be"):
    module.apply({"params": params}, x, ctx, mask, None, kv[..., :head_dim])


def test_fused_cross_attention_is_the_masked_einsum_attention():
  """The cuDNN form of the multi-query cross-attention (padding to multiples of 8, the mask as a
  full bias), checked with XLA's kernel of the same call (cuDNN needs a GPU), against the einsum
  path; the mask need not be a prefix."""
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  q = jax.random.normal(keys[0], (2, 13, 3, 8))
  k, v = (jax.random.normal(key, (2, 5, 8)) for key in keys[1:])
  keep = jnp.asarray([[1, 0, 1, 1, 0], [1, 1, 0, 0, 0]], bool)

  def einsum_attention(q, k, v):
    logits = jnp.einsum("bqhd,bkd->bqhk", q, k * 8 ** -0.5)
    logits = jnp.where(keep[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
    return jnp.einsum("bqhk,bkd->bqhd", jax.nn.softmax(logits, -1), v)

  fused = lambda q, k, v: cross_attention.fused_attention(q, k, v, keep, implementation="xla")
  np.testing.assert_allclose(jax.jit(fused)(q, k, v), jax.jit(einsum_attention)(q, k, v),
                             rtol=1e-5, atol=1e-5)
  grads = lambda f: jax.jit(jax.grad(lambda *a: jnp.sum(jnp.sin(f(*a))), (0, 1, 2)))(q, k, v)
  for got, want in zip(grads(fused), grads(einsum_attention)):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
  with pytest.raises(ValueError, match="cross_attention_impl"):
    cross_attention.CrossAttention(2, 4, impl="flash").init(
        jax.random.PRNGKey(0), jnp.zeros((1, 3, 8)), jnp.zeros((1, 2, 6)))


def test_text_projection_zeroes_padded_rows():
  tokens = jnp.ones((1, 4, 3))
  mask = jnp.array([[True, True, False, False]])
  module = cross_attention.TextProjection(5)
  params = module.init(jax.random.PRNGKey(0), tokens, mask)
  params = jax.tree.map(lambda x: x + 1.0, params)  # non-zero bias
  out = np.asarray(module.apply(params, tokens, mask))
  assert out.shape == (1, 4, 5) and (out[0, 2:] == 0).all() and (out[0, :2] != 0).all()


def test_conv_transpose_equals_torch():
  torch = pytest.importorskip("torch")
  rng = np.random.default_rng(2)
  x = rng.normal(size=(2, 5, 7, 6)).astype(np.float32)  # NHWC, non-square
  layer = torch.nn.ConvTranspose2d(6, 3, 3, stride=2, padding=1, output_padding=1)
  with torch.no_grad():
    ref = layer(torch.from_numpy(x.transpose(0, 3, 1, 2))).numpy().transpose(0, 2, 3, 1)
  params = {"kernel": layer.weight.detach().numpy().transpose(2, 3, 1, 0),
            "bias": layer.bias.detach().numpy()}
  got = heads.torch_conv_transpose(3).apply({"params": params}, x)
  assert got.shape == (2, 10, 14, 3)
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
  shapes_ = shapes(heads.torch_conv_transpose(3).init(jax.random.PRNGKey(0), x)["params"])
  assert shapes_["kernel"] == params["kernel"].shape


@pytest.mark.parametrize("features", [1, 3])
def test_overlap_add_conv_transpose_is_the_conv_transpose(features):
  x = jax.random.normal(jax.random.PRNGKey(4), (2, 5, 7, 6))  # non-square, odd sizes
  plain = heads.torch_conv_transpose(features)
  params = plain.init(jax.random.PRNGKey(5), x)
  params = jax.tree.map(lambda p: p + 0.1, params)  # a nonzero bias too
  want = plain.apply(params, x)
  overlap_add = heads.MatmulConvTranspose(features)
  got = overlap_add.apply(params, x)
  assert got.shape == want.shape == (2, 10, 14, features)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  loss = lambda m: jax.grad(lambda p, x: jnp.sum(jnp.sin(m.apply(p, x))), argnums=(0, 1))
  for g, w in zip(jax.tree.leaves(loss(overlap_add)(params, x)),
                  jax.tree.leaves(loss(plain)(params, x))):
    np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)
  bf16 = heads.MatmulConvTranspose(features, jnp.bfloat16).apply(params, x)
  assert bf16.dtype == jnp.bfloat16
  np.testing.assert_allclose(bf16.astype(np.float32), want, atol=0.02 * float(jnp.abs(want).max()))


def test_decoder_is_a_chain_of_conv_transposes():
  tokens = jax.random.normal(jax.random.PRNGKey(6), (2, 9, 8))
  for impl in heads.CONV_IMPLS:
    module = heads.ConvDecoder((4, 2), impl=impl)
    params = module.init(jax.random.PRNGKey(7), tokens)["params"]
    x = tokens.reshape(2, 3, 3, 8)
    for i in range(3):
      x = heads.torch_conv_transpose(1 if i == 2 else (4, 2)[i]).apply(
          {"params": params[f"ConvTranspose_{i}"]}, x)
      x = x if i == 2 else jax.nn.relu(x)
    np.testing.assert_allclose(module.apply({"params": params}, tokens), x[..., 0], rtol=1e-5,
                               atol=1e-6)


def test_decoder_doubles_the_grid_per_stage():
  tokens = jnp.ones((1, 9, 8))
  module = heads.ConvDecoder((4, 2))
  out = module.apply(module.init(jax.random.PRNGKey(0), tokens), tokens)
  assert out.shape == (1, 24, 24)  # 3 -> 6 -> 12 -> 24


def _assert_same_function(plain, other, x, key):
  """Same params (names, shapes, init), same loss and gradients: a checkpoint serves either.
  Returns the params."""
  params = plain.init(key, x)
  assert all(jax.tree.leaves(jax.tree.map(np.array_equal, params, other.init(key, x))))
  run = lambda module: jax.jit(jax.value_and_grad(
      lambda p: jnp.sum(jnp.tanh(module.apply(p, x)) ** 2)))(params)
  (want, want_grads), (got, got_grads) = run(plain), run(other)
  np.testing.assert_allclose(got, want, rtol=1e-5)
  for g, w in zip(jax.tree.leaves(got_grads), jax.tree.leaves(want_grads)):
    np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)
  return params


def test_matmul_decoder_is_the_conv_transpose_decoder():
  tokens = jax.random.normal(jax.random.PRNGKey(1), (2, 16, 8))
  plain, matmul = (heads.ConvDecoder((6, 4), impl=impl) for impl in heads.CONV_IMPLS)
  params = _assert_same_function(plain, matmul, tokens, jax.random.PRNGKey(2))
  maps = [jax.jit(m.apply)(params, tokens) for m in (plain, matmul)]
  assert maps[0].shape == (2, 32, 32)
  np.testing.assert_allclose(maps[1], maps[0], rtol=1e-5, atol=1e-6)
  bf16 = [jax.jit(heads.ConvDecoder((6, 4), jnp.bfloat16, impl).apply)(params, tokens)
          for impl in heads.CONV_IMPLS]
  np.testing.assert_allclose(bf16[1], bf16[0], atol=0.05 * float(jnp.abs(bf16[0]).max()))
  with pytest.raises(ValueError, match="conv_impl"):
    heads.ConvDecoder((6, 4), impl="deconv").init(jax.random.PRNGKey(0), tokens)


def test_matmul_patch_embedding_is_the_convolution():
  image = jax.random.normal(jax.random.PRNGKey(3), (2, 32, 48, 4))
  kwargs = dict(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=16)
  plain, matmul = (vit.ViT(**kwargs, conv_impl=impl) for impl in heads.CONV_IMPLS)
  _assert_same_function(plain, matmul, image, jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="conv_impl"):
    vit.ViT(**kwargs, conv_impl="fft").init(jax.random.PRNGKey(0), image)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_heads_dense_is_dense_general(dtype):
  """The q/k/v projection with its bias added as a 1-D vector: DenseGeneral's params, init,
  values and gradients (the bias made non-zero, so that its broadcast is checked)."""
  x = jax.random.normal(jax.random.PRNGKey(4), (2, 7, 24), dtype)
  ours, flax_general = vit.HeadsDense((3, 8), dtype), nn.DenseGeneral((3, 8), dtype=dtype)
  key = jax.random.PRNGKey(5)
  params = ours.init(key, x)["params"]
  jax.tree.map(np.testing.assert_array_equal, params, flax_general.init(key, x)["params"])
  params = dict(params, bias=jax.random.normal(jax.random.PRNGKey(6), (3, 8)))
  loss = lambda m: lambda p, x: jnp.sum(m.apply({"params": p}, x).astype(jnp.float32) ** 2)
  assert ours.apply({"params": params}, x).shape == (2, 7, 3, 8)
  np.testing.assert_array_equal(ours.apply({"params": params}, x),
                                flax_general.apply({"params": params}, x))
  for got, want in zip(jax.grad(loss(ours), (0, 1))(params, x),
                       jax.grad(loss(flax_general), (0, 1))(params, x)):
    jax.tree.map(lambda a, b: np.testing.assert_allclose(
        np.asarray(a, np.float32), np.asarray(b, np.float32), rtol=1e-6 if dtype == jnp.float32
        else 1e-2, atol=1e-6 if dtype == jnp.float32 else 1e-2), got, want)
