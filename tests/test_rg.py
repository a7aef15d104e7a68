"""Tests for residual_bench.features.rg (RG non-Gaussianity tensor)."""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rg_reference import default_xi_reference, rg_tensor_reference  # noqa: E402

from residual_bench.features.rg import default_xi, rg_tensor  # noqa: E402

EPS = 1e-3
RG = jax.jit(rg_tensor, static_argnames=("num_depths",))
# Tests share window shapes (mostly (64, 6)) so that few compilations are needed.
W0, C0 = 64, 6


def _offdiag(d):
    c = d.shape[-1]
    return d[..., ~np.eye(c, dtype=bool)]


def _constant_value(xi=None, eps=EPS):
    """max_xi (1 - exp(-|xi|^2/2)) / (|xi|^3 + eps): D of an all-zero cloud."""
    xi = default_xi() if xi is None else np.asarray(xi, np.float64)
    r = np.linalg.norm(xi, axis=1)
    return float(np.max((1 - np.exp(-r * r / 2)) / (r ** 3 + eps)))


def _coarse(u):
    n = u.shape[0] // 2
    return (u[0:2 * n:2] + u[1:2 * n:2]) / np.sqrt(2.0)


# ----------------------------------------------------------------------------
# conventions
# ----------------------------------------------------------------------------

def test_default_xi():
    xi = default_xi()
    assert xi.shape == (32, 2)
    np.testing.assert_allclose(xi, default_xi_reference(), atol=0)
    np.testing.assert_allclose(np.unique(np.round(np.linalg.norm(xi, axis=1), 12)),
                               [0.5, 1.0, 1.5, 2.0])
    ang = np.mod(np.arctan2(xi[:8, 1], xi[:8, 0]), np.pi)
    np.testing.assert_allclose(ang, np.pi * np.arange(8) / 8, atol=1e-12)


@pytest.mark.parametrize(
    "shape, xi_kind, seed",
    [
        ((64, 6), None, 0),
        ((3, 64, 6), None, 1),    # leading batch axis
        ((37, 6), None, 2),       # odd W: leftover dropped at depths 1 and 3
        ((64, 6), "custom", 3),   # custom, swap-asymmetric Xi; also eps / reg
    ],
)
def test_matches_literal_reference(shape, xi_kind, seed):
    rng = np.random.default_rng(seed)
    # mix of Gaussian, skewed and correlated channels
    x = rng.standard_normal(shape)
    x[..., 1] = rng.exponential(size=shape[:-1])
    x[..., 2] = 0.8 * x[..., 0] + 0.3 * x[..., 2]
    kw = {}
    if xi_kind == "custom":
        kw = dict(xi=rng.uniform(-2.0, 2.0, size=(11, 2)), eps=2e-3, reg=1e-5)
    got = np.asarray(RG(jnp.asarray(x, jnp.float32), num_depths=4, **kw))
    ref = rg_tensor_reference(x, num_depths=4, **kw)
    assert got.shape == shape[:-2] + (4, shape[-1], shape[-1])
    assert got.dtype == np.float32
    assert 1e-3 < ref.max() < 10.0
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)


def test_matches_reference_float64():
    rng = np.random.default_rng(7)
    x = rng.standard_normal((W0, C0))
    x[:, 3] = rng.chisquare(2, size=W0)
    ref = rg_tensor_reference(x)
    with jax.enable_x64(True):
        got = RG(jnp.asarray(x, jnp.float64))
        assert got.dtype == jnp.float64
        got = np.asarray(got)
    np.testing.assert_allclose(got, ref, atol=1e-10, rtol=0)


def test_symmetric_and_channel_permutation():
    rng = np.random.default_rng(11)
    x = rng.standard_normal((W0, C0))
    x[:, 3] = np.abs(x[:, 3]) ** 1.5
    d = np.asarray(RG(x))
    np.testing.assert_array_equal(d, np.swapaxes(d, -1, -2))
    # default Xi is closed under (xi1, xi2) -> (xi2, xi1) up to sign, so the
    # pair order is irrelevant: permuting channels permutes the tensor.
    perm = rng.permutation(C0)
    dp = np.asarray(RG(x[:, perm]))
    np.testing.assert_allclose(dp, d[:, perm][:, :, perm], atol=1e-5)


