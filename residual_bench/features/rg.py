r"""Renormalisation-group (RG) non-Gaussianity tensor of a multichannel window.

Conventions
-----------
``window`` has shape ``(..., W, C)``: ``W`` time samples of ``C`` channels,
arbitrary leading batch axes.  :func:`rg_tensor` returns ``D`` of shape
``(..., K, C, C)`` with ``K = num_depths``; ``D[..., k, i, j]`` measures how far
the pair of channels ``(i, j)`` is from a standard bivariate Gaussian after
``k`` coarse-graining steps.  ``D`` is symmetric in ``(i, j)``.

Off-diagonal entries, pair ``i != j``:

1. ``x_t = (window[t, lo], window[t, hi])`` with ``lo = min(i, j)``,
   ``hi = max(i, j)`` (``xi_1`` multiplies the lower-index channel; for the
   default frequency set, which is closed under swapping the two components
   up to a sign, the order does not matter at all).  Centre with the window
   mean, ``Sigma = (1/W) sum_t x_c x_c^T`` and whiten with the *symmetric*
   inverse square root: ``z_t = (Sigma + reg I)^{-1/2} (x_t - mean)``.
2. ``D = max_{xi in Xi} |mean_t exp(i xi.z_t) - exp(-|xi|^2/2)| / (|xi|^3 + eps)``.
3. Coarse-grain ``z'_m = (z_{2m} + z_{2m+1}) / sqrt(2)`` (no re-centring, no
   re-whitening; an odd leftover sample is dropped) and repeat step 2 for
   depths ``k = 0 .. K-1`` (depth 0 = the whitened samples themselves).

Diagonal entries ``(i, i)``: the univariate analogue.  ``u_t = (x_t - mean) /
sqrt(var + reg)`` (``var`` with ``1/W``), ``D = max_r |mean_t exp(i r u_t) -
exp(-r^2/2)| / (r^3 + eps)`` over the distinct radii ``r = |xi|`` of ``Xi``,
with the same coarse-graining per depth.

Default ``Xi`` (:func:`default_xi`): radii ``{0.5, 1, 1.5, 2}`` x 8 angles
``theta = pi a / 8`` (``a = 0..7``), ``xi = r (cos theta, sin theta)``, radius-major
order, shape ``(32, 2)``.  Any ``(P, 2)`` array may be passed instead.

Implementation
--------------
Everything is vectorised over the ``C (C - 1) / 2`` unordered pairs (the lower
triangle is a mirror of the upper one); there is no Python loop over pairs.

* The 2x2 symmetric inverse square root is closed form: with ``a, d`` the
  regularised variances, ``b`` the covariance, ``s = sqrt(det(Sigma + reg I))``
  and ``t = sqrt(a + d + 2 s)``, ``(Sigma + reg I)^{-1/2} = [[d + s, -b],
  [-b, a + s]] / (t s)``.  ``det`` is computed as ``var_lo *
  residual_var(hi | lo)`` (symmetrised) ``+ reg (var_lo + var_hi) + reg^2``:
  non-negative by construction, without the cancellation of ``a d - b^2`` for
  (nearly) collinear pairs, and clamped to a tiny floor.
* The whitening map ``M`` is linear and symmetric, so it commutes with
  coarse-graining and ``xi . (M x) = (M xi) . x``: per pair the ``P`` frequency
  vectors are transformed once, and the per-channel centred samples are
  coarse-grained once (shared by all pairs).  The samples of all depths are
  concatenated along time (``W + W_1 + ... + W_{K-1}`` samples), giving a single
  ``(pairs, P, T_total)`` phase tensor; its cos / sin are averaged per depth by
  one matmul with a ``(T_total, K)`` segment-averaging matrix.
* In float32, cos / sin use a Cody-Waite range reduction and minimax
  polynomials (pure multiply-add, abs. error ~1e-7 for moderate phases),
  several times faster than XLA:CPU's ``cos`` / ``sin``; float64 input uses the
  exact ``jnp.cos`` / ``jnp.sin``.
* The centred window is rescaled by an exact power of two (``max |x_c|`` in
  ``[0.5, 1)``) and ``reg`` by the square of it, which leaves D unchanged but
  makes overflow of second moments / determinants impossible.

Numerical stability (constant / collinear channels)
---------------------------------------------------
No NaN or inf is produced for finite input (``|x| < ~1e38``), for any
``reg >= 0``, at any scale of the data (determinants and variances are clamped
to a tiny positive floor, phases are clipped before the trigonometry; ``reg > 0``
is what gives degenerate cases the meaning below).  Samples are shifted by the
first sample before centring, so an exactly constant channel has exactly zero
centred samples.  With ``reg > 0`` (channels whose variance is << ``reg``
behave approximately like constant ones):

* Constant channel ``i`` (diagonal): ``u = 0``, the ECF is 1 and
  ``D[k, i, i] = max_r (1 - exp(-r^2/2)) / (r^3 + eps)`` for every depth
  (= 0.932564... for the default ``Xi``, attained at ``r = 0.5``).
* Two constant channels: ``z = 0``, ``D = max_xi (1 - exp(-|xi|^2/2)) /
  (|xi|^3 + eps)``, the same number for the default ``Xi``.
* Constant channel ``i`` with a non-constant channel ``j``: ``Sigma + reg I`` is
  diagonal, ``z = (0, u_j)`` (components in ``(lo, hi)`` order), so ``D =
  max_xi |phi_j(xi_j) - exp(-|xi|^2/2)| / (|xi|^3 + eps)`` where ``phi_j`` is the
  (coarse-grained) ECF of the standardised channel ``j`` and ``xi_j`` the
  component of ``xi`` on channel ``j``'s axis.
* Collinear channels ``x_hi = alpha x_lo + beta`` (``alpha != 0``): the whitened
  cloud lies on the line spanned by ``e = (1, alpha) / sqrt(1 + alpha^2)``,
  ``z_t = e * c_t / sqrt(var_c + reg)`` with ``c_t = e . (x_t - mean)``,
  ``var_c = (1/W) sum c_t^2``; so ``D = max_xi |phi_c(xi . e) - exp(-|xi|^2/2)| /
  (|xi|^3 + eps)`` with ``phi_c`` the ECF of the standardised ``c``.  Directions
  ``xi`` orthogonal to ``e`` see an ECF of exactly 1, so collinear pairs score
  at least the "constant" value of those radii -- degenerate pairs are flagged
  as strongly non-Gaussian, never as NaN.  In float32 such pairs are accurate
  to ~1e-4 (the whitening matrix has entries ~ 1/sqrt(reg); typical error
  ~1e-6), float64 reproduces the formula to rounding.

Float32 is used unless the input is float64 (with x64 enabled).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["default_xi", "rg_pair_entries", "rg_tensor"]

_DEFAULT_RADII = (0.5, 1.0, 1.5, 2.0)
_NUM_ANGLES = 8


def default_xi() -> np.ndarray:
    """Default frequency set ``Xi``, a ``(32, 2)`` float64 NumPy array.

    Radii ``{0.5, 1, 1.5, 2}`` x angles ``pi a / 8`` (``a = 0..7``),
    ``xi = r (cos theta, sin theta)``, row ``8 * radius_index + a``.
    """
    r = np.asarray(_DEFAULT_RADII, dtype=np.float64)[:, None]
    th = np.pi * np.arange(_NUM_ANGLES, dtype=np.float64)[None, :] / _NUM_ANGLES
    return np.stack([r * np.cos(th), r * np.sin(th)], axis=-1).reshape(-1, 2)


def _coarse_grain(y: jax.Array) -> jax.Array:
    """``(y_{2m} + y_{2m+1}) / sqrt(2)`` along the last axis; odd leftover dropped."""
    n = y.shape[-1] // 2
    y = y[..., : 2 * n].reshape(y.shape[:-1] + (n, 2))
    return (y[..., 0] + y[..., 1]) * (1.0 / math.sqrt(2.0))


# Minimax coefficients (fitted in float64 on [-pi/2, pi/2]) for sin (odd, degree 9,
# max error 3.3e-9) and cos (even, degree 8, max error 4.7e-8).
_SIN_C = (0.9999999765897855, -0.16666647634578302, 0.008332899822308478,
          -0.00019800897698550485, 2.590488370618597e-06)
_COS_C = (0.9999999534664595, -0.499999053467402, 0.04166358468494015,
          -0.0013853704246530876, 2.3153930231686592e-05)
# Cody-Waite split of 2*pi: _TWO_PI_HI has 8 significant bits, so k * _TWO_PI_HI
# is exact in float32 for |k| < 2**16.
_TWO_PI_HI = 6.28125
_TWO_PI_LO = 2.0 * math.pi - 6.28125


def _fast_cos_sin(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(cos x, sin x) for float32 with pure multiply/add (XLA vectorises it).

    XLA:CPU's ``cos``/``sin`` are several times slower than this.  Measured
    absolute error <= 6e-7 for |x| <= 1e5 and <= 7e-6 up to 4e6.  ``x`` is
    clipped to +-2**22 (where a float32 phase has an ulp of 0.5 rad and is
    meaningless anyway) so the result is finite and ~bounded by 1 for any
    finite input.
    """
    x = jnp.clip(x, -4194304.0, 4194304.0)
    k = jnp.round(x * (1.0 / (2.0 * math.pi)))
    y = (x - k * _TWO_PI_HI) - k * _TWO_PI_LO      # y in [-pi, pi] (+ rounding)
    h = 0.5 * y                                    # half angle in [-pi/2, pi/2]
    h2 = h * h
    s0, s1, s2, s3, s4 = _SIN_C
    c0, c1, c2, c3, c4 = _COS_C
    sh = h * (s0 + h2 * (s1 + h2 * (s2 + h2 * (s3 + h2 * s4))))
    ch = c0 + h2 * (c1 + h2 * (c2 + h2 * (c3 + h2 * c4)))
    return 1.0 - 2.0 * sh * sh, 2.0 * sh * ch


