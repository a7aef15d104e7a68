"""Representation state: the causal window behind a built-in phi_t.

A representation turns the residual env's observation stream (``observation``
o_t, ``expert_action`` b_t, ``record`` y_t) into a fixed-spec dict phi_t that
always holds ``observation`` and ``expert_action`` plus its feature blocks
(:mod:`residual_bench.features.blocks`):

* ``features`` -- a flat vector (consumed by the MLP encoder),
* ``rg2d`` -- a ``(K, C, C)`` RG tensor (consumed by the CNN encoder),
* ``rg2d_seq`` -- ``(S, K, C, C)``, the last S tensors (consumed by the BiLSTM).

A causal window of the last W = 64 records is kept; before W records exist it
is zero-padded at the old end, and ``fill = min(count, W) / W`` is appended to
every flat feature block (the mask/count). The last H = 8 observations and
commands are kept for the ``history`` and ``phase`` blocks.

Features are computed once per environment step by one jitted function of the
window; the replay buffer stores phi_t, so learning never recomputes them.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
from dm_env import specs

from residual_bench.features.blocks import BlockContext, current_flat_rg_kernel, feature_plan, get_blocks
from residual_bench.features.channels import EnvInfo, channel_layout

WINDOW = 64
HISTORY = 8
SEQ_LEN = 8
SEQ_STRIDE = 8
NUM_DEPTHS = 4
KEEP = 12

_POSITIVE_INT_FIELDS = ("window", "history", "num_depths", "keep", "seq_len", "seq_stride")


@dataclasses.dataclass
class Representation:
    """A stateful phi_t: keeps the causal window; ``__call__`` maps obs -> phi dict.

    Third-party representations registered with ``register_representation``
    provide the same four members: ``spec`` (``{key: dm_env spec}`` of the
    feature blocks), ``reset()``, ``__call__(obs, info=None, first=False)`` and
    ``privileged``.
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
        self.blocks = tuple(self.blocks)
        self._blocks = get_blocks(self.blocks)
        for f in _POSITIVE_INT_FIELDS:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"representation {self.name!r}: {f} = {v!r} is invalid: must be a positive int")
        info = self.info
        self._act_idx, self.channel_names = channel_layout(info, self.channels)
        self._record_dim = len(info.record_channels)
        ctx = BlockContext(info.layout, tuple(info.record_channels), self.channels, int(self.window),
                           int(self.history), int(self.num_depths), int(self.keep),
                           bool(getattr(info, "coupled_mismatch", False)), current_flat_rg_kernel())
        self._ctx = ctx
        self._plan = feature_plan(self._blocks, ctx)
        self.privileged = bool(self._plan.privileged_blocks)
        # a plan whose every output is a sequence (``action_rg2d_seq``) is computed only on
        # the steps its sequences take a new tensor (one in ``seq_stride``): the others
        # would compute a tensor no observation holds
        self._only_sequences = bool(self._plan.sequence_keys) and \
            set(self._plan.shapes) <= set(self._plan.sequence_keys)
        out = collections.OrderedDict(observation=(info.obs_dim,), expert_action=(info.num_actuators,))
        for k, shape in self._plan.shapes.items():
            out[k] = (self.seq_len,) + shape if k in self._plan.sequence_keys else shape
        self.spec = collections.OrderedDict((k, specs.Array(s, np.float32, name=k)) for k, s in out.items())
        self.reset()

    # -- state ---------------------------------------------------------------
    def reset(self):
        info = self.info
        self._win = np.zeros((self.window, self._record_dim), np.float32)
        self._count = 0
        self._obs_hist = np.zeros((self.history, info.obs_dim), np.float32)
        self._u_hist = np.zeros((self.history, info.num_actuators), np.float32)
        self._seq = {k: np.zeros(self.spec[k].shape, np.float32) for k in self._plan.sequence_keys}
        self._privileged = None

    def push(self, record):
        """Append one record (a real transition) to the window."""
        self._win[:-1] = self._win[1:]
        self._win[-1] = record
        self._count += 1
        m = self.info.num_actuators
        self._u_hist[1:] = self._u_hist[:-1]
        self._u_hist[0] = record[2 * m:3 * m]

    def __call__(self, obs, info=None, first=False):
        """phi_t for a residual-env observation. ``info``: privileged info (privileged blocks only)."""
        if first:
            self.reset()
        else:
            self.push(obs["record"])
        self._obs_hist[1:] = self._obs_hist[:-1]
        self._obs_hist[0] = obs["observation"]
        if self.privileged:
            self._privileged = tuple(self._read_privileged(blk, info) for blk in self._plan.privileged_blocks)
        return self._compute(obs["observation"], obs["expert_action"])

    def _read_privileged(self, blk, info):
        v = np.asarray(blk.read_privileged(info, self.info), np.float32)
        if v.shape != blk.shape(self._ctx):
            raise ValueError(f"feature block {blk.name!r} read privileged input of shape {v.shape}, "
                             f"declares {blk.shape(self._ctx)}")
        return v

    def _compute(self, o, b):
        fill = np.float32(min(self._count, self.window) / self.window)
        privileged = self._privileged if self.privileged else ()
        if privileged is None:
            raise ValueError(f"representation {self.name!r} is privileged: call it with privileged info")
        shift = self._count > 0 and (self._count - 1) % self.seq_stride == 0
        if shift or not self._only_sequences:
            out = self._plan.fn(self._win, fill, self._obs_hist, self._u_hist, privileged)
            out = {k: np.asarray(v) for k, v in out.items()}
        else:       # every output is a sequence that does not take a new tensor this step
            out = {}
        for k, seq in self._seq.items():
            if shift:
                seq[:-1] = seq[1:]
                seq[-1] = out[k]
            out[k] = seq.copy()
        result = collections.OrderedDict(observation=np.asarray(o, np.float32),
                                         expert_action=np.asarray(b, np.float32))
        for k in self._plan.shapes:
            result[k] = out[k]
        return result
