"""Colour jitter in pure jnp, with torchvision's ColorJitter semantics, for use inside a jitted step.

Each op follows torchvision.transforms.functional on float images in [0, 1]:
  brightness f: clip(f * x)                      contrast f: clip(f * x + (1 - f) * mean(gray(x)))
  saturation f: clip(f * x + (1 - f) * gray(x))  hue h: rgb -> hsv, hue += h (mod 1), hsv -> rgb
with gray = 0.2989 r + 0.587 g + 0.114 b and factors drawn uniformly from [max(0, 1 - b), 1 + b]
(hue shift from [-h, h]). Like torchvision, the four ops run in a random order per image
(`random_order=False` fixes brightness, contrast, saturation, hue), and an op whose strength is 0 is
skipped entirely, so all-zero strengths are an exact identity. Images are (H, W, 3), channels last.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_GRAY = jnp.array([0.2989, 0.587, 0.114], jnp.float32)


def _blend(image, other, factor):
  return jnp.clip(factor * image + (1.0 - factor) * other, 0.0, 1.0)


def _grayscale(image):
  return jnp.sum(image * _GRAY, axis=-1, keepdims=True)


def adjust_brightness(image, factor):
  return _blend(image, jnp.zeros_like(image), factor)


def adjust_contrast(image, factor):
  return _blend(image, jnp.mean(_grayscale(image)), factor)


def adjust_saturation(image, factor):
  return _blend(image, _grayscale(image), factor)


def rgb_to_hsv(image):
  """torchvision's formulas: h, s, v in [0, 1]; grey pixels get h = s = 0."""
  r, g, b = image[..., 0], image[..., 1], image[..., 2]
  maxc = jnp.max(image, axis=-1)
  minc = jnp.min(image, axis=-1)
  grey = maxc == minc
  chroma = maxc - minc
  s = chroma / jnp.where(grey, 1.0, maxc)
  divisor = jnp.where(grey, 1.0, chroma)
  rc, gc, bc = (maxc - r) / divisor, (maxc - g) / divisor, (maxc - b) / divisor
  hr = jnp.where(maxc == r, bc - gc, 0.0)
  hg = jnp.where((maxc == g) & (maxc != r), 2.0 + rc - bc, 0.0)
  hb = jnp.where((maxc != g) & (maxc != r), 4.0 + gc - rc, 0.0)
  h = jnp.mod((hr + hg + hb) / 6.0 + 1.0, 1.0)
  return jnp.stack([h, s, maxc], axis=-1)


def hsv_to_rgb(hsv):
  h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
  sector = jnp.floor(h * 6.0)
  frac = h * 6.0 - sector
  sector = jnp.mod(sector.astype(jnp.int32), 6)
  p = jnp.clip(v * (1.0 - s), 0.0, 1.0)
  q = jnp.clip(v * (1.0 - s * frac), 0.0, 1.0)
  t = jnp.clip(v * (1.0 - s * (1.0 - frac)), 0.0, 1.0)
  # Rows: sector 0..5; columns: r, g, b.
  table = jnp.stack([
      jnp.stack([v, t, p], -1), jnp.stack([q, v, p], -1), jnp.stack([p, v, t], -1),
      jnp.stack([p, q, v], -1), jnp.stack([t, p, v], -1), jnp.stack([v, p, q], -1)], axis=-2)
  return jnp.take_along_axis(table, sector[..., None, None], axis=-2)[..., 0, :]


def adjust_hue(image, shift):
  hsv = rgb_to_hsv(image)
  hsv = hsv.at[..., 0].set(jnp.mod(hsv[..., 0] + shift, 1.0))
  return hsv_to_rgb(hsv)


def sample_factors(rng, brightness=0.5, contrast=0.5, saturation=0.5, hue=0.25):
  """(brightness, contrast, saturation) factors and the hue shift, as a (4,) float32 array."""
  if not 0.0 <= hue <= 0.5:
    raise ValueError(f"hue strength must be in [0, 0.5], got {hue}")
  for name, value in (("brightness", brightness), ("contrast", contrast),
                      ("saturation", saturation)):
    if value < 0:
      raise ValueError(f"{name} strength must be non-negative, got {value}")
  low = jnp.array([max(0.0, 1 - brightness), max(0.0, 1 - contrast), max(0.0, 1 - saturation),
                   -hue], jnp.float32)
  high = jnp.array([1 + brightness, 1 + contrast, 1 + saturation, hue], jnp.float32)
  return jax.random.uniform(rng, (4,), minval=low, maxval=high)


_OPS = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
_HUE = 3  # the one op that is not a blend


def _blend_op(image, op, factors):
  """adjust_brightness, adjust_contrast or adjust_saturation (op 0, 1 or 2, a traced int) with
  factor `factors[op]`: one blend against the op's other image, the same arithmetic as each."""
  gray = _grayscale(image)
  other = jnp.where(op == 0, 0.0, jnp.where(op == 1, jnp.mean(gray), gray))
  return _blend(image, other, factors[op])


def color_jitter(rng, rgb_float, brightness=0.5, contrast=0.5, saturation=0.5, hue=0.25,
                 random_order=True):
  """Jitters one (H, W, 3) float image in [0, 1]; the result stays in [0, 1]. vmap for batches.

  The random order is one permutation of the active ops per image. Under vmap a `lax.switch` on
  it computes every op at every position and selects, the hue round trip four times; instead
  the blends (brightness, contrast, saturation: one formula) run in their drawn order before
  and after the hue, which runs once, at its drawn place. The same ops in the same order.
  """
  factor_rng, order_rng = jax.random.split(rng)
  factors = sample_factors(factor_rng, brightness, contrast, saturation, hue)
  active = [i for i, strength in enumerate((brightness, contrast, saturation, hue)) if strength]
  if not active:
    return rgb_float
  image = rgb_float.astype(jnp.float32)
  if not random_order:
    for i in active:
      image = _OPS[i](image, factors[i])
    return image
  ops = jnp.asarray(active, jnp.int32)[jax.random.permutation(order_rng, len(active))]
  if _HUE not in active:
    for op in ops:
      image = _blend_op(image, op, factors)
    return image
  hue_at = jnp.argmax(ops == _HUE)
  # The blends in their drawn order with the hue taken out: the j-th is ops[j] before the hue
  # and ops[j + 1] after it.
  blends = [jnp.where(j < hue_at, ops[j], ops[j + 1]) for j in range(len(active) - 1)]
  for j, op in enumerate(blends):
    image = jnp.where(j < hue_at, _blend_op(image, op, factors), image)
  # Kept whole, so that the next contrast's mean does not redo the round trip per pixel it sums.
  image = jax.lax.optimization_barrier(adjust_hue(image, factors[_HUE]))
  for j, op in enumerate(blends):
    image = jnp.where(j >= hue_at, _blend_op(image, op, factors), image)
  return image


def augment_batch(rng, batch_rgb_uint8, data_config):
  """(B, H, W, 3) uint8 -> float32 on the same 0..255 scale, jittered when data_config.augment.

  The scale is kept so that `model.rgb_scale` applies to augmented and raw images alike.
  """
  images = jnp.asarray(batch_rgb_uint8).astype(jnp.float32)
  if not data_config.augment:
    return images
  jitter = lambda key, image: color_jitter(
      key, image / 255.0, data_config.jitter_brightness, data_config.jitter_contrast,
      data_config.jitter_saturation, data_config.jitter_hue) * 255.0
  keys = jax.random.split(rng, images.shape[0])
  return jax.vmap(jitter)(keys, images)
