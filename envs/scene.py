"""The one MuJoCo model shared by all ten tasks, and the static indices into it.

Every task uses the same model (robot, table, the task's object, a static copy of each of the six
object classes, four fixtures); what differs per env is data: poses, mocap poses of the copies and
fixtures, and per-instance overrides of a few model fields (geom sizes, colours, masses and the
object's class). So a batch can mix tasks under one `jax.vmap`.
"""
import dataclasses
from typing import Dict, Tuple

import mujoco
import numpy as np

from envs import stretch_constants as sc


def load_mj_model(timestep: float = 0.005, solver_iterations: int = 6,
                  max_geom_pairs: int = -1, max_contact_points: int = -1,
                  ls_iterations: int = 0) -> mujoco.MjModel:
  """Loads envs/assets/scene.xml with the given physics step, solver iterations and MJX contact
  caps: `max_geom_pairs` nearest candidate pairs per collision function (broad phase) and
  `max_contact_points` most penetrating contacts kept for the solver; -1: no cap.

  `ls_iterations` (0: as many as `solver_iterations`) bounds each solver iteration's line search.
  Batched, MJX runs all of them whatever converges: its line search is a fixed-length scan whose
  early exit becomes a select under `vmap`, so a step costs iterations x ls_iterations searches.
  """
  if timestep <= 0.0 or not np.isfinite(timestep):
    raise ValueError(f"timestep must be a positive number of seconds, got {timestep!r}")
  if not 1 <= solver_iterations <= 50:
    raise ValueError(f"solver_iterations must be in [1, 50], got {solver_iterations!r}")
  if not isinstance(ls_iterations, (int, np.integer)) or not 0 <= ls_iterations <= 50:
    raise ValueError(f"ls_iterations must be an int in [0, 50] (0: solver_iterations), got "
                     f"{ls_iterations!r}")
  caps = {"max_geom_pairs": max_geom_pairs, "max_contact_points": max_contact_points}
  for name, value in caps.items():
    check_contact_cap(name, value)
  model = mujoco.MjModel.from_xml_path(str(sc.SCENE_XML))
  model.opt.timestep = timestep
  model.opt.iterations = solver_iterations
  model.opt.ls_iterations = ls_iterations or solver_iterations
  for name, value in caps.items():
    model.numeric_data[_id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)] = value
  return model


def check_contact_cap(name: str, value) -> None:
  """An MJX contact cap (`max_geom_pairs`, `max_contact_points`): -1 (no cap) or a positive int."""
  if not isinstance(value, (int, np.integer)) or not (value == -1 or value >= 1):
    raise ValueError(f"{name} must be -1 (no cap) or an int >= 1, got {value!r}")


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
  index = mujoco.mj_name2id(model, kind, name)
  if index < 0:
    raise KeyError(f"{kind.name[5:].lower()} {name!r} is not in model {model.names[:16]!r}")
  return index


@dataclasses.dataclass(frozen=True)
class SceneIndex:
  """Static addresses into the model (plain ints and tuples, so jit treats them as constants)."""
  qpos: Dict[str, int]              # joint name -> first qpos address
  dof: Dict[str, int]               # joint name -> first dof address
  actuator: Dict[str, int]          # actuator name -> id
  object_body: int                  # the task's object, the one free body (sc.OBJECT_BODY)
  object_qpos: int                  # its freejoint's qpos address (7 values: pos, quat)
  object_dof: int                   # its freejoint's dof address (6 values)
  object_geoms: Tuple[int, ...]     # every geom of the object body
  slot_geom: Tuple[int, ...]        # per class (sc.OBJECTS): the object's geom for its main geom
  slot_visual_geoms: Tuple[Tuple[int, ...], ...]  # per class: the object's geoms drawn with it
  distractor_body: Tuple[int, ...]  # per class: its static copy (a mocap body)
  distractor_mocap: Tuple[int, ...]  # per class: the copy's mocap index
  distractor_geom: Tuple[int, ...]  # per class: the copy's main geom (the class's nominal shape)
  distractor_visual_geoms: Tuple[Tuple[int, ...], ...]  # per class: the copy's drawn geoms
  fixture_body: Tuple[int, ...]     # in sc.FIXTURES order
  fixture_mocap: Tuple[int, ...]    # mocap index of each fixture
  site: Dict[str, int]
  sensor_adr: Dict[str, int]        # sensor name -> sensordata address
  camera: int
  palm_geom: int
  gripper_tendon: int


