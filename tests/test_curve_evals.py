"""Later evaluations of curve runs: a shipped checkpoint policy evaluated afterwards on
more tasks gives the episodes the run would have had from evaluating them while training."""

import csv
import json

import pytest

from residual_bench.protocol import core, curve_evals, curves
from residual_bench.protocol.verify import VerificationError
from tiny_spec import tiny_spec


def _tiny(tasks, episodes=1):
    (spec,) = curves.curve_specs(["hopper"], ["raw"], [0], [300], eval_episodes=episodes)
    return tiny_spec(spec, eval_tasks=list(tasks))


def _rows(path):
    with open(path) as f:
        return {(r["checkpoint"], r["task"], r["eval_seed"]): (r["return_residual"], r["return_expert"])
                for r in csv.DictReader(f)}


def test_a_later_evaluation_equals_evaluating_while_training_and_is_verified(tmp_path):
    from residual_bench.registry import suite

    fixed = [t for t in suite("v2/eval-fixed") if t.startswith("hopper/")]
    # the same training, once evaluated on the whole fixed suite while training, once on one task
    full, one = _tiny(fixed), _tiny(["hopper/mismatch-v2"])
    curves.run_curves([full], str(tmp_path / "full"), log=lambda m: None)
    out = str(tmp_path / "one")
    curves.run_curves([one], out, log=lambda m: None)
    logs = []
    got = curve_evals.evaluate_more(out, ["eval-fixed"], log=logs.append)
    assert got == {"runs": 1, "episodes": len(fixed) - 1}          # mismatch was there already
    later = _rows(f"{out}/evals/{one['run_key']}.csv")
    during = _rows(f"{tmp_path}/full/runs/{full['run_key']}.csv")
    assert later and all(later[k] == during[k] for k in later)        # bit for bit, to the CSV's digits
    status = json.loads(open(f"{out}/evals/{one['run_key']}.json").read())
    (ev,) = status["evaluations"]
    assert ev["checkpoint"] == 300 and sorted(ev["tasks"]) == sorted(set(fixed) - {"hopper/mismatch-v2"})
    assert ev["platform"] and ev["policy_sha256"]
    run_status = json.loads(open(f"{out}/runs/{one['run_key']}.json").read())
    assert ev["date"] == core.today() == run_status["dates"]["300"]       # the board's Date column
    assert curves.result_dates(out, one["run_key"], run_status) == {300: core.today()}
    # nothing twice; the readers see the new episodes
    assert curve_evals.evaluate_more(out, ["eval-fixed"], log=logs.append) == {"runs": 0, "episodes": 0}
    ((_, rows),) = curves.live_runs(out)
    assert {r["task"] for r in rows} == set(fixed)
    rep = curves.verify_curves(out, sample=2, log=lambda m: None)
    assert rep["episodes"] == 1 + 2                                   # the run's own 1 (of 1) + 2 later ones
    assert rep["later"] == {"evaluations": 1, "episodes": 2, "this_platform": 2}
    # a tampered later episode fails, naming it
    path = f"{out}/evals/{one['run_key']}.csv"
    text = open(path).read().splitlines()
    cells = text[1].split(",")
    cells[9] = f"{float(cells[9]) + 5:.4f}"
    open(path, "w").write("\n".join([text[0], ",".join(cells)] + text[2:]) + "\n")
    with pytest.raises(VerificationError, match="later evaluation"):
        curves.verify_curves(out, sample=len(fixed), log=lambda m: None)


def test_more_episodes_add_evaluation_seeds_on_every_task_and_leave_the_curve_alone(tmp_path):
    from residual_bench.registry import suite

    fixed = [t for t in suite("v2/eval-fixed") if t.startswith("hopper/")][:3]
    # the same training evaluated on 2 seeds while training, and on 1 then 2 more afterwards
    full, one = _tiny(fixed, episodes=2), _tiny(fixed[:1])
    curves.run_curves([full], str(tmp_path / "full"), log=lambda m: None)
    out = str(tmp_path / "one")
    curves.run_curves([one], out, log=lambda m: None)
    before = curves.collect(out)
    got = curve_evals.evaluate_more(out, ["eval-fixed"], episodes=2, log=lambda m: None)
    n_fixed = len([t for t in suite("v2/eval-fixed") if t.startswith("hopper/")])
    assert got["episodes"] == 2 * n_fixed - 1                 # every task x 2 seeds, less the one it had
    assert got["runs"] == 1                                   # one run checkpoint, in two seed groups
    later = _rows(f"{out}/evals/{one['run_key']}.csv")
    during = _rows(f"{tmp_path}/full/runs/{full['run_key']}.csv")
    shared = [k for k in later if k in during]
    assert len(shared) == 2 * len(fixed) - 1 and all(later[k] == during[k] for k in shared)
    status = json.loads(open(f"{out}/evals/{one['run_key']}.json").read())
    assert sorted(tuple(ev["eval_seeds"]) for ev in status["evaluations"]) == [(10000, 10001), (10001,)]
    assert curve_evals.evaluate_more(out, ["eval-fixed"], episodes=2, log=lambda m: None)["episodes"] == 0
    # the curve pools the run's own seed only; the readers see every episode
    after = curves.collect(out)
    assert [r["episodes"] for r in after] == [n_fixed] and [r["episodes"] for r in before] == [1]
    ((_, rows),) = curves.live_runs(out)
    assert len(rows) == 2 * n_fixed
    rep = curves.verify_curves(out, sample=3, log=lambda m: None)
    assert rep["later"]["evaluations"] == 2 and rep["later"]["this_platform"] == rep["later"]["episodes"]
    with pytest.raises(ValueError, match="episodes must be a positive int.*0"):
        curve_evals.evaluate_more(out, ["eval-fixed"], episodes=0)


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(ValueError, match="no curve runs under"):
        curve_evals.evaluate_more(str(tmp_path), ["eval-ramp"])
    with pytest.raises(ValueError, match="suites must be a non-empty list"):
        curve_evals.evaluate_more(str(tmp_path), "eval-ramp")
