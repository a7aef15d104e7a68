"""The residual's observation maps phi_t: every representation of the study.

A representation turns the residual env's observation stream (``observation``
o_t, ``expert_action`` b_t, ``record`` y_t) into a fixed-spec dict phi_t that
always holds ``observation`` and ``expert_action`` plus its feature blocks:

* ``features`` -- a flat vector (consumed by the MLP encoder),
* ``rg2d`` -- a ``(K, C, C)`` RG tensor (consumed by the CNN encoder),
* ``rg2d_seq`` -- ``(S, K, C, C)``, the last S tensors (consumed by the BiLSTM).

Action-effect channels (:func:`channel_layout`)
-----------------------------------------------
* ``actuated`` (default): per actuator j, ``b_j``, ``alpha*delta_j``, ``u_j`` and
  the change of the velocity of the joint actuator j drives (from the qvel part
  of the observation): C = 4m (12 hopper, 24 walker2d, 32 ant), laid out in four
  blocks ``[b | ad | u | dqd]``.
* ``full``: ``b, alpha*delta, u`` and the whole o_t - o_{t-1} (C = 3m + dim o).

The *observation-delta* channels (``moments``, ``rg``) are the qpos and qvel
parts of o_t - o_{t-1} (ant's 84 contact-force entries are left out).

A causal window of the last W = 64 records is kept; before W records exist it
is zero-padded at the old end, and ``fill = min(count, W) / W`` is appended to
every flat feature block (the mask/count). Statistics (moments, actmap) use
only the filled rows; the RG tensor sees the zero-padded window as specified.

Features are computed once per environment step by one jitted function of the
window (no Python loop over channel pairs); the replay buffer stores phi_t, so
learning never recomputes them.

Built-in representations
------------------------
``raw``, ``history`` (last H = 8 observations and commands), ``phase``
(``[cos phi, sin phi]``, see ``PHASE_COORDINATES``), ``moments`` /
``action_moments`` (window means, variances, correlations), ``actmap`` (per
actuator least squares ``dqd_j ~ A_j u_j + c_j``: slope, intercept, residual
variance), ``rg`` / ``action_rg`` (flat RG tensor, ``keep`` fixed pairs per
depth plus the diagonal), ``action_rg2d_full``, ``action_rg2d_seq``, the
combinations ``phase_rg``, ``phase_action_rg``, ``phase_action_moments``,
``phase_action_moments_actmap``, ``phase_action_rg2d_full``,
``phase_action_rg2d_full_actmap``, and ``oracle`` (privileged: the mode one-hot
and parameters; never ranked with the others).

Pair choice for the flat RG variants (fixed per env, never per step): for the
action-effect channels, the command-effect pairs ``(u_j, dqd_j)`` of every
actuator first, then ``(b_j, dqd_j)``, then ``(ad_j, dqd_j)``, then
``(u_j, dqd_k)`` for neighbouring actuators k = j+1; the first ``keep`` of that
list. For observation-delta channels: ``(dq_j, dqd_j)`` of each actuated joint,
then ``(dqd_j, dqd_{j+1})``. This is where an actuator's hidden map shows up
(the command and its effect); it needs no data, so it cannot leak anything.
"""

from __future__ import annotations

import collections
import dataclasses
import re
from typing import Callable, Dict

import dm_env
import jax
import jax.numpy as jnp
import numpy as np
from dm_env import specs

from residual_bench.features.rg import rg_tensor

WINDOW = 64
HISTORY = 8
SEQ_LEN = 8
SEQ_STRIDE = 8
NUM_DEPTHS = 4
KEEP = 12

# Phase coordinate per env: (obs index of the joint angle, obs index of its
# velocity, s_q [rad], s_qd [rad/s]). The right thigh (hopper, walker2d) and the
# first hip (ant) drive the gait; scales are the typical amplitudes of a gait
# cycle, so phi sweeps the circle once per stride.
PHASE_COORDINATES = {
    "hopper": (2, 8, 0.5, 5.0),      # thigh_joint: qpos[3] -> obs[2], qvel[3] -> obs[8]
    "walker2d": (2, 11, 0.5, 5.0),   # thigh_joint: qpos[3] -> obs[2], qvel[3] -> obs[11]
    "ant": (5, 19, 0.5, 5.0),        # hip_1: qpos[7] -> obs[5], qvel[6] -> obs[19]
}
ORACLE_MODES = ("clean", "delay", "mismatch", "nonlinear", "stress")


