"""Acme's ``EnvironmentSpec`` and the agent interfaces (``Actor``, ``Learner``,
``VariableSource``), kept with Acme's method names and shapes so that an object
written for Acme plugs in unchanged (Acme itself is not a dependency: see
DESIGN.md)."""

from __future__ import annotations

import abc
from typing import Any, NamedTuple, Protocol, Sequence, runtime_checkable

import dm_env


class EnvironmentSpec(NamedTuple):
    """Full specification of the domains used by a given environment."""

    observations: Any
    actions: Any
    rewards: Any
    discounts: Any


def make_environment_spec(environment: dm_env.Environment) -> EnvironmentSpec:
    """Returns an ``EnvironmentSpec`` describing values used by an environment."""
    return EnvironmentSpec(
        observations=environment.observation_spec(),
        actions=environment.action_spec(),
        rewards=environment.reward_spec(),
        discounts=environment.discount_spec(),
    )


@runtime_checkable
class Actor(Protocol):
    """Acme's actor interface: acts, observes, and updates its parameters."""

    def select_action(self, observation): ...

    def observe_first(self, timestep: dm_env.TimeStep): ...

    def observe(self, action, next_timestep: dm_env.TimeStep): ...

    def update(self, wait: bool = False): ...


class VariableSource(abc.ABC):
    """Something that provides named variables (parameters) to actors."""

    @abc.abstractmethod
    def get_variables(self, names: Sequence[str]) -> list:
        """Return the named variables as a list, in the order of ``names``."""


class Learner(VariableSource):
    """A learner takes gradient steps on data it pulls itself."""

    @abc.abstractmethod
    def step(self):
        """Perform one update step."""

    def run(self, num_steps=None):
        for _ in range(num_steps) if num_steps is not None else iter(int, 1):
            self.step()

    def save(self):  # Acme's TFSaveable-like hooks
        raise NotImplementedError

    def restore(self, state):
        raise NotImplementedError
