"""The ten ForceSight tasks (REFERENCE §6): prompts, primitives, instances and success checks.

A task is data (`TaskParams`), not code: `TaskSampler.sample_task` is one jit/vmap-able function
for every task id, so a batch mixes tasks. Object instances (size, colour, mass) come from per-class
tables split into seen (training) and unseen (held-out) variants and act as overrides of model
fields that the env applies with `mjx.Model.replace` at every step.
"""
import dataclasses
from typing import Tuple

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import scene
from envs import stretch_constants as sc

PICK, PLACE, PUSH, PULL = 0, 1, 2, 3
MAX_PRIMITIVES = 4  # the timestep head's classes
SPLITS = ("seen", "unseen")
# Objects with a smaller half height are thin (keys, paperclip): picked by pressing the pads on
# the table and sliding them under the edges.
THIN_HALF_HEIGHT = 0.006
# Every fixture's yaw in the world, the same in the model (scene.xml) and in mocap_quat.
FIXTURE_YAW = np.pi


@dataclasses.dataclass(frozen=True)
class Task:
  name: str
  prompt: str
  kind: int                  # PICK, PLACE, PUSH or PULL
  target: str                # object (pick), fixture (place/push/pull)
  primitives: Tuple[str, ...]


def primitives_for_prompt(prompt: str) -> Tuple[str, ...]:
  """The original's keyword rule from a task prompt to its primitive sequence."""
  words = prompt.lower()
  if any(k in words for k in ("pick", "grab", "take")):
    return ("approach", "grasp", "lift")
  if any(k in words for k in ("place", "put", "drop")):
    return ("approach", "ungrasp")
  if any(k in words for k in ("switch", "push", "flip", "close")):
    return ("approach", "push")
  if any(k in words for k in ("open", "pull")):
    return ("approach", "grasp", "pull", "ungrasp")
  raise ValueError(f"no primitive keyword (pick/place/switch/open...) in prompt {prompt!r}")


def _task(name, prompt, kind, target):
  return Task(name, prompt, kind, target, primitives_for_prompt(prompt))


TASKS = (
    _task("pick_apple", "pick up the apple", PICK, "apple"),
    _task("pick_medicine_bottle", "pick up the medicine bottle", PICK, "medicine_bottle"),
    _task("pick_keys", "pick up the keys", PICK, "keys"),
    _task("pick_paperclip", "pick up the paperclip", PICK, "paperclip"),
    _task("pick_hand_sanitizer", "pick up the hand sanitizer", PICK, "hand_sanitizer"),
    _task("pick_cup", "pick up the cup", PICK, "cup"),
    _task("place_in_trash", "place object in the trash", PLACE, "trash_can"),
    _task("place_in_hand", "place object in the hand", PLACE, "human_hand"),
    _task("turn_off_switch", "turn off the light switch", PUSH, "switch_panel"),
    _task("open_drawer", "open the drawer", PULL, "drawer_cabinet"),
)
TASK_NAMES = tuple(t.name for t in TASKS)
NUM_TASKS = len(TASKS)


def task_id(name: str) -> int:
  """Index of a task by name (or by prompt)."""
  for i, t in enumerate(TASKS):
    if name in (t.name, t.prompt):
      return i
  raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}")


def split_id(name: str) -> int:
  if name not in SPLITS:
    raise ValueError(f"unknown split {name!r}; expected one of {SPLITS}")
  return SPLITS.index(name)


