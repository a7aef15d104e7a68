"""The board's learning-curve groups: curve runs at a checkpoint, ranked per env."""

import numpy as np
import pytest

from residual_bench.protocol import stats
from residual_bench.protocol.aggregate import headline_matrices
from residual_bench.protocol.board.curve_board import (
    curve_budget,
    curve_entries,
    curve_groups,
    default_checkpoints,
)
from residual_bench.protocol.board.render import parse_board, render_board
from residual_bench.protocol.curves import builtin_baselines

TASKS = ("hopper/clean-v2", "hopper/nonlinear-v2")


@pytest.fixture
def curves_dir(tmp_path, write_curve_run):
    out = tmp_path / "leaderboard" / "curves" / "v2"
    runs = out / "runs"
    runs.mkdir(parents=True)
    for seed in range(3):
        write_curve_run(runs, f"raw{seed}", "raw", seed, {50000: [0.0], 100000: [10.0, 30.0]}, tasks=TASKS)
        write_curve_run(runs, f"arg{seed}", "action_rg", seed, {50000: [0.0], 100000: [200.0 + seed]},
                        tasks=TASKS)
        write_curve_run(runs, f"orc{seed}", "oracle", seed, {100000: [500.0]}, tasks=TASKS,
                        privileged_used=True)
    # two seeds only: listed, not ranked
    for seed in range(2):
        write_curve_run(runs, f"prg{seed}", "phase_rg", seed, {100000: [900.0]}, tasks=TASKS)
    # never on the board: a recipe probe, a run that stopped at 50k (absent at 100k)
    write_curve_run(runs, "probe", "rg", 0, {100000: [5000.0]}, tasks=TASKS,
                    hyperparameters={"sac": {"delta_l2": 0.1}})
    write_curve_run(runs, "short", "moments", 0, {50000: [7000.0]}, tasks=TASKS)
    # the safe-mix baseline on its own mixture, and history trained on it by --mixture
    write_curve_run(runs, "hsm", "history_safe_mix", 0, {100000: [-1.0]}, mixture="train-safe-mix", tasks=TASKS)
    write_curve_run(runs, "hmx", "history", 0, {100000: [-2.0]}, mixture="train-safe-mix", tasks=TASKS)
    # another env: its own group
    write_curve_run(runs, "w0", "raw", 0, {100000: [-50.0]}, env="walker2d",
                    tasks=("walker2d/clean-v2", "walker2d/mismatch-v2"))
    return out


def test_entries_are_the_aggregates_of_the_runs_at_the_checkpoint(curves_dir):
    entries = {(e["env"], e["entry"]): e for e in curve_entries(curves_dir, 100000, version="v2")}
    assert sorted(entries) == [
        ("hopper", "action_rg"), ("hopper", "history (train-safe-mix)"), ("hopper", "history_safe_mix"),
        ("hopper", "oracle"), ("hopper", "phase_rg"), ("hopper", "raw"), ("walker2d", "raw")]
    raw = entries[("hopper", "raw")]
    agg = raw["aggregates"]
    assert raw["manifest"]["budget"] == curve_budget(100000) == "curve-100000"
    assert agg["n_runs"] == 3 and agg["train_seeds"] == [0, 1, 2] and agg["n_episodes"] == 3 * 2 * 2
    assert agg["per_env"]["hopper"]["mean_diff"] == pytest.approx(20.0)   # the 50k episodes never enter
    assert agg["headline"]["n_runs"] == 3 and raw["run_ids"] == ["raw0", "raw1", "raw2"]
    assert not raw["privileged"] and entries[("hopper", "oracle")]["privileged"]
    assert entries[("hopper", "oracle")]["privileged_runs"] == ["orc0", "orc1", "orc2"]
    arg = entries[("hopper", "action_rg")]["aggregates"]
    (nl,) = [g for g in arg["groups"] if g["task"] == "hopper/nonlinear-v2"]
    assert nl["run_diffs"] == [200.0, 201.0, 202.0] and nl["mean"] == pytest.approx(np.mean([200, 201, 202]))
    # at 50k only the runs that have episodes there
    at50 = {(e["env"], e["entry"]) for e in curve_entries(curves_dir, 50000, version="v2")}
    assert at50 == {("hopper", "raw"), ("hopper", "action_rg"), ("hopper", "moments")}


