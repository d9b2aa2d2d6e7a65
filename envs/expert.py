"""The scripted expert: privileged visual-force keyframes, executed through the servo controller.

For every task kind and primitive the expert states the goal keyframe in the world from the true
scene (object pose and size, fixture pose): fingertip centroid, width, applied force and grip
force. Each control step it expresses that keyframe in the current camera frame and hands it to
`envs.controller.control`, the same law that executes the learned model's goals, so every
demonstration is one the controller can execute. The controller reports the primitive done; the
env's primitive index then advances (a per-env state machine in `EnvState`).

Forces are what make the contact-critical primitives work (see envs/assets/scene.xml):
- thin objects (keys, paperclip): the pads are driven below the table contact with a press goal,
  so they slide under the object; a position-only goal stops up to 1.5 cm short, above it;
- every grasp squeezes to a grip-force goal; closing only to the object's width cannot lift it;
- the hand-over presses the object onto the palm before the release;
- the switch is pushed with a force beyond its toggle threshold, the drawer is pulled with a
  squeeze that its slide friction cannot break.

Applied forces follow envs/sensors.py: the force the environment applies to the gripper (pressing
down reads +z world; holding an object of mass m reads -m g z).
"""
import dataclasses

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from flax import struct

from envs import controller as ctl
from envs import env as env_lib
from envs import sensors
from envs import stretch_constants as sc
from envs import tasks


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
  press_force: float = 3.0      # N, pads on the table (thin objects) or object on the palm
  grip_force: float = 8.0       # N, squeeze of a picked or held object
  # The drawer handle is smooth (friction 0.5 on the pads): 14 N of squeeze holds the pull
  # against the slide's 7 N; closing only to its width leaves 3-6 N, which slips.
  drawer_grip_force: float = 14.0
  switch_force: float = 5.0     # N, beyond the snap rocker's ~3 N toggle threshold
  # N along the pull: the slide's 7 N of friction plus its damping at the servo's pace, as felt
  # (8.5-11 N in traces). With 7.5 N the force term ended the pull at 10.3-10.9 cm of opening,
  # just past the 10 cm counted as open; with 9 N at 11.6-12.9 cm (CPU traces, 8 episodes).
  drawer_force: float = 9.0
  pad_clearance: float = 0.012  # m, pad centre above its flat bottom at the held wrist pitch
  thin: float = tasks.THIN_HALF_HEIGHT  # m, objects with a smaller half height are "thin"
  open_margin: float = 0.04     # m, aperture beyond the object's width before grasping
  # Widest aperture asked for: the fingers stop at 0.14 m, and a goal beyond it never lets |g|
  # fall below 0.02, so the hand never moves (a large cup across its diagonal is 0.114 m wide).
  max_aperture: float = 0.13
  lift_height: float = 0.12     # m
  place_height: float = 0.05    # m, the held object's bottom above the trash can's rim
  pull_distance: float = 0.15   # m, beyond the 0.10 m counted as opened
  switch_depth: float = 0.004   # m, push target behind the rocker's face (the pads' true reach)
  # A press goal is a constraint only where the pads are over their target: applied during the
  # approach from afar it drives the hand onto the table or the palm's edge, short of the target.
  near: float = 0.02            # m, pad centroid within this (horizontally) of the keyframe
  hover: float = 0.02           # m, keyframe height above the press height until near
  # The pads' bottoms are flat on the table at the held pitch (envs/assets/stretch3.xml), so a
  # thin object is centred between the pad centres.
  thin_lead: float = 0.0        # m, thin object's centre ahead of the pad centroid
  # A squeezed object moves with the pads, so a grasp keyframe at its centre is out of reach when
  # the hand stopped off-centre along the fingers (the arm runs up to max_target_lead past the
  # approach keyframe): the servo drags the object across the table. The pads hold it anywhere
  # along their 0.022 m half-length, so the grasp keyframe follows the pads within this slack.
  grasp_slack: float = 0.015    # m along the fingers


