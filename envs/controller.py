"""The visual-force servo law that turns a visual-force goal into Stretch joint increments.

This is the original ForceSight low-level controller (paper Eq. 2, REFERENCE §8) with its gains and
thresholds as defaults. One call maps the current observation and the goal to a `Command`:

  e_trans = R (c_goal - c_now)        centroid error, camera frame -> base frame
  e_wrist = R (F_now - F_goal)        applied-force error, camera frame -> base frame
  e_width = w_goal - w_now            fingertip distance error
  e_grip  = G_now - G_goal            grip-force error
  (each averaged over the last 4 control frames)
  h = e_trans + 0.011 e_wrist,   g = e_width + 0.013 e_grip - 0.005

Frames. The camera frame is the OpenCV optical frame of the wrist D405 (x right, y down, z forward).
The base frame is the robot's: x forward (the drive axis, `base_translate`), y left, z up (`lift`);
the telescoping arm extends along -y (Stretch's arm points to the robot's right). `R` is the
rotation base <- camera. The original obtains it from the wrist joint angles (its
`camera_frame_to_robot_frame`); here callers pass it from the simulator's poses, or the nominal one
(wrist yaw 0, pitch -0.3, roll 0, the pose this controller holds the wrist in) is used.

Force sign. `applied_force` is the force the environment exerts on the gripper (pressing the
fingertips down on a table reads +z in the base frame). With e_wrist = F_now - F_goal the term
0.011 e_wrist moves the hand against the missing force until the goal force is reached.

Gripper units. The original steps the Stretch gripper motor by 8 of its position units (about 150
units span closed-to-open, roughly 0.1 m of fingertip aperture), i.e. about 5 mm of aperture per
step; `gripper_step` holds that in metres. As in the original, the step size grows only for
positive (opening) errors because the size rule compares the signed error.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# Nominal rotation base <- camera at wrist yaw 0, pitch -0.3, roll 0: the optical axis points along
# the arm (-y base) tilted down by the pitch plus the D405 mount's 10 degrees; image right is the
# robot's backward direction (checked against envs/assets/stretch3.xml in the tests).
CAMERA_TILT = 0.3 + float(np.deg2rad(10.0))
_C, _S = float(np.cos(CAMERA_TILT)), float(np.sin(CAMERA_TILT))
NOMINAL_BASE_FROM_CAMERA = np.array(
    [[-1.0, 0.0, 0.0],
     [0.0, _S, -_C],
     [0.0, -_C, -_S]], np.float32)
# Direction of positive `arm` extension in the base frame.
ARM_AXIS = np.array([0.0, -1.0, 0.0], np.float32)
_ERROR_SIZE = 8  # trans (3), wrist force (3), width, grip force


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
  """Gains and thresholds; the defaults are the original's (robot/visual_servo.py)."""
  use_forces: bool = True          # False: the "w/o forces" ablation ignores both force goals
  history: int = 4                 # frames averaged (TEMPORAL_FILTERING_WINDOW)
  wrist_force_gain: float = 0.011  # m per N (WRIST_FORCE_LAMBDA)
  grip_force_gain: float = 0.013   # m per N (GRIP_FORCE_LAMBDA)
  hand_step: float = 0.01          # m per axis before the x2/x4 boost
  hand_step_max: float = 0.04      # clip of every axis increment
  hand_boost2: float = 0.12        # |h| above which the step doubles
  hand_boost4: float = 0.2         # |h| above which the step quadruples
  hand_done: float = 0.015         # |h| below which the hand has arrived
  align_first: float = 0.045       # |h_x| or |h_z| above this freezes the arm (3 x hand_done)
  gripper_step: float = 0.005      # m of aperture per step (the original's 8 motor units)
  gripper_eps: float = 0.005       # dead band of g
  gripper_offset: float = -0.005   # GRIPPER_STATIC_OFFSET, biases towards closing
  gripper_only: float = 0.02       # |g| at or above this moves only the gripper (4 x eps)
  gripper_done: float = 0.02       # |g| below which the gripper has arrived
  gripper_boost2: float = 0.02     # g above which the gripper step doubles
  gripper_boost3: float = 0.04     # g above which the gripper step triples
  wrist_yaw: float = 0.0           # held, not servoed (rad)
  wrist_pitch: float = -0.3        # fixed (rad)
  wrist_roll: float = 0.0          # levelled (rad)


@struct.dataclass
class Goal:
  """A visual-force goal in the current camera frame."""
  fingertips: jax.Array      # (2, 3) left, right; m
  applied_force: jax.Array   # (3,) N
  grip_force: jax.Array      # () N


@struct.dataclass
class ControllerState:
  """Ring buffer of the last `history` error vectors."""
  errors: jax.Array  # (history, 8)
  count: jax.Array   # () int32, frames written since the last reset

  @classmethod
  def init(cls, config: ControllerConfig = ControllerConfig()) -> "ControllerState":
    return cls(errors=jnp.zeros((config.history, _ERROR_SIZE), jnp.float32),
               count=jnp.zeros((), jnp.int32))


