"""Converts the original ForceSight `model_best.pth` into an fsjax checkpoint.

Command:
  python -m fsjax.weights.convert_original model_best.pth OUT_DIR [--t5_path T5_DIR]
      [--variant L/16] [--image_size 224] [--max_text_length 256]

OUT_DIR gets the trainer's layout (`checkpoints/best/0/{state,data,config}` and `config.json`), so
`fsjax.checkpoints.load_params(OUT_DIR, config)` and the evaluation scripts read it as any trained
run. The saved config reproduces the original's input and output conventions: BGR channel order,
RGB / 255, depth input = z16 / 65535 with z16 in 0.1 mm units, and the depth head predicting the
ray distance in 1e-4 * 65535 m units (`model.depth_output_scale` = 1 / 6.5535 per metre). Text comes
from the frozen T5 v1.1 encoder (`text.encoder='t5'`, tokens projected to `model.context_dim`).

Sizes (width, depth, decoder channels, heads) are read from the tensors; the ViT head count is not
visible in them and comes from `--variant` (or the variant table for the tensors' width and depth).
"""
import os
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import app, flags, logging

from fsjax.configs import common
from fsjax.models import forcesight, vit

D405_DEPTH_UNIT_M = 1e-4      # the original treats z16 as 0.1 mm
Z16_RANGE = 65535.0
VIT_PREFIX = "vit_model.model."
# The decoders hold a reference to the shared ViT, so the checkpoint stores it three times.
VIT_COPIES = ("pixel_decoder.image_model.model.", "depth_decoder.image_model.model.")
UNUSED = ("mlp_fingertips.",)  # in the checkpoint, not used by the pixel-space model
HEADS = {"mlp_force": "applied_force", "mlp_grip_force": "grip_force", "mlp_width": "width",
         "mlp_yaw": "yaw", "classifier": "primitive"}
DECODERS = {"pixel_decoder": "affordance_decoder", "depth_decoder": "depth_decoder"}


def load_torch_state_dict(path: str) -> dict:
  """`model_best.pth` -> {name: float32 numpy}; accepts a bare state dict or {'state_dict'|'model'}."""
  import torch  # only the converter needs torch (the `torch` extra)
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except Exception as e:  # pickled nn.Module or other objects
    raise ValueError(f"{path} is not a plain state dict that torch.load(weights_only=True) "
                     "reads; re-save it with torch.save(model.state_dict(), ...)") from e
  for key in ("state_dict", "model"):
    if isinstance(obj, dict) and isinstance(obj.get(key), dict):
      obj = obj[key]
  state = {k.removeprefix("module."): v.detach().float().numpy() for k, v in obj.items()
           if hasattr(v, "detach")}
  if not state:
    raise ValueError(f"{path} holds no tensors")
  return state


def _variant_name(width: int, depth: int, mlp_dim: int) -> str:
  for name, (w, d, m, _) in common.VIT_VARIANTS.items():
    if (w, d, m) == (width, depth, mlp_dim):
      return name
  raise ValueError(f"no ViT variant with width {width}, depth {depth}, MLP {mlp_dim} in "
                   f"common.VIT_VARIANTS; pass --variant")


def config_from_state_dict(state: dict, variant: str = "", image_size: int = 0, t5_path: str = "",
                           max_text_length: int = 256) -> ml_collections.ConfigDict:
  """The fsjax config that reproduces the original network described by `state`."""
  def shape(name):
    if name not in state:
      raise ValueError(f"the state dict has no {name!r}; is it a ForceSight checkpoint?")
    return state[name].shape

  width, in_chans, patch, _ = shape(VIT_PREFIX + "patch_embed.proj.weight")
  if in_chans != 4:
    raise ValueError(f"the patch embedding takes {in_chans} channels; only the RGB-D model (4) "
                     "converts exactly")
  depth = len({k.split(".")[3] for k in state if k.startswith(VIT_PREFIX + "blocks.")})
  mlp_dim = shape(VIT_PREFIX + "blocks.0.mlp.fc1.weight")[0]
  grid = int(round((shape(VIT_PREFIX + "pos_embed")[1] - 1) ** 0.5))
  variant = variant or f"{_variant_name(width, depth, mlp_dim)}/{patch}"
  v = vit.parse_variant(variant)
  if (v["width"], v["depth"], v["mlp_dim"], v["patch_size"]) != (width, depth, mlp_dim, patch):
    raise ValueError(f"--variant {variant} is {v}, the checkpoint has width {width}, depth {depth}, "
                     f"MLP {mlp_dim}, patch {patch}")
  if image_size and image_size != grid * patch:
    raise ValueError(f"--image_size {image_size}, but the position embeddings are for "
                     f"{grid * patch} px")
  head_dim = shape("text_conditioner.conditioners.0.attn.null_kv")[-1]
  context_dim, text_dim = shape("text_conditioner.to_latent_dims.0.weight")

  c = common.base_config()
  m = c.model
  m.variant, m.image_size, m.use_depth, m.text_conditioning = variant, grid * patch, True, True
  m.context_dim = context_dim
  m.cross_attn_head_dim = head_dim
  m.cross_attn_heads = shape("text_conditioner.conditioners.0.attn.to_q.weight")[0] // head_dim
  m.decoder_channels = tuple(shape(f"pixel_decoder.up.{i}.weight")[1]
                             for i in range(0, 2 * 10, 2)
                             if f"pixel_decoder.up.{i + 2}.weight" in state)
  m.head_hidden = shape("mlp_force.0.weight")[0]
  m.num_primitives = shape("classifier.2.weight")[0]
  m.channel_order = "bgr"
  m.rgb_scale = 1.0 / 255.0
  m.depth_scale = 1.0 / (D405_DEPTH_UNIT_M * Z16_RANGE)
  m.depth_output_scale = 1.0 / (D405_DEPTH_UNIT_M * Z16_RANGE)
  m.pretrained_npz = ""
  c.text.encoder, c.text.path, c.text.max_length = "t5", t5_path, max_text_length
  if t5_path:
    t5_dim = forcesight.text_encoder_dim(c)
    if t5_dim != text_dim:
      raise ValueError(f"{t5_path} has d_model {t5_dim}, the checkpoint's projection takes {text_dim}")
  return c


