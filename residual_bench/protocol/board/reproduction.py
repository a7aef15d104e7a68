"""The paper's headline rows beside this benchmark's values: ``leaderboard/REPRODUCTION.md``.

The rows are data (``leaderboard/paper_rows.toml``). For each, this
benchmark's value comes from the board's shipped runs (``runs/<id>.json`` of
every entry under ``entries/``): the runs of the same representation (and
representation kwargs, less those equal to a built-in's defaults), env and training mixture at one budget; per run the
mean paired diff on the row's task (the benchmark version's canonical id),
then mean +- SD over runs, the 95% t-interval over runs, n = runs -- the
paper's own unit (2-3 training seeds).

Where the board has no such runs at a non-smoke budget, the value comes from
the learning curves (``curves/<version>/`` in the board folder, made by
``residual-bench curves``): the curve runs of the same representation (and
kwargs: ``--hyperparameters '{"representation": {"keep": 12}}'``), env and
mixture under the version's own recipe (no other ``--hyperparameters``; read from
``curves/<version>`` and its siblings ``curves/<version>-*``, e.g. ``v2-keep12``) that
have episodes on the row's task (evaluated while training, or later by
``residual-bench curves-eval``), at one checkpoint -- the largest that at least two
of them reached (else the largest any reached) -- with the same per-run
statistics. A row with neither says what is missing.
"""

from __future__ import annotations

import json
import os
import tomllib

import numpy as np

from residual_bench._resources import data_dir
from residual_bench.protocol import curves, export
from residual_bench.protocol.aggregate import canonical_task
from residual_bench.protocol.stats import summarize

__all__ = ["paper_rows", "reproduce", "render_reproduction", "write_reproduction"]

_ROW_KEYS = {"env", "task", "representation", "mixture", "mean", "sd", "ci", "label", "representation_kwargs"}
BUDGET_ORDER = ("paper", "standard", "quick")   # largest first; smoke is a pipeline check, never a value


def paper_rows(path=None):
    """The paper's rows (validated) from ``leaderboard/paper_rows.toml``."""
    path = path or os.path.join(data_dir("leaderboard"), "paper_rows.toml")
    with open(path, "rb") as f:
        rows = tomllib.load(f).get("row", [])
    for i, r in enumerate(rows):
        unknown = sorted(set(r) - _ROW_KEYS)
        missing = sorted({"env", "task", "representation", "mixture", "mean", "sd"} - set(r))
        if unknown or missing:
            raise ValueError(f"{path}: row {i}: unknown key(s) {unknown}, missing {missing}; "
                             f"allowed: {sorted(_ROW_KEYS)}")
    return rows


def _represents(row, name):
    """Whether a run is of built-in representation ``name``: by name, or by the
    entry point (the ``*_safe_mix`` baselines run the same representation)."""
    ep = (row.get("identity") or {}).get("entry_point") or ""
    return row["representation"] == name or ep == f"residual_bench.baselines:{name}"


def _board_runs(board_dir):
    """Every run (row, episodes) of the entries under ``board_dir/entries``."""
    entries_dir = os.path.join(board_dir, "entries")
    out = {}
    if not os.path.isdir(entries_dir):
        return out
    for name in sorted(os.listdir(entries_dir)):
        if not name.endswith(".json"):
            continue
        with open(os.path.join(entries_dir, name), encoding="utf-8") as f:
            data = json.load(f)
        for rid in data.get("run_ids") or []:
            try:
                row, episodes, _ = export.read_run(board_dir, rid)
            except export.ExportError:
                continue          # an entry whose runs were not shipped has no value here
            out[rid] = (row, episodes)
    return out


def _effective(representation, kwargs):
    """A built-in representation's kwargs less those equal to its defaults (``keep = 12`` is
    hopper's and every built-in's default: the paper's "12 pairs kept" is the plain
    representation); another representation's as they are."""
    import dataclasses

    from residual_bench.features.registry import BUILTINS
    from residual_bench.features.state import Representation

    kwargs = dict(kwargs or {})
    if representation not in BUILTINS:
        return kwargs
    defaults = {f.name: f.default for f in dataclasses.fields(Representation)}
    return {k: v for k, v in kwargs.items() if k not in defaults or defaults[k] != v}


