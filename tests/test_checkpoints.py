"""Checkpoints across the model's implementations and block layouts: loading a trained model
back (`load_params`, `load_trained`) and resuming a run (`Checkpoints.restore_latest`)."""
import copy
import json

import jax
import numpy as np
import pytest

from fsjax import checkpoints, train_lib
from fsjax.configs import tiny
from fsjax.models import vit


def save_a_checkpoint(workdir, config, step: int, state=None):
  """`state` (a fresh one from `config` if None) as the latest checkpoint of `workdir`."""
  if state is None:
    state = train_lib.create_state(config, train_lib.make_optimizer(config))
  writer = checkpoints.Checkpoints(str(workdir), config)
  writer.save_latest(step, state, {"batches_consumed": step})
  writer.wait()
  writer.close()
  return state


def test_checkpoints_serve_any_implementation_of_their_model():
  saved = tiny.get_config().model
  requested = copy.deepcopy(saved)
  requested.attention_impl, requested.conv_impl, requested.remat = "cudnn", "matmul", True
  requested.remat_policy = "dots"
  requested.add_norm_impl, requested.cross_attention_impl = "pallas", "pallas"
  requested.lean_backward, requested.unroll_scan, requested.dtype = False, True, "bfloat16"
  assert checkpoints.model_config_mismatch(saved, requested) == ""
  del saved.conv_impl, saved.remat_policy  # a checkpoint saved before the keys existed
  assert checkpoints.model_config_mismatch(saved, requested) == ""
  requested.scan_blocks = True  # the same params stacked: converted on load (test below)
  assert checkpoints.model_config_mismatch(saved, requested) == ""
  requested.decoder_channels = (8, 4, 2)
  assert "decoder_channels" in checkpoints.model_config_mismatch(saved, requested)


@pytest.mark.parametrize("saved_scan", [False, True])
def test_checkpoints_load_in_either_block_layout(saved_scan, tmp_path):
  """A checkpoint saved with the blocks stacked (`forcesight_gpu`'s layout) loads into the plain
  layout and back, through load_params and load_trained; the params are the saved ones."""
  config = tiny.get_config()
  config.model.scan_blocks = saved_scan
  state = save_a_checkpoint(tmp_path, config, 3)
  depth = vit.parse_variant(config.model.variant)["depth"]
  blocks = state.params["vit"]
  stacked = blocks if saved_scan else vit.stack_block_params(blocks, depth)
  plain = vit.unstack_block_params(blocks, depth) if saved_scan else blocks
  for scan, unroll, expected in ((False, False, plain), (True, False, stacked),
                                 (True, True, stacked)):
    requested = tiny.get_config()
    requested.model.scan_blocks, requested.model.unroll_scan = scan, unroll
    params, step = checkpoints.load_params(str(tmp_path), requested, "latest")
    assert step == 3
    jax.tree.map(np.testing.assert_array_equal, params["vit"], expected)
    jax.tree.map(np.testing.assert_array_equal, params["text_projection"],
                 state.params["text_projection"])
    loaded_config, params, _ = checkpoints.load_trained(str(tmp_path), requested, which="latest")
    assert (loaded_config.model.scan_blocks, loaded_config.model.unroll_scan) == (scan, unroll)
    jax.tree.map(np.testing.assert_array_equal, params["vit"], expected)


def test_a_run_resumes_in_the_other_block_layout_and_refuses_another_model(tmp_path):
  """restore_latest converts the params and Adam's moments between the block layouts, and a
  different model or optimizer form is a clear error before anything is restored."""
  config = tiny.get_config()
  state = train_lib.create_state(config, train_lib.make_optimizer(config))
  leaves, treedef = jax.tree.flatten(state.opt_state)
  keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
  state = state.replace(opt_state=treedef.unflatten(  # moments that are not all zeros
      [jax.random.normal(k, x.shape, x.dtype) if x.ndim else x for k, x in zip(keys, leaves)]))
  save_a_checkpoint(tmp_path, config, 5, state)

  resumed_config = tiny.get_config()
  resumed_config.model.scan_blocks = resumed_config.model.unroll_scan = True
  replicated = train_lib.replicated(train_lib.make_mesh())  # as train.py asks for the state
  abstract = jax.tree.map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated), jax.eval_shape(
          lambda: train_lib.create_state(resumed_config, train_lib.make_optimizer(resumed_config))))
  restored, position = checkpoints.Checkpoints(str(tmp_path), resumed_config).restore_latest(
      abstract)
  assert position == {"batches_consumed": 5}
  depth = vit.parse_variant(config.model.variant)["depth"]
  stack = lambda p: {**p, "vit": vit.stack_block_params(p["vit"], depth)}
  jax.tree.map(np.testing.assert_array_equal, restored.params, stack(state.params))
  adam = state.opt_state[0]
  jax.tree.map(np.testing.assert_array_equal, restored.opt_state[0].mu, stack(adam.mu))
  jax.tree.map(np.testing.assert_array_equal, restored.opt_state[0].nu, stack(adam.nu))
  assert jax.tree.structure(restored) == jax.tree.structure(abstract)
  assert all(x.sharding == replicated for x in jax.tree.leaves(restored))

  written = (tmp_path / "config.json").read_text()  # the resumed run's, once accepted
  assert json.loads(written)["model"]["unroll_scan"] is True
  for key, value in (("model.decoder_channels", (8, 4, 2)), ("train.flat_optimizer", True)):
    other = tiny.get_config()
    section, name = key.split(".")
    other[section][name] = value
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
      checkpoints.Checkpoints(str(tmp_path), other).restore_latest(abstract)
    assert (tmp_path / "config.json").read_text() == written  # a refused config is not written


def test_params_load_from_a_run_with_adam_over_one_vector(tmp_path):
  """train.flat_optimizer's state is a layout of its own: the params still load into a config
  without it (the state is restored as it was saved, then its params taken)."""
  config = tiny.get_config()
  config.train.flat_optimizer = True
  state = save_a_checkpoint(tmp_path, config, 2)
  params, step = checkpoints.load_params(str(tmp_path), tiny.get_config(), "latest")
  assert step == 2
  jax.tree.map(np.testing.assert_array_equal, params, state.params)