def _check_vit_copies(state: dict) -> None:
  for prefix in VIT_COPIES:
    differ = [k for k in state if k.startswith(prefix)
              and not np.array_equal(state[k], state.get(VIT_PREFIX + k[len(prefix):]))]
    if differ:
      raise ValueError(f"the ViT copy under {prefix} differs from {VIT_PREFIX}: {differ[:5]}")


def _oihw_to_hwio(w):
  if w.ndim != 4:
    raise ValueError("not a conv kernel")
  return w.transpose(2, 3, 1, 0)


def convert_state_dict(state: dict, model_config) -> dict:
  """Original state dict -> fsjax ForceSight params. Raises ValueError listing missing, unexpected
  and mis-shaped tensors (the copies of the ViT under the decoders must equal the original)."""
  m = model_config
  v = vit.parse_variant(m.variant)
  text_dim = state.get("text_conditioner.to_latent_dims.0.weight", np.zeros((0, 0))).shape[1]
  heads, hd = m.cross_attn_heads, m.cross_attn_head_dim
  used, missing, wrong = set(), [], []

  def t(name, fn=None):
    """state[name] through `fn` (a layout change), recording missing and mis-shaped tensors."""
    if name not in state:
      missing.append(name)
      return np.zeros((0,), np.float32)
    used.add(name)
    try:
      return fn(state[name]) if fn else state[name]
    except ValueError:
      wrong.append(f"{name}: {state[name].shape} does not fit the layout")
      return state[name]

  dense = lambda name: {"kernel": t(name + ".weight", np.transpose), "bias": t(name + ".bias")}
  norm = lambda name: {"scale": t(name + ".weight"), "bias": t(name + ".bias")}
  width, nh = v["width"], v["num_heads"]
  # timm's qkv is (3 * width, width) as (q; k; v), each (out, in) -> (in, heads, head_dim).
  qkv = lambda j: lambda w: np.split(w, 3)[j].T.reshape(width, nh, -1)
  qkv_bias = lambda j: lambda b: np.split(b, 3)[j].reshape(nh, -1)

  blocks = {}
  for i in range(v["depth"]):
    b, x = f"{VIT_PREFIX}blocks.{i}.", f"text_conditioner.conditioners.{i}.attn."
    attn = {n: {"kernel": t(b + "attn.qkv.weight", qkv(j)), "bias": t(b + "attn.qkv.bias", qkv_bias(j))}
            for j, n in enumerate(("query", "key", "value"))}
    attn["out"] = {"kernel": t(b + "attn.proj.weight", lambda w: w.T.reshape(nh, -1, width)),
                   "bias": t(b + "attn.proj.bias")}
    blocks[f"encoderblock_{i}"] = {
        "LayerNorm_0": norm(b + "norm1"), "MultiHeadDotProductAttention_0": attn,
        "LayerNorm_2": norm(b + "norm2"),
        "MlpBlock_0": {"Dense_0": dense(b + "mlp.fc1"), "Dense_1": dense(b + "mlp.fc2")},
        "CrossAttention_0": {
            "norm": norm(x + "norm"), "context_norm": norm(x + "context_norm"),
            "null_kv": t(x + "null_kv"),
            "to_q": {"kernel": t(x + "to_q.weight", lambda w: w.T.reshape(-1, heads, hd))},
            "to_kv": {"kernel": t(x + "to_kv.weight", np.transpose)},
            "to_out": {"kernel": t(x + "to_out.weight", lambda w: w.T.reshape(heads, hd, -1))}}}
  params = {"vit": {
      "embedding": {"kernel": t(VIT_PREFIX + "patch_embed.proj.weight", _oihw_to_hwio)},
      "cls": t(VIT_PREFIX + "cls_token"),
      "Transformer": {"posembed_input": {"pos_embedding": t(VIT_PREFIX + "pos_embed")},
                      "encoder_norm": norm(VIT_PREFIX + "norm"), **blocks}},
      "text_projection": {"Dense_0": dense("text_conditioner.to_latent_dims.0")}}
  for torch_name, ours in DECODERS.items():
    params[ours] = {f"ConvTranspose_{j}": {
        # ConvTranspose2d (in, out, kh, kw) -> flax transpose_kernel layout (kh, kw, out, in).
        "kernel": t(f"{torch_name}.up.{2 * j}.weight", _oihw_to_hwio),
        "bias": t(f"{torch_name}.up.{2 * j}.bias")} for j in range(len(m.decoder_channels) + 1)}
  for torch_name, ours in HEADS.items():
    params[ours] = {"Dense_0": dense(f"{torch_name}.0"), "Dense_1": dense(f"{torch_name}.2")}

  known = lambda k: k in used or k.startswith(UNUSED + VIT_COPIES)
  extra = sorted(k for k in state if not known(k))
  if not missing and not wrong:
    model = forcesight.ForceSight(ml_collections.FrozenConfigDict(m))
    size = m.image_size
    expected = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, size, size, 4)),
                              jnp.zeros((1, 2, text_dim)), jnp.ones((1, 2), bool))["params"]
    got = {jax.tree_util.keystr(p): x.shape for p, x in jax.tree_util.tree_leaves_with_path(params)}
    want = {jax.tree_util.keystr(p): x.shape
            for p, x in jax.tree_util.tree_leaves_with_path(expected)}
    wrong = [f"{k}: {got.get(k)} converted, {want.get(k)} expected" for k in sorted(set(got) | set(want))
             if got.get(k) != want.get(k)]
  if missing or extra or wrong:
    raise ValueError(f"the state dict does not match a ForceSight model ({m.variant}): "
                     f"missing {missing}; unexpected {extra}; mis-shaped {wrong}")
  _check_vit_copies(state)
  return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)