def test_an_entry_is_dated_by_the_latest_episodes_its_runs_recorded_there(curves_dir, policy_sha):
    import json

    def dated():
        return {(e["env"], e["entry"]): e["date"] for e in curve_entries(curves_dir, cp, version="v2")}

    cp = 100000
    assert set(dated().values()) == {"—"}             # runs made before runs recorded dates
    for key, dates in (("raw0", {"50000": "2026-11-30", "100000": "2026-12-01"}),
                       ("raw1", {"100000": "2026-12-03"})):
        path = curves_dir / "runs" / f"{key}.json"
        path.write_text(json.dumps(dict(json.loads(path.read_text()), dates=dates)))
    assert dated()[("hopper", "raw")] == "2026-12-03" and dated()[("hopper", "action_rg")] == "—"
    # a later evaluation at the checkpoint dates it too (and one at another checkpoint does not)
    (curves_dir / "evals").mkdir()
    (curves_dir / "evals" / "raw2.json").write_text(json.dumps({"run_key": "raw2", "evaluations": [
        {"checkpoint": 100000, "tasks": ["hopper/ramp-delay-v2"], "date": "2026-12-09",
         "policy_sha256": policy_sha("raw2", 100000)},
        {"checkpoint": 50000, "tasks": ["hopper/ramp-delay-v2"], "date": "2026-12-20",
         "policy_sha256": policy_sha("raw2", 50000)},
        {"checkpoint": 100000, "tasks": ["hopper/ramp-delay-v2"], "date": "2026-12-30",
         "policy_sha256": "0" * 64}]}))                # of a policy raw2 does not ship: no date
    assert dated()[("hopper", "raw")] == "2026-12-09"
    cp = 50000
    assert dated()[("hopper", "raw")] == "2026-12-20"
    board = curves_dir.parent.parent
    render_board(board / "entries", board, curves_dir=curves_dir)
    (raw,) = [r for r in parse_board((board / "README.md").read_text()) if r["name"] == "raw"
              and r["scope"] == "hopper"]
    assert raw["date"] == "2026-12-09"


def test_groups_rank_per_env_privileged_apart_and_name_what_is_missing(curves_dir):
    groups = curve_groups(curves_dir, version="v2")
    assert default_checkpoints("v2") == (100000,)
    assert [g.title for g in groups] == ["v2 · budget curve-100000 · hopper", "v2 · budget curve-100000 · walker2d"]
    hopper, walker = groups
    assert [(r["name"], r["rank"]) for r in hopper.sections["ranked"]] == [("action_rg", 1), ("raw", 2)]
    # rank 1's gap to rank 2: the bootstrap difference of the two headlines' matrices
    first, second = (hopper.entries[n]["aggregates"]["groups"] for n in ("action_rg", "raw"))
    want = stats.difference_ci(headline_matrices(first)[1], headline_matrices(second)[1]).to_dict()
    assert hopper.sections["ranked"][0]["gap"] == want and want["diff"] > 0
    assert hopper.sections["ranked"][1]["gap"] is None
    assert [r["name"] for r in hopper.sections["privileged"]] == ["oracle"]
    assert {r["name"] for r in hopper.sections["few_seeds"]} == {
        "phase_rg", "history_safe_mix", "history (train-safe-mix)"}
    assert "raw" not in hopper.missing and "history" not in hopper.missing
    assert "rg" in hopper.missing and "moments" in hopper.missing          # probe and 50k-only runs do not count
    assert set(hopper.missing) < set(builtin_baselines()) and "raw" in builtin_baselines()
    assert [r["name"] for r in walker.sections["few_seeds"]] == ["raw"] and not walker.sections["ranked"]
    assert [g.title for g in curve_groups(curves_dir, [50000, 100000], version="v2")] == [
        "v2 · budget curve-100000 · hopper", "v2 · budget curve-100000 · walker2d", "v2 · budget curve-50000 · hopper"]
    with pytest.raises(ValueError, match="positive int.*'100k'"):
        curve_groups(curves_dir, ["100k"], version="v2")
    assert curve_groups(curves_dir.parent / "nothing", version="v2") == []


def test_the_board_shows_the_curve_groups_first_and_parses_back(tmp_path, curves_dir):
    board = curves_dir.parent.parent
    (curves_dir / "curve_hopper.png").write_bytes(b"png")
    render_board(board / "entries", board, curves_dir=curves_dir)
    md = (board / "README.md").read_text()
    rows = parse_board(md)
    assert [(r["scope"], r["budget"], r["section"], r["rank"], r["name"]) for r in rows[:3]] == [
        ("hopper", "curve-100000", "ranked", 1, "action_rg"), ("hopper", "curve-100000", "ranked", 2, "raw"),
        ("hopper", "curve-100000", "few_seeds", None, "phase_rg")]
    assert rows[-1]["scope"] == "walker2d" and rows[-1]["n_seeds"] == 1
    assert "Not trained to 100000 steps on hopper yet: action_moments" in md
    assert "(`residual-bench plan --envs hopper --checkpoint 100000` gives the commands" in md
    assert "Paired episodes per (run, task): 1–2." in md      # raw has 2 per cell, the others 1
    assert "](curves/v2/summary.csv)" in md and "![curve_hopper](curves/v2/curve_hopper.png)" in md
    assert (board / "heatmap_hopper.png").is_file() and (board / "index.html").is_file()
    # the CLI finds <out>/curves/<version> by itself
    from residual_bench.cli import main

    (board / "README.md").unlink()
    assert main(["board", "--out", str(board)]) == 0
    assert (board / "README.md").read_text() == md


