"""Batched closed-loop rollouts of a trained ForceSight model in the MJX Stretch env.

Each control step of a vmapped batch: render RGB-D, run the model on the prompt "<task>,
<primitive>" of the env's current primitive, decode the visual-force goal, run the servo controller
(envs/controller.py), then the physics substeps. A whole chunk of control steps is one jitted
`lax.scan`; the host only loops over chunks (progress, video frames, early exit once every env has
succeeded or diverged).

Goals live in the camera frame of the image they were predicted from. The rollout stores the last
confident goal in the world frame and re-expresses it in the current camera frame each step, so a
held goal stays put while the wrist camera moves. Below `min_confidence` (the softmax peak of the
affordance map) the env either keeps servoing to its last confident goal (`low_confidence='hold'`)
or stops moving until a confident goal comes (`'stop'`); an env with no confident goal yet holds
still in both modes.

Primitives advance in one of two ways:
- 'state_machine' (the paper's): the next primitive when the controller reports arrival (|h| and
  |g| under their thresholds); after the last one the env is "done" and holds still.
- 'model_head': the primitive index follows the model's primitive head, monotonically and at most
  one primitive per step; the controller's arrival ends only the last primitive. With prompts that
  name the primitive, a head that merely echoes the prompt never advances.

On-policy goal error: each moving step, the goal the controller servoes to is compared with the
scripted expert's keyframe for the same primitive in the same state (envs/expert.py, privileged),
by the offline metric's fingertip distance. Per primitive, it says how far off the goals are on the
states the policy itself visits, where the offline metric sees only the dataset's.

Where the approach goes wrong (the approach is every task's first primitive): of its moving steps
with the expert's keyframe still far from the hand (over `APPROACH_FAR_M`), how many servoed a goal
on the hand itself (within `GOAL_ON_HAND_M` of the fingertips), which ends the approach where the
hand is; and at the arrival that ends the approach, how far the fingertips are from the expert's
keyframe (fingertip centroids, m). Of the far steps, it also counts those on which the camera has
lost the target (the task's action point behind the lens or outside the image), and of those, the
ones with the goal on the hand.

Grasps that closed on air stall the paper's state machine; `max_regrasps` > 0 restarts the
approach instead, up to that many times per episode (envs/regrasp.py). The arrival miss is then the
last approach's.

Closed-loop force error: at every arrival (a reached keyframe) the achieved applied and grip forces
are compared with the goal's; `applied_force_se` sums the per-axis mean squared error.
A diverged env (non-finite or exploding physics) is frozen by the env, reported, and counted as a
failure; the rest of the batch goes on.
"""
import dataclasses
from typing import Optional

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from flax import struct

from envs import controller as ctl
from envs import env as env_lib
from envs import expert as expert_lib
from envs import regrasp as regrasp_lib
from envs import tasks as tasks_lib
from fsjax import goals
from fsjax import metrics
from fsjax.models import forcesight

ADVANCE_MODES = ("state_machine", "model_head")
LOW_CONFIDENCE_MODES = ("hold", "stop")
FORCE_ARROW_M_PER_N = 0.01  # drawn length of the applied-force arrow in videos
# A far approach step: the expert's keyframe over 8 cm from the fingertips, five times the arrival
# test's 1.5 cm. A goal within 3 cm of the fingertips is on the hand: two arrival radii, so the
# approach ends there within a few steps although the keyframe is far (RESULTS.md's thresholds).
APPROACH_FAR_M = 0.08
GOAL_ON_HAND_M = 0.03