def _curve_match(row, st, version, kwargs):
    """A curve run of the row's representation, kwargs, env and mixture under the version's own
    recipe: its hyperparameters may name the representation's kwargs (``{"representation":
    {"keep": 12}}``, the only way a curve run gets them, and what its identity's
    ``representation_kwargs`` is made from), nothing else (SAC, encoder, alpha)."""
    sp = st["spec"]
    hp = dict(sp.get("hyperparameters") or {})
    own = hp.pop("representation", None)
    return (sp["env"] == row["env"] and sp["mixture"] == row["mixture"] and sp["benchmark_version"] == version
            and _represents(sp, row["representation"]) and not hp
            and _effective(row["representation"], own) == kwargs)


def _from_curves(row, curve_runs, version, task, kwargs, checkpoint=None):
    """``(checkpoint, per-run means)`` of the matching curve runs (module doc), or None."""
    per = []     # per run: {checkpoint: [diff, ...]} on the task
    for st, eps in curve_runs:
        if not _curve_match(row, st, version, kwargs):
            continue
        by = {}
        for e in eps:
            if e["task"] == task:
                by.setdefault(int(e["checkpoint"]), []).append(float(e["diff"]))
        if by:
            per.append(by)
    if not per:
        return None
    if checkpoint is None:
        checkpoint = curves.largest_shared_checkpoint(per)
    means = [float(np.mean(by[checkpoint])) for by in per if checkpoint in by]
    return (checkpoint, means) if means else None


def _curve_folders(board_dir, version):
    """``<board>/curves/<version>`` and its sibling folders ``<version>-*`` (one recipe per
    folder: a representation's kwargs, e.g. ``v2-keep12``, get their own; the recipe probes
    there never match a row, see :func:`_curve_match`)."""
    own = curves.default_out(version, board_dir)
    root, name = os.path.split(own)
    names = sorted(os.listdir(root)) if os.path.isdir(root) else []
    return [os.path.join(root, n) for n in names if (n == name or n.startswith(f"{name}-"))
            and curves.has_runs(os.path.join(root, n))]


def reproduce(board_dir=None, *, budget=None, version=None, rows=None, curves_dir=None, checkpoint=None):
    """One dict per paper row: the paper's numbers beside ours (see the module doc).

    ``budget``: the budget whose runs count (default: for each row the largest
    of paper / standard / quick that has runs). ``version``: the benchmark
    version (default: the latest). ``curves_dir``: the learning curves a row
    without board runs is read from (default ``<board_dir>/curves/<version>`` and its
    ``<version>-*`` siblings;
    not read when ``budget`` is given); ``checkpoint``: their training step
    (default: per row, see the module doc). Each dict's ``source`` is
    ``"board"``, ``"curves"`` (with ``steps``, the checkpoint) or None."""
    import residual_bench.benchmark as benchmark

    version = benchmark.normalize_version(version)
    board_dir = board_dir or data_dir("leaderboard")
    runs = _board_runs(board_dir)
    if checkpoint is not None and (isinstance(checkpoint, bool) or not isinstance(checkpoint, int)
                                   or checkpoint < 1):
        raise ValueError(f"checkpoint must be a positive int (training steps), got {checkpoint!r}")
    curve_runs = [] if budget is not None else [
        run for folder in ([curves_dir] if curves_dir else _curve_folders(board_dir, version))
        for run in curves.live_runs(folder)]
    out = []
    for r in rows if rows is not None else paper_rows():
        task = canonical_task(f"{r['env']}/{r['task']}", version)
        kwargs = _effective(r["representation"], r.get("representation_kwargs"))
        match = [(row, eps) for row, eps in runs.values()
                 if row["env"] == r["env"] and _represents(row, r["representation"])
                 and row["mixture"] == r["mixture"] and row["benchmark_version"] == version
                 and _effective(r["representation"], row["identity"].get("representation_kwargs")) == kwargs
                 and row["budget"] != "smoke" and (budget is None or row["budget"] == budget)]
        budgets = [b for b in BUDGET_ORDER if any(row["budget"] == b for row, _ in match)]
        res = dict(r, task_id=task, budget=None, n=0, ours=None, sign_agrees=None, source=None, steps=None)
        if budgets:
            b = budgets[0]
            per_run = [float(np.mean([e["return_residual"] - e["return_expert"] for e in eps if e["task"] == task]))
                       for row, eps in match if row["budget"] == b and any(e["task"] == task for e in eps)]
            if per_run:
                s = summarize(per_run)
                res.update(budget=b, n=s.n, ours=s.to_dict(), source="board",
                           sign_agrees=bool(np.sign(s.mean) == np.sign(r["mean"])))
        if res["ours"] is None and curve_runs:
            got = _from_curves(r, curve_runs, version, task, kwargs, checkpoint)
            if got:
                s = summarize(got[1])
                res.update(n=s.n, ours=s.to_dict(), source="curves", steps=got[0],
                           sign_agrees=bool(np.sign(s.mean) == np.sign(r["mean"])))
        out.append(res)
    return out


