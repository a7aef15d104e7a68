"""Per-entry statistics, recomputed from the results store.

:func:`aggregate` turns the paired evaluation episodes of one entry into the
numbers the leaderboard shows.  Nothing is cached: the aggregates are a pure
function of the store's episode rows, so anyone holding the store (or the same
episodes, see :meth:`ResultsStore.episodes_checksum`) recomputes them bit for
bit.

Definitions (see :mod:`residual_bench.protocol.stats` for the estimators):

* **run diff** -- for one training run and one task, the mean over that
  task's evaluation episodes of ``return_residual - return_expert``.
* **cell-group** -- one ``(env, task, representation, mixture)``; its runs are
  the training seeds.  Each group gets ``stats.summarize`` over its run diffs
  (n, mean, sd, se, 95 % t-interval).
* **normalized diff** -- ``stats.normalized_diff(run_diff, r_clean, r_task)``
  with ``r_clean`` the expert's mean return on ``<env>/clean`` and ``r_task``
  the expert's mean return on the task, both over the eval seeds present in the
  store for the entry (per eval seed the expert return is averaged over the
  runs that carry it -- it is deterministic, so this is the value -- then
  averaged over seeds).  The clean task's episodes carry ``return_expert``, so
  ``r_clean`` needs the clean task among the evaluated tasks.  **If it is
  not**, the loss ``r_clean - r_task`` is unknown and the normalized diff uses
  the floor rule only: the denominator is ``stats.loss_floor(r_task)``
  (``max(1, 5 % of |r_task|)``), i.e. the task is treated as if the
  perturbation had cost nothing; such groups are marked
  ``"normalization": "floor-only"``.  Tasks whose loss is at or below the
  floor (the clean task itself, mild perturbations) are kept: the floor bounds
  the ratio.
* **headline** -- ``stats.headline`` over the ``runs x columns`` matrix whose
  columns are the entry's cell-groups and whose rows are the training seeds
  present in *every* column (a seed missing from one group is dropped from the
  headline and listed in ``headline_dropped_seeds``); bootstrap seeded with 0.
  ``provisional`` is True with fewer than 5 runs.
* **per_env / per_regime** -- mean of the run diffs (and normalized diffs)
  over all (run, task) cells of that env / regime.  The regime comes from the
  task name: ``ramp-*`` -> ``"ramp"``, ``switch-*`` -> ``"switch"``, anything
  else (including ``clean``) -> ``"fixed"``.

Task ids are compared in canonical form (``hopper/clean`` and
``hopper/clean-v1`` are the same task for benchmark ``v1``, see
:func:`canonical_task`).  The result is plain JSON data: Python floats, ints,
strings, lists and dicts; ``nan`` becomes ``None``.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

import residual_bench.benchmark as benchmark
import residual_bench.registry as registry

from . import stats

__all__ = [
    "REGIMES",
    "canonical_task",
    "parse_task",
    "missing_pairs",
    "format_pairs",
    "regime_of",
    "env_sort_key",
    "task_sort_key",
    "aggregate",
    "headline_matrices",
    "group_summaries",
    "restrict_to_env",
    "jsonable",
]

#: Regimes in display order.
REGIMES = ("fixed", "ramp", "switch")

def parse_task(task: str, benchmark_version: str | int | None = None) -> tuple[str, str, str]:
    """``"hopper/ramp-delay[-v1]"`` -> ``("hopper", "ramp-delay", "v1")``.

    The task-id grammar is the registry's (:func:`registry.parse_id`); this
    only adds the default: a task without a version suffix takes
    ``benchmark_version`` (``"v1"``, ``1``), or the latest version when that
    is None (as the registry does).  Raises ``ValueError`` for a malformed id.
    """
    key, ver = registry.parse_id(task)
    env, name = key.split("/", 1)
    if key == task.strip() and benchmark_version is not None:  # no "-v<N>" given
        ver = str(benchmark_version).lstrip("v")
    return env, name, f"v{ver}"


def canonical_task(task: str, benchmark_version: str | int | None = None) -> str:
    """Canonical id ``<env>/<name>-v<N>`` (adds the version suffix if missing:
    ``benchmark_version``, default the latest version)."""
    env, name, ver = parse_task(task, benchmark_version)
    return f"{env}/{name}-{ver}"


def missing_pairs(eval_tasks, eval_seeds, episodes, benchmark_version) -> list[tuple]:
    """The requested ``(task, eval_seed)`` pairs (in request order) without an
    episode among ``episodes`` (dicts with ``task`` and ``eval_seed``; task ids
    compared in canonical form, malformed episode rows ignored).  The one
    completeness check used by the runner (per result) and by
    ``submission.check_complete`` (per stored run)."""
    have = set()
    for ep in episodes:
        if isinstance(ep, dict) and "task" in ep and "eval_seed" in ep:
            try:
                have.add((canonical_task(ep["task"], benchmark_version), ep["eval_seed"]))
            except (ValueError, AttributeError):
                pass  # not a task id: the store rejects it with a precise message
    return [(t, s) for t in eval_tasks for s in eval_seeds
            if (canonical_task(t, benchmark_version), s) not in have]


def format_pairs(pairs, limit: int = 10) -> str:
    """``"hopper/delay-v1@10001, ... (+N more)"`` for messages."""
    shown = ", ".join(f"{t}@{s}" for t, s in pairs[:limit])
    return shown + (f" (+{len(pairs) - limit} more)" if len(pairs) > limit else "")


def regime_of(task: str) -> str:
    """``"ramp"`` / ``"switch"`` from the task name prefix, else ``"fixed"``."""
    _, name, _ = parse_task(task)
    if name.startswith("ramp-"):
        return "ramp"
    if name.startswith("switch-"):
        return "switch"
    return "fixed"


def env_sort_key(env: str):
    """Display order: the envs in the order of the default version's protocol
    data (``benchmark.protocol().envs``), then any other env by name."""
    order = benchmark.protocol().envs
    return (order.index(env), "") if env in order else (len(order), env)


def task_sort_key(task: str):
    """Env (canonical order), regime, then name."""
    env, name, ver = parse_task(task)
    return env_sort_key(env), REGIMES.index(regime_of(task)), name != "clean", name, ver


def jsonable(x):
    """Recursively convert numpy scalars/arrays to Python; nan/inf -> None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [jsonable(v) for v in x.tolist()]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        f = float(x)
        return f if math.isfinite(f) else None
    return x


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def headline_matrices(groups):
    """The headline's cells of an aggregate's ``groups`` (in their order):
    ``(keys, scores, diffs, dropped)`` with ``keys`` the columns'
    ``(env, task, representation, mixture)``, ``scores`` / ``diffs`` the
    runs x columns matrices of normalized and raw run diffs over the training
    seeds present in every column (ascending), ``dropped`` the other seeds.
    ``scores`` and ``diffs`` are None when no seed is in every column."""
    keys = [(g["env"], g["task"], g["representation"], g["mixture"]) for g in groups]
    cols = [(dict(zip(g["seeds"], g["run_normalized"])), dict(zip(g["seeds"], g["run_diffs"])))
            for g in groups]
    if not cols:
        return keys, None, None, []
    common = sorted(set.intersection(*(set(c[0]) for c in cols)))
    dropped = [s for s in sorted(set().union(*(c[0] for c in cols))) if s not in common]
    if not common:
        return keys, None, None, dropped
    scores = np.array([[c[0][s] for c in cols] for s in common], dtype=float)
    diffs = np.array([[c[1][s] for c in cols] for s in common], dtype=float)
    return keys, scores, diffs, dropped


