"""Calibrating a benchmark version's perturbations against the shipped experts.

``residual-bench calibrate`` measures, per env, the expert's return R(pi0) on
every fixed, ramp and switch task of a version (default: the default version)
on the tuning seeds ``0..N-1`` (deterministic expert), and an **oracle
residual** where the mode can be inverted from privileged information; it
repeats that on held-out seeds ``N..N+H-1`` the parameters were not chosen
on, checks the version's bounds on both, and writes
``tasks/<version>/CALIBRATION.md``.

Oracles:

* mismatch: ``u = clip(M^-1 (b - c), -1, 1)``: per actuator ``(b_j - c_j) / g_j``
  for the diagonal (v1) variant, a linear solve for the coupled one;
* nonlinear: the inverse of ``h`` on its range,
  ``u = sign(b) (dz + (1 - dz) (|b| / s)^(1/p))`` for ``|b| <= s`` (beyond the
  range, ``|u| = 1``, the closest reachable);
* delay and stress have **no exact inverse**: a delay would need the future
  expert actions, and stress adds unobservable noise behind a lag; no oracle
  is reported for them.

Under a schedule the oracle inverts the map at the current severity. The
oracle acts through the residual env, so its correction is bounded by
``alpha``: ``delta = clip((u* - b) / alpha, -1, 1)``.

The bounds are data: ``protocol(version).calibration`` (``tasks/<version>/
protocol.toml``): every non-clean fixed mode costs the expert at least
``min_drop`` (and at most ``max_drop``, when set) of its clean mean return;
where an oracle exists it recovers at least ``min_recovery`` of that loss; and
every ramp and switch task costs at least ``min_transition_drop`` (when set).

**Candidates.** ``calibrate(overrides=...)`` (``residual-bench calibrate --set
ENV/TASK.KEY=VALUE``) measures the version's tables with some parameters
changed, e.g. to try a fix for a missed bound before it becomes a new version:
TASK is a mode (the value applies to its fixed, ramp and switch tasks) or one
``ramp-<mode>`` / ``switch-<mode>`` task; ``tasks=`` measures only some tasks
(clean always). A candidate's report goes to ``out``, never to the version's
own ``CALIBRATION.md``, and names every override.
"""

from __future__ import annotations

import datetime
import os

import numpy as np

from residual_bench.protocol.core import PassiveActor, ZeroResidual, residual_env, run_episode

PERTURBED = ("delay", "mismatch", "nonlinear", "stress")
INVERTIBLE = ("mismatch", "nonlinear")
FIXED_NAMES = ["clean"] + list(PERTURBED)
TRANSITION_NAMES = [f"{s}-{m}" for s in ("ramp", "switch") for m in PERTURBED]
ALL_NAMES = FIXED_NAMES + TRANSITION_NAMES


def oracle_command(b, info):
    """The command whose applied control equals b under the current hidden map."""
    mode, lam, p = info["mode"], info["severity"], info["params"]
    b = np.asarray(b, dtype=np.float64)
    if lam == 0.0 or mode == "clean":
        return b
    if mode == "mismatch":
        c = lam * p["biases"]
        if "matrix" in p:  # coupled: M(lam) = I + lam (M - I)
            eye = np.eye(b.size)
            return np.clip(np.linalg.solve(eye + lam * (p["matrix"] - eye), b - c), -1.0, 1.0)
        g = 1.0 + lam * (p["gains"] - 1.0)
        return np.clip((b - c) / g, -1.0, 1.0)
    if mode == "nonlinear":
        dz, pw, s = p["dead_zone"], p["power"], p["scale"]
        if lam == 1.0:
            mag = dz + (1.0 - dz) * np.minimum(np.abs(b) / s, 1.0) ** (1.0 / pw)
            return np.where(b == 0.0, 0.0, np.sign(b) * np.minimum(mag, 1.0))
        # (1 - lam) u + lam h(u) is monotone in u: invert by bisection per actuator
        lo, hi = -np.ones_like(b), np.ones_like(b)
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            mag = np.maximum(np.abs(mid) - dz, 0.0) / (1.0 - dz)
            f = (1.0 - lam) * mid + lam * np.sign(mid) * s * mag ** pw
            lo, hi = np.where(f < b, mid, lo), np.where(f < b, hi, mid)
        return 0.5 * (lo + hi)
    raise ValueError(f"mode {mode!r} has no exact inverse (only {INVERTIBLE})")


