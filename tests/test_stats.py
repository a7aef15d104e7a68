"""Tests for residual_bench.protocol.stats."""

import math
import warnings

import numpy as np
import pytest
import scipy.stats

from residual_bench.protocol import stats
from residual_bench.protocol.stats import (
    difference_ci,
    headline,
    harm_rate,
    iqm,
    loss_floor,
    normalized_diff,
    small_n_widen,
    stratified_bootstrap_ci,
    summarize,
)


def _matrix(n_runs=6, n_tasks=4, seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(0.3, 1.0, size=(n_runs, n_tasks)) + np.arange(n_tasks) * 0.2


# --------------------------------------------------------------------------- summarize

def test_summarize_matches_formulas():
    x = np.array([1.0, 2.5, -0.5, 4.0, 3.25, 0.0, 1.5])
    s = summarize(x)
    n = len(x)
    sd = math.sqrt(np.sum((x - x.mean()) ** 2) / (n - 1))
    se = sd / math.sqrt(n)
    t = scipy.stats.t.ppf(0.975, n - 1)
    assert s.n == n
    assert s.mean == pytest.approx(x.mean(), abs=1e-15)
    assert s.sd == pytest.approx(sd, rel=1e-12)
    assert s.se == pytest.approx(se, rel=1e-12)
    assert s.ci95_low == pytest.approx(x.mean() - t * se, rel=1e-12)
    assert s.ci95_high == pytest.approx(x.mean() + t * se, rel=1e-12)
    # same as scipy's own t interval
    lo, hi = scipy.stats.t.interval(0.95, n - 1, loc=x.mean(), scale=scipy.stats.sem(x))
    assert (s.ci95_low, s.ci95_high) == pytest.approx((lo, hi), rel=1e-12)
    assert set(s.to_dict()) == {"n", "mean", "sd", "se", "ci95_low", "ci95_high"}


def test_summarize_small_n_is_nan_safe():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = summarize([2.0])
        empty = summarize([])
    assert one.n == 1 and one.mean == 2.0
    assert all(math.isnan(v) for v in (one.sd, one.se, one.ci95_low, one.ci95_high))
    assert empty.n == 0 and math.isnan(empty.mean)
    with pytest.raises(ValueError):
        summarize([1.0, float("nan")])


# --------------------------------------------------------------------------- normalized diff

def test_normalized_diff_basic_and_floor():
    # loss = 100 - 40 = 60 > floor max(1, 5) -> plain ratio
    assert normalized_diff(30.0, 100.0, 40.0) == pytest.approx(0.5)
    # loss 2 < floor = 5% * 100 = 5 -> floor used
    assert normalized_diff(1.0, 100.0, 98.0) == pytest.approx(1.0 / 5.0)
    # perturbation helps the expert (negative loss) -> floor, sign of diff kept
    assert normalized_diff(-2.0, 100.0, 110.0) == pytest.approx(-2.0 / 5.0)
    # small clean return: absolute floor of 1 dominates
    assert loss_floor(4.0) == 1.0
    assert normalized_diff(0.5, 4.0, 4.0) == pytest.approx(0.5)
    # negative clean return uses |r_clean|
    assert loss_floor(-200.0) == pytest.approx(10.0)
    # explicit floor overrides the rule; custom rule parameters
    assert normalized_diff(1.0, 100.0, 98.0, floor=0.5) == pytest.approx(0.5)
    assert normalized_diff(1.0, 100.0, 99.0, abs_floor=0.1, rel_floor=0.0) == pytest.approx(1.0)


def test_normalized_diff_vectorised():
    diff = np.array([[30.0, 1.0], [-6.0, 0.0]])
    r_clean = np.array([100.0, 100.0])
    r_task = np.array([40.0, 98.0])
    out = normalized_diff(diff, r_clean, r_task)
    expect = np.array([[0.5, 0.2], [-0.1, 0.0]])
    np.testing.assert_allclose(out, expect)
    assert isinstance(normalized_diff(1.0, 10.0, 0.0), float)
    with pytest.raises(ValueError):
        normalized_diff(np.nan, 1.0, 0.0)
    with pytest.raises(ValueError):
        normalized_diff(1.0, 1.0, 0.0, floor=0.0)


# --------------------------------------------------------------------------- iqm

def test_iqm_hand_calculation():
    # n = 8: drop 2 from each end
    x = np.array([9.0, 1.0, 7.0, 3.0, 100.0, -50.0, 5.0, 4.0])
    s = np.sort(x)  # -50 1 3 4 5 7 9 100
    assert iqm(x) == pytest.approx(np.mean(s[2:6]))
    assert iqm(x) == pytest.approx((3 + 4 + 5 + 7) / 4)
    # n = 10: 0.25 * 10 = 2.5 -> trim_mean cuts int(2.5) = 2 from each end
    y = np.arange(10.0) ** 2
    assert iqm(y) == pytest.approx(np.mean(np.sort(y)[2:8]))
    # n = 3: int(0.75) = 0 -> plain mean
    assert iqm([1.0, 2.0, 9.0]) == pytest.approx(4.0)
    # 2-D input is flattened
    m = x.reshape(2, 4)
    assert iqm(m) == iqm(x) == scipy.stats.trim_mean(x, 0.25)


# --------------------------------------------------------------------------- bootstrap

def _literal_bootstrap(scores, statistic, n_boot, seed, alpha):
    """Direct implementation: for each replicate, for each task column, resample
    that column's runs with replacement (rng.choice), then apply the statistic."""
    rng = np.random.default_rng(seed)
    n_runs, n_tasks = scores.shape
    reps = []
    for _ in range(n_boot):
        res = np.empty_like(scores)
        for j in range(n_tasks):
            idx = rng.choice(n_runs, size=n_runs, replace=True)
            res[:, j] = scores[idx, j]
        reps.append(statistic(res))
    lo, hi = np.percentile(reps, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return statistic(scores), lo, hi


def test_bootstrap_deterministic_and_seeded():
    x = _matrix()
    a = stratified_bootstrap_ci(x, n_boot=300, seed=3)
    b = stratified_bootstrap_ci(x, n_boot=300, seed=3)
    c = stratified_bootstrap_ci(x, n_boot=300, seed=4)
    assert a == b
    assert a[0] == c[0]
    assert (a[1], a[2]) != (c[1], c[2])


def test_bootstrap_point_and_interval():
    x = _matrix()
    point, lo, hi = stratified_bootstrap_ci(x, n_boot=400, seed=0)
    assert point == iqm(x)
    assert lo <= point <= hi
    assert lo < hi


@pytest.mark.parametrize("shape,alpha", [((6, 4), 0.05), ((3, 5), 0.1), ((7, 1), 0.05)])
def test_bootstrap_matches_literal_implementation(shape, alpha):
    x = _matrix(*shape, seed=sum(shape))
    for statistic in (iqm, np.mean):
        got = stratified_bootstrap_ci(x, statistic=statistic, n_boot=250, seed=11,
                                      alpha=alpha)
        want = _literal_bootstrap(x, statistic, 250, 11, alpha)
        assert got == tuple(float(v) for v in want)
        # memory layout of the input does not matter
        assert stratified_bootstrap_ci(np.asfortranarray(x), statistic=statistic,
                                       n_boot=250, seed=11, alpha=alpha) == got


def test_bootstrap_resamples_within_columns():
    # Columns with disjoint value ranges: any replicate must keep each column's
    # values in that column, so per-column means of the replicate stay in range.
    x = np.column_stack([np.arange(5.0), 100 + np.arange(5.0)])
    col_means = []
    stratified_bootstrap_ci(x, statistic=lambda m: col_means.append(m.mean(0)) or 0.0,
                            n_boot=50, seed=0)
    col_means = np.array(col_means[1:])  # first call is the point estimate
    assert np.all(col_means[:, 0] <= 4) and np.all(col_means[:, 1] >= 100)


def test_bootstrap_rejects_bad_input():
    with pytest.raises(ValueError):
        stratified_bootstrap_ci(np.ones(5))
    with pytest.raises(ValueError):
        stratified_bootstrap_ci(np.array([[1.0, np.nan]]))


# --------------------------------------------------------------------------- difference of two entries

def _literal_difference(a, b, n_boot, seed, alpha):
    """Loop version: a's indices (n_boot, n_tasks, n_a) first, then b's; replicate r,
    task j resamples column j of each matrix with its own draw."""
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, a.shape[0], size=(n_boot, a.shape[1], a.shape[0]))
    ib = rng.integers(0, b.shape[0], size=(n_boot, b.shape[1], b.shape[0]))
    reps = []
    for r in range(n_boot):
        ra = np.column_stack([a[ia[r, j], j] for j in range(a.shape[1])])
        rb = np.column_stack([b[ib[r, j], j] for j in range(b.shape[1])])
        reps.append(iqm(ra) - iqm(rb))
    lo, hi = np.percentile(reps, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return iqm(a) - iqm(b), float(lo), float(hi)


def test_difference_ci_matches_literal_resampling():
    a, b = _matrix(6, 4, seed=2), _matrix(7, 4, seed=3)   # run counts may differ
    d = difference_ci(a, b, n_boot=300, seed=5)
    assert (d.diff, d.low, d.high) == _literal_difference(a, b, 300, 5, 0.05)
    assert not d.provisional
    assert difference_ci(a, b, n_boot=300, seed=5) == d          # seeded
    assert difference_ci(a, b, n_boot=300, seed=6) != d


def test_difference_ci_separates_only_clear_gaps():
    rng = np.random.default_rng(0)
    base = rng.normal(0.0, 0.1, size=(6, 5))
    far = difference_ci(base + 1.0, base, n_boot=500)
    assert far.diff == pytest.approx(1.0) and far.separated and far.low > 0
    assert difference_ci(base, base + 1.0, n_boot=500).high < 0
    # the same runs in another order: no gap, and the interval holds 0
    same = difference_ci(base, base[::-1], n_boot=500)
    assert same.diff == pytest.approx(0, abs=1e-12) and not same.separated and same.low < 0 < same.high
    assert same.to_dict()["separated"] is False


def test_difference_ci_widens_below_5_runs():
    a, b = _matrix(3, 4, seed=4), _matrix(8, 4, seed=5)
    d = difference_ci(a, b, n_boot=300, seed=1)
    _, lo, hi = _literal_difference(a, b, 300, 1, 0.05)
    f = math.sqrt(3 / 2)                                  # the smaller entry's n
    assert d.provisional
    assert d.low == pytest.approx(d.diff - f * (d.diff - lo))
    assert d.high == pytest.approx(d.diff + f * (hi - d.diff))


def test_difference_ci_rejects_bad_input():
    with pytest.raises(ValueError, match="same tasks"):
        difference_ci(_matrix(5, 4), _matrix(5, 3))
    with pytest.raises(ValueError, match="alpha"):
        difference_ci(_matrix(5, 4), _matrix(5, 4), alpha=1.5)
    with pytest.raises(ValueError):
        difference_ci(_matrix(5, 4), np.array([[np.nan] * 4]))


# --------------------------------------------------------------------------- small-n and headline

def test_small_n_widen():
    assert small_n_widen(1.0, 0.5, 2.0, 5) == (0.5, 2.0, False)
    assert small_n_widen(1.0, 0.5, 2.0, 10) == (0.5, 2.0, False)
    lo, hi, prov = small_n_widen(1.0, 0.5, 2.0, 4)
    f = math.sqrt(4 / 3)
    assert prov and lo == pytest.approx(1.0 - 0.5 * f) and hi == pytest.approx(1.0 + f)
    lo, hi, prov = small_n_widen(1.0, 0.5, 2.0, 2)
    assert prov and hi - lo == pytest.approx(1.5 * math.sqrt(2))
    lo, hi, prov = small_n_widen(1.0, 1.0, 1.0, 1)
    assert prov and math.isnan(lo) and math.isnan(hi)


@pytest.mark.parametrize("n_runs", [1, 2, 3, 4, 5, 6])
def test_headline_widening_iff_small_n(n_runs):
    x = _matrix(n_runs, 3, seed=n_runs)
    h = headline(x, x, n_boot=200, seed=5)
    point, lo, hi = stratified_bootstrap_ci(x, n_boot=200, seed=5)
    assert h.iqm == point and h.n_runs == n_runs and h.n_tasks == 3
    assert h.provisional == (n_runs < 5)
    if n_runs == 1:
        assert math.isnan(h.ci_low) and math.isnan(h.ci_high)
    elif n_runs < 5:
        f = math.sqrt(n_runs / (n_runs - 1))
        assert h.ci_low == pytest.approx(point - f * (point - lo))
        assert h.ci_high == pytest.approx(point + f * (hi - point))
        assert h.ci_low <= lo and h.ci_high >= hi
    else:
        assert (h.ci_low, h.ci_high) == (lo, hi)


def test_harm_rate_uses_diffs():
    scores = np.array([[0.5, 0.1], [0.2, 0.3], [0.9, 0.4], [0.1, 0.2], [0.3, 0.3]])
    diffs = np.array([[1.0, -1.0], [0.0, 2.0], [-0.5, 1.0], [3.0, 0.1], [0.2, -0.0]])
    assert harm_rate(diffs) == pytest.approx(2 / 10)  # 0.0 and -0.0 are not harm
    h = headline(scores, diffs, n_boot=100)
    assert h.harm_rate == pytest.approx(0.2)
    assert h.iqm == iqm(scores)
    assert set(h.to_dict()) == {"iqm", "ci_low", "ci_high", "harm_rate", "n_runs",
                                "n_tasks", "provisional"}
    with pytest.raises(ValueError):
        headline(scores, diffs[:, :1])


# --------------------------------------------------------------------------- rliable

def test_against_rliable_if_importable():
    try:
        from rliable import library as rly
    except Exception as exc:  # noqa: BLE001 - e.g. rliable 1.2.0 breaks with pandas 3
        pytest.skip(f"rliable not importable: {type(exc).__name__}: {exc}")
    x = _matrix(10, 5, seed=7)
    reps = 20000
    point, intervals = rly.get_interval_estimates(
        {"a": x}, lambda m: np.array([iqm(m)]), reps=reps)
    p, lo, hi = stratified_bootstrap_ci(x, n_boot=reps, seed=0)
    assert point["a"][0] == pytest.approx(p)
    width = hi - lo
    # Different RNGs: agree up to Monte Carlo error.
    assert intervals["a"][0, 0] == pytest.approx(lo, abs=0.05 * width)
    assert intervals["a"][1, 0] == pytest.approx(hi, abs=0.05 * width)


def test_sign_test_is_the_exact_binomial_test_over_the_nonzero_values():
    x = [3.0, -1.0, 0.0, 2.5, 7.0, 1e-9, 4.0, -0.5, 6.0, 2.0]
    t = stats.sign_test(x, zero=1e-6)           # 1e-9 and 0 are ties: 6 above, 2 below
    assert (t.n, t.above, t.below) == (10, 6, 2)
    assert t.p == pytest.approx(scipy.stats.binomtest(6, 8, 0.5).pvalue, rel=1e-12)
    assert t.mean == pytest.approx(np.mean(x))
    # m values all on one side reach p = 2^(1-m): 11 is the fewest that get under 0.001
    assert stats.sign_test([5.0] * 11).p == pytest.approx(2.0 ** -10)
    assert stats.sign_test([5.0] * 11).p < 1e-3 < stats.sign_test([5.0] * 10).p
    assert stats.sign_test([-5.0] * 11).p == stats.sign_test([5.0] * 11).p       # two-sided
    assert stats.sign_test([1.0, -1.0] * 20).p == 1.0
    assert stats.sign_test([0.0, 0.0]).p == 1.0 and math.isnan(stats.sign_test([]).mean)
    with pytest.raises(ValueError, match="x must be finite, got nan"):
        stats.sign_test([1.0, float("nan")])
    with pytest.raises(ValueError, match="zero must be a finite number >= 0, got -1"):
        stats.sign_test([1.0], zero=-1)