def _all_depths(y: jax.Array, num_depths: int) -> jax.Array:
    """Concatenate ``y`` and its ``num_depths - 1`` successive coarse-grainings
    along the last (time) axis."""
    parts = [y]
    for _ in range(num_depths - 1):
        parts.append(_coarse_grain(parts[-1]))
    return jnp.concatenate(parts, axis=-1)


def _segment_matrix(W: int, num_depths: int, dtype) -> jax.Array:
    """``(T_total, K)`` matrix averaging each depth's segment of the time axis."""
    sizes = [W]
    for _ in range(num_depths - 1):
        sizes.append(sizes[-1] // 2)
    seg = np.zeros((sum(sizes), num_depths))
    start = 0
    for k, n in enumerate(sizes):
        seg[start:start + n, k] = 1.0 / n
        start += n
    return jnp.asarray(seg, dtype)


def _ecf_distance(phase: jax.Array, seg: jax.Array, gauss: jax.Array,
                  denom: jax.Array) -> jax.Array:
    """Per depth: max over frequencies of |mean_t exp(i phase) - gauss| / denom.

    ``phase``: ``(..., F, T_total)`` (all depths concatenated in time);
    ``seg``: ``(T_total, K)`` segment-averaging matrix; ``gauss``, ``denom``:
    ``(F,)``.  Returns ``(..., K)``.  float32 uses :func:`_fast_cos_sin`,
    float64 the exact ``jnp.cos`` / ``jnp.sin``.
    """
    if phase.dtype == jnp.float32:
        cos, sin = _fast_cos_sin(phase)
    else:
        cos, sin = jnp.cos(phase), jnp.sin(phase)
    # HIGHEST: no reduced-precision (e.g. TF32) matmul on accelerators.
    re_im = jnp.matmul(jnp.stack([cos, sin], axis=0), seg,
                       precision=jax.lax.Precision.HIGHEST)        # (2, ..., F, K)
    re = re_im[0] - gauss[:, None]
    im = re_im[1]
    ratio2 = (re * re + im * im) / jnp.square(denom)[:, None]
    return jnp.sqrt(jnp.max(ratio2, axis=-2))


def _concrete_numpy(xi):
    """Return ``xi`` as a float64 NumPy array if it is concrete, else ``None``."""
    if isinstance(xi, jax.core.Tracer):
        return None
    try:
        return np.asarray(xi, dtype=np.float64)
    except Exception:  # pragma: no cover - exotic array types
        return None


class _StaticXi:
    """A concrete frequency set as a hashable static argument of the jitted kernel."""

    __slots__ = ("array", "_key")

    def __init__(self, array: np.ndarray):
        self.array = np.array(array, dtype=np.float64)
        self.array.setflags(write=False)
        self._key = (self.array.shape, self.array.tobytes())

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _StaticXi) and self._key == other._key


