"""Wrist force, grip force and fingertip positions, read from MuJoCo sensors and sites.

Every function takes a model (`mujoco.MjModel` or `mjx.Model`: only names and static addresses are
read from it) and a data (`mujoco.MjData` or `mjx.Data`), so the same code serves MJX rollouts and
C MuJoCo checks. Outputs are in the D405 optical frame (x right, y down, z forward), metres and
newtons.

Sign of the applied force: MuJoCo's `force` sensor reports the force that the parent body exerts
on the sensor's body (the gripper side), so at rest it carries the gripper's weight, and any extra
push from the environment on the gripper shows up with the opposite sign. `applied_force` returns
`rest - reading`: the force that the environment applies to the gripper, beyond its value at rest.
Pressing the fingertips down onto a table therefore reads as a force pointing up in the world,
and the servo term 0.011 * (F_current - F_goal) moves the gripper further into the surface while
the contact force is below the goal.
"""
from typing import Union

import jax
import jax.numpy as jp
import mujoco
from mujoco import mjx
import numpy as np

CAMERA = "d405"
WRIST_FORCE = "wrist_force"
WRIST_TORQUE = "wrist_torque"
PAD_TOUCH = ("left_pad_touch", "right_pad_touch")
FINGERTIP_SITES = ("left_fingertip", "right_fingertip")
FINGER_JOINTS = ("left_finger", "right_finger")
FINGER_STOP_MARGIN = 0.001  # m of finger travel from the closing stop that counts as "at the stop"

Model = Union[mujoco.MjModel, mjx.Model]

_OPTICAL_FROM_MUJOCO_CAM = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


def _id(model: Model, obj: mujoco.mjtObj, name: str) -> int:
  found = mjx.name2id(model, obj, name)
  if found < 0:
    raise ValueError(f"the model has no {obj.name[6:].lower()} named {name!r}")
  return found


def _sensor(model: Model, data, name: str) -> jax.Array:
  sensor_id = _id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
  adr, dim = int(model.sensor_adr[sensor_id]), int(model.sensor_dim[sensor_id])
  return jp.asarray(data.sensordata)[adr:adr + dim]


def camera_rotation(model: Model, data, camera: str = CAMERA) -> jax.Array:
  """R_world_from_optical (3, 3) of the named camera."""
  cam_id = _id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  return jp.asarray(data.cam_xmat).reshape(-1, 3, 3)[cam_id] @ _OPTICAL_FROM_MUJOCO_CAM


def _wrist_site_rotation(model: Model, data) -> jax.Array:
  sensor_id = _id(model, mujoco.mjtObj.mjOBJ_SENSOR, WRIST_FORCE)
  site_id = int(model.sensor_objid[sensor_id])
  return jp.asarray(data.site_xmat).reshape(-1, 3, 3)[site_id]


def rest_reading(model: Model, data) -> jax.Array:
  """The wrist force reading (sensor frame, (3,)) to store as the rest value after settling."""
  return _sensor(model, data, WRIST_FORCE)


def applied_force(model: Model, data, rest: jax.Array) -> jax.Array:
  """Force (3,) the environment applies to the gripper beyond rest, in the camera frame, N.

  `rest` is the sensor-frame reading taken at rest (`rest_reading`), as a real F/T sensor is
  zeroed; like the real one, a wrist that turns after zeroing sees its own weight move between
  axes.
  """
  rest = jp.asarray(rest)
  if rest.shape != (3,):
    raise ValueError(f"rest must be a (3,) force reading, got shape {rest.shape}")
  delta_world = _wrist_site_rotation(model, data) @ (rest - _sensor(model, data, WRIST_FORCE))
  return delta_world @ camera_rotation(model, data)


def pad_touch(model: Model, data) -> jax.Array:
  """The raw pad touch sensors (2,): every normal force on each pad, whatever its direction."""
  return jp.stack([_sensor(model, data, name)[0] for name in PAD_TOUCH])


def grip_force(model: Model, data) -> jax.Array:
  """Squeeze () between the pads, N: the contact force along the fingers' closing direction.

  Read as the constraint force on each finger's slide joint (what the gripper motor resists, as
  the original estimates grip from motor effort), averaged over the two fingers. Unlike the pad
  touch sensors, it ignores forces across the closing direction: a pad resting on the table or a
  fingertip pushing a switch reads no grip. A finger at its closing stop reads none either (the
  stop, not an object, holds it there).
  """
  sites = [_id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in FINGERTIP_SITES]
  tips = jp.asarray(data.site_xpos).reshape(-1, 3)[np.array(sites)]
  forces = []
  for i, name in enumerate(FINGER_JOINTS):
    joint = _id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    dof, adr = int(model.jnt_dofadr[joint]), int(model.jnt_qposadr[joint])
    low, high = (float(x) for x in np.asarray(model.jnt_range)[joint])
    # +1 where positive joint travel closes the finger (towards the other one), else -1.
    axis = jp.asarray(data.xaxis).reshape(-1, 3)[joint]
    closes = jp.sign(jp.dot(axis, tips[1 - i] - tips[i]))
    # A squeezed object pushes the finger open, against its closing direction.
    push = jp.maximum(-closes * jp.asarray(data.qfrc_constraint)[dof], 0.0)
    q = jp.asarray(data.qpos)[adr]
    at_stop = jp.where(closes > 0, q > high - FINGER_STOP_MARGIN, q < low + FINGER_STOP_MARGIN)
    forces.append(jp.where(at_stop, 0.0, push))
  return 0.5 * (forces[0] + forces[1])


def fingertips(model: Model, data, camera: str = CAMERA) -> jax.Array:
  """Left and right pad centres (2, 3) in the camera frame, m."""
  ids = np.array([_id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in FINGERTIP_SITES])
  cam_id = _id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  points = jp.asarray(data.site_xpos).reshape(-1, 3)[ids]
  cam_pos = jp.asarray(data.cam_xpos).reshape(-1, 3)[cam_id]
  return (points - cam_pos) @ camera_rotation(model, data, camera)
