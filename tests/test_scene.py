"""The Stretch 3 model and the shared scene: loads in MJX, names, cheap collisions, camera view,
and contact forces that grow with how far a target is pushed into a surface (C MuJoCo, fast)."""
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import scene
from envs import stretch_constants as sc
from envs import tasks


@pytest.fixture(scope="module")
def mj_model():
  return scene.load_mj_model()


def test_robot_file_loads_alone_with_contract_names():
  robot = mujoco.MjModel.from_xml_path(str(sc.ROBOT_XML))
  for j in sc.BASE_POSE_JOINTS + sc.ARM_JOINTS + sc.FINGER_JOINTS:
    assert robot.joint(j).id >= 0
  assert [robot.actuator(i).name for i in range(robot.nu)] == list(sc.ACTUATORS)
  for s in sc.FINGERTIP_SITES + sc.PAD_TOUCH_SITES + (sc.WRIST_FT_SITE,):
    assert robot.site(s).id >= 0
  for name in (sc.SENSOR_WRIST_FORCE, sc.SENSOR_WRIST_TORQUE) + sc.SENSOR_PAD_TOUCH:
    assert robot.sensor(name).id >= 0
  assert robot.camera(sc.CAMERA).id >= 0


def test_scene_compiles_in_mjx_with_few_pairs(mj_model):
  mjx.put_model(mj_model)  # raises on unsupported geom pairs, sensors or options
  index = scene.scene_index(mj_model)
  assert len(index.distractor_body) == len(sc.OBJECTS) and len(index.fixture_mocap) == 4
  # One free body, the task's object: the robot's 11 dofs, its 6 and the two fixture joints.
  free = mj_model.jnt_type == mujoco.mjtJoint.mjJNT_FREE
  assert free.sum() == 1 and mj_model.jnt_bodyid[free][0] == index.object_body
  assert mj_model.nv == 19
  assert mj_model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
  from mujoco.mjx._src import collision_driver
  pairs = list(collision_driver.geom_pairs(mj_model))
  assert len(pairs) <= 40, len(pairs)
  pads = {mj_model.geom("left_pad").id, mj_model.geom("right_pad").id}
  objects = set(index.object_geoms) | set(index.distractor_geom)
  for g1, g2, _ in pairs:  # every pair involves a finger pad or an object, never the robot body
    assert {g1, g2} & (pads | objects), (mj_model.geom(g1).name, mj_model.geom(g2).name)
  for g in range(mj_model.ngeom):
    if mj_model.geom_contype[g] or mj_model.geom_conaffinity[g]:
      assert mj_model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CYLINDER


def test_bad_physics_options_raise():
  with pytest.raises(ValueError, match="timestep"):
    scene.load_mj_model(timestep=0.0)
  with pytest.raises(ValueError, match="solver_iterations"):
    scene.load_mj_model(solver_iterations=0)
  for bad in (-1, 51, 2.5):
    with pytest.raises(ValueError, match="ls_iterations"):
      scene.load_mj_model(ls_iterations=bad)
  assert scene.load_mj_model(solver_iterations=4).opt.ls_iterations == 4
  assert scene.load_mj_model(solver_iterations=4, ls_iterations=2).opt.ls_iterations == 2
  for bad in (0, -2, 2.5):
    for name in ("max_geom_pairs", "max_contact_points"):
      with pytest.raises(ValueError, match=name):
        scene.load_mj_model(**{name: bad})


def test_broad_phase_cuts_only_the_box_box_contacts(mj_model):
  # 26 box-box pairs (4 contacts each: the pads against the object's two boxes, the five boxed
  # distractors, four fixture boxes and the palm; the palm against the object's boxes), 5
  # sphere-box (1), 5 with the table plane (4 or 1; the plane is never culled): 126 contacts, of
  # which a cap of 8 box-box pairs keeps 54.
  assert scene.collision_pairs(mj_model) == 36 and scene.contact_slots(mj_model) == 126
  capped = scene.load_mj_model(max_geom_pairs=8)
  assert scene.collision_pairs(capped) == 36 and scene.contact_slots(capped) == 126 - 18 * 4
  assert scene.contact_slots(scene.load_mj_model(max_geom_pairs=1)) == 126 - 25 * 4 - 4
  # Every contact has condim 3, so max_contact_points caps the whole list.
  both = scene.load_mj_model(max_geom_pairs=8, max_contact_points=40)
  assert scene.contact_slots(both) == 40
  assert scene.contact_slots(scene.load_mj_model(max_contact_points=200)) == 126


