"""The residual recipe, from evidence: probe runs beside the plain recipe, seed by seed.

A *probe* is a learning-curve folder (``residual-bench curves --hyperparameters
JSON --out DIR``) whose runs change the recipe, e.g. a critic warm-up, a
LayerNorm critic, an L2 penalty on the residual action. Each probe run is
paired with the plain run (the version's own recipe, in the ``base`` folder)
of the same env, mixture, representation and training seed; both are
evaluated on the same tasks and evaluation seeds, so at a checkpoint both
reached their difference is the probe's effect on that seed. The base may be
a probe folder itself (e.g. the band encoder's, to see what a float16 replay
adds to it): a probe run's twin is the base run whose hyperparameters are
contained in its own (the most specific where several are), and the change
reported is what the probe adds to them:

    delta = mean diff (probe run) - mean diff (plain run),   on the fixed suite

and per task. :func:`compare` returns the pairs; :func:`render` writes the
table (``leaderboard/curves/RECIPE.md``, by ``residual-bench recipe``), with
the mean delta over seeds per (probe, env, representation, checkpoint). A
probe run with no plain twin is listed as unpaired, never compared with
another seed.
"""

from __future__ import annotations

import json
import os

import numpy as np

from residual_bench.protocol import curves, platform, stats

__all__ = ["compare", "render", "write_recipe", "probe_folders"]


def _by_seed(folder):
    """``{(env, mixture, representation, seed): [(hyperparameters, fixed rows, all rows, platforms)]}``
    (one item per run of that key: a folder may hold runs of several recipes)."""
    out = {}
    for st, rows in curves.live_runs(folder):
        sp = st["spec"]
        rows = curves.own_seeds({sp["run_key"]: st}, rows)     # probe and plain run on the same seeds
        out.setdefault((sp["env"], sp["mixture"], sp["representation"], int(sp["seed"])), []).append(
            (sp.get("hyperparameters") or {}, curves.fixed_suite(rows), rows, st.get("platform") or {}))
    return out


def _contains(big, small):
    """True when every setting of ``small`` is in ``big`` (nested dicts compared key by key):
    putting ``small`` on top of ``big`` changes nothing."""
    return curves.merge_hyperparameters(big, small) == big


def _minus(big, small):
    """The settings of ``big`` that ``small`` does not have (nested dicts key by key)."""
    out = {}
    for k, v in big.items():
        if k not in small:
            out[k] = v
        elif isinstance(v, dict) and isinstance(small[k], dict):
            rest = _minus(v, small[k])
            if rest:
                out[k] = rest
        elif small[k] != v:
            out[k] = v
    return out


def _size(hp):
    return sum(_size(v) if isinstance(v, dict) else 1 for v in hp.values())


def _twin(base, key, hp):
    """The base run of ``key`` whose hyperparameters ``hp`` changes: contained in ``hp``,
    not equal to it, the most specific such; None where there is none."""
    cands = [v for v in base.get(key, ()) if v[0] != hp and _contains(hp, v[0])]
    return max(cands, key=lambda v: _size(v[0])) if cands else None


def _platforms(a, b):
    """None when two checkpoints were made on one platform, else why not (in words)."""
    if not a or not b:
        return "platform not recorded"
    return platform.difference(a, b)


def _means(rows, by_task=False):
    """``{checkpoint: mean diff}`` (or ``{(checkpoint, task): mean diff}``)."""
    g = {}
    for r in rows:
        k = (int(r["checkpoint"]), r["task"]) if by_task else int(r["checkpoint"])
        g.setdefault(k, []).append(float(r["diff"]))
    return {k: float(np.mean(v)) for k, v in g.items()}


def probe_folders(root):
    """The curve folders under ``root`` whose runs change the recipe (have hyperparameters
    other than a representation's kwargs, which make another representation, not another
    recipe: ``reproduction`` reads those)."""
    found = []
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else ():
        folder = os.path.join(root, name)
        if any(set(st["spec"].get("hyperparameters") or {}) - {"representation"}
               for st, _ in curves.live_runs(folder)):
            found.append(folder)
    return found


def compare(base, probes):
    """Pairs of probe and plain runs (module doc): ``{"pairs": [...], "unpaired": [...]}``.

    Each pair: ``probe`` (folder name), ``hyperparameters`` (what the probe changes
    in its twin's: all of its own against the plain recipe), ``env``,
    ``mixture``, ``representation``, ``seed``, ``checkpoint``, ``probe_diff``,
    ``plain_diff``, ``delta``, ``tasks`` (``{task: delta}``) and ``platform``
    (None when both checkpoints were made on one platform, else what differs:
    on two platforms one training seed does not train the same, so such a pair
    compares two samples of the seed distribution, not the change alone)."""
    plain = _by_seed(base)
    pairs, unpaired = [], []
    for folder in probes:
        name = os.path.basename(os.path.normpath(folder))
        runs = [(key, *run) for key, rs in sorted(_by_seed(folder).items())
                for run in sorted(rs, key=lambda v: json.dumps(v[0], sort_keys=True))]
        for key, hp, fixed, rows, plats in runs:
            if not hp:
                continue
            twin = _twin(plain, key, hp)
            if twin is None:
                unpaired.append({"probe": name, "hyperparameters": hp, "env": key[0], "mixture": key[1],
                                 "representation": key[2], "seed": key[3]})
                continue
            pm, bm = _means(fixed), _means(twin[1])
            pt, bt = _means(rows, by_task=True), _means(twin[2], by_task=True)
            change = _minus(hp, twin[0])
            for cp in sorted(set(pm) & set(bm)):
                tasks = {t: pt[(c, t)] - bt[(c, t)] for (c, t) in pt if c == cp and (c, t) in bt}
                pairs.append({"probe": name, "hyperparameters": change, "env": key[0], "mixture": key[1],
                              "representation": key[2], "seed": key[3], "checkpoint": cp,
                              "probe_diff": pm[cp], "plain_diff": bm[cp], "delta": pm[cp] - bm[cp],
                              "tasks": tasks,
                              "platform": _platforms(plats.get(str(cp)), twin[3].get(str(cp)))})
    return {"pairs": pairs, "unpaired": unpaired}


