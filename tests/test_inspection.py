"""`residual-bench inspect`: a curve run's shipped policy re-run on paired episodes, with
its falls and action statistics beside the returns the run stored."""

import csv

import pytest

from residual_bench.cli import main
from residual_bench.protocol import curves, inspection
from tiny_spec import tiny_spec

TASKS = ["hopper/clean-v2", "hopper/nonlinear-v2"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    (spec,) = curves.curve_specs(["hopper"], ["raw"], [0], [300], eval_episodes=1)
    spec = tiny_spec(spec, eval_tasks=TASKS)
    out = str(tmp_path_factory.mktemp("inspect") / "c")
    curves.run_curves([spec], out, log=lambda m: None)
    return out, spec


def test_it_reruns_the_stored_episodes_and_reports_falls_and_actions(run):
    out, spec = run
    res = inspection.inspect_run(out, "hopper", "raw", 0, tasks=["clean", "nonlinear"], episodes=1)
    assert res["run_key"] == spec["run_key"] and res["checkpoint"] == 300 and res["alpha"] == 0.3
    with open(f"{out}/runs/{spec['run_key']}.csv") as f:
        stored = {(r["task"], int(r["eval_seed"])): r for r in csv.DictReader(f)}
    assert len(res["episodes"]) == 2
    for ep in res["episodes"]:
        row = stored[(ep["task"], ep["eval_seed"])]
        # the same policy through the same env: the run's own returns, to the CSV's digits
        assert f"{ep['return_residual']:.4f}" == row["return_residual"]
        assert f"{ep['return_expert']:.4f}" == row["return_expert"]
        # an episode shorter than the time limit can only have ended in a fall
        for who in ("residual", "expert"):
            assert 1 <= ep[f"length_{who}"] <= 1000
            assert ep[f"fell_{who}"] == (ep[f"length_{who}"] < 1000)
        # 100 updates moved the zero-initialised policy off delta = 0, within the tanh bound
        assert 0.0 < ep["mean_abs_delta"] <= 1.0 and 0.0 <= ep["saturated"] <= 1.0
    for t, task in zip(res["tasks"], TASKS):
        (ep,) = [e for e in res["episodes"] if e["task"] == task]
        assert t["task"] == task and t["diff"] == ep["diff"] and t["falls_residual"] == int(ep["fell_residual"])


def test_the_command_prints_a_table_and_bad_input_is_named(run, capsys):
    out, _ = run
    assert main(["inspect", "hopper/raw", "--seed", "0", "--out", out, "--tasks", "clean", "--episodes", "1"]) == 0
    text = capsys.readouterr().out
    assert "hopper/raw seed 0 @ 300" in text and "| hopper/clean-v2 | 1 |" in text
    with pytest.raises(SystemExit, match="not ENV/REPRESENTATION"):
        main(["inspect", "hopper", "--seed", "0", "--out", out])
    with pytest.raises(SystemExit, match="no curve run of hopper/oracle.*hopper has: raw"):
        main(["inspect", "hopper/oracle", "--seed", "0", "--out", out])
    with pytest.raises(ValueError, match=r"seed 7.*\(seed, mixture\): \[\(0, 'train-mixed'\)\]"):
        inspection.inspect_run(out, "hopper", "raw", 7)
    with pytest.raises(ValueError, match=r"no policy at 200.*checkpoints: \[300\]"):
        inspection.inspect_run(out, "hopper", "raw", 0, checkpoint=200)
    with pytest.raises(ValueError, match="task 'cleen' is not one of hopper's evaluation tasks.*'clean'"):
        inspection.inspect_run(out, "hopper", "raw", 0, tasks=["cleen"])
    with pytest.raises(ValueError, match="no curve runs under"):
        inspection.inspect_run(out + "-none", "hopper", "raw", 0)
    with pytest.raises(ValueError, match="episodes = 0: must be a positive int"):
        inspection.inspect_run(out, "hopper", "raw", 0, episodes=0)
