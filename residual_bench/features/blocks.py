"""Feature blocks: the pieces a built-in representation is made of, in one table.

A :class:`FeatureBlock` declares its output size (a function of the env layout
and the representation's configuration, :class:`BlockContext`), the inputs it
needs and a pure compute function. :data:`BLOCKS` is the table; adding a
built-in block is one entry there (plus its compute helper). A representation's
``features`` size is the sum of the declared sizes of its flat blocks plus one
(the fill); :func:`feature_plan` checks every block's computed shape against its
declaration once per configuration and compiles one jitted function for all of
a representation's blocks (no Python loop over channel pairs at run time).

Needs (what a block's compute function gets in :class:`BlockInputs`; the rest is
``None``, so a block that does not declare ``privileged`` cannot read it):

* ``window`` -- the causal window of the last W records ``win`` (W, record dim),
  its fill ``mask`` (W,) and the action-effect channels ``act`` (W, C);
* ``obs`` -- the last H observations ``obs_hist`` (H, dim o; row 0 is o_t) and
  commands ``u_hist`` (H, m);
* ``privileged`` -- the block's ``read_privileged(privileged_info, env_info)``,
  an array of the block's declared shape (the representation is then
  ``privileged`` and is never ranked with the others).

Outputs: flat blocks (``output="features"``) are concatenated in the
representation's block order, followed by ``fill = min(count, W) / W``; a tensor
block writes its own key (``rg2d``); a ``sequence`` block's key holds its last
``seq_len`` values, one taken every ``seq_stride`` records (``rg2d_seq``).
Statistics (moments, actmap) use only the filled rows; the RG tensor sees the
zero-padded window as specified.

Built-in blocks
---------------
``phase`` (``[cos phi, sin phi]``, phi = atan2(qd / 5, q / 0.5) of the plant's
gait joint, ``PlantLayout.gait_actuator``: the right thigh of hopper and
walker2d, the first hip of ant; the scales are typical amplitudes of a gait
cycle, so phi sweeps the circle once per stride), ``history`` (last H = 8
observations and commands), ``moments`` / ``action_moments`` (window means,
variances, correlations of the observation-delta / action-effect channels),
``actmap`` (per actuator least squares ``dqd_j ~ A_j u_j + c_j``: slope,
intercept, residual variance), ``rg`` / ``action_rg`` (flat RG tensor, ``keep``
fixed pairs per depth plus the diagonal, see
:mod:`residual_bench.features.channels`), ``action_rg2d_full`` (the
``(K, C, C)`` RG tensor of the action-effect window), ``action_rg2d_seq`` (its
last S values) and ``oracle`` (privileged: the mode one-hot and parameters).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from residual_bench.features.channels import LayoutView, action_pairs, channel_layout, obs_pairs
from residual_bench.features.rg import rg_pair_entries, rg_tensor

NEEDS = ("window", "obs", "privileged")
FEATURES = "features"

#: How the flat ``rg`` / ``action_rg`` blocks compute their entries: ``"pairs"``
#: (only the kept pairs and the diagonal, :func:`rg.rg_pair_entries`) or
#: ``"full"`` (the whole (K, C, C) tensor, then the kept entries read from it,
#: how every result recorded without a kernel was made). The values are the same
#: computation up to float32 rounding (~1e-6: XLA sums a different number of
#: pairs in a different order), so a stored result is re-run with the kernel
#: it was made with (a curve run's spec records it, ``flat_rg_kernel``).
FLAT_RG_KERNELS = ("pairs", "full")
#: the kernel of every result recorded without one
UNRECORDED_FLAT_RG_KERNEL = "full"
_FLAT_RG_KERNEL = contextvars.ContextVar("flat_rg_kernel", default="pairs")


@contextlib.contextmanager
def flat_rg_kernel(kernel):
    """Within the block, representations built compute flat RG features with
    ``kernel`` (one of :data:`FLAT_RG_KERNELS`; default outside: ``"pairs"``)."""
    if kernel not in FLAT_RG_KERNELS:
        raise ValueError(f"flat_rg_kernel must be one of {FLAT_RG_KERNELS}, got {kernel!r}")
    token = _FLAT_RG_KERNEL.set(kernel)
    try:
        yield kernel
    finally:
        _FLAT_RG_KERNEL.reset(token)


def current_flat_rg_kernel():
    """The flat RG kernel a representation built now uses (see :func:`flat_rg_kernel`)."""
    return _FLAT_RG_KERNEL.get()

PHASE_SCALE_Q = 0.5     # rad: typical amplitude of the gait joint's angle
PHASE_SCALE_QD = 5.0    # rad/s: typical amplitude of its velocity
ORACLE_MODES = ("clean", "delay", "mismatch", "nonlinear", "stress")


@dataclasses.dataclass(frozen=True)
class BlockContext(LayoutView):
    """Everything a block's size and compute may depend on (hashable: the jit cache key)."""

    layout: Any
    record_channels: tuple
    channels: str
    window: int
    history: int
    num_depths: int
    keep: int
    coupled_mismatch: bool = False
    flat_rg_kernel: str = "pairs"

    @functools.cached_property
    def act_idx(self):
        """Record indices of the action-effect channels (the ``channels`` set)."""
        return channel_layout(self, self.channels)[0]

    @property
    def num_channels(self):
        return len(self.act_idx)

    @functools.cached_property
    def obs_delta_idx(self):
        """Record indices of the observation-delta channels."""
        return 3 * self.num_actuators + np.asarray(self.obs_delta_index)

    @property
    def record_dim(self):
        return len(self.record_channels)


