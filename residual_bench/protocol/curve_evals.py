"""Later evaluations of curve runs: their shipped checkpoint policies on more tasks.

A curve run is evaluated, while it trains, on its spec's tasks (default the
fixed suite). Its policy at each checkpoint is shipped (``policies/<key>/<cp>.msgpack``
+ sha256), and the evaluation actor is a deterministic function of that policy
(``verify.residual_actor`` rebuilds it bit for bit, which is what verification
relies on). So the same run can be evaluated afterwards on tasks it did not
see -- the ramp and switch suites the paper's rows need -- for the cost of the
episodes, without training again: :func:`evaluate_more`.

The episodes go to ``evals/<key>.csv`` (the run CSV's columns), and
``evals/<key>.json`` records, per evaluation, the checkpoint, the tasks, the
evaluation seeds (the run's own), the policy's sha256, the platform and the
code version. They are the run's episodes on those tasks for every reader
(``curves.live_runs``, the per-task tables, ``reproduce``, the board); the curve
summary, the budget rule and the recipe table pool the fixed suite on each run's
own evaluation seeds only (``curves.own_seeds``), so ramp, switch and extra seeds
never move a curve (a fixed task a run did not evaluate while training does enter
it, on the run's own seeds).
``episodes`` beyond a run's own count (e.g. 10 where it trained with 5, the
standard budget's count) adds evaluation seeds on every task of the suites.
``curves --verify`` re-runs a sample of them too (exactly where their platform
is this one). A task a run already has episodes for at a checkpoint is never
evaluated twice.
"""

from __future__ import annotations

import os
import time

import residual_bench.benchmark as benchmark
from residual_bench.protocol import core, curves, platform

__all__ = ["evaluate_more", "command"]


def command(env, representations, checkpoint, *, version=None, out=None):
    """The ``residual-bench curves-eval`` command line that evaluates the runs of
    ``representations`` (built-in baseline names) on ``env`` at ``checkpoint`` on
    every task of the standard budget's suites, at its paired episodes per task
    (``--out`` / ``--version`` only where not the defaults)."""
    version = benchmark.normalize_version(version)
    std = benchmark.protocol(version).budget("standard")
    return (f"residual-bench curves-eval --episodes {std.eval_episodes} --suites {','.join(std.suites)} "
            f"--envs {env} --representations {','.join(representations)} --checkpoints {checkpoint}"
            + (f" --out {out}" if out else "")
            + (f" --version {version}" if version != benchmark.default_version() else ""))


def _missing_by_seeds(tasks, seeds, seen, cp):
    """``{missing seeds: [tasks]}``: each task of ``tasks`` grouped by the seeds of
    ``seeds`` it has no episode for at checkpoint ``cp`` (``seen``: ``(cp, task, seed)``)."""
    groups = {}
    for t in tasks:
        miss = tuple(s for s in seeds if (cp, t, s) not in seen)
        if miss:
            groups.setdefault(miss, []).append(t)
    return groups


def evaluate_more(out, suites, *, checkpoints=None, envs=None, representations=None, episodes=None,
                  log=print):
    """Evaluate the runs under ``out`` at their finished ``checkpoints`` (default:
    each run's last) on the tasks of ``suites`` and the evaluation seeds they have no
    episodes for (module doc); ``envs`` / ``representations`` select runs.
    ``episodes`` (default: each run's own count) paired episodes per task: the
    version's first ``episodes`` evaluation seeds, so more than a run's own count adds
    seeds on every task, the ones it evaluated while training included. Returns
    ``{"runs", "episodes"}`` (what was added)."""
    from residual_bench.protocol import verify as V

    if isinstance(suites, str) or not suites:
        raise ValueError(f"suites must be a non-empty list of suite names, got {suites!r}")
    if checkpoints is not None:
        checkpoints = curves.positive_ints("checkpoints", checkpoints)
    if episodes is not None and (isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1):
        raise ValueError(f"episodes must be a positive int (paired episodes per task), got {episodes!r}")
    curves.adopt_left_extras(out)
    runs = curves.live_runs(out)
    if not runs:
        raise ValueError(f"no curve runs under {out!r} (expected {os.path.join(out, 'runs')}/)")
    added_runs = added_eps = 0
    for status, rows in runs:
        spec = status["spec"]
        curves.check_suites(suites, spec["benchmark_version"])
        if (envs and spec["env"] not in envs) or (representations and spec["representation"] not in representations):
            continue
        key = spec["run_key"]
        done = [int(c) for c in status.get("checkpoints_done", ())]
        at = done[-1:] if checkpoints is None else [c for c in done if c in checkpoints]
        if not at:
            continue
        seeds = [int(s) for s in spec["eval_seeds"]]
        if episodes is not None:
            base = benchmark.protocol(spec["benchmark_version"]).eval_seed_base
            seeds = [base + i for i in range(episodes)]
        curves.drop_stale_extras(out, key, status, done, log)   # an old policy's episodes: evaluate again
        seen = {curves.episode_id(r) for r in rows}
        row = rspec = factory = None
        ext, ext_rows = curves.extras(out, key)
        ext = ext or {"run_key": key, "evaluations": []}
        label = f"{spec['env']}/{spec['mixture']}/{spec['representation']}/seed{spec['seed']}"
        for cp in at:
            todo = _missing_by_seeds(curves.env_tasks(spec["benchmark_version"], spec["env"], suites),
                                     seeds, seen, cp)
            if not todo:
                continue
            if row is None:
                row, rspec, factory = curves.run_row(key, spec)
            sha = status["policy_sha256"][str(cp)]
            policy = curves.shipped_policy(out, key, status, cp)
            actor = None
            for eval_seeds, tasks in todo.items():
                t0 = time.time()
                espec = dict(spec, eval_tasks=tasks, eval_seeds=list(eval_seeds))
                expert_rets = curves.cached_expert_returns(espec, out, log)
                if actor is None:
                    actor = V.residual_actor(row, policy, rspec, factory, tasks[0], int(eval_seeds[0]))
                eps, _ = core.evaluate_paired(rspec, actor, tasks, list(eval_seeds), factory, expert_rets)
                for ep in eps:
                    ext_rows.append({"benchmark_version": spec["benchmark_version"], "env": spec["env"],
                                     "mixture": spec["mixture"], "representation": spec["representation"],
                                     "seed": spec["seed"], "checkpoint": cp, "steps": status["steps"][str(cp)],
                                     "task": ep["task"], "eval_seed": ep["eval_seed"],
                                     "return_residual": f"{ep['return_residual']:.4f}",
                                     "return_expert": f"{ep['return_expert']:.4f}",
                                     "diff": f"{ep['return_residual'] - ep['return_expert']:.4f}",
                                     "run_key": key})
                ext["evaluations"].append({"checkpoint": cp, "tasks": tasks, "eval_seeds": list(eval_seeds),
                                           "policy_sha256": sha, "platform": platform.signature(),
                                           "code_version": core.code_version(), "date": core.today(),
                                           "wall_s": round(time.time() - t0, 1)})
                js, cs = curves.extra_paths(out, key)
                os.makedirs(os.path.dirname(js), exist_ok=True)
                curves.write_csv(cs, curves.EPISODE_COLUMNS, ext_rows)   # episodes first: the json names them
                curves.write_json(js, ext)
                added_eps += len(eps)
                log(f"[curves] {label} @ {cp}: evaluated on {len(tasks)} more task(s) x {len(eval_seeds)} "
                    f"seed(s) in {time.time() - t0:.0f}s")
            added_runs += 1        # one run checkpoint, however many seed groups its tasks took
    return {"runs": added_runs, "episodes": added_eps}
