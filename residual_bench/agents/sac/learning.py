"""The SAC learner: one jitted update of critics, actor and temperature.

As in Acme's ``sac/learning.py``: the three losses are computed from the same
(pre-update) parameters, each optimiser steps its own parameters, then the
target critics move by Polyak averaging with rate ``tau``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from residual_bench.agents import lockstep, memory
from residual_bench.agents.sac import networks as nets
from residual_bench.agents.specs import Learner


class TrainingState(NamedTuple):
    policy_params: Any
    q_params: Any
    target_q_params: Any
    log_alpha: Any
    policy_opt: Any
    q_opt: Any
    alpha_opt: Any
    key: Any
    steps: Any


def _parts(networks, config, target_entropy):
    """The SAC update in two halves, and both at once.

    ``policy_part(state, batch)``: temperature and actor steps (and the new
    key and step count); ``critic_part(state, batch, k_critic)``: critic step and
    Polyak averaging. Both read only the *pre-update* ``state`` (as Acme's
    update does), so they are independent given ``k_critic``.
    ``both_parts(state, batch)``: their results in one, the update's form.
    """
    policy, critic = networks.policy, networks.critic
    opt_p = optax.adam(config.learning_rate)
    opt_q = optax.adam(config.critic_learning_rate or config.learning_rate)
    opt_a = optax.adam(config.temperature_learning_rate or config.learning_rate)

    # ``f*``: the encoder's outputs for the observations, when computed outside the
    # networks (``joint_losses``); None: each network applies its own encoder
    def alpha_loss(log_alpha, policy_params, obs, key, f_p=None):
        loc, scale = policy.apply(policy_params, obs, f_p)
        _, log_prob = nets.sample_and_log_prob(loc, scale, key)
        return jnp.mean(jnp.exp(log_alpha) * jax.lax.stop_gradient(-log_prob - target_entropy))

    def critic_loss(q_params, policy_params, target_q_params, alpha, batch, key, f_q=None, f_pn=None, f_tn=None):
        q = critic.apply(q_params, batch.observation, batch.action, f_q)
        loc, scale = policy.apply(policy_params, batch.next_observation, f_pn)
        next_a, next_logp = nets.sample_and_log_prob(loc, scale, key)
        next_q = critic.apply(target_q_params, batch.next_observation, next_a, f_tn)
        next_v = jnp.min(next_q, axis=-1) - alpha * next_logp
        target = jax.lax.stop_gradient(
            batch.reward * config.reward_scale + batch.discount * config.discount * next_v)
        err = q - target[:, None]
        return 0.5 * jnp.mean(jnp.square(err)), jnp.mean(q)

    def actor_loss(policy_params, q_params, alpha, obs, key, f_p=None, f_q=None):
        loc, scale = policy.apply(policy_params, obs, f_p)
        a, logp = nets.sample_and_log_prob(loc, scale, key)
        q = jnp.min(critic.apply(q_params, obs, a, f_q), axis=-1)
        loss = jnp.mean(alpha * logp - q)
        if config.delta_l2 > 0:    # an L2 penalty on the residual action
            loss = loss + config.delta_l2 * jnp.mean(jnp.sum(jnp.square(a), axis=-1))
        return loss, -jnp.mean(logp)

    def split_keys(state: TrainingState):
        """``(next state key, k_alpha, k_critic, k_actor)``: one order for both forms of the update."""
        return jax.random.split(state.key, 4)

    def policy_apply(state: TrainingState, key, a_grad, p_grad):
        """The temperature and actor optimiser steps, given their gradients."""
        upd, alpha_opt = opt_a.update(a_grad, state.alpha_opt)
        log_alpha = optax.apply_updates(state.log_alpha, upd)
        upd, policy_opt = opt_p.update(p_grad, state.policy_opt)
        policy_params = optax.apply_updates(state.policy_params, upd)
        learned = dict(policy_params=policy_params, log_alpha=log_alpha, policy_opt=policy_opt,
                       alpha_opt=alpha_opt)
        if config.critic_warmup_updates > 0:   # critic burn-in: policy and temperature wait
            frozen = state.steps < config.critic_warmup_updates
            learned = jax.tree_util.tree_map(lambda new, old: jnp.where(frozen, old, new), learned,
                                             dict(policy_params=state.policy_params, log_alpha=state.log_alpha,
                                                  policy_opt=state.policy_opt, alpha_opt=state.alpha_opt))
        return dict(learned, key=key, steps=state.steps + 1)

    def critic_apply(state: TrainingState, c_grad):
        """The critic optimiser step and Polyak averaging, given the critic gradient."""
        upd, q_opt = opt_q.update(c_grad, state.q_opt)
        q_params = optax.apply_updates(state.q_params, upd)
        target = optax.incremental_update(q_params, state.target_q_params, config.tau)
        return dict(q_params=q_params, target_q_params=target, q_opt=q_opt)

    def policy_part(state: TrainingState, batch):
        key, k_alpha, k_critic, k_actor = split_keys(state)
        alpha = jnp.exp(state.log_alpha)
        a_loss, a_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, state.policy_params,
                                                        batch.observation, k_alpha)
        (p_loss, entropy), p_grad = jax.value_and_grad(actor_loss, has_aux=True)(
            state.policy_params, state.q_params, alpha, batch.observation, k_actor)
        metrics = {"actor_loss": p_loss, "alpha_loss": a_loss, "alpha": alpha, "entropy": entropy}
        return policy_apply(state, key, a_grad, p_grad), k_critic, metrics

    def critic_part(state: TrainingState, batch, k_critic):
        alpha = jnp.exp(state.log_alpha)
        (c_loss, q_mean), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(
            state.q_params, state.policy_params, state.target_q_params, alpha, batch, k_critic)
        return critic_apply(state, c_grad), {"critic_loss": c_loss, "q_mean": q_mean}

    def joint_losses(encoder, state: TrainingState, batch, keys):
        """The gradients of ``alpha_loss``, ``actor_loss`` and ``critic_loss`` as one
        gradient of their sum over (log_alpha, policy, critic parameters), each loss
        seeing the others' parameters through ``stop_gradient`` (so each gradient is
        its own loss's), with the shared encoder applied once per batch for two
        parameter sets (:func:`networks.encode_pair`): observations for policy and
        critic, next observations for policy and target critic."""
        k_alpha, k_critic, k_actor = keys
        alpha = jnp.exp(state.log_alpha)
        sg = jax.lax.stop_gradient
        obs = batch.observation

        def loss(log_alpha, policy_params, q_params):
            enc = lambda params: params["params"]["encoder"]
            f_p, f_q = nets.encode_pair(encoder, enc(policy_params), enc(q_params), obs)
            f_pn, f_tn = sg(nets.encode_pair(encoder, enc(policy_params), enc(state.target_q_params),
                                             batch.next_observation))
            a_loss = alpha_loss(log_alpha, sg(policy_params), obs, k_alpha, sg(f_p))
            p_loss, entropy = actor_loss(policy_params, sg(q_params), alpha, obs, k_actor, f_p, sg(f_q))
            c_loss, q_mean = critic_loss(q_params, sg(policy_params), state.target_q_params, alpha, batch,
                                         k_critic, f_q, f_pn, f_tn)
            return a_loss + p_loss + c_loss, (a_loss, p_loss, entropy, c_loss, q_mean)

        (_, (a_loss, p_loss, entropy, c_loss, q_mean)), grads = jax.value_and_grad(
            loss, argnums=(0, 1, 2), has_aux=True)(state.log_alpha, state.policy_params, state.q_params)
        return grads, {"actor_loss": p_loss, "alpha_loss": a_loss, "alpha": alpha, "entropy": entropy}, \
            {"critic_loss": c_loss, "q_mean": q_mean}

    def both_parts(state: TrainingState, batch):
        """``policy_part`` and ``critic_part`` of one update: ``(pol, cri, mp, mc)``.
        Where the policy and the critics share a parameterised encoder, one joint
        gradient (:func:`joint_losses`) reads each batch once for both; the values
        are the two parts' up to float32 rounding. Otherwise the two parts as they
        are (bit for bit)."""
        encoder = nets.shared_encoder(networks, state.policy_params, state.q_params)
        if encoder is None:
            pol, k_critic, mp = policy_part(state, batch)
            cri, mc = critic_part(state, batch, k_critic)
            return pol, cri, mp, mc
        key, k_alpha, k_critic, k_actor = split_keys(state)
        (a_grad, p_grad, c_grad), mp, mc = joint_losses(encoder, state, batch, (k_alpha, k_critic, k_actor))
        return policy_apply(state, key, a_grad, p_grad), critic_apply(state, c_grad), mp, mc

    def init(key, dummy_obs):
        k_net, key = jax.random.split(key)
        p, q = networks.init(k_net, dummy_obs)
        log_alpha = jnp.asarray(np.log(config.init_temperature), jnp.float32)
        return TrainingState(p, q, q, log_alpha, opt_p.init(p), opt_q.init(q), opt_a.init(log_alpha),
                             key, jnp.zeros((), jnp.int32))

    return init, policy_part, critic_part, both_parts


_METRIC_ORDER = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")


def _merge(pol, cri, mp, mc):
    state = TrainingState(pol["policy_params"], cri["q_params"], cri["target_q_params"], pol["log_alpha"],
                          pol["policy_opt"], cri["q_opt"], pol["alpha_opt"], pol["key"], pol["steps"])
    metrics = {**mp, **mc}
    return state, {k: metrics[k] for k in _METRIC_ORDER}


def make_update(networks, config, target_entropy):
    """``(init, update)``: ``update(state, batch) -> (state, metrics)``, one SAC step."""
    init, _, _, both_parts = _parts(networks, config, target_entropy)

    def update(state: TrainingState, batch):
        return _merge(*both_parts(state, batch))

    return init, update


def make_pipelined_update(networks, config, target_entropy, decoder=None):
    """The same step as two jitted programs, for acting between them.

    ``policy_step(state, batch, act_obs, act_key)`` does the temperature and
    actor steps and, when ``act_obs`` is given, samples the training actor's
    next action with the *new* policy exactly as :class:`SACActor` would
    (``act_key`` split once); ``critic_step(state, batch, k_critic)`` the rest.
    Dispatched in that order, the action comes back while the critic step is
    still running, so stepping the environment overlaps it. ``decoder``
    (a replay :class:`BatchDecoder` or None) decodes compact batches in both.
    ``fused_step`` is ``update`` and the action in one program.

    Bit-identical to ``update`` on CPU (tested) where the policy and the critics
    share no parameterised encoder. Where they do, ``update`` and ``fused_step``
    read each batch once for both (``_parts``' ``both_parts``), the two halves
    each read it themselves: the same values up to float32 rounding.
    """
    _, policy_part, critic_part, both_parts = _parts(networks, config, target_entropy)
    decode = decoder if decoder is not None and not decoder.identity else (lambda b: b)
    policy = networks.policy

    def act(policy_params, act_obs, act_key):
        loc, scale = policy.apply(policy_params, jax.tree_util.tree_map(lambda x: x[None], act_obs))
        act_key, sub = jax.random.split(act_key)
        a, _ = nets.sample_and_log_prob(loc, scale, sub)
        return a[0], act_key

    def policy_step(state, batch, act_obs, act_key):
        pol, k_critic, mp = policy_part(state, decode(batch))
        if act_obs is None:
            return pol, k_critic, mp, None, None
        return pol, k_critic, mp, *act(pol["policy_params"], act_obs, act_key)

    def critic_step(state, batch, k_critic):
        return critic_part(state, decode(batch), k_critic)

    def fused_step(state, batch, act_obs, act_key):
        new, metrics = _merge(*both_parts(state, decode(batch)))
        if act_obs is None:
            return new, metrics, None, None
        return new, metrics, *act(new.policy_params, act_obs, act_key)

    return jax.jit(policy_step), jax.jit(critic_step), jax.jit(fused_step)


@functools.lru_cache(maxsize=32)
def _cached_jit_update(networks, config, target_entropy):
    init, update = make_update(networks, config, target_entropy)
    return init, jax.jit(update)


@functools.lru_cache(maxsize=32)
def _cached_pipelined(networks, config, target_entropy, decoder):
    return make_pipelined_update(networks, config, target_entropy, decoder)


def jit_pipelined_update(networks, config, target_entropy, decoder=None):
    """:func:`make_pipelined_update`, shared by learners with equal arguments."""
    try:
        return _cached_pipelined(networks, config, float(target_entropy), decoder)
    except TypeError:
        return make_pipelined_update(networks, config, target_entropy, decoder)


def jit_update(networks, config, target_entropy):
    """``(init, jitted update)``; shared by learners with equal networks/config.

    jax.jit caches compilations per function object, so reusing the object
    means a second agent with the same config (another seed, a test) does not
    compile again. Falls back to a fresh jit when an encoder is unhashable.
    """
    try:
        return _cached_jit_update(networks, config, float(target_entropy))
    except TypeError:  # unhashable encoder attributes (e.g. a list)
        init, update = make_update(networks, config, target_entropy)
        return init, jax.jit(update)


class SACLearner(Learner):
    """Pulls batches from a replay buffer and applies the jitted update.

    Variables (``get_variables``): ``policy``, ``critic``, ``target_critic``,
    ``log_alpha``. ``save()`` returns the full :class:`TrainingState` and
    ``restore(state)`` installs one (e.g. from ``checkpoint.restore(path,
    learner.save())``).
    """

    def __init__(self, networks, config, replay, key, dummy_obs, target_entropy=None):
        self.networks, self.config, self.replay = networks, config, replay
        if target_entropy is None:
            target_entropy = (config.target_entropy if config.target_entropy is not None
                              else -float(networks.action_dim))
        self.target_entropy = float(target_entropy)
        init, self._update = jit_update(networks, config, self.target_entropy)
        self._decoder = self._pipelined = None
        self.state = init(key, dummy_obs)
        # what a lockstep group acts on when this learner wants no action (agents.lockstep)
        self._dummy_act = (jax.tree_util.tree_map(lambda x: x[0], dummy_obs), jax.random.PRNGKey(0))
        self.metrics = {}
        self._compiled = False

    #: "split": two programs per update (policy half + act, then critic half), so
    #: the environment can step while the critic half runs; "fused": one program
    #: (the whole update + act). Same numbers either way, bit for bit where the
    #: policy and the critics share no encoder reads (``networks.shared_encoder``),
    #: else to float32 rounding ("fused" reads each batch once for both, "split"
    #: cannot: its halves run apart). In lockstep (``agents.lockstep``) the fused
    #: program runs, inside the group's one.
    pipeline = "fused"

    def _steps(self):
        """(sample, policy_step, critic_step, fused_step) for this replay: compact
        batches (decoded inside the jitted programs) where the replay has them."""
        decoder = getattr(self.replay, "decoder", None)
        compact = decoder is not None and hasattr(self.replay, "sample_compact")
        key = decoder if compact else None
        if self._pipelined is None or key is not self._decoder:
            self._decoder = key
            self._pipelined = jit_pipelined_update(self.networks, self.config, self.target_entropy, key)
        return (self.replay.sample_compact if compact else self.replay.sample), *self._pipelined

    def _run(self, act_obs=None, act_key=None):
        sample, policy_step, critic_step, fused_step = self._steps()
        batch = sample(self.config.batch_size)
        state = self.state
        group = lockstep.current()
        if group is not None:       # seeds in lockstep: this update runs in one program with theirs
            self.state, self.metrics, action, act_key = group.update(fused_step, state, batch, act_obs, act_key,
                                                                     self._dummy_act)
        elif self.pipeline == "fused":
            self.state, self.metrics, action, act_key = fused_step(state, batch, act_obs, act_key)
        else:
            batch = jax.device_put(batch)   # one transfer, read by both programs
            pol, k_critic, mp, action, act_key = policy_step(state, batch, act_obs, act_key)
            cri, mc = critic_step(state, batch, k_critic)
            self.state, self.metrics = _merge(pol, cri, mp, mc)
        if not self._compiled:          # the first update compiled: its scratch heap is garbage now
            self._compiled = True
            jax.block_until_ready(self.state)
            memory.release_freed_memory()
        return action, act_key

    def step(self):
        """One SAC update on a batch sampled from the replay (the same numbers as
        ``_update(state, replay.sample(batch_size))``)."""
        self._run()

    def step_and_act(self, observation, act_key):
        """:meth:`step`, then the training actor's action on ``observation`` (a tree of
        float32 arrays without batch axis) with the new policy and ``act_key``:
        ``(action, next_key)`` as :class:`SACActor` computes them. The action is
        ready before the critic half of the update has finished."""
        return self._run(observation, act_key)

    def get_variables(self, names):
        if isinstance(names, str):
            raise ValueError(f"get_variables takes a sequence of names, got the string {names!r}; "
                             f"use [{names!r}]")
        table = {"policy": self.state.policy_params, "critic": self.state.q_params,
                 "target_critic": self.state.target_q_params, "log_alpha": self.state.log_alpha}
        unknown = [n for n in names if n not in table]
        if unknown:
            raise ValueError(f"unknown variable names {unknown}; allowed: {sorted(table)}")
        return [table[n] for n in names]

    def save(self):
        """The full training state (params, optimiser states, key, step count)."""
        return self.state

    def restore(self, state):
        """Install ``state`` (a TrainingState with this learner's structure)."""
        if not isinstance(state, TrainingState):
            raise TypeError(f"restore expects a TrainingState, got {type(state).__name__}")
        want = jax.tree_util.tree_structure(self.state)
        got = jax.tree_util.tree_structure(state)
        if want != got:
            raise ValueError(f"restore: state structure {got} does not match this learner's {want}")
        for a, b in zip(jax.tree_util.tree_leaves(self.state), jax.tree_util.tree_leaves(state)):
            if np.shape(a) != np.shape(b):
                raise ValueError(f"restore: a leaf has shape {np.shape(b)}, this learner's has {np.shape(a)}")
        self.state = jax.tree_util.tree_map(
            lambda ref, x: jnp.asarray(x, dtype=ref.dtype), self.state, state)

    @property
    def num_steps(self):
        return int(self.state.steps)
