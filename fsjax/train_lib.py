"""The pieces of the trainer: train state, jitted train/eval steps and metric writers.

train.py reads top to bottom and calls into this file; fsjax/evaluate.py reuses the eval pieces,
and fsjax/checkpoints.py saves and restores the state.
"""
from __future__ import annotations

import collections
import json
import math
import os
import time
from typing import Any, Callable, Dict, Iterable, Iterator, Mapping, Optional, Tuple

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax.sharding import NamedSharding, PartitionSpec

from fsjax import goals, losses, metrics
from fsjax.data import augment
from fsjax.models import forcesight

DATA_AXIS = "data"
PyTree = Any


@flax.struct.dataclass
class TrainState:
  step: jax.Array       # () int32, number of updates applied
  params: PyTree        # fp32, whatever the compute dtype
  opt_state: PyTree
  rng: jax.Array        # key data, split once per step (colour jitter)


class NonFiniteLossError(RuntimeError):
  """Training produced a NaN/Inf loss; the message names the first bad step."""


# ---------------------------------------------------------------------------------------------
# Config, optimizer, state.


SCHEDULES = ("constant", "cosine")


def learning_rate_schedule(config: ml_collections.ConfigDict) -> optax.Schedule:
  """config.train.schedule: 'constant' (the original's Adam) or 'cosine' (linear warm-up over the
  first train.warmup_fraction of train.num_steps, then cosine decay to 0 at train.num_steps).

  Short runs (tiny) decay the rate so that they end on a settled checkpoint; the paper's long runs
  keep the original's constant rate.
  """
  tc = config.train
  lr = tc.learning_rate
  if not (isinstance(lr, (int, float)) and lr > 0 and math.isfinite(lr)):
    raise ValueError(f"config.train.learning_rate must be a positive number, got {lr!r}")
  schedule = tc.get("schedule", "constant")
  if schedule == "constant":
    return optax.constant_schedule(lr)
  if schedule != "cosine":
    raise ValueError(f"config.train.schedule must be one of {SCHEDULES}, got {schedule!r}")
  fraction = tc.get("warmup_fraction", 0.0)
  if not (isinstance(fraction, (int, float)) and 0 <= fraction < 1):
    raise ValueError(f"config.train.warmup_fraction must be in [0, 1), got {fraction!r}")
  warmup = int(fraction * tc.num_steps)
  return optax.warmup_cosine_decay_schedule(0.0 if warmup else lr, lr, warmup, tc.num_steps)


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Adam, no weight decay and no clipping, as the original; the rate follows
  `learning_rate_schedule` (constant by default, as the original). With
  `config.train.flat_optimizer`, the same Adam over all params raveled into one vector
  (`optax.flatten`): XLA compiles a tree's update into a kernel or two per leaf (about 1,100 for
  ViT-L on a GPU), a flat one into a few dozen, at the cost of raveling the gradient
  (experiments/PERF.md, training)."""
  adam = optax.adam(learning_rate_schedule(config))
  return optax.flatten(adam) if config.train.get("flat_optimizer", False) else adam


def create_state(config: ml_collections.ConfigDict,
                 optimizer: optax.GradientTransformation) -> TrainState:
  """A fresh TrainState from config.seed (run under jit / eval_shape)."""
  init_rng, state_rng = jax.random.split(jax.random.PRNGKey(config.seed))
  params = forcesight.init_params(config, init_rng)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    opt_state=optimizer.init(params), rng=state_rng)


def tree_norm(tree: PyTree) -> jax.Array:
  return optax.tree.norm(jax.tree.map(lambda x: x.astype(jnp.float32), tree))


def raveled_norm(tree: PyTree) -> jax.Array:
  """`tree_norm` over the tree raveled into one vector: one reduction, where `tree_norm` has one
  a leaf; with `optax.flatten`'s optimizer XLA shares the gradient's raveling with it."""
  flat, _ = ravel_pytree(jax.tree.map(lambda x: x.astype(jnp.float32), tree))
  return jnp.sqrt(jnp.sum(flat * flat))


# ---------------------------------------------------------------------------------------------
# Devices, mesh and shardings: data parallel over every local device.


def make_mesh() -> jax.sharding.Mesh:
  return jax.make_mesh((jax.local_device_count(),), (DATA_AXIS,),
                       axis_types=(jax.sharding.AxisType.Auto,))


def replicated(mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_batch_size(batch_size: int, mesh) -> None:
  devices = mesh.devices.size
  if batch_size % devices:
    raise ValueError(f"config.data.batch_size={batch_size} must be a multiple of the number of "
                     f"devices ({devices})")


def device_batch(batch: Mapping[str, np.ndarray], sharding: NamedSharding) -> Dict[str, jax.Array]:
  """The numeric fields of a host batch, placed with the batch axis split over the mesh."""
  numeric = {k: v for k, v in batch.items()
             if isinstance(v, np.ndarray) and v.dtype.kind in "biuf"}
  return jax.device_put(numeric, sharding)


def prefetch_to_device(batches: Iterable[Mapping[str, np.ndarray]], sharding: NamedSharding,
                       size: int) -> Iterator[Dict[str, jax.Array]]:
  """`device_batch` of each host batch, with `size` more already sent to the device.

  The copies are asynchronous, so a batch's host-to-device transfer runs while the steps before
  it compute, and the step that takes it does not wait for it; size 0 sends each when it is taken.
  """
  if size < 0:
    raise ValueError(f"device prefetch size must be >= 0, got {size}")
  queue = collections.deque()
  for batch in batches:
    queue.append(device_batch(batch, sharding))
    if len(queue) > size:
      yield queue.popleft()
  while queue:
    yield queue.popleft()


# ---------------------------------------------------------------------------------------------
# The forward pass shared by the train and eval steps.


def _forward(model, params, batch, config, text_tokens, text_mask, rgb, train):
  rgbd = forcesight.preprocess(rgb, batch["depth"], config.model)
  prompt = batch["prompt_id"]
  return model.apply({"params": params}, rgbd, text_tokens[prompt], text_mask[prompt],
                     train=train)


def make_train_step(model, optimizer, config, text_tokens, text_mask) -> Callable:
  """(state, batch) -> (state, metrics); metrics are scalars, still on device."""
  text_tokens, text_mask = jnp.asarray(text_tokens), jnp.asarray(text_mask)

  def train_step(state: TrainState, batch):
    rng, jitter_rng = jax.random.split(state.rng)
    rgb = augment.augment_batch(jitter_rng, batch["rgb"], config.data)  # jitters if data.augment
    targets = losses.compute_targets(batch, config)

    def loss_of(params):
      outputs = _forward(model, params, batch, config, text_tokens, text_mask, rgb, train=True)
      return losses.loss_fn(outputs, targets, config)

    (loss, parts), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state, rng=rng)
    step_metrics = {f"train/{k}": v for k, v in parts.items()}
    step_metrics["train/loss"] = loss
    norm = raveled_norm if config.train.get("flat_optimizer", False) else tree_norm
    step_metrics["train/grad_norm"] = norm(grads)
    step_metrics["train/param_norm"] = norm(params)
    return new_state, step_metrics

  return train_step


def make_eval_step(model, config, text_tokens, text_mask) -> Callable:
  """(params, batch) -> (loss parts summed over valid examples, per-example metrics, affordance).

  Loss parts are batch means times the batch's valid count, so that summing over batches and
  dividing by the total count gives an example-weighted mean.
  """
  text_tokens, text_mask = jnp.asarray(text_tokens), jnp.asarray(text_mask)

  def eval_step(params, batch):
    outputs = _forward(model, params, batch, config, text_tokens, text_mask, batch["rgb"],
                       train=False)
    targets = losses.compute_targets(batch, config)
    _, parts = losses.loss_fn(outputs, targets, config)
    count = jnp.sum(batch["valid"].astype(jnp.float32))
    goal = goals.decode(outputs, batch["intrinsics"],
                        depth_output_scale=config.model.depth_output_scale)
    per_example = metrics.per_example(goal, batch)
    affordance = jax.nn.softmax(
        outputs.affordance_logits.astype(jnp.float32).reshape(outputs.affordance_logits.shape[0],
                                                              -1), axis=-1)
    return ({k: v * count for k, v in parts.items()} | {"count": count}, per_example,
            affordance.reshape(outputs.affordance_logits.shape))

  return eval_step


TARGET_FIELDS = ("goal_fingertips", "goal_applied_force", "goal_grip_force", "primitive_index")


@flax.struct.dataclass
class EvalResult:
  """One pass over an evaluation split; arrays hold the valid examples only, in order."""
  loss: Dict[str, float]             # example-weighted mean of each loss part and 'total'
  per_example: Dict[str, np.ndarray]  # fsjax.metrics.per_example values, (N,)
  task_ids: np.ndarray               # (N,) int32, index into DatasetInfo.tasks
  targets: Dict[str, np.ndarray]     # TARGET_FIELDS of the examples (for the baseline)
  images: Optional[Tuple[np.ndarray, np.ndarray]]  # a few (rgb, affordance map) for overlays


def evaluate(eval_step: Callable, params, batches: Iterable, sharding, max_batches: int = 0,
             num_images: int = 0) -> EvalResult:
  """Runs `eval_step` over `batches` (at most `max_batches` when > 0); only valid rows count."""
  sums: Dict[str, float] = {}
  rows: Dict[str, list] = {}
  images = None
  for i, batch in enumerate(batches):
    if max_batches and i >= max_batches:
      break
    parts, values, affordance = eval_step(params, device_batch(batch, sharding))
    parts, values = jax.device_get((parts, values))
    for k, v in parts.items():
      sums[k] = sums.get(k, 0.0) + float(v)
    valid = np.asarray(batch["valid"], bool)
    host = dict(values, task_id=batch["task_id"], **{k: batch[k] for k in TARGET_FIELDS})
    for k, v in host.items():
      rows.setdefault(k, []).append(np.asarray(v)[valid])
    if images is None and num_images:
      images = (np.asarray(batch["rgb"])[valid][:num_images],
                np.asarray(jax.device_get(affordance))[valid][:num_images])
  count = sums.pop("count", 0.0)
  if count == 0:
    raise ValueError("the evaluation split produced no valid examples")
  merged = {k: np.concatenate(v) for k, v in rows.items()}
  return EvalResult(
      loss={k: v / count for k, v in sums.items()},
      per_example={k: merged[k] for k in values},
      task_ids=merged["task_id"],
      targets={k: merged[k] for k in TARGET_FIELDS},
      images=images)


def affordance_overlay(rgb: np.ndarray, affordance: np.ndarray) -> np.ndarray:
  """(N,H,W,3) uint8 and (N,H,W) softmax maps -> (N,H,W,3) float in [0,1], the map in red."""
  heat = affordance / np.maximum(affordance.max(axis=(1, 2), keepdims=True), 1e-12)
  image = rgb.astype(np.float32) / 255.0
  image = 0.5 * image
  image[..., 0] = np.clip(image[..., 0] + heat, 0.0, 1.0)
  return image


# ---------------------------------------------------------------------------------------------
# Non-finite losses: checked on the host at log points, before anything is saved.


def first_non_finite(history: list) -> Optional[Tuple[int, float]]:
  """(step, loss) of the first NaN/Inf loss in [(step, metrics)], or None."""
  for step, values in history:
    loss = float(values["train/loss"])
    if not math.isfinite(loss):
      return step, loss
  return None


# ---------------------------------------------------------------------------------------------
# Metric writers: TensorBoard scalars and images, plus a JSON-lines file of every logged value.


class MetricWriter:

  def __init__(self, workdir: str):
    from tensorboardX import SummaryWriter  # Imported here: it is slow and only the trainer needs it.
    self.tb = SummaryWriter(os.path.join(workdir, "tensorboard"))
    self.jsonl = open(os.path.join(workdir, "metrics.jsonl"), "a")

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    values = {k: float(v) for k, v in values.items()}
    for k, v in values.items():
      self.tb.add_scalar(k, v, step)
    self.jsonl.write(json.dumps({"step": int(step), **values}) + "\n")
    self.jsonl.flush()

  def images(self, step: int, tag: str, images: np.ndarray) -> None:
    self.tb.add_images(tag, images, step, dataformats="NHWC")

  def close(self) -> None:
    self.tb.close()
    self.jsonl.close()


class Throughput:
  """Images per second between calls."""

  def __init__(self, batch_size: int):
    self.batch_size, self.time, self.steps = batch_size, time.perf_counter(), 0

  def tick(self) -> None:
    self.steps += 1

  def rate(self) -> float:
    now = time.perf_counter()
    rate = self.steps * self.batch_size / max(now - self.time, 1e-9)
    self.time, self.steps = now, 0
    return rate
