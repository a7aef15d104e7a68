"""SAC networks in flax: a tanh-Gaussian policy and two critics.

Both take the observation pytree (a dict of arrays with a leading batch axis)
through an *encoder* module first. The default :class:`FlatEncoder`
concatenates the selected observation entries; representations with tensor
features plug in CNN or recurrent encoders (``residual_bench.features``).

The policy's distribution is built with tensorflow-probability's JAX substrate,
as Acme's ``NormalTanhDistribution``: ``a = tanh(x)``, ``x ~ N(loc, scale)``,
``scale = softplus(.) + min_scale``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import tensorflow_probability.substrates.jax as tfp

tfd = tfp.distributions
tfb = tfp.bijectors


class FlatEncoder(nn.Module):
    """Concatenate the observation entries named in ``keys`` (all, sorted, if None).

    Every entry has ``batch_ndims`` leading batch axes (1: the networks always
    see batches); the rest of each entry is flattened, so scalar entries
    (shape ``(B,)``) and tensor entries (``(B, K, C)``) both work.
    """

    keys: Optional[Sequence[str]] = None
    batch_ndims: int = 1

    @nn.compact
    def __call__(self, obs):
        if isinstance(obs, dict):
            keys = self.keys if self.keys is not None else sorted(obs)
            missing = [k for k in keys if k not in obs]
            if missing:
                raise KeyError(f"FlatEncoder: observation has no entries {missing}; it has {sorted(obs)}")
            leaves = [obs[k] for k in keys]
        else:
            leaves = [obs]
        nb = self.batch_ndims
        batch = leaves[0].shape[:nb]
        for x in leaves:
            if x.shape[:nb] != batch:
                raise ValueError(f"FlatEncoder: entries have different batch shapes {x.shape[:nb]} and {batch}")
        flat = [jnp.reshape(x, batch + (-1,)) for x in leaves]
        return jnp.concatenate([f.astype(jnp.float32) for f in flat], axis=-1)


class MLP(nn.Module):
    sizes: Sequence[int]
    layer_norm: bool = False   # LayerNorm after each hidden Dense, before the ReLU

    @nn.compact
    def __call__(self, x):
        for s in self.sizes:
            x = nn.Dense(s, kernel_init=nn.initializers.variance_scaling(1.0, "fan_in", "uniform"))(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return x


class Policy(nn.Module):
    action_dim: int
    hidden_sizes: Sequence[int] = (256, 256)
    encoder: nn.Module = FlatEncoder()
    zero_init_last: bool = False
    min_scale: float = 1e-3

    @nn.compact
    def __call__(self, obs, features=None):
        """``features``: the encoder's output for ``obs``, computed elsewhere (the learner's
        shared reads, :func:`encode_pair`); the encoder is then not applied."""
        h = MLP(self.hidden_sizes)(self.encoder(obs) if features is None else features)
        init = (nn.initializers.zeros if self.zero_init_last
                else nn.initializers.variance_scaling(1.0, "fan_in", "uniform"))
        loc = nn.Dense(self.action_dim, kernel_init=init)(h)
        scale = nn.Dense(self.action_dim, kernel_init=init)(h)
        return loc, jax.nn.softplus(scale) + self.min_scale


class DoubleCritic(nn.Module):
    hidden_sizes: Sequence[int] = (256, 256)
    encoder: nn.Module = FlatEncoder()
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action, features=None):
        """``features``: as :class:`Policy`'s."""
        x = jnp.concatenate([self.encoder(obs) if features is None else features,
                             action.astype(jnp.float32)], axis=-1)
        q1 = nn.Dense(1)(MLP(self.hidden_sizes, self.layer_norm, name="q1")(x))
        q2 = nn.Dense(1)(MLP(self.hidden_sizes, self.layer_norm, name="q2")(x))
        return jnp.concatenate([q1, q2], axis=-1)  # (..., 2)


def shared_encoder(networks, policy_params, q_params):
    """The encoder module of both the policy and the critics, when they share one
    (equal modules) that allows it (its ``shares_reads``; an encoder without the
    attribute does not) and it has parameters of the same shapes in both; else None.
    The learner then reads each observation batch once for both (:func:`encode_pair`)."""
    enc = networks.policy.encoder
    if enc != networks.critic.encoder or not getattr(enc, "shares_reads", False):
        return None
    p, q = (params.get("params", {}).get("encoder") for params in (policy_params, q_params))
    if not p or not q:          # e.g. FlatEncoder: nothing to read twice
        return None
    same = jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(q) and all(
        np.shape(a) == np.shape(b) for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)))
    return enc if same else None


def encode_pair(encoder, params_a, params_b, obs):
    """``encoder`` applied to ``obs`` with two parameter sets (the ``"encoder"`` entries of
    two networks' parameters), as one program over the two sets stacked (``jax.vmap``):
    each dense layer that reads ``obs`` is then one matmul with both sets' kernels side
    by side, and its kernel gradient one matmul too, so a wide input (an RG tensor
    sequence) is read once where two separate applications read it twice. The values
    are those of two applications up to float32 rounding (the sums run in another
    order)."""
    stacked = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), params_a, params_b)
    out = jax.vmap(lambda p: encoder.apply({"params": p}, obs))(stacked)
    return out[0], out[1]


def tanh_normal(loc, scale):
    """Acme's NormalTanhDistribution: a tfp TransformedDistribution."""
    return tfd.Independent(tfd.TransformedDistribution(tfd.Normal(loc, scale), tfb.Tanh()),
                           reinterpreted_batch_ndims=1)


def sample_and_log_prob(loc, scale, key):
    """Sample ``a = tanh(x)`` and its log-density, computed from ``x`` (stable at |a| -> 1)."""
    base = tfd.Normal(loc, scale)
    x = base.sample(seed=key)
    log_prob = jnp.sum(base.log_prob(x) - tfb.Tanh().forward_log_det_jacobian(x, event_ndims=0), axis=-1)
    return jnp.tanh(x), log_prob


def mode(loc, scale):
    """The deterministic evaluation action: tanh of the mean."""
    return jnp.tanh(loc)


class SACNetworks:
    """Policy and critic modules plus their init functions.

    Equal (and hashable) when the modules are equal, so agents built from the
    same config and encoders share one compiled update.
    """

    def __init__(self, action_dim, config, encoder=None, critic_encoder=None):
        enc = encoder if encoder is not None else FlatEncoder()
        cenc = critic_encoder if critic_encoder is not None else enc
        for name, e in (("encoder", enc), ("critic_encoder", cenc)):
            if not isinstance(e, nn.Module):
                raise TypeError(f"{name} must be a flax.linen Module applied to the observation dict, got {e!r}")
        self.action_dim = int(action_dim)
        self.policy = Policy(self.action_dim, tuple(config.hidden_sizes), enc,
                             config.zero_init_last, config.min_scale)
        self.critic = DoubleCritic(tuple(config.critic_hidden_sizes or config.hidden_sizes), cenc,
                                   bool(config.critic_layer_norm))

    def _key(self):
        return (self.action_dim, self.policy, self.critic)

    def __eq__(self, other):
        return isinstance(other, SACNetworks) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    def init(self, key, dummy_obs):
        k1, k2 = jax.random.split(key)
        dummy_act = jnp.zeros((1, self.action_dim), jnp.float32)
        return self.policy.init(k1, dummy_obs), self.critic.init(k2, dummy_obs, dummy_act)