class BlockInputs(NamedTuple):
    win: Any = None
    mask: Any = None
    act: Any = None
    obs_hist: Any = None
    u_hist: Any = None
    privileged: Any = None


_INPUTS_OF_NEED = {"window": ("win", "mask", "act"), "obs": ("obs_hist", "u_hist"), "privileged": ("privileged",)}


@dataclasses.dataclass(frozen=True)
class FeatureBlock:
    """One feature block: name, declared output size, needs, compute function.

    ``size(ctx)`` is an int (a flat block's length) or a shape tuple (a tensor
    block); ``compute(ctx, inputs)`` must return exactly that shape.
    """

    name: str
    size: Callable[[BlockContext], Any]
    compute: Callable[[BlockContext, BlockInputs], Any]
    needs: tuple = ("window",)
    output: str = FEATURES
    sequence: bool = False
    read_privileged: Optional[Callable[[dict, Any], np.ndarray]] = None

    def __post_init__(self):
        bad = [n for n in self.needs if n not in NEEDS]
        if bad:
            raise ValueError(f"feature block {self.name!r}: unknown needs {bad}; allowed: {list(NEEDS)}")
        if self.privileged != (self.read_privileged is not None):
            raise ValueError(f"feature block {self.name!r}: a block needs 'privileged' exactly when it has "
                             "read_privileged")
        if self.sequence and self.output == FEATURES:
            raise ValueError(f"feature block {self.name!r}: a sequence block needs its own output key")

    @property
    def privileged(self):
        return "privileged" in self.needs

    def shape(self, ctx):
        """The declared output shape for one step."""
        s = self.size(ctx)
        return (int(s),) if np.ndim(s) == 0 else tuple(int(d) for d in s)

    def inputs(self, full: BlockInputs, privileged=None) -> BlockInputs:
        """``full`` restricted to this block's needs."""
        keep = {f for n in self.needs for f in _INPUTS_OF_NEED[n]}
        vals = {f: getattr(full, f) for f in BlockInputs._fields if f in keep and f != "privileged"}
        if self.privileged:
            vals["privileged"] = privileged
        return BlockInputs(**vals)


# ----------------------------------------------------------------------------
# Compute helpers: pure functions of the window, fill mask and histories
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


def _moments_size(c):
    return 2 * c + c * (c - 1) // 2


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


def _flat_rg(window, pairs, num_depths, kernel):
    if kernel == "full":
        d = rg_tensor(window, num_depths=num_depths)
        i, j = np.asarray([p[0] for p in pairs]), np.asarray([p[1] for p in pairs])
        return jnp.concatenate([d[:, i, j].ravel(), jnp.diagonal(d, axis1=-2, axis2=-1).ravel()])
    off, diag = rg_pair_entries(window, pairs, num_depths=num_depths)   # only the pairs kept
    return jnp.concatenate([off.ravel(), diag.ravel()])


def _phase(ctx, x):
    a = ctx.layout.gait_actuator
    qi, vi = ctx.layout.obs_qpos_index[a], ctx.layout.obs_qvel_index[a]
    o = x.obs_hist[0]
    phi = jnp.arctan2(o[vi] / PHASE_SCALE_QD, o[qi] / PHASE_SCALE_Q)
    return jnp.stack([jnp.cos(phi), jnp.sin(phi)])


def _actmap_block(ctx, x):
    m = ctx.num_actuators
    return _actmap(x.win[:, 2 * m:3 * m], x.win[:, 3 * m + np.asarray(ctx.actuated_qvel_index)], x.mask)