@dataclasses.dataclass(frozen=True)
class EnvInfo:
    """What a representation factory is told about the residual env."""

    env: str
    num_actuators: int
    obs_dim: int
    actuated_qvel_index: tuple      # observation index of each actuator's joint velocity
    actuated_qpos_index: tuple      # observation index of each actuator's joint angle
    obs_delta_index: tuple          # observation-delta channels (qpos + qvel parts)
    record_channels: tuple          # names of the residual env's record

    @classmethod
    def from_env(cls, residual_env):
        plant = residual_env.plant
        env = plant.task_id.split("/")[0]
        qvel = tuple(int(i) for i in plant.actuated_qvel_index())
        nq_obs = plant.physics.model.nq - plant.task.SKIP_QPOS
        nv = plant.physics.model.nv
        joints = plant.physics.model.actuator_trnid[:, 0]
        qpos = tuple(int(plant.physics.model.jnt_qposadr[j] - plant.task.SKIP_QPOS) for j in joints)
        return cls(env, residual_env.m, residual_env.obs_dim, qvel, qpos,
                   tuple(range(nq_obs + nv)), tuple(residual_env.record_channels()))


def channel_layout(info: EnvInfo, channels="actuated"):
    """(record indices, channel names) of a channel set."""
    m, n = info.num_actuators, info.obs_dim
    if channels == "actuated":
        idx = list(range(3 * m)) + [3 * m + k for k in info.actuated_qvel_index]
        names = list(info.record_channels[:3 * m]) + [f"dqd[{j}]" for j in range(m)]
    elif channels == "full":
        idx = list(range(3 * m + n))
        names = list(info.record_channels)
    else:
        raise ValueError(f"unknown channel set {channels!r}; allowed: 'actuated', 'full'")
    return np.asarray(idx), names


def action_pairs(m, keep):
    """Fixed pair list over actuated channels [b | ad | u | dqd] (see module doc)."""
    b, ad, u, dv = (lambda j: j), (lambda j: m + j), (lambda j: 2 * m + j), (lambda j: 3 * m + j)
    pairs = [(u(j), dv(j)) for j in range(m)] + [(b(j), dv(j)) for j in range(m)]
    pairs += [(ad(j), dv(j)) for j in range(m)] + [(u(j), dv((j + 1) % m)) for j in range(m)]
    return pairs[:keep]


def obs_pairs(info, keep):
    """Fixed pair list over observation-delta channels (see module doc)."""
    pos = {k: i for i, k in enumerate(info.obs_delta_index)}
    qp = [pos[k] for k in info.actuated_qpos_index]
    qv = [pos[k] for k in info.actuated_qvel_index]
    m = len(qp)
    pairs = [(qp[j], qv[j]) for j in range(m)] + [(qv[j], qv[(j + 1) % m]) for j in range(m)]
    pairs += [(qp[j], qp[(j + 1) % m]) for j in range(m)]
    return pairs[:keep]


# ----------------------------------------------------------------------------
# Feature blocks: pure functions of (window, fill mask, o, b, histories)
# ----------------------------------------------------------------------------

def _masked_moments(x, mask):
    """Means, variances and correlations (upper triangle) over masked rows."""
    w = mask[:, None]
    cnt = jnp.maximum(jnp.sum(mask), 1.0)
    mean = jnp.sum(x * w, 0) / cnt
    xc = (x - mean) * w
    cov = xc.T @ xc / cnt
    var = jnp.diag(cov)
    sd = jnp.sqrt(var + 1e-8)
    corr = cov / (sd[:, None] * sd[None, :])
    iu = np.triu_indices(x.shape[1], 1)
    return jnp.concatenate([mean, var, corr[iu]])


