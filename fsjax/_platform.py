"""Process-level XLA settings that must be in place before jax is imported.

jaxlib 0.10 on small CPU hosts can deadlock in batched Cholesky (MJX at batch >= 32) under the
concurrency-optimised scheduler, so every entry point turns it off. The flag is CPU-only and
harmless on GPU.
"""
import os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def configure_xla_flags() -> None:
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_cpu_enable_concurrency_optimized_scheduler" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()


configure_xla_flags()
