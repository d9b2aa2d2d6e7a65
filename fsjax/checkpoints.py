"""Orbax checkpoints of a training run, and loading a trained model back.

Checkpoints live under `<workdir>/checkpoints/{latest,best}`. Each step folder holds three items:
`state` (TrainState), `data` (the train iterator's position, JSON) and `config` (the resolved
config, JSON), so a checkpoint describes itself. `<workdir>/config.json` holds the same config.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any, Dict, Mapping, Tuple

import jax
import ml_collections
import orbax.checkpoint as ocp

from fsjax import train_lib
from fsjax.models import vit


def config_to_json(config: ml_collections.ConfigDict) -> Dict[str, Any]:
  """A resolved config as plain JSON-able python (tuples become lists)."""
  return json.loads(config.to_json_best_effort())


def config_from_json(data: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """Inverse of config_to_json: lists go back to tuples, as config files write them."""
  def fix(x):
    if isinstance(x, dict):
      return {k: fix(v) for k, v in x.items()}
    if isinstance(x, list):
      return tuple(fix(v) for v in x)
    return x
  return ml_collections.ConfigDict(fix(dict(data)))


class Checkpoints:
  """The latest checkpoint (every checkpoint_every steps) and the best one by validation loss."""

  ITEMS = ("state", "data", "config")

  def __init__(self, workdir: str, config: ml_collections.ConfigDict, read_only: bool = False):
    root = os.path.abspath(os.path.join(workdir, "checkpoints"))
    self.workdir, self.config = workdir, config
    self.config_json = config_to_json(config)

    def manager(name, **kw):
      options = ocp.CheckpointManagerOptions(max_to_keep=max(1, config.train.max_to_keep),
                                             create=not read_only, read_only=read_only, **kw)
      return ocp.CheckpointManager(os.path.join(root, name), options=options,
                                   item_names=self.ITEMS)

    self.latest = manager("latest")
    self.best = manager("best", best_fn=lambda m: m["val_loss"], best_mode="min")
    self.read_only = read_only
    if self.latest.latest_step() is None:  # else once restore_latest has accepted the config
      self._write_config()

  def _write_config(self) -> None:
    if not self.read_only:
      with open(os.path.join(self.workdir, "config.json"), "w") as f:
        json.dump(self.config_json, f, indent=2, sort_keys=True)

  def _args(self, state, data_position):
    return ocp.args.Composite(state=ocp.args.StandardSave(state),
                              data=ocp.args.JsonSave(data_position),
                              config=ocp.args.JsonSave(self.config_json))

  def save_latest(self, step: int, state: train_lib.TrainState, data_position) -> None:
    if self.latest.latest_step() != step:
      self.latest.save(step, args=self._args(state, data_position))

  def best_val_loss(self) -> float:
    step = self.best.best_step()
    if step is None:
      return math.inf
    for info in self.best._checkpoints:  # pylint: disable=protected-access
      if info.step == step and info.metrics:
        return float(info.metrics["val_loss"])
    return math.inf

  def save_best(self, step: int, state: train_lib.TrainState, data_position, val_loss: float) -> bool:
    """Saves only when `val_loss` beats the best so far; returns whether it did."""
    if not val_loss < self.best_val_loss():
      return False
    self.best.save(step, args=self._args(state, data_position), metrics={"val_loss": val_loss},
                   force=True)
    return True

  def restore_latest(self, abstract_state: train_lib.TrainState):
    """-> (state, data position) of the latest checkpoint, or None when there is none.

    The run resumes with another implementation of its model (IMPLEMENTATION_KEYS) or the other
    block layout (the params and Adam's moments converted); a different model or optimizer form
    is a ValueError, before anything is restored."""
    step = self.latest.latest_step()
    if step is None:
      return None
    saved = _restore_config(self.latest, step)
    mismatch = model_config_mismatch(saved.model, self.config.model)
    flat = [bool(c.train.get("flat_optimizer", False)) for c in (saved, self.config)]
    if flat[0] != flat[1]:
      mismatch = "; ".join(filter(None, [mismatch, f"train.flat_optimizer: checkpoint {flat[0]} "
                                                   f"vs requested {flat[1]}"]))
    if mismatch:
      raise ValueError(f"{self.workdir} holds a run of a different model or optimizer "
                       f"({mismatch}); resume it with its own config or train in a new workdir")
    self._write_config()
    saved_scan = bool(saved.model.get("scan_blocks", False))
    layout = abstract_state
    if saved_scan != bool(self.config.model.get("scan_blocks", False)):
      layout = _abstract_state_in_layout(self.config, saved_scan, abstract_state)
    restored = self.latest.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(layout), data=ocp.args.JsonRestore()))
    state = restored.state
    if layout is not abstract_state:  # converted: back onto the shardings asked for
      state = _map_params_trees(state,
                                lambda p: convert_block_layout(p, self.config.model, saved_scan))
      shardings = [getattr(x, "sharding", None) for x in jax.tree.leaves(abstract_state)]
      if all(shardings):
        state = jax.device_put(state, jax.tree.unflatten(jax.tree.structure(abstract_state),
                                                         shardings))
    return state, restored.data

  def wait(self) -> None:
    self.latest.wait_until_finished()
    self.best.wait_until_finished()

  def close(self) -> None:
    self.latest.close()
    self.best.close()


def _manager_and_step(workdir: str, which: str) -> Tuple[ocp.CheckpointManager, int]:
  path = os.path.abspath(os.path.join(workdir, "checkpoints", which))
  if not os.path.isdir(path):
    raise FileNotFoundError(f"no {which} checkpoint under {workdir} (expected {path})")
  manager = ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(read_only=True),
                                  item_names=Checkpoints.ITEMS)
  step = manager.best_step() if which == "best" else manager.latest_step()
  if step is None:
    step = manager.latest_step()
  if step is None:
    raise FileNotFoundError(f"{path} holds no finished checkpoint")
  return manager, step


def _restore_config(manager: ocp.CheckpointManager, step: int) -> ml_collections.ConfigDict:
  data = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config
  return config_from_json(data)


def load_checkpoint_config(workdir: str, which: str = "best") -> ml_collections.ConfigDict:
  return _restore_config(*_manager_and_step(workdir, which))


def load_params(workdir: str, config: ml_collections.ConfigDict, which: str = "best"):
  """Params of the `which` ('best' or 'latest') checkpoint, restored to `config`'s model shapes
  and block layout (`model.scan_blocks`: converted where the checkpoint's differs).

  Raises ValueError when the checkpoint's model does not match `config.model`.
  """
  manager, step = _manager_and_step(workdir, which)
  saved = _restore_config(manager, step)
  mismatch = model_config_mismatch(saved.model, config.model)
  if mismatch:
    raise ValueError(f"the checkpoint in {workdir} was trained with a different model: {mismatch}")
  return _restore_params(manager, step, saved, config), step


def _abstract_state_in_layout(config, scan_blocks: bool, like=None, flat_optimizer=None):
  """`config`'s abstract TrainState with the blocks in the `scan_blocks` layout (and Adam over
  one vector if `flat_optimizer`; None: as `config` says), on the sharding of `like`'s leaves
  (all replicated: train.py)."""
  layout_config = config.copy_and_resolve_references()
  with layout_config.unlocked():
    layout_config.model.scan_blocks, layout_config.model.unroll_scan = scan_blocks, False
    if flat_optimizer is not None:
      layout_config.train.flat_optimizer = flat_optimizer
  abstract = jax.eval_shape(
      lambda: train_lib.create_state(layout_config, train_lib.make_optimizer(layout_config)))
  if like is None:
    return abstract
  sharding = getattr(jax.tree.leaves(like)[0], "sharding", None)
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
                      abstract)


def _map_params_trees(tree, fn):
  """`fn` on each ForceSight params tree in `tree` (the params, and Adam's moments of the same
  structure inside the optimizer state)."""
  def is_params(node):
    return isinstance(node, dict) and isinstance(node.get("vit"), dict) and (
        "Transformer" in node["vit"])
  return jax.tree.map(lambda node: fn(node) if is_params(node) else node, tree,
                      is_leaf=is_params)


def _restore_params(manager: ocp.CheckpointManager, step: int, saved: ml_collections.ConfigDict,
                    config: ml_collections.ConfigDict):
  """The state is restored in the layout it was saved in (its block layout and optimizer form,
  from `saved`), and its params converted to `config`'s block layout."""
  saved_scan = bool(saved.model.get("scan_blocks", False))
  abstract = _abstract_state_in_layout(
      config, saved_scan, flat_optimizer=bool(saved.train.get("flat_optimizer", False)))
  params = manager.restore(step, args=ocp.args.Composite(
      state=ocp.args.StandardRestore(abstract))).state.params
  return convert_block_layout(params, config.model, saved_scan)


def convert_block_layout(params, model_config: ml_collections.ConfigDict, from_scan: bool):
  """ForceSight params with the ViT's blocks in the scanned layout (`from_scan`) or the plain one
  -> the layout `model_config.scan_blocks` asks for (`vit.stack_block_params` and its inverse)."""
  to_scan = bool(model_config.get("scan_blocks", False))
  if to_scan == from_scan:
    return params
  depth = vit.parse_variant(model_config.variant)["depth"]
  convert = vit.stack_block_params if to_scan else vit.unstack_block_params
  return {**params, "vit": convert(params["vit"], depth)}


def load_trained(workdir: str, requested_config=None, data_dir: str = "", which: str = "best"):
  """(config, params, step) of a run's `which` checkpoint, with the config it was trained with.

  A `requested_config` whose model differs beyond how it computes (IMPLEMENTATION_KEYS) and lays
  out its blocks (LAYOUT_KEYS) is a ValueError; those keys are taken from it, so a run trained
  with the GPU's kernels and stacked blocks evaluates as `requested_config` says (XLA's kernels
  on a CPU, say). `data_dir` replaces the saved one.
  """
  manager, step = _manager_and_step(workdir, which)
  saved = _restore_config(manager, step)
  config = saved.copy_and_resolve_references()
  if requested_config is not None:
    mismatch = model_config_mismatch(saved.model, requested_config.model)
    if mismatch:
      raise ValueError(f"the checkpoint in {workdir} does not match the requested model: "
                       f"{mismatch}")
    with config.unlocked():
      for key in IMPLEMENTATION_KEYS + LAYOUT_KEYS:
        if key in requested_config.model:
          config.model[key] = requested_config.model[key]
  if data_dir:
    config.data.data_dir = data_dir
  return config, _restore_params(manager, step, saved, config), step


# Model keys that pick how the same function of the same params is computed (each one's tests
# compare it with the plain form; `dtype` to bf16 rounding, the params fp32 either way): a
# checkpoint serves any of their values (and one saved before a key existed), so a run trained
# with the GPU's bf16 kernels evaluates in fp32 with XLA's on a CPU.
IMPLEMENTATION_KEYS = ("dtype", "attention_impl", "conv_impl", "remat", "remat_policy",
                       "lean_backward", "pos_grad_matmul", "pad_token_stream",
                       "cross_attention_impl", "residual_barrier", "add_norm_impl", "unroll_scan")
# Model keys that pick how the same params are laid out: a checkpoint is restored in its own
# layout and converted (`convert_block_layout`), so a `forcesight_gpu` run (stacked blocks)
# evaluates with the plain `forcesight` config.
LAYOUT_KEYS = ("scan_blocks",)


def model_config_mismatch(saved: ml_collections.ConfigDict,
                          requested: ml_collections.ConfigDict) -> str:
  """'' when equal, else 'key: saved vs requested' for each differing model key (other than
  IMPLEMENTATION_KEYS and LAYOUT_KEYS)."""
  a, b = config_to_json(saved), config_to_json(requested)
  diffs = [f"model.{k}: checkpoint {a.get(k)!r} vs requested {b.get(k)!r}"
           for k in sorted(set(a) | set(b))
           if a.get(k) != b.get(k) and k not in IMPLEMENTATION_KEYS + LAYOUT_KEYS]
  return "; ".join(diffs)