def test_verify_takes_a_curve_row_by_env_and_name(tmp_path, curves_dir, monkeypatch, capsys):
    from residual_bench.cli import run
    from residual_bench.protocol import curves
    from residual_bench.protocol.verify import VerificationError, verify_board

    board = str(curves_dir.parent.parent)
    seen = {}

    def fake_verify(out, **kw):
        seen.update(kw, out=out)
        return {"runs": 3, "episodes": 6, "episodes_total": 12, "max_abs_deviation": 0.0,
                "other_platform": {"episodes": 0}}

    monkeypatch.setattr(curves, "verify_curves", fake_verify)
    (rep,) = verify_board(board, ["hopper/raw"], sample=2, all_episodes=True, seed=4)
    assert rep["entry"] == "hopper/raw @ curve-100000" and rep["episodes_total"] == 12
    # the row's runs only, at the board's checkpoint unless one is named
    assert seen["runs"] == ["raw0", "raw1", "raw2"] and seen["checkpoints"] == [100000]
    assert (seen["sample"], seen["all_episodes"], seen["seed"]) == (2, True, 4)
    verify_board(board, ["hopper/action_rg@50000"])
    assert seen["runs"] == ["arg0", "arg1", "arg2"] and seen["checkpoints"] == [50000]
    with pytest.raises(ValueError, match=r"unknown learning-curve row 'hopper/rg'.*'hopper/raw'"):
        verify_board(board, ["hopper/rg"])                   # a probe is not a board row
    with pytest.raises(ValueError, match="expected ENV/NAME or ENV/NAME@STEPS"):
        verify_board(board, ["hopper/raw@100k"])
    with pytest.raises(ValueError, match="--submission applies to a third party"):
        verify_board(board, ["hopper/raw"], submission_dir=str(tmp_path))
    monkeypatch.undo()
    # the fixture's runs have no shipped policies: the real check fails, naming the run
    with pytest.raises(VerificationError, match="curve run raw0"):
        verify_board(board, ["hopper/raw"])
    # the command prints a bad name as one line, exit status 2
    assert run(["verify", "hopper/nope", "--out", board]) == 2
    err = capsys.readouterr().err
    assert err.startswith("residual-bench: error: unknown learning-curve row 'hopper/nope'")
    assert "Traceback" not in err


