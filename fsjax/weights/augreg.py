"""ImageNet-21k AugReg ViT `.npz` (google-research/vision_transformer naming) -> fsjax ViT params.

The original initialises its backbone from `L_16-i21k-300ep-...-res_224.npz` (through timm) and then
swaps the patch embedding for a bias-free 4-channel conv: channels 0-2 take the RGB kernel, channel
3 the mean of the three, and the RGB bias is dropped. This loader does the same on fsjax's `vit`
subtree, whose names already follow the `.npz`; the per-block text cross-attention and everything
outside the ViT keep their initial values. Both `.npz` block layouts are read: vision_transformer's
(`MultiHeadDotProductAttention_1`, `LayerNorm_2`, `MlpBlock_3`) and big_vision's (`..._0`,
`LayerNorm_1`, `MlpBlock_0`). A different image size resizes the position embeddings bilinearly,
as big_vision's `resample_posemb`.
"""
import re

import jax
import jax.numpy as jnp
import numpy as np
from absl import logging

from fsjax.models import vit

# Present in the .npz, not used by ForceSight (classification head; the RGB patch bias, which the
# original's 4-channel patch embedding does not have).
_IGNORED = re.compile(r"^(head|pre_logits)/|^embedding/bias$")


def _block_names(npz_keys) -> dict:
  """fsjax block sub-module name -> .npz name, for whichever layout the file uses."""
  if any("MultiHeadDotProductAttention_1/" in k for k in npz_keys):
    return {"LayerNorm_0": "LayerNorm_0", "MultiHeadDotProductAttention_0":
            "MultiHeadDotProductAttention_1", "LayerNorm_2": "LayerNorm_2", "MlpBlock_0": "MlpBlock_3"}
  return {"LayerNorm_0": "LayerNorm_0", "MultiHeadDotProductAttention_0":
          "MultiHeadDotProductAttention_0", "LayerNorm_2": "LayerNorm_1", "MlpBlock_0": "MlpBlock_0"}


def resize_posemb(posemb: np.ndarray, num_tokens: int) -> np.ndarray:
  """(1, 1 + g*g, D) -> (1, num_tokens, D): the CLS row kept, the patch grid resized bilinearly."""
  if posemb.shape[1] == num_tokens:
    return posemb
  old, new = int(round((posemb.shape[1] - 1) ** 0.5)), int(round((num_tokens - 1) ** 0.5))
  if old * old + 1 != posemb.shape[1] or new * new + 1 != num_tokens:
    raise ValueError(f"position embeddings {posemb.shape} and {num_tokens} tokens are not a CLS "
                     "token plus a square grid")
  logging.info("Resizing position embeddings from %dx%d to %dx%d", old, old, new, new)
  grid = posemb[0, 1:].reshape(old, old, -1)
  grid = jax.image.resize(jnp.asarray(grid, jnp.float32), (new, new, grid.shape[-1]), "bilinear")
  return np.concatenate([posemb[:, :1], np.asarray(grid).reshape(1, new * new, -1)], axis=1)


def rgbd_patch_kernel(rgb_kernel: np.ndarray, in_channels: int) -> np.ndarray:
  """(p, p, 3, D) -> (p, p, 4, D) with channel 3 = mean of RGB (or the RGB kernel for 3 inputs)."""
  if in_channels == 3:
    return rgb_kernel
  if in_channels != 4:
    raise ValueError(f"patch embedding with {in_channels} input channels; expected 3 or 4")
  return np.concatenate([rgb_kernel, rgb_kernel.mean(axis=2, keepdims=True)], axis=2)


def load_npz_vit_params(npz: dict, target: dict) -> dict:
  """Maps an AugReg `.npz` onto `target` (an fsjax `vit` param subtree, plain per-block layout).

  Returns a new subtree with every ViT array replaced and `CrossAttention_0` untouched. Raises
  ValueError listing every missing, unexpected and mis-shaped array.
  """
  npz = {k: np.asarray(v) for k, v in npz.items()}
  names = _block_names(npz)
  flat = {"/".join(str(k.key) for k in path): leaf
          for path, leaf in jax.tree_util.tree_leaves_with_path(target)}
  wanted = {}  # fsjax flat name -> npz name
  for name in flat:
    if "/CrossAttention_0/" in name:
      continue
    parts = name.split("/")
    if len(parts) > 2 and parts[1].startswith("encoderblock_"):
      parts[2] = names.get(parts[2], parts[2])
    wanted[name] = "/".join(parts)

  missing = sorted(n for n in wanted.values() if n not in npz)
  extra = sorted(k for k in npz if k not in set(wanted.values()) and not _IGNORED.search(k))
  new, wrong = {}, []
  for name, key in wanted.items():
    if key not in npz:
      continue
    value, shape = npz[key], tuple(flat[name].shape)
    if key == "embedding/kernel" and value.ndim == 4 and value.shape[2] == 3:
      value = rgbd_patch_kernel(value, shape[2])
    elif key == "Transformer/posembed_input/pos_embedding" and value.shape != shape:
      value = resize_posemb(value, shape[1])
    if value.shape != shape:
      wrong.append(f"{key}: {value.shape} in the .npz, {shape} in the model")
    new[name] = value
  if missing or extra or wrong:
    raise ValueError("AugReg .npz does not match the model's ViT: "
                     f"missing {missing}; unexpected {extra}; mis-shaped {wrong}")

  def replace(path, leaf):
    name = "/".join(str(k.key) for k in path)
    return jnp.asarray(new[name], leaf.dtype) if name in new else leaf

  return jax.tree_util.tree_map_with_path(replace, target)


def maybe_load_pretrained(params: dict, config) -> dict:
  """ForceSight params with the ViT from `config.model.pretrained_npz` ('' = keep random init).

  Called by the trainer right after init. Handles the scanned block layout (`model.scan_blocks`).
  """
  path = config.model.pretrained_npz
  if not path:
    return params
  with open(path, "rb") as f:
    npz = dict(np.load(f))
  depth = vit.parse_variant(config.model.variant)["depth"]
  target = params["vit"]
  if config.model.scan_blocks:
    target = vit.unstack_block_params(target, depth)
  loaded = load_npz_vit_params(npz, target)
  if config.model.scan_blocks:
    loaded = vit.stack_block_params(loaded, depth)
  logging.info("Loaded the ViT from %s", path)
  return {**params, "vit": loaded}
