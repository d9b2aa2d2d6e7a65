"""Runs a script on several CPU devices, in a process of its own: jax fixes the device count
when it starts, and the other tests run on one."""
import os
import subprocess
import sys


def run_on_cpu_devices(script: str, count: int = 2, timeout: int = 600) -> str:
  """The stdout of `script` under python with `count` CPU devices; fails with its stderr."""
  env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
             + f" --xla_force_host_platform_device_count={count}")
  proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                        timeout=timeout)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return proc.stdout
