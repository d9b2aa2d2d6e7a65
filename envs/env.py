"""The Stretch env core: pure, vmappable reset / step / observe / success over one shared MJX model.

    env = StretchEnv(EnvConfig())
    state = jax.jit(jax.vmap(env.reset))(rngs, task_ids, split_ids)
    state = jax.jit(jax.vmap(env.step))(state, command)
    obs = jax.jit(jax.vmap(env.observe))(state)

Physics substeps run in `lax.scan`. An env whose state turns non-finite or whose joint speeds
explode is frozen at its last good state and flagged `diverged` (a failure); the batch goes on.
"""
import dataclasses

import jax
import jax.numpy as jp
import numpy as np
from flax import struct
import mujoco
from mujoco import mjx

from envs import camera as camera_lib
from envs import controller as controller_lib
from envs import instances
from envs import scene
from envs import sensors
from envs import stretch_constants as sc
from envs import tasks


PHYSICS_IMPLS = ("jax", "warp")
# The integrators `mjx.step` runs after `mjx.forward`, by `mjModel.opt.integrator`.
_INTEGRATORS = {int(mujoco.mjtIntegrator.mjINT_EULER): mjx.euler,
                int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST): mjx.implicit}
# MuJoCo Warp's contact pool per env of a batch: expert episodes touch at most 33 contacts at once
# (experiments/PERF.md), and the ten tasks' reset states have about 22 per env.
WARP_CONTACTS_PER_ENV = 48


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  image_height: int = 112
  image_width: int = 112
  ctrl_dt: float = 0.06          # s per control step (the original loop runs at ~16 Hz)
  substeps: int = 12             # physics steps per control step (physics dt = ctrl_dt / substeps)
  solver_iterations: int = 6
  ls_iterations: int = 0         # line-search iterations per solver iteration (0: as many)
  settle_steps: int = 60         # physics steps at reset before the rest F/T reading
  # |qvel| above this counts as divergence. A squeezed 5 g paperclip (inertia ~4e-8 kg m^2)
  # chatters at 50-100 rad/s in its pad contacts without diverging; a diverged solver reaches 1e3+.
  max_joint_speed: float = 500.0
  # Anti-windup: the base, lift and arm position targets stay within this distance (m) of their
  # joints. The servo adds increments to the targets every control step, faster than the joints
  # settle; unbounded, the targets run centimetres ahead and the hand overshoots a keyframe after
  # it is reported reached. The bound still lets a target sink into a contact far enough for the
  # force goals (about kp * lead = 12 N for the lift and arm).
  max_target_lead: float = 0.012
  # MJX's broad phase: each collision function tests only this many candidate pairs, those with
  # the nearest bounding spheres (-1: all). Of the scene's 26 box-box pairs (pads, object,
  # distractors, palm, fixtures), whole expert episodes of every task had at most 3 in contact at
  # once, always among the 6 nearest (experiments/check_broad_phase.py); 8 keeps every contact
  # and cuts the contacts computed per step from 126 to 54.
  max_geom_pairs: int = 8
  # Of the contacts the collision functions compute (54 with the cap above), the solver gets only
  # this many, the most penetrating (-1: all). Expert episodes of every task had at most 16
  # touching at once (check_broad_phase.py); fewer rows make the constraint solve cheaper (24
  # instead of 40: 1.47x faster expert chunks on the CPU, experiments/PERF.md).
  max_contact_points: int = 24
  # The physics engine. "jax": MJX's JAX implementation (any backend; every env pads to the caps
  # above and, batched, runs every branch). "warp": MuJoCo Warp through MJX (NVIDIA GPUs, and
  # slowly the CPU; needs `pip install warp-lang`): contacts and constraint rows are generated per
  # env as needed, so the two caps above do not apply. Its buffers are static sizes: a pool of
  # `warp_max_contacts` contacts shared by the whole batch, and `warp_max_constraints` rows per
  # env. An env whose buffer overflows is flagged `diverged` (its contacts were incomplete).
  physics_impl: str = "jax"
  # How far each episode's light departs from the neutral one (`camera.sample_lighting`: its
  # brightness, ambient share and colour tint). 0 renders every episode under one light, as the
  # default dataset is made; in (0, 1) the illumination varies between episodes as it does between
  # the original's real scenes, which is what the colour-jitter augmentation is there for.
  lighting_jitter: float = 0.0
  warp_max_contacts: int = 8192 * WARP_CONTACTS_PER_ENV
  warp_max_constraints: int = 256

  def __post_init__(self):
    for name in ("image_height", "image_width", "substeps", "solver_iterations"):
      value = getattr(self, name)
      if not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"EnvConfig.{name} must be a positive int, got {value!r}")
    if not isinstance(self.ls_iterations, (int, np.integer)) or self.ls_iterations < 0:
      raise ValueError(f"EnvConfig.ls_iterations must be an int >= 0, got {self.ls_iterations!r}")
    if not isinstance(self.settle_steps, (int, np.integer)) or self.settle_steps < 0:
      raise ValueError(f"EnvConfig.settle_steps must be an int >= 0, got {self.settle_steps!r}")
    if not self.ctrl_dt > 0:
      raise ValueError(f"EnvConfig.ctrl_dt must be > 0 s, got {self.ctrl_dt!r}")
    if not self.max_target_lead > 0:
      raise ValueError(f"EnvConfig.max_target_lead must be > 0 m, got {self.max_target_lead!r}")
    scene.check_contact_cap("EnvConfig.max_geom_pairs", self.max_geom_pairs)
    scene.check_contact_cap("EnvConfig.max_contact_points", self.max_contact_points)
    if not self.max_joint_speed > 0:
      raise ValueError(f"EnvConfig.max_joint_speed must be > 0, got {self.max_joint_speed!r}")
    camera_lib.check_lighting_jitter(self.lighting_jitter, "EnvConfig.lighting_jitter")
    if self.physics_impl not in PHYSICS_IMPLS:
      raise ValueError(f"EnvConfig.physics_impl must be one of {PHYSICS_IMPLS}, got "
                       f"{self.physics_impl!r}")
    for name in ("warp_max_contacts", "warp_max_constraints"):
      value = getattr(self, name)
      if not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"EnvConfig.{name} must be a positive int, got {value!r}")

  @property
  def physics_dt(self) -> float:
    return self.ctrl_dt / self.substeps


