"""Representations of the study (phi_t), RG tensors, and the encoders that consume them.

Module map: ``channels`` (EnvInfo, channel sets, pair rules), ``blocks`` (the
feature-block table), ``state`` (the Representation's causal window),
``registry`` (built-in and registered representations), ``env``
(RepresentationEnv), ``rg`` (the RG tensor), ``encoders`` (networks per block);
``representations`` re-exports the public names of the first five.
"""
from residual_bench.features.rg import default_xi, rg_pair_entries, rg_tensor  # noqa: F401
from residual_bench.features.representations import (  # noqa: F401
    BLOCKS, BUILTINS, FLAT_RG_KERNELS, EnvInfo, FeatureBlock, Representation, RepresentationEnv, channel_layout,
    flat_rg_kernel, list_representations, make_representation, register_representation, validate_representation)