def _check_window(shape, num_depths):
    if len(shape) < 2:
        raise ValueError(f"window must have shape (..., W, C); got {tuple(shape)}")
    K = int(num_depths)
    if K < 1:
        raise ValueError(f"num_depths must be >= 1, got {num_depths}")
    W = shape[-2]
    if W < 2 ** (K - 1):
        raise ValueError(f"W={W} too short for num_depths={K} (need W >= {2 ** (K - 1)})")
    return K


def rg_tensor(window, num_depths: int = 4, xi=None, eps: float = 1e-3,
              reg: float = 1e-6) -> jax.Array:
    """RG non-Gaussianity tensor of ``window`` (see the module docstring).

    Jitted: called directly (outside ``jax.jit``) it runs one compiled XLA
    program, compiled once per window shape / dtype, ``num_depths`` and
    concrete ``xi`` (``eps`` and ``reg`` are traced: new values do not
    recompile). Inside a traced function it inlines into the caller's program.

    Args:
      window: ``(..., W, C)`` array (time, channels), any leading batch axes.
      num_depths: ``K``, number of depths (static); requires ``W >= 2**(K-1)``.
      xi: ``(P, 2)`` frequency set ``Xi``; default :func:`default_xi`.  May be a
        traced array (then the diagonal uses all ``P`` radii, which gives the
        same maximum as the distinct ones).
      eps: denominator offset in ``|xi|^3 + eps``.
      reg: ridge added to covariances / variances before whitening.

    Returns:
      ``(..., K, C, C)`` array, symmetric in the last two axes, dtype float32
      (float64 for float64 input with x64 enabled).  Finite for finite input,
      including constant and collinear channels (values documented above).

    jit-, vmap- and grad-traceable; ``num_depths`` must be static under jit.
    """
    if not isinstance(window, jax.core.Tracer):
        window = jnp.asarray(window)
    K = _check_window(np.shape(window), num_depths)
    if xi is None:
        static_xi, dyn_xi = None, None
    else:
        xi_np = _concrete_numpy(xi)
        if xi_np is not None:
            if xi_np.ndim != 2 or xi_np.shape[1] != 2:
                raise ValueError(f"xi must have shape (P, 2); got {xi_np.shape}")
            static_xi, dyn_xi = _StaticXi(xi_np), None
        else:
            static_xi, dyn_xi = None, xi
    return _rg_tensor_jit(window, dyn_xi, eps, reg, num_depths=K, static_xi=static_xi)


