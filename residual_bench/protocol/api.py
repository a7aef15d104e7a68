"""The whole protocol from the driver's side: baselines, evaluate, submit, board.

``run_baselines(budget="smoke", ...)`` trains and evaluates the built-in
baseline submissions (``agents/baselines/*``) through :func:`runner.run_many`,
writes their leaderboard entries and renders the board. ``evaluate(path)``
does the same for a third-party submission folder; ``submit(path)`` evaluates
and then writes its entry (refusing it unless every declared seed is complete).

The driver alone writes the results store: it computes the expert's paired
returns once per (task, eval seed, benchmark version, expert sha256), caches
them in the store, and hands them to the workers.
"""

from __future__ import annotations

import dataclasses
import os
import time

from residual_bench._resources import data_dir
from residual_bench.protocol import core
from residual_bench.protocol.store import ResultsStore

DEFAULT_STORE = "results.sqlite"
BASELINE_DEFAULT = ("raw", "phase_action_moments_actmap", "phase_action_rg2d_full", "oracle")


def _open_store(store):
    from residual_bench.registry import tables_fingerprint

    s = store if isinstance(store, ResultsStore) else ResultsStore(store or DEFAULT_STORE)
    s.bind_tables("v1", tables_fingerprint(1))
    return s


def leaderboard_dir(out=None):
    return out if out is not None else os.path.join(os.getcwd(), "leaderboard")


def ensure_expert_returns(store, tasks_by_env, eval_seeds, version="v1", log=print):
    """Compute (once) and cache R(pi0) for every task x seed; return {task|seed: R}."""
    out, todo = {}, []
    for env, tasks in tasks_by_env.items():
        sha = core.expert_sha256(env)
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


def _adapt_manifest(manifest, budget, envs=None, mixtures=None, seeds=None):
    """The manifest restricted to a budget's seeds and the requested envs/mixtures."""
    b = core.get_budget(budget)
    seeds = tuple(seeds) if seeds is not None else b.train_seeds
    missing = [s for s in seeds if s not in manifest.train_seeds]
    if missing:
        raise ValueError(f"{manifest.name}: seeds {missing} are not declared in its manifest "
                         f"(declared: {list(manifest.train_seeds)})")
    changes = {"budget": budget, "train_seeds": seeds}
    if envs is not None:
        changes["envs"] = tuple(envs)
    if mixtures is not None and manifest.kind == "representation":
        changes["mixtures"] = tuple(mixtures)
    return dataclasses.replace(manifest, **changes)


def _run_manifests(manifests, budget, store, address=None, num_cpus=None, tasks=None, log=print,
                   extra=None):
    from residual_bench.protocol import runner, submission

    b = core.get_budget(budget)
    specs, plan = [], []
    tasks_by_env = {}
    for man in manifests:
        for env in man.envs:
            tasks_by_env.setdefault(env, [t for t in core.eval_tasks(env, b) if tasks is None or t in tasks
                                          or t.rsplit("-v", 1)[0] in tasks])
    expert_rets = ensure_expert_returns(store, tasks_by_env, b.eval_seeds, log=log)
    for man in manifests:
        man_tasks = [t for env in man.envs for t in tasks_by_env[env]]
        s = submission.run_specs(man, man_tasks, list(b.eval_seeds), entry=man.name, folder=man.folder)
        for spec in s:
            spec["expert_returns"] = {k: v for k, v in expert_rets.items() if k.split("|")[0] in spec["eval_tasks"]}
            if man.folder is not None and spec.get("submission_dir") is None:
                spec["submission_dir"] = str(man.folder)
            spec.update(extra or {})
        specs += s
        plan.append((man, man_tasks))
    summary = runner.run_many(specs, core.execute_run, store, address=address, num_cpus=num_cpus, log=log)
    return summary, plan, list(b.eval_seeds)


def run_baselines(budget="smoke", envs=("hopper",), representations=BASELINE_DEFAULT,
                  mixtures=("train-mixed",), address=None, store=None, out=None, num_cpus=None,
                  tasks=None, render=True, log=print, train_steps=None):
    """Train + evaluate the built-in baselines; write their entries and the board.

    Returns the runner's summary. ``representations`` are names of folders in
    ``agents/baselines``; ``tasks`` optionally restricts the evaluation tasks.
    """
    from residual_bench.protocol import leaderboard, submission

    store = _open_store(store)
    root = data_dir("agents") / "baselines"
    manifests = []
    for rep in representations:
        folder = root / rep
        if not folder.is_dir():
            raise ValueError(f"unknown baseline {rep!r}; available: {sorted(p.name for p in root.iterdir())}")
        manifests.append(_adapt_manifest(submission.load_manifest(folder), budget, envs, mixtures))
    extra = {"train_steps": train_steps} if train_steps else None
    summary, plan, seeds = _run_manifests(manifests, budget, store, address, num_cpus, tasks, log, extra)
    out = leaderboard_dir(out)
    entries = os.path.join(out, "entries")
    for man, man_tasks in plan:
        try:
            submission.check_complete(man, store, man.name, man_tasks, seeds)
        except submission.SubmissionError as e:
            log(f"not writing an entry for {man.name}: {e}")
            continue
        leaderboard.write_entry(store, man, man.name, entries, eval_tasks=man_tasks, eval_seeds=seeds)
    if render:
        leaderboard.render_board(entries, out)
    return summary


def evaluate(path, budget=None, address=None, store=None, num_cpus=None, tasks=None, log=print):
    """Train (representation) or evaluate (agent) a submission folder; results go to the store."""
    from residual_bench.protocol import submission

    store = _open_store(store)
    man = submission.load_manifest(path)  # validates before any code runs
    if budget is not None and budget != man.budget:
        man = dataclasses.replace(man, budget=budget)
    summary, plan, seeds = _run_manifests([man], man.budget, store, address, num_cpus, tasks, log)
    return summary, man, plan[0][1], seeds


def submit(path, budget=None, address=None, store=None, out=None, num_cpus=None, log=print):
    """Evaluate a submission and write its leaderboard entry (complete seeds only)."""
    from residual_bench.protocol import leaderboard, submission

    store = _open_store(store)
    summary, man, man_tasks, seeds = evaluate(path, budget, address, store, num_cpus, log=log)
    submission.check_complete(man, store, man.name, man_tasks, seeds)
    out = leaderboard_dir(out)
    return leaderboard.write_entry(store, man, man.name, os.path.join(out, "entries"),
                                   eval_tasks=man_tasks, eval_seeds=seeds)


def board(out=None):
    from residual_bench.protocol import leaderboard

    out = leaderboard_dir(out)
    return leaderboard.render_board(os.path.join(out, "entries"), out)
