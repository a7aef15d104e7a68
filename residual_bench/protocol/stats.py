"""Statistics for the residual-RL benchmark.

Every result in the benchmark is a *paired difference*::

    diff = R(expert + residual) - R(expert)

measured on the same task and the same evaluation seed.  For one training run
(one training seed) and one task, the cell value is the mean of the paired
differences over that task's evaluation episodes.  A set of results is therefore
a ``runs x tasks`` matrix of cells, the layout rliable uses (``n_runs`` rows,
``n_tasks`` columns).

This module holds pure, seeded functions over such matrices (numpy + scipy only):

* :func:`summarize` -- n, mean, sd, se and a Student-t 95 % interval of a sample.
* :func:`loss_floor` / :func:`normalized_diff` -- the diff as a fraction of the
  return the perturbation took away from the expert, with a floor on the
  denominator so that tasks whose perturbation costs (almost) nothing do not
  blow the ratio up.
* :func:`iqm` -- interquartile mean, exactly as rliable defines it.
* :func:`stratified_bootstrap_ci` -- rliable's stratified bootstrap over runs
  (runs resampled with replacement independently within each task), percentile
  interval.
* :func:`small_n_widen` -- the small-sample correction used by the headline.
* :func:`headline` -- the headline number of an entry: IQM of normalized diffs,
  its (corrected) interval, the harm rate, and whether it is provisional.
* :func:`difference_ci` -- the gap between two entries' statistics on the same
  tasks, with a stratified-bootstrap interval (each entry's runs resampled
  independently within each task): whether one rank is separated from the next.
* :func:`sign_test` -- whether paired differences lean to one side of 0 (exact
  two-sided binomial sign test over the nonzero ones): how ``verify`` tells a
  re-run made on another CPU (chaotic, symmetric) from stored returns that are
  systematically off.

Conventions: inputs must be finite (a NaN or inf raises ``ValueError`` instead of
silently propagating); results that are undefined for the sample size (an sd of
one value, an interval from one run) are ``nan``, never a warning or an error.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np
import scipy.stats

__all__ = [
    "Summary",
    "summarize",
    "DEFAULT_ABS_FLOOR",
    "DEFAULT_REL_FLOOR",
    "loss_floor",
    "normalized_diff",
    "iqm",
    "stratified_bootstrap_ci",
    "SMALL_N_THRESHOLD",
    "small_n_widen",
    "Headline",
    "headline",
    "harm_rate",
    "Difference",
    "difference_ci",
    "SignTest",
    "sign_test",
]

#: Absolute floor on the denominator of :func:`normalized_diff` (return units).
DEFAULT_ABS_FLOOR = 1.0
#: Relative floor on the denominator of :func:`normalized_diff`: 5 % of |R_clean|.
DEFAULT_REL_FLOOR = 0.05
#: With fewer runs than this the bootstrap interval is widened and flagged
#: provisional (see :func:`small_n_widen`).
SMALL_N_THRESHOLD = 5


def _finite_array(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(a)):
        bad = a[~np.isfinite(a)].ravel()[0]
        raise ValueError(f"{name} must be finite, got {float(bad)!r}")
    return a


# --------------------------------------------------------------------------- #
# Descriptive summary
# --------------------------------------------------------------------------- #


@dataclasses.dataclass(frozen=True)
class Summary:
    """Descriptive summary of a sample.

    ``sd`` uses ddof=1, ``se = sd / sqrt(n)``, and the 95 % interval is
    ``mean -/+ t.ppf(0.975, n - 1) * se``.  For ``n == 1`` the mean is the value
    and ``sd``, ``se``, ``ci95_low``, ``ci95_high`` are ``nan``; for ``n == 0``
    everything but ``n`` is ``nan``.
    """

    n: int
    mean: float
    sd: float
    se: float
    ci95_low: float
    ci95_high: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def summarize(values) -> Summary:
    """Summarize a 1-D sample (any array-like; it is flattened).

    Raises ``ValueError`` on non-finite values.  See :class:`Summary` for the
    n = 0 / n = 1 conventions (nan, no warnings).
    """
    a = _finite_array(values, "values").ravel()
    n = int(a.size)
    nan = float("nan")
    if n == 0:
        return Summary(0, nan, nan, nan, nan, nan)
    mean = float(np.mean(a))
    if n == 1:
        return Summary(1, mean, nan, nan, nan, nan)
    sd = float(np.std(a, ddof=1))
    se = sd / math.sqrt(n)
    half = float(scipy.stats.t.ppf(0.975, n - 1)) * se
    return Summary(n, mean, sd, se, mean - half, mean + half)


# --------------------------------------------------------------------------- #
# Normalization
# --------------------------------------------------------------------------- #


def loss_floor(r_clean, abs_floor: float = DEFAULT_ABS_FLOOR,
               rel_floor: float = DEFAULT_REL_FLOOR):
    """The denominator floor rule: ``max(abs_floor, rel_floor * |r_clean|)``.

    Vectorised over ``r_clean``; returns a float for scalar input.
    """
    if abs_floor <= 0 or rel_floor < 0:
        raise ValueError(
            f"need abs_floor > 0 and rel_floor >= 0, got {abs_floor}, {rel_floor}")
    rc = _finite_array(r_clean, "r_clean")
    out = np.maximum(abs_floor, rel_floor * np.abs(rc))
    return float(out) if out.ndim == 0 else out


def normalized_diff(diff, r_clean, r_task, floor=None, *,
                    abs_floor: float = DEFAULT_ABS_FLOOR,
                    rel_floor: float = DEFAULT_REL_FLOOR):
    """Fraction of the perturbation's loss that the residual recovers.

    ``diff / max(r_clean - r_task, floor)`` where ``r_clean`` is the expert's
    return on the unperturbed task, ``r_task`` the expert's return on the
    perturbed task and ``diff = R(expert+residual) - R(expert)`` on the
    perturbed task.  1.0 means the whole loss is recovered, 0 no change,
    negative values harm.

    ``floor`` defaults to the documented rule :func:`loss_floor`:
    ``max(abs_floor, rel_floor * |r_clean|)`` (defaults 1.0 and 5 % of the
    clean return), so that a perturbation that costs (almost) nothing -- or
    even helps the expert -- does not blow the ratio up.  An explicit ``floor``
    (scalar or array, > 0) overrides the rule.  All arguments broadcast; a
    float is returned when every input is scalar.
    """
    d = _finite_array(diff, "diff")
    rc = _finite_array(r_clean, "r_clean")
    rt = _finite_array(r_task, "r_task")
    if floor is None:
        fl = np.asarray(loss_floor(rc, abs_floor, rel_floor), dtype=float)
    else:
        fl = _finite_array(floor, "floor")
        if np.any(fl <= 0):
            raise ValueError("floor must be > 0")
    out = d / np.maximum(rc - rt, fl)
    return float(out) if out.ndim == 0 else out


# --------------------------------------------------------------------------- #
# Aggregates and bootstrap
# --------------------------------------------------------------------------- #


def iqm(x) -> float:
    """Interquartile mean as in rliable: ``scipy.stats.trim_mean(x, 0.25)`` over
    the flattened array.

    trim_mean drops ``int(0.25 * n)`` values from each end (no interpolation of
    fractional cuts) and averages the rest.
    """
    a = np.asarray(x, dtype=float).ravel()
    return float(scipy.stats.trim_mean(a, proportiontocut=0.25, axis=None))


def _scores_matrix(scores, name="scores") -> np.ndarray:
    a = _finite_array(scores, name)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(
            f"{name} must be a non-empty 2-D (runs x tasks) array, got shape {a.shape}")
    return a


def stratified_bootstrap_ci(scores, statistic: Callable = iqm, n_boot: int = 2000,
                            seed: int = 0, alpha: float = 0.05):
    """Stratified-bootstrap percentile interval of ``statistic(scores)``.

    ``scores`` is ``n_runs x n_tasks``.  Each replicate resamples the runs with
    replacement independently within each task (column) -- rliable's
    ``StratifiedBootstrap`` over runs per task -- and evaluates ``statistic`` on
    the resampled matrix.  The interval is the percentile interval
    ``[alpha/2, 1 - alpha/2]`` of the replicates (``np.percentile``, linear).

    Randomness: ``rng = numpy.random.default_rng(seed)``; the run indices are
    drawn as ``rng.integers(0, n_runs, size=(n_boot, n_tasks, n_runs))``, which
    is the same stream as calling ``rng.choice(n_runs, n_runs)`` for each
    replicate and, within it, each column in order.

    No small-n correction is applied here (see :func:`small_n_widen` and
    :func:`headline`).  With one run every replicate equals the data, so the
    interval collapses onto the point.

    Returns ``(point, low, high)`` as floats; ``point = statistic(scores)``.
    """
    a = np.ascontiguousarray(_scores_matrix(scores))
    n_boot = _check_boot(n_boot, alpha)
    point = float(statistic(a))
    reps = _replicates(a, statistic, n_boot, np.random.default_rng(seed))
    low, high = np.percentile(reps, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return point, float(low), float(high)


def _check_boot(n_boot, alpha) -> int:
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    return int(n_boot)


def _replicates(a, statistic, n_boot: int, rng) -> np.ndarray:
    """``statistic`` of ``n_boot`` stratified resamples of the C-contiguous runs x tasks
    matrix ``a``, drawing ``rng.integers(0, n_runs, size=(n_boot, n_tasks, n_runs))``."""
    n_runs, n_tasks = a.shape
    idx = rng.integers(0, n_runs, size=(n_boot, n_tasks, n_runs))
    # Replicate b, run i, task j takes a[idx[b, j, i], j].  Make the index
    # C-contiguous as (replicate, run, task) so each resampled matrix is a
    # C-contiguous runs x tasks array, like the data: reductions in the
    # statistic then sum in the same order, bit for bit.
    idx = np.ascontiguousarray(idx.transpose(0, 2, 1))
    cols = np.arange(n_tasks)
    reps = np.empty(n_boot, dtype=float)
    for b in range(n_boot):
        reps[b] = statistic(np.ascontiguousarray(a[idx[b], cols]))
    return reps


def small_n_widen(point: float, low: float, high: float, n_runs: int,
                  threshold: int = SMALL_N_THRESHOLD):
    """Small-sample correction of a bootstrap interval.

    With ``n_runs < threshold`` (default 5) the percentile bootstrap
    undercovers (the resampled spread is the plug-in, ddof=0 spread).  The
    interval is then widened about the point estimate by
    ``sqrt(n / (n - 1))`` on each side and flagged provisional.  For
    ``n_runs == 1`` the interval is undefined: ``nan`` bounds, provisional.

    Returns ``(low, high, provisional)``.
    """
    n = int(n_runs)
    if n < 1:
        raise ValueError(f"n_runs must be >= 1, got {n_runs}")
    if n >= threshold:
        return float(low), float(high), False
    if n == 1:
        return float("nan"), float("nan"), True
    f = math.sqrt(n / (n - 1))
    return point - f * (point - low), point + f * (high - point), True


def harm_rate(diffs) -> float:
    """Share of cells with ``diff < 0`` (strictly) in a runs x tasks matrix."""
    d = _scores_matrix(diffs, "diffs")
    return float(np.mean(d < 0))


@dataclasses.dataclass(frozen=True)
class Headline:
    """Headline of one entry.

    ``iqm`` and the interval are over normalized diffs; ``harm_rate`` is the
    share of raw-diff cells below zero; ``provisional`` is True when
    ``n_runs < 5`` (interval widened, or nan for one run).
    """

    iqm: float
    ci_low: float
    ci_high: float
    harm_rate: float
    n_runs: int
    n_tasks: int
    provisional: bool

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def headline(scores, diffs, *, statistic: Callable = iqm, n_boot: int = 2000,
             seed: int = 0, alpha: float = 0.05,
             small_n_threshold: int = SMALL_N_THRESHOLD) -> Headline:
    """Headline of an entry from its runs x tasks matrices.

    ``scores``: normalized diffs (see :func:`normalized_diff`), one cell per
    (training run, task).  ``diffs``: the raw diffs of the same cells (same
    shape), used only for the harm rate.  The interval is
    :func:`stratified_bootstrap_ci` followed by :func:`small_n_widen`.
    """
    s = _scores_matrix(scores)
    d = _scores_matrix(diffs, "diffs")
    if d.shape != s.shape:
        raise ValueError(
            f"diffs shape {d.shape} does not match scores shape {s.shape}")
    point, low, high = stratified_bootstrap_ci(
        s, statistic=statistic, n_boot=n_boot, seed=seed, alpha=alpha)
    n_runs, n_tasks = s.shape
    low, high, provisional = small_n_widen(point, low, high, n_runs, small_n_threshold)
    return Headline(iqm=point, ci_low=low, ci_high=high, harm_rate=harm_rate(d),
                    n_runs=int(n_runs), n_tasks=int(n_tasks), provisional=provisional)


@dataclasses.dataclass(frozen=True)
class Difference:
    """``statistic(a) - statistic(b)`` of two entries on the same tasks, with its
    95 % interval; ``separated`` when the interval excludes 0; ``provisional``
    when the smaller entry has fewer than 5 runs (interval widened)."""

    diff: float
    low: float
    high: float
    provisional: bool

    @property
    def separated(self) -> bool:
        return bool(self.low > 0 or self.high < 0)

    def to_dict(self) -> dict:
        return dict(dataclasses.asdict(self), separated=self.separated)


def difference_ci(a, b, *, statistic: Callable = iqm, n_boot: int = 2000, seed: int = 0,
                  alpha: float = 0.05, small_n_threshold: int = SMALL_N_THRESHOLD) -> Difference:
    """Stratified-bootstrap interval of ``statistic(a) - statistic(b)``.

    ``a`` and ``b`` are runs x tasks matrices over the **same tasks in the same
    column order** (their run counts may differ).  They are independent
    training runs, so each replicate resamples ``a``'s runs and ``b``'s runs
    independently, with replacement, within each task (as
    :func:`stratified_bootstrap_ci` does for one matrix), and takes the
    difference of the two statistics; the interval is the percentile interval
    of those differences.  Randomness: ``numpy.random.default_rng(seed)``
    draws ``a``'s indices ``(n_boot, n_tasks, n_runs_a)`` and then ``b``'s.
    With fewer than ``small_n_threshold`` runs in the smaller matrix the
    interval is widened like the headline's (:func:`small_n_widen`); with one
    run in either it is undefined (``nan``).
    """
    a = np.ascontiguousarray(_scores_matrix(a, "a"))
    b = np.ascontiguousarray(_scores_matrix(b, "b"))
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a and b must have the same tasks (columns): got {a.shape[1]} "
                         f"and {b.shape[1]}")
    n_boot = _check_boot(n_boot, alpha)
    point = float(statistic(a)) - float(statistic(b))
    rng = np.random.default_rng(seed)
    reps = _replicates(a, statistic, n_boot, rng)          # a's draws first, then b's
    reps -= _replicates(b, statistic, n_boot, rng)
    low, high = np.percentile(reps, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    low, high, provisional = small_n_widen(point, float(low), float(high),
                                           min(a.shape[0], b.shape[0]), small_n_threshold)
    return Difference(diff=point, low=low, high=high, provisional=provisional)


@dataclasses.dataclass(frozen=True)
class SignTest:
    """Result of :func:`sign_test`: how many differences are above and below
    ``0`` (zeros count in neither), their mean over all values (zeros
    included) and the exact two-sided p-value (1.0 when none is nonzero)."""

    n: int
    above: int
    below: int
    mean: float
    p: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def sign_test(x, zero: float = 0.0) -> SignTest:
    """Exact two-sided sign test of "``x`` is symmetric about 0".

    Values with ``|x| <= zero`` count as ties and are dropped (the usual sign
    test); of the rest, the number above 0 is Binomial(m, 1/2) under the null,
    and ``p = min(1, 2 P(K <= min(above, below)))``. Distribution-free, so a
    heavy tail (an episode that falls on one CPU and not on the other) weighs
    like any other difference; ``m`` nonzero values can reach at most
    ``p = 2^(1-m)``.
    """
    a = _finite_array(x, "x").ravel()
    if not (isinstance(zero, (int, float)) and math.isfinite(zero) and zero >= 0):
        raise ValueError(f"zero must be a finite number >= 0, got {zero!r}")
    above, below = int(np.sum(a > zero)), int(np.sum(a < -zero))
    m = above + below
    p = 1.0 if m == 0 else min(1.0, 2.0 * float(scipy.stats.binom.cdf(min(above, below), m, 0.5)))
    mean = float(a.mean()) if a.size else float("nan")
    return SignTest(n=int(a.size), above=above, below=below, mean=mean, p=p)