def _rg_tensor_kernel(window, xi, eps, reg, num_depths, static_xi):
    if static_xi is not None:
        xi = static_xi.array
    return _rg_tensor_impl(window, num_depths, xi, eps, reg)


_rg_tensor_jit = jax.jit(_rg_tensor_kernel, static_argnames=("num_depths", "static_xi"))


def _rg_tensor_impl(window, num_depths: int = 4, xi=None, eps: float = 1e-3,
                    reg: float = 1e-6) -> jax.Array:
    """The un-jitted computation behind :func:`rg_tensor` (op by op when called eagerly)."""
    C = np.shape(window)[-1]
    iu, ju = np.triu_indices(C, 1)
    diag, off = _rg_parts(window, num_depths, xi, eps, reg, iu, ju)
    npairs = iu.size
    if npairs == 0:
        return diag[..., None]
    # --- assemble the symmetric (C, C) matrix with one gather ------------------
    idx = np.empty((C, C), dtype=np.int32)
    idx[np.arange(C), np.arange(C)] = np.arange(C)
    idx[iu, ju] = C + np.arange(npairs)
    idx[ju, iu] = C + np.arange(npairs)
    full = jnp.concatenate([diag, off], axis=-1)                     # (..., K, C + N)
    return jnp.take(full, jnp.asarray(idx), axis=-1)


