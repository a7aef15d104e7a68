"""Run many training/evaluation runs, on Ray or serially, and record them.

A *run spec* is a dict with at least the readable identity fields of
:data:`residual_bench.protocol.store.RUN_ID_FIELDS` (``entry``, ``env``,
``mixture``, ``representation``, ``seed``, ``budget``, ``benchmark_version``),
usually ``identity`` (the dict of every other input that changes the run's
result, ``protocol.core.run_identity``; hashed into the run id with the
readable fields) and ``kind``, ``eval_tasks``, ``eval_seeds`` plus any extra
keys the worker understands.  A *worker* is a module-level (importable,
picklable) function ``worker(spec) -> {"episodes": [...], "checksums": {...},
"code_version": str, "privileged_used": bool, "policy": bytes}`` (all but
``episodes`` optional; ``policy``, the trained policy's bytes, is kept in the
store with the run); it may raise.

:func:`run_many` executes the specs as Ray tasks (``num_cpus=1`` each) on a
local instance (``address=None``), a cluster (``address="ray://..."`` or
``"auto"``) or serially in this process (``address="local-serial"``, same as
:func:`run_local`).  Semantics, identical for both back ends:

* **resume** -- a spec whose run (same run id: same readable fields *and*
  identity) is already ``done`` in the store is skipped; a ``failed`` (or
  absent) one is run.  When the store holds runs with the same readable
  fields but another identity, a line names the identity fields that differ
  (those runs are neither resumed nor replaced).  Duplicate specs (same run
  id) are an error.
* **the driver alone writes the store**, one run at a time as results arrive:
  ``record_run`` (transactional: run row + all episodes or nothing) on
  success, ``record_failure`` with the formatted traceback when the worker
  raised, its process died, or its result was malformed.  A run whose process
  is killed midway therefore leaves nothing in the store and is redone by the
  next invocation.  One failing run never stops the others.
* **validation of results** -- the result must be a dict with an
  ``episodes`` list (``checksums`` dict / ``code_version`` str /
  ``privileged_used`` bool optional); when the spec lists ``eval_tasks`` and
  ``eval_seeds``, every requested ``(task, eval_seed)`` must be among the
  episodes (``aggregate.missing_pairs``, the check ``check_complete`` uses
  too), otherwise the run is recorded as failed.
* **retries** -- a failing run is retried up to ``max_retries`` times before
  it is recorded as failed (Ray's own system-level retries are disabled, so a
  crashed worker process counts as one failure).
* **progress** -- one line per finished run, and a status line
  ``runs done/running/failed/total, ETA`` after each and every
  ``status_every`` seconds; ETA = mean duration of finished runs x remaining
  runs / parallelism.  All lines go through ``log`` (``print`` by default);
  ``progress=False`` silences them.

Only an instance this module started is shut down; an already initialised Ray
session (e.g. a test fixture, or a caller's cluster connection) is used as is.
A ``KeyboardInterrupt`` in the driver cancels the outstanding tasks and
propagates; what was recorded stays recorded.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import traceback
from typing import Callable, Iterable

from .aggregate import format_pairs, missing_pairs
from .store import RUN_ID_FIELDS, run_id_for

__all__ = ["RunSummary", "run_many", "run_local", "spec_run_id", "LOCAL_SERIAL"]

#: ``run_many(address=LOCAL_SERIAL)`` routes to :func:`run_local`.
LOCAL_SERIAL = "local-serial"


@dataclasses.dataclass
class RunSummary:
    """What one invocation did.  ``done``/``skipped`` are run ids; ``failed``
    holds ``(run_id, traceback)`` pairs."""

    done: list = dataclasses.field(default_factory=list)
    skipped: list = dataclasses.field(default_factory=list)
    failed: list = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed

    def __str__(self) -> str:
        return (f"RunSummary(done={len(self.done)}, skipped={len(self.skipped)}, "
                f"failed={len(self.failed)})")


def spec_run_id(spec: dict) -> str:
    """The store run id of a spec: its readable fields and its ``identity``
    (``{}`` when absent).  Raises ValueError naming a missing field."""
    if not isinstance(spec, dict):
        raise ValueError(f"a run spec must be a dict, got {type(spec).__name__}")
    missing = [k for k in RUN_ID_FIELDS if k not in spec]
    if missing:
        raise ValueError(f"run spec is missing field(s) {missing}; required: "
                         f"{list(RUN_ID_FIELDS)}")
    return run_id_for(*(spec[k] for k in RUN_ID_FIELDS), spec.get("identity"))


def _describe(spec: dict) -> str:
    return (f"{spec['entry']} {spec['env']} {spec['mixture']} "
            f"{spec['representation']} seed={spec['seed']} budget={spec['budget']}")


# --------------------------------------------------------------------------- #
# Executed where the worker runs (Ray task or in-process)
# --------------------------------------------------------------------------- #


def _invoke(worker: Callable, spec: dict) -> dict:
    """Call the worker, never raise an ``Exception``: return the result or the
    formatted traceback, with the wall time.  (KeyboardInterrupt/SystemExit
    propagate: a cancelled task or an interrupted driver must stop.)"""
    t0 = time.perf_counter()
    try:
        result = worker(spec)
    except Exception:
        return {"ok": False, "error": traceback.format_exc(),
                "duration": time.perf_counter() - t0}
    return {"ok": True, "result": result, "duration": time.perf_counter() - t0}


# --------------------------------------------------------------------------- #
# Driver side
# --------------------------------------------------------------------------- #


def _prepare(specs: Iterable[dict], store, log=None):
    """Run ids, duplicates check, split into (todo, skipped).  For a run to
    do, ``log`` gets a line per store run with the same readable fields but
    another identity, naming the fields that differ."""
    specs = list(specs)
    seen = {}
    todo, skipped = [], []
    for i, spec in enumerate(specs):
        rid = spec_run_id(spec)
        if rid in seen:
            raise ValueError(f"run specs {seen[rid]} and {i} are the same run "
                             f"({rid}: {_describe(spec)})")
        seen[rid] = i
        if store.is_done(rid):
            skipped.append((rid, spec))
            continue
        todo.append((rid, spec))
        if log is not None:
            for other in store.find_runs_like(spec):
                log(f"not resuming {other['run_id']} ({other['status']}) for {rid} "
                    f"{_describe(spec)}: made under other inputs, differing in "
                    f"{', '.join(other['differs'])}")
    return todo, skipped


_RESULT_KEYS = ("checksums", "code_version", "episodes", "policy", "privileged_used")


def _check_result(spec: dict, result) -> list:
    """Return the episodes of a well-formed result, else raise ValueError."""
    if not isinstance(result, dict):
        raise ValueError(f"worker returned {type(result).__name__}, expected a dict "
                         f"with 'episodes', 'checksums', 'code_version', 'privileged_used'")
    unknown = sorted(set(result) - set(_RESULT_KEYS))
    if unknown:
        raise ValueError(f"worker result has unknown key(s) {unknown}; allowed: "
                         f"{list(_RESULT_KEYS)}")
    episodes = result.get("episodes")
    if not isinstance(episodes, (list, tuple)) or not episodes:
        raise ValueError("worker result 'episodes' must be a non-empty list")
    used = result.get("privileged_used")
    if used is not None and not isinstance(used, bool):
        raise ValueError(f"worker result 'privileged_used' must be True, False or None, "
                         f"got {used!r}")
    tasks, seeds = spec.get("eval_tasks"), spec.get("eval_seeds")
    if tasks is not None and seeds is not None:
        missing = missing_pairs(tasks, seeds, episodes, spec["benchmark_version"])
        if missing:
            raise ValueError(f"worker returned no episode for {len(missing)} requested "
                             f"(task, eval_seed) pair(s): {format_pairs(missing)}")
    return list(episodes)


def _run_row(spec: dict, result=None) -> dict:
    row = {k: spec[k] for k in RUN_ID_FIELDS}
    row["identity"] = spec.get("identity")
    row["code_version"] = None
    if isinstance(result, dict):
        row["code_version"] = result.get("code_version")
        row["checksums"] = result.get("checksums")
        row["privileged_used"] = result.get("privileged_used")
    return row


def _record(store, rid: str, spec: dict, outcome: dict):
    """Write one finished run.  Returns None on success, else the error text."""
    if outcome["ok"]:
        result = outcome["result"]
        try:
            episodes = _check_result(spec, result)
            store.record_run(_run_row(spec, result), episodes, policy=result.get("policy"))
            return None
        except ValueError:
            error = ("worker result rejected by the driver:\n"
                     + traceback.format_exc())
    else:
        error = outcome["error"]
    return error


def _record_failure(store, spec: dict, error: str, result=None) -> None:
    row = _run_row(spec)
    if isinstance(result, dict) and isinstance(result.get("code_version"), str) \
            and result["code_version"]:
        row["code_version"] = result["code_version"]
    store.record_failure(row, error)


class _Progress:
    def __init__(self, total: int, parallelism: int, log, enabled: bool):
        self.total, self.parallelism = total, max(1, parallelism)
        self.log, self.enabled = log, enabled
        self.done = self.failed = self.running = 0
        self.durations = []
        self.t0 = time.monotonic()

    def eta(self):
        remaining = self.total - self.done - self.failed
        if not self.durations or remaining <= 0:
            return None if remaining > 0 else 0.0
        mean = sum(self.durations) / len(self.durations)
        return mean * remaining / min(self.parallelism, remaining)

    def status(self) -> str:
        eta = self.eta()
        eta_s = "?" if eta is None else _fmt_s(eta)
        return (f"runs {self.done} done / {self.running} running / {self.failed} "
                f"failed / {self.total} total, elapsed {_fmt_s(time.monotonic() - self.t0)}"
                f", ETA {eta_s}")

    def emit(self, line: str) -> None:
        if self.enabled:
            self.log(line)

    def finished(self, rid, spec, duration, error):
        self.durations.append(duration)
        if error is None:
            self.done += 1
        else:
            self.failed += 1
        n = self.done + self.failed
        if error is None:
            self.emit(f"[{n}/{self.total}] done   {rid} {_describe(spec)} "
                      f"({_fmt_s(duration)})")
        else:
            last = error.strip().splitlines()[-1] if error.strip() else "?"
            self.emit(f"[{n}/{self.total}] FAILED {rid} {_describe(spec)} "
                      f"({_fmt_s(duration)}): {last}")
        self.emit(self.status())


def _fmt_s(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f}s"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def run_local(specs, worker: Callable, store, *, progress: bool = True,
              max_retries: int = 0, log: Callable = print) -> RunSummary:
    """Serial, in-process :func:`run_many` (same resume/record semantics).

    Useful for debugging (breakpoints and tracebacks in the worker work) and
    for tests that must not start Ray.
    """
    todo, skipped = _prepare(specs, store, log if progress else None)
    summary = RunSummary(skipped=[rid for rid, _ in skipped])
    prog = _Progress(len(todo), 1, log, progress)
    if skipped:
        prog.emit(f"skipping {len(skipped)} run(s) already done")
    for rid, spec in todo:
        attempt = 0
        while True:
            prog.running = 1
            outcome = _invoke(worker, spec)
            prog.running = 0
            error = _record(store, rid, spec, outcome)
            if error is None or attempt >= max_retries:
                break
            attempt += 1
            prog.emit(f"retry {attempt}/{max_retries} of {rid} {_describe(spec)}")
        if error is not None:
            _record_failure(store, spec, error, outcome.get("result"))
            summary.failed.append((rid, error))
        else:
            summary.done.append(rid)
        prog.finished(rid, spec, outcome["duration"], error)
    return summary


def run_many(specs, worker: Callable, store, address: str | None = None,
             num_cpus: int | None = None, progress: bool = True,
             max_retries: int = 0, log: Callable = print, *,
             status_every: float = 60.0, cpus_per_run: float = 1,
             ray_init_kwargs: dict | None = None) -> RunSummary:
    """Execute ``specs`` with ``worker`` as Ray tasks and record them in ``store``.

    ``address=None`` starts a local Ray instance with ``num_cpus`` (default
    ``os.cpu_count()``) CPUs unless Ray is already initialised;
    ``address="local-serial"`` runs :func:`run_local` instead; any other
    string connects to that cluster.  See the module docstring for resume,
    recording, retries and progress.  Returns a :class:`RunSummary`.
    """
    if address == LOCAL_SERIAL:
        return run_local(specs, worker, store, progress=progress,
                         max_retries=max_retries, log=log)
    todo, skipped = _prepare(specs, store, log if progress else None)
    summary = RunSummary(skipped=[rid for rid, _ in skipped])
    if not todo:
        if progress:
            log(f"nothing to run: {len(skipped)} run(s) already done")
        return summary

    import ray

    started = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, ignore_reinit_error=True,
                      logging_level=logging.WARNING, log_to_driver=True)
        if address is None:
            kwargs["num_cpus"] = int(num_cpus or os.cpu_count() or 1)
        else:
            kwargs["address"] = address
        kwargs.update(ray_init_kwargs or {})
        ray.init(**kwargs)
        started = True
    try:
        parallelism = int(ray.cluster_resources().get("CPU", 1) // cpus_per_run) or 1
        remote = ray.remote(num_cpus=cpus_per_run, max_retries=0)(_invoke)
        worker_ref = ray.put(worker)
        prog = _Progress(len(todo), parallelism, log, progress)
        if skipped:
            prog.emit(f"skipping {len(skipped)} run(s) already done")
        prog.emit(f"submitting {len(todo)} run(s) on {parallelism} parallel slot(s)")
        pending = {}  # ObjectRef -> (rid, spec, attempt, submit time)
        for rid, spec in todo:
            pending[remote.remote(worker_ref, spec)] = (rid, spec, 0, time.monotonic())
        last_status = time.monotonic()
        try:
            while pending:
                prog.running = min(len(pending), parallelism)
                ready, _ = ray.wait(list(pending), num_returns=1,
                                    timeout=max(0.1, status_every))
                if not ready:
                    if time.monotonic() - last_status >= status_every:
                        prog.emit(prog.status())
                        last_status = time.monotonic()
                    continue
                ref = ready[0]
                rid, spec, attempt, t_submit = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception:  # the task's process died, lost object, ...
                    outcome = {"ok": False, "error": traceback.format_exc(),
                               "duration": time.monotonic() - t_submit}
                error = _record(store, rid, spec, outcome)
                if error is not None and attempt < max_retries:
                    prog.emit(f"retry {attempt + 1}/{max_retries} of {rid} "
                              f"{_describe(spec)}")
                    pending[remote.remote(worker_ref, spec)] = (
                        rid, spec, attempt + 1, time.monotonic())
                    continue
                if error is not None:
                    _record_failure(store, spec, error, outcome.get("result"))
                    summary.failed.append((rid, error))
                else:
                    summary.done.append(rid)
                prog.running = min(len(pending), parallelism)
                prog.finished(rid, spec, outcome["duration"], error)
                last_status = time.monotonic()
        except BaseException:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    pass
            raise
    finally:
        if started:
            ray.shutdown()
    return summary
