"""Encoders that fit each representation's blocks, for the SAC actor and critics.

* flat keys (``observation``, ``expert_action``, ``features``) are concatenated
  (the MLP trunk of the policy/critic follows);
* ``rg2d`` ``(K, C, C)`` goes through a small CNN with the K depths as input
  channels (:class:`RGBandCNN`);
* ``rg2d_seq`` ``(S, K, C, C)`` goes through a per-step embedding shared by the
  S tensors and a temporal layer over the S embeddings (:class:`RGSeqMix`).

Which encoder a run uses is the protocol's choice, part of the run's identity:
``protocol(version).encoders`` (``[encoders]`` in ``tasks/v<N>/protocol.toml``;
v1 and v2: ``conv`` / ``bilstm``, the paper's CNN and BiLSTM). The faster
``band`` / ``mix`` encoders below are available to runs that ask for them
(``hyperparameters.encoder``); a version adopts them once a learning curve
shows they learn as well.

``make_encoder(spec)`` picks the right one from the observation spec;
``make_encoder(spec, kind="conv")`` gives the original (v1) encoders
(:class:`RGCNN`, :class:`RGBiLSTM`, parameters named as before), kept so that
results can be compared; ``rg2d=`` / ``rg2d_seq=`` choose one block's encoder
(:data:`RG2D_KINDS`, :data:`RG2D_SEQ_KINDS`). Runs trained with one encoder
are not comparable with runs trained with another.

What changed, and why (issue 10, item 1)
----------------------------------------
One SAC update reads each tensor block six times: the forward passes of the
policy's encoder on o and o', the critic's on o and the target critic's on o',
and the weight gradients of the policy's and the critic's encoders on o. On XLA:CPU the v1 encoders made a
residual update 7-12x (CNN) and 20-34x (BiLSTM) the raw MLP update on walker2d
and ant (``benchmarks/encoder_speed.py``). Three things were slow, and the new
encoders avoid each:

1. *Convolutions.* ``nn.Conv`` 3x3 stride 2 and above all its weight
   gradient take XLA:CPU's generic convolution path; 2x2 patch convolutions
   written as reshape + einsum are only ~2x faster, still ~5x raw (the 6-d
   patch transposes of a (C/2, 2, C/2, 2, K) view dominate). Only plain
   matmuls over contiguous memory are fast.
2. *Weight gradients of wide-input, narrow-output layers.* ``nn.Dense``
   stores its kernel ``(in, out)``, so its weight gradient is ``x^T g``
   (contracting the batch of a transposed operand): for ``x`` of 2048 x 4096
   and 8 outputs that is ~8x slower on XLA:CPU than the same numbers as
   ``g^T x`` with the kernel stored ``(out, in)`` (:class:`DenseT`).
3. *The sequence model.* v1 embedded each whole K C^2 tensor into 64 units
   (0.26 M multiply-adds per step at C = 32, 2.1 M per sample) and ran two LSTMs
   as ``lax.scan`` loops of tiny matmuls, forward and backward.

The new encoders keep the roles -- a CNN over the K x C x C tensor with the K
depths as input channels; a per-step tensor embedding followed by a model over
the S steps -- and change the formulation:

* ``band`` (default for ``rg2d``, :class:`RGBandCNN`): two convolution layers
  whose kernel equals their stride, then a dense layer. Layer 1 has kernel
  (2, C) and stride (2, C): each filter reads a band of two rows of the C x C
  map -- two channels' relations to all C channels, at all K depths -- and is
  shared over the C/2 bands (4 filters); layer 2 has kernel (2, 1), stride
  (2, 1) over the band axis (16 filters); then dense 32. Layer 1 is the only
  one that touches the K C^2 inputs, with 4 multiply-adds per input (v1: 8 x 9
  / 4 = 18); it sets the cost, so its filters are few. With the input
  channels-last (C, C, K) a band is contiguous memory, so each layer is one
  matmul (:class:`BandConv`, equal to ``lax.conv_general_dilated`` with the
  same OHWI kernel: ``tests/test_encoders.py``), with its kernel stored
  ``(out, in)``. The replay hands the learner ``rg2d`` channels-last already
  (its compact layout) and decodes it with a transpose that XLA folds into
  this one, so no transpose is run. The output is 32 wide (v1: 64): each extra
  encoder output widens the first layer of the policy and of both critics.
* ``mix`` (default for ``rg2d_seq``, :class:`RGSeqMix`): the v1 per-step linear
  embedding of each flattened K x C x C tensor, with 4 units instead of 64 and
  the kernel stored ``(out, in)``; the BiLSTM is replaced by a 1-d temporal
  mixing layer over the S = 8 steps (dense over the S x 4 concatenated
  embeddings, kernel size S), 32 wide. The frames arrive channels-first, so the
  per-step layer works on the flat tensor (no transpose).

The flat ``features`` block (``action_rg``) has no encoder of its own (it goes
into the MLP with the observation), so its cost is the MLP's.

Where the cost stays: ``rg2d_seq`` is S K C^2 floats per observation (32 768
at C = 32, 128 KB); reading it once per encoder pass is a floor that no
encoder of the full sequence gets under: a parameter-free sum over it, read
in the four forward passes only, already costs ~0.7x (walker2d) to ~0.9x (ant)
a raw update (``encoder_speed.py --floor``), and a learned first layer also
reads it in its two weight gradients. Fewer passes need the learner's help: one first layer
shared by actor and critic (SAC-AE style), or the policy's and critic's
first-layer matmuls on the same input merged into one.

*Triangle frames (2026-12-25).* The replay keeps a sequence's frames as their
upper triangles and hands the learner :class:`~residual_bench.agents.replay.Triangles`
(``C (C + 1) / 2`` entries per depth, 528 of 1024 at C = 32). Both sequence
encoders' first layer is linear in the tensor, so it reads the triangles through
its kernel folded onto them (:func:`fold_triangles`, :class:`TriangleDense`): the
same parameters, initialisation and gradient function, values equal to float32
rounding, and half the bytes to gather and to read. Acting (the env's full
tensors, batch 1) is unchanged, so a shipped policy evaluates bit for bit as
before; training is deterministic per seed but not bit-identical to the code
before (the first layer's sums run in another order). Measured on one core of
the Zen 5 EPYC beside a training, ``benchmarks/encoder_speed.py`` with its
``(full frames)`` rows as the old layout: a whole training step of ``mix`` 4.39
-> 2.76x raw on walker2d and 6.02 -> 4.00x on ant, of the BiLSTM 11.3 -> 8.2x
and 18.0 -> 14.5x.

The v1 BiLSTM (the encoder v1 and v2 train with) keeps its parameters and its
forward values, but its embedding's kernel gradient is computed as ``g^T x`` and
only then transposed (:func:`wide_input_dot`, 2026-12-24): one SAC update on one
core of the Zen-3 EPYC went from 186 to 131 ms on ant and from 94 to 81 ms on
walker2d (``benchmarks/encoder_speed.py --variants "action_rg2d_seq bilstm"``, the
old gradient as the ``bilstm x^T g`` row). Training stays deterministic per seed,
but not bit-identical to the code before: the gradient's sums run in another order.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from residual_bench.agents.replay import Triangles, triangle_expand

FLAT_KEYS = ("observation", "expert_action", "features")
TENSOR_KEYS = ("rg2d", "rg2d_seq")

RG2D_KINDS = ("band", "conv")        # default first
RG2D_SEQ_KINDS = ("mix", "bilstm")   # default first
KINDS = {"fast": ("band", "mix"), "conv": ("conv", "bilstm")}


# ----------------------------------------------------------------------------
# the original (v1) encoders: kind="conv"
# ----------------------------------------------------------------------------

class RGCNN(nn.Module):
    """CNN over a (K, C, C) tensor: K depths as input channels (the v1 encoder).

    Two stride-2 3x3 convolutions (8 and 16 filters) and a dense layer.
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


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def wide_input_dot(x, kernel, dimension_numbers, precision=None):
    """``lax.dot_general`` of a dense layer (``x (..., in)``, ``kernel (in, out)``), its
    forward pass the very same op, its kernel gradient computed as ``g^T x`` (out, in)
    and only then transposed: for a wide input and a narrow output XLA:CPU's ``x^T g``
    is ~1.7x slower (ant's BiLSTM embedding, 2048 x 4096 into 64: 44 against 27 ms),
    and left to itself XLA folds the transpose back into the matmul, hence the
    optimization barrier. The ``dot_general`` of :class:`RGBiLSTM`'s embedding: its
    parameters, names and forward values stay those of ``nn.Dense``."""
    if dimension_numbers != (((x.ndim - 1,), (0,)), ((), ())):
        raise ValueError(f"wide_input_dot is a dense layer's dot (x's last axis with the kernel's first, "
                         f"no batch axes), got dimension numbers {dimension_numbers}")
    return jax.lax.dot_general(x, kernel, dimension_numbers, precision=precision)