# Instances per object class: (size scale x, y, z), rgb, mass factor. First 3 seen, last 2 unseen.
_SEEN = 3
_VARIANTS = {
    "apple": [((1.0,) * 3, (0.80, 0.10, 0.10), 1.0), ((0.9,) * 3, (0.55, 0.75, 0.15), 0.8),
              ((1.1,) * 3, (0.70, 0.20, 0.15), 1.3), ((0.95,) * 3, (0.90, 0.75, 0.20), 0.9),
              ((1.05,) * 3, (0.45, 0.05, 0.10), 1.15)],
    "medicine_bottle": [((1, 1, 1), (0.85, 0.50, 0.10), 1.0), ((0.9, 0.9, 1.2), (0.95, 0.95, 0.9), 1.1),
                        ((1.1, 1.1, 0.9), (0.35, 0.55, 0.85), 1.0),
                        ((0.85, 0.85, 1.0), (0.60, 0.35, 0.15), 0.8),
                        ((1.15, 1.15, 1.1), (0.90, 0.85, 0.30), 1.4)],
    "keys": [((1, 1, 1), (0.75, 0.72, 0.50), 1.0), ((1.2, 1, 1), (0.70, 0.70, 0.72), 1.2),
             ((0.9, 1.1, 1), (0.80, 0.60, 0.30), 0.9), ((1.1, 0.9, 1.3), (0.55, 0.55, 0.6), 1.1),
             ((0.85, 1, 1), (0.85, 0.80, 0.60), 0.8)],
    "paperclip": [((1, 1, 1), (0.75, 0.75, 0.80), 1.0), ((1.2, 1, 1), (0.85, 0.20, 0.20), 1.2),
                  ((0.9, 1, 1), (0.20, 0.40, 0.85), 0.9), ((1.1, 1.2, 1), (0.20, 0.70, 0.30), 1.1),
                  ((1.3, 1, 1), (0.90, 0.90, 0.30), 1.3)],
    "hand_sanitizer": [((1, 1, 1), (0.30, 0.60, 0.90), 1.0), ((0.9, 1, 1.1), (0.90, 0.90, 0.95), 1.0),
                       ((1.1, 1.1, 0.9), (0.35, 0.80, 0.50), 1.1),
                       ((0.8, 0.9, 1.2), (0.85, 0.40, 0.60), 0.9),
                       ((1.15, 1.0, 1.0), (0.95, 0.70, 0.25), 1.2)],
    "cup": [((1, 1, 1), (0.90, 0.90, 0.85), 1.0), ((0.9, 0.9, 1.1), (0.20, 0.35, 0.75), 0.9),
            ((1.1, 1.1, 0.9), (0.85, 0.30, 0.25), 1.1), ((0.85, 0.85, 1.2), (0.30, 0.65, 0.35), 0.9),
            ((1.15, 1.15, 1.0), (0.95, 0.80, 0.30), 1.2)],
}


@struct.dataclass
class TaskParams:
  """Everything task-specific about one env, as arrays (vmappable)."""
  task_id: jax.Array         # () int32
  split_id: jax.Array        # () int32
  kind: jax.Array            # () int32, PICK/PLACE/PUSH/PULL
  target_object: jax.Array   # () int32 class (sc.OBJECTS) of the picked or held object, -1 if none
  target_fixture: jax.Array  # () int32 index into sc.FIXTURES, -1 if none
  target_point: jax.Array    # (3,) world point to act on at reset (object centre, handle...)
  object_start: jax.Array    # (3,) world position of the task's object after placement
  geom_size: jax.Array       # (ngeom, 3) instance overrides of the model
  geom_rgba: jax.Array       # (ngeom, 4)
  body_mass: jax.Array       # (nbody,)
  body_inertia: jax.Array    # (nbody, 3)
  dof_armature: jax.Array    # (nv,) the object's class's joint properties on its six dofs
  dof_damping: jax.Array     # (nv,)
  body_invweight0: jax.Array  # (nbody, 2) the object's inverse mass and inertia (contact softness)
  body_subtreemass: jax.Array  # (nbody,) subtree masses of these body masses
  # Fixture positions as model body positions: MJX's kinematics places a mocap body from
  # mocap_pos but its children (the drawer, the switch rocker) from the model's body_pos, so both
  # must agree. Their orientation is the model's FIXTURE_YAW for every env (see sample_task).
  body_pos: jax.Array        # (nbody, 3)


# The model fields that a TaskParams overrides per env (apply_instance), on every engine.
INSTANCE_FIELDS = ("geom_size", "geom_rgba", "body_mass", "body_inertia", "body_pos",
                   "dof_armature", "dof_damping", "body_invweight0", "body_subtreemass")


def free_body_invweight(mass, inertia, armature):
  """MuJoCo's `body_invweight0` (mean inverse mass, mean inverse rotational inertia) of a free body
  with its centre of mass at its origin, diagonal `inertia` and `armature` on all six dofs.
  The constraint solver scales each contact's softness by it, so it follows the instance."""
  return jp.stack([1.0 / (mass + armature), jp.mean(1.0 / (inertia + armature))])


def subtree_mass(body_mass, parent_id) -> jax.Array:
  """MuJoCo's `body_subtreemass` for these body masses. MuJoCo C and Warp divide each subtree's
  centre of mass by the compiled one (MJX-JAX sums body_mass itself): left at the model's value,
  an instance's object of another mass had its dynamics wrong there, and boxes pinched between
  the pads spun up and diverged on C and Warp only."""
  mass = body_mass
  for b in range(len(parent_id) - 1, 0, -1):  # MuJoCo numbers a body after its parent
    mass = mass.at[parent_id[b]].add(mass[b])
  return mass