def rg_pair_entries(window, pairs, num_depths: int = 4, xi=None, eps: float = 1e-3,
                    reg: float = 1e-6):
    """``(D[..., :, i, j] for (i, j) in pairs, the diagonal D[..., :, c, c])`` of
    :func:`rg_tensor` (shapes ``(..., K, len(pairs))`` and ``(..., K, C)``),
    computing only those pairs: the same operations entry by entry as the full
    tensor (each pair's whitening, phases and ECF are its own), so the values
    are the full tensor's, at a fraction of its cost when few pairs are needed
    (the flat ``rg`` / ``action_rg`` features keep 12 of C (C - 1) / 2 pairs).
    ``pairs``: a concrete sequence of channel index pairs (either order; a pair
    ``(c, c)`` reads the diagonal). Traceable, not jitted itself (it inlines
    into the caller's program)."""
    _check_window(np.shape(window), num_depths)
    C = np.shape(window)[-1]
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if p.size and (p.min() < 0 or p.max() >= C):
        raise ValueError(f"pairs must index the window's {C} channels, got {p.tolist()}")
    lo, hi = np.minimum(p[:, 0], p[:, 1]), np.maximum(p[:, 0], p[:, 1])
    offd = lo != hi
    uniq = sorted(set(zip(lo[offd].tolist(), hi[offd].tolist())))
    iu = np.asarray([a for a, _ in uniq], dtype=np.int64)
    ju = np.asarray([b for _, b in uniq], dtype=np.int64)
    diag, off = _rg_parts(window, num_depths, xi, eps, reg, iu, ju)
    pos = {q: C + n for n, q in enumerate(uniq)}
    idx = np.asarray([pos[(a, b)] if a != b else a for a, b in zip(lo.tolist(), hi.tolist())], dtype=np.int32)
    both = jnp.concatenate([diag, off], axis=-1)                      # (..., K, C + N)
    return jnp.take(both, jnp.asarray(idx), axis=-1), diag