def _actmap(u, dv, mask):
    """Per actuator: slope, intercept, residual variance of dv ~ A u + c."""
    w = mask[:, None]
    cnt = jnp.maximum(jnp.sum(mask), 1.0)
    mu, mv = jnp.sum(u * w, 0) / cnt, jnp.sum(dv * w, 0) / cnt
    uc, vc = (u - mu) * w, (dv - mv) * w
    cuu, cuv, cvv = jnp.sum(uc * uc, 0) / cnt, jnp.sum(uc * vc, 0) / cnt, jnp.sum(vc * vc, 0) / cnt
    slope = cuv / (cuu + 1e-6)
    intercept = mv - slope * mu
    resid = jnp.maximum(cvv - slope * cuv, 0.0)
    return jnp.concatenate([slope, intercept, resid])


def _flat_rg(window, pairs, num_depths):
    d = rg_tensor(window, num_depths=num_depths)
    i, j = np.asarray([p[0] for p in pairs]), np.asarray([p[1] for p in pairs])
    diag = jnp.diagonal(d, axis1=-2, axis2=-1)
    return jnp.concatenate([d[:, i, j].ravel(), diag.ravel()])


_FN_CACHE = {}

BLOCKS = ("phase", "history", "moments", "action_moments", "actmap", "rg", "action_rg",
          "action_rg2d_full", "action_rg2d_seq", "oracle")


@dataclasses.dataclass
class Representation:
    """A stateful phi_t: keeps the causal window; ``__call__`` maps obs -> phi dict.

    Third-party representations registered with :func:`register_representation`
    provide the same four members: ``spec`` (``{key: dm_env spec}`` of the
    feature blocks), ``reset()``, ``__call__(obs, info=None)`` and ``privileged``.
    """

    name: str
    info: EnvInfo
    blocks: tuple
    channels: str = "actuated"
    window: int = WINDOW
    history: int = HISTORY
    num_depths: int = NUM_DEPTHS
    keep: int = KEEP
    seq_len: int = SEQ_LEN
    seq_stride: int = SEQ_STRIDE

    def __post_init__(self):
        bad = [b for b in self.blocks if b not in BLOCKS]
        if bad:
            raise ValueError(f"unknown feature blocks {bad}; allowed: {list(BLOCKS)}")
        info = self.info
        self.privileged = "oracle" in self.blocks
        self._act_idx, self.channel_names = channel_layout(info, self.channels)
        self._obs_delta_idx = 3 * info.num_actuators + np.asarray(info.obs_delta_index)
        self._record_dim = len(info.record_channels)
        key = (self.blocks, info, self.channels, self.window, self.history, self.num_depths, self.keep)
        if key not in _FN_CACHE:  # one compilation per configuration, shared by instances
            _FN_CACHE[key] = jax.jit(self._features)
        self._fn = _FN_CACHE[key]
        self.reset()
        out = self._compute(np.zeros(info.obs_dim), np.zeros(info.num_actuators))
        self.spec = collections.OrderedDict(
            (k, specs.Array(v.shape, np.float32, name=k)) for k, v in out.items())

    # -- state ---------------------------------------------------------------
    def reset(self):
        info = self.info
        self._win = np.zeros((self.window, self._record_dim), np.float32)
        self._count = 0
        self._obs_hist = np.zeros((self.history, info.obs_dim), np.float32)
        self._u_hist = np.zeros((self.history, info.num_actuators), np.float32)
        self._steps = 0
        if "action_rg2d_seq" in self.blocks:
            c = len(self._act_idx)
            self._seq = np.zeros((self.seq_len, self.num_depths, c, c), np.float32)
        self._oracle = None

    def push(self, record):
        """Append one record (a real transition) to the window."""
        self._win[:-1] = self._win[1:]
        self._win[-1] = record
        self._count += 1
        m = self.info.num_actuators
        self._u_hist[1:] = self._u_hist[:-1]
        self._u_hist[0] = record[2 * m:3 * m]

    def __call__(self, obs, info=None, first=False):
        """phi_t for a residual-env observation. ``info``: privileged info (oracle only)."""
        if first:
            self.reset()
        else:
            self.push(obs["record"])
        self._obs_hist[1:] = self._obs_hist[:-1]
        self._obs_hist[0] = obs["observation"]
        if self.privileged:
            self._oracle = oracle_vector(info, self.info.num_actuators)
        return self._compute(obs["observation"], obs["expert_action"])

    def _compute(self, o, b):
        fill = np.float32(min(self._count, self.window) / self.window)
        oracle = self._oracle if self._oracle is not None else np.zeros(
            oracle_dim(self.info.num_actuators), np.float32)
        out = self._fn(self._win, fill, np.asarray(self._obs_hist), np.asarray(self._u_hist), oracle)
        out = {k: np.asarray(v) for k, v in out.items()}
        if "action_rg2d_seq" in self.blocks:
            if self._count > 0 and (self._count - 1) % self.seq_stride == 0:
                self._seq[:-1] = self._seq[1:]
                self._seq[-1] = out["rg2d"]
            out["rg2d_seq"] = self._seq.copy()
            if "action_rg2d_full" not in self.blocks:
                del out["rg2d"]
        result = collections.OrderedDict(observation=np.asarray(o, np.float32),
                                         expert_action=np.asarray(b, np.float32))
        for k in ("features", "rg2d", "rg2d_seq"):
            if k in out:
                result[k] = out[k]
        return result

    def _features(self, win, fill, obs_hist, u_hist, oracle):
        info, m = self.info, self.info.num_actuators
        n_filled = jnp.round(fill * self.window)
        mask = (jnp.arange(self.window) >= self.window - n_filled).astype(jnp.float32)
        act = win[:, self._act_idx]
        flat, out = [], {}
        for blk in self.blocks:
            if blk == "phase":
                qi, vi, sq, sv = PHASE_COORDINATES[info.env]
                o = obs_hist[0]
                phi = jnp.arctan2(o[vi] / sv, o[qi] / sq)
                flat.append(jnp.stack([jnp.cos(phi), jnp.sin(phi)]))
            elif blk == "history":
                flat += [obs_hist.ravel(), u_hist.ravel()]
            elif blk == "moments":
                flat.append(_masked_moments(win[:, self._obs_delta_idx], mask))
            elif blk == "action_moments":
                flat.append(_masked_moments(act, mask))
            elif blk == "actmap":
                flat.append(_actmap(win[:, 2 * m:3 * m], win[:, 3 * m + np.asarray(info.actuated_qvel_index)], mask))
            elif blk == "rg":
                flat.append(_flat_rg(win[:, self._obs_delta_idx], obs_pairs(info, self.keep), self.num_depths))
            elif blk == "action_rg":
                flat.append(_flat_rg(act, action_pairs(m, self.keep), self.num_depths))
            elif blk in ("action_rg2d_full", "action_rg2d_seq"):
                out["rg2d"] = rg_tensor(act, num_depths=self.num_depths)
            elif blk == "oracle":
                flat.append(oracle)
        if flat or not out:
            flat.append(jnp.reshape(fill, (1,)))
            out["features"] = jnp.concatenate([jnp.ravel(f) for f in flat]).astype(jnp.float32)
        return out


