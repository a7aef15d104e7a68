"""SAC actors (Acme's ``Actor`` methods) and the local agent that learns while acting."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from residual_bench.agents.sac import networks as nets


def _batch(obs):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32)[None], obs)


class SACActor:
    """Acts with the current policy parameters pulled from a variable source.

    ``deterministic=True`` is the evaluation actor: the tanh of the mean.
    """

    def __init__(self, networks, variable_source=None, params=None, seed=0, deterministic=False):
        if variable_source is None and params is None:
            raise ValueError("SACActor needs a variable_source or params")
        self._source = variable_source
        self._params = params if params is not None else variable_source.get_variables(["policy"])[0]
        self._key = jax.random.PRNGKey(seed)
        policy = networks.policy

        def act(params, obs, key):
            loc, scale = policy.apply(params, _batch(obs))
            if deterministic:
                return nets.mode(loc, scale)[0]
            key, sub = jax.random.split(key)
            a, _ = nets.sample_and_log_prob(loc, scale, sub)
            return a[0], key

        self._deterministic = deterministic
        self._act = jax.jit(act)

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
    steps and refreshes the actor's parameters.
    """

    def __init__(self, env_spec, config, seed=0, encoder=None, critic_encoder=None):
        from residual_bench.agents.replay import ReplayBuffer
        from residual_bench.agents.sac.learning import SACLearner

        self.config = config
        self.spec = env_spec
        act_spec = env_spec.actions
        self._low, self._high = np.asarray(act_spec.minimum), np.asarray(act_spec.maximum)
        if not (np.allclose(self._low, -1) and np.allclose(self._high, 1)):
            raise ValueError("SACAgent expects actions in [-1, 1]; wrap the environment to rescale")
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
        return SACActor(self.networks, params=self.learner.get_variables(["policy"])[0], deterministic=True)
