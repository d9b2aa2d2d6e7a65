"""The persistent XLA compilation cache that every command line turns on.

A rollout program (render, model, controller and MJX physics in one scan) or a ViT-L step takes
minutes to compile on a CPU host. With the cache on disk, a rerun, a resumed run, another variant
of the same architecture or the next DAgger round loads the compiled program instead.

Each command calls `define_flag()` with its flags and `enable()` at the start of its main.
"""
import os

from absl import flags

DEFAULT_DIR = "~/.cache/fsjax/xla"
FLAG = "compilation_cache"
ENV = "JAX_COMPILATION_CACHE_DIR"


def define_flag() -> None:
  """Defines --compilation_cache, once however many of a process's commands ask for it."""
  if FLAG in flags.FLAGS:
    return
  flags.DEFINE_string(
      FLAG, DEFAULT_DIR,
      "Persistent XLA compilation cache ('' = off); a rerun skips most compile time. The "
      f"{ENV} environment variable, when set, wins.")


def enable(path=None) -> str:
  """Turns the cache on in `path` (None: the flag's value, or the default where the flags are not
  defined or parsed); the environment variable wins over both. Returns the folder, '' when off."""
  if path is None:
    defined = FLAG in flags.FLAGS and flags.FLAGS.is_parsed()
    path = flags.FLAGS[FLAG].value if defined else DEFAULT_DIR
  cache = os.environ.get(ENV) or os.path.expanduser(path)
  if cache:
    import jax  # pylint: disable=g-import-not-at-top
    jax.config.update("jax_compilation_cache_dir", cache)
    # Cache even quick compiles: eager init and the metrics run many small ones on each start.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  return cache