def convert(pth_path: str, out_dir: str, **config_kwargs):
  """Reads `pth_path`, writes the checkpoint under `out_dir`; returns (params, config)."""
  from fsjax import checkpoints, train_lib  # the trainer's checkpoint layout
  state = load_torch_state_dict(pth_path)
  config = config_from_state_dict(state, **config_kwargs)
  params = convert_state_dict(state, config.model)
  optimizer = train_lib.make_optimizer(config)
  train_state = train_lib.TrainState(
      step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params),
      rng=jax.random.split(jax.random.PRNGKey(config.seed))[1])
  os.makedirs(out_dir, exist_ok=True)
  converted = checkpoints.Checkpoints(out_dir, config)
  # The original's validation loss is not in the file: record the largest float so that any
  # evaluation after fine-tuning replaces this checkpoint as "best".
  converted.save_best(0, train_state, {"batches_consumed": 0, "converted_from": pth_path},
                        float(np.finfo(np.float32).max))
  converted.wait()
  converted.close()
  return params, config


def _define_flags():
  """Flags exist only when run as a script (other entry points import this module)."""
  flags.DEFINE_string("variant", "", "ViT variant, e.g. L/16 (default: from the tensors' sizes)")
  flags.DEFINE_integer("image_size", 0, "input size to check against the position embeddings")
  flags.DEFINE_string("t5_path", "", "local HF folder of google/t5-v1_1-base (stored in the config)")
  flags.DEFINE_integer("max_text_length", 256, "T5 tokens per prompt (the original's max_length)")
  

def main(argv):
  FLAGS = flags.FLAGS
  if len(argv) != 3:
    raise app.UsageError("usage: python -m fsjax.weights.convert_original model_best.pth OUT_DIR")
  _, config = convert(argv[1], argv[2], variant=FLAGS.variant, image_size=FLAGS.image_size,
                      t5_path=FLAGS.t5_path, max_text_length=FLAGS.max_text_length)
  logging.info("Wrote %s (%s at %d px)", argv[2], config.model.variant, config.model.image_size)
  print(f"Converted {argv[1]} -> {argv[2]} ({config.model.variant}, {config.model.image_size} px)",
        file=sys.stderr)


if __name__ == "__main__":
  _define_flags()
  app.run(main)
