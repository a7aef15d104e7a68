"""In-process replay: a seeded ring buffer of nested transitions (no Reverb)."""

from __future__ import annotations

import numbers
from typing import Any, NamedTuple

import jax
import numpy as np


class Transition(NamedTuple):
    observation: Any
    action: Any
    reward: Any
    discount: Any
    next_observation: Any


def _storage_dtype(x):
    return np.float32 if x.dtype == np.float64 else x.dtype


class ReplayBuffer:
    """Uniform sampling from a fixed-capacity ring buffer.

    ``add(obs, action, reward, discount, next_obs)`` stores one transition
    (observations may be nested dicts of arrays); ``sample(batch_size)`` draws
    indices uniformly with replacement from the seeded generator and returns a
    :class:`Transition` of arrays with a leading batch axis, observations with
    the structure of the first one added. float64 is stored as float32; other
    dtypes are kept.

    The observation structure is flattened once, at the first ``add``; later
    transitions must have the same structure and leaf shapes (checked: a
    mismatch raises ``ValueError`` naming the leaf) and are written leaf by
    leaf into preallocated arrays -- no per-step tree mapping.
    """

    def __init__(self, capacity, seed=0):
        if isinstance(capacity, bool) or not isinstance(capacity, numbers.Integral) or capacity < 1:
            raise ValueError(f"replay capacity must be a positive int, got {capacity!r}")
        self.capacity = int(capacity)
        self._rng = np.random.default_rng(seed)
        self._obs_def = None      # treedef of one observation
        self._obs_bufs = None     # list of (capacity, *shape) arrays, one per leaf
        self._next_bufs = None
        self._action = self._reward = self._discount = None
        self._names = None        # leaf paths, for error messages
        self._size = 0
        self._next = 0

    def __len__(self):
        return self._size

    @property
    def observation_structure(self):
        """The treedef of stored observations (None before the first add)."""
        return self._obs_def

    def _allocate(self, obs_leaves, action):
        cap = self.capacity

        def alloc(x):
            return np.zeros((cap,) + x.shape, dtype=_storage_dtype(x))

        self._obs_bufs = [alloc(x) for x in obs_leaves]
        self._next_bufs = [alloc(x) for x in obs_leaves]
        self._action = alloc(action)
        self._reward = np.zeros((cap,), np.float32)
        self._discount = np.zeros((cap,), np.float32)

    def _leaves(self, obs, what):
        leaves, treedef = jax.tree_util.tree_flatten(obs)
        if self._obs_def is not None and treedef != self._obs_def:
            raise ValueError(f"replay: {what} has structure {treedef}, expected {self._obs_def} "
                             "(the structure of the first observation added)")
        return leaves, treedef

    def add(self, observation, action, reward, discount, next_observation):
        obs, treedef = self._leaves(observation, "observation")
        nxt, next_def = self._leaves(next_observation, "next_observation")
        action = np.asarray(action)
        if self._obs_def is None:
            obs = [np.asarray(x) for x in obs]
            if next_def != treedef:
                raise ValueError(f"replay: next_observation has structure {next_def}, "
                                 f"observation has {treedef}")
            self._obs_def = treedef
            paths = jax.tree_util.tree_flatten_with_path(observation)[0]
            self._names = [jax.tree_util.keystr(p) or "<root>" for p, _ in paths]
            self._allocate(obs, action)
        for bufs, leaves, what in ((self._obs_bufs, obs, "observation"),
                                   (self._next_bufs, nxt, "next_observation")):
            for k, (buf, x) in enumerate(zip(bufs, leaves)):
                if np.shape(x) != buf.shape[1:]:
                    raise ValueError(f"replay: {what} leaf {self._names[k]} has shape {np.shape(x)}, "
                                     f"expected {buf.shape[1:]}")
        if action.shape != self._action.shape[1:]:
            raise ValueError(f"replay: action has shape {action.shape}, expected {self._action.shape[1:]}")
        i = self._next
        for bufs, leaves in ((self._obs_bufs, obs), (self._next_bufs, nxt)):
            for buf, x in zip(bufs, leaves):
                buf[i] = x
        self._action[i] = action
        self._reward[i] = reward
        self._discount[i] = discount
        self._next = (i + 1) % self.capacity
        if self._size < self.capacity:
            self._size += 1

    def sample(self, batch_size):
        if isinstance(batch_size, bool) or not isinstance(batch_size, numbers.Integral) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self._rng.integers(0, self._size, size=batch_size)
        unflatten = self._obs_def.unflatten
        # ndarray.take is several times faster than fancy indexing for row gathers
        return Transition(unflatten([b.take(idx, axis=0) for b in self._obs_bufs]),
                          self._action.take(idx, axis=0), self._reward.take(idx), self._discount.take(idx),
                          unflatten([b.take(idx, axis=0) for b in self._next_bufs]))