def _class_inertia(mj_model: mujoco.MjModel, index: scene.SceneIndex):
  """(mass (n,), diagonal inertia (n, 3) in the body frame) of each object class's nominal shape,
  from its static copy's compiled inertia (MuJoCo stores it in the principal frame `iquat`)."""
  mass, inertia = [], []
  for b in index.distractor_body:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, mj_model.body_iquat[b])
    rot = rot.reshape(3, 3)
    full = rot @ np.diag(mj_model.body_inertia[b]) @ rot.T
    if not np.allclose(full, np.diag(np.diag(full)), atol=1e-9):
      raise ValueError(f"object class body {b}'s inertia is not axis-aligned: {full.tolist()}")
    mass.append(mj_model.body_mass[b])
    inertia.append(np.diag(full))
  return np.asarray(mass, np.float32), np.asarray(inertia, np.float32)


def apply_instance(model: mjx.Model, params: TaskParams,
                   geom_bounds: "GeomBounds | None" = None) -> mjx.Model:
  """The model with this env's object instances; with `geom_bounds`, also their bounding spheres
  and boxes (MuJoCo Warp's broad phase culls pairs by them, so a stale bound hides a contact)."""
  model = model.replace(**{name: getattr(params, name) for name in INSTANCE_FIELDS})
  if geom_bounds is None:
    return model
  rbound, half = geom_bounds(params.geom_size)
  aabb = model.geom_aabb.reshape(-1, 2, 3)  # centre, half-size (MJX-JAX keeps them as one row)
  aabb = aabb.at[:, 1].set(jp.where(geom_bounds.primitive[:, None], half, aabb[:, 1]))
  return model.replace(
      geom_rbound=jp.where(geom_bounds.primitive, rbound, model.geom_rbound),
      geom_aabb=aabb.reshape(model.geom_aabb.shape))


class GeomBounds:
  """Bounding-sphere radius and box half-size of each primitive geom from its size, by MuJoCo's
  formulas (checked against the compiled model's own bounds); other geoms keep the model's."""

  def __init__(self, mj_model: mujoco.MjModel):
    kind = np.asarray(mj_model.geom_type)
    g = mujoco.mjtGeom
    self._sphere, self._box = kind == g.mjGEOM_SPHERE, kind == g.mjGEOM_BOX
    self._capsule, self._cylinder = kind == g.mjGEOM_CAPSULE, kind == g.mjGEOM_CYLINDER
    self._ellipsoid = kind == g.mjGEOM_ELLIPSOID
    self.primitive = (self._sphere | self._box | self._capsule | self._cylinder
                      | self._ellipsoid)
    rbound, half = (np.asarray(x) for x in self(jp.asarray(mj_model.geom_size, jp.float32)))
    p = self.primitive
    if not (np.allclose(rbound[p], mj_model.geom_rbound[p], rtol=1e-5, atol=1e-7)
            and np.allclose(half[p], mj_model.geom_aabb[p, 3:], rtol=1e-5, atol=1e-7)
            and np.allclose(mj_model.geom_aabb[p, :3], 0.0)):
      raise ValueError("GeomBounds' formulas do not reproduce this model's geom bounds")

  def __call__(self, size: jax.Array):
    r, h = size[:, 0], size[:, 1]
    rbound = jp.select(
        [self._sphere, self._capsule, self._cylinder, self._ellipsoid],
        [r, r + h, jp.sqrt(r * r + h * h), jp.max(size, axis=1)], jp.linalg.norm(size, axis=1))
    radial = jp.stack([r, r], axis=1)
    half = jp.select(
        [self._sphere[:, None], self._capsule[:, None], self._cylinder[:, None]],
        [jp.stack([r, r, r], 1), jp.concatenate([radial, (r + h)[:, None]], 1),
         jp.concatenate([radial, h[:, None]], 1)], size)
    return rbound, half


def _yaw_quat(yaw):
  return jp.stack([jp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jp.sin(yaw / 2)])


def _rot2(yaw, xy):
  c, s = jp.cos(yaw), jp.sin(yaw)
  return jp.stack([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])


