"""The ForceSight network (ViT + text cross-attention + decoders/heads) and the text encoders."""
from fsjax.models.forcesight import (ForceSight, ForceSightOutputs, build_model, init_params,
                                     preprocess, text_encoder_dim)

__all__ = ["ForceSight", "ForceSightOutputs", "build_model", "init_params", "preprocess",
           "text_encoder_dim"]
