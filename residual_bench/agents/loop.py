"""Acme's ``EnvironmentLoop``: runs an actor in an environment, episode by episode.

This is the project's one episode loop: training (``EnvironmentLoop.run``),
paired evaluation (``protocol.core.run_episode``) and the experts' rollouts
(``experts.rollouts``) all step through :meth:`EnvironmentLoop.run_episode`;
evaluation uses :func:`evaluate_episode` (no learning) with a
:class:`PassiveActor`, or a plain ``observation -> action`` function wrapped
in a :class:`PolicyActor`.
"""

from __future__ import annotations

import numbers
import sys
import time

ACTOR_METHODS = ("select_action", "observe_first", "observe", "update")

# ``progress=None`` shows a bar (on a terminal) for runs at least this long.
LONG_RUN_STEPS = 50_000
LONG_RUN_EPISODES = 50


def _check_count(name, v):
    if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1):
        raise ValueError(f"{name} = {v!r}: must be a positive int")
    return None if v is None else int(v)


class EnvironmentLoop:
    """Runs episodes (or a step budget) of ``actor`` in ``environment``.

    Works with any object that has Acme's ``Actor`` methods (``select_action``,
    ``observe_first``, ``observe``, ``update``), called in Acme's order::

        ts = env.reset(); actor.observe_first(ts)
        while not ts.last():
            a = actor.select_action(ts.observation); ts = env.step(a)
            actor.observe(a, ts); actor.update()   # update if should_update

    Each finished episode yields a dict ``{"episode_return", "episode_length",
    "steps_per_second", "episodes", "steps"}``, passed to ``logger`` if given
    (a callable, or an Acme-style logger with ``write(dict)``).

    ``progress``: True shows a tqdm bar, False never; None (default) shows one
    for long runs (``num_steps >= 50 000`` or ``num_episodes >= 50``) when
    stderr is a terminal.
    """

    def __init__(self, environment, actor, logger=None, should_update=True, progress=None, label="loop"):
        missing = [m for m in ACTOR_METHODS if not callable(getattr(actor, m, None))]
        if missing:
            raise TypeError(f"actor {type(actor).__name__} lacks Acme Actor methods {missing}; "
                            f"needs {list(ACTOR_METHODS)}")
        if logger is not None and not callable(logger) and not callable(getattr(logger, "write", None)):
            raise TypeError(f"logger must be a callable or have write(dict), got {logger!r}")
        self._env = environment
        self._actor = actor
        self._logger = logger
        self._should_update = should_update
        self._progress = progress
        self._label = label
        self._episodes = 0
        self._steps = 0

    @property
    def steps(self):
        return self._steps

    @property
    def episodes(self):
        return self._episodes

    def resume_at(self, steps, episodes):
        """Continue the counts of a run restored from a snapshot taken after
        ``steps`` steps and ``episodes`` episodes (what ``run`` measures from)."""
        self._steps, self._episodes = _check_count("steps", steps), _check_count("episodes", episodes)

    def _log(self, result):
        if self._logger is None:
            return
        if callable(getattr(self._logger, "write", None)):
            self._logger.write(result)
        else:
            self._logger(result)

    def run_episode(self, max_steps=None):
        """One episode (cut after ``max_steps`` steps if given); returns its result dict."""
        max_steps = _check_count("max_steps", max_steps)
        env, actor, update = self._env, self._actor, self._should_update
        start = time.perf_counter()
        ts = env.reset()
        actor.observe_first(ts)
        ret, length = 0.0, 0
        while not ts.last():
            action = actor.select_action(ts.observation)
            ts = env.step(action)
            actor.observe(action, ts)
            if update:
                actor.update()
            ret += float(ts.reward)
            length += 1
            if max_steps is not None and length >= max_steps:
                break
        self._steps += length
        self._episodes += 1
        dt = time.perf_counter() - start
        result = {"episode_return": ret, "episode_length": length,
                  # ended by a terminal step (a fall), not by the time limit or max_steps
                  "terminated": bool(ts.last() and float(ts.discount) == 0.0),
                  "steps_per_second": length / dt if dt > 0 else float("inf"),
                  "episodes": self._episodes, "steps": self._steps}
        self._log(result)
        return result

    def _want_bar(self, num_episodes, num_steps):
        if self._progress is not None:
            return bool(self._progress)
        long_run = (num_steps or 0) >= LONG_RUN_STEPS or (num_episodes or 0) >= LONG_RUN_EPISODES
        return long_run and sys.stderr.isatty()

    def run(self, num_episodes=None, num_steps=None):
        """Run ``num_episodes`` episodes or at least ``num_steps`` steps (whole episodes).

        Returns the list of per-episode result dicts.
        """
        if (num_episodes is None) == (num_steps is None):
            raise ValueError("give exactly one of num_episodes or num_steps")
        num_episodes = _check_count("num_episodes", num_episodes)
        num_steps = _check_count("num_steps", num_steps)
        bar = None
        if self._want_bar(num_episodes, num_steps):
            from tqdm import tqdm
            bar = tqdm(total=num_episodes or num_steps, desc=self._label,
                       unit="ep" if num_episodes else "step", mininterval=5.0)
        results, start_steps = [], self._steps
        try:
            while True:
                r = self.run_episode()
                results.append(r)
                if bar is not None:
                    bar.update(1 if num_episodes else r["episode_length"])
                    bar.set_postfix(ret=f"{r['episode_return']:.0f}", sps=f"{r['steps_per_second']:.0f}",
                                    refresh=False)
                if num_episodes is not None and len(results) >= num_episodes:
                    break
                if num_steps is not None and self._steps - start_steps >= num_steps:
                    break
        finally:
            if bar is not None:
                bar.close()
        return results


class PassiveActor:
    """Acme ``Actor`` base for evaluation-only actors: observes and learns nothing."""

    def select_action(self, observation):
        raise NotImplementedError

    def observe_first(self, timestep):
        pass

    def observe(self, action, next_timestep):
        pass

    def update(self, wait=False):
        pass


class PolicyActor(PassiveActor):
    """A plain policy function as an actor: ``policy(observation[key])``
    (``key=None``: the whole observation)."""

    def __init__(self, policy, key="observation"):
        if not callable(policy):
            raise TypeError(f"policy must be callable (observation -> action), got {policy!r}")
        self._policy, self._key = policy, key

    def select_action(self, observation):
        return self._policy(observation if self._key is None else observation[self._key])


def evaluate_episode(environment, actor):
    """One episode without learning; returns its result dict (return, length, ...)."""
    return EnvironmentLoop(environment, actor, should_update=False, progress=False).run_episode()