# Where each fixture is acted on, in its local frame (origin on the table, +y towards the robot).
_FIXTURE_ACTION_POINT = np.array([
    [0.0, 0.0, sc.TRASH_CAN_HEIGHT],   # trash can: above the opening's centre
    [0.0, 0.0, 0.012],                 # human hand: palm surface (hand origin is the palm centre)
    [0.0, 0.018, 0.215],               # switch: upper half of the rocker
    [0.0, 0.192, 0.09],                # drawer: the handle
], np.float32)
# Per task kind: ranges of (approach distance ahead of the grasp centre, gripper height above the
# action point, wrist pitch). Top-down-ish for the table, level for the switch and the drawer.
_APPROACH = {PICK: ((0.10, 0.30), (0.08, 0.20), (-0.55, -0.30)),
             PLACE: ((0.10, 0.28), (0.06, 0.16), (-0.45, -0.25)),
             PUSH: ((0.10, 0.25), (-0.01, 0.04), (-0.15, 0.0)),
             PULL: ((0.10, 0.25), (-0.01, 0.04), (-0.15, 0.0))}


class TaskSampler:
  """Samples task parameters and the initial scene for any task id (pure, jit/vmap-able)."""

  def __init__(self, mj_model: mujoco.MjModel, index: scene.SceneIndex):
    self.index = index
    self._mj_model = mj_model
    n = len(sc.OBJECTS)
    self._kind = np.array([t.kind for t in TASKS], np.int32)
    self._target_object = np.array([sc.OBJECTS.index(t.target) if t.kind == PICK else -1
                                    for t in TASKS], np.int32)
    self._target_fixture = np.array([sc.FIXTURES.index(t.target) if t.kind != PICK else -1
                                     for t in TASKS], np.int32)
    self._scale = np.array([[v[0] for v in _VARIANTS[o]] for o in sc.OBJECTS], np.float32)
    self._rgb = np.array([[v[1] for v in _VARIANTS[o]] for o in sc.OBJECTS], np.float32)
    self._mass = np.array([[v[2] for v in _VARIANTS[o]] for o in sc.OBJECTS], np.float32)
    self._num_variants = self._scale.shape[1]
    geom = np.array(index.distractor_geom)  # each class's nominal shape
    self._half_height = np.array(
        [mj_model.geom_size[g, 0] if mj_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
         else mj_model.geom_size[g, 2] for g in geom], np.float32)
    self._half_width = mj_model.geom_size[geom, 0].astype(np.float32)
    self._class_mass, self._class_inertia = _class_inertia(mj_model, index)
    self._class_armature = np.array([sc.OBJECT_ARMATURE.get(o, 0.0) for o in sc.OBJECTS],
                                    np.float32)
    self._class_damping = np.array([sc.OBJECT_DAMPING.get(o, 0.0) for o in sc.OBJECTS],
                                   np.float32)
    for g, slot in zip(geom, index.slot_geom):
      if mj_model.geom_type[g] != mj_model.geom_type[slot]:
        raise ValueError(f"the object's geom {slot} for class geom {g} has another type")
    self._parked_object = np.asarray(mj_model.qpos0, np.float32)[
        index.object_qpos:index.object_qpos + 3]
    # Every mocap body's parked pose, in mocap order (distractors and fixtures).
    mocap_body = np.argsort(np.where(mj_model.body_mocapid >= 0, mj_model.body_mocapid,
                                     mj_model.nbody + 1))[:mj_model.nmocap]
    self._parked_mocap = np.asarray(mj_model.body_pos[mocap_body], np.float32)
    fixture_quat = mj_model.body_quat[np.array(index.fixture_body)]
    if not np.allclose(fixture_quat, _yaw_quat(np.float32(FIXTURE_YAW)), atol=1e-6):
      raise ValueError(f"the scene's fixture bodies must have yaw FIXTURE_YAW={FIXTURE_YAW:.4f} "
                       f"(quat 0 0 0 1), got quats {fixture_quat.tolist()}")
    assert self._scale.shape == (n, 5, 3)
    # Grasp centre and camera in the base frame at lift 0 depend only on pitch (yaw, roll = 0):
    # tabulate them once so sampling needs no kinematics pass.
    self._pitch_grid = np.linspace(-1.0, 0.3, 27).astype(np.float32)
    self._grasp_at_pitch = np.stack([self._grasp_center(p) for p in self._pitch_grid])

  def _grasp_center(self, pitch: float) -> np.ndarray:
    data = mujoco.MjData(self._mj_model)
    data.qpos[:] = self._mj_model.qpos0
    data.qpos[self.index.qpos["wrist_pitch"]] = pitch
    mujoco.mj_kinematics(self._mj_model, data)
    return data.site_xpos[self.index.site[sc.GRASP_CENTER_SITE]].astype(np.float32)

  def _instance(self, rng, split):
    lo = jp.where(split == 0, 0, _SEEN)
    hi = jp.where(split == 0, _SEEN, self._num_variants)
    variant = jax.random.randint(rng, (len(sc.OBJECTS),), lo, hi)
    rows = jp.arange(len(sc.OBJECTS))
    return (jp.asarray(self._scale)[rows, variant], jp.asarray(self._rgb)[rows, variant],
            jp.asarray(self._mass)[rows, variant])

  def sample_task(self, rng: jax.Array, task: jax.Array, split: jax.Array):
    """Returns (TaskParams, qpos, ctrl, mocap_pos, mocap_quat) for one env.

    The target sits 0.1-0.3 m ahead of the gripper and below it, so it starts in the wrist
    camera's view; other objects are scattered around it as distractors or parked far away.
    """
    m, idx = self._mj_model, self.index
    fixture_body, fixture_mocap = np.array(idx.fixture_body), np.array(idx.fixture_mocap)
    task = jp.asarray(task, jp.int32)
    split = jp.asarray(split, jp.int32)
    keys = jax.random.split(rng, 8)
    kind = jp.asarray(self._kind)[task]
    target_object = jp.asarray(self._target_object)[task]
    target_fixture = jp.asarray(self._target_fixture)[task]
    held = jax.random.randint(keys[0], (), 0, len(sc.OBJECTS))
    target_object = jp.where(kind == PLACE, held, target_object)
    # Fixture tasks park an object of class 0 (its shape does not matter far away).
    object_class = jp.maximum(target_object, 0)

    # Instances: object sizes, colours, masses.
    scale, rgb, mass = self._instance(keys[1], split)
    geom_size = jp.asarray(m.geom_size, jp.float32)
    geom_rgba = jp.asarray(m.geom_rgba, jp.float32)
    body_mass = jp.asarray(m.body_mass, jp.float32)
    body_inertia = jp.asarray(m.body_inertia, jp.float32)
    for i, g in enumerate(idx.distractor_geom):  # each class's instance, on its static copy
      is_sphere = m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
      geom_size = geom_size.at[g].multiply(scale[i, 0] if is_sphere else scale[i])
      geom_rgba = geom_rgba.at[g, :3].set(rgb[i])
      for v in idx.distractor_visual_geoms[i]:  # cylinders: (radius, half height)
        geom_size = geom_size.at[v].multiply(jp.stack([scale[i, 0], scale[i, 2], 1.0]))
        geom_rgba = geom_rgba.at[v, :3].set(rgb[i])
    # The task's object takes its class's instance; its other geoms shrink out of the way.
    for g in idx.object_geoms:
      geom_size = geom_size.at[g].set(jp.full(3, sc.UNUSED_GEOM_HALF_SIZE, jp.float32))
    for i in range(len(sc.OBJECTS)):
      chosen = object_class == i
      pairs = zip((idx.slot_geom[i],) + idx.slot_visual_geoms[i],
                  (idx.distractor_geom[i],) + idx.distractor_visual_geoms[i])
      for slot, copy in pairs:
        geom_size = geom_size.at[slot].set(jp.where(chosen, geom_size[copy], geom_size[slot]))
        geom_rgba = geom_rgba.at[slot].set(jp.where(chosen, geom_rgba[copy], geom_rgba[slot]))
    body_mass = body_mass.at[idx.object_body].set(
        jp.asarray(self._class_mass)[object_class] * mass[object_class])
    body_inertia = body_inertia.at[idx.object_body].set(
        jp.asarray(self._class_inertia)[object_class] * mass[object_class]
        * jp.mean(scale[object_class]) ** 2)
    dofs = np.arange(idx.object_dof, idx.object_dof + 6)
    armature = jp.asarray(self._class_armature)[object_class]
    dof_armature = jp.asarray(m.dof_armature, jp.float32).at[dofs].set(armature)
    dof_damping = jp.asarray(m.dof_damping, jp.float32).at[dofs].set(
        jp.asarray(self._class_damping)[object_class])
    body_invweight0 = jp.asarray(m.body_invweight0, jp.float32).at[idx.object_body].set(
        free_body_invweight(body_mass[idx.object_body], body_inertia[idx.object_body], armature))
    half_height = jp.asarray(self._half_height) * scale[:, 2]
    half_width = jp.asarray(self._half_width) * scale[:, 0]

    # Robot arm pose and the approach geometry, per task kind.
    def pick_range(ranges, key):
      lo = jp.asarray([r[0] for r in ranges], jp.float32)[kind]
      hi = jp.asarray([r[1] for r in ranges], jp.float32)[kind]
      return jax.random.uniform(key, (), minval=lo, maxval=hi)
    approach = [_APPROACH[k] for k in (PICK, PLACE, PUSH, PULL)]
    u = jax.random.split(keys[2], 6)
    ahead = pick_range([a[0] for a in approach], u[0])
    above = pick_range([a[1] for a in approach], u[1])
    pitch = pick_range([a[2] for a in approach], u[2])
    # The arm must be able to extend to the target: arm + ahead stays 6 cm inside its 0.52 m
    # range (beyond it the target is out of reach and the approach stalls at the stop).
    arm = jax.random.uniform(u[3], (), minval=0.05, maxval=jp.minimum(0.3, 0.46 - ahead))
    lateral = jax.random.uniform(u[4], (), minval=-0.05, maxval=0.05)
    # Heading: +-0.35 rad for picks; for fixture tasks +-0.15 rad about the fixture's fixed
    # FIXTURE_YAW, the fixture's yaw relative to the robot (a per-env fixture body_quat would
    # triple the cost of every MJX step).
    spread = jp.where(kind == PICK, 0.35, 0.15)
    yaw = FIXTURE_YAW + spread * jax.random.uniform(u[5], (), minval=-1.0, maxval=1.0)
    grasp0 = jp.stack([jp.interp(pitch, jp.asarray(self._pitch_grid),
                                 jp.asarray(self._grasp_at_pitch[:, k])) for k in range(3)])
    grasp0 = grasp0 + jp.array([0.0, -1.0, 0.0]) * arm  # arm extends along -y

    # The action point on the table (fixtures face the robot, front towards it).
    t = jax.random.split(keys[3], 3)  # t[2] drew the old fixture yaw; kept, so table_xy is unchanged
    table_xy = jp.stack([jax.random.uniform(t[0], (), minval=-0.3, maxval=0.3),
                         jax.random.uniform(t[1], (), minval=-0.2, maxval=0.15)])
    # The fixture's +y (its front) is the base's +y, against the arm's -y extension: it faces the
    # hand. (yaw + pi turned the front away: the hand met the switch plate's back and pushed the
    # drawer open from inside the cabinet shell.)
    fixture_yaw = jp.float32(FIXTURE_YAW)
    palm_lift = jax.random.uniform(keys[4], (), minval=sc.PALM_HEIGHT_RANGE[0],
                                   maxval=sc.PALM_HEIGHT_RANGE[1])
    action_local = jp.asarray(_FIXTURE_ACTION_POINT)[jp.maximum(target_fixture, 0)]
    fixture_height = jp.where(target_fixture == sc.FIXTURES.index("human_hand"), palm_lift, 0.0)
    pick_height = half_height[jp.maximum(target_object, 0)]
    action_z = sc.TABLE_HEIGHT + jp.where(kind == PICK, pick_height,
                                          fixture_height + action_local[2])
    target_point = jp.concatenate([table_xy, action_z[None]])

    # Base pose: the action point lies `ahead` of the grasp centre along the arm and `above` below.
    target_in_base = grasp0[:2] + jp.stack([lateral, -ahead])
    base_xy = table_xy - _rot2(yaw, target_in_base)
    lift = jp.clip(action_z + above - grasp0[2], 0.0, 1.1)

    # Fixtures: the target one moves so its action point is the target point; others stay parked.
    mocap_pos = jp.asarray(self._parked_mocap)
    mocap_quat = jp.tile(_yaw_quat(fixture_yaw), (mocap_pos.shape[0], 1))
    fixture_origin = jp.concatenate([
        table_xy - _rot2(fixture_yaw, action_local[:2]),
        jp.asarray(sc.TABLE_HEIGHT + fixture_height)[None]])
    for j, mocap in enumerate(idx.fixture_mocap):
      chosen = target_fixture == j
      mocap_pos = mocap_pos.at[mocap].set(jp.where(chosen, fixture_origin, mocap_pos[mocap]))

    # Objects: the task's object on the table (pick) or in the hand (place, placed once the
    # fingertips are known: place_held_object); static copies of the other classes as distractors.
    n = len(sc.OBJECTS)
    d = jax.random.split(keys[5], 4)
    # Distractors stay out of the hand's path: the approach comes down at the arm's start and
    # extends along the arm to the target, so none lies within 75 degrees of that corridor (the
    # direction yaw + pi/2 from the target). A hand that lands on one feels a force that the
    # servo reads as the goal's press, or as contact with the target, and stops there.
    corridor = yaw + jp.pi / 2
    angle = corridor + jax.random.uniform(d[0], (n,), minval=np.deg2rad(75.0),
                                          maxval=np.deg2rad(285.0))
    radius = jax.random.uniform(d[1], (n,), minval=0.14, maxval=0.3)
    scatter = jax.random.bernoulli(d[2], 0.5, (n,)) & (kind != PUSH) & (kind != PULL)
    object_yaw = jax.random.uniform(d[3], (n,), minval=-jp.pi, maxval=jp.pi)
    half_extent = jp.asarray(sc.TABLE_HALF_EXTENT) - 0.05
    scatter_xy = jp.clip(table_xy + radius[:, None] * jp.stack([jp.cos(angle), jp.sin(angle)], -1),
                         -half_extent, half_extent)
    # The copies rest on the table: static, they neither settle nor touch its plane.
    table_pos = jp.concatenate([scatter_xy, (sc.TABLE_HEIGHT + half_height)[:, None]], -1)
    is_target = jp.arange(n) == target_object
    distractor_mocap = np.array(idx.distractor_mocap)
    distractor_pos = jp.where((scatter & ~is_target)[:, None], table_pos,
                              jp.asarray(self._parked_mocap)[distractor_mocap])
    mocap_pos = mocap_pos.at[distractor_mocap].set(distractor_pos)
    mocap_quat = mocap_quat.at[distractor_mocap].set(jax.vmap(_yaw_quat)(object_yaw))
    pick_pos = target_point + jp.array([0.0, 0.0, 0.002])
    pos = jp.where(kind == PICK, pick_pos, jp.asarray(self._parked_object))
    held_yaw = yaw  # the object's x axis along the fingers' opening axis
    object_yaw = jp.where(is_target & (kind == PLACE), held_yaw, object_yaw)
    # A thin pick target lies with its long side along the arm (within 0.25 rad), so the pads
    # close flat on its short sides. Pinched across a diagonal it turns in the grip until its
    # corners slip off the pads: the wrist yaw is held, not servoed, so it cannot be squared up.
    thin = half_height < THIN_HALF_HEIGHT
    along_arm = yaw + jp.pi / 2 + jax.random.uniform(jax.random.fold_in(d[3], 1), (n,),
                                                     minval=-0.25, maxval=0.25)
    object_yaw = jp.where(is_target & (kind == PICK) & thin, along_arm, object_yaw)
    # Round objects (bottle, cup) collide as a box of their footprint; a cylinder looks the same
    # at any yaw, so their box is squared to the fingers, which close on its faces as on the
    # cylinder's sides (not across the box's corners, which turn it in the grip).
    round_ = jp.asarray([o in sc.OBJECT_VISUAL_GEOMS for o in sc.OBJECTS])
    object_yaw = jp.where(is_target & (kind == PICK) & round_, held_yaw, object_yaw)
    object_yaw = object_yaw[object_class]

    qpos = jp.asarray(m.qpos0, jp.float32)
    q = idx.qpos
    aperture = jp.where(kind == PLACE, 2 * half_width[jp.maximum(target_object, 0)], 0.09)
    for name, value in (("base_x", base_xy[0]), ("base_y", base_xy[1]), ("base_yaw", yaw),
                        ("lift", lift), ("arm", arm), ("wrist_pitch", pitch),
                        ("left_finger", aperture / 2), ("right_finger", aperture / 2),
                        ("light_switch", sc.SWITCH_ON_ANGLE)):
      qpos = qpos.at[q[name]].set(value)
    adr = idx.object_qpos
    qpos = qpos.at[adr:adr + 3].set(pos).at[adr + 3:adr + 7].set(_yaw_quat(object_yaw))

    ctrl = jp.zeros(m.nu, jp.float32)
    a = idx.actuator
    squeeze = 0.03  # m below the object's width: about 7 N of grip on the held object
    for name, value in (("lift", lift), ("arm", arm), ("wrist_pitch", pitch),
                        ("gripper", jp.where(kind == PLACE, aperture - squeeze, aperture))):
      ctrl = ctrl.at[a[name]].set(value)

    params = TaskParams(
        task_id=task, split_id=split, kind=kind, target_object=target_object,
        target_fixture=target_fixture, target_point=target_point, object_start=pos,
        geom_size=geom_size, geom_rgba=geom_rgba, body_mass=body_mass, body_inertia=body_inertia,
        body_pos=jp.asarray(m.body_pos, jp.float32).at[fixture_body].set(
            mocap_pos[fixture_mocap]),
        dof_armature=dof_armature, dof_damping=dof_damping, body_invweight0=body_invweight0,
        body_subtreemass=subtree_mass(body_mass, m.body_parentid))
    return params, qpos, ctrl, mocap_pos, mocap_quat

  def place_held_object(self, params: TaskParams, data: mjx.Data) -> mjx.Data:
    """For place tasks: move the held object between the fingertips (after kinematics ran)."""
    idx = self.index
    tips = data.site_xpos[np.array([idx.site[s] for s in sc.FINGERTIP_SITES])]
    centre = tips.mean(0)
    adr = idx.object_qpos
    held = params.kind == PLACE
    qpos = data.qpos.at[adr:adr + 3].set(jp.where(held, centre, data.qpos[adr:adr + 3]))
    return data.replace(qpos=qpos)


