"""End to end at a tiny budget: train, evaluate paired, store, entries, board.

The numbers of each entry are recomputed here directly from the store's
episodes (per task, per run, per env) and must equal what the entry reports;
privilege is measured per run and carried into the entry.
"""

import json

import numpy as np
import pytest

from residual_bench.protocol import api, leaderboard
from residual_bench.protocol.aggregate import canonical_task
from residual_bench.protocol.store import ResultsStore

TASKS = ["hopper/clean", "hopper/switch-stress"]
REPS = ("raw", "oracle")  # oracle: privileged, and declared so
STEPS = 300
VERSION = "v1"


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    store_path, out = str(root / "results.sqlite"), str(root / "board")
    logs = []
    summary = api.run_baselines(budget="smoke", envs=("hopper",), representations=REPS, tasks=TASKS,
                                store=store_path, out=out, address="local-serial",
                                train_steps=STEPS, version=VERSION, log=logs.append)
    return summary, store_path, out, logs


def test_runs_done_paired_and_identified(baseline_run):
    summary, store_path, out, logs = baseline_run
    assert summary.ok and len(summary.done) == 4 and not summary.failed, summary
    with ResultsStore(store_path) as store:
        runs = store.runs()
        assert {(r["representation"], r["seed"]) for r in runs} == {(r, s) for r in REPS for s in (0, 1)}
        assert all(r["status"] == "done" and r["checksums"]["policy"] for r in runs)
        assert {r["identity"]["train_steps"] for r in runs} == {STEPS}
        assert {r["representation"]: r["privileged_used"] for r in runs} == \
            {"raw": False, "oracle": True}
        eps = store.episodes()
        assert len(eps) == 4 * 2 * 2  # runs x tasks x eval seeds
        # the expert's return is paired on the same (task, seed), identical
        # across runs, and the store's cached value
        by_key = {}
        for e in eps:
            by_key.setdefault((e["task"], e["eval_seed"]), set()).add(e["return_expert"])
        assert all(len(v) == 1 for v in by_key.values())
        from residual_bench.protocol import platform

        key = f"{runs[0]['identity']['expert_sha256']}@{platform.key()}"   # the cache is per platform
        for (task, seed), (r,) in by_key.items():
            assert store.get_expert_return(task, seed, VERSION, key) == r


def test_entries_equal_a_direct_computation_from_the_episodes(baseline_run):
    summary, store_path, out, _ = baseline_run
    with ResultsStore(store_path) as store:
        for rep in REPS:
            entry = json.load(open(f"{out}/entries/{rep}.json"))
            leaderboard.verify_entry(entry, store)
            ids = sorted(r["run_id"] for r in store.runs(entry=rep))
            assert entry["run_ids"] == ids
            assert entry["privileged"] is (rep == "oracle")
            assert entry["privileged_runs"] == (ids if rep == "oracle" else [])
            assert entry["episodes_checksum"] == store.episodes_checksum(rep, run_ids=ids)

            eps = store.episodes(run_ids=ids)
            runs = {e["run_id"]: e["seed"] for e in eps}
            per_cell = {}  # (task, run) -> diffs over eval seeds
            expert = {}    # task -> expert returns
            for e in eps:
                task = canonical_task(e["task"], VERSION)
                per_cell.setdefault((task, e["run_id"]), []).append(
                    e["return_residual"] - e["return_expert"])
                expert.setdefault(task, []).append(e["return_expert"])
            agg = entry["aggregates"]
            assert agg["n_runs"] == 2 and agg["n_episodes"] == len(eps) == 2 * 2 * 2
            groups = {g["task"]: g for g in agg["groups"]}
            assert set(groups) == {canonical_task(t, VERSION) for t in TASKS}
            for task, g in groups.items():
                by_seed = sorted((runs[rid], np.mean(d)) for (t, rid), d in per_cell.items()
                                 if t == task)
                assert g["seeds"] == [s for s, _ in by_seed] == [0, 1]
                assert g["run_diffs"] == pytest.approx([d for _, d in by_seed], abs=1e-9)
                assert g["mean"] == pytest.approx(np.mean([d for _, d in by_seed]), abs=1e-9)
                assert g["r_task"] == pytest.approx(np.mean(expert[task]), abs=1e-9)
            clean = canonical_task("hopper/clean", VERSION)
            assert groups[clean]["r_clean"] == pytest.approx(np.mean(expert[clean]), abs=1e-9)
            cells = [np.mean(d) for d in per_cell.values()]
            assert agg["per_env"]["hopper"]["mean_diff"] == pytest.approx(np.mean(cells), abs=1e-9)
            assert agg["per_env"]["hopper"]["n_cells"] == len(cells) == 4
            assert agg["headline"]["n_runs"] == 2 and agg["headline"]["provisional"] is True
    readme = open(f"{out}/README.md").read()
    assert all(rep in readme for rep in REPS)


def test_resume_skips_completed_runs(baseline_run):
    summary, store_path, out, _ = baseline_run
    again = api.run_baselines(budget="smoke", envs=("hopper",), representations=REPS, tasks=TASKS,
                              store=store_path, out=out, address="local-serial",
                              train_steps=STEPS, version=VERSION, log=lambda s: None)
    assert sorted(again.skipped) == sorted(summary.done) and not again.done and not again.failed