def test_the_default_board_adds_a_longer_budget_where_an_env_ranks_two_entries_on_its_tasks(
        tmp_path, write_curve_run):
    out = tmp_path / "leaderboard" / "curves" / "v2"
    runs = out / "runs"
    runs.mkdir(parents=True)
    walker = ("walker2d/clean-v2", "walker2d/mismatch-v2")
    for seed in range(3):
        # hopper: raw and action_rg trained on to 200k (ranked there on both tasks), raw alone to 400k
        write_curve_run(runs, f"raw{seed}", "raw", seed,
                        {50000: [0.0], 100000: [10.0], 200000: [50.0 + seed], 400000: [60.0]}, tasks=TASKS)
        write_curve_run(runs, f"arg{seed}", "action_rg", seed, {100000: [200.0 + seed], 200000: [300.0 + seed]},
                        tasks=TASKS)
        write_curve_run(runs, f"orc{seed}", "oracle", seed, {100000: [500.0], 200000: [600.0]}, tasks=TASKS,
                        privileged_used=True)
        # walker2d: two ranked at 200k too, but on the fixed suite's task only: not comparable with 100k's table
        for key, rep in ((f"wr{seed}", "raw"), (f"wa{seed}", "action_rg")):
            write_curve_run(runs, key, rep, seed, {100000: [-50.0 - seed], 200000: [-20.0 - seed]}, env="walker2d",
                            tasks=walker)
            csv = runs / f"{key}.csv"
            csv.write_text("".join(line for line in csv.read_text().splitlines(keepends=True)
                                   if not (",200000,200000,walker2d/mismatch-v2," in line)))
    titles = [g.title for g in curve_groups(out, version="v2")]
    assert titles == ["v2 · budget curve-100000 · hopper", "v2 · budget curve-100000 · walker2d",
                      "v2 · budget curve-200000 · hopper"]
    # a named list shows what it names: the standard budget's first, then by steps
    assert [g.title for g in curve_groups(out, [400000, 200000, 100000], version="v2")] == [
        "v2 · budget curve-100000 · hopper", "v2 · budget curve-100000 · walker2d",
        "v2 · budget curve-200000 · hopper", "v2 · budget curve-200000 · walker2d",
        "v2 · budget curve-400000 · hopper"]
    at200 = curve_groups(out, version="v2")[-1]
    assert [r["name"] for r in at200.sections["ranked"]] == ["action_rg", "raw"]
    assert [r["name"] for r in at200.sections["privileged"]] == ["oracle"]
    (arg,) = [r for r in at200.sections["ranked"] if r["name"] == "action_rg"]
    assert arg["vs_ref"]["diff"] > 0 and "oracle" not in at200.missing and "rg" in at200.missing
    board = out.parent.parent
    render_board(board / "entries", board, curves_dir=out)
    md = (board / "README.md").read_text()
    assert md.index("## v2 · budget curve-100000 · walker2d") < md.index("## v2 · budget curve-200000 · hopper")
    assert "residual-bench verify hopper/NAME@200000" in md and "curve-200000 · walker2d" not in md
    assert "A longer budget than the standard 100000 steps" in md
    rows = [r for r in parse_board(md) if r["budget"] == "curve-200000"]
    assert [(r["scope"], r["section"], r["name"]) for r in rows] == [
        ("hopper", "ranked", "action_rg"), ("hopper", "ranked", "raw"), ("hopper", "privileged", "oracle")]
    # a shorter checkpoint is never added by default; named, it says what it is
    render_board(board / "entries", board / "at50k", curves_dir=out, curve_checkpoints=[50000])
    assert ("A shorter budget than the standard 100000 steps: the same runs earlier in training. Compare"
            in (board / "at50k" / "README.md").read_text())


def test_a_row_not_evaluated_on_every_task_of_its_table_is_listed_not_ranked(tmp_path, write_curve_run):
    """Ranks compare headlines over the same cells: three seeds trained to the checkpoint
    but evaluated on the fixed suite only (no ``curves-eval`` yet) are listed apart,
    with what they lack and the command that evaluates them, beside rows that have
    the ramp task too."""
    out = tmp_path / "leaderboard" / "curves" / "v2"
    runs = out / "runs"
    runs.mkdir(parents=True)
    every = TASKS + ("hopper/ramp-delay-v2",)
    for seed in range(3):
        write_curve_run(runs, f"raw{seed}", "raw", seed, {100000: [10.0]}, tasks=every)
        write_curve_run(runs, f"arg{seed}", "action_rg", seed, {100000: [900.0]}, tasks=TASKS)
        write_curve_run(runs, f"mom{seed}", "moments", seed, {100000: [5.0]}, tasks=every)
    (g,) = curve_groups(out, version="v2")
    assert [r["name"] for r in g.sections["ranked"]] == ["raw", "moments"]
    assert [r["name"] for r in g.sections["few_tasks"]] == ["action_rg"]
    assert g.entries["action_rg"]["tasks_missing"] == ["hopper/ramp-delay-v2"]
    assert g.entries["raw"]["tasks_missing"] == [] and g.sections["ranked"][0]["gap"] is not None
    board = out.parent.parent
    render_board(board / "entries", board, curves_dir=out)
    md = (board / "README.md").read_text()
    assert "### Not ranked: not evaluated on every task of the table" in md
    assert "action_rg (1 task: ramp)." in md and "None yet" not in md      # (a ranked section has rows)
    assert ("`residual-bench curves-eval --episodes 10 --suites eval-fixed,eval-ramp,eval-switch --envs hopper "
            "--representations action_rg --checkpoints 100000`") in md
    assert [(r["section"], r["name"]) for r in parse_board(md)] == [
        ("ranked", "raw"), ("ranked", "moments"), ("few_tasks", "action_rg")]
    # evaluated there at last, it ranks (first)
    for seed in range(3):
        write_curve_run(runs, f"arg{seed}", "action_rg", seed, {100000: [900.0]}, tasks=every)
    (g,) = curve_groups(out, version="v2")
    assert [r["name"] for r in g.sections["ranked"]] == ["action_rg", "raw", "moments"] and not g.sections["few_tasks"]


