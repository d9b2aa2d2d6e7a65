"""The card's two ceilings, measured: bf16 matmul rate and device-to-device copy bandwidth.

Command (GPU): python -m experiments.bench_roofline
Copy bandwidth counts bytes read plus bytes written.
"""
from fsjax import _platform  # noqa: F401

import jax
import jax.numpy as jnp
from absl import app, flags

from experiments import bench_common as bc

_N = flags.DEFINE_integer("n", 8192, "Matmul size (n x n x n).")
_COPY_MB = flags.DEFINE_integer("copy_mb", 2048, "Bytes copied per call, MiB.")


def main(argv):
  del argv
  n = _N.value
  k1, k2 = jax.random.split(jax.random.PRNGKey(0))
  a = jax.random.normal(k1, (n, n), jnp.bfloat16)
  b = jax.random.normal(k2, (n, n), jnp.bfloat16)
  matmul = jax.jit(lambda a, b: a @ b)
  holder = {}
  sec = bc.time_calls(lambda: holder.update(out=matmul(a, b)),
                      lambda: jax.block_until_ready(holder["out"]), steps=20, warmup=3)
  tflops = 2 * n ** 3 / sec / 1e12
  x = jax.random.normal(k1, (_COPY_MB.value * 2 ** 20 // 4,), jnp.float32)
  copy = jax.jit(lambda x: x * 1.0001)
  sec_copy = bc.time_calls(lambda: holder.update(out=copy(x)),
                           lambda: jax.block_until_ready(holder["out"]), steps=20, warmup=3)
  gbs = 2 * x.nbytes / sec_copy / 1e9
  print(bc.markdown_table(["card", f"bf16 matmul {n}^3 TFLOP/s", "copy GB/s (read+write)"],
                          [[jax.devices()[0].device_kind, f"{tflops:.0f}", f"{gbs:.0f}"]]))


if __name__ == "__main__":
  app.run(main)
