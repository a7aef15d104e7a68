"""The board's learning-curve groups: the curve runs at one checkpoint, ranked per env.

The benchmark's long training runs are its learning curves
(:mod:`residual_bench.protocol.curves`): each built-in baseline trained with the
version's own recipe (the ``standard`` budget's replay and evaluation seeds) on a
mixture, its policy shipped at every checkpoint, its paired episodes stored -- on
the fixed suite while it trained, on the ramp and switch suites afterwards
(:mod:`residual_bench.protocol.curve_evals`). At checkpoint ``C`` a curve run *is*
a training run of ``C`` steps (it stops at the first episode boundary at or after
``C``, as a run of ``C`` steps does), so the board reads rows from them:

* **runs**: the curve folder's runs that count (``curves.live_runs``: one per
  training lineage) of the version's own recipe -- no ``--hyperparameters``
  (those are recipe probes, ``leaderboard/curves/RECIPE.md``) -- that reached ``C``;
* **entries**: one per (env, baseline, mixture), named by the baseline (its
  ``entry``), with `` (<mixture>)`` appended when it was trained on a mixture
  its manifest does not name (``curves --mixture``); its runs' episodes at ``C`` -- every task a run has there --
  go into an in-memory results store, and the entry's statistics are
  :func:`residual_bench.protocol.aggregate.aggregate` over them, the same
  numbers as every other board entry (headline over the training seeds present
  in every task: a seed without the ramp and switch episodes at ``C`` is dropped
  from the headline and shown in the per-env and per-regime means only);
* **groups**: one per (version, env), budget ``curve-<C>`` (:func:`curve_budget`),
  ranked by :func:`ranking.board_groups`' rules (at least 3 seeds in every cell,
  privileged runs -- measured, the run file's ``privileged_used`` -- shown apart);
* **missing**: the built-in baselines with no run at ``C`` on the env, named under
  the group, so the board says what is still to train.
* **tasks missing**: the env's table at ``C`` is the tasks of the standard budget's
  suites that some entry's headline has there; an entry whose headline lacks some of
  them (its runs not yet evaluated on the ramp and switch suites, ``curves-eval``)
  carries them as ``tasks_missing`` and is listed, not ranked
  (``ranking``'s ``few_tasks``): ranks compare headlines over the same cells.
* **submitted entries**: board entries whose budget trains ``C`` steps (``standard``
  at 100k) join the groups at ``C``, one row per env (:func:`submitted_entries`).
* **checkpoints**: by default the standard budget's (100k on v2), then every larger
  checkpoint of the runs at which an env *ranks* at least :data:`MIN_LONGER_RANKED`
  entries on the tasks of its standard table (its ranked rows' headline cells) --
  a longer budget, shown where it can compare (e.g. walker2d at 200k, where its
  residuals start to gain; only on the fixed suite it could not); groups in that
  order (the standard budget's first, then by training steps).
* **date**: the latest day any of an entry's runs recorded episodes at ``C`` (the
  run file's ``dates``, a later evaluation's ``date``: ``curves.result_dates``); "—"
  for runs made before runs recorded dates.

Verification is the curves': ``residual-bench curves --verify N`` re-runs ``N``
paired episodes per checkpoint of every run from its shipped policy.
"""

from __future__ import annotations

from residual_bench import benchmark
from residual_bench._resources import data_dir

from ..aggregate import aggregate, env_sort_key, restrict_to_env
from ..store import ResultsStore
from .ranking import BoardGroup, board_groups, headline_cells

__all__ = ["CURVE_BUDGET_PREFIX", "MIN_LONGER_RANKED", "curve_budget", "default_checkpoints", "curve_entries",
           "curve_groups", "joins_curve_board", "submitted_entries"]

CURVE_BUDGET_PREFIX = "curve-"
#: a checkpoint beyond the standard budget's is on the default board for an env
#: where at least this many entries rank there on the tasks of its standard table
MIN_LONGER_RANKED = 2


def curve_budget(checkpoint: int) -> str:
    """The budget label of the curve runs at ``checkpoint`` training steps: ``curve-100000``."""
    return f"{CURVE_BUDGET_PREFIX}{int(checkpoint)}"


def default_checkpoints(version=None) -> tuple[int, ...]:
    """The checkpoints the board shows by default: the ``standard`` budget's training steps."""
    return (int(benchmark.protocol(version).budget("standard").train_steps),)


def _checkpoint(value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"a curve checkpoint must be a positive int (training steps), got {value!r}")
    return value


