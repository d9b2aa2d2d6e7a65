"""Shared test setup: CPU only, the XLA flag that avoids a 2-core deadlock, small compile caches."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
from fsjax import _platform  # noqa: E402,F401
