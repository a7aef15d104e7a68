"""End to end at a tiny budget, through Ray: train, evaluate paired, store, entries, board."""

import json

import numpy as np
import pytest

from residual_bench.protocol import api, leaderboard
from residual_bench.protocol.store import ResultsStore

TASKS = ["hopper/clean", "hopper/switch-stress"]
REPS = ("raw", "action_moments")


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    store_path, out = str(root / "results.sqlite"), str(root / "board")
    logs = []
    summary = api.run_baselines(budget="smoke", envs=("hopper",), representations=REPS, tasks=TASKS,
                                store=store_path, out=out, num_cpus=2, train_steps=600, log=logs.append)
    return summary, store_path, out, logs


def test_runs_done_through_ray(baseline_run):
    summary, store_path, out, logs = baseline_run
    assert summary.ok and len(summary.done) == 4 and not summary.failed, summary
    store = ResultsStore(store_path)
    runs = store.runs()
    assert {(r["representation"], r["seed"]) for r in runs} == {(r, s) for r in REPS for s in (0, 1)}
    assert all(r["status"] == "done" and r["checksums"]["policy"] for r in runs)
    eps = store.episodes()
    assert len(eps) == 4 * 2 * 2  # runs x tasks x eval seeds
    # the expert's return is paired on the same (task, seed) and identical across runs
    by_key = {}
    for e in eps:
        by_key.setdefault((e["task"], e["eval_seed"]), set()).add(e["return_expert"])
    assert all(len(v) == 1 for v in by_key.values())


def test_entries_and_board(baseline_run):
    summary, store_path, out, _ = baseline_run
    store = ResultsStore(store_path)
    rows = leaderboard.parse_board(open(f"{out}/README.md").read())
    assert {r["name"] for r in rows} == set(REPS)
    for rep in REPS:
        entry = json.load(open(f"{out}/entries/{rep}.json"))
        assert entry["episodes_checksum"] == store.episodes_checksum(rep)
        diffs = [e["return_residual"] - e["return_expert"] for e in store.episodes(entry=rep)]
        agg = entry["aggregates"]
        assert agg["headline"]["n_runs"] == 2 and agg["headline"]["provisional"] is True
        per_env = agg["per_env"]["hopper"]
        mean = per_env["mean_diff"] if isinstance(per_env, dict) else per_env
        assert mean == pytest.approx(np.mean(diffs), abs=1e-9)
    for name in ("index.html", "diff_by_task.png", "heatmap_hopper.png"):
        assert (open(f"{out}/{name}", "rb").read())


def test_resume_skips_completed_runs(baseline_run):
    summary, store_path, out, _ = baseline_run
    again = api.run_baselines(budget="smoke", envs=("hopper",), representations=REPS, tasks=TASKS,
                              store=store_path, out=out, num_cpus=2, train_steps=600, log=lambda s: None)
    assert len(again.skipped) == 4 and not again.done and not again.failed
