"""Calibrating the v1 perturbations against the shipped experts.

``residual-bench calibrate`` measures, per env, the expert's return R(pi0) on
every fixed, ramp and switch task (seeds 0..N-1, deterministic), and an
**oracle residual** where the mode can be inverted from privileged
information, then writes ``tasks/v1/CALIBRATION.md``:

* mismatch: ``u = M^-1 (b - c)`` (per actuator ``(b_j - c_j) / g_j``);
* nonlinear: the inverse of ``h`` on its range,
  ``u = sign(b) (dz + (1 - dz) (|b| / s)^(1/p))`` for ``|b| <= s`` (beyond the
  range, ``|u| = 1``, the closest reachable);
* delay and stress have **no exact inverse**: a delay would need the future
  expert actions, and stress adds unobservable noise behind a lag; no oracle
  is reported for them.

Under a schedule the oracle inverts the map at the current severity. The
oracle acts through the residual env, so its correction is bounded by
``alpha``: ``delta = clip((u* - b) / alpha, -1, 1)``.

The bounds checked (the design issue's): each non-clean fixed mode lowers the
expert's mean return by at least 20% of clean, and where an oracle exists it
recovers at least half of that loss.
"""

from __future__ import annotations

import datetime
import os

import numpy as np

from residual_bench.protocol.core import PassiveActor

ENVS = ("hopper", "walker2d", "ant")
PERTURBED = ("delay", "mismatch", "nonlinear", "stress")
INVERTIBLE = ("mismatch", "nonlinear")
MIN_DROP = 0.20
MIN_RECOVERY = 0.5


def oracle_command(b, info):
    """The command whose applied control equals b under the current hidden map."""
    mode, lam, p = info["mode"], info["severity"], info["params"]
    b = np.asarray(b, dtype=np.float64)
    if lam == 0.0 or mode == "clean":
        return b
    if mode == "mismatch":
        g = 1.0 + lam * (p["gains"] - 1.0)
        c = lam * p["biases"]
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


ALL_NAMES = ["clean"] + list(PERTURBED) + [f"{s}-{m}" for s in ("ramp", "switch") for m in PERTURBED]


def measure(env, seeds=range(10), log=print, names=None):
    """Returns {task name: {"expert": [returns], "oracle": [returns] or None}}."""
    from residual_bench import load_residual
    from residual_bench.protocol.core import _ZeroResidual, run_episode

    names = ALL_NAMES if names is None else names
    out = {}
    for name in names:
        mode = name.split("-")[-1]
        exp, orc = [], []
        for s in seeds:
            e = load_residual(f"{env}/{name}", seed=int(s))
            exp.append(run_episode(e, _ZeroResidual(e.m)))
            if mode in INVERTIBLE:
                e = load_residual(f"{env}/{name}", seed=int(s))
                orc.append(run_episode(e, OracleResidual(e)))
        out[name] = {"expert": exp, "oracle": orc or None}
        log(f"[{env}] {name}: expert {np.mean(exp):.1f}" + (f", oracle {np.mean(orc):.1f}" if orc else ""))
    return out


def check_bounds(results):
    """List of (task, bound, value, ok) for the fixed modes."""
    clean = float(np.mean(results["clean"]["expert"]))
    rows = []
    for mode in PERTURBED:
        r = results[mode]
        loss = clean - float(np.mean(r["expert"]))
        drop = loss / clean if clean > 0 else float("nan")
        rows.append((mode, "drop >= 20%", drop, bool(drop >= MIN_DROP)))
        if r["oracle"] is not None:
            rec = (float(np.mean(r["oracle"])) - float(np.mean(r["expert"]))) / loss if loss > 0 else float("nan")
            rows.append((mode, "oracle recovers >= 50% of the loss", rec, bool(rec >= MIN_RECOVERY)))
    return rows


def _bounds_table(results):
    rows = ["| bound | task | value | met |", "| --- | --- | --- | --- |"]
    for task, bound, value, ok in check_bounds(results):
        rows.append(f"| {bound} | {task} | {value:.2f} | {'yes' if ok else '**no**'} |")
    return rows


