"""Colour jitter (fsjax/data/augment.py): torchvision's formulas, its hue, and the batch form."""
import colorsys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax.configs import tiny
from fsjax.data import augment


def _np_gray(x):
  return 0.2989 * x[..., 0:1] + 0.587 * x[..., 1:2] + 0.114 * x[..., 2:3]


def _np_blend(a, b, f):
  return np.clip(f * a + (1 - f) * b, 0, 1)


# One compiled jitter per strength setting; eager calls would retrace the switch branches each time.
jitter = jax.jit(augment.color_jitter,
                 static_argnames=("brightness", "contrast", "saturation", "hue", "random_order"))

NP_REFERENCE = {  # torchvision.transforms.functional's tensor formulas, in numpy.
    "brightness": lambda x, f: _np_blend(x, np.zeros_like(x), f),
    "contrast": lambda x, f: _np_blend(x, _np_gray(x).mean(), f),
    "saturation": lambda x, f: _np_blend(x, _np_gray(x), f),
}


@pytest.fixture(scope="module")
def image():
  rng = np.random.default_rng(5)
  x = rng.random((12, 10, 3)).astype(np.float32)
  x[0, :3] = [0.5, 0.5, 0.5]  # grey pixels: hue undefined, must stay grey
  x[1, 0] = [0.0, 0.0, 0.0]
  x[1, 1] = [1.0, 0.2, 0.2]
  return x


@pytest.mark.parametrize("name", ["brightness", "contrast", "saturation"])
def test_single_ops_match_torchvision_formulas(image, name):
  op = jax.jit({"brightness": augment.adjust_brightness, "contrast": augment.adjust_contrast,
                "saturation": augment.adjust_saturation}[name])
  for factor in (0.0, 0.3, 1.0, 1.45):
    np.testing.assert_allclose(op(jnp.asarray(image), factor), NP_REFERENCE[name](image, factor),
                               atol=1e-6)
  # color_jitter with only this op on: the sampled factor lies in [1 - s, 1 + s] and is applied.
  rng = jax.random.PRNGKey(2)
  strengths = {**dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0), name: 0.4}
  factors = augment.sample_factors(jax.random.split(rng)[0], **strengths)
  factor = float(factors[["brightness", "contrast", "saturation"].index(name)])
  assert 0.6 <= factor <= 1.4
  np.testing.assert_allclose(jitter(rng, jnp.asarray(image), **strengths),
                             NP_REFERENCE[name](image, factor), atol=1e-6)


def test_hue_matches_colorsys(image):
  hsv = np.asarray(jax.jit(augment.rgb_to_hsv)(jnp.asarray(image)))
  adjust_hue = jax.jit(augment.adjust_hue)
  ref = np.array([[colorsys.rgb_to_hsv(*p) for p in row] for row in image.astype(np.float64)])
  np.testing.assert_allclose(hsv, ref, atol=1e-6)
  for shift in (-0.25, -0.1, 0.07, 0.25, 0.5):
    got = np.asarray(adjust_hue(jnp.asarray(image), shift))
    want = np.array([[colorsys.hsv_to_rgb((h + shift) % 1.0, s, v) for h, s, v in row]
                     for row in ref])
    np.testing.assert_allclose(got, want, atol=2e-6)
  np.testing.assert_allclose(adjust_hue(jnp.asarray(image), 0.0), image, atol=1e-6)
  np.testing.assert_array_equal(adjust_hue(jnp.asarray(image), 0.3)[0, :3], 0.5)


def test_jitter_identity_and_order(image):
  x = jnp.asarray(image)
  np.testing.assert_array_equal(augment.color_jitter(jax.random.PRNGKey(1), x, 0, 0, 0, 0), x)
  for neutral in ({"brightness": 1.0}, {"contrast": 1.0}, {"saturation": 1.0}):
    op = jax.jit(getattr(augment, "adjust_" + next(iter(neutral))))
    np.testing.assert_allclose(op(x, next(iter(neutral.values()))), x, atol=1e-7)
  # random_order=False is brightness, contrast, saturation, hue with the same sampled factors.
  key = jax.random.PRNGKey(4)
  f = augment.sample_factors(jax.random.split(key)[0])
  fixed = jax.jit(lambda x, f: augment.adjust_hue(augment.adjust_saturation(
      augment.adjust_contrast(augment.adjust_brightness(x, f[0]), f[1]), f[2]), f[3]))(x, f)
  np.testing.assert_allclose(jitter(key, x, random_order=False), fixed, atol=1e-6)
  # With random order the same factors give other results for some keys.
  outputs = [np.asarray(jitter(jax.random.PRNGKey(s), x)) for s in range(8)]
  fixed_order = [np.asarray(jitter(jax.random.PRNGKey(s), x, random_order=False)) for s in range(8)]
  assert any(not np.allclose(a, b, atol=1e-5) for a, b in zip(outputs, fixed_order))
  with pytest.raises(ValueError, match="hue"):
    augment.color_jitter(key, x, hue=0.7)


@pytest.mark.parametrize("strengths", [(0.5, 0.5, 0.5, 0.25), (0.5, 0.5, 0.5, 0.0),
                                       (0.0, 0.4, 0.0, 0.3), (0.0, 0.0, 0.0, 0.2)])
def test_random_order_applies_each_op_once_in_the_drawn_order(image, strengths):
  """The batched jitter (the hue once, the blends around it) against each image's ops applied
  one by one, eagerly, in the order its key draws."""
  batch = np.stack([np.roll(image, s, axis=(0, 1)) for s in range(6)])
  keys = jax.random.split(jax.random.PRNGKey(7), len(batch))
  got = jax.jit(jax.vmap(lambda k, x: augment.color_jitter(k, x, *strengths)))(keys, batch)
  active = [i for i, s in enumerate(strengths) if s]
  for key, x, out in zip(keys, batch, np.asarray(got)):
    factor_rng, order_rng = jax.random.split(key)
    factors = augment.sample_factors(factor_rng, *strengths)
    want = jnp.asarray(x)
    for position in np.asarray(jax.random.permutation(order_rng, len(active))):
      op = active[position]
      want = augment._OPS[op](want, factors[op])
    np.testing.assert_allclose(out, want, atol=2e-6)


def test_augment_batch_range_and_scale(image):
  config = tiny.get_config().data
  config.jitter_brightness = config.jitter_contrast = config.jitter_saturation = 0.9
  config.jitter_hue = 0.5
  batch = (np.stack([image, image[::-1]] * 8) * 255).astype(np.uint8)
  out = np.asarray(jax.jit(lambda r, b: augment.augment_batch(r, b, config))(
      jax.random.PRNGKey(0), batch))
  assert out.shape == batch.shape and out.dtype == np.float32
  assert np.isfinite(out).all() and out.min() >= 0.0 and out.max() <= 255.0
  assert len({float(np.abs(o - b).mean()) for o, b in zip(out, batch)}) == len(batch)
  config.augment = False
  np.testing.assert_array_equal(augment.augment_batch(jax.random.PRNGKey(0), batch, config), batch)
