"""Shared test setup: CPU only, the XLA flag that avoids a 2-core deadlock, small compile caches."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
from fsjax import _platform  # noqa: E402,F401

import tempfile  # noqa: E402

import jax  # noqa: E402

# Identical programs compiled by several test modules (an env's reset or step, a tiny model's
# train step) are compiled once per run: MJX programs take tens of seconds to compile here.
# A fresh cache per run keeps every run honest about its compile time.
# Subprocesses (train.py runs) inherit it through JAX_COMPILATION_CACHE_DIR.
os.environ["JAX_COMPILATION_CACHE_DIR"] = (os.environ.get("FSJAX_TEST_XLA_CACHE")
                                           or tempfile.mkdtemp(prefix="fsjax-xla-"))
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import pytest  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def fresh_trace_caches():
  """Each module traces as a fresh process would, so its programs hit the cache above.

  The lowered program of one function depends on what the process traced before it: jax's
  bounded tracing caches decide which inner functions the module shares, and so its hash. Without
  this, a rollout compiled by two modules is compiled twice (minutes on CI).
  """
  jax.clear_caches()
  yield
