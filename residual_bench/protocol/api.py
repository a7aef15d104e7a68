"""The whole protocol from the driver's side: baselines, evaluate, submit, board.

``run_baselines(budget="smoke", ...)`` trains and evaluates the built-in
baseline submissions (``agents/baselines/*``) through :func:`runner.run_many`,
writes their leaderboard entries and renders the board. ``evaluate(path)``
does the same for a third-party submission folder; ``submit(path)`` evaluates
and then writes its entry (refusing it unless every declared seed is complete).

The benchmark version of a request is the manifest's ``benchmark_version``
(the built-in baselines follow ``version``, default: the latest version); the
store is bound to that version's task tables, and budgets, eval seeds, suites
and alpha come from that version's protocol data
(:func:`residual_bench.benchmark.protocol`).

Before anything is trained, every representation submission is instantiated
on a probe env and refused unless its object's ``privileged`` agrees with its
manifest (:func:`submission.check_privileged`).

The driver alone writes the results store: it computes the expert's paired
returns once per (task, eval seed, benchmark version, expert sha256), caches
them in the store, and hands them to the workers.  Entries aggregate exactly
the runs of the current request (the run ids ``check_complete`` returns),
never other runs of the same entry made under other inputs.
"""

from __future__ import annotations

import dataclasses
import os
import time

import residual_bench.benchmark as benchmark
from residual_bench._resources import data_dir
from residual_bench.protocol import core, platform
from residual_bench.protocol.store import ResultsStore

DEFAULT_STORE = "results.sqlite"
BASELINE_DEFAULT = ("raw", "phase_action_moments_actmap", "phase_action_rg2d_full", "oracle")


def _open_store(store, version=None):
    """A :class:`ResultsStore` (``store``: one, a path, or None for
    ``results.sqlite``) bound to ``version``'s task tables (default: latest)."""
    from residual_bench.registry import tables_fingerprint

    version = benchmark.normalize_version(version)
    s = store if isinstance(store, ResultsStore) else ResultsStore(store or DEFAULT_STORE)
    s.bind_tables(version, tables_fingerprint(version))
    return s


def states_dir(store):
    """Where a store's runs keep their training states while they train: ``<store
    file>.states/`` (None for an in-memory store)."""
    path = store.path
    if path == ":memory:" or path.startswith("file::memory:"):
        return None
    return os.path.abspath(path) + ".states"


def leaderboard_dir(out=None):
    return out if out is not None else os.path.join(os.getcwd(), "leaderboard")


def ensure_expert_returns(store, tasks_by_env, eval_seeds, version=None, log=print):
    """Compute (once) and cache R(pi0) for every task x seed; return {task|seed: R}.

    The cache key is (task, eval seed, ``version``, the env's expert identity and
    this platform's key -- ``<sha256>@<platform.key()>`` in the store's
    ``expert_sha256`` column), so a newly shipped expert, or another machine or
    numeric stack, is measured afresh: chaotic episodes differ across platforms."""
    version = benchmark.normalize_version(version)
    out, todo = {}, []
    for env, tasks in tasks_by_env.items():
        sha = f"{core.expert_sha256(env)}@{platform.key()}"
        for task in tasks:
            for s in eval_seeds:
                r = store.get_expert_return(task, int(s), version, sha)
                if r is None:
                    todo.append((env, sha, task, int(s)))
                else:
                    out[f"{task}|{int(s)}"] = r
    if todo:
        t0 = time.time()
        log(f"computing the expert's returns for {len(todo)} (task, seed) pairs (cached afterwards)")
        rows = []
        for env, sha, task, s in todo:
            r = core.expert_return(task, s)
            rows.append({"task": task, "eval_seed": s, "benchmark_version": version,
                         "expert_sha256": sha, "return_expert": r})
            out[f"{task}|{s}"] = r
        store.put_expert_returns(rows)
        log(f"expert returns done in {time.time() - t0:.0f}s")
    return out


def _select_tasks(env_tasks, tasks, version):
    """``env_tasks`` (per env) restricted to ``tasks`` (ids, versioned or not),
    or all of them when ``tasks`` is None; an unknown requested task raises."""
    from residual_bench.protocol.aggregate import canonical_task

    if tasks is None:
        return env_tasks
    wanted = {canonical_task(t, version) for t in tasks}
    known = {t for ts in env_tasks.values() for t in ts}
    unknown = sorted(wanted - known)
    if unknown:
        raise ValueError(f"task(s) {unknown} are not evaluation tasks of this request "
                         f"(benchmark {version}); allowed: {sorted(known)}")
    return {env: [t for t in ts if t in wanted] for env, ts in env_tasks.items()}


def _run_manifests(manifests, budget, store, address=None, num_cpus=None, tasks=None, log=print,
                   train_steps=None):
    from residual_bench.protocol import runner, submission

    for man in manifests:  # before any training: privilege measured, not declared
        submission.check_privileged(man)
    specs, plan, seeds_by_version = [], [], {}
    states = states_dir(store)
    for man in manifests:
        version = man.benchmark_version
        b = benchmark.protocol(version).budget(budget)
        seeds_by_version[version] = list(b.eval_seeds)
        env_tasks = _select_tasks({env: core.eval_tasks(env, b, version) for env in man.envs},
                                  tasks, version)
        expert_rets = ensure_expert_returns(store, env_tasks, b.eval_seeds, version=version, log=log)
        man_tasks = [t for env in man.envs for t in env_tasks[env]]
        s = submission.run_specs(man, man_tasks, list(b.eval_seeds), entry=man.name, folder=man.folder,
                                 train_steps=train_steps)
        for spec in s:
            spec["expert_returns"] = {k: v for k, v in expert_rets.items()
                                      if k.split("|")[0] in spec["eval_tasks"]}
            if states:
                spec["state_dir"] = states    # training states: a killed run continues (core.STATE_EVERY)
        specs += s
        plan.append((man, man_tasks, list(b.eval_seeds)))
    summary = runner.run_many(specs, core.execute_run, store, address=address, num_cpus=num_cpus, log=log)
    return summary, plan


