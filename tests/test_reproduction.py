"""REPRODUCTION.md (issue 12 §5): the paper's rows beside ours, from the board's
shipped runs; per-run means, then mean ± SD and a t-interval over runs."""

import json

import numpy as np
import pytest

from residual_bench.protocol import export
from residual_bench.protocol.board.reproduction import paper_rows, render_reproduction, reproduce
from residual_bench.protocol.stats import summarize
from residual_bench.protocol.store import ResultsStore


def _run(store, entry, rep, seed, budget, diffs, task="hopper/nonlinear-v2", kwargs=None, mixture="train-mixed"):
    eps = [{"task": task, "eval_seed": 10000 + i, "return_residual": 1000.0 + d, "return_expert": 1000.0}
           for i, d in enumerate(diffs)]
    eps.append({"task": "hopper/clean-v2", "eval_seed": 10000, "return_residual": 5.0, "return_expert": 0.0})
    return store.record_run({"entry": entry, "env": "hopper", "mixture": mixture, "representation": rep,
                             "seed": seed, "budget": budget, "benchmark_version": "v2", "code_version": None,
                             "identity": {"representation_kwargs": kwargs or {}}}, eps)


@pytest.fixture
def board(tmp_path):
    out = tmp_path / "leaderboard"
    with ResultsStore(str(tmp_path / "s.sqlite")) as store:
        ids = {"quick": [_run(store, "action_rg2d_seq", "action_rg2d_seq", s, "quick", [10.0 * (s + 1), 30.0 * (s + 1)])
                         for s in range(3)],
               "smoke": [_run(store, "action_rg2d_seq", "action_rg2d_seq", s, "smoke", [-500.0]) for s in range(2)],
               "kw": [_run(store, "phase_action_rg", "phase_action_rg", s, "quick", [7.0], kwargs={"keep": 6})
                      for s in range(2)],
               "other_kw": [_run(store, "phase_action_rg_all", "phase_action_rg", 0, "quick", [-99.0])]}
        for name, rids in (("action_rg2d_seq", ids["quick"] + ids["smoke"]), ("phase_action_rg", ids["kw"]),
                           ("phase_action_rg_all", ids["other_kw"])):
            export.export_runs(store, rids, str(out))
            (out / "entries").mkdir(exist_ok=True)
            (out / "entries" / f"{name}.json").write_text(json.dumps({"run_ids": rids}))
    return out


ROWS = [{"env": "hopper", "task": "nonlinear", "representation": "action_rg2d_seq", "mixture": "train-mixed",
         "mean": 103.7, "sd": 77.6},
        {"env": "hopper", "task": "nonlinear", "representation": "phase_action_rg", "mixture": "train-mixed",
         "representation_kwargs": {"keep": 12}, "label": "phase_action_rg, 12 pairs kept", "mean": 46.2,
         "sd": 6.4, "ci": [30.3, 62.1]},
        {"env": "hopper", "task": "switch-delay", "representation": "history", "mixture": "train-safe-mix",
         "mean": -82.3, "sd": 39.1}]


KW6 = dict(ROWS[1], representation_kwargs={"keep": 6}, label="phase_action_rg, 6 pairs kept")


def test_ours_is_mean_and_sd_over_runs_of_the_per_run_task_mean(board):
    seq, kw, missing = reproduce(str(board), rows=[ROWS[0], KW6, ROWS[2]], version="v2")
    want = summarize([20.0, 40.0, 60.0])      # per-run means of (10, 30) x (s + 1); smoke runs left out
    assert seq["budget"] == "quick" and seq["n"] == 3
    assert seq["ours"]["mean"] == pytest.approx(want.mean) and seq["ours"]["sd"] == pytest.approx(want.sd)
    assert seq["ours"]["ci95_low"] == pytest.approx(want.ci95_low) and seq["sign_agrees"] is True
    # representation kwargs select the runs: keep=6 only
    assert kw["n"] == 2 and kw["ours"]["mean"] == pytest.approx(7.0)
    assert missing["ours"] is None and missing["n"] == 0
    # the paper's "12 pairs kept" is every built-in's default keep: the plain run
    (kept,) = reproduce(str(board), rows=[ROWS[1]], version="v2")
    assert kept["n"] == 1 and kept["ours"]["mean"] == pytest.approx(-99.0)
    md = render_reproduction([seq, kept, missing], "v2")
    assert "| hopper nonlinear | action_rg2d_seq (train-mixed) | +103.7 ± 77.6 | +40.0 ± 20.0 |" in md
    assert "phase_action_rg, 12 pairs kept" in md and "CI [+30.3, +62.1]" in md
    assert "| hopper switch-delay | history (train-safe-mix) | -82.3 ± 39.1 | not measured yet |" in md
    assert "2 of 3 rows measured." in md


