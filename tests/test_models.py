"""ForceSight network: shapes, init, ablation trees, scan/remat, bf16 and matmul variants, configs."""
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax.configs import forcesight as forcesight_config
from fsjax.configs import tiny
from fsjax.models import forcesight, summary, vit

REPO = pathlib.Path(__file__).resolve().parents[1]


def tiny_config(**model_overrides):
  c = tiny.get_config()
  for k, v in model_overrides.items():
    c.model[k] = v
  return c


def random_inputs(config, batch=2, seed=0):
  rng = np.random.default_rng(seed)
  size, length = config.model.image_size, config.text.max_length
  rgbd = rng.uniform(0, 1, (batch, size, size, 4)).astype(np.float32)
  tokens = rng.normal(size=(batch, length, forcesight.text_encoder_dim(config))).astype(np.float32)
  mask = np.arange(length)[None] < np.array([length, 3])[:batch, None]
  tokens = np.where(mask[..., None], tokens, 0).astype(np.float32)
  return jnp.asarray(rgbd), jnp.asarray(tokens), jnp.asarray(mask)


def shapes(tree):
  return jax.tree.map(lambda x: x.shape, tree)


def param_shapes(config):
  return shapes(jax.eval_shape(lambda: forcesight.init_params(config, jax.random.PRNGKey(0))))


@pytest.fixture(scope="module")
def tiny_model():
  """The tiny config's model, initialised and applied once: compiles are the slow part on CPU.

  An 'rbg' key halves the init compile time against threefry and exercises typed keys.
  """
  c = tiny.get_config()
  params = forcesight.init_params(c, jax.random.key(0, impl="rbg"))
  inputs = random_inputs(c)
  return c, params, inputs, TINY_APPLY({"params": params}, *inputs)


# One jitted apply of the tiny model shared by the tests: every new jax.jit wrapper compiles anew.
TINY_APPLY = jax.jit(forcesight.build_model(tiny.get_config()).apply)


def test_tiny_config_outputs_have_the_contract_shapes(tiny_model):
  out = tiny_model[3]
  size = tiny.get_config().model.image_size
  expected = dict(affordance_logits=(2, size, size), depth=(2, size, size), applied_force=(2, 3),
                  grip_force=(2,), width=(2,), yaw=(2,), primitive_logits=(2, 4))
  for name, shape in expected.items():
    value = getattr(out, name)
    assert value.shape == shape and value.dtype == jnp.float32, name
    assert np.isfinite(np.asarray(value)).all(), name
  assert np.asarray(out.affordance_logits).std() > 0


def test_depth_channel_kernel_starts_as_the_rgb_mean(tiny_model):
  _, params, _, _ = tiny_model
  kernel = np.asarray(params["vit"]["embedding"]["kernel"])
  assert kernel.shape == (16, 16, 4, 96)
  np.testing.assert_allclose(kernel[..., 3, :], kernel[..., :3, :].mean(-2), atol=1e-6)
  assert "bias" not in params["vit"]["embedding"]


def test_ablations_change_only_their_part_of_the_tree(tiny_model):
  c, params, inputs, _ = tiny_model
  base = shapes(params)
  rgb_only = param_shapes(tiny_config(use_depth=False))
  assert rgb_only["vit"]["embedding"]["kernel"] == (16, 16, 3, 96)
  rgb_only["vit"]["embedding"]["kernel"] = base["vit"]["embedding"]["kernel"]
  assert rgb_only == base

  no_text = param_shapes(tiny_config(text_conditioning=False))
  assert "text_projection" not in no_text
  blocks = no_text["vit"]["Transformer"]
  assert all("CrossAttention_0" not in blocks[f"encoderblock_{i}"] for i in range(3))
  stripped = jax.tree.map(lambda x: x, base)
  del stripped["text_projection"]
  for i in range(3):
    del stripped["vit"]["Transformer"][f"encoderblock_{i}"]["CrossAttention_0"]
  assert no_text == stripped


def test_rgb_only_model_ignores_the_depth_channel(tiny_model):
  c = tiny_config(use_depth=False)
  params = jax.tree.map(lambda x: x, tiny_model[1])
  params["vit"]["embedding"]["kernel"] = params["vit"]["embedding"]["kernel"][..., :3, :]
  rgbd, tokens, mask = tiny_model[2]
  apply = jax.jit(forcesight.build_model(c).apply)
  a = apply({"params": params}, rgbd, tokens, mask)
  b = apply({"params": params}, rgbd.at[..., 3].set(7.0), tokens, mask)
  np.testing.assert_array_equal(a.affordance_logits, b.affordance_logits)


def test_text_changes_outputs_only_through_unpadded_tokens(tiny_model):
  c, params, (rgbd, tokens, mask), out = tiny_model
  apply = TINY_APPLY
  padded_changed = jnp.where(mask[..., None], tokens, 5.0)  # garbage in padded rows only
  same = apply({"params": params}, rgbd, padded_changed, mask)
  np.testing.assert_allclose(same.applied_force, out.applied_force, rtol=1e-5, atol=1e-6)
  other = apply({"params": params}, rgbd, tokens[::-1], mask[::-1])
  assert not np.allclose(other.applied_force, out.applied_force)