def _declared(entry: str) -> tuple[tuple[str, ...], bool]:
    """``(mixtures, privileged)`` that built-in baseline ``entry``'s manifest declares."""
    from ..submission import load_manifest

    folder = data_dir("agents") / "baselines" / entry
    if not (folder / "submission.toml").is_file():
        return (), False
    man = load_manifest(folder)
    return tuple(man.mixtures), bool(man.privileged)


def _entry_name(spec, own_mixtures):
    """The baseline's name, with `` (<mixture>)`` when it was trained on a mixture its
    manifest does not name (``--mixture``)."""
    name = spec["entry"]
    return name if spec["mixture"] in own_mixtures else f"{name} ({spec['mixture']})"


def _live_runs(curves_dir):
    from .. import curves      # the training side, imported only when curves are read

    return curves.live_runs(curves_dir)


def curve_entries(curves_dir, checkpoint: int, *, version=None, link=None) -> list[dict]:
    """Entry dicts (the fields :func:`ranking.entry_row` reads) of the curve runs under
    ``curves_dir`` at ``checkpoint``, one per (env, baseline, mixture), sorted by env
    then name (see the module doc). ``link`` is what an entry's name links to. A run
    is privileged when its file says it was handed privileged information
    (``privileged_used``) or, where the file does not say, when its manifest declares it."""
    return _entries(curves_dir, _live_runs(curves_dir), _checkpoint(checkpoint),
                    benchmark.normalize_version(version), link, {})


def _entries(curves_dir, live, checkpoint, version, link, declared):
    """:func:`curve_entries` over ``live`` (``curves.live_runs``' runs of ``curves_dir``,
    read once by the caller); ``declared`` caches :func:`_declared` per baseline across
    calls. An entry's date is the latest its runs recorded episodes at ``checkpoint``
    (``curves.result_dates``), "—" where none of them recorded one."""
    from ..curves import result_dates

    budget = curve_budget(checkpoint)
    by_entry: dict = {}
    for status, rows in live:
        spec = status["spec"]
        if spec["benchmark_version"] != version or spec.get("hyperparameters"):
            continue
        eps = [r for r in rows if int(r["checkpoint"]) == checkpoint]
        if not eps:
            continue
        if spec["entry"] not in declared:
            declared[spec["entry"]] = _declared(spec["entry"])
        key = (spec["env"], _entry_name(spec, declared[spec["entry"]][0]))
        by_entry.setdefault(key, []).append((status, spec, spec.get("run_key") or eps[0]["run_key"], eps))
    dates = {}
    out = []
    for (env, name), runs in sorted(by_entry.items(), key=lambda kv: (env_sort_key(kv[0][0]), kv[0][1])):
        privileged_runs = []
        with ResultsStore(":memory:") as store:
            for status, spec, run_key, eps in runs:
                used = status.get("privileged_used")
                if used is None:
                    used = declared[spec["entry"]][1]
                store.record_run(
                    {"entry": name, "env": env, "mixture": spec["mixture"],
                     "representation": spec["representation"], "seed": int(spec["seed"]),
                     "budget": budget, "benchmark_version": version,
                     "code_version": status.get("code_version"),
                     "identity": {"curve_run": run_key, "checkpoint": checkpoint},
                     "privileged_used": bool(used)},
                    [{"task": e["task"], "eval_seed": int(e["eval_seed"]),
                      "return_residual": float(e["return_residual"]),
                      "return_expert": float(e["return_expert"])} for e in eps])
                if used:
                    privileged_runs.append(run_key)
                if (day := result_dates(curves_dir, run_key, status).get(checkpoint)) is not None:
                    dates[(env, name)] = max(dates.get((env, name), day), day)
            agg = aggregate(store, name)
        out.append({
            "schema_version": 2, "entry": name, "benchmark_version": version,
            "date": dates.get((env, name), "—"),
            "manifest": {"name": name, "kind": "representation", "budget": budget,
                         "benchmark_version": version, "train_seeds": agg["train_seeds"],
                         "privileged": False},
            "aggregates": agg, "n_episodes": agg["n_episodes"],
            "run_ids": sorted(run_key for _, _, run_key, _ in runs),   # the curve runs' keys
            "privileged": bool(privileged_runs), "privileged_runs": sorted(privileged_runs),
            "env": env, "baseline": runs[0][1]["entry"], "link": link,
        })
    return out


def joins_curve_board(data: dict, checkpoint: int, version: str) -> bool:
    """Whether board entry ``data`` (``leaderboard/entries``) is ranked in the curve
    tables at ``checkpoint``: an entry of ``version`` whose budget trains exactly
    ``checkpoint`` steps (``standard``'s 100k) -- the same training steps, recipe
    defaults, evaluation seeds and tasks as the curve runs there."""
    budgets = benchmark.protocol(version).budgets
    b = budgets.get(data["manifest"]["budget"])
    return (data["benchmark_version"] == version and b is not None
            and int(b.train_steps) == int(checkpoint))


