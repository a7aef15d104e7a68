"""Feature extractors for residual_bench."""
from residual_bench.features.rg import default_xi, rg_tensor  # noqa: F401
