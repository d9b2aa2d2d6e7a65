"""The training step's cost model: the hand FLOP count that MFU uses agrees with XLA's."""
import copy

import numpy as np
import pytest

from experiments import bench_common, train_cost
from fsjax.models import forcesight


def test_split_bytes_recovers_a_line():
  fixed, per_image = train_cost.split_bytes([8, 16, 32], [10e9 + 8 * 2e9, 10e9 + 16 * 2e9,
                                                          10e9 + 32 * 2e9])
  np.testing.assert_allclose([fixed, per_image], [10e9, 2e9], rtol=1e-9)
  with pytest.raises(ValueError, match="two or more distinct batches"):
    train_cost.split_bytes([8, 8], [1.0, 2.0])


def test_hand_flops_match_xla_on_the_cpu():
  config = copy.deepcopy(bench_common.load_config("tiny"))
  config.model.dtype, config.model.scan_blocks = "bfloat16", False
  batch = 4
  cost = train_cost.step_cost(config, batch, compile_step=False)  # a compile counts the same FLOPs
  # The hand count is three times the forward's matmuls, but autodiff computes no input gradient
  # for the first matmuls, whose inputs (the image, the frozen text table) are not differentiated:
  # 0.3% of ViT-L's count and 6% of this tiny model's. Less those, XLA counts at least as many:
  # it also counts the elementwise ops, norms and Adam that the hand count leaves out.
  never_computed = batch * bench_common.input_matmul_flops_per_image(
      config, config.text.max_length, forcesight.text_encoder_dim(config))
  assert 1.0 <= cost["flops"] / (cost["hand"] - never_computed) < 1.1, cost
  assert cost["bytes"] > 0 and np.isnan(cost["temp"])


def test_remat_policies_keep_less_per_image_in_their_order():
  config = copy.deepcopy(bench_common.load_config("tiny"))
  config.model.dtype = "bfloat16"
  kept = [train_cost.saved_bytes_per_image(config, p)
          for p in ("none", "dots", "dots_with_no_batch_dims", "nothing")]
  # The decoders and heads sit outside the rematerialised blocks, so even 'nothing' keeps some.
  assert kept == sorted(kept, reverse=True) and len(set(kept)) == 4 and kept[-1] > 0, kept
  with pytest.raises(ValueError, match="remat_policy"):
    train_cost.saved_bytes_per_image(config, "everything")