def _short(task):
    return task.split("/", 1)[1].rsplit("-v", 1)[0]


def render(result, base):
    pairs = result["pairs"]
    lines = ["# The residual recipe: probes beside the plain recipe", "",
             f"Made by `residual-bench recipe` from the curve folders under `leaderboard/curves/`. Each probe run "
             f"is paired with its base run (in `{os.path.basename(os.path.normpath(base))}/`: the run whose "
             "hyperparameters the probe's contain, the version's own recipe where it has none; 'change' is what "
             "the probe adds) of the same env, mixture, representation and training seed; delta = probe's mean paired "
             "diff minus the plain run's, on the fixed suite (same tasks and evaluation seeds). One training "
             "seed is one paired comparison: a mean delta over 1-2 seeds is a hint, not evidence, and the 95% "
             "interval over seeds (Student t over the per-seed deltas) says how far from one. A pair made "
             "on two platforms (marked *) trains differently even without the change.", "",
             "## Mean delta over paired seeds", "",
             "| probe | change | env | representation | checkpoint | seeds | mean delta | 95% CI over seeds | per seed |",
             "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | --- |"]
    groups = {}
    for p in pairs:
        k = (p["probe"], json.dumps(p["hyperparameters"], sort_keys=True), p["env"], p["mixture"],
             p["representation"], p["checkpoint"])
        groups.setdefault(k, []).append(p)
    for (probe, hp, env, mix, rep, cp), ps in sorted(groups.items()):
        per = ", ".join(f"s{p['seed']} {p['delta']:+.0f}{'*' if p['platform'] else ''}"
                        for p in sorted(ps, key=lambda p: p["seed"]))
        summ = stats.summarize([p["delta"] for p in ps])
        ci = "—" if len(ps) < 2 else f"[{summ.ci95_low:+.0f}, {summ.ci95_high:+.0f}]"
        lines.append(f"| {probe} | `{hp}` | {env} | {rep} ({mix}) | {cp} | {len(ps)} | "
                     f"{summ.mean:+.0f} | {ci} | {per} |")
    lines += ["", "## Per seed and task", "",
              "| probe | env | representation | seed | checkpoint | probe diff | plain diff | delta | delta per task |",
              "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for p in sorted(pairs, key=lambda p: (p["probe"], p["env"], p["representation"], p["seed"], p["checkpoint"])):
        tasks = ", ".join(f"{_short(t)} {d:+.0f}" for t, d in sorted(p["tasks"].items()))
        lines.append(f"| {p['probe']} | {p['env']} | {p['representation']} | {p['seed']} | {p['checkpoint']} | "
                     f"{p['probe_diff']:+.0f} | {p['plain_diff']:+.0f} | {p['delta']:+.0f}"
                     f"{'*' if p['platform'] else ''} | {tasks} |")
    if result["unpaired"]:
        lines += ["", "## Probe runs without a plain twin (not compared)", ""]
        for u in result["unpaired"]:
            lines.append(f"- {u['probe']}: {u['env']}/{u['mixture']}/{u['representation']} seed {u['seed']} "
                         f"(`{json.dumps(u['hyperparameters'], sort_keys=True)}`)")
    return "\n".join(lines) + "\n"


def write_recipe(base, probes=None, path=None):
    """Compare ``probes`` (default: every probe folder beside ``base``) with ``base``;
    write the table to ``path`` (default ``<base>/../RECIPE.md``). Returns ``(path, result)``."""
    from residual_bench.agents.checkpoint import atomic_write

    if not curves.has_runs(base):
        raise ValueError(f"no curve runs under {base!r} (expected {os.path.join(base, 'runs')}/)")
    root = os.path.dirname(os.path.normpath(base))
    if probes is None:
        probes = [f for f in probe_folders(root) if os.path.normpath(f) != os.path.normpath(base)]
    missing = [p for p in probes if not curves.has_runs(p)]
    if missing:
        raise ValueError(f"probe folder(s) without curve runs: {missing}")
    result = compare(base, probes)
    path = path or os.path.join(root, "RECIPE.md")
    atomic_write(path, render(result, base))
    return path, result
