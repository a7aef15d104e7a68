"""SAC actors (Acme's ``Actor`` methods) and the local agent that learns while acting."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from residual_bench.agents.sac import networks as nets


def _batch(obs):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32)[None], obs)


def _make_act(policy, deterministic):
    def act(params, obs, key):
        loc, scale = policy.apply(params, _batch(obs))
        if deterministic:
            return nets.mode(loc, scale)[0]
        key, sub = jax.random.split(key)
        a, _ = nets.sample_and_log_prob(loc, scale, sub)
        return a[0], key

    return jax.jit(act)


_cached_act = functools.lru_cache(maxsize=64)(_make_act)


def jit_act(policy, deterministic):
    """The jitted act function for ``policy``, shared between actors (no recompiles
    for every evaluation actor); a fresh one if the module is unhashable."""
    try:
        return _cached_act(policy, bool(deterministic))
    except TypeError:
        return _make_act(policy, bool(deterministic))


class SACActor:
    """Acts with the current policy parameters pulled from a variable source.

    ``deterministic=True`` is the evaluation actor: the tanh of the mean
    (no randomness; two calls on one observation give the same action).
    Actions come back as float64 numpy arrays of shape ``(|A|,)``.
    """

    def __init__(self, networks, variable_source=None, params=None, seed=0, deterministic=False):
        if variable_source is None and params is None:
            raise ValueError("SACActor needs a variable_source or params")
        self._source = variable_source
        self._params = params if params is not None else variable_source.get_variables(["policy"])[0]
        self._key = jax.random.PRNGKey(seed)
        self._deterministic = bool(deterministic)
        self._act = jit_act(networks.policy, self._deterministic)

    @property
    def params(self):
        return self._params

    def select_action(self, observation):
        if self._deterministic:
            return np.asarray(self._act(self._params, observation, self._key), dtype=np.float64)
        a, self._key = self._act(self._params, observation, self._key)
        return np.asarray(a, dtype=np.float64)

    def observe_first(self, timestep):
        pass

    def observe(self, action, next_timestep):
        pass

    def update(self, wait=False):
        if self._source is not None:
            self._params = self._source.get_variables(["policy"])[0]


class SACAgent:
    """Acme-style local agent: actor + replay + learner in one object.

    The first ``config.min_replay_size`` steps act uniformly at random (see
    ``SACConfig``); then each ``update()`` does ``updates_per_step`` learner
    steps and refreshes the actor's parameters, so the next action uses the
    newest policy (Acme's local agent with a variable update period of 1).

    Randomness from ``seed``: network init and the actor's sampling keys from
    ``jax.random.PRNGKey(seed)``; warm-up actions and replay indices each from
    ``numpy.random.default_rng(seed)`` (two generators; kept as trained so
    that shipped experts retrain bit-for-bit).
    """

    def __init__(self, env_spec, config, seed=0, encoder=None, critic_encoder=None):
        from residual_bench.agents.replay import ReplayBuffer
        from residual_bench.agents.sac.learning import SACLearner

        self.config = config
        self.spec = env_spec
        act_spec = env_spec.actions
        if not (hasattr(act_spec, "minimum") and len(act_spec.shape) == 1):
            raise ValueError(f"SACAgent expects a 1-d BoundedArray action spec in [-1, 1], got {act_spec!r}")
        self._low = np.broadcast_to(np.asarray(act_spec.minimum, np.float64), act_spec.shape)
        self._high = np.broadcast_to(np.asarray(act_spec.maximum, np.float64), act_spec.shape)
        if not (np.allclose(self._low, -1) and np.allclose(self._high, 1)):
            raise ValueError(f"SACAgent expects actions in [-1, 1], the spec has [{self._low}, {self._high}]; "
                             "wrap the environment to rescale")
        self.networks = nets.SACNetworks(act_spec.shape[0], config, encoder, critic_encoder)
        self.replay = ReplayBuffer(min(config.max_replay_size, 10_000_000), seed=seed)
        dummy = _batch(jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), env_spec.observations))
        key = jax.random.PRNGKey(seed)
        k_learn, k_act = jax.random.split(key)
        self.learner = SACLearner(self.networks, config, self.replay, k_learn, dummy)
        self.actor = SACActor(self.networks, self.learner, seed=int(jax.random.randint(k_act, (), 0, 2**31 - 1)))
        self._rng = np.random.default_rng(seed)
        self._last_obs = None
        self.num_observed = 0

    # Acme Actor interface
    def select_action(self, observation):
        if self.config.random_warmup and len(self.replay) < self.config.min_replay_size:
            return self._rng.uniform(-1.0, 1.0, size=self._low.shape)
        return self.actor.select_action(observation)

    def observe_first(self, timestep):
        self._last_obs = timestep.observation

    def observe(self, action, next_timestep):
        if self._last_obs is None:
            raise RuntimeError("SACAgent.observe called before observe_first")
        self.replay.add(self._last_obs, action, next_timestep.reward, next_timestep.discount,
                        next_timestep.observation)
        self._last_obs = next_timestep.observation
        self.num_observed += 1

    def update(self, wait=False):
        if len(self.replay) >= self.config.min_replay_size:
            for _ in range(self.config.updates_per_step):
                self.learner.step()
            self.actor.update()

    def eval_actor(self):
        """A deterministic actor (tanh of the mean) on a snapshot of the current policy."""
        return SACActor(self.networks, params=self.learner.get_variables(["policy"])[0], deterministic=True)
