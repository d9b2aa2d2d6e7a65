r"""Simulator throughput: MJX physics steps/s and ray-cast RGB-D frames/s at several batch sizes.

  .venv/bin/python experiments/bench_sim.py --batches=1,4 --steps=20      # CPU, about a minute
  python experiments/bench_sim.py --batches=1,64,1024 --steps=200         # GPU

Physics: `jax.vmap(mjx.step)` over the batch inside a `lax.scan` of --steps steps, timed after a
warm-up call (compile excluded). Rendering: `jax.vmap(RayCamera.render)` at --image_size. Runs on
the project scene (envs/scene.py at its first keyframe) and
falls back to the reference Stretch scene while the project's is missing. Results go to stdout as
a table; paste them into experiments/PERF.md with the date and the machine.

`--expert_batches=10,5` adds the contact-rich rate: task resets (the ten tasks in turn), then the
scripted expert's 40-step chunks (controller + `EnvConfig.substeps` physics steps each, pads on
objects and fixtures), as the dataset generator runs them; `--solver_iterations` and
`--ls_iterations` set the solver's iterations for that table. `--max_geom_pairs` (MJX's broad
phase) and `--max_contact_points` (contacts kept for the solver) set the contact caps for both
tables (default: EnvConfig's; -1: no cap). Compile time is excluded.
"""
import os
import pathlib
import platform
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from fsjax import _platform  # noqa: E402,F401  (XLA flags before jax)

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jp  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402

from envs import camera as camera_lib  # noqa: E402

_BATCHES = flags.DEFINE_string("batches", "", "comma-separated batch sizes; default 1,64,1024 on "
                               "an accelerator and 1,4 on CPU")
_STEPS = flags.DEFINE_integer("steps", 0, "physics steps per timed call (0: 200 on GPU, 20 on CPU)")
_FRAMES = flags.DEFINE_integer("frames", 3, "timed render calls per batch size")
_IMAGE = flags.DEFINE_integer("image_size", 112, "square render size (pixels)")
_SCENE = flags.DEFINE_string("scene", "", "MJCF path; '' = the project scene (reference fallback)")
_EXPERT = flags.DEFINE_string("expert_batches", "", "batch sizes of the scripted-expert table "
                              "('' = skip it)")
_ITERATIONS = flags.DEFINE_integer("solver_iterations", 6, "solver iterations (expert table)")
_LS_ITERATIONS = flags.DEFINE_integer("ls_iterations", 0, "line-search iterations per solver "
                                      "iteration (expert table; 0: as many)")
_MAX_PAIRS = flags.DEFINE_integer("max_geom_pairs", None, "MJX broad phase: candidate pairs per "
                                  "collision function (-1: all; default: EnvConfig's)")
_MAX_POINTS = flags.DEFINE_integer("max_contact_points", None, "contacts kept for the solver, the "
                                   "most penetrating (-1: all; default: EnvConfig's)")

_REFERENCE = pathlib.Path("/work/shared/reference/stretch3_mjx_scene.xml")


def load_scene(size: int):
  """(mj_model, mjx_model, one mjx_data, camera, scene name) for the benchmark.

  States come from the model's first keyframe (or qpos0): task resets would add another MJX
  compile, which on CPU costs more than the whole measurement.
  """
  if _SCENE.value:
    return _build(mujoco.MjModel.from_xml_path(_SCENE.value), _SCENE.value, size)
  try:
    from envs import scene
    from envs import stretch_constants as sc
    model = scene.load_mj_model(**contact_caps())
    return _build(model, "envs/assets/scene.xml", size, sc.CAMERA,
                  dict(geomgroup=sc.RENDER_GEOM_GROUPS, exclude_bodies=sc.CAMERA_EXCLUDE_BODIES))
  except (ImportError, AttributeError, ValueError, KeyError, OSError) as e:
    print(f"project scene unavailable ({type(e).__name__}: {e}); using the reference scene")
  return _build(mujoco.MjModel.from_xml_path(str(_REFERENCE)), str(_REFERENCE), size)


def contact_caps() -> dict:
  from experiments import bench_common  # pylint: disable=g-import-not-at-top
  return bench_common.contact_caps(_MAX_PAIRS, _MAX_POINTS)


def _contacts(mj_model) -> str:
  from envs import scene  # pylint: disable=g-import-not-at-top
  return (f"{scene.collision_pairs(mj_model)} candidate pairs, {scene.contact_slots(mj_model)} "
          f"contacts solved per step")


