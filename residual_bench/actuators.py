"""Hidden actuator modes g_z and their severity schedules.

The plant's ``Task.before_step`` calls :meth:`Actuator.apply` once per control
step with the agent's command ``u_t`` and the schedule's severity ``lam_t``; it
returns the applied control ``a_t = g_z(u_t, u_{t-1}, a_{t-1}, eps_t)`` before
clipping to the actuator range. ``lam = 0`` is exactly the identity for every
mode.

A mode has one or more *variants*, told apart by the parameters a task table
gives it (:data:`MODE_VARIANTS`). The v1 tables use the first variant of each
mode; later versions add graded and coupled variants (the v1 plants stay
bit-identical: a v1 variant reads and draws exactly what it did in v1).

==========  =====================================================================
mode        map at severity ``lam`` (full severity ``lam = 1`` in brackets)
==========  =====================================================================
clean       ``a = u``
delay       integer (``delay = d``): ``a_t = u_{t - round(lam d)}``;
            graded (``fractional_delay = d``, a float): with ``e = lam d``,
            ``k = floor(e)``, ``f = e - k``:
            ``a_t = (1 - f) u_{t-k} + f u_{t-k-1}``; zeros before the first
            command in both
mismatch    diagonal: ``a = g(lam) * u + lam c``, ``g(lam) = 1 + lam (g - 1)``
            [``M u + c``, ``M = diag(g)``];
            coupled (adds ``coupling``, ``min_effect``, ``reach``,
            ``max_correction``): a full ``M``,
            ``a = M(lam) u + lam c``, ``M(lam) = I + lam (M - I)``
nonlinear   ``a = (1 - lam) u + lam h(u)``,
            ``h(u) = sign(u) s (max(|u| - dz, 0) / (1 - dz))^p``
stress      ``a_t = a_{t-1} + beta(lam) (x_t - a_{t-1})``,
            ``x_t = h_lam(M_lam u~_t + c_lam) + lam sigma eps_t``,
            ``beta(lam) = 1 - lam (1 - beta)``, where ``u~_t`` is the delayed
            command of the delay variant (integer ``delay`` with a diagonal
            ``M``, or ``fractional_delay`` with a coupled ``M``)
==========  =====================================================================

Per-episode draws come from the generator handed to
:meth:`Actuator.new_episode`:

* diagonal: gains ``g_j ~ U[gain_low, gain_high]``, biases ``c_j ~ U[-bias, bias]``;
* coupled: ``M_jj ~ U[gain_low, gain_high]``, ``M_ij ~ U[-coupling, coupling]``
  (``i != j``), ``c_j ~ U[-bias, bias]``, redrawn until the draw has a
  minimum effect, ``mismatch_effect(M, c) >= min_effect`` (the mean over
  actuators of the largest error ``|a_j - u_j|`` over commands in the box),
  and every target ``|b| <= reach`` stays reachable, ``[-reach, reach]^m``
  inside ``M [-1, 1]^m + c`` (the exact inverse ``u* = M^-1 (b - c)`` is a
  valid command, ``|u*| <= 1``; ``reach = 1`` is the full range), with no
  correction larger than ``max_correction``: ``|u* - b| <= max_correction``
  (:func:`inverse_reach`; with ``max_correction`` = the residual's alpha, a
  bounded residual undoes every draw exactly on that box). The redraws use a
  child generator seeded by one draw from the episode's generator, so the
  episode stream advances by the same amount whatever the number of redraws;
* stress: the mismatch draw, then the noise sequence ``eps``.

The actuator's state (command history, ``a_{t-1}``) resets there too.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

MODES = ("clean", "delay", "mismatch", "nonlinear", "stress")
SCHEDULES = ("fixed", "ramp", "switch")

# Parameters each mode reads, with (kind, low, high, low_inclusive, high_inclusive)
# bounds. ``kind`` is "int" or "float".
PARAM_BOUNDS = {
    "delay": ("int", 0, 1000, True, True),
    "fractional_delay": ("float", 0.0, 1000.0, True, True),
    "gain_low": ("float", 0.0, math.inf, False, False),
    "gain_high": ("float", 0.0, math.inf, False, False),
    "bias": ("float", 0.0, 1.0, True, True),
    "coupling": ("float", 0.0, 1.0, True, True),
    "min_effect": ("float", 0.0, math.inf, True, False),
    "max_correction": ("float", 0.0, 2.0, False, True),
    "reach": ("float", 0.0, 1.0, False, True),
    "dead_zone": ("float", 0.0, 1.0, True, False),
    "power": ("float", 0.0, math.inf, False, False),
    "scale": ("float", 0.0, math.inf, False, False),
    "noise": ("float", 0.0, math.inf, True, False),
    "lag": ("float", 0.0, 1.0, False, True),
    "severity": ("float", 0.0, 1.0, True, True),
    "ramp_steps": ("int", 1, 10**7, True, True),
    "switch_low": ("int", 0, 10**7, True, True),
    "switch_high": ("int", 0, 10**7, True, True),
    "episode_length": ("int", 1, 10**7, True, True),
}

_DIAGONAL = ("gain_low", "gain_high", "bias")
_COUPLED = ("gain_low", "gain_high", "bias", "coupling", "min_effect", "reach", "max_correction")
_NONLINEAR = ("dead_zone", "power", "scale")

# The parameter set of each variant of each mode; a task table's [modes.<mode>]
# must give exactly the keys of one variant. The first variant of each mode is
# the v1 one.
MODE_VARIANTS = {
    "clean": {"identity": ()},
    "delay": {"integer": ("delay",), "graded": ("fractional_delay",)},
    "mismatch": {"diagonal": _DIAGONAL, "coupled": _COUPLED},
    "nonlinear": {"power": _NONLINEAR},
    "stress": {"integer": ("delay",) + _DIAGONAL + _NONLINEAR + ("noise", "lag"),
               "graded": ("fractional_delay",) + _COUPLED + _NONLINEAR + ("noise", "lag")},
}

# Every parameter a mode may read (the union over its variants).
MODE_KEYS = {mode: tuple(dict.fromkeys(k for keys in v.values() for k in keys))
             for mode, v in MODE_VARIANTS.items()}
SCHEDULE_KEYS = {
    "fixed": (),
    "ramp": ("ramp_steps",),
    "switch": ("switch_low", "switch_high"),
}

# Redraws allowed for a coupled mismatch draw before the parameters are refused.
MAX_REDRAWS = 10_000


def mode_variant(mode, keys, where=""):
    """The variant of ``mode`` whose parameter set is exactly ``keys``.

    Raises ``ValueError`` naming the unknown or missing keys and the allowed
    key sets.
    """
    if mode not in MODES:
        raise ValueError(f"unknown actuator mode {mode!r}{where}; allowed: {list(MODES)}")
    keys = set(keys)
    variants = MODE_VARIANTS[mode]
    allowed = " or ".join(f"{name} {sorted(k)}" for name, k in variants.items())
    unknown = sorted(keys - set(MODE_KEYS[mode]))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}{where} for mode {mode!r}; allowed: {allowed}")
    for name, k in variants.items():
        if keys == set(k):
            return name
    # the closest variant: the one sharing most keys
    name, best = max(variants.items(), key=lambda kv: (len(keys & set(kv[1])), -len(set(kv[1]) - keys)))
    missing, extra = sorted(set(best) - keys), sorted(keys - set(best))
    if extra:
        detail = (f"mixes variants: {extra} do not belong to the closest, {name} {sorted(best)}"
                  + (f", which is also missing {missing}" if missing else ""))
    else:
        detail = f"is missing {missing} (variant {name})"
    raise ValueError(f"mode {mode!r}{where} {detail}; the parameters must be exactly those of "
                     f"one variant: {allowed}")


def _describe(key):
    kind, lo, hi, lo_inc, hi_inc = PARAM_BOUNDS[key]
    left = "[" if lo_inc else "("
    right = "]" if hi_inc else ")"
    hi_s = "inf" if hi == math.inf else hi
    return f"{kind} in {left}{lo}, {hi_s}{right}"


def check_param(key, value, where=""):
    """Validate one parameter; return it converted to int/float.

    Raises ``ValueError`` naming the key, the bad value and the allowed range.
    """
    if key not in PARAM_BOUNDS:
        raise ValueError(f"unknown parameter {key!r}{where}; allowed: {sorted(PARAM_BOUNDS)}")
    kind, lo, hi, lo_inc, hi_inc = PARAM_BOUNDS[key]
    bad = ValueError(f"parameter {key!r}{where} = {value!r} is invalid: must be {_describe(key)}")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise bad
    if kind == "int":
        if float(value) != int(value) if math.isfinite(float(value)) else True:
            raise bad
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise bad
    ok_lo = value >= lo if lo_inc else value > lo
    ok_hi = value <= hi if hi_inc else value < hi
    if not (ok_lo and ok_hi):
        raise bad
    return value


def check_params(params, where=""):
    """Validate a dict of parameters, including the cross-key constraints."""
    out = {k: check_param(k, v, where) for k, v in params.items()}
    if "gain_low" in out and "gain_high" in out and out["gain_low"] > out["gain_high"]:
        raise ValueError(f"gain_low{where} = {out['gain_low']} must be <= gain_high = {out['gain_high']}")
    if "switch_low" in out and "switch_high" in out and out["switch_low"] > out["switch_high"]:
        raise ValueError(f"switch_low{where} = {out['switch_low']} must be <= switch_high = {out['switch_high']}")
    return out


def dead_zone_power(u, dead_zone, power, scale):
    """``h(u) = sign(u) * s * (max(|u| - dz, 0) / (1 - dz))^p`` (elementwise)."""
    mag = np.maximum(np.abs(u) - dead_zone, 0.0) / (1.0 - dead_zone)
    return np.sign(u) * scale * mag ** power


def mismatch_effect(matrix, biases):
    """Effect size of a mismatch draw: the mean over actuators ``j`` of the largest
    error ``|a_j - u_j|`` over commands in the box,
    ``mean_j (sum_i |M - I|_ji + |c_j|)``."""
    return float(_effects(np.asarray(matrix, dtype=np.float64), np.asarray(biases)))


def _effects(matrices, biases):
    """:func:`mismatch_effect` of one ``(M, c)`` or of stacked ones (the same reductions
    over the last axes, so a stacked entry is bit for bit its single value)."""
    dev = np.abs(matrices - np.eye(biases.shape[-1]))
    return np.mean(dev.sum(axis=-1) + np.abs(biases), axis=-1)


@functools.lru_cache(maxsize=None)
def _box_vertices(m):
    return np.array(list(itertools.product((-1.0, 1.0), repeat=m)))


def inverse_reach(matrix, biases, reach=1.0):
    """``(max |u*|, max |u* - b|)`` over targets ``b`` in ``[-reach, reach]^m``,
    where ``u* = M^-1 (b - c)`` is the exact inverse of ``a = M u + c``.

    The first is at most 1 iff every applied control in ``[-reach, reach]^m``
    has a command ``|u| <= 1`` (the box is inside ``M [-1, 1]^m + c``); the
    second is the largest correction a residual needs to invert the map there.
    ``u*`` is affine in ``b``, so the ``2^m`` vertices of the box give both
    exactly. ``(inf, inf)`` for a singular ``M``.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    vertices = reach * _box_vertices(len(biases))
    try:
        u = np.linalg.solve(matrix, (vertices - biases).T).T
    except np.linalg.LinAlgError:
        return math.inf, math.inf
    return float(np.max(np.abs(u))), float(np.max(np.abs(u - vertices)))


