"""Encoders that fit each representation's blocks, for the SAC actor and critics.

* flat keys (``observation``, ``expert_action``, ``features``) are concatenated
  (the MLP trunk of the policy/critic follows);
* ``rg2d`` ``(K, C, C)`` goes through a small CNN with the K depths as input
  channels;
* ``rg2d_seq`` ``(S, K, C, C)`` goes through a per-step linear embedding and a
  bidirectional LSTM over the S tensors.

``make_encoder(spec)`` picks the right one from the observation spec.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

FLAT_KEYS = ("observation", "expert_action", "features")


class RGCNN(nn.Module):
    """CNN over a (K, C, C) tensor: K depths as input channels.

    Two stride-2 3x3 convolutions (8 and 16 filters) and a dense layer: small on
    purpose, so one residual SAC update stays in the tens of milliseconds on CPU.
    """

    features: Sequence[int] = (8, 16)
    out: int = 64

    @nn.compact
    def __call__(self, x):                      # (..., K, C, C)
        x = jnp.moveaxis(x, -3, -1)             # (..., C, C, K)
        lead = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:])
        for f in self.features:
            x = nn.relu(nn.Conv(f, (3, 3), strides=(2, 2))(x))  # C x C -> C/2 -> C/4
        x = x.reshape(x.shape[0], -1)
        x = nn.relu(nn.Dense(self.out)(x))
        return x.reshape(lead + (self.out,))


class RGBiLSTM(nn.Module):
    """Bidirectional LSTM over a sequence of RG tensors (S, K, C, C)."""

    embed: int = 64
    hidden: int = 32

    @nn.compact
    def __call__(self, x):                      # (..., S, K, C, C)
        lead, s = x.shape[:-4], x.shape[-4]
        x = x.reshape((-1, s, x.shape[-3] * x.shape[-2] * x.shape[-1]))
        x = nn.relu(nn.Dense(self.embed)(x))
        bi = nn.Bidirectional(nn.RNN(nn.OptimizedLSTMCell(self.hidden)),
                              nn.RNN(nn.OptimizedLSTMCell(self.hidden)))
        y = bi(x)                               # (B, S, 2 hidden)
        out = jnp.concatenate([y[:, -1, :self.hidden], y[:, 0, self.hidden:]], axis=-1)
        return out.reshape(lead + (2 * self.hidden,))


class RepresentationEncoder(nn.Module):
    """Concatenate flat blocks with CNN / BiLSTM embeddings of tensor blocks."""

    keys: Sequence[str]

    @nn.compact
    def __call__(self, obs):
        parts = []
        for k in self.keys:
            x = obs[k].astype(jnp.float32)
            if k == "rg2d":
                parts.append(RGCNN(name="rg2d_cnn")(x))
            elif k == "rg2d_seq":
                parts.append(RGBiLSTM(name="rg2d_bilstm")(x))
            else:
                parts.append(x)
        return jnp.concatenate(parts, axis=-1)


RG2D_KINDS = ("conv",)        # the encoders of the rg2d block
RG2D_SEQ_KINDS = ("bilstm",)  # the encoders of the rg2d_seq block


def make_encoder(spec, *, rg2d="conv", rg2d_seq="bilstm"):
    """The encoder for an observation spec (dict of dm_env specs); ``rg2d`` /
    ``rg2d_seq`` name the encoder of each tensor block (:data:`RG2D_KINDS`,
    :data:`RG2D_SEQ_KINDS`; a version's protocol chooses them:
    ``protocol(version).encoders``)."""
    if rg2d not in RG2D_KINDS:
        raise ValueError(f"unknown rg2d encoder {rg2d!r}; allowed: {list(RG2D_KINDS)}")
    if rg2d_seq not in RG2D_SEQ_KINDS:
        raise ValueError(f"unknown rg2d_seq encoder {rg2d_seq!r}; allowed: {list(RG2D_SEQ_KINDS)}")
    keys = [k for k in spec if k in FLAT_KEYS] + [k for k in spec if k not in FLAT_KEYS]
    unknown = [k for k in keys if k not in FLAT_KEYS + ("rg2d", "rg2d_seq") and len(spec[k].shape) != 1]
    if unknown:
        raise ValueError(f"no encoder for non-flat observation keys {unknown}")
    return RepresentationEncoder(tuple(keys))
