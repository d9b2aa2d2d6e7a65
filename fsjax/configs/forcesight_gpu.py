"""ForceSight (ViT-L/16, 224) with the fastest training settings measured on one GPU.

Command: python train.py --config=fsjax/configs/forcesight_gpu.py --workdir=runs/forcesight_gpu \
           --config.data.data_dir=DATA
Runtime: one H100 or H200; the first compile takes 2-3 minutes (24 unrolled blocks). bf16
compute with fp32 master weights, cuDNN's self-attention, the decoders as matmuls, the Pallas
add-norm and cross-attention kernels (fsjax/models/fused_norm.py, pallas_cross_attention.py), and
the scanned layout's stacked block params with the blocks unrolled (`model.unroll_scan`: 67
parameter leaves for the optimizer, not 619), so checkpoints are in the scanned layout.
Expected: the `forcesight` model, parameter for parameter and to bf16 rounding the same function;
`python -m experiments.bench_train` with these settings measured 999.7 img/s (43.9% MFU) at batch
256 and 1032.3 img/s (45.3%) at batch 512 on an H200, against 971.1 img/s for the same step over
the unstacked params on the same card (experiments/PERF.md, 2026-12-25 evening). The batch is
256, 32x the paper's 8, at the paper's learning rate: set `--config.data.batch_size` and
`--config.train.learning_rate` for the run you want.
On a CPU the Pallas kernels run in their interpreter (slowly); use `forcesight` or `tiny` there.
"""
from fsjax.configs import forcesight


def get_config():
  c = forcesight.get_config()
  m = c.model
  m.dtype = "bfloat16"
  m.attention_impl = "cudnn"
  m.conv_impl = "matmul"
  m.add_norm_impl = "pallas"
  m.cross_attention_impl = "pallas"
  m.scan_blocks = True
  m.unroll_scan = True
  c.data.batch_size = 256
  return c