HOLD_SECONDS = np.array([1.0, 0.3, 0.0, 0.0], np.float32)  # per kind: pick held 1 s, ...
# A hand-over counts only once the person has felt it: the object pressed into the palm with this
# much beyond its own weight before it is let go. Set down on the palm without a press, it is not
# taken (the paper's reason for the hand-over's force goal).
HANDOVER_PRESS = 1.5  # N


def handover_press(params: TaskParams, data: mjx.Data, index: scene.SceneIndex) -> jax.Array:
  """Normal force on the palm beyond the target object's weight (N); latched by the env."""
  weight = params.body_mass[index.object_body] * sc.GRAVITY
  return data.sensordata[index.sensor_adr[sc.SENSOR_PALM_TOUCH]] - weight


def success_condition(params: TaskParams, data: mjx.Data, index: scene.SceneIndex,
                      press_felt: jax.Array) -> jax.Array:
  """Whether the task's goal state holds now (the env adds the hold time).

  press_felt: the largest `handover_press` of the episode so far (N).
  """
  body_pos = data.xpos[index.object_body]
  lifted = body_pos[2] - params.object_start[2] >= 0.05

  touch = (data.sensordata[index.sensor_adr["left_pad_touch"]]
           + data.sensordata[index.sensor_adr["right_pad_touch"]])
  released = touch < 0.3
  speed = jp.linalg.norm(data.qvel[index.object_dof:index.object_dof + 3])
  resting = speed < 0.05

  def local(fixture):
    mocap = index.fixture_mocap[sc.FIXTURES.index(fixture)]
    rel = body_pos - data.mocap_pos[mocap]
    yaw = 2 * jp.arctan2(data.mocap_quat[mocap, 3], data.mocap_quat[mocap, 0])
    xy = _rot2(-yaw, rel[:2])
    return xy, rel[2]
  can_xy, can_z = local("trash_can")
  in_can = (jp.all(jp.abs(can_xy) < sc.TRASH_CAN_INNER_HALF) & (can_z < sc.TRASH_CAN_HEIGHT)
            & (can_z > 0.0))
  palm_xy, palm_z = local("human_hand")
  on_palm = (jp.all(jp.abs(palm_xy) < jp.array([0.06, 0.07])) & (palm_z > 0.0)
             & (palm_z < 0.13))
  on_palm = on_palm & (press_felt >= HANDOVER_PRESS)
  placed = jp.where(params.target_fixture == sc.FIXTURES.index("trash_can"), in_can, on_palm)
  placed = placed & released & resting

  switched_off = data.qpos[index.qpos[sc.SWITCH_JOINT]] > sc.SWITCH_OFF_THRESHOLD
  drawer_open = data.qpos[index.qpos[sc.DRAWER_JOINT]] >= sc.DRAWER_OPEN_DISTANCE
  return jp.select([params.kind == PICK, params.kind == PLACE, params.kind == PUSH],
                   [lifted, placed, switched_off], drawer_open)


def success(params: TaskParams, data: mjx.Data, index: scene.SceneIndex, timer: jax.Array,
            dt: float, press_felt: jax.Array) -> Tuple[jax.Array, jax.Array]:
  """(success now, updated timer): the condition must have held for the kind's hold time."""
  holds = success_condition(params, data, index, press_felt)
  timer = jp.where(holds, timer + dt, 0.0)
  return holds & (timer >= jp.asarray(HOLD_SECONDS)[params.kind] - 1e-6), timer