def full_range_reachable(matrix, biases, reach=1.0, tol=1e-9):
    """Whether every applied control in ``[-reach, reach]^m`` has a command
    ``|u| <= 1`` under ``a = M u + c`` (see :func:`inverse_reach`)."""
    return inverse_reach(matrix, biases, reach)[0] <= 1.0 + tol


def _uniform(u, low, high):
    """``Generator.uniform(low, high)`` from the doubles ``u`` it would read, bit for
    bit (numpy computes ``low + (high - low) * next_double``)."""
    return low + (high - low) * u


#: Largest batch of candidate redraws :func:`draw_coupled` checks at once, and the
#: number of candidates from which the closed-form filter pays for itself.
_MAX_DRAW_BATCH = 256
_FILTER_FROM = 8


def _reaches(matrices, biases, reach):
    """:func:`inverse_reach` of each stacked ``(M, c)``, bit for bit (one stacked
    solve: LAPACK solves each matrix as the single call does)."""
    vertices = reach * _box_vertices(biases.shape[1])
    try:
        sol = np.swapaxes(np.linalg.solve(matrices, np.swapaxes(vertices[None] - biases[:, None, :], 1, 2)), 1, 2)
    except np.linalg.LinAlgError:  # a singular one: one at a time (it gets (inf, inf))
        return [inverse_reach(mat, c, reach) for mat, c in zip(matrices, biases)]
    return list(zip(np.max(np.abs(sol), axis=(1, 2)), np.max(np.abs(sol - vertices), axis=(1, 2))))