def scene_index(model: mujoco.MjModel) -> SceneIndex:
  """Collects the ids that env, camera and sensors code needs, failing loudly on a missing name."""
  obj = mujoco.mjtObj
  joints = sc.BASE_POSE_JOINTS + sc.ARM_JOINTS + sc.FINGER_JOINTS + (sc.SWITCH_JOINT,
                                                                    sc.DRAWER_JOINT)
  joint_ids = {name: _id(model, obj.mjOBJ_JOINT, name) for name in joints}
  object_joint = _id(model, obj.mjOBJ_JOINT, sc.OBJECT_JOINT)
  object_body = _id(model, obj.mjOBJ_BODY, sc.OBJECT_BODY)
  distractor_body = tuple(_id(model, obj.mjOBJ_BODY, n) for n in sc.OBJECTS)
  geom = lambda name: _id(model, obj.mjOBJ_GEOM, name)
  fixture_body = tuple(_id(model, obj.mjOBJ_BODY, name) for name in sc.FIXTURES)
  sites = sc.FINGERTIP_SITES + sc.PAD_TOUCH_SITES + (sc.WRIST_FT_SITE, sc.GRASP_CENTER_SITE)
  sensors = (sc.SENSOR_WRIST_FORCE, sc.SENSOR_WRIST_TORQUE, sc.SENSOR_PALM_TOUCH,
             *sc.SENSOR_PAD_TOUCH)
  return SceneIndex(
      qpos={n: int(model.jnt_qposadr[j]) for n, j in joint_ids.items()},
      dof={n: int(model.jnt_dofadr[j]) for n, j in joint_ids.items()},
      actuator={n: _id(model, obj.mjOBJ_ACTUATOR, n) for n in sc.ACTUATORS},
      object_body=object_body,
      object_qpos=int(model.jnt_qposadr[object_joint]),
      object_dof=int(model.jnt_dofadr[object_joint]),
      object_geoms=tuple(int(g) for g in np.flatnonzero(model.geom_bodyid == object_body)),
      slot_geom=tuple(geom(sc.OBJECT_SLOT_GEOM[n]) for n in sc.OBJECTS),
      slot_visual_geoms=tuple(tuple(geom(g) for g in sc.OBJECT_SLOT_VISUAL.get(n, ()))
                              for n in sc.OBJECTS),
      distractor_body=distractor_body,
      distractor_mocap=tuple(int(model.body_mocapid[b]) for b in distractor_body),
      distractor_geom=tuple(geom(n) for n in sc.OBJECTS),
      distractor_visual_geoms=tuple(tuple(geom(g) for g in sc.OBJECT_VISUAL_GEOMS.get(n, ()))
                                    for n in sc.OBJECTS),
      fixture_body=fixture_body,
      fixture_mocap=tuple(int(model.body_mocapid[b]) for b in fixture_body),
      site={n: _id(model, obj.mjOBJ_SITE, n) for n in sites},
      sensor_adr={n: int(model.sensor_adr[_id(model, obj.mjOBJ_SENSOR, n)]) for n in sensors},
      camera=_id(model, obj.mjOBJ_CAMERA, sc.CAMERA),
      palm_geom=_id(model, obj.mjOBJ_GEOM, sc.PALM_GEOM),
      gripper_tendon=_id(model, obj.mjOBJ_TENDON, sc.GRIPPER_TENDON),
  )


def collision_pairs(model: mujoco.MjModel) -> int:
  """Number of candidate geom pairs of the model (before MJX's broad phase)."""
  from mujoco.mjx._src import collision_driver  # pylint: disable=g-import-not-at-top
  return sum(1 for _ in collision_driver.geom_pairs(model))


def contact_slots(model: mujoco.MjModel) -> int:
  """Contacts MJX passes to the solver every step, after both caps (its cost grows with this)."""
  from mujoco.mjx._src import collision_driver  # pylint: disable=g-import-not-at-top
  return len(collision_driver.make_condim(model))
