"""Wrist applied force, grip force and fingertips: known loads read back in the camera frame."""
import pathlib

import jax
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from envs import camera as camera_lib
from envs import sensors

SCENE = pathlib.Path(__file__).parent / "assets" / "camera_sensor_scene.xml"
GRAVITY = 9.81


def _scene(wrist_quat=None):
  m = mujoco.MjModel.from_xml_path(str(SCENE))
  if wrist_quat is not None:
    m.body_quat[m.body("wrist").id] = wrist_quat / np.linalg.norm(wrist_quat)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  return m, d


def _camera_rotation(d, m):
  return d.cam_xmat[m.camera("d405").id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])


@pytest.mark.parametrize("wrist_quat", [None, np.array([0.9, 0.2, -0.3, 0.25])])
def test_external_force_on_gripper_reads_in_camera_frame(wrist_quat):
  m, d = _scene(wrist_quat)
  rest = np.asarray(sensors.rest_reading(m, d))
  np.testing.assert_allclose(np.asarray(sensors.applied_force(m, d, rest)), 0.0, atol=1e-6)
  push_world = np.array([1.0, -2.0, 3.0])
  d.xfrc_applied[m.body("gripper").id, :3] = push_world
  mujoco.mj_forward(m, d)
  expected = _camera_rotation(d, m).T @ push_world
  np.testing.assert_allclose(np.asarray(sensors.applied_force(m, d, rest)), expected, atol=1e-4)


def test_added_weight_reads_as_downward_force():
  m, d = _scene(np.array([0.9, 0.2, -0.3, 0.25]))
  rest = np.asarray(sensors.rest_reading(m, d))
  m.body_mass[m.body("gripper").id] += 0.2  # a 200 g load on the gripper
  mujoco.mj_forward(m, d)
  expected = _camera_rotation(d, m).T @ np.array([0.0, 0.0, -0.2 * GRAVITY])
  np.testing.assert_allclose(np.asarray(sensors.applied_force(m, d, rest)), expected, atol=1e-3)


def test_fingertips_in_camera_frame():
  m, d = _scene()
  tips = np.asarray(sensors.fingertips(m, d))
  assert tips.shape == (2, 3)
  cam_pos = d.cam_xpos[m.camera("d405").id]
  for i, site in enumerate(("left_fingertip", "right_fingertip")):
    np.testing.assert_allclose(tips[i], _camera_rotation(d, m).T @ (d.site(site).xpos - cam_pos),
                               atol=1e-6)
  # Both pads are in front of the lens and inside the image, left on the left.
  assert (tips[:, 2] > 0.05).all()
  cam = camera_lib.RayCamera(m, "d405", 48, 64)
  uv = np.asarray(cam.project(tips))
  assert ((uv >= 0) & (uv < [64, 48])).all()
  assert uv[0, 0] < uv[1, 0]
  np.testing.assert_allclose(np.linalg.norm(tips[1] - tips[0]),
                             np.linalg.norm(d.site("right_fingertip").xpos
                                            - d.site("left_fingertip").xpos), atol=1e-6)


def _squeeze(m, d, closing, seconds=0.6):
  """Drive both fingers to `closing` m of travel and let the contact settle."""
  d.ctrl[:] = closing
  for _ in range(int(seconds / m.opt.timestep)):
    mujoco.mj_step(m, d)
  return float(sensors.grip_force(m, d))


@pytest.fixture(scope="module")
def squeezed():
  """Grip forces for fingers driven 2, 5 and 10 mm into a post 15 mm from each pad."""
  m, d = _scene()
  kp = m.actuator_gainprm[0, 0]
  gap = 0.015
  forces = [_squeeze(m, d, gap + depth) for depth in (0.0, 0.002, 0.005, 0.010)]
  return m, d, kp, forces


def test_grip_force_rises_with_squeeze(squeezed):
  _, _, kp, forces = squeezed
  assert forces[0] < 0.1  # touching, not pressing
  assert forces[1] < forces[2] < forces[3]
  for force, depth in zip(forces[1:], (0.002, 0.005, 0.010)):
    # The position servo's spring kp * (target - position) is what the pads carry.
    assert 0.6 * kp * depth < force < 1.1 * kp * depth


def test_mjx_reads_the_same_as_mujoco(squeezed):
  m, d, _, forces = squeezed
  rest = np.zeros(3, np.float32)
  mx, dx = mjx.put_model(m), mjx.put_data(m, d)

  @jax.jit
  def read(dx):
    dx = mjx.forward(mx, dx)
    return (sensors.applied_force(mx, dx, rest), sensors.grip_force(mx, dx),
            sensors.fingertips(mx, dx))

  applied, grip, tips = read(dx)
  np.testing.assert_allclose(np.asarray(tips), np.asarray(sensors.fingertips(m, d)), atol=1e-5)
  np.testing.assert_allclose(float(grip), forces[-1], rtol=0.05)
  np.testing.assert_allclose(np.asarray(applied), np.asarray(sensors.applied_force(m, d, rest)),
                             atol=0.05)


def test_missing_names_raise():
  m = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
  d = mujoco.MjData(m)
  with pytest.raises(ValueError, match="no sensor named 'wrist_force'"):
    sensors.applied_force(m, d, np.zeros(3))
  m2, d2 = _scene()
  with pytest.raises(ValueError, match="rest must be"):
    sensors.applied_force(m2, d2, np.zeros(6))