@struct.dataclass
class Command:
  """One control step: increments of the position targets (m; gripper in m of aperture) for the
  base drive, lift, arm and gripper, absolute wrist targets (rad)."""
  base_translate: jax.Array
  lift: jax.Array
  arm: jax.Array
  gripper: jax.Array
  wrist_yaw: jax.Array
  wrist_pitch: jax.Array
  wrist_roll: jax.Array

  def __post_init__(self):
    # Python numbers and weak-typed arrays (`jp.full(n, 0.02)`) become strong float32: a weak
    # type is part of jit's cache key, so `step` would compile a second program (45 s on 2 cores)
    # for the same command written another way. Other leaves (tracers, the sentinels that
    # tree utilities unflatten with) pass as they are.
    for field in dataclasses.fields(self):
      value = getattr(self, field.name)
      if (isinstance(value, (float, int)) and not isinstance(value, bool)) or (
          isinstance(value, jax.Array) and value.weak_type):
        object.__setattr__(self, field.name, jp.asarray(value, jp.float32))

  @classmethod
  def hold(cls, state: "EnvState") -> "Command":
    """A command that keeps every target where it is."""
    ctrl = state.data.ctrl
    zero = jp.zeros(ctrl.shape[:-1], ctrl.dtype)
    idx = sc.ACTUATORS
    return cls(base_translate=zero, lift=zero, arm=zero, gripper=zero,
               wrist_yaw=ctrl[..., idx.index("wrist_yaw")],
               wrist_pitch=ctrl[..., idx.index("wrist_pitch")],
               wrist_roll=ctrl[..., idx.index("wrist_roll")])


@struct.dataclass
class Observation:
  rgb: jax.Array            # (H, W, 3) uint8
  depth: jax.Array          # (H, W) float32 z-depth, m (0 = no return)
  intrinsics: jax.Array     # (4,) fx, fy, cx, cy at the render size
  fingertips: jax.Array     # (2, 3) left, right pad centres, camera frame, m
  applied_force: jax.Array  # (3,) camera frame, N
  grip_force: jax.Array     # () N