def _write_entry(store, man, man_tasks, seeds, entries, train_steps=None):
    """Check the request complete and write its entry from exactly its runs."""
    from residual_bench.protocol import export, leaderboard, submission

    run_ids = submission.check_complete(man, store, man.name, man_tasks, seeds,
                                        train_steps=train_steps)
    # the runs and their policies beside the entries: the board verifies without the store
    export.export_runs(store, run_ids, os.path.dirname(os.path.abspath(entries)))
    return leaderboard.write_entry(store, man, man.name, entries, run_ids=run_ids)


def run_baselines(budget="smoke", envs=("hopper",), representations=BASELINE_DEFAULT,
                  mixtures=None, address=None, store=None, out=None, num_cpus=None,
                  tasks=None, render=True, log=print, train_steps=None, version=None):
    """Train + evaluate the built-in baselines; write their entries and the board.

    Returns the runner's summary. ``representations`` are names of folders in
    ``agents/baselines``; ``tasks`` optionally restricts the evaluation tasks;
    ``mixtures`` defaults to the version's default mixtures; ``version`` is the
    benchmark version (default: the latest; the baselines follow it);
    ``train_steps`` overrides the budget's training steps (part of the runs'
    identity, so such runs never mix with the budget's). ``mixtures=None``
    keeps each baseline's own (``train-mixed``; the ``*_safe_mix`` baselines
    ``train-safe-mix``).
    """
    from residual_bench.protocol import leaderboard, submission

    version = benchmark.normalize_version(version)
    store = _open_store(store, version)
    root = data_dir("agents") / "baselines"
    manifests = []
    for rep in representations:
        folder = root / rep
        if not folder.is_dir():
            raise ValueError(f"unknown baseline {rep!r}; available: {sorted(p.name for p in root.iterdir())}")
        manifests.append(submission.adapt_manifest(submission.load_manifest(folder), budget, envs, mixtures,
                                         version=version))
    summary, plan = _run_manifests(manifests, budget, store, address, num_cpus, tasks, log,
                                   train_steps)
    out = leaderboard_dir(out)
    entries = os.path.join(out, "entries")
    for man, man_tasks, seeds in plan:
        try:
            _write_entry(store, man, man_tasks, seeds, entries, train_steps)
        except submission.SubmissionError as e:
            log(f"not writing an entry for {man.name}: {e}")
    if render:
        leaderboard.render_board(entries, out, curves_dir=_curves_dir(out))
    return summary


def evaluate(path, budget=None, address=None, store=None, num_cpus=None, tasks=None, log=print,
             train_steps=None):
    """Train (representation) or evaluate (agent) a submission folder; results go to the store.

    Returns ``(summary, manifest, eval_tasks, eval_seeds)``."""
    from residual_bench.protocol import submission

    man = submission.load_manifest(path)  # validates before any code runs
    store = _open_store(store, man.benchmark_version)
    if budget is not None and budget != man.budget:
        man = dataclasses.replace(man, budget=benchmark.protocol(man.benchmark_version).budget(budget).name)
    summary, plan = _run_manifests([man], man.budget, store, address, num_cpus, tasks, log, train_steps)
    _, man_tasks, seeds = plan[0]
    return summary, man, man_tasks, seeds


def submit(path, budget=None, address=None, store=None, out=None, num_cpus=None, log=print,
           tasks=None, train_steps=None):
    """Evaluate a submission and write its leaderboard entry (complete seeds only)."""
    from residual_bench.protocol import submission

    man = submission.load_manifest(path)
    store = _open_store(store, man.benchmark_version)
    summary, man, man_tasks, seeds = evaluate(path, budget, address, store, num_cpus, tasks=tasks,
                                              log=log, train_steps=train_steps)
    out = leaderboard_dir(out)
    return _write_entry(store, man, man_tasks, seeds, os.path.join(out, "entries"), train_steps)


def verify(entries=None, out=None, **kw):
    """Verify board entries from their shipped runs and policies (see
    :mod:`residual_bench.protocol.verify`); returns the reports."""
    from residual_bench.protocol import verify as verify_mod

    return verify_mod.verify_board(leaderboard_dir(out), entries, **kw)


def _curves_dir(out, curves=None):
    """The learning-curve folder the board shows: ``curves``, else
    ``<out>/curves/<default version>`` where it exists (else None)."""
    if curves is not None:
        return curves
    from residual_bench.protocol import curves as curves_mod

    path = curves_mod.default_out(benchmark.default_version(), out)
    return path if curves_mod.has_runs(path) else None


def board(out=None, *, curves=None, curve_checkpoints=None):
    """Render the board (``README.md``, ``index.html``, plots) from ``<out>/entries``
    and, first, the learning-curve runs of ``curves`` (default
    ``<out>/curves/<default version>``) at ``curve_checkpoints`` (default: the
    standard budget's steps, then each longer one where an env ranks two entries on
    its standard table's tasks), one group per (checkpoint, env)."""
    from residual_bench.protocol import leaderboard

    out = leaderboard_dir(out)
    return leaderboard.render_board(os.path.join(out, "entries"), out,
                                    curves_dir=_curves_dir(out, curves),
                                    curve_checkpoints=curve_checkpoints)
