"""MuJoCo's C engine as the env's physics: the reference that MJX-JAX and MuJoCo Warp approximate.

    env = mujoco_c.ReferenceEnv(EnvConfig())   # the same reset / step / observe as StretchEnv
    state = jax.jit(jax.vmap(env.reset))(rngs, task_ids, split_ids)

Each env's physics steps run on the host in `mujoco.mj_step` (a `jax.pure_callback`, one env at a
time under `vmap`), on a model with that env's object instances. The callback returns the state,
the kinematics and the sensors of a final `mj_forward`, so everything the env, the expert and the
camera read comes from C. Contacts and constraint rows of the returned `mjx.Data` are not filled.
C computes every contact (MJX's `max_geom_pairs` and `max_contact_points` caps are MJX options)
and its solver stops per env at its tolerance. It is for checking fidelity
(experiments/check_engines.py), not for speed: it runs on the CPU, one env after another.
"""
import copy

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from mujoco import mjx

from envs import env as env_lib
from envs import instances

ENGINES = env_lib.PHYSICS_IMPLS + ("c",)  # MJX-JAX (the default), MuJoCo Warp, MuJoCo C

# State that C integrates (read back after the steps).
_STATE = ("qpos", "qvel", "act", "qacc_warmstart", "time")
# What the env, the expert and the camera read from a forward pass (envs/*.py), from C too.
_DERIVED = ("xpos", "xmat", "xaxis", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat",
            "cam_xpos", "cam_xmat", "sensordata", "qfrc_constraint")
# The model fields that instances.apply_instance overrides per env, and the bounds that follow them.
_INSTANCE = instances.INSTANCE_FIELDS + ("geom_rbound", "geom_aabb")


class ReferenceEnv(env_lib.StretchEnv):
  """StretchEnv whose physics is MuJoCo C's (see the module docstring)."""

  def __init__(self, config: env_lib.EnvConfig = env_lib.EnvConfig()):
    if config.physics_impl != "jax":
      raise ValueError("ReferenceEnv steps MuJoCo C and keeps MJX-JAX's Data layout: "
                       f"use EnvConfig(physics_impl='jax'), got {config.physics_impl!r}")
    super().__init__(config)
    # C culls pairs by the bounds, as Warp does: the instance model carries the instance's.
    self._geom_bounds = instances.GeomBounds(self.mj_model)
    # One scratch model and data: each call sets every field it depends on, so envs share them.
    self._host_model = copy.deepcopy(self.mj_model)
    # On a blow-up (NaN or huge qpos, qvel, qacc) C resets the data to the model's qpos0 and goes
    # on, which would hide it from the env's health check: off, the blow-up stays in the state
    # and the env is flagged diverged, as on MJX.
    self._host_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    # C's mid phase culls a multi-geom body's pairs by bounding boxes compiled from the model's
    # sizes (bvh_aabb), which an instance's larger size outgrows: the task's object, shaped per
    # env, sank 5 mm into the table before its plane contact was tested. MJX has no mid phase.
    self._host_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
    self._host_data = mujoco.MjData(self._host_model)

  def _instance_fields(self, model: mjx.Model) -> tuple:
    return tuple(getattr(model, name) for name in _INSTANCE)

  def _host_steps(self, steps, instance, state, ctrl, mocap_pos, mocap_quat, out_shapes):
    m, d = self._host_model, self._host_data
    for name, value in zip(_INSTANCE, instance):
      getattr(m, name)[:] = np.asarray(value, np.float64).reshape(getattr(m, name).shape)
    mujoco.mj_resetData(m, d)
    for name, value in zip(_STATE, state):
      if name == "time":
        d.time = float(value)
      elif np.size(value):
        getattr(d, name)[:] = np.asarray(value, np.float64).reshape(getattr(d, name).shape)
    d.ctrl[:], d.mocap_pos[:], d.mocap_quat[:] = ctrl, mocap_pos, mocap_quat
    for _ in range(int(steps)):
      mujoco.mj_step(m, d)
    # mj_step leaves the forward pass of its last step, one step behind the integrated qpos: the
    # kinematics and sensors are computed again at the state returned.
    mujoco.mj_forward(m, d)
    with np.errstate(over="ignore"):  # a blown-up state becomes inf in float32: flagged diverged
      return tuple(np.asarray(getattr(d, name), np.float32).reshape(s.shape)
                   for name, s in zip(_STATE + _DERIVED, out_shapes))

  def _physics(self, model: mjx.Model, data: mjx.Data, steps: int) -> mjx.Data:
    state = tuple(getattr(data, name) for name in _STATE)
    out_shapes = tuple(jax.ShapeDtypeStruct(jp.shape(getattr(data, name)), jp.float32)
                       for name in _STATE + _DERIVED)
    out = jax.pure_callback(
        lambda *args: self._host_steps(steps, args[:len(_INSTANCE)],
                                       args[len(_INSTANCE):len(_INSTANCE) + len(_STATE)],
                                       *args[len(_INSTANCE) + len(_STATE):], out_shapes),
        out_shapes, *self._instance_fields(model), *state, data.ctrl, data.mocap_pos,
        data.mocap_quat, vmap_method="sequential")
    return data.replace(**dict(zip(_STATE + _DERIVED, out)))


def engine_env(engine: str, num_envs: int, **config) -> env_lib.StretchEnv:
  """A StretchEnv of `EnvConfig(**config)` for `num_envs` envs on `engine`, one of ENGINES.

  Warp's contact pool is shared by the batch, so its size follows `num_envs`.
  """
  if engine not in ENGINES:
    raise ValueError(f"unknown engine {engine!r}; known engines: {', '.join(ENGINES)}")
  if engine == "c":
    return ReferenceEnv(env_lib.EnvConfig(**config))
  if engine == "warp":
    config = dict(config, warp_max_contacts=env_lib.WARP_CONTACTS_PER_ENV * num_envs)
  return env_lib.StretchEnv(env_lib.EnvConfig(**config, physics_impl=engine))
