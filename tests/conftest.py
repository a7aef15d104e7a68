import os

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import warnings

warnings.filterwarnings("ignore", message=".*DISPLAY.*")


import hashlib  # noqa: E402
import json  # noqa: E402

import pytest  # noqa: E402


def fake_policy_sha(key, checkpoint):
    """The sha256 :func:`_write_curve_run` records for run ``key``'s policy at ``checkpoint``
    (no policy file is written): what a later evaluation of that policy names."""
    return hashlib.sha256(f"{key}@{checkpoint}".encode()).hexdigest()


def _write_curve_run(runs_dir, key, rep, seed, diffs_by_checkpoint, *, mixture="train-mixed",
                     hyperparameters=None, tasks=("hopper/nonlinear-v2",), env="hopper", entry=None,
                     privileged_used=False):
    """A curve run's files as ``residual-bench curves`` writes them (runs/<key>.json + .csv)."""
    spec = {"benchmark_version": "v2", "env": env, "mixture": mixture, "representation": rep, "seed": seed,
            "entry": entry or rep, "run_key": key,
            "hyperparameters": hyperparameters or {}, "eval_tasks": list(tasks),
            "checkpoints": sorted(diffs_by_checkpoint)}
    cps = sorted(diffs_by_checkpoint)
    spec["eval_seeds"] = [10000 + i for i in range(max(len(d) for d in diffs_by_checkpoint.values()))]
    (runs_dir / f"{key}.json").write_text(json.dumps({
        "spec": spec, "checkpoints_done": cps, "steps": {str(c): c for c in cps},
        "policy_sha256": {str(c): fake_policy_sha(key, c) for c in cps},
        "privileged_used": privileged_used,
        "train_wall_s": {str(c): c / 100 for c in cps}}))
    lines = ["benchmark_version,env,mixture,representation,seed,checkpoint,steps,task,eval_seed,"
             "return_residual,return_expert,diff,run_key"]
    for cp, diffs in diffs_by_checkpoint.items():
        for task in tasks:
            for i, d in enumerate(diffs):
                lines.append(f"v2,{env},{mixture},{rep},{seed},{cp},{cp},{task},{10000 + i},{1000 + d},1000,{d},{key}")
    (runs_dir / f"{key}.csv").write_text("\n".join(lines) + "\n")


@pytest.fixture
def write_curve_run():
    """``write_curve_run(runs_dir, key, rep, seed, {checkpoint: [diff, ...]}, ...)``: a curve
    run's files as ``residual-bench curves`` writes them, without training."""
    return _write_curve_run


@pytest.fixture
def policy_sha():
    """``policy_sha(key, checkpoint)``: the sha256 ``write_curve_run`` records for a run's
    policy there, what a later evaluation of that policy names."""
    return fake_policy_sha
