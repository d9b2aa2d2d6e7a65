"""Shared test setup: CPU only, the XLA flag that avoids a 2-core deadlock, small compile caches."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
from fsjax import _platform  # noqa: E402,F401

import tempfile  # noqa: E402

import jax  # noqa: E402

# Identical programs compiled by several test modules (an env's reset or step, a tiny model's
# train step) are compiled once per run: MJX programs take tens of seconds to compile here. A
# fresh cache per run keeps every run honest about its compile time. The pytest-xdist workers of
# one run share it (their run id names it), so a program one worker compiled is a hit for the
# other; a size cap turns on jax's LRU cache, whose reads and writes take a file lock, so the two
# processes never read a half-written entry. Subprocesses (train.py runs) inherit both settings.
# The run removes its cache as it ends (FSJAX_TEST_XLA_CACHE's folder is kept).
_KEPT_CACHE = os.environ.get("FSJAX_TEST_XLA_CACHE")  # a folder to reuse across runs
_RUN_ID = os.environ.get("PYTEST_XDIST_TESTRUNUID")
_MADE_HERE = None  # a cache folder of this process alone, removed as its session ends


def _shared_cache(run_id: str) -> str:
  return os.path.join(tempfile.gettempdir(), f"fsjax-xla-{run_id}")


if _KEPT_CACHE:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _KEPT_CACHE
elif _RUN_ID:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _shared_cache(_RUN_ID)
else:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _MADE_HERE = tempfile.mkdtemp(prefix="fsjax-xla-")
os.makedirs(os.environ["JAX_COMPILATION_CACHE_DIR"], exist_ok=True)
os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(16 << 30)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_compilation_cache_max_size",
                  int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"]))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import shutil  # noqa: E402
import uuid  # noqa: E402

import pytest  # noqa: E402


def pytest_configure(config):
  """The xdist controller names the run itself, so that it knows the folder its workers share."""
  if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
    return
  if getattr(config.option, "testrunuid", None) is None:
    config.option.testrunuid = uuid.uuid4().hex
  config.fsjax_shared_cache = _shared_cache(config.option.testrunuid)


def pytest_sessionfinish(session):
  """The run's caches go when it ends (the controller's session ends after its workers')."""
  if hasattr(session.config, "workerinput") or _KEPT_CACHE:
    return
  for folder in (_MADE_HERE, getattr(session.config, "fsjax_shared_cache", None)):
    if folder:
      shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def fresh_trace_caches():
  """Each module traces as a fresh process would, so its programs hit the cache above.

  The lowered program of one function depends on what the process traced before it: jax's
  bounded tracing caches decide which inner functions the module shares, and so its hash. Without
  this, a rollout compiled by two modules is compiled twice (minutes on CI).
  """
  jax.clear_caches()
  yield


# One env and one reset batch of all ten tasks, shared by test_env and test_expert: each reset
# program takes a minute or more to compile on CI, and the batch takes seconds to settle.
ALL_TASKS_IMAGE = (24, 32)  # height, width: not square, so a swapped axis shows
# The reset runs in chunks of this many envs: the program of the default EnvConfig at batch 2
# is also the one that test_generate's generator and test_rollout's and test_table2's two-env
# rollouts compile (a reset does not render, so the image size leaves its program unchanged).
# One compile serves all four modules of a process through its persistent cache.
RESET_CHUNK = 2


@pytest.fixture(scope="session")
def all_tasks_env():
  from envs import env as env_lib  # pylint: disable=g-import-not-at-top
  height, width = ALL_TASKS_IMAGE
  return env_lib.StretchEnv(env_lib.EnvConfig(image_height=height, image_width=width))


@pytest.fixture(scope="session")
def all_tasks_start(all_tasks_env):
  """Task i in env i, seen and unseen instances alternating."""
  import jax.numpy as jp  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from envs import tasks  # pylint: disable=g-import-not-at-top
  n = tasks.NUM_TASKS
  assert n % RESET_CHUNK == 0, n
  rngs = jax.random.split(jax.random.PRNGKey(0), n)
  task_ids, splits = np.arange(n, dtype=np.int32), np.arange(n, dtype=np.int32) % 2
  reset = jax.jit(jax.vmap(all_tasks_env.reset))
  chunks = [reset(rngs[i:i + RESET_CHUNK], jp.asarray(task_ids[i:i + RESET_CHUNK]),
                  jp.asarray(splits[i:i + RESET_CHUNK])) for i in range(0, n, RESET_CHUNK)]
  return jax.tree_util.tree_map(lambda *x: jp.concatenate(x), *chunks)