def centroid_width_yaw(fingertips: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(2,3) fingertips -> centroid (3,), width (), yaw () (REFERENCE §5)."""
  left, right = fingertips[0], fingertips[1]
  d = right - left
  return (left + right) / 2, jnp.linalg.norm(d), jnp.arctan2(d[2], d[0])


def fingertips_from_centroid(centroid: jax.Array, width: jax.Array,
                             yaw: jax.Array) -> jax.Array:
  """Inverse of `centroid_width_yaw` (REFERENCE §7): l, r = c -/+ (w/2)[cos yaw, 0, sin yaw]."""
  half = (width / 2) * jnp.stack([jnp.cos(yaw), jnp.zeros_like(yaw), jnp.sin(yaw)])
  return jnp.stack([centroid - half, centroid + half])


def base_from_camera(world_from_base: jax.Array, world_from_camera: jax.Array) -> jax.Array:
  """Rotation base <- camera optical frame from the two world rotations (3,3)."""
  return world_from_base.T @ world_from_camera


def _step_size(norm, step, boost2, boost3_or_4, factor_hi):
  return step * jnp.where(norm > boost3_or_4, factor_hi, jnp.where(norm > boost2, 2.0, 1.0))


@struct.dataclass
class ServoErrors:
  """What one servo step acted on, for diagnosis: the averaged errors and the two arrival tests."""
  hand: jax.Array          # () |h|, m; the hand has arrived below config.hand_done
  gripper: jax.Array       # () g, m; the gripper has arrived while |g| < config.gripper_done
  width: jax.Array         # (2,) fingertip distance now, goal; m (this frame, not averaged)
  grip_force: jax.Array    # (2,) grip force now, goal; N (this frame)


def control(ctrl_state: ControllerState, observation, goal: Goal,
            config: ControllerConfig = ControllerConfig(),
            base_from_cam: jax.Array | None = None):
  """One servo step. Returns (Command, new ControllerState, primitive_done).

  `observation` needs `fingertips` (2,3), `applied_force` (3,) (both camera frame) and
  `grip_force` (); `base_from_cam` is the (3,3) rotation base <- camera (nominal if None).
  Pure and vmappable; the history is cleared when the primitive is done, as in the original.
  """
  return control_with_errors(ctrl_state, observation, goal, config, base_from_cam)[:3]


def control_with_errors(ctrl_state: ControllerState, observation, goal: Goal,
                        config: ControllerConfig = ControllerConfig(),
                        base_from_cam: jax.Array | None = None):
  """`control`, plus the step's `ServoErrors` as a fourth result."""
  from envs.env import Command  # env.py holds ControllerState in its state; import late
  rot = jnp.asarray(NOMINAL_BASE_FROM_CAMERA if base_from_cam is None else base_from_cam,
                    jnp.float32)
  cur_c, cur_w, _ = centroid_width_yaw(jnp.asarray(observation.fingertips, jnp.float32))
  goal_c, goal_w, _ = centroid_width_yaw(jnp.asarray(goal.fingertips, jnp.float32))
  force_scale = 1.0 if config.use_forces else 0.0
  error = jnp.concatenate([
      rot @ (goal_c - cur_c),
      force_scale * (rot @ (observation.applied_force - goal.applied_force)),
      (goal_w - cur_w)[None],
      force_scale * (observation.grip_force - goal.grip_force)[None],
  ]).astype(jnp.float32)

  slot = ctrl_state.count % config.history
  errors = ctrl_state.errors.at[slot].set(error)
  count = ctrl_state.count + 1
  valid = (jnp.arange(config.history) < count)[:, None].astype(jnp.float32)
  mean = (errors * valid).sum(0) / jnp.minimum(count, config.history)

  h = mean[0:3] + config.wrist_force_gain * mean[3:6]
  align = (jnp.abs(h[0]) > config.align_first) | (jnp.abs(h[2]) > config.align_first)
  h = h.at[1].set(jnp.where(align, 0.0, h[1]))
  h_norm = jnp.linalg.norm(h)
  step = _step_size(h_norm, config.hand_step, config.hand_boost2, config.hand_boost4, 4.0)
  direction = jnp.where(h_norm > 0, h / jnp.where(h_norm > 0, h_norm, 1.0), 0.0)
  delta = jnp.clip(step * direction, -config.hand_step_max, config.hand_step_max)

  g = mean[6] + config.grip_force_gain * mean[7] + config.gripper_offset
  g_step = _step_size(g, config.gripper_step, config.gripper_boost2, config.gripper_boost3, 3.0)
  gripper = jnp.where(g < -config.gripper_eps, -g_step,
                      jnp.where(g > config.gripper_eps, g_step, 0.0))
  hand_moves = (jnp.abs(g) < config.gripper_only).astype(jnp.float32)
  delta = delta * hand_moves

  done = (h_norm < config.hand_done) & (jnp.abs(g) < config.gripper_done)
  new_state = ControllerState(errors=jnp.where(done, 0.0, errors),
                              count=jnp.where(done, 0, count).astype(jnp.int32))
  command = Command(
      base_translate=delta[0],
      lift=delta[2],
      arm=jnp.dot(delta, jnp.asarray(ARM_AXIS)),
      gripper=gripper,
      wrist_yaw=jnp.asarray(config.wrist_yaw, jnp.float32),
      wrist_pitch=jnp.asarray(config.wrist_pitch, jnp.float32),
      wrist_roll=jnp.asarray(config.wrist_roll, jnp.float32),
  )
  grip_now = jnp.asarray(observation.grip_force, jnp.float32)
  errors_out = ServoErrors(hand=h_norm, gripper=g, width=jnp.stack([cur_w, goal_w]),
                           grip_force=jnp.stack([grip_now, jnp.asarray(goal.grip_force,
                                                                       jnp.float32)]))
  return command, new_state, done, errors_out
