"""SAC actors (Acme's ``Actor`` methods) and the local agent that learns while acting."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from residual_bench.agents.sac import networks as nets


def _batch(obs):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32)[None], obs)


def dummy_batch(observation_spec):
    """A batch of one all-zeros observation of ``observation_spec`` (what the networks
    are initialised on)."""
    return _batch(jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), observation_spec))


def _f32_leaves(obs):
    """The observation's leaves as float32 numpy copies (what ``_batch`` hands the policy)."""
    return [np.array(x, dtype=np.float32) for x in jax.tree_util.tree_leaves(obs)]


def _same_leaves(a, b):
    return len(a) == len(b) and all(x.shape == y.shape and x.tobytes() == y.tobytes() for x, y in zip(a, b))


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


TENSOR_KEYS = ("rg2d", "rg2d_seq")   # RG tensors, symmetric in their last two axes (features.rg)
SEQUENCE_KEYS = ("rg2d_seq",)         # the last S tensors, shifted by one per new tensor


def replay_layout(observation_spec, float16=False):
    """Replay storage hints for an observation spec: the RG tensor blocks
    (``rg2d``, ``rg2d_seq``) as upper triangles, ``rg2d_seq`` as shared frames,
    and with ``float16`` every block of two or more dimensions at half precision.
    All but float16 are exact (see ``residual_bench.agents.replay``). An encoder
    given to :class:`SACAgent` therefore meets ``rg2d_seq`` in the learner's
    updates as :class:`~residual_bench.agents.replay.Triangles` (its frames' upper
    triangles; ``.full()`` expands them) and in acting as the env's full tensors;
    the built-in encoders (``features.encoders``) read both."""
    if not isinstance(observation_spec, dict):
        return {}
    shapes = {k: tuple(getattr(v, "shape", ())) for k, v in observation_spec.items()}
    sym = tuple(k for k in TENSOR_KEYS if k in shapes and len(shapes[k]) >= 2
                and shapes[k][-1] == shapes[k][-2])
    seq = tuple(k for k in SEQUENCE_KEYS if k in shapes and len(shapes[k]) >= 3)
    half = tuple(k for k, s in shapes.items() if len(s) >= 2) if float16 else ()
    return {"symmetric": sym, "sequences": seq, "float16": half}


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

    The replay stores the observation layout of :func:`replay_layout` (each
    observation once; RG tensors as upper triangles; ``rg2d_seq`` as shared
    frames; float16 tensor blocks with ``config.replay_float16``). Building the
    agent raises ``ReplayMemoryError`` when ``max_replay_size`` transitions of
    this observation spec would not fit the memory available (the message has
    the bytes per transition and the totals). ``update()`` is pipelined: see
    its docstring.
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
        self.replay = ReplayBuffer(min(config.max_replay_size, 10_000_000), seed=seed,
                                   **replay_layout(env_spec.observations, config.replay_float16),
                                   observation_spec=env_spec.observations, action_shape=act_spec.shape)
        dummy = dummy_batch(env_spec.observations)
        key = jax.random.PRNGKey(seed)
        k_learn, k_act = jax.random.split(key)
        self.learner = SACLearner(self.networks, config, self.replay, k_learn, dummy)
        self.actor = SACActor(self.networks, self.learner, seed=int(jax.random.randint(k_act, (), 0, 2**31 - 1)))
        self._rng = np.random.default_rng(seed)
        self._last_obs = self._next_obs = self._spec = None
        self.num_observed = 0
        self.num_updates = 0
        self._warmup_actor = None

    # Acme Actor interface
    def select_action(self, observation):
        spec, self._spec = self._spec, None
        if self.config.random_warmup and len(self.replay) < self.config.min_replay_size:
            return self._rng.uniform(-1.0, 1.0, size=self._low.shape)
        if self.num_updates < self.config.critic_warmup_updates:
            # critic burn-in: the deterministic action of the (frozen) initial policy
            if self._warmup_actor is None:
                self._warmup_actor = SACActor(self.networks, params=self.learner.get_variables(["policy"])[0],
                                              deterministic=True)
            return self._warmup_actor.select_action(observation)
        if (spec is not None and spec[0] is observation and spec[4] is self.learner.state
                and spec[5] is self.actor._key and _same_leaves(spec[1], _f32_leaves(observation))):
            action, self.actor._key = spec[2], spec[3]     # computed by the last update (see update)
            return np.asarray(action, dtype=np.float64)
        return self.actor.select_action(observation)

    def observe_first(self, timestep):
        self._last_obs = timestep.observation
        self._spec = None

    def observe(self, action, next_timestep):
        if self._last_obs is None:
            raise RuntimeError("SACAgent.observe called before observe_first")
        self.replay.add(self._last_obs, action, next_timestep.reward, next_timestep.discount,
                        next_timestep.observation)
        self._last_obs = next_timestep.observation
        self._next_obs = None if next_timestep.last() else next_timestep.observation
        self.num_observed += 1

    def update(self, wait=False):
        """``updates_per_step`` learner steps, then the actor takes the new policy.

        The last step also computes the action the training actor will take on
        the observation just observed (the next ``select_action`` argument,
        unless the episode ended) inside the policy half of the update, and
        returns before the critic half has run: the environment steps while the
        critic learns. ``select_action`` uses that action only for that very
        observation (same object, same values) and consumes the actor's key as
        ``SACActor`` would, so actions and learning are bit-identical to acting
        after the update.
        """
        self._spec = None
        if len(self.replay) >= self.config.min_replay_size:
            n = self.config.updates_per_step
            nxt = self._next_obs
            for i in range(n):
                self.num_updates += 1
                if i == n - 1 and nxt is not None and self.num_updates >= self.config.critic_warmup_updates:
                    leaves = _f32_leaves(nxt)
                    act_obs = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(nxt), leaves)
                    old_key = self.actor._key
                    action, key = self.learner.step_and_act(act_obs, old_key)
                    self._spec = (nxt, leaves, action, key, self.learner.state, old_key)
                else:
                    self.learner.step()
            self.actor.update()

    # -- training snapshots ---------------------------------------------------------
    def save_state(self):
        """Everything the agent's training continues from, taken at an episode
        boundary: the learner's :class:`TrainingState` (numpy), the actor's key, the
        warm-up generator, the counters and the replay (the object itself: pickle
        it, see ``ReplayBuffer.__getstate__``). :meth:`load_state` on a fresh agent
        of the same spec, config and seed continues bit for bit."""
        if self._next_obs is not None or self._spec is not None:
            raise RuntimeError("SACAgent.save_state: not at an episode boundary (an episode is under way)")
        return {"learner": jax.tree_util.tree_map(np.asarray, self.learner.state),
                "actor_key": np.asarray(self.actor._key), "rng": self._rng.bit_generator.state,
                "num_observed": int(self.num_observed), "num_updates": int(self.num_updates),
                "replay": self.replay}

    def load_state(self, state):
        """Install :meth:`save_state`'s output (from an agent of the same spec,
        config and seed; the replay's capacity must match)."""
        missing = {"learner", "actor_key", "rng", "num_observed", "num_updates", "replay"} - set(state)
        if missing:
            raise ValueError(f"SACAgent.load_state: the state lacks {sorted(missing)}")
        replay = state["replay"]
        if replay.capacity != self.replay.capacity:
            raise ValueError(f"SACAgent.load_state: the saved replay holds up to {replay.capacity} transitions, "
                             f"this agent's up to {self.replay.capacity}")
        self.learner.restore(state["learner"])
        self.replay.__dict__.update(replay.__dict__)    # the learner samples from this very object
        self.actor.update()
        self.actor._key = jnp.asarray(state["actor_key"])
        self._rng.bit_generator.state = state["rng"]
        self.num_observed, self.num_updates = int(state["num_observed"]), int(state["num_updates"])
        self._last_obs = self._next_obs = self._spec = self._warmup_actor = None

    def eval_actor(self):
        """A deterministic actor (tanh of the mean) on a snapshot of the current policy."""
        return SACActor(self.networks, params=self.learner.get_variables(["policy"])[0], deterministic=True)