def oracle_dim(m, coupled=False):
    """Size of the oracle vector: one-hot, severity, 6 scalars, schedule flags,
    time, gains and biases; plus M's m(m-1) off-diagonal terms when coupled."""
    return len(ORACLE_MODES) + 10 + 2 * m + (m * (m - 1) if coupled else 0)


def oracle_vector(info, m, episode_length, coupled=False):
    """Mode one-hot, severity, and the mode's parameters (zeros where undefined).

    ``info``: the plant's ``privileged_info()``; the step is divided by the
    task's ``episode_length``, so it runs from 0 to 1 over an episode. The delay
    slot holds the delay in steps: v1's integer ``delay`` or v2's
    ``fractional_delay``. The gains are M's diagonal; with ``coupled`` (v2's
    full-M mismatch) M's off-diagonal terms follow, row by row.
    """
    if info is None:
        raise ValueError("the oracle representation needs privileged_info()")
    if isinstance(episode_length, bool) or not isinstance(episode_length, (int, np.integer)) or episode_length < 1:
        raise ValueError(f"episode_length = {episode_length!r} is invalid: must be a positive int")
    v = np.zeros(oracle_dim(m, coupled), np.float32)
    if info["mode"] not in ORACLE_MODES:
        raise ValueError(f"privileged info has mode {info['mode']!r}; allowed: {list(ORACLE_MODES)}")
    v[ORACLE_MODES.index(info["mode"])] = 1.0
    p = info["params"]
    k = len(ORACLE_MODES)
    v[k] = info["severity"]
    v[k + 1] = p.get("delay", p.get("fractional_delay", 0.0))
    for i, key in enumerate(("dead_zone", "power", "scale", "noise", "lag")):
        v[k + 2 + i] = p.get(key, 0.0)
    v[k + 7] = 1.0 if info.get("schedule") == "ramp" else 0.0
    v[k + 8] = 1.0 if info.get("schedule") == "switch" else 0.0
    v[k + 9] = info.get("step", 0) / episode_length
    v[k + 10:k + 10 + m] = p.get("gains", np.ones(m))
    v[k + 10 + m:k + 10 + 2 * m] = p.get("biases", np.zeros(m))
    if coupled and "matrix" in p:
        mat = np.asarray(p["matrix"], np.float64)
        v[k + 10 + 2 * m:] = mat[~np.eye(m, dtype=bool)]
    return v


def _rg2d(ctx, x):
    return rg_tensor(x.act, num_depths=ctx.num_depths)


# ----------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------

def _table(*blocks):
    table = {}
    for b in blocks:
        if b.name in table:
            raise ValueError(f"feature block {b.name!r} is defined twice")
        table[b.name] = b
    return table


BLOCKS = _table(
    FeatureBlock("phase", size=lambda c: 2, compute=_phase, needs=("obs",)),
    FeatureBlock("history", size=lambda c: c.history * (c.obs_dim + c.num_actuators), needs=("obs",),
                 compute=lambda c, x: jnp.concatenate([x.obs_hist.ravel(), x.u_hist.ravel()])),
    FeatureBlock("moments", size=lambda c: _moments_size(len(c.obs_delta_index)),
                 compute=lambda c, x: _masked_moments(x.win[:, c.obs_delta_idx], x.mask)),
    FeatureBlock("action_moments", size=lambda c: _moments_size(c.num_channels),
                 compute=lambda c, x: _masked_moments(x.act, x.mask)),
    FeatureBlock("actmap", size=lambda c: 3 * c.num_actuators, compute=_actmap_block),
    FeatureBlock("rg", size=lambda c: c.num_depths * (len(obs_pairs(c, c.keep)) + len(c.obs_delta_index)),
                 compute=lambda c, x: _flat_rg(x.win[:, c.obs_delta_idx], obs_pairs(c, c.keep), c.num_depths,
                                               c.flat_rg_kernel)),
    FeatureBlock("action_rg", size=lambda c: c.num_depths * (len(action_pairs(c.num_actuators, c.keep))
                                                             + c.num_channels),
                 compute=lambda c, x: _flat_rg(x.act, action_pairs(c.num_actuators, c.keep), c.num_depths,
                                               c.flat_rg_kernel)),
    FeatureBlock("action_rg2d_full", size=lambda c: (c.num_depths, c.num_channels, c.num_channels),
                 compute=_rg2d, output="rg2d"),
    FeatureBlock("action_rg2d_seq", size=lambda c: (c.num_depths, c.num_channels, c.num_channels),
                 compute=_rg2d, output="rg2d_seq", sequence=True),
    FeatureBlock("oracle", size=lambda c: oracle_dim(c.num_actuators, c.coupled_mismatch),
                 compute=lambda c, x: x.privileged,
                 needs=("privileged",),
                 read_privileged=lambda info, env: oracle_vector(info, env.num_actuators, env.episode_length,
                                                                 env.coupled_mismatch)),
)

