"""What a trained residual does on held-out episodes, beside what it earns.

A curve run stores paired returns; it does not say *how* a residual wins or
loses them. :func:`inspect_run` re-runs a run's shipped checkpoint policy (as
``curve_evals`` and ``verify`` do, the run's own feature kernel included) on the
board's paired episodes and reports for each, beside the two returns, whether
the episode ended in a fall (a terminal step, ``discount == 0``) and the
residual's actions: the mean of ``|delta|`` and the fraction of action
components at the tanh bound (``|delta| >= SATURATED``). A residual that learned
to leave a good expert alone has ``|delta|`` near 0 on ``clean``; the applied
correction is ``alpha * delta`` before the clip to [-1, 1].

``residual-bench inspect ENV/REPRESENTATION --seed S [--checkpoint N] [--tasks
clean,nonlinear] [--episodes 2]`` prints it.
"""

from __future__ import annotations

import numpy as np

import residual_bench.benchmark as benchmark
from residual_bench.agents.loop import evaluate_episode
from residual_bench.protocol import core, curves

#: a residual action component at or beyond this magnitude counts as saturated
SATURATED = 0.95


class _Recording:
    """Wraps an actor; keeps every action it selects."""

    def __init__(self, actor):
        self._actor, self.actions = actor, []

    def select_action(self, observation):
        a = self._actor.select_action(observation)
        self.actions.append(np.asarray(a, dtype=np.float64))
        return a

    def observe_first(self, timestep):
        self._actor.observe_first(timestep)

    def observe(self, action, next_timestep):
        self._actor.observe(action, next_timestep)

    def update(self, wait=False):
        pass


def _episode(env, actor):
    """(return, length, fell) of one evaluation episode of ``actor`` on ``env``."""
    r = evaluate_episode(env, actor)
    return r["episode_return"], r["episode_length"], r["terminated"]


def find_run(out, env, representation, seed, mixture=None):
    """``(run_key, status)`` of the live curve run of (env, representation, seed[,
    mixture]) under ``out``; a ``ValueError`` naming what is there otherwise."""
    statuses = curves.live_statuses(out) if curves.has_runs(out) else {}
    if not statuses:
        raise ValueError(f"no curve runs under {out}")
    here = {k: st for k, st in statuses.items() if st["spec"]["env"] == env
            and st["spec"]["representation"] == representation}
    if not here:
        have = sorted({st["spec"]["representation"] for st in statuses.values() if st["spec"]["env"] == env})
        raise ValueError(f"no curve run of {env}/{representation} under {out}; "
                         f"{env} has: {', '.join(have) if have else 'none'}")
    match = {k: st for k, st in here.items() if int(st["spec"]["seed"]) == int(seed)
             and (mixture is None or st["spec"]["mixture"] == mixture)}
    if not match:
        seeds = sorted({(int(st["spec"]["seed"]), st["spec"]["mixture"]) for st in here.values()})
        raise ValueError(f"no curve run of {env}/{representation} with seed {seed}"
                         f"{'' if mixture is None else ' on ' + mixture}; there are (seed, mixture): {seeds}")
    if len(match) > 1:
        mixes = sorted(st["spec"]["mixture"] for st in match.values())
        raise ValueError(f"{env}/{representation} seed {seed} was trained on several mixtures {mixes}: "
                         f"name one with mixture=")
    ((key, status),) = match.items()
    return key, status


def _task_ids(spec, tasks):
    """The run's tasks (default its own evaluation tasks); short names such as
    ``clean`` or ``ramp-delay`` mean ``<env>/<name>-<version>``."""
    env, version = spec["env"], spec["benchmark_version"]
    known = curves.env_tasks(version, env, list(benchmark.protocol(version).eval_suites))
    if tasks is None:
        return list(spec["eval_tasks"])
    out = []
    for t in tasks:
        tid = t if "/" in t else f"{env}/{t}-{version}"
        if tid not in known:
            short = [k.split("/", 1)[1].rsplit("-", 1)[0] for k in known]
            raise ValueError(f"task {t!r} is not one of {env}'s evaluation tasks in {version}: {short}")
        out.append(tid)
    return out


