"""Weight loaders: AugReg ViT `.npz` (augreg), the original PyTorch release (convert_original)."""
from fsjax.weights.augreg import maybe_load_pretrained  # noqa: F401