def aggregate(store, entry: str, *, run_ids=None, budget: str | None = None,
              n_boot: int = 2000, seed: int = 0) -> dict:
    """Statistics of ``entry`` recomputed from ``store`` (see the module doc).

    Returns a JSON-serialisable dict::

        {"entry", "n_runs", "n_episodes", "envs", "tasks", "representations",
         "mixtures", "budgets", "benchmark_versions", "eval_seeds", "train_seeds",
         "expert": {env: {"r_clean", "r_task": {task: r}}},
         "groups": [{"env", "task", "regime", "representation", "mixture",
                     "n", "mean", "sd", "se", "ci95_low", "ci95_high",
                     "mean_normalized", "r_clean", "r_task", "floor",
                     "normalization", "seeds", "run_diffs",
                     "run_normalized"}, ...],
         "headline": {"iqm", "ci_low", "ci_high", "harm_rate", "n_runs",
                      "n_tasks", "provisional"} | None,
         "headline_dropped_seeds": [...],
         "per_env": {env: {"n_cells", "mean_diff", "mean_normalized"}},
         "per_regime": {regime: {...same...}}}

    ``run_ids`` restricts the entry to those runs: the runs of the current
    request (``submission.check_complete`` returns them), so that runs in the
    store made under other inputs (another train_steps, SAC config, expert,
    ...; see ``store.RUN_ID_FIELDS``) never enter it.  None means every run of
    ``entry``.
    An entry without episodes gives empty groups and ``headline = None``.
    An entry's runs must share one budget and one benchmark version (else the
    same seed would count twice in a cell-group): ``budget`` selects one, and
    a mix raises ``ValueError``.
    """
    episodes = store.episodes(run_ids=None if run_ids is None else list(run_ids),
                              entry=entry)
    if budget is not None:
        episodes = [ep for ep in episodes if ep["budget"] == str(budget)]
    for field in ("budget", "benchmark_version"):
        values = sorted({ep[field] for ep in episodes})
        if len(values) > 1:
            hint = " (pass budget=...)" if field == "budget" else ""
            raise ValueError(f"entry {entry!r} mixes {field}s {values}; aggregate one "
                             f"{field} per entry{hint}")
    runs = {}
    for ep in episodes:
        runs.setdefault(ep["run_id"], ep)
    n_runs = len(runs)

    # Per (canonical task, eval seed): the expert return (averaged over runs).
    expert_by_seed = defaultdict(list)
    # Per (run, task): the episode diffs.
    run_task_diffs = defaultdict(list)
    group_of_run = {}
    for ep in episodes:
        task = canonical_task(ep["task"], ep["benchmark_version"])
        expert_by_seed[(task, ep["eval_seed"])].append(ep["return_expert"])
        run_task_diffs[(ep["run_id"], task)].append(ep["diff"])
        group_of_run[ep["run_id"]] = (ep["env"], ep["representation"], ep["mixture"],
                                      ep["seed"])

    expert_task = defaultdict(list)  # task -> per-seed means
    for (task, _), vals in sorted(expert_by_seed.items()):
        expert_task[task].append(_mean(vals))
    r_expert = {task: _mean(v) for task, v in expert_task.items()}

    # The clean return per env (None if the clean task was not evaluated).
    envs_of_tasks = {}
    for task in r_expert:
        env, name, ver = parse_task(task)
        envs_of_tasks[task] = env
    r_clean = {}
    for task, r in r_expert.items():
        env, name, _ = parse_task(task)
        if name == "clean":
            r_clean[env] = r

    # Cell-groups.
    groups = defaultdict(list)  # (env, task, repr, mixture) -> [(seed, run diff)]
    for (rid, task), diffs in run_task_diffs.items():
        env, rep, mix, tseed = group_of_run[rid]
        groups[(env, task, rep, mix)].append((tseed, _mean(diffs)))

    def group_key(k):
        env, task, rep, mix = k
        return task_sort_key(task), env, rep, mix

    out_groups = []
    for key in sorted(groups, key=group_key):
        env, task, rep, mix = key
        rows = sorted(groups[key])
        seeds = [s for s, _ in rows]
        diffs = np.array([d for _, d in rows], dtype=float)
        r_task = r_expert[task]
        task_env = envs_of_tasks[task]
        if task_env in r_clean:
            rc, normalization = r_clean[task_env], "clean"
        else:
            rc, normalization = r_task, "floor-only"
        floor = stats.loss_floor(rc)
        normed = np.asarray(stats.normalized_diff(diffs, rc, r_task), dtype=float)
        summ = stats.summarize(diffs)
        regime = regime_of(task)
        out_groups.append(dict(
            env=env, task=task, regime=regime, representation=rep, mixture=mix,
            **summ.to_dict(),
            mean_normalized=_mean(normed),
            r_clean=r_clean.get(task_env), r_task=r_task, floor=floor,
            normalization=normalization, seeds=seeds,
            run_diffs=diffs.tolist(), run_normalized=normed.tolist()))

    summary = group_summaries(out_groups, n_boot=n_boot, seed=seed)

    expert = {}
    for task, r in sorted(r_expert.items(), key=lambda kv: task_sort_key(kv[0])):
        env = envs_of_tasks[task]
        expert.setdefault(env, {"r_clean": r_clean.get(env), "r_task": {}})
        expert[env]["r_task"][task] = r

    result = {
        "entry": entry,
        "n_runs": n_runs,
        "n_episodes": len(episodes),
        "envs": sorted({g[0] for g in groups}, key=env_sort_key),
        "tasks": sorted(r_expert, key=task_sort_key),
        "representations": sorted({g[2] for g in groups}),
        "mixtures": sorted({g[3] for g in groups}),
        "budgets": sorted({ep["budget"] for ep in runs.values()}),
        "benchmark_versions": sorted({ep["benchmark_version"] for ep in runs.values()}),
        "eval_seeds": sorted({ep["eval_seed"] for ep in episodes}),
        "train_seeds": sorted({ep["seed"] for ep in runs.values()}),
        "expert": expert,
        "groups": out_groups,
        **summary,
    }
    return jsonable(result)


