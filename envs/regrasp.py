"""Retrying a grasp whose fingers closed on air: an option beyond the paper's state machine.

The paper's gripper rule moves only the gripper while |g| >= 0.02 (REFERENCE §8), so every grasp
first closes the fingers where the approach left them. When the approach ended off the object,
the fingers close on air: the aperture stops at its closed limit, the grip force reads 0 N against
a goal of about 9 N, g stays below -0.05, and the hand never moves again; the episode stalls
until the timeout (RESULTS.md, "where the closed loop fails"). With `max_regrasps > 0` the rollout
detects that stall and restarts the primitive before the grasp (every grasping task's approach),
whose goal opens the gripper and moves the hand anew. `max_regrasps = 0` is the paper's.

A stall step: a moving step of the grasp primitive in which the controller closes the gripper
with the hand held still (g <= -gripper_only), the grip force reads under `AIR_GRIP_N`, and the
fingertip aperture changed by less than `STILL_WIDTH_M` since the previous step. `STALL_STEPS`
consecutive stall steps make a stall, which every rollout counts (`stalls`, with max_regrasps = 0
too: how many grasps closed on air) and which restarts the approach while regrasps are left.
"""
import jax
import jax.numpy as jp
from flax import struct

from envs import tasks as tasks_lib

AIR_GRIP_N = 1.0      # fingers closed on air read 0 N; on any object a grasp reads several N
STILL_WIDTH_M = 0.001  # a closing gripper moves 5 mm of aperture per step until it stops
STALL_STEPS = 5       # 0.3 s at the env's 0.06 s control step


@struct.dataclass
class RegraspState:
  stall_steps: jax.Array  # (B,) int32 consecutive stall steps
  last_width: jax.Array   # (B,) m, fingertip aperture at the previous step
  stalls: jax.Array       # (B,) int32 grasps that closed on air so far
  regrasps: jax.Array     # (B,) int32 approaches restarted so far (at most max_regrasps)

  @classmethod
  def init(cls, batch: int) -> "RegraspState":
    zi = jp.zeros((batch,), jp.int32)
    return cls(stall_steps=zi, last_width=jp.full((batch,), jp.nan, jp.float32), stalls=zi,
               regrasps=zi)


def grasp_primitive_table() -> jax.Array:
  """(NUM_TASKS,) int32 index of each task's grasp primitive; -1 where it has none."""
  index = []
  for task in tasks_lib.TASKS:
    k = task.primitives.index("grasp") if "grasp" in task.primitives else -1
    if k == 0:
      raise ValueError(f"{task.name}: a grasp needs a primitive before it to restart")
    index.append(k)
  return jp.asarray(index, jp.int32)


def update(state: RegraspState, in_grasp: jax.Array, gripper_error: jax.Array,
           width: jax.Array, grip_force: jax.Array, max_regrasps: jax.Array,
           gripper_only: float) -> tuple[RegraspState, jax.Array]:
  """One control step. in_grasp: (B,) the env moved in its grasp primitive this step and did not
  arrive; gripper_error: the controller's g; width, grip_force: measured. Returns (new state,
  (B,) bool: restart the approach now)."""
  still = jp.abs(width - state.last_width) < STILL_WIDTH_M  # False on the first step (NaN)
  stalled = in_grasp & (gripper_error <= -gripper_only) & (grip_force < AIR_GRIP_N) & still
  count = jp.where(stalled, state.stall_steps + 1, 0)
  stall = count == STALL_STEPS  # once per stall: the count grows on, or restarts from 0
  restart = stall & (state.regrasps < max_regrasps)
  return RegraspState(stall_steps=jp.where(restart, 0, count).astype(jp.int32),
                      last_width=width.astype(jp.float32),
                      stalls=(state.stalls + stall).astype(jp.int32),
                      regrasps=(state.regrasps + restart).astype(jp.int32)), restart
