"""In-process replay: a seeded ring buffer of nested transitions (no Reverb)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import tree


class Transition(NamedTuple):
    observation: Any
    action: Any
    reward: Any
    discount: Any
    next_observation: Any


class ReplayBuffer:
    """Uniform sampling from a fixed-capacity ring buffer.

    ``add(obs, action, reward, discount, next_obs)`` stores one transition
    (observations may be nested dicts of arrays); ``sample(batch_size)`` draws
    indices uniformly with replacement from the seeded generator.
    """

    def __init__(self, capacity, seed=0):
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"replay capacity must be a positive int, got {capacity!r}")
        self.capacity = capacity
        self._rng = np.random.default_rng(seed)
        self._storage = None
        self._size = 0
        self._next = 0

    def __len__(self):
        return self._size

    def _allocate(self, example):
        def alloc(x):
            x = np.asarray(x)
            dtype = np.float32 if x.dtype == np.float64 else x.dtype
            return np.zeros((self.capacity,) + x.shape, dtype=dtype)
        self._storage = tree.map_structure(alloc, example)

    def add(self, observation, action, reward, discount, next_observation):
        item = Transition(observation, np.asarray(action), np.float32(reward),
                          np.float32(discount), next_observation)
        if self._storage is None:
            self._allocate(item)
        i = self._next

        def put(buf, x):
            buf[i] = x
        tree.map_structure(put, self._storage, item)
        self._next = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size):
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self._rng.integers(0, self._size, size=batch_size)
        return tree.map_structure(lambda buf: buf[idx], self._storage)
