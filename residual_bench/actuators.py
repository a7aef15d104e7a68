"""Hidden actuator modes g_z and their severity schedules.

The plant's ``Task.before_step`` calls :meth:`Actuator.apply` once per control
step with the agent's command ``u_t`` and the schedule's severity ``lam_t``; it
returns the applied control ``a_t = g_z(u_t, u_{t-1}, a_{t-1}, eps_t)`` before
clipping to the actuator range. ``lam = 0`` is exactly the identity for every
mode:

==========  =====================================================================
mode        map at severity ``lam`` (full severity ``lam = 1`` in brackets)
==========  =====================================================================
clean       ``a = u``
delay       ``a_t = u_{t - round(lam d)}``, zeros before the first command
mismatch    ``a = g(lam) * u + lam c``, ``g(lam) = 1 + lam (g - 1)``  [``M u + c``]
nonlinear   ``a = (1 - lam) u + lam h(u)``,
            ``h(u) = sign(u) s (max(|u| - dz, 0) / (1 - dz))^p``
stress      ``a_t = a_{t-1} + beta(lam) (x_t - a_{t-1})``,
            ``x_t = h_lam(M_lam u_{t-d(lam)} + c_lam) + lam sigma eps_t``,
            ``beta(lam) = 1 - lam (1 - beta)``
==========  =====================================================================

Per-episode draws (gains ``g_j ~ U[gain_low, gain_high]``, biases
``c_j ~ U[-bias, bias]``, the noise sequence ``eps``) come from the generator
handed to :meth:`Actuator.new_episode`. The actuator's state (command history,
``a_{t-1}``) resets there too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MODES = ("clean", "delay", "mismatch", "nonlinear", "stress")
SCHEDULES = ("fixed", "ramp", "switch")

# Parameters each mode reads, with (kind, low, high, low_inclusive, high_inclusive)
# bounds. ``kind`` is "int" or "float".
PARAM_BOUNDS = {
    "delay": ("int", 0, 1000, True, True),
    "gain_low": ("float", 0.0, math.inf, False, False),
    "gain_high": ("float", 0.0, math.inf, False, False),
    "bias": ("float", 0.0, 1.0, True, True),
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

MODE_KEYS = {
    "clean": (),
    "delay": ("delay",),
    "mismatch": ("gain_low", "gain_high", "bias"),
    "nonlinear": ("dead_zone", "power", "scale"),
    "stress": ("delay", "gain_low", "gain_high", "bias", "dead_zone", "power",
               "scale", "noise", "lag"),
}
SCHEDULE_KEYS = {
    "fixed": (),
    "ramp": ("ramp_steps",),
    "switch": ("switch_low", "switch_high"),
}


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


class Actuator:
    """One hidden actuator mode for an ``m``-actuator plant."""

    def __init__(self, mode, num_actuators, params, episode_length=1000):
        if mode not in MODES:
            raise ValueError(f"unknown actuator mode {mode!r}; allowed: {list(MODES)}")
        missing = [k for k in MODE_KEYS[mode] if k not in params]
        if missing:
            raise ValueError(f"mode {mode!r} needs parameters {missing}")
        self.mode = mode
        self.m = int(num_actuators)
        self.params = {k: params[k] for k in MODE_KEYS[mode]}
        self.episode_length = int(episode_length)
        p = self.params
        self._max_delay = int(p.get("delay", 0))
        self._episode = None
        self._apply = getattr(self, "_apply_" + mode)

    # -- episode state -------------------------------------------------------
    def new_episode(self, rng):
        """Draw this episode's parameters from ``rng`` and reset the state.

        The number of draws depends only on the mode, so a given generator
        state always yields the same episode.
        """
        m, p = self.m, self.params
        if self.mode in ("mismatch", "stress"):
            gains = rng.uniform(p["gain_low"], p["gain_high"], size=m)
            biases = rng.uniform(-p["bias"], p["bias"], size=m)
        else:
            gains, biases = np.ones(m), np.zeros(m)
        if self.mode == "stress":
            # One draw per step of the episode, made now so stepping is cheap.
            eps = rng.standard_normal((self.episode_length + 1, m))
        else:
            eps = np.zeros((0, m))
        self._episode = _Episode(gains, biases, eps)
        self._history = np.zeros((self._max_delay + 1, m))  # ring buffer of commands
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
        if self.mode == "stress":
            d["noise_draws"] = self._episode.eps.copy()  # eps_t for t = 0..T, standard normal
        return d

    # -- stepping ------------------------------------------------------------
    def apply(self, u, lam, low=-1.0, high=1.0):
        """Map command ``u`` at severity ``lam`` to the applied control, clipped."""
        if self._max_delay:
            self._history[self._t % (self._max_delay + 1)] = u
        if lam != self._lam_cached:
            self._set_severity(lam)
        a = self._apply(u, lam)
        np.clip(a, low, high, out=a)
        self._prev_applied = a
        self._t += 1
        return a

    def _set_severity(self, lam):
        """Per-severity constants, recomputed only when the schedule moves."""
        p, e = self.params, self._episode
        self._lam_cached = lam
        self._d = int(round(lam * self._max_delay))
        self._g = 1.0 + lam * (e.gains - 1.0)
        self._c = lam * e.biases
        self._beta = 1.0 - lam * (1.0 - p.get("lag", 1.0))
        self._sigma = lam * p.get("noise", 0.0)
        if "dead_zone" in p:
            self._inv_span = 1.0 / (1.0 - p["dead_zone"])

    def _delayed(self, u):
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
