"""Representations of the study (phi_t), RG tensors, and the encoders that consume them."""
from residual_bench.features.rg import default_xi, rg_tensor  # noqa: F401
from residual_bench.features.representations import (  # noqa: F401
    BUILTINS, EnvInfo, Representation, RepresentationEnv, channel_layout, list_representations,
    make_representation, register_representation)