def _may_reach(matrices, biases, reach, max_correction):
    """Which stacked ``(M, c)`` may pass :func:`inverse_reach`'s check: its two maxima
    in closed form (``u*`` is affine in ``b``, so over the box's vertices
    ``max_i |u*_i| = reach sum_j |inv_ij| + |(inv c)_i|``, and the same with
    ``inv - I`` for ``u* - b``), with slack 1e-6: far above the check's 1e-9 and the
    rounding between the two forms, so no draw the exact check accepts is dropped."""
    try:
        inv = np.linalg.inv(matrices)
    except np.linalg.LinAlgError:
        return np.ones(len(matrices), dtype=bool)
    shift = np.abs(np.einsum("kij,kj->ki", inv, biases))
    command = np.max(reach * np.abs(inv).sum(axis=2) + shift, axis=1)
    correction = np.max(reach * np.abs(inv - np.eye(inv.shape[1])).sum(axis=2) + shift, axis=1)
    return (command <= 1.0 + 1e-6) & (correction <= max_correction + 1e-6)


def draw_coupled(rng, m, gain_low, gain_high, bias, coupling, min_effect, reach, max_correction, where=""):
    """One coupled mismatch draw ``(M, c)`` (see the module docstring).

    Redrawn until ``mismatch_effect(M, c) >= min_effect`` and, for every target
    ``|b| <= reach``, the exact inverse is a valid command within
    ``max_correction`` of ``b`` (:func:`inverse_reach`). Uses one draw of
    ``rng`` (the seed of the redraws' own generator).

    The redraws are checked in batches of 1, 2, 4, ... candidates (one array of
    doubles and one stacked solve per batch; larger batches first drop, in closed
    form, the candidates that cannot pass): some tables accept the first draw,
    walker2d's v2 mismatch about one in 1500. Candidate ``i`` reads the doubles
    the ``i``-th attempt of a one-at-a-time loop reads (``M``'s diagonal, its
    off-diagonal entries in row order, then ``c``, each ``Generator.uniform``),
    and the first that passes wins, so the draw is that loop's, bit for bit.
    Doubles drawn past it are never used: the generator is private to this call.
    """
    sub = np.random.default_rng(int(rng.integers(0, 2**63)))
    diag, off = np.eye(m, dtype=bool), ~np.eye(m, dtype=bool)
    n_off = m * (m - 1)
    tried, batch = 0, 1
    while tried < MAX_REDRAWS:
        b = min(batch, MAX_REDRAWS - tried)
        tried += b
        batch = min(2 * batch, _MAX_DRAW_BATCH)
        u = sub.random((b, m + n_off + m))
        matrices = np.zeros((b, m, m))
        matrices[:, diag] = _uniform(u[:, :m], gain_low, gain_high)
        matrices[:, off] = _uniform(u[:, m:m + n_off], -coupling, coupling)
        biases = _uniform(u[:, m + n_off:], -bias, bias)
        cand = np.flatnonzero(_effects(matrices, biases) >= min_effect)
        if cand.size >= _FILTER_FROM:
            cand = cand[_may_reach(matrices[cand], biases[cand], reach, max_correction)]
        if cand.size == 0:
            continue
        for i, (command, correction) in zip(cand, _reaches(matrices[cand], biases[cand], reach)):
            if command <= 1.0 + 1e-9 and correction <= max_correction + 1e-9:
                return matrices[i].copy(), biases[i].copy()
    raise ValueError(
        f"mismatch{where}: no draw in {MAX_REDRAWS} on {m} actuators (gains U[{gain_low}, {gain_high}], "
        f"coupling {coupling}, bias {bias}) met min_effect = {min_effect} with every target |b| <= "
        f"reach = {reach} reachable by a command |u| <= 1 within max_correction = {max_correction} of b; "
        "allowed: parameters some draws satisfy (at gain g, bias c and row coupling sum k, a target "
        "|b| <= r needs about g - k >= r + |c| and |r (1 - g) - c| / g <= max_correction)")