def test_shift_and_scale_invariance():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((W0, C0))
    x[:, 0] = rng.exponential(size=W0)
    x[:, 4] = x[:, 1] - 0.5 * x[:, 2]
    d = np.asarray(RG(x))
    for scale, shift in [(3.7, 0.0), (1.0, 12.3), (0.25, -4.0), (20.0, 100.0)]:
        ds = np.asarray(RG(scale * x + shift))
        np.testing.assert_allclose(ds, d, atol=1e-4)


# ----------------------------------------------------------------------------
# statistical behaviour
# ----------------------------------------------------------------------------

def test_gaussian_small_skewed_large():
    # After exact whitening the first two sample moments match the Gaussian, so
    # for small |xi| D ~ |mean (xi_hat . z)^3| / 6, whose sampling std is
    # sqrt(15 / W) / 6 ~ 0.01 at W = 4096; larger |xi| are damped by |xi|^3.
    # 0.05 is ~5 sigma (observed max over 20 seeds: 0.018).
    rng = np.random.default_rng(0)
    gx = rng.standard_normal((4096, 6))
    g = np.asarray(RG(gx))
    assert g[0].max() < 0.05
    # exponential / chi-square(3) channels: skewness 2 / 1.63 -> D ~ 0.2-0.3
    e = rng.exponential(size=(4096, 6))
    e[:, 3:] = rng.chisquare(3, size=(4096, 3))
    s = np.asarray(RG(e))
    assert s[0].min() > 0.15
    assert s[0].min() > 5 * g[0].max()
    # pairs with only one skewed channel are still clearly non-Gaussian
    m = np.asarray(RG(np.concatenate([gx[:, :3], e[:, :3]], axis=1)))
    assert m[0, :3, 3:].min() > 0.1


def test_depth_profile_smooth_signals():
    # white noise: coarse-grained sums stay ~ N(0, I), D stays small;
    # random walk: adjacent samples nearly equal, so the coarse-grained cloud
    # has variance ~ 2^k and its ECF decays much faster than exp(-|xi|^2/2).
    rng = np.random.default_rng(5)
    w = rng.standard_normal((256, 4))
    rw = np.cumsum(rng.standard_normal((256, 4)), axis=0)
    dw = _offdiag(np.asarray(RG(w))).mean(-1)     # (K,)
    dr = _offdiag(np.asarray(RG(rw))).mean(-1)
    assert np.all(np.diff(dr) > 0), dr
    assert dr[-1] > 2.0 and dr[-1] > 3 * dw[-1], (dr, dw)
    assert dr[-1] / dr[0] > 10.0
    # diagonal shows the same profile
    dd = np.diagonal(np.asarray(RG(rw)), axis1=-2, axis2=-1).mean(-1)
    assert np.all(np.diff(dd) > 0) and dd[-1] > 1.0


# ----------------------------------------------------------------------------
# degenerate inputs
# ----------------------------------------------------------------------------

def test_constant_channels():
    rng = np.random.default_rng(9)
    W, K = W0, 4
    x = rng.standard_normal((W, C0))
    x[:, 0] = 5.0
    x[:, 1] = -2.0
    d = np.asarray(RG(x))
    assert np.all(np.isfinite(d))
    cval = _constant_value()
    np.testing.assert_allclose(cval, 0.9325643, atol=1e-6)
    for k in range(K):
        np.testing.assert_allclose(d[k, 0, 0], cval, atol=1e-6)
        np.testing.assert_allclose(d[k, 1, 1], cval, atol=1e-6)
        np.testing.assert_allclose(d[k, 0, 1], cval, atol=1e-6)
    # constant channel i=0 with non-constant j: z = (0, u_j)
    xi = default_xi()
    r2 = np.sum(xi ** 2, axis=1)
    for j in range(2, C0):
        u = x[:, j] - x[:, j].mean()
        u = u / np.sqrt(np.mean(u * u) + 1e-6)
        for k in range(K):
            ecf = np.mean(np.exp(1j * xi[:, 1:2] * u[None, :]), axis=1)
            want = np.max(np.abs(ecf - np.exp(-r2 / 2)) / (r2 ** 1.5 + EPS))
            np.testing.assert_allclose(d[k, 0, j], want, atol=1e-5)
            np.testing.assert_allclose(d[k, j, 0], want, atol=1e-5)
            u = _coarse(u)
    np.testing.assert_allclose(d, rg_tensor_reference(x), atol=1e-5)