def oracle_dim(m):
    return len(ORACLE_MODES) + 10 + 2 * m


def oracle_vector(info, m):
    """Mode one-hot, severity, and the mode's parameters (zeros where undefined)."""
    if info is None:
        raise ValueError("the oracle representation needs privileged_info()")
    v = np.zeros(oracle_dim(m), np.float32)
    v[ORACLE_MODES.index(info["mode"])] = 1.0
    p = info["params"]
    k = len(ORACLE_MODES)
    v[k] = info["severity"]
    for i, key in enumerate(("delay", "dead_zone", "power", "scale", "noise", "lag")):
        v[k + 1 + i] = p.get(key, 0.0)
    v[k + 7] = 1.0 if info.get("schedule") == "ramp" else 0.0
    v[k + 8] = 1.0 if info.get("schedule") == "switch" else 0.0
    v[k + 9] = info.get("step", 0) / 1000.0
    v[k + 10:k + 10 + m] = p.get("gains", np.ones(m))
    v[k + 10 + m:] = p.get("biases", np.zeros(m))
    return v


# ----------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------

_REGISTRY: Dict[str, Callable] = {}
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")

BUILTINS = {
    "raw": (),
    "history": ("history",),
    "phase": ("phase",),
    "moments": ("moments",),
    "action_moments": ("action_moments",),
    "actmap": ("actmap",),
    "rg": ("rg",),
    "action_rg": ("action_rg",),
    "action_rg2d_full": ("action_rg2d_full",),
    "action_rg2d_seq": ("action_rg2d_seq",),
    "phase_rg": ("phase", "rg"),
    "phase_action_rg": ("phase", "action_rg"),
    "phase_action_moments": ("phase", "action_moments"),
    "phase_action_moments_actmap": ("phase", "action_moments", "actmap"),
    "phase_action_rg2d_full": ("phase", "action_rg2d_full"),
    "phase_action_rg2d_full_actmap": ("phase", "actmap", "action_rg2d_full"),
    "oracle": ("oracle",),
}


