"""The residual's observation maps phi_t: every representation of the study.

This module re-exports the public names of the pieces, one idea per file:

* :mod:`residual_bench.features.channels` -- what a representation is told about
  the env (:class:`EnvInfo`), channel sets and names, pair rules;
* :mod:`residual_bench.features.blocks` -- the feature blocks, one table with
  declared output sizes (:data:`BLOCKS`), and the oracle vector;
* :mod:`residual_bench.features.state` -- the representation state (the causal
  window, :class:`Representation`);
* :mod:`residual_bench.features.registry` -- built-in and third-party
  representations (:data:`BUILTINS`, :func:`register_representation`, ...);
* :mod:`residual_bench.features.env` -- the env wrapper :class:`RepresentationEnv`.
"""

from residual_bench.features.blocks import (  # noqa: F401
    BLOCKS, FLAT_RG_KERNELS, ORACLE_MODES, BlockContext, BlockInputs, FeatureBlock, current_flat_rg_kernel,
    feature_plan, flat_rg_kernel, oracle_dim, oracle_vector)
from residual_bench.features.channels import (  # noqa: F401
    CHANNEL_SETS, EnvInfo, action_pairs, channel_layout, obs_pairs)
from residual_bench.features.env import RepresentationEnv  # noqa: F401
from residual_bench.features.registry import (  # noqa: F401
    BUILTINS, list_representations, make_representation, register_representation, validate_representation)
from residual_bench.features.state import (  # noqa: F401
    HISTORY, KEEP, NUM_DEPTHS, SEQ_LEN, SEQ_STRIDE, WINDOW, Representation)
