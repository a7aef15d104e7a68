"""The env wrapper: the residual env seen through a representation."""

from __future__ import annotations

import dm_env
import numpy as np

from residual_bench.features.channels import EnvInfo
from residual_bench.features.registry import make_representation, validate_representation


class RepresentationEnv(dm_env.Environment):
    """dm_env wrapper: the residual env seen through a representation.

    Observations are phi_t (checked against the representation's spec and for
    finiteness every step); actions, rewards and discounts are the residual
    env's. The privileged info (the hidden actuator state) is handed only to a
    representation whose ``privileged`` is true, and :attr:`privileged_used`
    records that it was.
    """

    def __init__(self, residual_env, representation, **kwargs):
        self.env = residual_env
        if isinstance(representation, str):
            self.name = representation
            representation = make_representation(representation, EnvInfo.from_env(residual_env), **kwargs)
        else:
            if kwargs:
                raise ValueError(f"options {sorted(kwargs)} apply only to a representation given by name, "
                                 f"not to the object {representation!r}")
            self.name = getattr(representation, "name", type(representation).__name__)
            validate_representation(representation, self.name)
        self.rep = representation
        self._privileged_used = False

    @property
    def privileged_used(self) -> bool:
        """True once privileged info has been handed to the representation (read-only)."""
        return self._privileged_used

    def _phi(self, ts, first):
        info = None
        if self.rep.privileged:
            info = self.env.privileged_info()
            self._privileged_used = True
        phi = self.rep(ts.observation, info=info, first=first)
        spec = self.rep.spec
        if set(phi) != set(spec):
            raise ValueError(f"representation {self.name!r} returned keys {sorted(phi)}, spec has {sorted(spec)}")
        for k, s in spec.items():
            v = phi[k]
            if np.shape(v) != s.shape:
                raise ValueError(f"representation {self.name!r}: {k!r} has shape {np.shape(v)}, spec says {s.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"representation {self.name!r}: {k!r} has non-finite values")
        return ts._replace(observation=phi)

    def reset(self):
        return self._phi(self.env.reset(), first=True)

    def step(self, action):
        ts = self.env.step(action)
        return self._phi(ts, first=ts.first())

    def carry_privileged_used(self, used):
        """A run continued from a training state keeps the flag it had (never clears it)."""
        self._privileged_used = self._privileged_used or bool(used)

    def rng_state(self):
        """The residual env's generators between episodes. A representation starts
        afresh every episode (``first=True``), so it adds none."""
        return self.env.rng_state()

    def set_rng_state(self, state):
        self.env.set_rng_state(state)

    def observation_spec(self):
        return self.rep.spec

    def action_spec(self):
        return self.env.action_spec()

    def reward_spec(self):
        return self.env.reward_spec()

    def discount_spec(self):
        return self.env.discount_spec()

    def close(self):
        self.env.close()