def _fmt(x):
    return "—" if x is None or not np.isfinite(x) else f"{x:+.1f}"


def _where(r):
    if r.get("source") == "curves":
        return f"curve, {r['steps']} steps"
    return r["budget"]


def render_reproduction(results, version):
    lines = [
        "# Reproduction: the paper's headline rows beside this benchmark", "",
        f"Benchmark version **{version}**. Our value: per training run the mean paired diff on the task, "
        "then mean ± SD and the 95% t-interval over runs (n = runs), from the board's shipped runs at the "
        "largest budget that has them (smoke never counts), else from the learning curves "
        f"(`curves/{version}/`, the version's own recipe, at the largest checkpoint two runs reached; "
        "the budget column then says `curve, N steps`). Made by `residual-bench reproduce`.", "",
        "Where our tasks differ from the paper's: the tasks are v2's (graded delay, coupled mismatch, "
        "recalibrated stress; `tasks/v2/CALIBRATION.md`), the experts are ours (`agents/experts/`), and "
        "the residual recipe is the version's `protocol.toml`. A row's representation kwargs equal to a "
        "built-in's defaults select the plain runs (`keep = 12` is the default: hopper has 12 "
        "action-effect pairs, so \"12 pairs kept\" is plain `phase_action_rg`); other kwargs are read "
        f"from `curves/{version}-*` folders trained with `--hyperparameters '{{\"representation\": {{...}}}}'`.", "",
        "| env, task | representation (training) | paper | ours: mean ± SD | 95% CI | n | budget | sign agrees |",
        "| --- | --- | ---: | ---: | --- | ---: | --- | --- |",
    ]
    missing = 0
    for r in results:
        label = r.get("label") or r["representation"]
        paper = f"{r['mean']:+.1f} ± {r['sd']:.1f}"
        if r.get("ci"):
            paper += f", CI [{r['ci'][0]:+.1f}, {r['ci'][1]:+.1f}]"
        o = r["ours"]
        if o is None:
            missing += 1
            lines.append(f"| {r['env']} {r['task']} | {label} ({r['mixture']}) | {paper} | not measured yet | "
                         f"| 0 | | |")
            continue
        sd = "—" if not np.isfinite(o["sd"]) else f"{o['sd']:.1f}"
        lines.append(f"| {r['env']} {r['task']} | {label} ({r['mixture']}) | {paper} | {_fmt(o['mean'])} ± {sd} | "
                     f"[{_fmt(o['ci95_low'])}, {_fmt(o['ci95_high'])}] | {o['n']} | {_where(r)} | "
                     f"{'yes' if r['sign_agrees'] else 'no'} |")
    lines += ["", f"{len(results) - missing} of {len(results)} rows measured."]
    if missing:
        lines.append("A row not measured yet needs its entry trained on its mixture at a non-smoke budget "
                     "(`residual-bench baselines --budget quick --envs ENV --representations REP --mixtures MIX`), "
                     "or learning curves that evaluate its task (`residual-bench curves --envs ENV "
                     "--representations REP --mixture MIX --suites SUITE`).")
    return "\n".join(lines) + "\n"


def write_reproduction(board_dir=None, *, budget=None, version=None, curves_dir=None, checkpoint=None):
    """Write ``REPRODUCTION.md`` in the board folder; returns ``(path, results)``."""
    import residual_bench.benchmark as benchmark
    from residual_bench.agents.checkpoint import atomic_write

    version = benchmark.normalize_version(version)
    board_dir = board_dir or data_dir("leaderboard")
    results = reproduce(board_dir, budget=budget, version=version, curves_dir=curves_dir, checkpoint=checkpoint)
    path = os.path.join(board_dir, "REPRODUCTION.md")
    atomic_write(path, render_reproduction(results, version))
    return path, results