def group_summaries(groups, *, n_boot: int = 2000, seed: int = 0) -> dict:
    """``{"headline", "headline_dropped_seeds", "per_env", "per_regime"}`` of an
    aggregate's cell-groups (see :func:`aggregate`): the headline over the training
    seeds present in every group (None without one), the mean diff and normalized
    diff over the (run, task) cells of each env and regime."""
    head = None
    _, scores, raw, dropped = headline_matrices(groups)
    if scores is not None:
        head = stats.headline(scores, raw, n_boot=n_boot, seed=seed).to_dict()
    cells_by_env = defaultdict(lambda: ([], []))
    cells_by_regime = defaultdict(lambda: ([], []))
    for g in groups:
        for d, z in zip(g["run_diffs"], g["run_normalized"]):
            for cells in (cells_by_env[g["env"]], cells_by_regime[g["regime"]]):
                cells[0].append(d)
                cells[1].append(z)

    def summary(cells):
        d, z = cells
        return {"n_cells": len(d), "mean_diff": _mean(d), "mean_normalized": _mean(z)}

    return {"headline": head, "headline_dropped_seeds": dropped,
            "per_env": {env: summary(cells_by_env[env]) for env in sorted(cells_by_env, key=env_sort_key)},
            "per_regime": {reg: summary(cells_by_regime[reg]) for reg in REGIMES if reg in cells_by_regime}}