@pytest.mark.parametrize("scan,remat", [(True, True), (False, True)])
def test_scan_and_remat_give_the_plain_outputs(tiny_model, scan, remat):
  c, params, inputs, out = tiny_model
  variant = tiny_config(scan_blocks=scan, remat=remat)
  if scan:
    params = dict(params, vit=vit.stack_block_params(params["vit"], 3))
    assert shapes(params) == param_shapes(variant)
  got = jax.jit(forcesight.build_model(variant).apply)({"params": params}, *inputs)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(out)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
  if scan:
    back = vit.unstack_block_params(params["vit"], 3)
    assert shapes(back) == shapes(tiny_model[1]["vit"])


def test_unrolled_scan_is_the_scanned_model(tiny_model):
  """model.unroll_scan: the scanned layout's params (the same init), the blocks unrolled; the
  scanned model's outputs and parameter gradients, with remat too."""
  c, plain_params, inputs, out = tiny_model
  scanned, unrolled = tiny_config(scan_blocks=True), tiny_config(scan_blocks=True, unroll_scan=True)
  key = jax.random.PRNGKey(3)
  params = forcesight.init_params(scanned, key)
  jax.tree.map(np.testing.assert_array_equal, forcesight.init_params(unrolled, key), params)
  models = [forcesight.build_model(v) for v in
            (scanned, unrolled, tiny_config(scan_blocks=True, unroll_scan=True, remat=True))]

  @jax.jit
  def outputs_and_grads(params):
    def loss(p, model):
      o = model.apply({"params": p}, *inputs)
      return sum(jnp.sum(jnp.tanh(x) ** 2) for x in jax.tree.leaves(o)), o
    return [jax.grad(loss, has_aux=True)(params, m) for m in models]

  (want_grads, want), *others = outputs_and_grads(params)
  for got_grads, got in others:
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(got_grads), jax.tree.leaves(want_grads)):
      # fp32 sums in another order (the text's keys and values batched over the blocks): the
      # error scales with the leaf's gradients, up to 66 here.
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * max(1.0, float(np.abs(b).max())))
  stacked = dict(plain_params, vit=vit.stack_block_params(plain_params["vit"], 3))
  for a, b in zip(jax.tree.leaves(models[1].apply({"params": stacked}, *inputs)),
                  jax.tree.leaves(out)):  # and the plain model's, in the other layout
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="unroll_scan"):
    vit.vit_from_config(tiny_config(unroll_scan=True).model)


def test_remat_policies_give_the_plain_gradients_and_keep_less():
  """Each policy is the same function; what it keeps for the backward pass (the residuals the
  vjp closes over) shrinks from the plain scan to 'dots', to 'dots_with_no_batch_dims', to
  'nothing'."""
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(2, 5, 16)), jnp.float32)
  context = jnp.asarray(rng.normal(size=(2, 3, 12)), jnp.float32)
  mask = jnp.asarray([[1, 1, 0], [1, 0, 0]], bool)
  encoder = lambda **kw: vit.Encoder(depth=2, mlp_dim=32, num_heads=2, cross_attn_heads=2,
                                     cross_attn_head_dim=8, scan=True, **kw)
  params = jax.jit(encoder().init)(jax.random.PRNGKey(0), x, context, mask)
  variants = [{}] + [dict(remat=True, remat_policy=p)
                     for p in ("dots", "dots_with_no_batch_dims", "nothing")]
  losses = [lambda p, x, m=encoder(**kw): (m.apply(p, x, context, mask) ** 2).sum()
            for kw in variants]
  kept = [summary.backward_residual_bytes(loss, params, x) for loss in losses]
  # One program for all four gradients: one compile instead of four.
  grads = jax.jit(lambda p, x: [jax.grad(loss, argnums=(0, 1))(p, x) for loss in losses])(params, x)
  for variant, got in zip(variants[1:], grads[1:]):
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(grads[0])):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=str(variant))
  assert kept == sorted(kept, reverse=True) and len(set(kept)) == 4, kept
  with pytest.raises(ValueError, match="remat_policy"):
    vit.vit_from_config(tiny_config(remat_policy="everything").model)


def test_matmul_convolutions_give_the_plain_outputs(tiny_model):
  c, params, inputs, out = tiny_model
  variant = tiny_config(conv_impl="matmul")
  assert shapes(params) == param_shapes(variant)
  got = jax.jit(forcesight.build_model(variant).apply)({"params": params}, *inputs)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(out)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_bfloat16_compute_is_close_to_float32(tiny_model):
  c, params, inputs, out = tiny_model
  got = jax.jit(forcesight.build_model(tiny_config(dtype="bfloat16")).apply)(
      {"params": params}, *inputs)
  for name in ("affordance_logits", "depth", "applied_force", "primitive_logits"):
    a, b = np.asarray(getattr(got, name)), np.asarray(getattr(out, name))
    assert a.dtype == np.float32
    scale = np.abs(b).max() + 1e-3
    assert np.abs(a - b).max() < 0.05 * scale, name


