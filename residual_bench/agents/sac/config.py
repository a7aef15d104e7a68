"""SAC hyperparameters (Acme's ``sac/config.py`` defaults, deviations noted)."""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Optional, Tuple

import numpy as np


def _is_int(v):
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _is_real(v):
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of the SAC learner and actor.

    Acme's defaults (``acme/agents/jax/sac/config.py``): batch 256, learning
    rate 3e-4 for actor, critics and temperature (Adam), discount 0.99, Polyak
    tau 0.005, adaptive temperature (initial alpha 1, i.e. log alpha 0) with
    target entropy -|A| (Acme's ``target_entropy_from_env_spec``), reward
    scale 1, n-step 1, replay up to 1M transitions, networks 256x256 ReLU,
    tanh-Gaussian policy with ``scale = softplus(.) + 1e-3``.

    Deviations from Acme (documented):

    * ``min_replay_size`` is 10 000 (Acme: 1) and, with ``random_warmup``, the
      first ``min_replay_size`` steps act uniformly at random in [-1, 1]:
      standard for MuJoCo experts and what makes 300k-step budgets work.
    * one update per environment step (``updates_per_step``), in the actor's
      ``update()``; Acme's ``samples_per_insert=256`` with batch 256 is the
      same ratio, enforced by a Reverb rate limiter we do not have.
    * the critics' output layers use flax's default (LeCun-normal) kernel
      init, where Acme uses the same fan-in uniform scaling as the hidden
      layers; kept so that shipped experts retrain bit-for-bit.
    * ``zero_init_last``: the policy's output heads (mean and scale) start at
      zero weights and biases, so the mean is exactly 0 and the deterministic
      action exactly 0 at initialisation (used for residuals, so that
      pi0 + pi_theta = pi0 at the start). Not in Acme.
    * ``target_entropy=None`` means -|A|; a float overrides it (Acme's field
      of the same name defaults to 0.0 and is meant to be set from the spec).
    * ``critic_hidden_sizes`` / ``critic_learning_rate`` /
      ``temperature_learning_rate`` default to ``hidden_sizes`` /
      ``learning_rate`` when None.

    * ``replay_float16``: store the replay's tensor observation blocks (two or
      more dimensions: ``rg2d``, ``rg2d_seq``) at half precision -- halves
      their memory; lossy (relative rounding <= 2**-11), so training is not
      bit-identical to the default float32 storage. Not in Acme.

    Residual-RL recipe options (issue 12 §2; all off by default, so the
    default update is unchanged):

    * ``critic_layer_norm``: LayerNorm after each hidden layer of both critics
      (before the ReLU).
    * ``delta_l2``: adds ``delta_l2 * mean(sum(a**2))`` to the actor loss, an L2
      penalty on the policy's (residual) action ``a = delta``.
    * ``critic_warmup_updates``: for the first N learner updates only the
      critics learn (the policy and the temperature stay at their initial
      values), and until then the training actor takes its deterministic
      action -- ``delta = 0`` with ``zero_init_last`` -- so the critics first
      learn the value of the expert alone (residual-RL "critic burn-in").

    Sequences given for ``hidden_sizes`` are stored as tuples (the config is
    hashable, which lets agents with equal configs share compiled updates).
    """

    batch_size: int = 256
    learning_rate: float = 3e-4
    critic_learning_rate: Optional[float] = None
    temperature_learning_rate: Optional[float] = None
    discount: float = 0.99
    tau: float = 0.005
    reward_scale: float = 1.0
    target_entropy: Optional[float] = None   # None -> -|A|
    init_temperature: float = 1.0
    min_replay_size: int = 10_000
    max_replay_size: int = 1_000_000
    random_warmup: bool = True
    hidden_sizes: Tuple[int, ...] = (256, 256)
    critic_hidden_sizes: Optional[Tuple[int, ...]] = None
    zero_init_last: bool = False
    min_scale: float = 1e-3
    updates_per_step: int = 1
    replay_float16: bool = False
    critic_layer_norm: bool = False
    delta_l2: float = 0.0
    critic_warmup_updates: int = 0

    def __post_init__(self):
        for name in ("hidden_sizes", "critic_hidden_sizes"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, tuple):
                if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
                    raise ValueError(f"SACConfig.{name} = {v!r}: must be a sequence of positive ints")
                object.__setattr__(self, name, tuple(v))
        for name in ("batch_size", "min_replay_size", "max_replay_size", "updates_per_step"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"SACConfig.{name} = {v!r}: must be a positive int")
        if self.min_replay_size > self.max_replay_size:
            raise ValueError(f"SACConfig.min_replay_size = {self.min_replay_size} exceeds "
                             f"max_replay_size = {self.max_replay_size}")
        optional = ("critic_learning_rate", "temperature_learning_rate")
        for name in ("learning_rate", "init_temperature") + optional:
            v = getattr(self, name)
            if v is None and name in optional:
                continue
            if not _is_real(v) or not 0 < v < math.inf:
                raise ValueError(f"SACConfig.{name} = {v!r}: must be a positive finite float")
        if not _is_real(self.tau) or not 0 < self.tau <= 1:
            raise ValueError(f"SACConfig.tau = {self.tau!r}: must be in (0, 1]")
        if not _is_real(self.discount) or not 0 <= self.discount <= 1:
            raise ValueError(f"SACConfig.discount = {self.discount!r}: must be in [0, 1]")
        if not _is_real(self.reward_scale) or not math.isfinite(self.reward_scale):
            raise ValueError(f"SACConfig.reward_scale = {self.reward_scale!r}: must be a finite float")
        if self.target_entropy is not None and (not _is_real(self.target_entropy)
                                                or not math.isfinite(self.target_entropy)):
            raise ValueError(f"SACConfig.target_entropy = {self.target_entropy!r}: must be None or a finite float")
        if not _is_real(self.min_scale) or not 0 <= self.min_scale < math.inf:
            raise ValueError(f"SACConfig.min_scale = {self.min_scale!r}: must be a non-negative float")
        for name in ("hidden_sizes", "critic_hidden_sizes"):
            v = getattr(self, name)
            if v is None and name == "critic_hidden_sizes":
                continue
            if not v or not all(_is_int(h) and h > 0 for h in v):
                raise ValueError(f"SACConfig.{name} = {v!r}: must be a non-empty sequence of positive ints")
        if not _is_real(self.delta_l2) or not 0 <= self.delta_l2 < math.inf:
            raise ValueError(f"SACConfig.delta_l2 = {self.delta_l2!r}: must be a non-negative finite float")
        if not _is_int(self.critic_warmup_updates) or self.critic_warmup_updates < 0:
            raise ValueError(f"SACConfig.critic_warmup_updates = {self.critic_warmup_updates!r}: "
                             f"must be a non-negative int")
        for name in ("random_warmup", "zero_init_last", "replay_float16", "critic_layer_norm"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"SACConfig.{name} = {getattr(self, name)!r}: must be a bool")

    def to_dict(self):
        return dataclasses.asdict(self)