@struct.dataclass
class WorldGoal:
  centroid: jax.Array       # (3,) world
  width: jax.Array          # ()
  applied_force: jax.Array  # (3,) world
  grip_force: jax.Array     # ()
  force_free: jax.Array     # () bool: the applied force is left free (the goal is the reading)


@struct.dataclass
class StepRecord:
  """What one control step leaves behind, before the command is applied."""
  qpos: jax.Array              # (nq,) enough to re-render the frame (mocap is fixed per episode)
  fingertips_world: jax.Array  # (2, 3)
  camera_pos: jax.Array        # (3,)
  camera_rot: jax.Array        # (3, 3) R_world_from_optical
  applied_force: jax.Array     # (3,) camera frame
  grip_force: jax.Array        # ()
  primitive_index: jax.Array   # () int32
  primitive_done: jax.Array    # () bool: this frame is the primitive's keyframe
  active: jax.Array            # () bool: a primitive was running (not finished, not diverged)


def _box_extent(axis, rot, half_size, is_sphere):
  """Half extent of a box (or sphere) along a world axis."""
  box = jp.sum(jp.abs(axis @ rot) * half_size)
  return jp.where(is_sphere, half_size[0], box)


class Expert:
  """Privileged keyframes and the expert's control step for a `StretchEnv`."""

  def __init__(self, env: env_lib.StretchEnv, controller: ctl.ControllerConfig = ctl.ControllerConfig(),
               config: ExpertConfig = ExpertConfig()):
    self.env, self.controller, self.config = env, controller, config
    m, idx = env.mj_model, env.index
    self._base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    self._drawer_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "drawer")
    handle = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "drawer_handle")
    self._handle_local = np.asarray(m.geom_pos[handle], np.float32)
    self._handle_half = np.asarray(m.geom_size[handle], np.float32)
    pad = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "left_pad")
    self._pad_half = np.asarray(m.geom_size[pad], np.float32)
    # The pad's tilt about the opening axis in its finger (0.3 rad: flat at the held pitch).
    self._pad_tilt = float(2 * np.arctan2(m.geom_quat[pad, 1], m.geom_quat[pad, 0]))
    self._tips = np.array([idx.site[s] for s in sc.FINGERTIP_SITES])
    self._obj_body = idx.object_body
    self._obj_geom = np.array(idx.slot_geom)  # per class: the object's geom of its shape
    self._is_sphere = np.array([m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
                                for g in idx.slot_geom])
    self._fixture_mocap = np.array(idx.fixture_mocap)
    self._num_primitives = jp.asarray(env.num_primitives)

  # ------------------------------------------------------------------------------ keyframes --
  def world_goal(self, state: env_lib.EnvState) -> WorldGoal:
    """The current primitive's keyframe in the world frame."""
    c, d, p = self.config, state.data, state.task
    ez = jp.array([0.0, 0.0, 1.0])
    _, cam_rot = self.env.camera.camera_pose(d)
    axis = cam_rot[:, 0] * jp.array([1.0, 1.0, 0.0])  # the fingers open along image right
    axis = axis / jp.maximum(jp.linalg.norm(axis), 1e-6)

    obj = jp.maximum(p.target_object, 0)
    body = self._obj_body
    obj_rot = d.xmat[body]
    half_size = p.geom_size[jp.asarray(self._obj_geom)[obj]]
    sphere = jp.asarray(self._is_sphere)[obj]
    half_width = _box_extent(axis, obj_rot, half_size, sphere)
    half_height = _box_extent(ez, obj_rot, half_size, sphere)
    weight = p.body_mass[body] * sc.GRAVITY
    obj_pos, start = d.xpos[body], p.object_start
    thin = half_height < c.thin
    # The thin press height is the pads' table contact itself (not below it): the force goal does
    # the pressing, so a position-only goal stops at or above the contact.
    table_grip = sc.TABLE_HEIGHT + c.pad_clearance
    prim = state.primitive_index
    tips_xy = d.site_xpos[jp.asarray(self._tips)].mean(0)[:2]
    forward = cam_rot[:, 2] * jp.array([1.0, 1.0, 0.0])  # the fingers point along the optical axis
    forward = forward / jp.maximum(jp.linalg.norm(forward), 1e-6)

    # Pick: pads around the object (pressed onto the table if it is thin), squeeze, lift.
    grasp_xy = obj_pos[:2] - jp.where(thin, c.thin_lead, 0.0) * forward[:2]
    near_obj = jp.linalg.norm(tips_xy - grasp_xy) < c.near
    pressing = thin & (near_obj | (prim >= 1))
    grasp_z = jp.maximum(obj_pos[2], table_grip) + jp.where(thin & ~pressing, c.hover, 0.0)
    grasp = jp.concatenate([grasp_xy, grasp_z[None]])
    squeezing = (prim == 1) & ~thin  # a grasp that only the grip force holds
    along = jp.clip(jp.dot(tips_xy - grasp_xy, forward[:2]), -c.grasp_slack, c.grasp_slack)
    grasp = grasp + jp.where(squeezing, along, 0.0) * forward
    lift = jp.concatenate([start[:2], (jp.maximum(start[2], table_grip) + c.lift_height)[None]])
    press = jp.where(pressing, c.press_force, 0.0) * ez
    # A squeeze also loads the wrist (the object's friction on the table); only a thin object's
    # press is a constraint while grasping, so otherwise the expert leaves that force free.
    pick = (jp.where(prim >= 2, lift, grasp),
            jp.minimum(2 * half_width + jp.where(prim == 0, c.open_margin, 0.0),
                       jp.maximum(c.max_aperture, 2 * half_width)),
            jp.where(prim >= 2, -weight * ez, press),
            jp.where(prim == 0, 0.0, c.grip_force),
            squeezing)

    # Place: the held object over the can (or on the palm, pressed), then open.
    fixture = jp.maximum(p.target_fixture, 0)
    to_hand = p.target_fixture == sc.FIXTURES.index("human_hand")
    # Onto the palm: over it first (the carry clears the palm's edge), then press.
    near_palm = jp.linalg.norm(tips_xy - p.target_point[:2]) < c.near
    on_palm = to_hand & (near_palm | (prim >= 1))
    above = jp.where(to_hand, half_height + jp.where(on_palm, 0.0, c.hover),
                     half_height + c.place_height)
    place_force = jp.where(on_palm, c.press_force * ez, jp.where(to_hand, 0.0, -weight) * ez)
    place = (p.target_point + above * ez,
             jp.minimum(2 * half_width + jp.where(prim >= 1, c.open_margin + 0.01, 0.0),
                        jp.maximum(c.max_aperture, 2 * half_width)),
             jp.where(prim >= 1, 0.0, 1.0) * place_force,
             jp.where(prim >= 1, 0.0, c.grip_force),
             jp.bool_(False))

    # Fixture frame: +y faces the robot.
    quat = d.mocap_quat[jp.asarray(self._fixture_mocap)[fixture]]
    yaw = 2 * jp.arctan2(quat[3], quat[0])
    toward = jp.stack([-jp.sin(yaw), jp.cos(yaw), 0.0])

    # Switch: closed fingers in front of the rocker's upper half, then push through its face.
    # The pads' frontmost point at the held pitch: a tip corner, half a length along the pad and
    # half a thickness up or down (0.022 m ahead of the pad centre when the pad is level).
    tilt = self.controller.wrist_pitch + self._pad_tilt
    reach = self._pad_half[2] * np.cos(tilt) + self._pad_half[1] * abs(np.sin(tilt))
    push_at = p.target_point + (reach - c.switch_depth) * toward
    push = (jp.where(prim == 0, p.target_point + (reach + 0.04) * toward, push_at),
            jp.float32(0.01), jp.where(prim == 0, 0.0, c.switch_force) * toward, jp.float32(0.0),
            jp.bool_(False))

    # Drawer: open around the handle, squeeze, pull towards the robot, release.
    handle = d.xpos[self._drawer_body] + d.xmat[self._drawer_body] @ self._handle_local
    holding = (prim == 1) | (prim == 2)
    # The held width is the handle's true extent across the fingers (it turns with the fixture):
    # the squeeze is the grip-force goal's, not a width goal below the handle's.
    handle_width = 2 * _box_extent(axis, d.xmat[self._drawer_body], jp.asarray(self._handle_half),
                                   jp.bool_(False))
    pull = (jp.where(prim == 2, p.target_point + c.pull_distance * toward, handle),
            jp.where(holding, handle_width, 0.06),
            jp.where(prim == 2, -c.drawer_force, 0.0) * toward,
            jp.where(holding, c.drawer_grip_force, 0.0),
            prim == 1)

    kind = p.kind
    fields = [jp.select([kind == tasks.PICK, kind == tasks.PLACE, kind == tasks.PUSH],
                        [jp.asarray(a), jp.asarray(b), jp.asarray(e)], jp.asarray(f))
              for a, b, e, f in zip(pick, place, push, pull)]
    fields = [x.astype(jp.float32) for x in fields[:4]] + [fields[4].astype(bool)]
    return WorldGoal(*fields)

  def goal(self, state: env_lib.EnvState, reading: jax.Array | None = None,
           goal_offsets: jax.Array | None = None) -> ctl.Goal:
    """The current primitive's keyframe in the current camera frame (controller units).

    reading: this step's applied-force reading (camera frame), when the caller has it already.
    goal_offsets: (max primitives, 3) world offsets added to each primitive's fingertip target
      (see `goal_height_offsets`); None leaves the keyframe exact.
    """
    w = self.world_goal(state)
    if goal_offsets is not None:
      w = w.replace(centroid=w.centroid + goal_offsets[state.primitive_index])
    pos, rot = self.env.camera.camera_pose(state.data)
    axis = rot[:, 0] * jp.array([1.0, 1.0, 0.0])
    axis = axis / jp.maximum(jp.linalg.norm(axis), 1e-6)
    tips_world = jp.stack([w.centroid - axis * w.width / 2, w.centroid + axis * w.width / 2])
    if reading is None:
      reading = sensors.applied_force(self.env.model, state.data, state.rest_wrist)
    force = jp.where(w.force_free, reading, w.applied_force @ rot)
    return ctl.Goal(fingertips=(tips_world - pos) @ rot, applied_force=force,
                    grip_force=w.grip_force)

  # ------------------------------------------------------------------------------- stepping --
  def observe_state(self, state: env_lib.EnvState):
    """The controller's inputs without rendering (fingertips and forces, camera frame)."""
    m, d = self.env.model, state.data
    return env_lib.Observation(
        rgb=jp.zeros((0, 0, 3), jp.uint8), depth=jp.zeros((0, 0), jp.float32),
        intrinsics=jp.asarray(self.env.camera.intrinsics, jp.float32),
        fingertips=sensors.fingertips(m, d),
        applied_force=sensors.applied_force(m, d, state.rest_wrist),
        grip_force=sensors.grip_force(m, d))

  def active(self, state: env_lib.EnvState) -> jax.Array:
    """Whether a primitive is still running (not all done, not diverged); works on a batch."""
    return (state.primitive_index < self._num_primitives[state.task.task_id]) & ~state.diverged

  def goal_height_offsets(self, rng: jax.Array, goal_error) -> jax.Array:
    """(max primitives, 3) world offsets: each primitive's keyframe too high or too low by
    N(0, goal_error) m, drawn once per episode.

    The exact keyframe puts the pads on the table or the object on the palm, so a position-only
    goal already succeeds there. A learned model's keyframe is off by centimetres (the paper's
    average fingertip distance is 3.6 cm); along the press direction the force term of the servo
    law absorbs such an error (1 cm is 0.9 N of the press at gain 0.011 m/N), a position-only goal
    stops short of the contact or pushes into it. This models that error for the oracle check.
    """
    height = goal_error * jax.random.normal(rng, (int(self.env.num_primitives.max()),))
    return jp.zeros(height.shape + (3,), jp.float32).at[:, 2].set(height)

  def step(self, state: env_lib.EnvState,
           goal_offsets: jax.Array | None = None) -> tuple[env_lib.EnvState, StepRecord]:
    """One expert control step: goal, servo command, env step, primitive bookkeeping."""
    d = state.data
    obs = self.observe_state(state)
    pos, rot = self.env.camera.camera_pose(d)
    base_from_cam = ctl.base_from_camera(d.xmat[self._base_body], rot)
    command, ctrl_state, done = ctl.control(state.controller, obs,
                                            self.goal(state, obs.applied_force, goal_offsets),
                                            self.controller, base_from_cam)
    active = self.active(state)
    hold = env_lib.Command.hold(state)
    command = jax.tree_util.tree_map(lambda a, b: jp.where(active, a, b), command, hold)
    done = done & active
    record = StepRecord(
        qpos=d.qpos, fingertips_world=d.site_xpos[self._tips], camera_pos=pos, camera_rot=rot,
        applied_force=obs.applied_force, grip_force=obs.grip_force,
        primitive_index=state.primitive_index, primitive_done=done, active=active)
    state = self.env.step(state.replace(controller=ctrl_state), command)
    return self.env.advance_primitive(state, done), record

  def rollout(self, rng: jax.Array, task_id, split_id, num_steps: int, goal_error=None):
    """reset + `num_steps` expert steps: (final EnvState, StepRecord stacked over time).

    goal_error: None for exact keyframes, else the std (m, may be traced) of a per-primitive
    height error of the keyframes (`goal_height_offsets`); the reset does not depend on it, so
    every value starts from the same initial state.
    """
    state = self.env.reset(rng, task_id, split_id)
    offsets = None if goal_error is None else self.goal_height_offsets(
        jax.random.fold_in(rng, 1), goal_error)
    return jax.lax.scan(lambda s, _: self.step(s, offsets), state, None, length=num_steps)


