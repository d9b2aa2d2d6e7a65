"""The ForceSight network: RGB-D ViT with text cross-attention, two map decoders and MLP heads.

`ForceSight(config)` takes the full ConfigDict or its `model` part and reads only `model`;
`build_model` freezes it so the module hashes and jitted applies are reused. The text encoder is outside the network: its frozen token
embeddings come in as `text_tokens (B, L, D)` with a boolean `text_mask (B, L)`; `init_params` reads
D from the text config through `text_encoder_dim`, which never loads weights.

Param tree: `vit` (AugReg names, cross-attention inside each block), `text_projection`,
`affordance_decoder`, `depth_decoder`, and the heads `applied_force`, `grip_force`, `width`, `yaw`,
`primitive`.
"""
import json
import os
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from fsjax.models import cross_attention, heads, vit

MINILM_DIM = 384


@flax.struct.dataclass
class ForceSightOutputs:
  affordance_logits: jax.Array  # (B, H, W) raw logits
  depth: jax.Array              # (B, H, W) ray distance * model.depth_output_scale
  applied_force: jax.Array      # (B, 3) N
  grip_force: jax.Array         # (B,) N
  width: jax.Array              # (B,) m
  yaw: jax.Array                # (B,) rad
  primitive_logits: jax.Array   # (B, num_primitives)


def _model_config(config) -> ml_collections.ConfigDict:
  return config.model if "model" in config else config


class ForceSight(nn.Module):
  config: Any  # the full ConfigDict or its `model` part (see fsjax/configs/common.py)

  @nn.compact
  def __call__(self, rgbd, text_tokens, text_mask, train: bool = False):
    del train  # no dropout or batch statistics anywhere in the network
    c = _model_config(self.config)
    size = c.image_size
    if rgbd.ndim != 4 or rgbd.shape[1:] != (size, size, 4):
      raise ValueError(f"rgbd must be (B, {size}, {size}, 4), got {rgbd.shape}")
    b = rgbd.shape[0]
    if text_tokens.ndim != 3 or text_tokens.shape[0] != b or text_mask.shape != text_tokens.shape[:2]:
      raise ValueError(f"text_tokens must be (B={b}, L, D) with a (B, L) mask, got "
                       f"{text_tokens.shape} and {text_mask.shape}")
    dtype = vit.compute_dtype(c.dtype)
    variant = vit.parse_variant(c.variant)
    grid = size // variant["patch_size"]
    if grid * heads.decoder_upsampling(c.decoder_channels) != size:
      raise ValueError(f"decoders with {len(c.decoder_channels) + 1} ConvT stages turn the "
                       f"{grid}x{grid} patch grid into "
                       f"{grid * heads.decoder_upsampling(c.decoder_channels)} px, not {size}")

    image = rgbd if c.use_depth else rgbd[..., :3]
    context = None
    if c.text_conditioning:
      context = cross_attention.TextProjection(c.context_dim, dtype, name="text_projection")(
          text_tokens, text_mask)
    tokens = vit.vit_from_config(c, name="vit")(image, context, text_mask)

    patches = tokens[:, 1:]
    pooled = patches.mean(axis=1)
    decoder = lambda name: heads.ConvDecoder(tuple(c.decoder_channels), dtype,
                                             c.get("conv_impl", "lax"), name=name)
    head = lambda out, name: heads.MlpHead(c.head_hidden, out, dtype, name=name)(pooled)
    return ForceSightOutputs(
        affordance_logits=decoder("affordance_decoder")(patches),
        depth=decoder("depth_decoder")(patches),
        applied_force=head(3, "applied_force"),
        grip_force=head(1, "grip_force")[:, 0],
        width=head(1, "width")[:, 0],
        yaw=head(1, "yaw")[:, 0],
        primitive_logits=head(c.num_primitives, "primitive"),
    )


def preprocess(rgb_uint8, depth_m, model_config):
  """RGB uint8 (..., H, W, 3) and z-depth in metres (..., H, W) -> network input (..., H, W, 4).

  Applies the model's channel order and scales; the depth channel is zeros when use_depth is off.
  """
  m = _model_config(model_config)
  rgb = jnp.asarray(rgb_uint8)
  depth = jnp.asarray(depth_m, jnp.float32)
  if rgb.shape[-1] != 3 or depth.shape != rgb.shape[:-1]:
    raise ValueError(f"expected rgb (..., H, W, 3) and depth (..., H, W), got {rgb.shape} and "
                     f"{depth.shape}")
  if m.channel_order not in ("rgb", "bgr"):
    raise ValueError(f"model.channel_order must be 'rgb' or 'bgr', got {m.channel_order!r}")
  if m.channel_order == "bgr":
    rgb = rgb[..., ::-1]
  rgb = rgb.astype(jnp.float32) * m.rgb_scale
  depth = depth * m.depth_scale if m.use_depth else jnp.zeros_like(depth)
  return jnp.concatenate([rgb, depth[..., None]], axis=-1)


def text_encoder_dim(config) -> int:
  """Width of the text encoder's tokens from the text config (or the full config), without weights."""
  t = config.text if "text" in config else config
  if t.encoder == "minilm":
    return MINILM_DIM
  if t.encoder == "t5":
    path = os.path.join(t.path, "config.json")
    if not t.path or not os.path.isfile(path):
      raise ValueError(f"text.encoder='t5' needs text.path to a HF folder with config.json; "
                       f"not found: {path!r}")
    with open(path) as f:
      return int(json.load(f)["d_model"])
  raise ValueError(f"Unknown text.encoder {t.encoder!r}; expected 'minilm' or 't5'")


def build_model(config) -> ForceSight:
  """ForceSight from a full ConfigDict or its `model` part (frozen, so the module is hashable)."""
  return ForceSight(ml_collections.FrozenConfigDict(_model_config(config)))


def dummy_inputs(config, batch_size: int = 1):
  """Zero inputs with the shapes `init` needs: rgbd, text tokens and an all-true mask."""
  m = config.model
  rgbd = jnp.zeros((batch_size, m.image_size, m.image_size, 4), jnp.float32)
  tokens = jnp.zeros((batch_size, config.text.max_length, text_encoder_dim(config)), jnp.float32)
  return rgbd, tokens, jnp.ones(tokens.shape[:2], bool)


def init_params(config, rng) -> dict:
  """Randomly initialised params (the `params` collection) for a full ConfigDict.

  Traceable, so `jax.eval_shape(lambda: init_params(config, rng))` gives shapes without memory.
  """
  if "text" not in config:
    raise ValueError("init_params needs the full config (model and text parts)")
  model = build_model(config)
  return model.init(rng, *dummy_inputs(config))["params"]
