"""Literal, loop-per-pair NumPy reference for :func:`residual_bench.features.rg.rg_tensor`.

This is deliberately slow and written step by step from the specification, in
float64, so that the vectorised JAX implementation can be checked against it.
It is used by ``tests/test_rg.py`` and ``benchmarks/rg_speed.py`` (which adds
this directory to ``sys.path``).  It is not part of the library.
"""

from __future__ import annotations

import numpy as np


def default_xi_reference() -> np.ndarray:
    """Radii {0.5, 1, 1.5, 2} x angles pi*a/8 (a = 0..7); radius-major order."""
    rows = []
    for r in (0.5, 1.0, 1.5, 2.0):
        for a in range(8):
            theta = np.pi * a / 8.0
            rows.append((r * np.cos(theta), r * np.sin(theta)))
    return np.array(rows, dtype=np.float64)


def _inv_sqrt_sym(m: np.ndarray) -> np.ndarray:
    """Symmetric inverse square root of an SPD matrix via eigh."""
    vals, vecs = np.linalg.eigh(m)
    return vecs @ np.diag(1.0 / np.sqrt(vals)) @ vecs.T


def _coarse_grain(z: np.ndarray) -> np.ndarray:
    """z'_m = (z_{2m} + z_{2m+1}) / sqrt(2) along axis 0; odd leftover dropped."""
    n = z.shape[0] // 2
    out = []
    for m in range(n):
        out.append((z[2 * m] + z[2 * m + 1]) / np.sqrt(2.0))
    return np.array(out)


def _d_bivariate(z: np.ndarray, xi: np.ndarray, eps: float) -> float:
    best = 0.0
    for p in range(xi.shape[0]):
        v = xi[p]
        ecf = np.mean(np.exp(1j * (z @ v)))
        r2 = float(v @ v)
        val = abs(ecf - np.exp(-r2 / 2.0)) / (np.sqrt(r2) ** 3 + eps)
        best = max(best, val)
    return best


def _d_univariate(u: np.ndarray, radii: np.ndarray, eps: float) -> float:
    best = 0.0
    for r in radii:
        ecf = np.mean(np.exp(1j * r * u))
        val = abs(ecf - np.exp(-r * r / 2.0)) / (r ** 3 + eps)
        best = max(best, val)
    return best


def rg_tensor_reference(window, num_depths=4, xi=None, eps=1e-3, reg=1e-6):
    """Literal reference: loops over leading batch entries, i, j, depths and xi.

    Pair convention: for i != j the bivariate samples are ordered
    (channel min(i, j), channel max(i, j)), i.e. xi_1 multiplies the channel
    with the smaller index, hence the output is symmetric by construction.
    """
    x = np.asarray(window, dtype=np.float64)
    if xi is None:
        xi = default_xi_reference()
    xi = np.asarray(xi, dtype=np.float64)
    radii = np.unique(np.linalg.norm(xi, axis=1))
    lead = x.shape[:-2]
    W, C = x.shape[-2:]
    K = int(num_depths)
    flat = x.reshape((-1, W, C))
    out = np.zeros((flat.shape[0], K, C, C))
    for b in range(flat.shape[0]):
        win = flat[b]
        for i in range(C):
            for j in range(C):
                if i == j:
                    c = win[:, i]
                    c = c - c.mean()
                    var = np.mean(c * c)
                    z = c / np.sqrt(var + reg)
                    for k in range(K):
                        out[b, k, i, i] = _d_univariate(z, radii, eps)
                        z = _coarse_grain(z)
                else:
                    lo, hi = min(i, j), max(i, j)
                    pts = np.stack([win[:, lo], win[:, hi]], axis=1)  # (W, 2)
                    pts = pts - pts.mean(axis=0)
                    cov = pts.T @ pts / W
                    wm = _inv_sqrt_sym(cov + reg * np.eye(2))
                    z = pts @ wm.T
                    for k in range(K):
                        out[b, k, i, j] = _d_bivariate(z, xi, eps)
                        z = _coarse_grain(z)
    return out.reshape(lead + (K, C, C))