def _home(mj_model, lift=0.7, pitch=-0.3, aperture=0.08):
  data = mujoco.MjData(mj_model)
  index = scene.scene_index(mj_model)
  for name, value in (("lift", lift), ("wrist_pitch", pitch), ("left_finger", aperture / 2),
                      ("right_finger", aperture / 2)):
    data.qpos[index.qpos[name]] = value
  data.ctrl[index.actuator["lift"]] = lift
  data.ctrl[index.actuator["wrist_pitch"]] = pitch
  data.ctrl[index.actuator["gripper"]] = aperture
  mujoco.mj_forward(mj_model, data)
  return data, index


def test_fingertips_in_wrist_camera_view(mj_model):
  data, index = _home(mj_model)
  cam = index.camera
  rot = data.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])  # optical frame
  fx, fy, cx, cy = sc.D405_INTRINSICS_640x480
  for site in sc.FINGERTIP_SITES:
    p = (data.site_xpos[index.site[site]] - data.cam_xpos[cam]) @ rot
    u, v = fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy
    assert 0.1 < p[2] < 0.3 and 0 < u < 640 and 240 < v < 480, (site, p, u, v)
  left = (data.site_xpos[index.site["left_fingertip"]] - data.cam_xpos[cam]) @ rot
  assert left[0] < 0  # the left finger is on the image's left


def _press_pads_on_table(mj_model, depth_below_contact):
  """Lowers the lift target `depth` past first contact of the pads with the table plane."""
  data, index = _home(mj_model, lift=0.9, pitch=-0.9, aperture=0.0)
  tips = [data.site_xpos[index.site[s]][2] for s in sc.FINGERTIP_SITES]
  gap = min(tips) - 0.012 * np.cos(0.9) - sc.TABLE_HEIGHT  # pad bottom above the table
  target = 0.9 - gap - depth_below_contact
  for _ in range(300):
    data.ctrl[index.actuator["lift"]] = target
    mujoco.mj_step(mj_model, data)
  force = data.sensordata[index.sensor_adr["wrist_force"]:][:3]
  return np.linalg.norm(force)


def test_contact_force_grows_with_target_penetration(mj_model):
  rest = _press_pads_on_table(mj_model, -0.05)   # well above the table
  shallow = _press_pads_on_table(mj_model, 0.004) - rest
  deep = _press_pads_on_table(mj_model, 0.012) - rest
  assert 0.5 < shallow < deep, (rest, shallow, deep)
  assert deep > 4.0  # a few newtons, as the thin-object grasps need


def test_task_table_and_keyword_rule():
  assert tasks.NUM_TASKS == 10 and len(set(tasks.TASK_NAMES)) == 10
  for t in tasks.TASKS:
    assert 2 <= len(t.primitives) <= tasks.MAX_PRIMITIVES and t.primitives[0] == "approach"
  assert tasks.TASKS[tasks.task_id("open the drawer")].primitives == (
      "approach", "grasp", "pull", "ungrasp")
  assert tasks.TASKS[tasks.task_id("turn_off_switch")].primitives == ("approach", "push")
  with pytest.raises(ValueError, match="unknown task 'fly'"):
    tasks.task_id("fly")
  with pytest.raises(ValueError, match="unknown split"):
    tasks.split_id("validation")
  with pytest.raises(ValueError, match="no primitive keyword"):
    tasks.primitives_for_prompt("juggle the apple")


def test_task_sampler_rejects_fixtures_with_another_yaw():
  # MJX places a mocap fixture's children from the model's body pose, so the scene's fixture yaw
  # and the sampler's mocap_quat must be the same constant.
  model = scene.load_mj_model()
  index = scene.scene_index(model)
  tasks.TaskSampler(model, index)  # the shipped scene agrees with FIXTURE_YAW
  model.body_quat[index.fixture_body[0]] = (1.0, 0.0, 0.0, 0.0)
  with pytest.raises(ValueError, match="FIXTURE_YAW"):
    tasks.TaskSampler(model, index)