def test_cudnn_attention_pads_the_token_stream_once():
  config = tiny_config(attention_impl="cudnn")
  assert vit.vit_from_config(config.model).token_multiple == vit.CUDNN_TOKEN_MULTIPLE
  config.model.pad_token_stream = False
  assert vit.vit_from_config(config.model).token_multiple == 0
  assert vit.vit_from_config(tiny_config().model).token_multiple == 0  # xla attention: no padding


def test_preprocess_orders_and_scales_channels():
  c = tiny_config()
  rgb = np.zeros((2, 3, 3), np.uint8)
  rgb[..., 0], rgb[..., 2] = 255, 51
  depth = np.full((2, 3), 0.5, np.float32)
  c.model.depth_scale = 2.0
  out = np.asarray(forcesight.preprocess(rgb, depth, c))
  np.testing.assert_allclose(out[0, 0], [1.0, 0.0, 0.2, 1.0], rtol=1e-6)
  c.model.channel_order = "bgr"
  c.model.use_depth = False
  out = np.asarray(forcesight.preprocess(rgb, depth, c.model))
  np.testing.assert_allclose(out[0, 0], [0.2, 0.0, 1.0, 0.0], rtol=1e-6)
  with pytest.raises(ValueError):
    forcesight.preprocess(rgb, depth[:1], c)


def test_bad_inputs_raise_clear_errors(tiny_model):
  c, params, (rgbd, tokens, mask), _ = tiny_model
  model = forcesight.build_model(c)
  with pytest.raises(ValueError, match="rgbd"):
    model.apply({"params": params}, rgbd[..., :3], tokens, mask)
  with pytest.raises(ValueError, match="text_tokens"):
    model.apply({"params": params}, rgbd, tokens, mask[:, :2])
  with pytest.raises(ValueError, match="variant"):
    vit.parse_variant("XL/16")
  with pytest.raises(ValueError, match="px"):
    param_shapes(tiny_config(decoder_channels=(8, 4)))


def test_text_encoder_dim_reads_t5_config_without_weights(tmp_path):
  c = tiny_config()
  assert forcesight.text_encoder_dim(c) == 384
  (tmp_path / "config.json").write_text('{"d_model": 768}')
  c.text.encoder, c.text.path = "t5", str(tmp_path)
  assert forcesight.text_encoder_dim(c.text) == 768
  c.text.path = str(tmp_path / "missing")
  with pytest.raises(ValueError, match="config.json"):
    forcesight.text_encoder_dim(c)
  c.text.encoder = "bert"
  with pytest.raises(ValueError, match="Unknown"):
    forcesight.text_encoder_dim(c)


def test_forcesight_parameter_count_matches_the_original():
  rows = dict(summary.parameter_table(summary.param_shapes(forcesight_config.get_config())))
  total = sum(rows.values())
  assert abs(total - 345.7e6) / 345.7e6 < 0.005
  # Original 345,736,466 less its unused fingertip head (263,942) and the 384- vs 768-wide text
  # projection input (294,912).
  assert total == 345_736_466 - 263_942 - 294_912
  assert rows["vit embedding"] + rows["vit blocks"] + rows["vit norm"] == 303_562_752
  assert rows["cross-attention"] == 24 * 1_150_592
  assert rows["affordance decoder"] + rows["depth decoder"] == 12_390_402
  assert rows["text projection"] == 384 * 768 + 768


def test_gpu_config_is_the_forcesight_model_with_the_fast_settings():
  """forcesight_gpu changes how the step computes, the blocks' param layout and its batch,
  nothing else: each of those options computes the same function of the same params (their own
  tests), so checkpoints move between the two (test_train: the layouts converted on load)."""
  from fsjax.configs import forcesight_gpu
  fast, paper = forcesight_gpu.get_config().to_dict(), forcesight_config.get_config().to_dict()
  compute = {"dtype": "bfloat16", "attention_impl": "cudnn", "conv_impl": "matmul",
             "add_norm_impl": "pallas", "cross_attention_impl": "pallas", "scan_blocks": True,
             "unroll_scan": True}
  assert {k: fast["model"][k] for k in compute} == compute
  assert fast["data"]["batch_size"] == 256
  for key in compute:
    fast["model"][key] = paper["model"][key]
  fast["data"]["batch_size"] = paper["data"]["batch_size"]
  assert fast == paper


def test_summary_cli_prints_the_total_last():
  out = subprocess.run([sys.executable, "-m", "fsjax.models.summary",
                        "--config=fsjax/configs/tiny.py"], capture_output=True, text=True,
                       check=True, cwd=REPO, env=dict(os.environ, JAX_PLATFORMS="cpu")).stdout
  total = sum(n for _, n in summary.parameter_table(summary.param_shapes(tiny.get_config())))
  assert out.strip().splitlines()[-1] == f"params: {total}"