def _collinear_expected(x_lo, alpha, beta, xi, num_depths, reg=1e-6, eps=EPS):
    """Docstring formula for x_hi = alpha x_lo + beta."""
    x_hi = alpha * x_lo + beta
    pts = np.stack([x_lo, x_hi], axis=1)
    pts = pts - pts.mean(axis=0)
    e = np.array([1.0, alpha]) / np.sqrt(1.0 + alpha ** 2)
    c = pts @ e
    c = c / np.sqrt(np.mean(c * c) + reg)
    proj = xi @ e
    r2 = np.sum(xi ** 2, axis=1)
    out = []
    for _ in range(num_depths):
        ecf = np.mean(np.exp(1j * proj[:, None] * c[None, :]), axis=1)
        out.append(np.max(np.abs(ecf - np.exp(-r2 / 2)) / (r2 ** 1.5 + eps)))
        c = _coarse(c)
    return np.array(out)


def test_collinear_channels():
    rng = np.random.default_rng(4)
    W, K = W0, 4
    # x0 on a 2^-10 grid: the collinear columns are exact in float32 and float64
    x0 = np.round(rng.standard_normal(W) * 1024) / 1024
    x = np.stack([x0, 2.5 * x0 - 1.0, -0.5 * x0 + 3.0, x0, rng.standard_normal(W),
                  rng.exponential(size=W)], axis=1)
    assert np.array_equal(x.astype(np.float32).astype(np.float64)[:, :4], x[:, :4])
    xi = default_xi()
    d = np.asarray(RG(jnp.asarray(x, jnp.float32)))
    assert np.all(np.isfinite(d))
    with jax.enable_x64(True):
        d64 = np.asarray(RG(jnp.asarray(x, jnp.float64)))
    for j, alpha, beta in [(1, 2.5, -1.0), (2, -0.5, 3.0), (3, 1.0, 0.0)]:
        want = _collinear_expected(x[:, 0], alpha, beta, xi, K)
        np.testing.assert_allclose(d[:, 0, j], want, atol=2e-4)
        # in float64 the formula is reproduced to rounding
        np.testing.assert_allclose(d64[:, 0, j], want, atol=1e-8)
    # an exact duplicate never looks Gaussian: directions orthogonal to (1, 1)
    # (xi at angle 3 pi / 4 is in the default set) see ECF == 1
    assert np.all(d[:, 0, 3] >= _constant_value(xi[[6, 14, 22, 30]]) - 1e-4)


@pytest.mark.parametrize("reg", [1e-6, 0.0])
def test_degenerate_never_nan(reg):
    # constants, an exact multiple, a nearly collinear pair and two large
    # independent channels (whose second moments would overflow float32 at
    # scale 1e8 without the internal power-of-two rescaling)
    rng = np.random.default_rng(2)
    W = W0
    a = rng.standard_normal(W)
    x = np.stack([np.zeros(W), np.full(W, 1e6), a, 3 * a,
                  1e4 * a + 1e-3 * rng.standard_normal(W), 1e4 * rng.standard_normal(W)], axis=1)
    for scale in (1.0, 1e-8, 1e8):
        d = np.asarray(RG(jnp.asarray(x * scale, jnp.float32), reg=reg))
        assert np.all(np.isfinite(d)), (reg, scale)
        assert np.all(d >= 0)


# ----------------------------------------------------------------------------
# transformations
# ----------------------------------------------------------------------------

def test_jit_vmap_and_batching():
    rng = np.random.default_rng(8)
    xb = jnp.asarray(rng.standard_normal((2, 3, W0, C0)), jnp.float32)
    batched = np.asarray(RG(xb))
    assert batched.shape == (2, 3, 4, C0, C0)
    vm = np.asarray(jax.jit(jax.vmap(jax.vmap(rg_tensor)))(xb))
    np.testing.assert_allclose(vm, batched, atol=1e-5)
    single = np.stack([np.asarray(RG(xb[1, i])) for i in range(3)])
    np.testing.assert_allclose(single, batched[1], atol=1e-5)


def test_concrete_vs_traced_xi():
    # RG(..., xi=array) traces xi (diagonal over all P radii); a closed-over
    # NumPy xi is concrete (diagonal over the distinct radii): same result.
    rng = np.random.default_rng(6)
    x = jnp.asarray(rng.standard_normal((W0, C0)), jnp.float32)
    xi = rng.uniform(-2, 2, size=(11, 2))
    xi[5] = 0.5 * xi[2]          # a duplicated direction and radius
    xi[7] = xi[3]
    kw = dict(eps=2e-3, reg=1e-5)
    concrete = np.asarray(jax.jit(lambda w: rg_tensor(w, xi=xi, **kw))(x))
    traced = np.asarray(RG(x, xi=jnp.asarray(xi, jnp.float32), **kw))
    ref = rg_tensor_reference(np.asarray(x, np.float64), xi=xi, **kw)
    np.testing.assert_allclose(traced, concrete, atol=1e-6)
    np.testing.assert_allclose(concrete, ref, atol=1e-5)


