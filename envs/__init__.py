"""Simulated Stretch 3 in MJX: scenes, tasks, RGB-D camera, sensors, controller, expert, rollouts."""
from fsjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)
