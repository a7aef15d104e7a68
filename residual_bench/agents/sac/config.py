"""SAC hyperparameters (Acme's ``sac/config.py`` defaults, deviations noted)."""

from __future__ import annotations

import dataclasses
from typing import Optional, Tuple


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of the SAC learner and actor.

    Acme's defaults: batch 256, learning rate 3e-4 for actor, critics and
    temperature, discount 0.99, Polyak tau 0.005, adaptive temperature with
    target entropy -|A|, reward scale 1, n-step 1.

    Deviations from Acme (documented):

    * ``min_replay_size`` is 10 000 (Acme: 1) and the first ``min_replay_size``
      steps act uniformly at random (``random_warmup``): standard for MuJoCo
      experts and what makes 300k-step budgets work.
    * one update per environment step (Acme's ``samples_per_insert=256`` with
      batch 256 is the same ratio).
    * ``max_replay_size`` 1M, as Acme.
    * ``zero_init_last``: the policy's mean head starts at zero (used for
      residuals so that pi0 + pi_theta ~ pi0 at the start).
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

    def __post_init__(self):
        for name in ("batch_size", "min_replay_size", "max_replay_size", "updates_per_step"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"SACConfig.{name} = {v!r}: must be a positive int")
        for name in ("learning_rate", "tau", "init_temperature"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v):
                raise ValueError(f"SACConfig.{name} = {v!r}: must be a positive float")
        if not 0 <= self.discount <= 1:
            raise ValueError(f"SACConfig.discount = {self.discount!r}: must be in [0, 1]")
        if not all(isinstance(h, int) and h > 0 for h in self.hidden_sizes):
            raise ValueError(f"SACConfig.hidden_sizes = {self.hidden_sizes!r}: positive ints")

    def to_dict(self):
        return dataclasses.asdict(self)