def test_bad_arguments():
    with pytest.raises(ValueError):
        rg_tensor(np.zeros((7, 3)), num_depths=4)     # needs W >= 8
    with pytest.raises(ValueError):
        rg_tensor(np.zeros((8, 3)), xi=np.zeros((4, 3)))
    with pytest.raises(ValueError):
        rg_tensor(np.zeros((8, 3)), num_depths=0)
    # a single channel is just the diagonal
    d = np.asarray(RG(np.random.default_rng(0).standard_normal((16, 1))))
    assert d.shape == (4, 1, 1) and np.all(np.isfinite(d))


def test_public_entry_point_is_jitted():
    # called directly, rg_tensor runs one compiled program: the same numbers as
    # under an outer jit and as the literal reference, compiled once per shape
    # (eps / reg are traced: changing them does not recompile)
    from residual_bench.features import rg as rg_mod

    rng = np.random.default_rng(12)
    x = rng.standard_normal((W0, C0))
    x[:, 2] = rng.exponential(size=W0)
    xf = jnp.asarray(x, jnp.float32)
    direct = np.asarray(rg_tensor(xf))
    np.testing.assert_array_equal(direct, np.asarray(RG(xf)))
    np.testing.assert_allclose(direct, rg_tensor_reference(x), atol=1e-5, rtol=0)
    n = rg_mod._rg_tensor_jit._cache_size()
    rg_tensor(xf + 1.0)
    rg_tensor(np.asarray(x, np.float32), eps=2e-3, reg=1e-5)
    assert rg_mod._rg_tensor_jit._cache_size() == n
    # a concrete custom Xi is a static argument: same result as the traced one
    xi = rng.uniform(-2, 2, size=(11, 2))
    np.testing.assert_allclose(np.asarray(rg_tensor(xf, xi=xi)),
                               np.asarray(RG(xf, xi=jnp.asarray(xi, jnp.float32))), atol=1e-6)
    assert rg_mod._rg_tensor_jit._cache_size() == n + 1
    rg_tensor(xf, xi=xi.copy())  # equal values: no new compilation
    assert rg_mod._rg_tensor_jit._cache_size() == n + 1
    with pytest.raises(ValueError, match="xi must have shape"):
        rg_tensor(xf, xi=np.zeros((4, 3)))


def test_pair_entries_are_the_full_tensors_entries_of_those_pairs_only():
    from residual_bench.features.rg import rg_pair_entries

    rng = np.random.default_rng(3)
    x = rng.standard_normal((W0, 9)).astype(np.float32)
    x[:, 2] = rng.chisquare(2, size=W0)
    x[:, 5] = 0.7                                                  # a constant channel
    pairs = [(0, 1), (4, 2), (5, 8), (3, 3), (1, 0)]               # either order; (3, 3) reads the diagonal
    off, diag = rg_pair_entries(x, pairs)
    full = np.asarray(RG(x))
    assert off.shape == (4, len(pairs)) and diag.shape == (4, 9)
    want = np.stack([full[:, i, j] for i, j in pairs], axis=-1)
    np.testing.assert_allclose(np.asarray(off), want, atol=2e-6, rtol=0)     # float32 rounding only
    np.testing.assert_allclose(np.asarray(diag), np.diagonal(full, axis1=-2, axis2=-1), atol=2e-6, rtol=0)
    with jax.enable_x64(True):                                       # float64: the same up to 1e-12
        off64, _ = rg_pair_entries(jnp.asarray(x, jnp.float64), pairs)
        full64 = np.asarray(RG(jnp.asarray(x, jnp.float64)))
        np.testing.assert_allclose(np.asarray(off64), np.stack([full64[:, i, j] for i, j in pairs], -1),
                                   atol=1e-12, rtol=0)
    assert np.asarray(off)[:, 0].tolist() == np.asarray(off)[:, 4].tolist()   # (0, 1) and (1, 0) are one pair
    with pytest.raises(ValueError, match=r"pairs must index the window's 9 channels, got \[\[0, 9\]\]"):
        rg_pair_entries(x, [(0, 9)])