def test_a_budget_can_be_asked_for_and_smoke_never_counts(board):
    (seq,) = reproduce(str(board), rows=ROWS[:1], version="v2", budget="smoke")
    assert seq["ours"] is None
    (seq,) = reproduce(str(board), rows=ROWS[:1], version="v2", budget="standard")
    assert seq["ours"] is None


def test_the_shipped_paper_rows_are_the_issues_thirteen():
    rows = paper_rows()
    assert len(rows) == 13
    assert sum(r["mixture"] == "train-safe-mix" for r in rows) == 3
    wr = next(r for r in rows if r["env"] == "walker2d" and r["task"] == "ramp-mismatch"
              and r["representation"] == "action_rg2d_full")
    assert wr["mean"] == 1142.2 and wr["ci"] == [1081.3, 1203.1]
    assert np.isclose(sum(r["mean"] for r in rows), 111.3 + 103.7 + 91.1 + 46.2 + 414.6 + 335.9 + 388.9
                      + 1142.2 + 564.9 + 305.2 - 82.3 - 79.9 - 344.4)


def test_bad_rows_are_named(tmp_path):
    p = tmp_path / "rows.toml"
    p.write_text('[[row]]\nenv = "hopper"\ntask = "nonlinear"\nrepresentation = "raw"\nmixture = "x"\n'
                 'mean = 1.0\nsd = 1.0\nseeds = 3\n')
    with pytest.raises(ValueError, match="row 0: unknown key\\(s\\) \\['seeds'\\]"):
        paper_rows(str(p))


def test_the_safe_mix_baselines_train_on_safe_mix_and_count_for_their_representation(tmp_path):
    from residual_bench._resources import data_dir
    from residual_bench.protocol.submission import adapt_manifest, load_manifest, run_specs

    for rep in ("history", "action_rg"):
        man = load_manifest(data_dir("agents") / "baselines" / f"{rep}_safe_mix")
        twin = load_manifest(data_dir("agents") / "baselines" / rep)
        assert man.entry_point == twin.entry_point and man.mixtures == ("train-safe-mix",)
        man = adapt_manifest(man, "smoke", ["hopper"], None, version="v2")   # mixtures=None keeps its own
        specs = run_specs(man, ["hopper/switch-delay"], [10000])
        assert {s["mixture"] for s in specs} == {"train-safe-mix"}
    out = tmp_path / "lb"
    with ResultsStore(str(tmp_path / "s.sqlite")) as store:
        rids = [store.record_run({"entry": "history_safe_mix", "env": "hopper", "mixture": "train-safe-mix",
                                  "representation": "history_safe_mix", "seed": s, "budget": "quick",
                                  "benchmark_version": "v2", "code_version": None,
                                  "identity": {"entry_point": "residual_bench.baselines:history"}},
                                 [{"task": "hopper/switch-delay-v2", "eval_seed": 10000,
                                   "return_residual": 10.0 * s, "return_expert": 0.0}]) for s in range(2)]
        export.export_runs(store, rids, str(out))
    (out / "entries").mkdir()
    (out / "entries" / "history_safe_mix.json").write_text(json.dumps({"run_ids": rids}))
    (row,) = reproduce(str(out), rows=[ROWS[2]], version="v2")
    assert row["n"] == 2 and row["ours"]["mean"] == pytest.approx(5.0)