def _build(mj_model, name, size, camera=None, camera_kwargs=None):
  mj_data = mujoco.MjData(mj_model)
  if mj_model.nkey:
    mujoco.mj_resetDataKeyframe(mj_model, mj_data, 0)
  mujoco.mj_forward(mj_model, mj_data)
  if camera is None:
    has_d405 = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, "d405") >= 0
    camera = "d405" if has_d405 else mj_model.camera(0).name
  cam = camera_lib.RayCamera(mj_model, camera, size, size, **(camera_kwargs or {}))
  return mj_model, mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data), cam, name


def _timed(fn, *args, repeats: int):
  jax.block_until_ready(fn(*args))  # compile + warm-up
  start = time.perf_counter()
  for _ in range(repeats):
    out = fn(*args)
  jax.block_until_ready(out)
  return (time.perf_counter() - start) / repeats


def main(argv):
  del argv
  on_cpu = jax.default_backend() == "cpu"
  batches = [int(b) for b in (_BATCHES.value or ("1,4" if on_cpu else "1,64,1024")).split(",")]
  steps = _STEPS.value or (20 if on_cpu else 200)
  size = _IMAGE.value
  mj_model, mx, d0, cam, scene_name = load_scene(size)

  @jax.jit
  def physics(d):
    def body(d, _):
      return jax.vmap(mjx.step, in_axes=(None, 0))(mx, d), None
    return jax.lax.scan(body, d, None, length=steps)[0]

  render = jax.jit(jax.vmap(cam.render, in_axes=(None, 0)))

  device = jax.devices()[0]
  print(f"scene: {scene_name}  ngeom={mj_model.ngeom} nbody={mj_model.nbody} "
        f"dt={mj_model.opt.timestep}  image {size}x{size}  {_contacts(mj_model)}")
  print(f"device: {device.device_kind} ({jax.default_backend()}), host: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cpus")
  print(f"{'batch':>6} {'physics steps/s':>16} {'env-steps/s':>12} {'frames/s':>10} "
        f"{'ms/frame-batch':>15}")
  for b in batches:
    batch = jax.tree_util.tree_map(lambda x: jp.broadcast_to(x, (b,) + x.shape), d0)
    step_time = _timed(physics, batch, repeats=1)
    frame_time = _timed(render, mx, batch, repeats=_FRAMES.value)
    print(f"{b:>6} {steps / step_time:>16.1f} {b * steps / step_time:>12.1f} "
          f"{b / frame_time:>10.1f} {1e3 * frame_time:>15.2f}", flush=True)
  if _EXPERT.value:
    expert_rates([int(b) for b in _EXPERT.value.split(",")], size, _ITERATIONS.value,
                 _LS_ITERATIONS.value)


def expert_rates(batches, image_size: int, iterations: int, ls_iterations: int = 0):
  """Prints env physics steps/s of scripted-expert episodes (contacts) per batch size."""
  from envs import env as env_lib  # pylint: disable=g-import-not-at-top
  from envs import expert as expert_lib  # pylint: disable=g-import-not-at-top
  from envs import generate  # pylint: disable=g-import-not-at-top
  from envs import tasks  # pylint: disable=g-import-not-at-top
  steps = generate.CHUNK_STEPS  # control steps per timed call, as the generator runs them
  env = env_lib.StretchEnv(env_lib.EnvConfig(image_height=image_size, image_width=image_size,
                                             solver_iterations=iterations,
                                             ls_iterations=ls_iterations,
                                             **contact_caps()))
  expert = expert_lib.Expert(env)
  reset = jax.jit(jax.vmap(env.reset))
  chunk = jax.jit(jax.vmap(lambda s: jax.lax.scan(lambda s, _: expert.step(s), s, None,
                                                  length=steps)[0]))
  print(f"\nscripted expert, {env.config.substeps} substeps per control step, {iterations} "
        f"solver iterations x {env.mj_model.opt.ls_iterations} line-search iterations, "
        f"{_contacts(env.mj_model)}")
  print(f"{'batch':>6} {'s per chunk':>12} {'env physics steps/s':>20}")
  for b in batches:
    ids = jp.arange(b)
    state = reset(env_lib.episode_rngs(0, ids),
                  ids % tasks.NUM_TASKS, jp.zeros(b, jp.int32))
    state = jax.block_until_ready(chunk(state))  # compile and the approach
    start = time.perf_counter()
    for _ in range(3):
      state = chunk(state)
    jax.block_until_ready(state)
    seconds = (time.perf_counter() - start) / 3
    print(f"{b:>6} {seconds:>12.2f} {b * steps * env.config.substeps / seconds:>20.1f}",
          flush=True)


if __name__ == "__main__":
  app.run(main)
