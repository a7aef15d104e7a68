"""Evaluation protocol: statistics over paired diffs and the results store.

* :mod:`residual_bench.protocol.stats` -- summaries, normalized diffs, IQM,
  stratified bootstrap intervals, headline numbers.
* :mod:`residual_bench.protocol.store` -- the SQLite results store.
* :mod:`residual_bench.protocol.runner` -- run many specs on Ray (or serially)
  and record them; resume by skipping done runs.
* :mod:`residual_bench.protocol.aggregate` -- per-entry statistics from the store.
* :mod:`residual_bench.protocol.submission` -- ``submission.toml`` manifests.
* :mod:`residual_bench.protocol.leaderboard` -- entry files and the board.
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
from .aggregate import aggregate, canonical_task, regime_of
from .runner import RunSummary, run_local, run_many, spec_run_id
from .submission import (
    Manifest,
    SubmissionError,
    check_complete,
    load_manifest,
    resolve_entry_point,
    run_specs,
    validate_manifest,
)
from .leaderboard import (
    build_entry,
    parse_board,
    read_entries,
    render_board,
    verify_entry,
    write_entry,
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
    # runner
    "RunSummary",
    "run_local",
    "run_many",
    "spec_run_id",
    # aggregate
    "aggregate",
    "canonical_task",
    "regime_of",
    # submission
    "Manifest",
    "SubmissionError",
    "check_complete",
    "load_manifest",
    "resolve_entry_point",
    "run_specs",
    "validate_manifest",
    # leaderboard
    "build_entry",
    "parse_board",
    "read_entries",
    "render_board",
    "verify_entry",
    "write_entry",
]
