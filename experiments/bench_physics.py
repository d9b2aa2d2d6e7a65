r"""Physics-only throughput of the task scene against batch size and the solver's iteration caps.

GPU:        python experiments/bench_physics.py --batches=4096,8192 --solvers=6:6,6:4,6:3,6:2
MJX-Warp:   python experiments/bench_physics.py --impls=jax,warp --batches=4096,8192 --solvers=6:6
CPU smoke:  .venv/bin/python experiments/bench_physics.py --batches=4 --solvers=6:6,6:2 --steps=2

One env-step is `env.step` with `Command.hold` (the env's `EnvConfig.substeps` physics steps), as
bench_rollout's physics-only stage; physics steps/s = env-steps/s x substeps. The states are the
ten tasks' reset states (seen split, settled with the default solver), tiled to each batch, so
parked objects rest on the table and held objects are in the pads, as in a rollout.

`--solvers` lists `iterations:ls_iterations` pairs (EnvConfig.solver_iterations and
ls_iterations). Under `vmap` MJX's solver loop runs until the slowest env of the batch has
converged, and each iteration's line search runs all its `ls_iterations` (a scan whose early exit
becomes a select), so on a large batch both caps are costs. Each pair's program starts from the
same states; the table gives its largest qpos difference from the first pair's after the same
steps (a fidelity hint only: `experiments/check_solver.py` runs whole expert episodes).

`--impls` adds MuJoCo Warp (`EnvConfig.physics_impl="warp"`, needs warp-lang): each (impl, pair)
is one row; Warp's rows also give the largest contacts and constraint rows of one env, to size its
buffers (`EnvConfig.warp_max_contacts` is the batch's pool, set here to
`env.WARP_CONTACTS_PER_ENV` per env).
"""
import os
import pathlib
import platform
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from fsjax import _platform  # noqa: E402,F401  (XLA flags before jax)

from absl import app  # noqa: E402
from absl import flags  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jp  # noqa: E402
import numpy as np  # noqa: E402

from envs import env as env_lib  # noqa: E402
from envs import mujoco_c  # noqa: E402
from envs import tasks  # noqa: E402
from experiments import bench_common as bc  # noqa: E402

_BATCHES = flags.DEFINE_list("batches", ["1024", "4096", "8192"], "env batch sizes")
_SOLVERS = flags.DEFINE_list("solvers", ["6:6", "6:4", "6:3"],
                             "iterations:ls_iterations pairs; the first is the reference")
_STEPS = flags.DEFINE_integer("steps", 20, "env-steps per timed scan")
_REPEATS = flags.DEFINE_integer("repeats", 3, "timed windows (median)")
_TRACE = flags.DEFINE_list("trace_batches", [], "batches whose programs are also traced "
                           "(jax.profiler): device time per op and category")
_SEED = flags.DEFINE_integer("seed", 0, "reset seed")
_IMPLS = flags.DEFINE_list("impls", ["jax"], f"physics engines ({', '.join(env_lib.PHYSICS_IMPLS)})")


def task_states(env, seed: int):
  """The ten tasks' reset states (seen split), one per task."""
  n = tasks.NUM_TASKS
  return jax.jit(jax.vmap(env.reset))(env_lib.episode_rngs(seed, np.arange(n)),
                                      jp.arange(n, dtype=jp.int32), jp.zeros(n, jp.int32))


def tile(state, batch: int):
  """The states repeated to `batch` envs."""
  return bc.take_envs(state, jp.asarray(np.arange(batch) % tasks.NUM_TASKS))


def warp_buffer_use(state) -> str:
  """Contacts per env (the pool over the batch) and the largest env's constraint rows."""
  impl = state.data._impl  # pylint: disable=protected-access
  batch = state.data.qpos.shape[0]
  return (f"{int(np.asarray(impl.nacon).max()) / batch:.1f} contacts per env (pool), "
          f"{int(np.asarray(impl.nefc).max())} rows (largest env)")


def main(argv):
  del argv
  batches = [int(b) for b in _BATCHES.value]
  try:
    solvers = bc.parse_solvers(_SOLVERS.value)
  except ValueError as e:
    raise app.UsageError(f"--solvers: {e}") from e
  impls = _IMPLS.value
  for impl in impls:
    if impl not in env_lib.PHYSICS_IMPLS:
      raise app.UsageError(f"--impls: {impl!r} is not one of {env_lib.PHYSICS_IMPLS}")
  dev = jax.devices()[0]
  print(f"device: {dev.device_kind} ({jax.default_backend()}), host {platform.machine()}, "
        f"{os.cpu_count()} cpus, jax {jax.__version__}", flush=True)
  # One Warp contact pool size for every program: the reset states' pool travels with them into
  # each batch (bc.take_envs), and it must hold the ten-task reset batch too.
  make_env = lambda impl, **kw: mujoco_c.engine_env(
      impl, max(batches + [tasks.NUM_TASKS]), image_height=16, image_width=16, **kw)
  envs = {(impl, pair): make_env(impl, solver_iterations=pair[0], ls_iterations=pair[1])
          for impl in impls for pair in solvers}
  substeps = envs[impls[0], solvers[0]].config.substeps
  # Each engine settles its own reset states: Warp's Data is not MJX-JAX's.
  states = {impl: jax.block_until_ready(task_states(make_env(impl), _SEED.value))
            for impl in impls}
  rows = []
  for batch in batches:
    reference = None
    for impl, pair in envs:
      s0 = tile(states[impl], batch)
      exe = jax.jit(bc.hold_physics_program(envs[impl, pair], _STEPS.value)).lower(s0).compile()
      holder = [None]

      def call(exe=exe):
        holder[0] = exe(s0)

      sync = lambda: jax.block_until_ready(holder[0])
      seconds = bc.time_calls(call, sync, 1, 1, _REPEATS.value)
      qpos = np.asarray(holder[0].data.qpos)
      finite = bool(np.isfinite(qpos).all())
      reference = qpos if reference is None else reference
      rate = batch * _STEPS.value / seconds
      diverged = int(np.asarray(holder[0].diverged).sum())
      rows.append([batch, impl, f"{pair[0]}:{pair[1]}", f"{rate:,.0f}", f"{rate * substeps:,.0f}",
                   f"{1e3 * seconds / (_STEPS.value * substeps):.2f}",
                   f"{np.abs(qpos - reference).max():.1e}" if finite else "non-finite",
                   diverged, warp_buffer_use(holder[0]) if impl == "warp" else "-"])
      print("| " + " | ".join(map(str, rows[-1])) + " |", flush=True)
      if str(batch) in _TRACE.value:
        from experiments import device_profile  # pylint: disable=g-import-not-at-top
        device_profile.print_profile(
            f"physics only, {impl}, batch {batch}, solver {pair[0]}:{pair[1]}, "
            f"{_STEPS.value} env-steps",
            device_profile.profile(call, sync, steps=1, hlo_text=exe.as_text()))
      del exe
  print(f"\nPhysics only ({substeps} physics steps per env-step, {_STEPS.value} env-steps per "
        f"call), card={bc.card_name()} ({dev.device_kind})")
  print(bc.markdown_table(["batch", "engine", "iterations:ls", "env-steps/s", "physics steps/s",
                           "ms per physics step", "max |qpos - first row's|", "diverged envs",
                           "Warp buffers"], rows))


if __name__ == "__main__":
  app.run(main)