@struct.dataclass
class EnvState:
  data: mjx.Data
  task: tasks.TaskParams
  primitive_index: jax.Array    # () int32, position in the task's primitive sequence
  controller: controller_lib.ControllerState
  rest_wrist: jax.Array         # (3,) wrist force sensor reading at rest (sensor frame)
  time: jax.Array               # () s since reset
  diverged: jax.Array           # () bool, frozen and counted as a failure
  success_timer: jax.Array      # () s the success condition has held
  press_felt: jax.Array         # () N, largest palm force beyond the object's weight so far
  succeeded: jax.Array          # () bool, latched


def episode_rngs(seed: int, episode_ids) -> jax.Array:
  """The reset keys of episodes `episode_ids` under `seed`: one per id, the same whatever else is
  in the batch, so an episode id names the same initial conditions in every script."""
  return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(
      jp.asarray(episode_ids, jp.int32))


def _put_model(mj_model, impl: str) -> mjx.Model:
  if impl == "warp":
    try:
      import warp  # noqa: F401  pylint: disable=g-import-not-at-top,unused-import
    except ImportError as e:
      raise ImportError("EnvConfig(physics_impl='warp') needs MuJoCo Warp's warp-lang package: "
                        "pip install warp-lang (the version mujoco-mjx pins)") from e
    from mujoco.mjx.third_party import mujoco_warp  # pylint: disable=g-import-not-at-top
    model = mjx.put_model(mj_model, impl=impl)
    # Hitting the solver's iteration caps is the configured cost bound, not an error: keep Warp's
    # overflow prints for buffers only (those envs are flagged diverged, see EnvConfig).
    capped = mujoco_warp.OverflowType.ITERATIONS | mujoco_warp.OverflowType.LS_ITERATIONS
    opt_impl = model.opt._impl  # pylint: disable=protected-access
    opt_impl = opt_impl.replace(warn_overflow=int(opt_impl.warn_overflow) & ~int(capped))
    return model.replace(opt=model.opt.replace(_impl=opt_impl))
  return mjx.put_model(mj_model, impl=impl)