@pytest.fixture
def curves_board(board, write_curve_run):
    _curve_run = write_curve_run
    runs = board / "curves" / "v2" / "runs"
    runs.mkdir(parents=True)
    # phase_rg: seeds 0 and 1 reached 100k, seed 2 only 50k -> the row reads 100k, n = 2
    _curve_run(runs, "a0", "phase_rg", 0, {50000: [1.0, 3.0], 100000: [100.0, 300.0]})
    _curve_run(runs, "a1", "phase_rg", 1, {50000: [5.0], 100000: [400.0]})
    _curve_run(runs, "a2", "phase_rg", 2, {50000: [9.0]})
    # never counted: another recipe, another mixture, a run that did not evaluate the task
    _curve_run(runs, "b0", "phase_rg", 3, {100000: [-5000.0]}, hyperparameters={"sac": {"delta_l2": 1.0}})
    _curve_run(runs, "b1", "phase_rg", 4, {100000: [-5000.0]}, mixture="train-stress")
    _curve_run(runs, "b2", "phase_rg", 5, {100000: [-5000.0]}, tasks=("hopper/clean-v2",))
    # a representation the board has runs for: the board's value wins
    _curve_run(runs, "c0", "action_rg2d_seq", 0, {100000: [-7000.0]})
    _curve_run(runs, "c1", "action_rg2d_seq", 1, {100000: [-7000.0]})
    return board


CURVE_ROW = {"env": "hopper", "task": "nonlinear", "representation": "phase_rg", "mixture": "train-mixed",
             "mean": 305.2, "sd": 446.1}


def test_a_row_without_board_runs_is_read_from_the_learning_curves(curves_board):
    seq, row = reproduce(str(curves_board), rows=[ROWS[0], CURVE_ROW], version="v2")
    assert seq["source"] == "board" and seq["ours"]["mean"] == pytest.approx(40.0)
    assert row["source"] == "curves" and row["steps"] == 100000 and row["n"] == 2
    want = summarize([200.0, 400.0])
    assert row["ours"]["mean"] == pytest.approx(want.mean) and row["ours"]["sd"] == pytest.approx(want.sd)
    assert row["sign_agrees"] is True and row["budget"] is None
    md = render_reproduction([seq, row], "v2")
    assert "| hopper nonlinear | phase_rg (train-mixed) | +305.2 ± 446.1 | +300.0 ± 141.4 |" in md
    assert "| 2 | curve, 100000 steps | yes |" in md and "2 of 2 rows measured." in md
    # a checkpoint can be asked for: at 50k all three runs count
    (row,) = reproduce(str(curves_board), rows=[CURVE_ROW], version="v2", checkpoint=50000)
    assert row["steps"] == 50000 and row["n"] == 3 and row["ours"]["mean"] == pytest.approx((2 + 5 + 9) / 3)


def test_a_row_with_representation_kwargs_reads_the_curve_runs_trained_with_them(tmp_path, write_curve_run):
    # one recipe per folder: the kwargs runs in a sibling of v2 (--out leaderboard/curves/v2-keep6)
    runs, kept_runs, probe = (tmp_path / "curves" / name / "runs" for name in ("v2", "v2-keep6", "v2-probe"))
    for d in (runs, kept_runs, probe, tmp_path / "curves" / "v1-keep12" / "runs"):
        d.mkdir(parents=True)
    for s in range(2):     # --hyperparameters '{"representation": {"keep": 6}}': the row's runs
        write_curve_run(kept_runs, f"k{s}", "phase_action_rg", s, {100000: [40.0 + 10 * s]},
                        hyperparameters={"representation": {"keep": 6}})
    write_curve_run(runs, "all", "phase_action_rg", 5, {100000: [-900.0]})                # every pair kept
    write_curve_run(probe, "recipe", "phase_action_rg", 6, {100000: [-800.0]},            # kwargs + a recipe
                    hyperparameters={"representation": {"keep": 6}, "sac": {"delta_l2": 1.0}})
    write_curve_run(tmp_path / "curves" / "v1-keep12" / "runs", "v1", "phase_action_rg", 7,   # another version
                    {100000: [-700.0]}, hyperparameters={"representation": {"keep": 6}})
    spelt = tmp_path / "curves" / "v2-keep12" / "runs"                                    # the default, spelt out
    spelt.mkdir(parents=True)
    write_curve_run(spelt, "k12", "phase_action_rg", 8, {100000: [-600.0]}, hyperparameters={"representation": {"keep": 12}})
    (row,) = reproduce(str(tmp_path), rows=[KW6], version="v2")
    assert row["source"] == "curves" and row["n"] == 2 and row["ours"]["mean"] == pytest.approx(45.0)
    # keep = 12 is the default: the plain run and the one that spells it out
    for r in (ROWS[1], dict(ROWS[1], representation_kwargs={})):
        (row,) = reproduce(str(tmp_path), rows=[r], version="v2")
        assert row["n"] == 2 and row["ours"]["mean"] == pytest.approx((-900.0 - 600.0) / 2)


