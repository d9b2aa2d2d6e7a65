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


def grip_force(model: Model, data) -> jax.Array:
  """Compressive force () between the pads, N: the mean of the two pad touch sensors.

  In a static squeeze both pads carry the same normal force; the mean also reads half of a
  one-sided push, which is what the gripper would feel through its motor.
  """
  left, right = (_sensor(model, data, name)[0] for name in PAD_TOUCH)
  return 0.5 * (left + right)


def fingertips(model: Model, data, camera: str = CAMERA) -> jax.Array:
  """Left and right pad centres (2, 3) in the camera frame, m."""
  ids = np.array([_id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in FINGERTIP_SITES])
  cam_id = _id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  points = jp.asarray(data.site_xpos).reshape(-1, 3)[ids]
  cam_pos = jp.asarray(data.cam_xpos).reshape(-1, 3)[cam_id]
  return (points - cam_pos) @ camera_rotation(model, data, camera)