def _rg_parts(window, num_depths, xi, eps, reg, iu, ju):
    """``(diag (..., K, C), off (..., K, N))``: the diagonal and the entries of the
    pairs ``(iu[n], ju[n])`` (``iu < ju``, NumPy index arrays) of the RG tensor."""
    x = jnp.asarray(window)
    dtype = x.dtype
    if not jnp.issubdtype(dtype, jnp.floating) or jnp.finfo(dtype).bits < 32:
        dtype = jnp.float32
    x = x.astype(dtype)
    if x.ndim < 2:
        raise ValueError(f"window must have shape (..., W, C); got {x.shape}")
    W, C = x.shape[-2:]
    K = int(num_depths)
    if K < 1:
        raise ValueError(f"num_depths must be >= 1, got {num_depths}")
    if W < 2 ** (K - 1):
        raise ValueError(f"W={W} too short for num_depths={K} (need W >= {2 ** (K - 1)})")

    # --- frequencies ------------------------------------------------------
    xi_np = default_xi() if xi is None else _concrete_numpy(xi)
    if xi_np is not None:
        if xi_np.ndim != 2 or xi_np.shape[1] != 2:
            raise ValueError(f"xi must have shape (P, 2); got {xi_np.shape}")
        xi_arr = jnp.asarray(xi_np, dtype)
        radii_np = np.unique(np.linalg.norm(xi_np, axis=1))
        radii = jnp.asarray(radii_np, dtype)
    else:
        xi_arr = jnp.asarray(xi, dtype)
        if xi_arr.ndim != 2 or xi_arr.shape[1] != 2:
            raise ValueError(f"xi must have shape (P, 2); got {xi_arr.shape}")
        radii = jnp.sqrt(jnp.sum(xi_arr * xi_arr, axis=-1))
    r2_xi = jnp.sum(xi_arr * xi_arr, axis=-1)                      # (P,)
    gauss_xi = jnp.exp(-0.5 * r2_xi)
    denom_xi = r2_xi * jnp.sqrt(r2_xi) + eps
    gauss_r = jnp.exp(-0.5 * radii * radii)                         # (R,)
    denom_r = radii ** 3 + eps
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype) * 1e6          # ~1e-32 in f32

    # --- centring (shift by the first sample: constants become exact zeros) --
    xt = jnp.swapaxes(x, -1, -2)                                     # (..., C, W)
    xt = xt - xt[..., :1]
    xc = xt - jnp.mean(xt, axis=-1, keepdims=True)
    # Exact power-of-two rescaling of the whole window so that max |xc| lies in
    # [0.5, 1): second moments and determinants cannot overflow.  Whitening
    # ``g x`` with ``reg`` equals whitening ``x`` with ``reg / g^2``, so ``reg`` is
    # rescaled accordingly (capped at 1e10, far beyond where D has saturated to
    # its "constant" value) and D is unchanged.
    amax = jnp.max(jnp.abs(xc), axis=(-2, -1), keepdims=True)
    _, ex = jnp.frexp(amax)
    xc = jnp.ldexp(xc, -ex)
    reg = jnp.minimum(jnp.ldexp(jnp.asarray(reg, dtype), -2 * ex[..., 0]), 1e10)  # (..., 1)
    var = jnp.mean(xc * xc, axis=-1)                                 # (..., C)

    # --- diagonal: univariate standardised channels ---------------------------
    # All depths at once: the coarse-grained samples of every depth are
    # concatenated along time (W + W_1 + ... samples); a (T_total, K) averaging
    # matrix turns the time sums into per-depth means.  One big fusion + one
    # matmul is much cheaper on XLA:CPU than K small reductions.
    seg = _segment_matrix(W, K, dtype)                               # (T, K)
    xcat = _all_depths(xc, K)                                        # (..., C, T)
    u = xcat * jax.lax.rsqrt(jnp.maximum(var + reg, tiny))[..., None]
    ph = radii[:, None] * u[..., :, None, :]                         # (..., C, R, T)
    diag = _ecf_distance(ph, seg, gauss_r, denom_r)                  # (..., C, K)
    diag = jnp.swapaxes(diag, -1, -2)                                # (..., K, C)

    if iu.size == 0:
        return diag, diag[..., :0]

    # --- per-pair 2x2 symmetric whitening -------------------------------------
    xa = xc[..., iu, :]                                              # (..., N, W)
    xb = xc[..., ju, :]
    va = var[..., iu]
    vb = var[..., ju]
    cov = jnp.mean(xa * xb, axis=-1)                                 # (..., N)
    # det(S) = va * resvar(b | a) = vb * resvar(a | b): non-negative, no cancellation.
    beta_ba = jnp.where(va > 0, cov / jnp.where(va > 0, va, 1.0), 0.0)
    beta_ab = jnp.where(vb > 0, cov / jnp.where(vb > 0, vb, 1.0), 0.0)
    res_b = jnp.mean(jnp.square(xb - beta_ba[..., None] * xa), axis=-1)
    res_a = jnp.mean(jnp.square(xa - beta_ab[..., None] * xb), axis=-1)
    det_s = 0.5 * (va * res_b + vb * res_a)
    a = va + reg
    d = vb + reg
    det = jnp.maximum(det_s + reg * (va + vb) + reg * reg, tiny)
    s = jnp.sqrt(det)
    t = jnp.sqrt(a + d + 2.0 * s)
    inv = 1.0 / (t * s)
    m11 = (d + s) * inv
    m22 = (a + s) * inv
    m12 = -cov * inv

    # Transformed frequencies f = M xi (M symmetric), (..., N, P).
    x1 = xi_arr[:, 0]
    x2 = xi_arr[:, 1]
    fa = m11[..., None] * x1 + m12[..., None] * x2
    fb = m12[..., None] * x1 + m22[..., None] * x2

    pa = xcat[..., iu, :]                                            # (..., N, T)
    pb = xcat[..., ju, :]
    ph = fa[..., :, None] * pa[..., :, None, :] + fb[..., :, None] * pb[..., :, None, :]
    off = _ecf_distance(ph, seg, gauss_xi, denom_xi)                 # (..., N, K)
    off = jnp.swapaxes(off, -1, -2)                                  # (..., K, N)
    return diag, off
