"""The embedded default: a CPU-sized ForceSight at 64x64 on the small simulated dataset.

Command: python train.py            (this config, the default sim dataset, CPU)
Runtime: about 7 minutes on 2 CPU cores the first time, venv and install included: data
  generation (about 2.5, once), training (about 2.4), the offline evaluation and a 10-episode
  closed-loop check. The model's size is the dataset's render size (envs.generate's default,
  64 px), so rollouts feed the model what training saw, without resizing.
Expected: held-out average fingertip distance under half the predict-the-training-mean baseline;
  measured 0.0390 m vs 0.0943 m (0.41 of it) on 2026-12-18 with this file's width and yaw
  weights (a fresh clone of 68195b0, closed loop 0/10; 6 min 22 s end to end at c8f1480, fresh
  caches). Seeds 1 and 2 give 0.0394 and 0.0410 m (`experiments/seed_spread.py`). The closed
  loop is a smoke check at this size: 0-2 of 30 episodes for every variant of the CPU Table II.
"""
from fsjax.configs import common


def get_config():
  c = common.base_config()
  c.model.variant = "Mu/16"
  c.model.image_size = 64
  c.model.context_dim = 96
  c.model.cross_attn_heads = 2
  c.model.cross_attn_head_dim = 32
  c.model.decoder_channels = (48, 24, 12)
  c.model.head_hidden = 64
  # The original's 10 px disc (at 640x480) is 3.5 px at 224 but 1 px at 64, too small a target
  # for the depth head to be trained where the peak lands: 40 px keeps about 4 model pixels.
  c.loss.affordance_radius_px = 40.0
  # The original's 0.2 on the width and yaw MSEs (m^2, rad^2: about 1e-3) leaves those heads
  # untrained at this size (seed 0: width RMSE 0.038 m against the mean's 0.036, and half the
  # width error lands on each fingertip). 20 gives 0.013-0.017 m over seeds 0-2, and their mean
  # fingertip distance drops from 0.0433 to 0.0398 m (experiments/RESULTS.md, 2026-12-18); 200
  # overweights them (width 0.010 m but fingertips 0.061 m). Where width and yaw carry no signal
  # (tests/test_train.py's blob data: two constants) 20 slows a short constant-rate run instead.
  # The `forcesight` and `small` configs keep the original's weights.
  c.loss.width = 20.0
  c.loss.yaw = 20.0
  c.data.batch_size = 32
  c.data.num_threads = 2
  c.train.learning_rate = 1e-3
  c.train.schedule = "cosine"      # decays to 0, so the last checkpoint is a settled one
  c.train.warmup_fraction = 0.05
  c.train.num_steps = 800          # 1000 steps gave the same held-out error (0.0370 vs 0.0373 m)
  c.train.log_every = 50
  c.train.eval_every = 400
  c.train.checkpoint_every = 400
  c.eval.rollouts_per_task = 1   # one unseen-instance episode per task: a quick closed-loop check
  c.eval.num_envs = 10
  c.eval.max_steps = 100         # 6 s of simulated time
  return c