class StretchEnv:
  """All ten tasks in one MJX model; task and split ids are data, so batches can mix them."""

  def __init__(self, config: EnvConfig = EnvConfig()):
    self.config = config
    self.mj_model = scene.load_mj_model(config.physics_dt, config.solver_iterations,
                                        config.max_geom_pairs, config.max_contact_points,
                                        config.ls_iterations)
    self.index = scene.scene_index(self.mj_model)
    self.model = _put_model(self.mj_model, config.physics_impl)
    self.sampler = tasks.TaskSampler(self.mj_model, self.index, config.lighting_jitter)
    self._geom_bounds = (instances.GeomBounds(self.mj_model) if config.physics_impl == "warp"
                         else None)
    self.camera = camera_lib.RayCamera(self.mj_model, sc.CAMERA, config.image_height,
                                       config.image_width, geomgroup=sc.RENDER_GEOM_GROUPS,
                                       exclude_bodies=sc.CAMERA_EXCLUDE_BODIES)
    if config.physics_impl == "warp":
      self._data0 = mjx.make_data(self.mj_model, impl="warp", naconmax=config.warp_max_contacts,
                                  njmax=config.warp_max_constraints)
    else:
      self._data0 = mjx.make_data(self.model)
    self._ctrl_low = jp.asarray(self.mj_model.actuator_ctrlrange[:, 0], jp.float32)
    self._ctrl_high = jp.asarray(self.mj_model.actuator_ctrlrange[:, 1], jp.float32)
    self.num_primitives = np.array([len(t.primitives) for t in tasks.TASKS], np.int32)
    led = ("base_translate", "lift", "arm")
    self._led_actuators = np.array([self.index.actuator[n] for n in led])
    self._led_qpos = np.array([self.mj_model.jnt_qposadr[self.mj_model.actuator_trnid[
        self.index.actuator[n], 0]] for n in led])

  def instance_model(self, params: tasks.TaskParams) -> mjx.Model:
    """The model of one env's object instances. MuJoCo Warp's broad phase also needs their
    bounds; MJX-JAX's uses them only to rank pairs for its cap, and keeps the model's."""
    return instances.apply_instance(self.model, params, self._geom_bounds)

  # ------------------------------------------------------------------------------- physics --
  def _physics(self, model: mjx.Model, data: mjx.Data, steps: int) -> mjx.Data:
    """`steps` calls of `mjx.step`, returning the same data.

    MJX-JAX computes the sensors in every physics step (the force sensors need a pass of
    `rne_postconstraint` over the tree: 9% of a physics step on the CPU), but everything reads
    them only after the last step (observe, tasks, the expert). So the other steps run with
    sensors disabled, and a `lax.cond` on the scan's step index, which is not batched, computes
    them in the last one where `mjx.step` would have (after the constraint solve, before the
    integrator). Warp's step is one graph of its own kernels, so it keeps `mjx.step`.
    """
    integrate = _INTEGRATORS.get(int(model.opt.integrator))
    if self.config.physics_impl == "warp" or integrate is None or not self.mj_model.nsensor:
      data, _ = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, None, length=steps)
      return data
    quiet = model.replace(opt=model.opt.replace(
        disableflags=model.opt.disableflags | mjx.DisableBit.SENSOR))

    def sense(d):
      d = mjx.sensor_vel(model, mjx.sensor_pos(model, d))
      if d._impl.efc_J.size == 0:  # pylint: disable=protected-access
        return d  # as mjx.forward, which returns before sensor_acc when no constraint row exists
      return mjx.sensor_acc(model, d)

    def body(d, last):
      d = jax.lax.cond(last, sense, lambda d: d, mjx.forward(quiet, d))
      return integrate(quiet, d), None
    data, _ = jax.lax.scan(body, data, jp.arange(steps) == steps - 1)
    return data

  def _select(self, pred: jax.Array, on_true: mjx.Data, on_false: mjx.Data) -> mjx.Data:
    """`jp.where` over Data; Warp's contact pool is shared by the batch and stays `on_false`'s."""
    if self.config.physics_impl == "warp":
      return on_false.where(pred, on_true)
    return jax.tree_util.tree_map(lambda t, f: jp.where(pred, t, f), on_true, on_false)

  def _healthy(self, data: mjx.Data) -> jax.Array:
    finite = jp.all(jp.isfinite(data.qpos)) & jp.all(jp.isfinite(data.qvel))
    healthy = finite & (jp.max(jp.abs(data.qvel)) < self.config.max_joint_speed)
    if self.config.physics_impl == "warp":  # a full buffer may have dropped some
      healthy &= jp.all(data._impl.nacon < self.config.warp_max_contacts)  # pylint: disable=protected-access
      healthy &= data._impl.nefc < self.config.warp_max_constraints  # pylint: disable=protected-access
    return healthy

  # ---------------------------------------------------------------------------------- reset --
  def reset(self, rng: jax.Array, task_id, split_id) -> EnvState:
    """A randomised initial state of task `task_id` (see tasks.TASKS) with instances of split
    `split_id` (0 seen, 1 unseen). Traced ids are not range-checked; use tasks.task_id()."""
    for name, value, count in (("task_id", task_id, tasks.NUM_TASKS),
                               ("split_id", split_id, len(tasks.SPLITS))):
      if isinstance(value, (int, np.integer)) and not 0 <= value < count:
        raise ValueError(f"{name} must be in [0, {count}), got {value}")
    params, qpos, ctrl, mocap_pos, mocap_quat = self.sampler.sample_task(rng, task_id, split_id)
    model = self.instance_model(params)
    data = self._data0.replace(qpos=qpos, ctrl=ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
    data = self.sampler.place_held_object(params, mjx.kinematics(model, data))
    # The settled state is what `step` returns too: mjx.step leaves the positions, sensors and
    # contacts of its last forward pass, one physics step before the integrated qpos. Another
    # mjx.forward here would compile a second copy of the whole pipeline (35 s on 2 cores).
    if self.config.settle_steps:
      # Under vmap, leaves that the task does not sample are unbatched until the first physics
      # step, so scan's batching rule would trace the settle twice to find its batched carry.
      # A select on a batched predicate batches every leaf up front: one trace, and lowering the
      # batch-10 reset drops from 17-18 s to 13 s on 2 cores (same outputs).
      keep = jp.asarray(task_id) >= 0
      data = self._select(keep, data, data)
      data = self._physics(model, data, self.config.settle_steps)
    else:
      data = mjx.forward(model, data)
    # The settled pose is the start: objects' rest positions become the lift reference.
    params = params.replace(object_start=data.xpos[self.index.object_body])
    return EnvState(
        data=data, task=params, primitive_index=jp.zeros((), jp.int32),
        controller=controller_lib.ControllerState.init(),
        rest_wrist=sensors.rest_reading(self.model, data),
        time=jp.zeros((), jp.float32), diverged=~self._healthy(data),
        success_timer=jp.zeros((), jp.float32), press_felt=jp.zeros((), jp.float32),
        succeeded=jp.zeros((), bool))

  # ----------------------------------------------------------------------------------- step --
  def _targets(self, ctrl: jax.Array, command: Command, qpos: jax.Array) -> jax.Array:
    a = self.index.actuator
    f32 = lambda x: jp.asarray(x, jp.float32)
    ctrl = ctrl.at[a["base_translate"]].add(f32(command.base_translate))
    ctrl = ctrl.at[a["lift"]].add(f32(command.lift))
    ctrl = ctrl.at[a["arm"]].add(f32(command.arm))
    ctrl = ctrl.at[a["gripper"]].add(f32(command.gripper))
    ctrl = ctrl.at[a["wrist_yaw"]].set(f32(command.wrist_yaw))
    ctrl = ctrl.at[a["wrist_pitch"]].set(f32(command.wrist_pitch))
    ctrl = ctrl.at[a["wrist_roll"]].set(f32(command.wrist_roll))
    joints, lead = qpos[self._led_qpos], self.config.max_target_lead
    led = jp.clip(ctrl[self._led_actuators], joints - lead, joints + lead)
    ctrl = ctrl.at[self._led_actuators].set(led)
    return jp.clip(ctrl, self._ctrl_low, self._ctrl_high)

  def step(self, state: EnvState, command: Command) -> EnvState:
    """Applies `command` and advances ctrl_dt; a diverged env stays frozen."""
    model = self.instance_model(state.task)
    data = state.data.replace(ctrl=self._targets(state.data.ctrl, command, state.data.qpos))
    data = self._physics(model, data, self.config.substeps)
    diverged = state.diverged | ~self._healthy(data)
    data = self._select(diverged, state.data, data)
    press = jp.maximum(state.press_felt, tasks.handover_press(state.task, data, self.index))
    done, timer = tasks.success(state.task, data, self.index, state.success_timer,
                                self.config.ctrl_dt, press)
    return state.replace(
        data=data, diverged=diverged,
        time=state.time + jp.where(diverged, 0.0, self.config.ctrl_dt),
        success_timer=jp.where(diverged, state.success_timer, timer),
        press_felt=jp.where(diverged, state.press_felt, press),
        succeeded=(state.succeeded | done) & ~diverged)

  def advance_primitive(self, state: EnvState, primitive_done: jax.Array) -> EnvState:
    """Moves to the next primitive when the controller reports the current one done."""
    last = jp.asarray(self.num_primitives)[state.task.task_id]
    index = jp.minimum(state.primitive_index + primitive_done.astype(jp.int32), last)
    return state.replace(primitive_index=index)

  # -------------------------------------------------------------------------------- observe --
  def observe(self, state: EnvState) -> Observation:
    model = self.instance_model(state.task)
    rgb, depth = self.camera.render(model, state.data, state.task.lighting)
    return Observation(
        rgb=rgb, depth=depth, intrinsics=jp.asarray(self.camera.intrinsics, jp.float32),
        fingertips=sensors.fingertips(self.model, state.data),
        applied_force=sensors.applied_force(self.model, state.data, state.rest_wrist),
        grip_force=sensors.grip_force(self.model, state.data))

  def success(self, state: EnvState) -> jax.Array:
    return state.succeeded & ~state.diverged

  def target_in_camera(self, state: EnvState) -> jax.Array:
    """The task's action point (3,) at reset in the current camera frame."""
    return self.camera.to_camera_frame(state.task.target_point, state.data)