# Output keys in the order they appear in a representation's spec.
OUTPUT_ORDER = (FEATURES,) + tuple(dict.fromkeys(b.output for b in BLOCKS.values() if b.output != FEATURES))


def get_blocks(names):
    """The :class:`FeatureBlock` records for block names (clear error for unknown ones)."""
    names = tuple(names)
    bad = [b for b in names if b not in BLOCKS]
    if bad:
        raise ValueError(f"unknown feature blocks {bad}; allowed: {list(BLOCKS)}")
    return tuple(BLOCKS[b] for b in names)


# ----------------------------------------------------------------------------
# The plan: checked shapes and one jitted function per configuration
# ----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FeaturePlan:
    """What :func:`feature_plan` returns for (blocks, ctx).

    ``shapes``: ``{output key: per-step shape}`` in spec order (``features`` is
    the sum of the flat blocks' declared sizes + 1); ``sequence_keys``: the keys
    whose spec is ``(seq_len,) + shape``; ``fn(win, fill, obs_hist, u_hist,
    privileged)`` returns ``{key: array}`` (``privileged``: a tuple with one array
    per privileged block, in block order).
    """

    shapes: dict
    sequence_keys: tuple
    privileged_blocks: tuple
    fn: Callable


_PLAN_CACHE = {}


def _input_structs(ctx):
    f32 = jnp.float32
    return BlockInputs(
        win=jax.ShapeDtypeStruct((ctx.window, ctx.record_dim), f32), mask=jax.ShapeDtypeStruct((ctx.window,), f32),
        act=jax.ShapeDtypeStruct((ctx.window, ctx.num_channels), f32),
        obs_hist=jax.ShapeDtypeStruct((ctx.history, ctx.obs_dim), f32),
        u_hist=jax.ShapeDtypeStruct((ctx.history, ctx.num_actuators), f32))


def feature_plan(blocks, ctx: BlockContext) -> FeaturePlan:
    """Check every block's computed shape against its declared size and jit them together."""
    blocks = tuple(blocks)
    key = (blocks, ctx)
    if key in _PLAN_CACHE:  # one check and one compilation per configuration, shared by instances
        return _PLAN_CACHE[key]
    structs = _input_structs(ctx)
    flat_size, shapes, seq_keys = 0, {}, []
    for blk in blocks:
        declared = blk.shape(ctx)
        priv = jax.ShapeDtypeStruct(declared, jnp.float32) if blk.privileged else None
        got = tuple(jax.eval_shape(lambda x, blk=blk: blk.compute(ctx, x), blk.inputs(structs, priv)).shape)
        if got != declared:
            raise ValueError(f"feature block {blk.name!r} computes shape {got} but declares {declared} "
                             f"(env {ctx.env!r}, channels {ctx.channels!r})")
        if blk.output == FEATURES:
            if len(declared) != 1:
                raise ValueError(f"feature block {blk.name!r} is flat but declares shape {declared}")
            flat_size += declared[0]
        elif blk.output in shapes:
            other = [b.name for b in blocks if b.output == blk.output]
            raise ValueError(f"feature blocks {other} all write {blk.output!r}; use one of them")
        else:
            shapes[blk.output] = declared
            if blk.sequence:
                seq_keys.append(blk.output)
    if flat_size or not shapes:
        shapes[FEATURES] = (flat_size + 1,)  # + fill
    shapes = {k: shapes[k] for k in OUTPUT_ORDER if k in shapes}
    window, act_idx = ctx.window, ctx.act_idx

    def fn(win, fill, obs_hist, u_hist, privileged):
        n_filled = jnp.round(fill * window)
        mask = (jnp.arange(window) >= window - n_filled).astype(jnp.float32)
        full = BlockInputs(win=win, mask=mask, act=win[:, act_idx], obs_hist=obs_hist, u_hist=u_hist)
        priv = iter(privileged)
        flat, out = [], {}
        for blk in blocks:
            y = blk.compute(ctx, blk.inputs(full, next(priv) if blk.privileged else None))
            if blk.output == FEATURES:
                flat.append(y)
            else:
                out[blk.output] = y
        if FEATURES in shapes:
            flat.append(jnp.reshape(fill, (1,)))
            out[FEATURES] = jnp.concatenate([jnp.ravel(f) for f in flat]).astype(jnp.float32)
        return out

    plan = FeaturePlan(shapes, tuple(seq_keys), tuple(b for b in blocks if b.privileged), jax.jit(fn))
    _PLAN_CACHE[key] = plan
    return plan
