"""ForceSight as in the paper: ViT-L/16 at 224, T5-sized text context, batch 8, Adam 5e-5.

Command: python train.py --config=fsjax/configs/forcesight.py --workdir=runs/forcesight \
           --config.data.data_dir=DATA
Runtime: GPU only (345.7M params); about 500k steps in the original.
Expected: `python -m fsjax.models.summary --config=forcesight` prints `params: ~345.7M`; on the real
robot data the paper reports 0.036 m average fingertip distance.
"""
from fsjax.configs import common


def get_config():
  return common.base_config()
