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
(``curves.live_runs``, the per-task tables, ``reproduce``); the curve summary
and the budget rule pool the fixed suite only, so they never move a curve.
``curves --verify`` re-runs a sample of them too (exactly where their platform
is this one). A task a run already has episodes for at a checkpoint is never
evaluated twice.
"""

from __future__ import annotations

import os
import time

from residual_bench.agents import checkpoint
from residual_bench.protocol import core, curves, platform

__all__ = ["evaluate_more"]


def evaluate_more(out, suites, *, checkpoints=None, envs=None, representations=None, log=print):
    """Evaluate the runs under ``out`` at their finished ``checkpoints`` (default:
    each run's last) on the tasks of ``suites`` they have no episodes for (module
    doc); ``envs`` / ``representations`` select runs. Returns ``{"runs", "episodes"}``
    (what was added)."""
    from residual_bench.protocol import verify as V

    if isinstance(suites, str) or not suites:
        raise ValueError(f"suites must be a non-empty list of suite names, got {suites!r}")
    if checkpoints is not None:
        checkpoints = curves.positive_ints("checkpoints", checkpoints)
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
        row, rspec, factory = curves.run_row(key, spec)
        seen = {(int(r["checkpoint"]), r["task"]) for r in rows}
        ext, ext_rows = curves.extras(out, key)
        ext = ext or {"run_key": key, "evaluations": []}
        label = f"{spec['env']}/{spec['mixture']}/{spec['representation']}/seed{spec['seed']}"
        for cp in at:
            tasks = [t for t in curves.env_tasks(spec["benchmark_version"], spec["env"], suites)
                     if (cp, t) not in seen]
            if not tasks:
                continue
            path = os.path.join(out, "policies", key, f"{cp}.msgpack")
            sha = status["policy_sha256"][str(cp)]
            try:
                checkpoint.verify(path, sha)
            except (OSError, checkpoint.ChecksumError) as exc:
                raise V.VerificationError(f"curve run {key} @ {cp}: {exc}") from None
            with open(path, "rb") as f:
                policy = f.read()
            t0 = time.time()
            espec = dict(spec, eval_tasks=tasks)
            expert_rets = curves.cached_expert_returns(espec, out, log)
            actor = V.residual_actor(row, policy, rspec, factory, tasks[0], int(spec["eval_seeds"][0]))
            episodes, _ = core.evaluate_paired(rspec, actor, tasks, spec["eval_seeds"], factory, expert_rets)
            for ep in episodes:
                ext_rows.append({"benchmark_version": spec["benchmark_version"], "env": spec["env"],
                                 "mixture": spec["mixture"], "representation": spec["representation"],
                                 "seed": spec["seed"], "checkpoint": cp, "steps": status["steps"][str(cp)],
                                 "task": ep["task"], "eval_seed": ep["eval_seed"],
                                 "return_residual": f"{ep['return_residual']:.4f}",
                                 "return_expert": f"{ep['return_expert']:.4f}",
                                 "diff": f"{ep['return_residual'] - ep['return_expert']:.4f}", "run_key": key})
            ext["evaluations"].append({"checkpoint": cp, "tasks": tasks, "eval_seeds": list(spec["eval_seeds"]),
                                       "policy_sha256": sha, "platform": platform.signature(),
                                       "code_version": core.code_version(),
                                       "wall_s": round(time.time() - t0, 1)})
            js, cs = curves.extra_paths(out, key)
            os.makedirs(os.path.dirname(js), exist_ok=True)
            curves.write_csv(cs, curves.EPISODE_COLUMNS, ext_rows)   # episodes first: the json names them
            curves.write_json(js, ext)
            added_runs += 1
            added_eps += len(episodes)
            log(f"[curves] {label} @ {cp}: evaluated on {len(tasks)} more task(s) x {len(spec['eval_seeds'])} "
                f"seed(s) in {time.time() - t0:.0f}s")
    return {"runs": added_runs, "episodes": added_eps}
