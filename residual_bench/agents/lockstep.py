"""Seeds in lockstep: the SAC updates of several training runs in one program.

Training S seeds of one setting in one process, each in its own thread, each
with its own environment, replay and learner: every step, each seed's learner
hands its update (state, batch, next observation, key) to a shared
:class:`Lockstep`; when every seed that is training has handed one in, one
jitted program runs all of them and each thread takes its own result back.
Acting, replay and the environment stay each seed's own, so updates per step
stay exact per seed.

The program holds one copy of each seed's own fused update (unrolled, not
``vmap``-ed): on CPU every copy compiles to the same kernels as the seed's
single-run update, so a seed trained in lockstep is **bit-identical** to the
same seed trained alone, whichever seeds it was grouped with (tested). A
``vmap`` over stacked states is not (its batched matmuls sum in another
order: ~6e-8 apart after 50 updates, ``benchmarks/lockstep_speed.py``), so it
would need its own run identity; it is measured there, not used here.

A seed that stops updating for a while (evaluating at a checkpoint, saving
its state) steps out with :func:`away`; a group is dispatched as soon as
every seed still training is waiting, so no seed ever waits for one that is
not. Threads join with :func:`joined`; a learner finds the group of its
thread with :func:`current` (None outside lockstep: the single-run path).
"""

from __future__ import annotations

import contextlib
import threading

import jax

_local = threading.local()


def current():
    """The :class:`Lockstep` group of this thread (None: not in lockstep)."""
    return getattr(_local, "group", None)


@contextlib.contextmanager
def joined(group):
    """Make this thread a member of ``group`` for the block (the learners it
    builds and steps in there update through it); leaves it on exit, also on
    an exception, so the others never wait for a thread that is gone."""
    if not isinstance(group, Lockstep):
        raise TypeError(f"joined expects a Lockstep group, got {group!r}")
    if current() is not None:
        raise RuntimeError("this thread is already in a lockstep group")
    _local.group = group
    try:
        yield group
    finally:
        _local.group = None
        group.leave()


@contextlib.contextmanager
def away():
    """Step out of this thread's group for a block that does no updates (an
    evaluation, a state save); a no-op outside lockstep."""
    group = current()
    if group is not None:
        group.leave()
    yield


def _combined(fused_steps):
    """One jitted program running each of ``fused_steps`` (jitted single-run
    fused updates) on its own arguments."""
    def run(args):
        return tuple(fs(*a) for fs, a in zip(fused_steps, args))

    return jax.jit(run)


class Lockstep:
    """The rendezvous of S training threads' updates (see the module docstring).

    ``dispatches`` and ``updates`` count the programs run and the updates they
    held (``updates / dispatches``: the mean group size)."""

    def __init__(self):
        self._cv = threading.Condition()
        self._members = []          # thread ids in order of joining: a stable program order
        self._waiting = {}          # thread id -> (fused_step, args, acts)
        self._results = {}
        self._programs = {}
        self.dispatches = 0
        self.updates = 0

    def update(self, fused_step, state, batch, act_obs, act_key, dummy_act):
        """Run ``fused_step(state, batch, act_obs, act_key)`` (a learner's jitted
        fused update) together with the other members' pending updates; returns
        its ``(state, metrics, action, act_key)``. ``act_obs=None`` (no action
        wanted) runs the update on ``dummy_act`` (an observation and a key of
        the learner's shapes) and returns ``None`` for the action and key: the
        state is the same either way."""
        tid = threading.get_ident()
        acts = act_obs is not None
        if not acts:
            act_obs, act_key = dummy_act
        with self._cv:
            if tid not in self._members:
                self._members.append(tid)
            if tid in self._waiting or tid in self._results:
                raise RuntimeError("a lockstep member handed in a second update before taking its first back")
            self._waiting[tid] = (fused_step, (state, batch, act_obs, act_key), acts)
            self._dispatch_if_ready()
            while tid not in self._results:
                self._cv.wait()
            result = self._results.pop(tid)
        if isinstance(result, BaseException):
            raise result
        return result

    def leave(self):
        """This thread stops updating (until its next :meth:`update`)."""
        tid = threading.get_ident()
        with self._cv:
            if tid in self._members:
                self._members.remove(tid)
            self._dispatch_if_ready()

    def _dispatch_if_ready(self):
        if not self._waiting or any(t not in self._waiting for t in self._members):
            return
        # a waiting thread is a member (only it could leave, and it is waiting): all members wait
        pending = [(t, self._waiting.pop(t)) for t in self._members]
        fused = tuple(p[0] for _, p in pending)
        program = self._programs.get(fused)
        if program is None:
            program = self._programs[fused] = _combined(fused)
        try:
            outs = program(tuple(p[1] for _, p in pending))
        except Exception:  # noqa: BLE001 -- one member's bad update: each runs alone, only it fails
            outs = []
            for _, (fs, args, _) in pending:
                try:
                    outs.append(fs(*args))
                except Exception as e:  # noqa: BLE001 -- handed to its thread, raised there
                    outs.append(e)
        for (t, (_, _, acts)), out in zip(pending, outs):
            if not isinstance(out, BaseException) and not acts:
                out = (out[0], out[1], None, None)
            self._results[t] = out
        self.dispatches += 1
        self.updates += len(pending)
        self._cv.notify_all()