class OracleResidual(PassiveActor):
    """Acme-style actor using the env's privileged info to invert the mode."""

    def __init__(self, env):
        self.env = env

    def select_action(self, observation):
        b = observation["expert_action"]
        u = oracle_command(b, self.env.privileged_info())
        return np.clip((u - b) / self.env.alpha, -1.0, 1.0)


def _version(version):
    from residual_bench.benchmark import normalize_version

    return normalize_version(version)


def version_bounds(version=None):
    """The calibration bounds of ``version``: min_drop, max_drop, min_recovery,
    min_transition_drop (``None`` where the version sets none)."""
    from residual_bench.registry import protocol

    cal = dict(protocol(_version(version)).calibration)
    if cal.get("min_drop") is None or cal.get("min_recovery") is None:
        raise ValueError(f"tasks/{_version(version)}/protocol.toml [calibration] must set min_drop and "
                         f"min_recovery; got {cal}")
    return cal


def parse_overrides(items, version=None):
    """``["ant/nonlinear.dead_zone=0.05", ...]`` -> ``{env: {task: {key: value}}}``, the
    candidate parameters :func:`calibrate` takes. TASK is a mode (the value applies to
    its fixed, ramp and switch tasks) or one ``ramp-``/``switch-`` task (that task
    only, over the mode's value); VALUE is a TOML scalar. Every item is checked against
    the version's tables: a bad env, task or key is an error naming what is allowed."""
    import re
    import tomllib

    from residual_bench.registry import protocol

    version = _version(version)
    envs = protocol(version).envs
    out = {}
    for item in items:
        m = re.fullmatch(r"([a-z0-9_]+)/([a-z-]+)\.([a-z_]+)=(.+)", str(item))
        if not m:
            raise ValueError(f"override {item!r} is malformed: expected ENV/TASK.KEY=VALUE, "
                             "e.g. 'ant/nonlinear.dead_zone=0.05'")
        env, task, key, raw = m.groups()
        if env not in envs:
            raise ValueError(f"override {item!r}: unknown env {env!r}; allowed: {list(envs)}")
        if task not in PERTURBED + tuple(TRANSITION_NAMES):
            raise ValueError(f"override {item!r}: unknown task {task!r}; allowed: a mode {list(PERTURBED)} "
                             f"(its fixed, ramp and switch tasks) or one of {TRANSITION_NAMES}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            raise ValueError(f"override {item!r}: value {raw!r} is not a number or boolean") from None
        out.setdefault(env, {}).setdefault(task, {})[key] = value
    check_overrides(out, version)
    return out


def check_overrides(overrides, version=None):
    """Resolve every task ``{env: {task: {key: value}}}`` reaches with the version's own checks
    (``registry.resolve``): a bad key or value raises before anything is measured."""
    from residual_bench.registry import resolve

    version = _version(version)
    for env, by_task in overrides.items():
        for name in ALL_NAMES[1:]:
            over = task_overrides(by_task, name)
            if over:
                resolve(f"{env}/{name}-{version}", **over)


def _override_items(overrides):
    """``{env: {task: {key: value}}}`` back to sorted ``"ENV/TASK.KEY=VALUE"`` items."""
    return [f"{env}/{task}.{k}={str(v).lower() if isinstance(v, bool) else v}"
            for env, by_task in sorted((overrides or {}).items())
            for task, kv in sorted(by_task.items()) for k, v in sorted(kv.items())]


def task_overrides(by_task, name):
    """The overrides of task ``name`` (e.g. ``"ramp-delay"``) from one env's ``{task: {key: value}}``:
    its mode's, then its own."""
    mode = name.split("-")[-1]
    return {**by_task.get(mode, {}), **(by_task.get(name, {}) if name != mode else {})}


def measure(env, seeds=range(10), log=print, names=None, version=None, overrides=None):
    """Returns {task name: {"expert": [returns], "oracle": [returns] or None}}:
    the shipped expert alone, and the oracle where the mode is invertible, on
    ``<env>/<name>-<version>`` for each seed, with ``overrides`` (this env's
    ``{task: {key: value}}``, :func:`parse_overrides`) applied."""
    from residual_bench.registry import resolve

    version = _version(version)
    names = ALL_NAMES if names is None else names
    out = {}
    for name in names:
        mode = name.split("-")[-1]
        over = task_overrides(overrides or {}, name)
        task = resolve(f"{env}/{name}-{version}", **over) if over else f"{env}/{name}-{version}"
        exp, orc = [], []
        for s in seeds:
            e = residual_env(task, int(s))
            exp.append(run_episode(e, ZeroResidual(e.m)))
            if mode in INVERTIBLE:
                e = residual_env(task, int(s))
                orc.append(run_episode(e, OracleResidual(e)))
        out[name] = {"expert": exp, "oracle": orc or None}
        log(f"[{env} {version}] {name}: expert {np.mean(exp):.1f}" + (f", oracle {np.mean(orc):.1f}" if orc else ""))
    return out


def _pct(x):
    return f"{100 * x:.0f}%"


def check_bounds(results, bounds=None):
    """List of (task, bound, value, ok) for the tasks in ``results``.

    ``bounds`` is a version's calibration dict (:func:`version_bounds`): fixed modes get
    the drop bounds and, with an oracle, the recovery bound; ramp and switch
    tasks get ``min_transition_drop`` when it is set. Default: the default
    version's bounds.
    """
    bounds = version_bounds() if bounds is None else bounds
    clean = float(np.mean(results["clean"]["expert"]))
    lo, hi, rec_min, tr_min = (bounds.get(k) for k in ("min_drop", "max_drop", "min_recovery",
                                                        "min_transition_drop"))
    rows = []

    def drop_of(r):
        loss = clean - float(np.mean(r["expert"]))
        return loss, (loss / clean if clean > 0 else float("nan"))

    for mode in PERTURBED:
        if mode not in results:
            continue
        r = results[mode]
        loss, drop = drop_of(r)
        rows.append((mode, f"drop >= {_pct(lo)}", drop, bool(drop >= lo)))
        if hi is not None:
            rows.append((mode, f"drop <= {_pct(hi)}", drop, bool(drop <= hi)))
        if r["oracle"] is not None:
            rec = (float(np.mean(r["oracle"])) - float(np.mean(r["expert"]))) / loss if loss > 0 else float("nan")
            rows.append((mode, f"oracle recovers >= {_pct(rec_min)} of the loss", rec, bool(rec >= rec_min)))
    if tr_min is not None:
        for name in TRANSITION_NAMES:
            if name in results:
                _, drop = drop_of(results[name])
                rows.append((name, f"drop >= {_pct(tr_min)}", drop, bool(drop >= tr_min)))
    return rows


def _bounds_table(results, bounds):
    rows = ["| bound | task | value | met |", "| --- | --- | --- | --- |"]
    for task, bound, value, ok in check_bounds(results, bounds):
        rows.append(f"| {bound} | {task} | {value:.2f} | {'yes' if ok else '**no**'} |")
    return rows


def _task_table(results):
    lines = ["| task | expert R(π0) | oracle | drop vs clean |", "| --- | --- | --- | --- |"]
    clean = float(np.mean(results["clean"]["expert"]))
    for name, r in results.items():
        e = np.asarray(r["expert"])
        o = np.asarray(r["oracle"]) if r["oracle"] is not None else None
        drop = (clean - e.mean()) / clean if clean > 0 else float("nan")
        lines.append(f"| {name} | {e.mean():.1f} ± {e.std(ddof=1):.1f} | "
                     + (f"{o.mean():.1f} ± {o.std(ddof=1):.1f}" if o is not None else "—")
                     + f" | {'' if name == 'clean' else f'{drop:.0%}'} |")
    return lines


def _describe_bounds(bounds, alpha):
    lo, hi, rec, tr = (bounds.get(k) for k in ("min_drop", "max_drop", "min_recovery", "min_transition_drop"))
    text = (f"each non-clean fixed mode lowers the expert's return by ≥ {_pct(lo)}"
            + (f" and ≤ {_pct(hi)}" if hi is not None else "") + " of clean; where an oracle exists "
            "(mismatch, nonlinear: exact inverse from privileged info, through the residual env with "
            f"α = {alpha:g}) it recovers ≥ {_pct(rec)} of that loss")
    if tr is not None:
        text += f"; every ramp and switch task lowers it by ≥ {_pct(tr)}"
    return text + ". Delay and stress have no exact inverse (a delay needs future expert actions; stress " \
                  "adds unobservable noise behind a lag)."


def _platform_line():
    """Where the numbers were measured: chaotic episodes make them per platform."""
    from residual_bench.protocol import platform

    sig = platform.signature()
    pk = ", ".join(f"{k} {v}" for k, v in sig["packages"].items())
    return (f"Measured on {sig['cpu']} ({sig['machine']}), Python {sig['python']}, {pk}; episodes are "
            "chaotic, so another platform gives other per-seed returns (`protocol/platform.py`).")


def render(all_results, seeds, params_by_env, experts_info, holdout=None, holdout_seeds=(), version=None,
           bounds=None, overrides=None, command=None):
    """The CALIBRATION.md text. ``bounds`` defaults to the version's (:func:`version_bounds`);
    ``overrides`` (:func:`parse_overrides`) makes it a candidate's report, which names them;
    ``command`` is the command line that made it (default: ``calibrate --version V`` and the overrides)."""
    from residual_bench.registry import protocol

    version = _version(version)
    if bounds is None:
        bounds = version_bounds(version)
    sets = _override_items(overrides)
    title = (f"# candidate: {version}'s tables with {len(sets)} parameter(s) changed, against the shipped experts"
             if sets else f"# {version} calibration against the shipped experts")
    lines = [title, ""]
    if sets:
        lines += ["Not a published table: a candidate for a later version. Changed: "
                  + ", ".join(f"`{x}`" for x in sets) + ".", ""]
    command = command or f"residual-bench calibrate --version {version}" + "".join(f" --set {x}" for x in sets)
    lines += [f"Generated by `{command}` on "
             f"{datetime.date.today().isoformat()}; deterministic expert, undiscounted return (mean ± SD). "
             f"Tuning seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} episodes per task)"
             + (f"; held-out seeds {holdout_seeds[0]}..{holdout_seeds[-1]} ({len(holdout_seeds)} episodes "
                "per task), not the seeds the parameters were chosen on" if holdout_seeds else "")
             + ".", "", _platform_line(), "",
             f"Bounds (`tasks/{version}/protocol.toml` [calibration]): "
             + _describe_bounds(bounds, protocol(version).alpha), ""]
    for env, results in all_results.items():
        info = experts_info.get(env, {})
        lines += [f"## {env}", "",
                  f"Expert: {info.get('training_steps', '?')} SAC steps, sha256 "
                  f"`{str(info.get('sha256', '?'))[:12]}…`"
                  + (f", action scale {info['action_scale']:g}" if info.get("action_scale", 1.0) != 1.0 else "")
                  + ".", "",
                  f"Tuning seeds {seeds[0]}..{seeds[-1]}:", ""]
        lines += _task_table(results) + [""] + _bounds_table(results, bounds)
        if holdout and env in holdout:
            lines += ["", f"Held-out check on seeds {holdout_seeds[0]}..{holdout_seeds[-1]} (not the seeds the "
                      "parameters were chosen on):", ""]
            lines += _task_table(holdout[env]) + [""] + _bounds_table(holdout[env], bounds)
        lines += ["", "Parameters: " + "; ".join(
            f"{m}: " + ", ".join(f"{k}={v:g}" for k, v in sorted(p.items()))
            for m, p in params_by_env[env].items() if p), ""]
    return "\n".join(lines) + "\n"


def _measure_env(env, seeds, held, version, log=print, names=None, overrides=None):
    main = measure(env, seeds, log, names=names, version=version, overrides=overrides)
    return main, (measure(env, held, log, names=names, version=version, overrides=overrides) if held else None)


def calibrate(envs=None, episodes=10, out=None, log=print, holdout=10, workers=1, version=None,
              holdout_start=None, overrides=None, tasks=None):
    """Measure every env of ``version`` (default: the default version) and write
    ``tasks/<version>/CALIBRATION.md`` (or ``out``).

    The tuning seeds are ``0..episodes-1``; ``holdout`` > 0 measures every task
    again on the next ``holdout`` seeds, which the parameters were not chosen
    on (a guard against tuning to the tuning seeds), and reports the bounds on
    both; ``holdout_start`` (>= ``episodes``, default ``episodes``) moves the
    held-out seeds to ``holdout_start..holdout_start+holdout-1``, past seeds
    the tables were tuned on beyond the tuning seeds measured here. ``workers`` > 1 measures the envs in that many processes (results
    are identical: every episode is seeded). ``overrides`` (``{env: {task: {key:
    value}}}`` or a list of ``"ENV/TASK.KEY=VALUE"``, :func:`parse_overrides`) and
    ``tasks`` (task names; clean is always measured) make a candidate's report,
    written to ``out`` (required: the version's own file describes its tables,
    all of them). Returns (tuning results, path written).
    """
    from residual_bench import experts
    from residual_bench._resources import data_dir
    from residual_bench.agents.checkpoint import atomic_write
    from residual_bench.registry import protocol, resolve

    version = _version(version)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 2:
        raise ValueError(f"episodes = {episodes!r} is invalid: must be an int >= 2")
    if isinstance(holdout, bool) or not isinstance(holdout, int) or holdout < 0 or holdout == 1:
        raise ValueError(f"holdout = {holdout!r} is invalid: must be 0 (no held-out check) or an int >= 2")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers = {workers!r} is invalid: must be an int >= 1")
    known = protocol(version).envs
    envs = tuple(known if envs is None else envs)
    bad = [e for e in envs if e not in known]
    if bad or not envs:
        raise ValueError(f"envs = {list(envs)!r} is invalid: must be a non-empty subset of {list(known)}")
    if overrides is not None and not isinstance(overrides, dict):
        overrides = parse_overrides(overrides, version)
    overrides = overrides or {}
    bad = sorted(set(overrides) - set(envs))
    if bad:
        raise ValueError(f"overrides for env(s) {bad} that are not calibrated here (envs = {list(envs)})")
    check_overrides(overrides, version)  # a dict is checked like the parsed items, before any episode
    names = None
    if tasks is not None:
        tasks = list(tasks)
        unknown = [t for t in tasks if t not in ALL_NAMES]
        if unknown or not tasks:
            raise ValueError(f"tasks = {tasks!r} is invalid: must be a non-empty subset of {ALL_NAMES}")
        names = ["clean"] + [t for t in ALL_NAMES[1:] if t in tasks]
    own = os.path.join(data_dir("tasks"), version, "CALIBRATION.md")
    if (overrides or names) and (out is None or os.path.realpath(out) == os.path.realpath(own)):
        raise ValueError(f"a candidate (overrides) or a partial calibration (tasks) is not tasks/{version}/"
                         "CALIBRATION.md, which describes the version's tables, all of them: give out=PATH "
                         "(another file)")
    cal_bounds = version_bounds(version)
    seeds = list(range(episodes))
    start = episodes if holdout_start is None else holdout_start
    if isinstance(start, bool) or not isinstance(start, int) or start < episodes:
        raise ValueError(f"holdout_start = {holdout_start!r} is invalid: must be an int >= episodes = {episodes} "
                         "(held-out seeds must not be tuning seeds)")
    held = list(range(start, start + holdout))
    if workers > 1 and len(envs) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(envs)), mp_context=multiprocessing.get_context("spawn")) as ex:
            futs = {env: ex.submit(_measure_env, env, seeds, held, version, print, names, overrides.get(env))
                    for env in envs}
            measured = {env: f.result() for env, f in futs.items()}
    else:
        measured = {env: _measure_env(env, seeds, held, version, log, names, overrides.get(env)) for env in envs}
    all_results, params, infos, held_results = {}, {}, {}, {}
    for env in [e for e in known if e in envs]:  # the report in the protocol's env order
        # (the envs are measured in the order given: put the slowest first when workers < envs)
        all_results[env], h = measured[env]
        if h is not None:
            held_results[env] = h
        over = overrides.get(env, {})
        params[env] = {m: resolve(f"{env}/{m}-{version}", **task_overrides(over, m)).components[0].params
                       for m in PERTURBED}
        for sched in ("ramp", "switch"):  # per-schedule mode parameters ([schedules.<s>.<mode>]), if any
            for m in PERTURBED:
                p = resolve(f"{env}/{sched}-{m}-{version}",
                            **task_overrides(over, f"{sched}-{m}")).components[0].params
                diff = {k: v for k, v in p.items() if k in params[env][m] and v != params[env][m][k]}
                if diff:
                    params[env][f"{sched}-{m}"] = diff
        infos[env] = experts.load(env).manifest
    command = (f"residual-bench calibrate --version {version} --envs {','.join(envs)} --episodes {episodes} "
               f"--holdout {holdout}" + (f" --holdout-start {start}" if holdout and start != episodes else "")
               + (f" --tasks {','.join(names[1:])}" if names else "")
               + "".join(f" --set {x}" for x in _override_items(overrides)))
    text = render(all_results, seeds, params, infos, held_results, held, version=version, bounds=cal_bounds,
                  overrides=overrides, command=command)
    out = out or own
    atomic_write(out, text.encode())
    return all_results, out