class Schedule:
    """Severity over the steps of an episode: fixed, ramp or switch."""

    def __init__(self, kind, severity=1.0, ramp_steps=1000, switch_low=200, switch_high=600):
        if kind not in SCHEDULES:
            raise ValueError(f"unknown schedule {kind!r}; allowed: {list(SCHEDULES)}")
        self.kind = kind
        self.severity = float(severity)
        self.ramp_steps = int(ramp_steps)
        self.switch_low = int(switch_low)
        self.switch_high = int(switch_high)
        self.switch_step = None

    def new_episode(self, rng):
        if self.kind == "switch":
            self.switch_step = int(rng.integers(self.switch_low, self.switch_high + 1))

    def __call__(self, t):
        if self.kind == "fixed":
            return self.severity
        if self.kind == "ramp":
            return self.severity * min(1.0, t / self.ramp_steps)
        return self.severity if t >= self.switch_step else 0.0

    def info(self):
        d = {"schedule": self.kind, "max_severity": self.severity}
        if self.kind == "ramp":
            d["ramp_steps"] = self.ramp_steps
        if self.kind == "switch":
            d["switch_step"] = self.switch_step
        return d


@dataclass
class _Episode:
    gains: np.ndarray
    biases: np.ndarray
    eps: np.ndarray  # (episode_length, m) standard normal draws
    matrix: np.ndarray = None  # full M (coupled variants only)


