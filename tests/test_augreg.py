"""AugReg .npz loading: fsjax ViT features equal the torch (timm-layout) reference on the same file."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from experiments import torch_reference as ref  # noqa: E402
from fsjax.configs import tiny  # noqa: E402
from fsjax.models import forcesight, vit  # noqa: E402
from fsjax.weights import augreg  # noqa: E402

WIDTH, DEPTH, HEADS, MLP, PATCH = 32, 2, 4, 64, 4


def random_npz(width=WIDTH, depth=DEPTH, heads=HEADS, mlp=MLP, patch=PATCH, grid=4, seed=0):
  """An .npz in vision_transformer's AugReg naming, heads and RGB patch bias included."""
  rng = np.random.default_rng(seed)
  r = lambda *s: rng.normal(0.0, 0.2, s).astype(np.float32)
  hd = width // heads
  w = {"embedding/kernel": r(patch, patch, 3, width), "embedding/bias": r(width),
       "cls": r(1, 1, width), "Transformer/posembed_input/pos_embedding": r(1, grid * grid + 1, width),
       "Transformer/encoder_norm/scale": 1 + r(width), "Transformer/encoder_norm/bias": r(width),
       "head/kernel": r(width, 10), "head/bias": r(10)}
  for i in range(depth):
    p = f"Transformer/encoderblock_{i}/"
    for ln in ("LayerNorm_0", "LayerNorm_2"):
      w[f"{p}{ln}/scale"], w[f"{p}{ln}/bias"] = 1 + r(width), r(width)
    for n in ("query", "key", "value"):
      w[f"{p}MultiHeadDotProductAttention_1/{n}/kernel"] = r(width, heads, hd)
      w[f"{p}MultiHeadDotProductAttention_1/{n}/bias"] = r(heads, hd)
    w[f"{p}MultiHeadDotProductAttention_1/out/kernel"] = r(heads, hd, width)
    w[f"{p}MultiHeadDotProductAttention_1/out/bias"] = r(width)
    w[f"{p}MlpBlock_3/Dense_0/kernel"], w[f"{p}MlpBlock_3/Dense_0/bias"] = r(width, mlp), r(mlp)
    w[f"{p}MlpBlock_3/Dense_1/kernel"], w[f"{p}MlpBlock_3/Dense_1/bias"] = r(mlp, width), r(width)
  return w


@pytest.fixture(scope="module")
def small_vit():
  module = vit.ViT(width=WIDTH, depth=DEPTH, mlp_dim=MLP, num_heads=HEADS, patch_size=PATCH)
  params = module.init(jax.random.PRNGKey(0), jnp.zeros((1, 16, 16, 4)))["params"]
  return module, params


def test_features_match_torch_reference(small_vit):
  module, params = small_vit
  npz = random_npz()
  loaded = augreg.load_npz_vit_params(npz, params)
  cfg = ref.ReferenceConfig(width=WIDTH, depth=DEPTH, num_heads=HEADS, mlp_dim=MLP,
                            patch_size=PATCH, image_size=16)
  torch_vit = ref.VisionTransformer(cfg).eval()
  ref.load_augreg_npz(torch_vit, npz)
  x = np.random.default_rng(1).uniform(0, 1, (2, 16, 16, 4)).astype(np.float32)
  ours = np.asarray(module.apply({"params": loaded}, x))
  with torch.no_grad():
    theirs = torch_vit.forward_features(torch.from_numpy(x).permute(0, 3, 1, 2)).numpy()
  np.testing.assert_allclose(ours, theirs, atol=1e-5, rtol=1e-5)
  kernel = np.asarray(loaded["embedding"]["kernel"])
  np.testing.assert_allclose(kernel[:, :, 3], npz["embedding/kernel"].mean(2), rtol=1e-6)


def test_errors_list_missing_extra_and_misshaped(small_vit):
  _, params = small_vit
  npz = random_npz()
  del npz["Transformer/encoderblock_1/LayerNorm_2/bias"]
  npz["Transformer/encoderblock_7/LayerNorm_0/scale"] = np.ones(WIDTH, np.float32)
  npz["Transformer/encoder_norm/scale"] = np.ones(WIDTH + 1, np.float32)
  with pytest.raises(ValueError) as e:
    augreg.load_npz_vit_params(npz, params)
  msg = str(e.value)
  assert "missing ['Transformer/encoderblock_1/LayerNorm_2/bias']" in msg
  assert "unexpected ['Transformer/encoderblock_7/LayerNorm_0/scale']" in msg
  assert "Transformer/encoder_norm/scale: (33,) in the .npz, (32,) in the model" in msg


def test_resize_posemb_keeps_cls_and_constant_grids():
  pos = np.concatenate([np.full((1, 1, 8), 5.0), np.full((1, 9, 8), 2.0)], 1).astype(np.float32)
  out = augreg.resize_posemb(pos, 37)
  assert out.shape == (1, 37, 8)
  np.testing.assert_allclose(out[0, 0], 5.0)
  np.testing.assert_allclose(out[0, 1:], 2.0, rtol=1e-6)
  with pytest.raises(ValueError, match="square grid"):
    augreg.resize_posemb(pos, 30)


@pytest.mark.parametrize("scan", [False, True])
def test_maybe_load_pretrained_on_forcesight(tmp_path, scan):
  config = tiny.get_config()
  config.model.scan_blocks = scan
  # Random values in the init's shapes: tracing is enough, compiling the init is not needed.
  shapes = jax.eval_shape(lambda: forcesight.init_params(config, jax.random.PRNGKey(0)))
  rng = np.random.default_rng(2)
  params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(s.dtype), shapes)
  assert augreg.maybe_load_pretrained(params, config) is params  # '' = random init
  width, depth, mlp, heads = 96, 3, 384, 3
  npz = random_npz(width, depth, heads, mlp, patch=16, grid=3)  # a 48 px checkpoint, model at the tiny size
  np.savez(tmp_path / "vit.npz", **npz)
  config.model.pretrained_npz = str(tmp_path / "vit.npz")
  loaded = augreg.maybe_load_pretrained(params, config)
  before, after = params["vit"], loaded["vit"]
  if scan:
    before, after = vit.unstack_block_params(before, depth), vit.unstack_block_params(after, depth)
  block = after["Transformer"]["encoderblock_2"]
  np.testing.assert_array_equal(block["MlpBlock_0"]["Dense_1"]["kernel"],
                                npz["Transformer/encoderblock_2/MlpBlock_3/Dense_1/kernel"])
  jax.tree.map(np.testing.assert_array_equal, block["CrossAttention_0"],
               before["Transformer"]["encoderblock_2"]["CrossAttention_0"])
  grid = config.model.image_size // 16  # resized from the checkpoint's 3x3 grid
  assert after["Transformer"]["posembed_input"]["pos_embedding"].shape == (1, grid * grid + 1, width)
  for name in set(params) - {"vit"}:
    assert loaded[name] is params[name]