def submitted_entries(entries, checkpoint: int, version: str) -> list[dict]:
    """The board entries among ``entries`` that join the curve tables at ``checkpoint``
    (:func:`joins_curve_board`), one per (entry, env) it has cells on: its
    aggregates restricted to that env (``aggregate.restrict_to_env``: the headline
    recomputed over that env's cells), budget ``curve-<checkpoint>``, ``env`` set,
    ``baseline`` None (not a built-in curve run), ``submitted`` True; everything
    else -- name, kind, run ids, privilege, date, link to its file -- its own."""
    out = []
    for data in entries:
        if not joins_curve_board(data, checkpoint, version):
            continue
        agg = data["aggregates"]
        for env in sorted({g["env"] for g in agg["groups"]}, key=env_sort_key):
            sub = restrict_to_env(agg, env)
            out.append(dict(data, aggregates=sub, n_episodes=sub["n_episodes"], env=env, baseline=None,
                            submitted=True,
                            manifest=dict(data["manifest"], budget=curve_budget(checkpoint))))
    return out


def _ranked_cells(g: BoardGroup) -> list[frozenset]:
    return [headline_cells(g.entries[r["name"]]) for r in g.sections["ranked"]]


def curve_groups(curves_dir, checkpoints=None, *, version=None, link=None, entries=()) -> list[BoardGroup]:
    """One :class:`BoardGroup` per (checkpoint, env) with curve runs there, the
    standard budget's checkpoint first, then by training steps, envs in the
    benchmark's order; each names the built-in baselines still missing on its env
    (``missing``). ``checkpoints`` None: the standard budget's, and the larger ones
    where an env ranks at least :data:`MIN_LONGER_RANKED` entries on the tasks of its
    standard table (only those envs' groups; see the module doc). No runs: ``[]``.

    ``entries`` (board entries, e.g. ``leaderboard/entries``): those whose budget
    trains a checkpoint's steps join that checkpoint's groups, one row per env
    (:func:`submitted_entries`), ranked beside the built-in baselines by the same
    rules; one named like a curve entry of its env gets `` (entry)`` appended."""
    version = benchmark.normalize_version(version)
    from ..curves import builtin_baselines, env_tasks, has_runs

    if not has_runs(curves_dir):
        return []
    standard = default_checkpoints(version)
    suites = benchmark.protocol(version).budget("standard").suites
    baselines = builtin_baselines()
    live, declared = _live_runs(curves_dir), {}

    def at(cp):
        found = _entries(curves_dir, live, cp, version, link, declared)
        names = {(e["env"], e["entry"]) for e in found}
        for e in submitted_entries(entries, cp, version):
            if (e["env"], e["manifest"]["name"]) in names:
                e = dict(e, file=e["manifest"]["name"],
                         manifest=dict(e["manifest"], name=e["manifest"]["name"] + " (entry)"))
            found.append(e)
        out = []
        for env in sorted({e["env"] for e in found}, key=env_sort_key):
            mine = [e for e in found if e["env"] == env]
            cells = [headline_cells(e) for e in mine]
            table = frozenset((env, t) for t in env_tasks(version, env, suites)) & frozenset().union(*cells)
            mine = [dict(e, tasks_missing=sorted(t for _, t in table - c)) for e, c in zip(mine, cells)]
            (g,) = board_groups(mine, default_version=version)
            trained = {e["baseline"] for e in mine if e["baseline"] is not None}
            g.scope = env
            g.missing = [b for b in baselines if b not in trained]
            out.append(g)
        return out

    if checkpoints is None:
        cps = list(standard)
        longer = sorted({int(r["checkpoint"]) for _, rows in live for r in rows} - set(cps))
        longer = [c for c in longer if c > max(cps)]
    else:
        cps, longer = [_checkpoint(c) for c in checkpoints], []
    groups = [g for cp in sorted(set(cps), key=lambda c: (c not in standard, c)) for g in at(cp)]
    standard_budgets = {curve_budget(c) for c in standard}
    tasks = {g.scope: frozenset().union(*_ranked_cells(g))     # env -> the cells its standard table ranks on
             for g in groups if g.budget in standard_budgets}
    for cp in longer:
        groups += [g for g in at(cp) if tasks.get(g.scope)
                   and sum(c == tasks[g.scope] for c in _ranked_cells(g)) >= MIN_LONGER_RANKED]
    return groups
