"""Evaluation protocol: statistics over paired diffs and the results store.

* :mod:`residual_bench.protocol.stats` -- summaries, normalized diffs, IQM,
  stratified bootstrap intervals, headline numbers.
* :mod:`residual_bench.protocol.store` -- the SQLite results store.
"""

from .stats import (
    DEFAULT_ABS_FLOOR,
    DEFAULT_REL_FLOOR,
    SMALL_N_THRESHOLD,
    Headline,
    Summary,
    harm_rate,
    headline,
    iqm,
    loss_floor,
    normalized_diff,
    small_n_widen,
    stratified_bootstrap_ci,
    summarize,
)
from .store import (
    RUN_ID_FIELDS,
    SCHEMA_VERSION,
    ResultsStore,
    RunAlreadyRecordedError,
    run_id_for,
)

__all__ = [
    # stats
    "DEFAULT_ABS_FLOOR",
    "DEFAULT_REL_FLOOR",
    "SMALL_N_THRESHOLD",
    "Headline",
    "Summary",
    "harm_rate",
    "headline",
    "iqm",
    "loss_floor",
    "normalized_diff",
    "small_n_widen",
    "stratified_bootstrap_ci",
    "summarize",
    # store
    "RUN_ID_FIELDS",
    "SCHEMA_VERSION",
    "ResultsStore",
    "RunAlreadyRecordedError",
    "run_id_for",
]
