"""One script per paper table or figure, plus benchmarks."""
from fsjax import _platform  # noqa: F401