def test_curves_are_not_read_when_a_budget_is_asked_for_and_bad_checkpoints_are_named(curves_board):
    (row,) = reproduce(str(curves_board), rows=[CURVE_ROW], version="v2", budget="quick")
    assert row["ours"] is None and row["source"] is None
    with pytest.raises(ValueError, match="checkpoint must be a positive int.*'100k'"):
        reproduce(str(curves_board), rows=[CURVE_ROW], version="v2", checkpoint="100k")
    (row,) = reproduce(str(curves_board), rows=[CURVE_ROW], version="v2", checkpoint=25000)
    assert row["ours"] is None


def test_the_cli_writes_curve_rows_into_reproduction_md(curves_board, write_curve_run):
    from residual_bench.cli import main

    runs = curves_board / "curves" / "v2" / "runs"
    for seed, d in ((0, 50.0), (1, 150.0)):      # the shipped rows' hopper ramp-mismatch phase_rg row
        write_curve_run(runs, f"r{seed}", "phase_rg", 10 + seed, {50000: [d], 100000: [-1.0]},
                   tasks=("hopper/ramp-mismatch-v2",))
    assert main(["reproduce", "--out", str(curves_board), "--checkpoint", "50000"]) == 0
    md = (curves_board / "REPRODUCTION.md").read_text()
    assert "| hopper nonlinear | action_rg2d_seq (train-mixed) | +103.7 ± 77.6 | +40.0 ± 20.0 |" in md
    assert "| hopper ramp-mismatch | phase_rg (train-mixed) | +305.2 ± 446.1 | +100.0 ± 70.7 |" in md
    assert "| 2 | curve, 50000 steps | yes |" in md and "3 of 13 rows measured." in md   # + phase_action_rg keep=12 (board)


def test_episodes_of_a_later_evaluation_count_for_a_row(tmp_path, write_curve_run, policy_sha):
    """A curve run evaluated later on the row's task (``curves-eval``: ``evals/<key>.*``) counts."""
    runs = tmp_path / "curves" / "v2" / "runs"
    runs.mkdir(parents=True)
    evals = runs.parent / "evals"
    evals.mkdir()
    for seed, d in ((0, 10.0), (1, 30.0)):
        key = f"e{seed}"
        write_curve_run(runs, key, "phase_rg", seed, {100: [0.0]}, tasks=("hopper/clean-v2",))
        (evals / f"{key}.json").write_text(json.dumps({"run_key": key, "evaluations": [
            {"checkpoint": 100, "tasks": ["hopper/ramp-mismatch-v2"], "eval_seeds": [10000],
             "policy_sha256": policy_sha(key, 100)}]}))
        (evals / f"{key}.csv").write_text(
            "benchmark_version,env,mixture,representation,seed,checkpoint,steps,task,eval_seed,"
            "return_residual,return_expert,diff,run_key\n"
            f"v2,hopper,train-mixed,phase_rg,{seed},100,100,hopper/ramp-mismatch-v2,10000,{1000 + d},1000,{d},{key}\n")
    row = dict(CURVE_ROW, task="ramp-mismatch")
    (got,) = reproduce(str(tmp_path), rows=[row], version="v2")
    assert got["source"] == "curves" and got["n"] == 2 and got["ours"]["mean"] == pytest.approx(20.0)
