"""Acme's ``EnvironmentLoop``: runs an actor in an environment, episode by episode."""

from __future__ import annotations

import time

import numpy as np


class EnvironmentLoop:
    """Runs episodes (or a step budget) of ``actor`` in ``environment``.

    Works with any object that has Acme's ``Actor`` methods. Each finished
    episode yields a dict ``{"episode_return", "episode_length",
    "steps_per_second", "episodes", "steps"}``, passed to ``logger`` if given.
    """

    def __init__(self, environment, actor, logger=None, should_update=True, progress=False, label="loop"):
        self._env = environment
        self._actor = actor
        self._logger = logger
        self._should_update = should_update
        self._progress = progress
        self._label = label
        self._episodes = 0
        self._steps = 0

    def run_episode(self, max_steps=None):
        start = time.perf_counter()
        ts = self._env.reset()
        self._actor.observe_first(ts)
        ret, length = 0.0, 0
        while not ts.last():
            action = self._actor.select_action(ts.observation)
            ts = self._env.step(action)
            self._actor.observe(action, ts)
            if self._should_update:
                self._actor.update()
            ret += float(ts.reward)
            length += 1
            self._steps += 1
            if max_steps is not None and length >= max_steps:
                break
        self._episodes += 1
        dt = time.perf_counter() - start
        result = {"episode_return": ret, "episode_length": length,
                  "steps_per_second": length / dt if dt > 0 else float("inf"),
                  "episodes": self._episodes, "steps": self._steps}
        if self._logger is not None:
            self._logger(result)
        return result

    def run(self, num_episodes=None, num_steps=None):
        """Run ``num_episodes`` episodes or at least ``num_steps`` steps (whole episodes)."""
        if (num_episodes is None) == (num_steps is None):
            raise ValueError("give exactly one of num_episodes or num_steps")
        for name, v in (("num_episodes", num_episodes), ("num_steps", num_steps)):
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} = {v!r}: must be a positive int")
        bar = None
        if self._progress:
            from tqdm import tqdm
            bar = tqdm(total=num_episodes or num_steps, desc=self._label,
                       unit="ep" if num_episodes else "step", mininterval=5.0)
        results, start_steps = [], self._steps
        while True:
            r = self.run_episode()
            results.append(r)
            if bar is not None:
                bar.update(1 if num_episodes else r["episode_length"])
                bar.set_postfix(ret=f"{r['episode_return']:.0f}")
            if num_episodes is not None and len(results) >= num_episodes:
                break
            if num_steps is not None and self._steps - start_steps >= num_steps:
                break
        if bar is not None:
            bar.close()
        return results
