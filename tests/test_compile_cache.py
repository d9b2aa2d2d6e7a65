"""The command lines' persistent compilation cache: where it goes, what wins, and that it is used."""
import os
import subprocess
import sys

from absl import flags

from fsjax import compile_cache

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A fresh process compiles one program with the cache enabled at the path given, then prints the
# folder enable() chose.
_COMPILE = """
import sys
import jax, jax.numpy as jnp
from fsjax import compile_cache
print("cache=" + compile_cache.enable(sys.argv[1]))
jax.jit(lambda x: jnp.sin(x) * 2 + 1)(jnp.arange(3.0)).block_until_ready()
"""


def _run(path, env_cache=None):
  env = {k: v for k, v in os.environ.items() if k != compile_cache.ENV}
  if env_cache is not None:
    env[compile_cache.ENV] = os.fspath(env_cache)
  out = subprocess.run([sys.executable, "-c", _COMPILE, os.fspath(path)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  return out.stdout.strip().splitlines()[-1].removeprefix("cache=")


def test_enable_writes_compiled_programs_to_the_folder_and_the_environment_wins(tmp_path):
  given, from_env = tmp_path / "given", tmp_path / "env"
  assert _run(given) == os.fspath(given)
  assert any(given.iterdir())  # the jitted program, even a quick one
  assert _run(given / "unused", env_cache=from_env) == os.fspath(from_env)
  assert any(from_env.iterdir()) and not (given / "unused").exists()
  assert _run("") == ""  # off


def test_define_flag_is_defined_once_with_the_default():
  compile_cache.define_flag()
  compile_cache.define_flag()  # a second command of the same process asks again
  assert flags.FLAGS[compile_cache.FLAG].default == compile_cache.DEFAULT_DIR