def restrict_to_env(agg: dict, env: str, *, n_boot: int = 2000, seed: int = 0) -> dict:
    """An :func:`aggregate` result restricted to the cell-groups of ``env``: its
    groups, tasks, expert returns and training seeds there, ``n_runs`` the runs
    with a cell there (one per representation, mixture and seed), ``n_episodes``
    the entry's episodes in proportion to its (run, task) cells there (exact for a
    complete entry: every run has the same episodes per task), and the headline and
    per-env / per-regime means recomputed over them (:func:`group_summaries`; the
    same numbers as an entry of that env alone)."""
    groups = [g for g in agg["groups"] if g["env"] == env]
    if not groups:
        raise ValueError(f"no cell of env {env!r} in the aggregate; its envs: {agg.get('envs')}")
    cells = lambda gs: sum(len(g["seeds"]) for g in gs)  # noqa: E731
    runs = {(g["representation"], g["mixture"], s) for g in groups for s in g["seeds"]}
    tasks = {g["task"] for g in groups}
    return jsonable({
        **agg, "n_runs": len(runs), "n_episodes": round(agg["n_episodes"] * cells(groups) / cells(agg["groups"])),
        "envs": [env], "tasks": [t for t in agg["tasks"] if t in tasks],
        "representations": sorted({g["representation"] for g in groups}),
        "mixtures": sorted({g["mixture"] for g in groups}),
        "train_seeds": sorted({s for g in groups for s in g["seeds"]}),
        "expert": {k: v for k, v in agg.get("expert", {}).items() if k == env},
        "groups": groups, **group_summaries(groups, n_boot=n_boot, seed=seed)})