def _standard_entry(name, per_env, seeds=(0, 1, 2), budget="standard"):
    """A board entry written the way ``submit`` writes one: runs recorded in a results
    store, then ``build_entry``; ``per_env`` = {env: (tasks, diff per seed)}."""
    import dataclasses

    from residual_bench._resources import data_dir
    from residual_bench.protocol import submission
    from residual_bench.protocol.board.entry import build_entry
    from residual_bench.protocol.store import ResultsStore

    man = submission.load_manifest(data_dir("agents") / "baselines" / "raw")
    man = submission.adapt_manifest(man, budget, list(per_env), ["train-mixed"], seeds=list(seeds), version="v2")
    man = dataclasses.replace(man, name=name)
    with ResultsStore(":memory:") as store:
        for env, (tasks, diff) in per_env.items():
            for s in seeds:
                store.record_run({"entry": name, "env": env, "mixture": "train-mixed", "representation": "raw",
                                  "seed": s, "budget": budget, "benchmark_version": "v2", "code_version": None,
                                  "identity": {}, "privileged_used": False},
                                 [{"task": t, "eval_seed": 10000 + i, "return_residual": 1000.0 + diff(s, j),
                                   "return_expert": 1000.0} for j, t in enumerate(tasks) for i in range(2)])
        return build_entry(store, man, date="2026-12-21")


def test_a_submitted_entry_at_the_standard_budget_ranks_in_the_curve_tables_of_its_envs(tmp_path, curves_dir):
    """A third party's entry trained the standard budget's 100k steps is ranked beside the
    built-in baselines' curve runs at 100k, one row per env (its headline over that env's
    cells), and not shown again in a group of its own; a smoke entry keeps its own group."""
    import json

    from residual_bench.protocol.board.curve_board import submitted_entries

    wt = ("walker2d/clean-v2", "walker2d/mismatch-v2")
    mine = _standard_entry("mine", {"hopper": (TASKS, lambda s, j: 400.0 + 10 * s + j),
                                    "walker2d": (wt, lambda s, j: -300.0 - s)})
    clash = _standard_entry("raw", {"hopper": (TASKS, lambda s, j: -5.0 + s)})
    smoke = _standard_entry("smk", {"hopper": (TASKS, lambda s, j: 1.0)}, budget="smoke")
    board = curves_dir.parent.parent
    (board / "entries").mkdir()
    for e in (mine, clash, smoke):
        (board / "entries" / f"{e['manifest']['name']}.json").write_text(json.dumps(e))
    # the hopper row is what an entry of hopper's cells alone would be
    hop_only = _standard_entry("mine", {"hopper": (TASKS, lambda s, j: 400.0 + 10 * s + j)})
    (sub_h, sub_w) = [e for e in submitted_entries([mine], 100000, "v2")]
    assert (sub_h["env"], sub_w["env"]) == ("hopper", "walker2d")
    for k in ("headline", "per_env", "per_regime", "groups", "n_runs", "train_seeds", "tasks"):
        assert sub_h["aggregates"][k] == hop_only["aggregates"][k], k
    assert sub_h["n_episodes"] == hop_only["n_episodes"] == 3 * 2 * 2
    assert sub_h["manifest"]["budget"] == "curve-100000" and sub_h["run_ids"] == mine["run_ids"]
    assert submitted_entries([smoke], 100000, "v2") == [] and submitted_entries([mine], 50000, "v2") == []

    render_board(board / "entries", board, curves_dir=curves_dir)
    md = (board / "README.md").read_text()
    rows = parse_board(md)
    hop = [(r["section"], r["rank"], r["name"]) for r in rows if r["scope"] == "hopper"]
    assert hop[:3] == [("ranked", 1, "mine"), ("ranked", 2, "action_rg"), ("ranked", 3, "raw")]
    assert ("ranked", 4, "raw (entry)") in hop
    walker = {r["name"]: r for r in rows if r["scope"] == "walker2d"}
    assert walker["mine"]["section"] == "ranked" and walker["mine"]["per_env"] == {"walker2d": pytest.approx(-301.0)}
    assert [r["budget"] for r in rows if r["name"] in ("mine", "raw (entry)")] == ["curve-100000"] * 3
    assert not any(r["budget"] == "standard" for r in rows)               # not shown twice
    assert [r["name"] for r in rows if r["budget"] == "smoke"] == ["smk"]
    assert "[mine](entries/mine.json)" in md and "[raw (entry)](entries/raw.json)" in md
    assert "ranked beside the baselines, one row per env on that env's cells: mine, raw (entry)." in md
    assert "raw" not in next(g for g in curve_groups(curves_dir, version="v2", entries=[clash])
                             if g.scope == "hopper").missing