def _wide_input_dot_fwd(x, kernel, dimension_numbers, precision):
    return wide_input_dot(x, kernel, dimension_numbers, precision), (x, kernel)


def _wide_input_dot_bwd(dimension_numbers, precision, res, g):
    x, kernel = res
    lead = tuple(range(x.ndim - 1))
    g_t_x = jax.lax.dot_general(g, x, ((lead, lead), ((), ())), precision=precision)   # (out, in)
    d_kernel = jax.lax.optimization_barrier(g_t_x).T
    d_x = jax.lax.dot_general(g, kernel, (((g.ndim - 1,), (1,)), ((), ())), precision=precision)
    return d_x, d_kernel


wide_input_dot.defvjp(_wide_input_dot_fwd, _wide_input_dot_bwd)


def fold_triangles(kernel, c, axis):
    """A linear layer's kernel over flat symmetric tensors -> the same layer over their
    upper triangles (:class:`~residual_bench.agents.replay.Triangles` entries).

    ``kernel``'s ``axis`` indexes ``(L, C, C)`` flattened (L = what precedes the two
    tensor axes, e.g. the K depths); the result's indexes ``(L, C (C + 1) / 2)``: the
    weight of entry (i, j), i < j, is ``w[l, i, j] + w[l, j, i]`` (the entry stands for
    both) and that of (i, i) is ``w[l, i, i]``. For a symmetric ``x``, ``x . w`` over
    the full tensor equals ``triangles(x) . fold(w)`` up to float32 rounding (the sums
    run in another order); the gradient with respect to ``w`` is the same function.
    Its backward pass is a gather (the gradient of ``w[l, i, j]`` is the folded
    gradient of entry (min(i, j), max(i, j))), not the scatter-add XLA would make of
    the forward pass's gather: the same values, several times faster on XLA:CPU.
    """
    w = jnp.moveaxis(kernel, axis, -1)
    folded = _fold_last(w, c)
    return jnp.moveaxis(folded, -1, axis)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _fold_last(w, c):
    """:func:`fold_triangles` over ``w``'s last axis."""
    iu, ju = np.triu_indices(c)
    w = w.reshape(w.shape[:-1] + (-1, c * c))
    folded = w[..., iu * c + ju] + jnp.where(iu != ju, w[..., ju * c + iu], 0.0)
    return folded.reshape(folded.shape[:-2] + (-1,))