def inspect_run(out, env, representation, seed, *, checkpoint=None, tasks=None, episodes=2, mixture=None):
    """Re-run the shipped policy of a curve run at ``checkpoint`` (default its
    last) on ``episodes`` paired episodes of each task (the evaluation seeds the
    run itself used first). Returns ``{"run_key", "checkpoint", "alpha",
    "episodes": [...], "tasks": [...]}``: per episode the returns, lengths and
    falls of residual and expert and the residual's ``mean_abs_delta`` and
    ``saturated`` fraction; per task their means."""
    from residual_bench.protocol import verify as V

    if not isinstance(episodes, (int, np.integer)) or isinstance(episodes, bool) or episodes < 1:
        raise ValueError(f"episodes = {episodes!r}: must be a positive int")
    key, status = find_run(out, env, representation, seed, mixture)
    spec = status["spec"]
    done = [int(c) for c in status["checkpoints_done"]]
    if not done:
        raise ValueError(f"curve run {key} ({env}/{representation} seed {seed}) has no checkpoint yet")
    cp = done[-1] if checkpoint is None else int(checkpoint)
    if cp not in done:
        raise ValueError(f"curve run {key} ({env}/{representation} seed {seed}) has no policy at {checkpoint}; "
                         f"its checkpoints: {done}")
    task_ids = _task_ids(spec, tasks)
    base = int(spec["eval_seeds"][0])
    seeds = [base + i for i in range(int(episodes))]
    row, rspec, factory = curves.run_row(key, spec)
    policy = curves.shipped_policy(out, key, status, cp)
    alpha = row["identity"]["alpha"]
    actor, rows = None, []
    for task in task_ids:
        for s in seeds:
            if actor is None:
                actor = V.residual_actor(row, policy, rspec, factory, task, s)
            rec = _Recording(actor)
            r_res, n_res, f_res = _episode(core.make_rep_env(core.residual_env(task, s, alpha=alpha), rspec,
                                                             factory), rec)
            expert_env = core.residual_env(task, s)
            r_exp, n_exp, f_exp = _episode(expert_env, core.ZeroResidual(expert_env.m))
            d = np.abs(np.stack(rec.actions)) if rec.actions else np.zeros((0, 1))
            rows.append({"task": task, "eval_seed": s, "return_residual": r_res, "return_expert": r_exp,
                         "diff": r_res - r_exp, "length_residual": n_res, "length_expert": n_exp,
                         "fell_residual": f_res, "fell_expert": f_exp,
                         "mean_abs_delta": float(d.mean()) if d.size else 0.0,
                         "saturated": float((d >= SATURATED).mean()) if d.size else 0.0})
    per_task = []
    for task in task_ids:
        eps = [r for r in rows if r["task"] == task]
        per_task.append({"task": task, "episodes": len(eps),
                         **{k: float(np.mean([r[k] for r in eps])) for k in
                            ("return_residual", "return_expert", "diff", "mean_abs_delta", "saturated")},
                         "falls_residual": sum(r["fell_residual"] for r in eps),
                         "falls_expert": sum(r["fell_expert"] for r in eps)})
    return {"run_key": key, "checkpoint": cp, "alpha": float(alpha), "episodes": rows, "tasks": per_task}


def format_report(result, label):
    """The per-task table :func:`inspect_run`'s result prints as (markdown)."""
    lines = [f"{label} @ {result['checkpoint']} (run {result['run_key']}, alpha = {result['alpha']}; "
             f"saturated: |delta| >= {SATURATED})", "",
             "| task | episodes | residual | expert | diff | falls (residual / expert) | mean abs delta | saturated |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for t in result["tasks"]:
        lines.append(f"| {t['task']} | {t['episodes']} | {t['return_residual']:.0f} | {t['return_expert']:.0f} | "
                     f"{t['diff']:+.0f} | {t['falls_residual']} / {t['falls_expert']} | "
                     f"{t['mean_abs_delta']:.2f} | {t['saturated']:.0%} |")
    return "\n".join(lines)