def register_representation(name, factory, overwrite=False):
    """Register ``factory(env_info: EnvInfo, **kwargs) -> representation`` under ``name``.

    The representation must provide ``spec`` (OrderedDict of dm_env specs that
    includes ``observation`` and ``expert_action``), ``reset()``,
    ``__call__(obs, info=None, first=False)`` and ``privileged`` (bool). Its
    outputs are checked against the spec (shape) and for finiteness every step
    by :class:`RepresentationEnv`.
    """
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"representation name {name!r} is invalid: use lowercase letters, digits, '_'")
    if not callable(factory):
        raise ValueError(f"representation factory for {name!r} must be callable, got {factory!r}")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"representation {name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[name] = factory


def list_representations():
    return sorted(_REGISTRY)


def make_representation(name, info, **kwargs):
    if name not in _REGISTRY:
        import difflib
        close = difflib.get_close_matches(name, list(_REGISTRY), n=3)
        raise ValueError(f"unknown representation {name!r}" + (f"; did you mean {close}?" if close else "")
                         + f"; registered: {list_representations()}")
    return validate_representation(_REGISTRY[name](info, **kwargs), name)


def validate_representation(rep, name):
    """Check a representation object has the required members and spec keys."""
    for attr in ("spec", "reset", "privileged"):
        if not hasattr(rep, attr):
            raise ValueError(f"representation {name!r} lacks required member {attr!r}")
    if not callable(rep):
        raise ValueError(f"representation {name!r} is not callable (needs __call__(obs, info=None, first=False))")
    for key in ("observation", "expert_action"):
        if key not in rep.spec:
            raise ValueError(f"representation {name!r}: spec must include {key!r}, has {list(rep.spec)}")
    return rep


def _builtin_factory(name, blocks):
    def factory(info, **kwargs):
        return Representation(name, info, blocks, **kwargs)
    factory.__name__ = f"make_{name}"
    return factory


for _name, _blocks in BUILTINS.items():
    register_representation(_name, _builtin_factory(_name, _blocks))


class RepresentationEnv(dm_env.Environment):
    """dm_env wrapper: the residual env seen through a representation.

    Observations are phi_t (checked against the representation's spec and for
    finiteness every step); actions, rewards and discounts are the residual
    env's. The privileged info is passed only to privileged representations.
    """

    def __init__(self, residual_env, representation, **kwargs):
        self.env = residual_env
        info = EnvInfo.from_env(residual_env)
        if isinstance(representation, str):
            self.name = representation
            representation = make_representation(representation, info, **kwargs)
        else:
            self.name = getattr(representation, "name", type(representation).__name__)
            validate_representation(representation, self.name)
        self.rep = representation

    def _phi(self, ts, first):
        info = self.env.privileged_info() if self.rep.privileged else None
        phi = self.rep(ts.observation, info=info, first=first)
        spec = self.rep.spec
        if set(phi) != set(spec):
            raise ValueError(f"representation {self.name!r} returned keys {sorted(phi)}, spec has {sorted(spec)}")
        for k, s in spec.items():
            v = phi[k]
            if np.shape(v) != s.shape:
                raise ValueError(f"representation {self.name!r}: {k!r} has shape {np.shape(v)}, spec says {s.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"representation {self.name!r}: {k!r} has non-finite values")
        return ts._replace(observation=phi)

    def reset(self):
        return self._phi(self.env.reset(), first=True)

    def step(self, action):
        ts = self.env.step(action)
        return self._phi(ts, first=ts.first())

    def observation_spec(self):
        return self.rep.spec

    def action_spec(self):
        return self.env.action_spec()

    def reward_spec(self):
        return self.env.reward_spec()

    def discount_spec(self):
        return self.env.discount_spec()

    def privileged_info(self):
        return self.env.privileged_info()

    def close(self):
        self.env.close()
