"""fsjax: ForceSight in JAX/Flax."""
from fsjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)
