"""The residual environment: a frozen expert plus a bounded correction.

The agent's action is ``delta_t in [-1, 1]^m``; the plant receives the command
``u_t = clip(b_t + alpha * delta_t, -1, 1)`` with ``b_t = expert(o_t)``.

Observation (``OrderedDict``):

* ``observation`` -- ``o_t``, the plant's observation vector;
* ``expert_action`` -- ``b_t``;
* ``record`` -- the action-effect record of the last transition,
  ``y_t = [b_{t-1}, alpha*delta_{t-1}, u_{t-1}, o_t - o_{t-1}]`` (zeros at the
  first step of an episode). Channel names: :meth:`ResidualEnv.record_channels`.

Rewards and discounts are the plant's, so the return of this env with
``delta == 0`` is the expert's return ``R(pi0)`` on the same seed.
"""

from __future__ import annotations

import collections

import dm_env
import numpy as np
from dm_env import specs

DEFAULT_ALPHA = 0.3


def record_channel_names(num_actuators, obs_dim):
    """Names of the record's channels: b[j], ad[j], u[j], do[k]."""
    m = num_actuators
    return ([f"b[{j}]" for j in range(m)] + [f"ad[{j}]" for j in range(m)]
            + [f"u[{j}]" for j in range(m)] + [f"do[{k}]" for k in range(obs_dim)])


class ResidualEnv(dm_env.Environment):
    """dm_env wrapper holding the plant and the frozen expert."""

    def __init__(self, plant, expert=None, alpha=None):
        if expert is None:
            from residual_bench import experts

            expert = experts.load(plant.layout.env)
        if not callable(expert):
            raise ValueError(f"expert must be a callable observation -> action, got {expert!r}")
        alpha = DEFAULT_ALPHA if alpha is None else alpha
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not np.isfinite(alpha) or not 0 < alpha <= 2:
            raise ValueError(f"alpha = {alpha!r} is invalid: must be a float in (0, 2]")
        self.plant = plant
        self.expert = expert
        self.alpha = float(alpha)
        self.m = plant.num_actuators
        self.obs_dim = plant.observation_spec()["observation"].shape[0]
        self._zeros_record = np.zeros(3 * self.m + self.obs_dim)
        self._reset_next = True
        self._obs = None
        self._b = None

    # -- layout -----------------------------------------------------------------
    def record_channels(self):
        return record_channel_names(self.m, self.obs_dim)

    def record_slices(self):
        """Slices of the record: ``b``, ``ad`` (alpha*delta), ``u``, ``do``."""
        m = self.m
        return {"b": slice(0, m), "ad": slice(m, 2 * m), "u": slice(2 * m, 3 * m),
                "do": slice(3 * m, 3 * m + self.obs_dim)}

    def privileged_info(self):
        return self.plant.privileged_info()

    # -- dm_env ---------------------------------------------------------------------
    def _expert_action(self, o):
        b = np.asarray(self.expert(o), dtype=np.float64).reshape(-1)
        if b.shape != (self.m,) or not np.isfinite(b).all():
            raise ValueError(f"expert returned {b!r}; expected {self.m} finite values")
        return np.clip(b, -1.0, 1.0)

    def _observe(self, o, record):
        self._obs = o
        self._b = self._expert_action(o)
        return collections.OrderedDict(observation=o, expert_action=self._b.copy(), record=record)

    def reset(self):
        ts = self.plant.reset()
        self._reset_next = False
        return ts._replace(observation=self._observe(ts.observation["observation"], self._zeros_record.copy()))

    def step(self, action):
        if self._reset_next:
            return self.reset()
        delta = np.asarray(action, dtype=np.float64)
        if delta.shape != (self.m,):
            raise ValueError(f"residual action has shape {delta.shape}, expected ({self.m},)")
        if not np.isfinite(delta).all():
            raise ValueError(f"residual action has non-finite entries: {delta.tolist()}")
        delta = np.clip(delta, -1.0, 1.0)
        b_prev, o_prev = self._b, self._obs
        ad = self.alpha * delta
        u = np.clip(b_prev + ad, -1.0, 1.0)
        ts = self.plant.step(u)
        o = ts.observation["observation"]
        record = np.concatenate((b_prev, ad, u, o - o_prev))
        if ts.last():
            self._reset_next = True
        return ts._replace(observation=self._observe(o, record))

    def rng_state(self):
        """The plant's generators between episodes (the expert is deterministic)."""
        return self.plant.rng_state()

    def set_rng_state(self, state):
        self.plant.set_rng_state(state)

    def observation_spec(self):
        n = self._zeros_record.size
        return collections.OrderedDict(
            observation=specs.Array((self.obs_dim,), np.float64, name="observation"),
            expert_action=specs.BoundedArray((self.m,), np.float64, -1.0, 1.0, name="expert_action"),
            record=specs.Array((n,), np.float64, name="record"),
        )

    def action_spec(self):
        return specs.BoundedArray((self.m,), np.float64, -1.0, 1.0, name="delta")

    def reward_spec(self):
        return self.plant.reward_spec()

    def discount_spec(self):
        return self.plant.discount_spec()

    def close(self):
        self.plant.close()