def render(all_results, seeds, params_by_env, experts_info, holdout=None, holdout_seeds=()):
    lines = ["# v1 calibration against the shipped experts", "",
             f"Generated by `residual-bench calibrate` on {datetime.date.today().isoformat()}; "
             f"{len(seeds)} episodes per task (seeds {seeds[0]}..{seeds[-1]}), deterministic expert, "
             "undiscounted return (mean ± SD).", "",
             "Bounds: each non-clean fixed mode lowers the expert's return by ≥ 20% of clean; where an "
             "oracle exists (mismatch, nonlinear: exact inverse from privileged info, through the residual "
             "env with α = 0.3) it recovers ≥ 50% of that loss. Delay and stress have no exact inverse "
             "(a delay needs future expert actions; stress adds unobservable noise behind a lag).", ""]
    for env, results in all_results.items():
        info = experts_info.get(env, {})
        lines += [f"## {env}", "",
                  f"Expert: {info.get('training_steps', '?')} SAC steps, sha256 `{str(info.get('sha256', '?'))[:12]}…`.", "",
                  "| task | expert R(π0) | oracle | drop vs clean |", "| --- | --- | --- | --- |"]
        clean = float(np.mean(results["clean"]["expert"]))
        for name, r in results.items():
            e = np.asarray(r["expert"])
            o = np.asarray(r["oracle"]) if r["oracle"] is not None else None
            drop = (clean - e.mean()) / clean if clean > 0 else float("nan")
            lines.append(f"| {name} | {e.mean():.1f} ± {e.std(ddof=1):.1f} | "
                         + (f"{o.mean():.1f} ± {o.std(ddof=1):.1f}" if o is not None else "—")
                         + f" | {'' if name == 'clean' else f'{drop:.0%}'} |")
        lines += [""] + _bounds_table(results)
        if holdout and env in holdout:
            lines += ["", f"Held-out check on seeds {holdout_seeds[0]}..{holdout_seeds[-1]} (not the seeds the "
                      "parameters were chosen on; fixed modes only):", ""] + _bounds_table(holdout[env])
        lines += ["", "Parameters: " + "; ".join(f"{m}: " + ", ".join(f"{k}={v:g}" for k, v in sorted(p.items()))
                                             for m, p in params_by_env[env].items() if p), ""]
    return "\n".join(lines) + "\n"


def _measure_env(env, seeds, held, log=print):
    main = measure(env, seeds, log)
    return main, (measure(env, held, log, names=["clean"] + list(PERTURBED)) if held else None)


def calibrate(envs=ENVS, episodes=10, out=None, log=print, holdout=0, workers=1):
    """Measure every env, write CALIBRATION.md; ``holdout`` > 0 also checks the
    fixed-mode bounds on the next ``holdout`` seeds, which the parameters were
    not chosen on (a guard against tuning to seeds 0..episodes-1). ``workers``
    > 1 measures the envs in that many processes (results are identical: every
    episode is seeded)."""
    from residual_bench import experts
    from residual_bench._resources import data_dir
    from residual_bench.agents.checkpoint import atomic_write
    from residual_bench.registry import resolve

    if episodes < 2 or holdout < 0 or holdout == 1:
        raise ValueError(f"episodes = {episodes} must be >= 2 and holdout = {holdout} must be 0 or >= 2")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers = {workers!r} must be an int >= 1")
    seeds = list(range(episodes))
    held = list(range(episodes, episodes + holdout))
    if workers > 1 and len(envs) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(envs)), mp_context=multiprocessing.get_context("spawn")) as ex:
            futs = {env: ex.submit(_measure_env, env, seeds, held) for env in envs}
            measured = {env: f.result() for env, f in futs.items()}
    else:
        measured = {env: _measure_env(env, seeds, held, log) for env in envs}
    all_results, params, infos, held_results = {}, {}, {}, {}
    for env in envs:
        all_results[env], h = measured[env]
        if h is not None:
            held_results[env] = h
        params[env] = {m: resolve(f"{env}/{m}").components[0].params for m in PERTURBED}
        infos[env] = experts.load(env).manifest
    text = render(all_results, seeds, params, infos, held_results, held)
    out = out or os.path.join(data_dir("tasks"), "v1", "CALIBRATION.md")
    atomic_write(out, text.encode())
    return all_results, out