def _fold_last_fwd(w, c):
    return _fold_last(w, c), None


def _fold_last_bwd(c, _, g):
    g = g.reshape(g.shape[:-1] + (-1, c * (c + 1) // 2))
    d_w = g[..., triangle_expand(c)]
    return (d_w.reshape(d_w.shape[:-2] + (-1,)),)


_fold_last.defvjp(_fold_last_fwd, _fold_last_bwd)


def _flat_triangles(x: Triangles):
    """``Triangles (..., L, C (C+1)/2)`` -> their entries flat ``(..., L C (C+1)/2)``, and
    the size ``L C C`` of the flat full tensors a dense layer's kernel is shaped for."""
    return x.entries.reshape(x.lead[:-1] + (-1,)), x.entries.shape[-2] * x.c * x.c


class TriangleDense(nn.Module):
    """``nn.Dense`` over flat ``(L, C, C)`` tensors (its parameters: kernel ``(L C C,
    features)``, bias), applied to their :class:`Triangles` entries ``(..., L, C (C + 1)
    / 2)`` through :func:`fold_triangles`: the layer a replay batch of triangle
    frames meets where the env's full tensors meet ``nn.Dense`` (same name, same
    parameters, same values up to float32 rounding)."""

    features: int
    dot_general: Callable = jax.lax.dot_general

    @nn.compact
    def __call__(self, x: Triangles):
        e, size = _flat_triangles(x)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (size, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        folded = fold_triangles(kernel, x.c, axis=0)
        return self.dot_general(e, folded, (((e.ndim - 1,), (0,)), ((), ()))) + bias


class RGBiLSTM(nn.Module):
    """Bidirectional LSTM over a sequence of RG tensors (S, K, C, C) (the v1 encoder).

    Its per-step embedding is ``nn.Dense`` with the kernel gradient of
    :func:`wide_input_dot` (same parameters and forward values, a faster backward);
    ``embed_dot=jax.lax.dot_general`` gives the plain ``nn.Dense`` it replaced
    (``benchmarks/encoder_speed.py`` times both)."""

    embed: int = 64
    hidden: int = 32
    embed_dot: Callable = wide_input_dot

    @nn.compact
    def __call__(self, x):                      # (..., S, K, C, C), or Triangles (..., S, K, C (C+1)/2)
        if isinstance(x, Triangles):
            lead, s = x.lead[:-2], x.lead[-2]
            x = Triangles(x.entries.reshape((-1,) + x.entries.shape[-3:]), x.c)
            x = nn.relu(TriangleDense(self.embed, dot_general=self.embed_dot, name="Dense_0")(x))
        else:
            lead, s = x.shape[:-4], x.shape[-4]
            x = x.reshape((-1, s, x.shape[-3] * x.shape[-2] * x.shape[-1]))
            x = nn.relu(nn.Dense(self.embed, dot_general=self.embed_dot, name="Dense_0")(x))
        bi = nn.Bidirectional(nn.RNN(nn.OptimizedLSTMCell(self.hidden)),
                              nn.RNN(nn.OptimizedLSTMCell(self.hidden)))
        y = bi(x)                               # (B, S, 2 hidden)
        out = jnp.concatenate([y[:, -1, :self.hidden], y[:, 0, self.hidden:]], axis=-1)
        return out.reshape(lead + (2 * self.hidden,))


# ----------------------------------------------------------------------------
# the fast encoders (default): every layer one matmul, kernels stored (out, in)
# ----------------------------------------------------------------------------

def _fan_in_init(in_axes):
    """LeCun normal over the fan-in of ``in_axes`` of an (out, ...) kernel (as nn.Dense / nn.Conv)."""
    return nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=in_axes, out_axis=0)


class DenseT(nn.Module):
    """``nn.Dense`` with its kernel stored ``(features, in)``: the same function, but
    XLA:CPU computes the weight gradient as ``g^T x``, several times faster than
    ``x^T g`` when the input is wide and the output narrow."""

    features: int

    @nn.compact
    def __call__(self, x):
        """``x (..., in)``, or :class:`Triangles` ``(..., L, C (C+1)/2)`` of flat ``(L, C, C)``
        inputs (the kernel stays ``(features, L C C)``; :func:`fold_triangles`)."""
        if isinstance(x, Triangles):
            c, (x, size) = x.c, _flat_triangles(x)
            kernel = fold_triangles(self.param("kernel", _fan_in_init(-1), (self.features, size)), c, axis=1)
        else:
            kernel = self.param("kernel", _fan_in_init(-1), (self.features, x.shape[-1]))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return jnp.einsum("...d,fd->...f", x, kernel.astype(x.dtype)) + bias


class BandConv(nn.Module):
    """A 2-d convolution with kernel (``band``, W) and stride (``band``, W), as a matmul.

    Input channels-last ``(N, H, W, Cin)``; output ``(N, ceil(H / band), features)``
    (the width axis, of size 1 after the convolution, is dropped). Rows are
    zero-padded at the far end to a multiple of ``band``. The ``kernel``
    parameter is ``(features, band, W, Cin)`` (OHWI), initialised as
    ``nn.Conv``'s (LeCun normal over fan-in band*W*Cin); the result equals
    ``lax.conv_general_dilated(x, kernel, (band, W), "VALID",
    ("NHWC", "OHWI", "NHWC"))[:, :, 0]`` on the padded input.
    """

    features: int
    band: int = 2

    @nn.compact
    def __call__(self, x):                       # (N, H, W, Cin)
        pad = (-x.shape[1]) % self.band
        if pad:
            x = jnp.pad(x, ((0, 0), (0, pad), (0, 0), (0, 0)))
        n, h, w, c = x.shape
        kernel = self.param("kernel", _fan_in_init((1, 2, 3)), (self.features, self.band, w, c))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        bands = x.reshape(n, h // self.band, self.band * w * c)          # contiguous: no copy
        y = jnp.einsum("nbd,fd->nbf", bands, kernel.reshape(self.features, -1).astype(x.dtype))
        return y + bias


class RGBandCNN(nn.Module):
    """CNN over a (K, C, C) tensor, K depths as input channels, each layer one matmul.

    Layer 1: :class:`BandConv` with kernel = stride = (``bands[0]``, C) --
    bands of rows spanning the full width -- and ``features[0]`` filters;
    further layers: kernel = stride = (``bands[i]``, 1) over the band axis;
    ReLU after each; then a dense layer of ``out`` units, ReLU. Default:
    (2, C) x 4 filters, (2, 1) x 16, dense 32: C x C -> C/2 bands -> C/4.
    """

    features: Sequence[int] = (4, 16)
    bands: Sequence[int] = (2, 2)
    out: int = 32

    @nn.compact
    def __call__(self, x):                       # (..., K, C, C)
        if len(self.features) != len(self.bands) or not self.features:
            raise ValueError(f"RGBandCNN: {len(self.features)} filter counts for {len(self.bands)} band sizes")
        lead = x.shape[:-3]
        x = jnp.moveaxis(x.reshape((-1,) + x.shape[-3:]), 1, -1)         # (N, C, C, K)
        for i, (f, b) in enumerate(zip(self.features, self.bands)):
            x = nn.relu(BandConv(f, b, name=f"BandConv_{i}")(x))          # (N, bands, f)
            x = x[:, :, None, :]                                          # (N, bands, 1, f)
        x = x.reshape(x.shape[0], -1)
        x = nn.relu(nn.Dense(self.out)(x))
        return x.reshape(lead + (self.out,))


class RGSeqMix(nn.Module):
    """A sequence of RG tensors (S, K, C, C): per-step embedding, then temporal mixing.

    Each of the S tensors is flattened and embedded by one shared
    :class:`DenseT` layer (``embed`` units, ReLU); the S embeddings, in order,
    go through a dense layer of ``out`` units (ReLU): a 1-d temporal
    convolution whose kernel spans the S steps.
    """

    embed: int = 4
    out: int = 32

    @nn.compact
    def __call__(self, x):                       # (..., S, K, C, C), or Triangles (..., S, K, C (C+1)/2)
        if isinstance(x, Triangles):
            lead, s = x.lead[:-2], x.lead[-2]
            e = nn.relu(DenseT(self.embed, name="step")(x))                          # (..., S, embed)
        else:
            lead, s = x.shape[:-4], x.shape[-4]
            e = nn.relu(DenseT(self.embed, name="step")(x.reshape(lead + (s, -1))))   # (..., S, embed)
        y = nn.relu(nn.Dense(self.out, name="temporal")(e.reshape(lead + (s * self.embed,))))
        return y


_RG2D = {"band": lambda: RGBandCNN(name="rg2d_band_cnn"), "conv": lambda: RGCNN(name="rg2d_cnn")}
_RG2D_SEQ = {"mix": lambda: RGSeqMix(name="rg2d_seq_mix"), "bilstm": lambda: RGBiLSTM(name="rg2d_bilstm")}


class RepresentationEncoder(nn.Module):
    """Concatenate flat blocks with the embeddings of tensor blocks.

    ``rg2d``: the encoder kind of the ``rg2d`` block (:data:`RG2D_KINDS`),
    ``rg2d_seq``: of the ``rg2d_seq`` block (:data:`RG2D_SEQ_KINDS`).
    """

    keys: Sequence[str]
    rg2d: str = RG2D_KINDS[0]
    rg2d_seq: str = RG2D_SEQ_KINDS[0]

    @property
    def shares_reads(self):
        """Whether the learner may apply this encoder to two parameter sets in one
        program (``agents.sac.networks.encode_pair``: ``jax.vmap`` over the
        parameters, each wide first layer one matmul for both): true unless the v1
        CNN encodes ``rg2d``, whose convolutions, vmapped over their kernels, ran ~3x
        slower on XLA:CPU (``benchmarks/encoder_speed.py``, ``(two reads)`` rows)."""
        return not ("rg2d" in self.keys and self.rg2d == "conv")

    @nn.compact
    def __call__(self, obs):
        parts = []
        for k in self.keys:
            x = obs[k].astype(jnp.float32)
            if k == "rg2d":
                parts.append(_RG2D[self.rg2d]()(x))
            elif k == "rg2d_seq":
                parts.append(_RG2D_SEQ[self.rg2d_seq]()(x))
            else:
                parts.append(x)
        return jnp.concatenate(parts, axis=-1)


def make_encoder(spec, kind="fast", *, rg2d=None, rg2d_seq=None):
    """The encoder for an observation spec (dict of dm_env specs).

    ``kind``: ``"fast"`` (default: :class:`RGBandCNN` for ``rg2d``,
    :class:`RGSeqMix` for ``rg2d_seq``) or ``"conv"`` (the v1 encoders:
    :class:`RGCNN`, :class:`RGBiLSTM`); ``rg2d`` / ``rg2d_seq`` override one
    block's encoder (``"band"`` / ``"conv"``, ``"mix"`` / ``"bilstm"``).
    The protocol passes its version's choice explicitly
    (``protocol(version).encoders``, part of every run's identity).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown encoder kind {kind!r}; choose one of {sorted(KINDS)}")
    rg2d = KINDS[kind][0] if rg2d is None else rg2d
    rg2d_seq = KINDS[kind][1] if rg2d_seq is None else rg2d_seq
    if rg2d not in RG2D_KINDS:
        raise ValueError(f"unknown rg2d encoder {rg2d!r}; choose one of {list(RG2D_KINDS)}")
    if rg2d_seq not in RG2D_SEQ_KINDS:
        raise ValueError(f"unknown rg2d_seq encoder {rg2d_seq!r}; choose one of {list(RG2D_SEQ_KINDS)}")
    keys = [k for k in spec if k in FLAT_KEYS] + [k for k in spec if k not in FLAT_KEYS]
    unknown = [k for k in keys if k not in FLAT_KEYS + TENSOR_KEYS and len(spec[k].shape) != 1]
    if unknown:
        raise ValueError(f"no encoder for non-flat observation keys {unknown}")
    for k, rank in (("rg2d", 3), ("rg2d_seq", 4)):
        if k in spec and len(spec[k].shape) != rank:
            raise ValueError(f"observation key {k!r} must have {rank} dimensions, has shape {spec[k].shape}")
    return RepresentationEncoder(tuple(keys), rg2d, rg2d_seq)
