"""Per-part parameter table of a ForceSight config (and what a vjp keeps), from shapes only.

Command: python -m fsjax.models.summary --config=forcesight      (or --config=fsjax/configs/tiny.py)
Expected for forcesight: `params: 345177612` (the original's 345,736,466 less its unused fingertip
head, with a 384->768 text projection for MiniLM instead of 768->768 for T5). The text encoder is
not counted.
"""
import importlib
import importlib.util
import math
import os
from typing import List, Tuple

from absl import app, flags
import jax

from fsjax.models import forcesight

HEADS = ("applied_force", "grip_force", "width", "yaw", "primitive")


def load_config(name_or_path: str):
  """A config by name ('forcesight' -> fsjax.configs.forcesight) or by path to its .py file."""
  if name_or_path.endswith(".py"):
    if not os.path.isfile(name_or_path):
      raise ValueError(f"config file not found: {name_or_path}")
    spec = importlib.util.spec_from_file_location("_summary_config", name_or_path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
  else:
    try:
      module = importlib.import_module(f"fsjax.configs.{name_or_path}")
    except ModuleNotFoundError as e:
      raise ValueError(f"no config named {name_or_path!r} in fsjax/configs") from e
  return module.get_config()


def part_of(path: Tuple[str, ...]) -> str:
  """The table row a parameter belongs to, from its path in the param tree."""
  top = path[0]
  if top == "vit":
    if "CrossAttention_0" in path:
      return "cross-attention"
    if path[1] in ("embedding", "cls") or "posembed_input" in path:
      return "vit embedding"
    if "encoder_norm" in path:
      return "vit norm"
    return "vit blocks"
  if top == "text_projection":
    return "text projection"
  if top in ("affordance_decoder", "depth_decoder"):
    return top.replace("_", " ")
  if top in HEADS:
    return f"head {top}"
  return top


def parameter_table(params) -> List[Tuple[str, int]]:
  """[(part, count)] in a fixed order, from a param tree of arrays or ShapeDtypeStructs."""
  order = ["vit embedding", "vit blocks", "vit norm", "cross-attention", "text projection",
           "affordance decoder", "depth decoder"] + [f"head {h}" for h in HEADS]
  counts = {}
  for key_path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
    path = tuple(k.key for k in key_path)
    part = part_of(path)
    counts[part] = counts.get(part, 0) + math.prod(leaf.shape)
  rows = [(p, counts.pop(p)) for p in order if p in counts]
  return rows + sorted(counts.items())


def backward_residual_bytes(fn, *args) -> int:
  """Bytes `jax.vjp(fn, *args)` keeps for the backward pass (what a remat policy trades), from
  shapes alone: nothing is computed."""
  residuals = jax.eval_shape(lambda *traced: jax.vjp(fn, *traced)[1], *args)
  return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(residuals))


def param_shapes(config):
  return jax.eval_shape(lambda: forcesight.init_params(config, jax.random.PRNGKey(0)))


def format_table(rows: List[Tuple[str, int]]) -> str:
  total = sum(n for _, n in rows)
  lines = [f"{'part':<24}{'params':>14}{'share':>9}"]
  lines += [f"{part:<24}{n:>14,}{100 * n / total:>8.2f}%" for part, n in rows]
  lines.append(f"params: {total}")
  return "\n".join(lines)


def main(argv):
  del argv
  name = flags.FLAGS.config
  config = load_config(name)
  print(f"config: {name} (variant {config.model.variant}, {config.model.image_size} px, "
        f"text {config.text.encoder} dim {forcesight.text_encoder_dim(config)})")
  print(format_table(parameter_table(param_shapes(config))))


if __name__ == "__main__":
  # Defined only when run as a script: train.py, imported beside this module, owns --config.
  flags.DEFINE_string("config", "forcesight", "config name in fsjax/configs or a .py path")
  app.run(main)