def episode_steps(env_config: env_lib.EnvConfig, seconds: float = 14.0) -> int:
  """Control steps of an expert episode (long enough for the slowest task's primitives)."""
  return int(round(seconds / env_config.ctrl_dt))


@struct.dataclass
class EpisodeResult:
  success: jax.Array           # (B,) bool
  primitives_done: jax.Array   # (B,) int32
  diverged: jax.Array          # (B,) bool


class EpisodeRunner:
  """Batched (vmapped, jitted once) expert episodes; used by the oracle check."""

  def __init__(self, controller: ctl.ControllerConfig = ctl.ControllerConfig(),
               env_config: env_lib.EnvConfig | None = None, seconds: float = 14.0,
               env: env_lib.StretchEnv | None = None):
    self.env = env or env_lib.StretchEnv(env_config or env_lib.EnvConfig())
    self.expert = Expert(self.env, controller)
    self.num_steps = episode_steps(self.env.config, seconds)

    def run(rngs, task_ids, split_ids, goal_error):
      final, _ = jax.vmap(lambda r, t, s: self.expert.rollout(r, t, s, self.num_steps,
                                                              goal_error))(
          rngs, task_ids, split_ids)
      return EpisodeResult(success=self.env.success(final),
                           primitives_done=final.primitive_index, diverged=final.diverged)
    self._run = jax.jit(run)

  def run(self, seed: int, task_ids, split_ids, episode_ids,
          goal_error: float = 0.0) -> EpisodeResult:
    """Episodes `episode_ids` of `seed`; `goal_error` (m) is the keyframes' height-error std
    (0: exact). One compiled program serves every value (it is an argument, not a constant)."""
    if not goal_error >= 0:
      raise ValueError(f"goal_error must be >= 0 m, got {goal_error!r}")
    return jax.device_get(self._run(env_lib.episode_rngs(seed, episode_ids),
                                    jp.asarray(task_ids, jp.int32), jp.asarray(split_ids, jp.int32),
                                    jp.asarray(goal_error, jp.float32)))