def _per_env(mask: jax.Array, new: jax.Array, old: jax.Array) -> jax.Array:
  """`new` where the (B,) mask holds, else `old`, for arrays of any rank with a leading B."""
  return jp.where(mask.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  max_steps: int = 233             # timeout, control steps (14 s at the env's 0.06 s)
  chunk_steps: int = 0             # control steps per jitted scan call; 0 = one call
  min_confidence: float = 0.0      # affordance-peak gate (0 = every goal is used)
  low_confidence: str = "hold"     # 'hold' the last confident goal or 'stop' moving
  advance: str = "state_machine"   # or 'model_head'
  use_forces: bool = True          # False: the controller ignores force goals ("w/o forces")
  max_regrasps: int = 0            # approaches restarted after a grasp on air; 0 = the paper's
  video_envs: int = 0              # the first N envs of a batch record frames

  def __post_init__(self):
    if self.max_steps < 1 or self.chunk_steps < 0 or self.max_regrasps < 0:
      raise ValueError(f"need max_steps >= 1, chunk_steps >= 0 and max_regrasps >= 0, got "
                       f"{self.max_steps}, {self.chunk_steps}, {self.max_regrasps}")
    if self.advance not in ADVANCE_MODES:
      raise ValueError(f"advance must be one of {ADVANCE_MODES}, got {self.advance!r}")
    if self.low_confidence not in LOW_CONFIDENCE_MODES:
      raise ValueError(f"low_confidence must be one of {LOW_CONFIDENCE_MODES}, got "
                       f"{self.low_confidence!r}")
    if not 0.0 <= self.min_confidence <= 1.0:
      raise ValueError(f"min_confidence must be in [0, 1], got {self.min_confidence}")

  @property
  def chunk(self) -> int:
    return min(self.chunk_steps or self.max_steps, self.max_steps)


@struct.dataclass
class RolloutState:
  env: env_lib.EnvState
  goal_tips_world: jax.Array      # (B, 2, 3) last confident goal, world frame
  goal_force_world: jax.Array     # (B, 3)
  goal_grip: jax.Array            # (B,)
  has_goal: jax.Array             # (B,) bool
  finish_step: jax.Array          # (B,) int32 step at which the last primitive ended, -1 if not
  applied_force_se: jax.Array     # (B,) summed over reached keyframes
  grip_force_se: jax.Array        # (B,)
  keyframes: jax.Array            # (B,) int32 arrivals
  low_confidence_steps: jax.Array  # (B,) int32
  goal_dist_sum: jax.Array        # (B, MAX_PRIMITIVES) on-policy goal error (m), summed
  goal_dist_steps: jax.Array      # (B, MAX_PRIMITIVES) int32 moving steps of each primitive
  approach_far_steps: jax.Array   # (B,) int32 moving approach steps, keyframe > APPROACH_FAR_M away
  approach_on_hand_steps: jax.Array  # (B,) int32 ... of them with the goal on the hand
  approach_blind_steps: jax.Array    # (B,) int32 far approach steps, action point out of view
  approach_blind_on_hand_steps: jax.Array  # (B,) int32 ... of them with the goal on the hand
  approach_arrival_miss: jax.Array   # (B,) m, fingertips to keyframe as the approach ended; NaN
  regrasp: regrasp_lib.RegraspState  # grasp stalls and restarted approaches
  step: jax.Array                 # () int32


@struct.dataclass
class Frames:
  """Per step, for the first `video_envs` envs: what the policy saw and the goal it acted on."""
  rgb: jax.Array         # (V, H, W, 3) uint8, render size
  affordance: jax.Array  # (V, S, S) softmax map, model size
  tips_px: jax.Array     # (V, 2, 2) goal fingertips projected, render pixels
  arrow_px: jax.Array    # (V, 2, 2) applied-force arrow (from, to), render pixels
  confidence: jax.Array  # (V,)
  primitive: jax.Array   # (V,) int32
  success: jax.Array     # (V,) bool
  servo: ctl.ServoErrors  # (V, ...) the controller's errors and arrival tests
  fingertips: jax.Array       # (V, 2, 3) measured, camera frame (m)
  goal_fingertips: jax.Array  # (V, 2, 3) the goal the controller servoed to, camera frame
  target_point: jax.Array     # (V, 3) the task's action point (object, handle, switch), camera
  expert_fingertips: jax.Array  # (V, 2, 3) the expert's keyframe in this state, camera frame


class Rollout:
  """Jitted reset and chunked closed-loop scan for one model config and rollout config.

  prompt_tokens (P, L, D), prompt_mask (P, L): a PromptTable's arrays, whose prompts cover every
  task x primitive; prompt_ids: `prompts.prompt_id_grid(table.prompts)`. render_size: the
  dataset's image size (images are resized to the model's size as the input pipeline does).
  """

  def __init__(self, config, rollout_config: RolloutConfig, prompt_ids: np.ndarray,
               render_size: int, env: Optional[env_lib.StretchEnv] = None, table=None):
    self.config, self.rc, self.table = config, rollout_config, table
    self.model = forcesight.build_model(config)
    self.size = int(config.model.image_size)
    self.env = env or env_lib.StretchEnv(env_lib.EnvConfig(image_height=render_size,
                                                           image_width=render_size))
    self.render_size = self.env.camera.height
    if self.env.camera.width != self.render_size:
      raise ValueError("rollouts need a square render")
    self.prompt_ids = jp.asarray(prompt_ids, jp.int32)
    # Force goals are switched off per call (`run(use_forces=...)`) by replacing them with the
    # current readings, which zeroes the controller's force errors exactly as its use_forces=False
    # does, so both arms of the paired experiment share one compiled scan.
    self.controller = ctl.ControllerConfig(use_forces=True)
    self._base_body = mujoco.mj_name2id(self.env.mj_model, mujoco.mjtObj.mjOBJ_BODY, "base")
    self.expert = expert_lib.Expert(self.env, self.controller)  # the on-policy goal error's label
    self._num_primitives = jp.asarray(self.env.num_primitives)
    self._grasp_index = regrasp_lib.grasp_primitive_table()
    self._intrinsics = self._model_intrinsics()
    # The env reset is jitted on its own, as envs.generate jits it: with a persistent compilation
    # cache, a run that generated its dataset reuses the program (a minute on 2 cores).
    self._env_reset = jax.jit(jax.vmap(self.env.reset))
    self._initial = jax.jit(self._initial_state)
    self._scans = {}  # (chunk length, batch size) -> jitted scan

  # ----------------------------------------------------------------------------- inputs --
  def _model_intrinsics(self) -> np.ndarray:
    """The pipeline's resize rule (pixel centres): f' = f s, c' = (c + 0.5) s - 0.5."""
    fx, fy, cx, cy = self.env.camera.intrinsics
    s = self.size / self.render_size
    return np.array([fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5], np.float32)

  def _model_input(self, rgb, depth):
    if self.size == self.render_size:
      return rgb, depth
    b = rgb.shape[0]
    rgb = jax.image.resize(rgb.astype(jp.float32), (b, self.size, self.size, 3), "linear",
                           antialias=True)
    rgb = jp.clip(jp.round(rgb), 0, 255).astype(jp.uint8)
    index = np.minimum(((np.arange(self.size) + 0.5) * self.render_size / self.size)
                       .astype(np.int64), self.render_size - 1)  # the pipeline's nearest depth
    return rgb, depth[:, index[:, None], index[None, :]]

  # ------------------------------------------------------------------------------ reset --
  def reset(self, rngs, task_ids, split_ids) -> RolloutState:
    """Batched initial states: rngs (B, 2) keys, task_ids and split_ids (B,) int32."""
    return self._initial(self._env_reset(rngs, task_ids, split_ids))

  def _initial_state(self, env_state: env_lib.EnvState) -> RolloutState:
    b = env_state.primitive_index.shape[0]
    zf, zi = jp.zeros((b,), jp.float32), jp.zeros((b,), jp.int32)
    return RolloutState(
        env=env_state, goal_tips_world=jp.zeros((b, 2, 3)), goal_force_world=jp.zeros((b, 3)),
        goal_grip=zf, has_goal=jp.zeros((b,), bool), finish_step=zi - 1,
        applied_force_se=zf, grip_force_se=zf, keyframes=zi, low_confidence_steps=zi,
        goal_dist_sum=jp.zeros((b, tasks_lib.MAX_PRIMITIVES), jp.float32),
        goal_dist_steps=jp.zeros((b, tasks_lib.MAX_PRIMITIVES), jp.int32),
        approach_far_steps=zi, approach_on_hand_steps=zi, approach_blind_steps=zi,
        approach_blind_on_hand_steps=zi, approach_arrival_miss=zf + jp.nan,
        regrasp=regrasp_lib.RegraspState.init(b), step=jp.zeros((), jp.int32))

  # ------------------------------------------------------------------------------- step --
  def _policy(self, params, tokens, mask, obs, state: env_lib.EnvState):
    rgb, depth = self._model_input(obs.rgb, obs.depth)
    rgbd = forcesight.preprocess(rgb, depth, self.config.model)
    last = self._num_primitives[state.task.task_id] - 1
    primitive = jp.clip(state.primitive_index, 0, last)
    prompt = self.prompt_ids[state.task.task_id, primitive]
    outputs = self.model.apply({"params": params}, rgbd, tokens[prompt], mask[prompt])
    intrinsics = jp.broadcast_to(jp.asarray(self._intrinsics), (rgb.shape[0], 4))
    goal = goals.decode(outputs, intrinsics,
                        depth_output_scale=self.config.model.depth_output_scale)
    flat = outputs.affordance_logits.reshape(rgb.shape[0], -1).astype(jp.float32)
    affordance = jax.nn.softmax(flat, axis=-1).reshape(outputs.affordance_logits.shape)
    return goal, affordance

  def _step(self, params, tokens, mask, use_forces, max_regrasps, rs: RolloutState,
            video_envs: int):
    rc, s = self.rc, rs.env
    observed = s
    obs = jax.vmap(self.env.observe)(s)
    goal, affordance = self._policy(params, tokens, mask, obs, s)
    cam_pos, cam_rot = jax.vmap(self.env.camera.camera_pose)(s.data)
    confident = goal.confidence >= rc.min_confidence

    # The last confident goal, kept in the world frame.
    tips_w = jp.einsum("bij,bkj->bki", cam_rot, goal.fingertips) + cam_pos[:, None]
    force_w = jp.einsum("bij,bj->bi", cam_rot, goal.applied_force)
    pick = lambda new, old: _per_env(confident, new, old)
    rs = rs.replace(goal_tips_world=pick(tips_w, rs.goal_tips_world),
                    goal_force_world=pick(force_w, rs.goal_force_world),
                    goal_grip=pick(goal.grip_force, rs.goal_grip),
                    has_goal=rs.has_goal | confident)
    target = ctl.Goal(
        fingertips=jp.einsum("bki,bij->bkj", rs.goal_tips_world - cam_pos[:, None], cam_rot),
        applied_force=jp.einsum("bi,bij->bj", rs.goal_force_world, cam_rot),
        grip_force=rs.goal_grip)

    base_rot = s.data.xmat[:, self._base_body]
    base_from_cam = jax.vmap(ctl.base_from_camera)(base_rot, cam_rot)
    servo_target = target.replace(
        applied_force=jp.where(use_forces, target.applied_force, obs.applied_force),
        grip_force=jp.where(use_forces, target.grip_force, obs.grip_force))
    command, ctrl_state, arrived, servo = jax.vmap(
        lambda c, o, g, r: ctl.control_with_errors(c, o, g, self.controller, r))(
            s.controller, obs, servo_target, base_from_cam)

    num = self._num_primitives[s.task.task_id]
    finished = s.primitive_index >= num
    moving = rs.has_goal & ~finished & ~s.diverged
    if rc.low_confidence == "stop":
      moving = moving & confident
    hold = jax.vmap(env_lib.Command.hold)(s)
    where_moving = lambda a, b: _per_env(moving, a, b)
    command = jax.tree_util.tree_map(where_moving, command, hold)
    ctrl_state = jax.tree_util.tree_map(where_moving, ctrl_state, s.controller)
    arrived = arrived & moving
    grasp_at = self._grasp_index[s.task.task_id]
    regrasp, restart = regrasp_lib.update(
        rs.regrasp, moving & ~arrived & (s.primitive_index == grasp_at), servo.gripper,
        servo.width[:, 0], obs.grip_force, max_regrasps, self.controller.gripper_only)
    rs = rs.replace(regrasp=regrasp)

    # On-policy goal error against the expert's keyframe of the same primitive and state.
    expert_goal = jax.vmap(self.expert.goal)(s, obs.applied_force)
    goal_dist = metrics.fingertip_distance(target.fingertips, expert_goal.fingertips)
    slot = jax.nn.one_hot(jp.clip(s.primitive_index, 0, tasks_lib.MAX_PRIMITIVES - 1),
                          tasks_lib.MAX_PRIMITIVES, dtype=jp.int32) * moving[:, None]
    rs = rs.replace(goal_dist_sum=rs.goal_dist_sum + slot * goal_dist[:, None],
                    goal_dist_steps=rs.goal_dist_steps + slot)
    hand = obs.fingertips.mean(axis=1)
    keyframe_away = jp.linalg.norm(expert_goal.fingertips.mean(axis=1) - hand, axis=-1)
    approaching = moving & (s.primitive_index == 0)
    far = approaching & (keyframe_away > APPROACH_FAR_M)
    on_hand = jp.linalg.norm(target.fingertips.mean(axis=1) - hand, axis=-1) < GOAL_ON_HAND_M
    target_point = jax.vmap(self.env.target_in_camera)(observed)
    blind = far & ~self.env.camera.in_view(target_point)
    rs = rs.replace(
        approach_far_steps=rs.approach_far_steps + far.astype(jp.int32),
        approach_on_hand_steps=rs.approach_on_hand_steps + (far & on_hand).astype(jp.int32),
        approach_blind_steps=rs.approach_blind_steps + blind.astype(jp.int32),
        approach_blind_on_hand_steps=(rs.approach_blind_on_hand_steps
                                      + (blind & on_hand).astype(jp.int32)),
        approach_arrival_miss=jp.where(approaching & arrived, keyframe_away,
                                       rs.approach_arrival_miss))

    # Closed-loop force error at each reached keyframe.
    applied_se = jp.mean((obs.applied_force - target.applied_force) ** 2, axis=-1)
    grip_se = (obs.grip_force - target.grip_force) ** 2
    rs = rs.replace(
        applied_force_se=rs.applied_force_se + jp.where(arrived, applied_se, 0.0),
        grip_force_se=rs.grip_force_se + jp.where(arrived, grip_se, 0.0),
        keyframes=rs.keyframes + arrived.astype(jp.int32),
        low_confidence_steps=rs.low_confidence_steps + (~confident).astype(jp.int32))

    s = jax.vmap(self.env.step)(s.replace(controller=ctrl_state), command)
    if rc.advance == "state_machine":
      index = jp.minimum(s.primitive_index + arrived.astype(jp.int32), num)
    else:
      head = jp.clip(goal.primitive, s.primitive_index, jp.minimum(s.primitive_index + 1, num - 1))
      index = jp.where(arrived & (s.primitive_index == num - 1), num,
                       jp.where(moving, head, s.primitive_index))
    # A restarted approach starts with the controller history a primitive change clears.
    index = jp.where(restart, grasp_at - 1, index)
    cleared = jax.tree_util.tree_map(lambda x: _per_env(restart, jp.zeros_like(x), x),
                                     s.controller)
    s = s.replace(primitive_index=index, controller=cleared)
    newly_done = (index >= num) & (rs.finish_step < 0)
    rs = rs.replace(env=s, finish_step=jp.where(newly_done, rs.step, rs.finish_step),
                    step=rs.step + 1)

    frames = None
    if video_envs:
      v = slice(0, video_envs)
      project = jax.vmap(self.env.camera.project)
      centroid = target.fingertips.mean(axis=1)
      tip = centroid + FORCE_ARROW_M_PER_N * target.applied_force
      frames = Frames(rgb=obs.rgb[v], affordance=affordance[v],
                      tips_px=project(target.fingertips[v]),
                      arrow_px=project(jp.stack([centroid, tip], axis=1)[v]),
                      confidence=goal.confidence[v], primitive=index[v],
                      success=(s.succeeded & ~s.diverged)[v],
                      servo=jax.tree_util.tree_map(lambda x: x[v], servo),
                      fingertips=obs.fingertips[v], goal_fingertips=target.fingertips[v],
                      target_point=target_point[v],
                      expert_fingertips=expert_goal.fingertips[v])
    return rs, frames

  # ------------------------------------------------------------------------------ drive --
  def run(self, params, prompt_tokens, prompt_mask, rs: RolloutState, progress=None,
          use_forces: Optional[bool] = None, on_chunk=None, max_regrasps: Optional[int] = None):
    """Runs `rs` to the timeout (or until every env succeeded or diverged).

    use_forces, max_regrasps: None = the rollout config's (both are arguments of one compiled
    scan). on_chunk(rs): called with the state each chunk of `chunk_steps` starts from (the
    snapshots that envs.dagger labels). Returns (final RolloutState, Frames stacked over steps as
    numpy, or None).
    """
    frames, remaining = [], self.rc.max_steps
    # One device for every input: params restored on the training mesh would give the scan's
    # outputs, the next chunk's inputs, another sharding than reset's, and compile it twice.
    params, rs, tokens, mask = jax.device_put((params, rs, prompt_tokens, prompt_mask),
                                              jax.devices()[0])
    use_forces = jp.asarray(self.rc.use_forces if use_forces is None else use_forces, bool)
    max_regrasps = self.rc.max_regrasps if max_regrasps is None else max_regrasps
    if max_regrasps < 0:
      raise ValueError(f"max_regrasps must be >= 0, got {max_regrasps}")
    max_regrasps = jp.asarray(max_regrasps, jp.int32)
    # A shorter last chunk would be a second compiled scan: where chunks do not divide max_steps,
    # each runs `chunk` steps and skips those from the stop step on (rs.step counts on from rs).
    chunk = self.rc.chunk
    stop = rs.step + remaining if remaining % chunk else None
    while remaining > 0:
      steps = min(chunk, remaining)
      if on_chunk is not None:
        on_chunk(rs)
      rs, chunk_frames = self._scan(params, tokens, mask, use_forces, max_regrasps, rs, chunk, stop)
      remaining -= steps
      if progress is not None:
        progress.update(steps)
      if chunk_frames is not None:
        frames.append(jax.tree_util.tree_map(lambda x: x[:steps], jax.device_get(chunk_frames)))
      settled = np.asarray(rs.env.succeeded | rs.env.diverged)
      if settled.all():  # every outcome is final: success latches, divergence freezes
        break
    stacked = (jax.tree_util.tree_map(lambda *x: np.concatenate(x), *frames) if frames else None)
    return rs, stacked

  def _scan(self, params, tokens, mask, use_forces, max_regrasps, rs, steps, stop):
    batch = rs.has_goal.shape[0]
    key = (steps, batch, stop is None)
    if key not in self._scans:
      video = min(self.rc.video_envs, batch)

      def scan(params, tokens, mask, use_forces, max_regrasps, rs, stop):
        step = lambda r: self._step(params, tokens, mask, use_forces, max_regrasps, r, video)
        if stop is None:
          return jax.lax.scan(lambda r, _: step(r), rs, None, length=steps)
        no_frames = jax.tree_util.tree_map(lambda x: jp.zeros(x.shape, x.dtype),
                                           jax.eval_shape(step, rs)[1])
        return jax.lax.scan(
            lambda r, _: jax.lax.cond(r.step < stop, step, lambda r: (r, no_frames), r),
            rs, None, length=steps)
      self._scans[key] = jax.jit(scan)
    return self._scans[key](params, tokens, mask, use_forces, max_regrasps, rs, stop)
