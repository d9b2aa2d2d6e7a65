"""The ten ForceSight tasks (REFERENCE §6): prompts, primitives, initial scenes and success checks.

A task is data (`TaskParams`), not code: `TaskSampler.sample_task` is one jit/vmap-able function
for every task id, so a batch mixes tasks. Object instances (size, colour, mass) and the model
fields they override come from envs/instances.py; the scene's light (`camera.Lighting`) is drawn
per env too when the sampler has a lighting jitter.
"""
import dataclasses
from typing import Tuple

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import camera
from envs import instances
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
  lighting: camera.Lighting  # the light the wrist camera renders this env under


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


_LIGHTING_STREAM = 0x4c49  # fold_in tag of the lighting's key


class TaskSampler:
  """Samples task parameters and the initial scene for any task id (pure, jit/vmap-able)."""

  def __init__(self, mj_model: mujoco.MjModel, index: scene.SceneIndex,
               lighting_jitter: float = 0.0):
    camera.check_lighting_jitter(lighting_jitter)
    self.lighting_jitter = float(lighting_jitter)
    self.index = index
    self._mj_model = mj_model
    self.instances = instances.InstanceSampler(mj_model, index)
    self._kind = np.array([t.kind for t in TASKS], np.int32)
    self._target_object = np.array([sc.OBJECTS.index(t.target) if t.kind == PICK else -1
                                    for t in TASKS], np.int32)
    self._target_fixture = np.array([sc.FIXTURES.index(t.target) if t.kind != PICK else -1
                                     for t in TASKS], np.int32)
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

    # Instances: object sizes, colours, masses, on the object and on the static copies.
    scale, rgb, mass = self.instances.sample(keys[1], split)
    overrides = self.instances.overrides(object_class, scale, rgb, mass)
    half_height, half_width = self.instances.extents(scale)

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
        body_pos=jp.asarray(m.body_pos, jp.float32).at[fixture_body].set(
            mocap_pos[fixture_mocap]),
        # A key of its own, so a lighting jitter leaves every other draw of the episode as it is.
        lighting=camera.sample_lighting(jax.random.fold_in(rng, _LIGHTING_STREAM),
                                        self.lighting_jitter),
        **overrides)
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
