"""ViT-S/16 ForceSight, the rollout-benchmark model (112 or 224 px).

Command: python train.py --config=fsjax/configs/small.py --workdir=runs/small
Runtime: GPU; a few hours for a useful model on the simulated data.
Expected: trains to a lower fingertip error than `tiny` on the same data.
"""
from fsjax.configs import common


def get_config():
  c = common.base_config()
  c.model.variant = "S/16"
  c.model.image_size = 112
  c.model.decoder_channels = (256, 128, 64)
  c.data.batch_size = 64
  c.train.learning_rate = 1e-4
  return c