class Actuator:
    """One hidden actuator mode for an ``m``-actuator plant."""

    def __init__(self, mode, num_actuators, params, episode_length=1000):
        if mode not in MODES:
            raise ValueError(f"unknown actuator mode {mode!r}; allowed: {list(MODES)}")
        keys = [k for k in MODE_KEYS[mode] if k in params]
        if mode != "clean" and not keys:
            missing = list(next(iter(MODE_VARIANTS[mode].values())))
            raise ValueError(f"mode {mode!r} needs parameters {missing}")
        self.variant = mode_variant(mode, keys)
        self.mode = mode
        self.m = int(num_actuators)
        self.params = {k: params[k] for k in keys}
        self.episode_length = int(episode_length)
        p = self.params
        self._graded = "fractional_delay" in p
        self._coupled = "coupling" in p
        self._max_delay = int(p.get("delay", 0))
        self._hist_size = (math.ceil(p["fractional_delay"]) if self._graded else self._max_delay) + 1
        self._episode = None
        self._apply = getattr(self, "_apply_" + mode)

    # -- episode state -------------------------------------------------------
    def new_episode(self, rng):
        """Draw this episode's parameters from ``rng`` and reset the state.

        The number of draws from ``rng`` depends only on the mode and variant,
        so a given generator state always yields the same episode.
        """
        m, p = self.m, self.params
        matrix = None
        if self.mode in ("mismatch", "stress") and self._coupled:
            matrix, biases = draw_coupled(rng, m, p["gain_low"], p["gain_high"], p["bias"], p["coupling"],
                                          p["min_effect"], p["reach"], p["max_correction"], f" ({self.mode})")
            gains = np.diag(matrix).copy()
        elif self.mode in ("mismatch", "stress"):
            gains = rng.uniform(p["gain_low"], p["gain_high"], size=m)
            biases = rng.uniform(-p["bias"], p["bias"], size=m)
        else:
            gains, biases = np.ones(m), np.zeros(m)
        if self.mode == "stress":
            # One draw per step of the episode, made now so stepping is cheap.
            eps = rng.standard_normal((self.episode_length + 1, m))
        else:
            eps = np.zeros((0, m))
        self._episode = _Episode(gains, biases, eps, matrix)
        self._history = np.zeros((self._hist_size, m))  # ring buffer of commands
        self._prev_applied = np.zeros(m)
        self._t = 0
        self._set_severity(0.0)

    @property
    def prev_applied(self):
        return self._prev_applied

    def episode_params(self):
        """The hidden per-episode parameters (for ``privileged_info``)."""
        d = dict(self.params)
        if self.mode in ("mismatch", "stress"):
            d["gains"] = self._episode.gains.copy()
            d["biases"] = self._episode.biases.copy()
            if self._coupled:
                d["matrix"] = self._episode.matrix.copy()  # full M; gains is its diagonal
        if self.mode == "stress":
            d["noise_draws"] = self._episode.eps.copy()  # eps_t for t = 0..T, standard normal
        return d

    # -- stepping ------------------------------------------------------------
    def apply(self, u, lam, low=-1.0, high=1.0):
        """Map command ``u`` at severity ``lam`` to the applied control, clipped."""
        if self._hist_size > 1:
            self._history[self._t % self._hist_size] = u
        if lam != self._lam_cached:
            self._set_severity(lam)
        a = self._apply(u, lam)
        np.maximum(a, low, out=a)  # np.clip(a, low, high), value for value, minus its dispatch
        np.minimum(a, high, out=a)
        self._prev_applied = a
        self._t += 1
        return a

    def _set_severity(self, lam):
        """Per-severity constants, recomputed only when the schedule moves."""
        p, e = self.params, self._episode
        self._lam_cached = lam
        self._d = int(round(lam * self._max_delay))
        if self._graded:
            delay = lam * p["fractional_delay"]
            self._k = int(math.floor(delay))
            self._f = delay - self._k
        self._g = 1.0 + lam * (e.gains - 1.0)
        self._c = lam * e.biases
        if e.matrix is not None:
            self._M = np.eye(self.m) + lam * (e.matrix - np.eye(self.m))
        self._beta = 1.0 - lam * (1.0 - p.get("lag", 1.0))
        self._sigma = lam * p.get("noise", 0.0)
        if "dead_zone" in p:
            self._inv_span = 1.0 / (1.0 - p["dead_zone"])

    def _past(self, k):
        """``u_{t-k}`` (zeros before the first command)."""
        if self._t - k < 0:
            return np.zeros(self.m)
        return self._history[(self._t - k) % self._hist_size].copy()

    def _delayed(self, u):
        if self._graded:
            k, f = self._k, self._f
            x = u.copy() if k == 0 else self._past(k)
            if f == 0.0:
                return x
            x *= 1.0 - f
            t = self._t - k - 1
            # u_{t-k-1}, read in place (zero before the first command: + 0.0 still turns -0.0 into 0.0)
            x += f * self._history[t % self._hist_size] if t >= 0 else 0.0
            return x
        d = self._d
        if d == 0:
            return u.copy()
        if self._t - d < 0:
            return np.zeros(self.m)
        return self._history[(self._t - d) % (self._max_delay + 1)].copy()

    def _apply_clean(self, u, lam):
        return u.copy()

    def _apply_delay(self, u, lam):
        return self._delayed(u)

    def _gain_bias(self, x):
        if self._coupled:
            if self._lam_cached == 0.0:
                return x
            x = self._M @ x
        else:
            x *= self._g
        x += self._c
        return x

    def _apply_mismatch(self, u, lam):
        return self._gain_bias(u.copy())

    def _nonlin(self, x, lam):
        """In place: ``(1 - lam) x + lam h(x)``."""
        if lam == 0.0:
            return x
        p = self.params
        mag = np.abs(x)
        mag -= p["dead_zone"]
        np.maximum(mag, 0.0, out=mag)
        mag *= self._inv_span
        if p["power"] == 2.0:
            mag *= mag
        else:
            mag **= p["power"]
        mag *= p["scale"]
        h = np.copysign(mag, x, out=mag)
        if lam == 1.0:
            return h
        h *= lam
        x *= 1.0 - lam
        x += h
        return x

    def _apply_nonlinear(self, u, lam):
        return self._nonlin(u.copy(), lam)

    def _apply_stress(self, u, lam):
        x = self._nonlin(self._gain_bias(self._delayed(u)), lam)
        if self._sigma != 0.0:
            x += self._sigma * self._episode.eps[min(self._t, self.episode_length)]
        beta = self._beta
        if beta == 1.0:  # no lag: exactly x (prev + (x - prev) can be 1 ulp off)
            return x
        prev = self._prev_applied
        x -= prev
        x *= beta
        x += prev
        return x
