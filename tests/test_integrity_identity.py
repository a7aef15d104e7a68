"""Protocol integrity (issue 9 §1, §2, §5): a run is identified by every input
that changes its result; privilege is measured, not declared; the protocol's
constants come from the versioned data.

The driver (``api.evaluate``) runs for real except for the two expensive
parts, replaced by deterministic fakes: training + evaluation
(``core.execute_run``) and the expert's episodes (``core.expert_return``).
The fake residual return depends on the run's identity, so runs made under
different inputs have different numbers and mixing them would show.
"""

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from residual_bench import benchmark
from residual_bench.protocol import api, core, runner
from residual_bench.protocol.aggregate import aggregate, canonical_task, parse_task
from residual_bench.protocol.store import RUN_ID_FIELDS, ResultsStore
from residual_bench.protocol.submission import (
    SubmissionError,
    check_complete,
    check_privileged,
    load_manifest,
    run_specs,
)

TASKS = ["hopper/clean", "hopper/delay"]


def toml_value(v):
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)


def write_manifest(folder, **fields):
    base = dict(schema_version=1, benchmark_version="v1", kind="representation", name="rep-a",
                version="1.0.0", authors=["A"], license="MIT",
                entry_point="residual_bench.baselines:raw", train_seeds=[0, 1], budget="smoke",
                envs=["hopper"], privileged=False)
    base.update(fields)
    folder.mkdir(parents=True, exist_ok=True)
    text = "".join(f"{k} = {toml_value(v)}\n" for k, v in base.items())
    (folder / "submission.toml").write_text(text)
    return folder


def fake_expert_return(task, seed, expert=None):
    return 1000.0 + int(hashlib.sha256(task.encode()).hexdigest()[:3], 16) % 97 + seed % 7


def fake_execute_run(spec):
    """Episodes whose residual return depends on the run's identity."""
    bump = int(hashlib.sha256(json.dumps(spec["identity"], sort_keys=True).encode())
               .hexdigest()[:6], 16) % 1000 / 10.0
    eps = []
    for t in spec["eval_tasks"]:
        for s in spec["eval_seeds"]:
            r_exp = spec["expert_returns"][f"{t}|{s}"]
            eps.append({"task": t, "eval_seed": s, "return_expert": r_exp,
                        "return_residual": r_exp + bump + spec["seed"]})
    return {"episodes": eps, "code_version": "fake", "privileged_used": False}


@pytest.fixture
def fake_driver(monkeypatch):
    calls = {"expert": 0, "run": 0}

    def expert(task, seed, expert=None):
        calls["expert"] += 1
        return fake_expert_return(task, seed)

    def run(spec):
        calls["run"] += 1
        return fake_execute_run(spec)

    monkeypatch.setattr(core, "expert_return", expert)
    monkeypatch.setattr(core, "execute_run", run)
    return calls


def evaluate(folder, store, logs=None, **kw):
    return api.evaluate(folder, store=store, address="local-serial", tasks=TASKS,
                        log=(logs.append if logs is not None else lambda s: None), **kw)


def direct_group_means(store, run_ids):
    """Per canonical task: mean over runs of the run's mean diff, from the episodes."""
    per_run = {}
    for e in store.episodes(run_ids=run_ids):
        per_run.setdefault((canonical_task(e["task"], "v1"), e["run_id"]), []).append(e["diff"])
    by_task = {}
    for (task, _), diffs in per_run.items():
        by_task.setdefault(task, []).append(np.mean(diffs))
    return {t: float(np.mean(v)) for t, v in by_task.items()}


def test_requests_differing_only_in_train_steps_never_share_runs(tmp_path, fake_driver):
    folder = write_manifest(tmp_path / "sub")
    path = str(tmp_path / "results.sqlite")
    logs = []
    s1, man, tasks, seeds = evaluate(folder, path, train_steps=300)
    s2, *_ = evaluate(folder, path, logs, train_steps=400)
    assert len(s1.done) == len(s2.done) == 2 and not s2.skipped
    assert not set(s1.done) & set(s2.done)
    assert sum("differing in train_steps" in ln for ln in logs) == 2, logs
    again, *_ = evaluate(folder, path, train_steps=300)
    assert again.skipped == s1.done and not again.done
    with ResultsStore(path) as store:
        ids1 = check_complete(man, store, None, tasks, seeds, train_steps=300)
        ids2 = check_complete(man, store, None, tasks, seeds, train_steps=400)
        assert ids1 == s1.done and ids2 == s2.done
        assert {r["identity"]["train_steps"] for r in store.runs(run_id=ids2)} == {400}
        # The aggregate of one request is computed from its own runs only.
        for ids in (ids1, ids2):
            agg = aggregate(store, "rep-a", run_ids=ids, n_boot=20)
            assert agg["n_runs"] == 2 and agg["n_episodes"] == 2 * len(TASKS) * len(seeds)
            direct = direct_group_means(store, ids)
            assert {g["task"]: g["mean"] for g in agg["groups"]} == pytest.approx(direct, abs=1e-9)
        assert direct_group_means(store, ids1) != pytest.approx(direct_group_means(store, ids2))
        # Without train_steps the request is the budget's (2000 steps): not done yet.
        with pytest.raises(SubmissionError, match="differing in train_steps"):
            check_complete(man, store, None, tasks, seeds)


def test_requests_differing_only_in_sac_hyperparameters_never_share_runs(tmp_path, fake_driver):
    folder = write_manifest(tmp_path / "sub")
    man = load_manifest(folder)
    tuned = dataclasses.replace(man, hyperparameters={"sac": {"batch_size": 64}})
    tasks, seeds = [canonical_task(t, "v1") for t in TASKS], [10000, 10001]
    rets = {f"{t}|{s}": fake_expert_return(t, s) for t in tasks for s in seeds}

    def specs(m):
        out = run_specs(m, tasks, seeds)
        for sp in out:
            sp["expert_returns"] = rets
        return out

    a, b = specs(man), specs(tuned)
    assert [{k: sp[k] for k in RUN_ID_FIELDS} for sp in a] == \
        [{k: sp[k] for k in RUN_ID_FIELDS} for sp in b]  # same readable fields
    assert a[0]["identity"]["residual_sac"]["batch_size"] == 256
    assert b[0]["identity"]["residual_sac"]["batch_size"] == 64
    with ResultsStore(":memory:") as store:
        ra = runner.run_local(a, fake_execute_run, store, progress=False)
        rb = runner.run_local(b, fake_execute_run, store, progress=False)
        assert not rb.skipped and not set(ra.done) & set(rb.done)
        assert {tuple(r["differs"]) for sp in b for r in store.find_runs_like(sp)} == \
            {("hyperparameters", "residual_sac")}
        assert check_complete(tuned, store, None, tasks, seeds) == rb.done
        assert check_complete(man, store, None, tasks, seeds) == ra.done


def test_a_new_expert_means_new_runs_and_new_expert_returns(tmp_path, fake_driver, monkeypatch):
    folder = write_manifest(tmp_path / "sub")
    path = str(tmp_path / "results.sqlite")
    s1, man, tasks, seeds = evaluate(folder, path)
    n_expert = fake_driver["expert"]
    assert n_expert == len(TASKS) * len(seeds)
    evaluate(folder, path)
    assert fake_driver["expert"] == n_expert  # cached per (task, seed, version, expert sha)
    shipped = core.expert_sha256("hopper")
    monkeypatch.setattr(core, "expert_sha256", lambda env: "0" * 64)
    logs = []
    s2, *_ = evaluate(folder, path, logs)
    assert not s2.skipped and len(s2.done) == 2 and not set(s1.done) & set(s2.done)
    assert fake_driver["expert"] == 2 * n_expert  # the new expert's returns are measured
    assert sum("differing in expert_sha256" in ln for ln in logs) == 2
    with ResultsStore(path) as store:
        assert {r["identity"]["expert_sha256"] for r in store.runs()} == {shipped, "0" * 64}
        assert check_complete(man, store, None, tasks, seeds) == s2.done


def test_expert_returns_are_cached_per_platform(tmp_path, fake_driver, monkeypatch):
    # chaotic episodes: R(pi0) measured on another machine or numeric stack is not this one's
    from residual_bench.protocol import platform

    folder = write_manifest(tmp_path / "sub")
    path = str(tmp_path / "results.sqlite")
    evaluate(folder, path)
    n_expert = fake_driver["expert"]
    evaluate(folder, path)
    assert fake_driver["expert"] == n_expert
    monkeypatch.setattr(platform, "key", lambda: "f" * 16)
    evaluate(folder, path)
    assert fake_driver["expert"] == 2 * n_expert


def test_identity_lists_every_input(tmp_path):
    folder = write_manifest(tmp_path / "sub", hyperparameters={"alpha": 0.2,
                                                               "representation": {}})
    man = load_manifest(folder)
    [spec] = run_specs(dataclasses.replace(man, train_seeds=(0,)), ["hopper/clean"], [10000],
                       train_steps=50)
    ident = spec["identity"]
    from residual_bench.protocol.store import IDENTITY_FIELDS
    from residual_bench.registry import tables_fingerprint

    assert sorted(ident) == sorted(IDENTITY_FIELDS)
    assert ident["train_steps"] == 50 and ident["alpha"] == 0.2
    assert ident["eval_tasks"] == ["hopper/clean-v1"] and ident["eval_seeds"] == [10000]
    assert ident["tables_fingerprint"] == tables_fingerprint("v1")
    assert ident["submission_version"] == "1.0.0"
    assert ident["residual_sac"]["hidden_sizes"] == [128, 128]
    assert ident["encoder"] == {"rg2d": "conv", "rg2d_seq": "bilstm"}   # v1 has no [encoders] table
    # the submission's files are part of it (not __pycache__ or dot files)
    before = ident["submission_sha256"]
    (folder / "__pycache__").mkdir()
    (folder / "__pycache__" / "x.pyc").write_bytes(b"\0")
    (folder / ".DS_Store").write_bytes(b"\0")
    assert core.folder_sha256(folder) == before
    (folder / "notes.txt").write_text("changed")
    assert core.folder_sha256(folder) != before


# --------------------------------------------------------------------------- privilege

PEEKING = '''
from residual_bench.features import make_representation


class Peek:
    """The raw features, but it says it is privileged: it gets the hidden state."""

    def __init__(self, inner, privileged):
        self.inner, self.spec, self.privileged = inner, inner.spec, privileged

    def reset(self):
        self.inner.reset()

    def __call__(self, obs, info=None, first=False):
        return self.inner(obs, first=first)


def make(info, **kw):
    return Peek(make_representation("raw", info), True)


def honest(info, **kw):
    return Peek(make_representation("raw", info), False)
'''


@pytest.mark.parametrize("entry_point,declared,actual", [
    ("peek_rep:make", False, True),
    ("peek_rep:honest", True, False),
    ("residual_bench.baselines:oracle", False, True),
])
def test_privilege_disagreeing_with_the_manifest_is_refused_before_training(
        tmp_path, fake_driver, entry_point, declared, actual):
    folder = write_manifest(tmp_path / "sub", entry_point=entry_point, privileged=declared)
    (folder / "peek_rep.py").write_text(PEEKING)
    path = str(tmp_path / "results.sqlite")
    with pytest.raises(SubmissionError) as ei:
        evaluate(folder, path)
    msg = str(ei.value)
    assert f"privileged = {actual}, but submission.toml says privileged = " \
           f"{str(declared).lower()}" in msg
    assert fake_driver == {"expert": 0, "run": 0}  # nothing measured, nothing trained
    with ResultsStore(path) as store:
        assert store.runs() == []


def test_agreeing_privilege_passes_the_probe(tmp_path):
    folder = write_manifest(tmp_path / "sub", entry_point="residual_bench.baselines:oracle",
                            privileged=True, envs=["hopper", "walker2d"])
    check_privileged(load_manifest(folder))


# --------------------------------------------------------------------------- protocol data

def test_manifest_versions_and_budgets_come_from_the_data(tmp_path):
    with pytest.raises(SubmissionError) as ei:
        load_manifest(write_manifest(tmp_path / "a", benchmark_version="v99"))
    assert "'benchmark_version'" in str(ei.value) and repr(benchmark.versions()) in str(ei.value)
    with pytest.raises(SubmissionError, match=r"'budget'.*allowed: \['smoke', 'quick'"):
        load_manifest(write_manifest(tmp_path / "b", budget="huge"))
    P = benchmark.protocol("v1")
    full = dict(schema_version=1, benchmark_version="v1", kind="representation", name="x",
                version="1", authors=["A"], license="MIT", entry_point="m:f",
                train_seeds=[0], budget="smoke")
    from residual_bench.protocol.submission import validate_manifest

    m = validate_manifest(full)
    assert m.envs == P.envs and m.mixtures == P.default_mixtures
    assert core.get_budget("smoke", "v1") == P.budget("smoke")
    assert core.eval_tasks("hopper", "smoke", "v1")[0].endswith("-v1")
    cfg = core.residual_config("smoke", version="v1")
    assert cfg.hidden_sizes == tuple(P.residual_sac["hidden_sizes"])
    assert cfg.min_replay_size == P.budget("smoke").min_replay_size
    with pytest.raises(ValueError, match=r"unknown budget 'huge'.*allowed"):
        core.get_budget("huge", "v1")
    with pytest.raises(ValueError, match="unknown SAC hyperparameter"):
        core.residual_config("smoke", version="v1", colour="red")


def test_one_task_id_grammar():
    assert canonical_task("hopper/ramp-delay", "v1") == "hopper/ramp-delay-v1"
    assert canonical_task("hopper/ramp-delay-v1", "v7") == "hopper/ramp-delay-v1"
    assert parse_task("walker2d/switch-stress", 3) == ("walker2d", "switch-stress", "v3")
    for bad in ("Hopper/Clean", "hopper", "hopper/clean/x", 3):
        with pytest.raises(ValueError, match="task id"):
            canonical_task(bad, "v1")


def test_the_protocols_encoders_are_part_of_the_identity(tmp_path, monkeypatch):
    folder = write_manifest(tmp_path / "sub")
    man = dataclasses.replace(load_manifest(folder), train_seeds=(0,))
    [a] = run_specs(man, ["hopper/clean"], [10000], train_steps=50)
    real = core.protocol

    def other_encoders(version=None):
        return dataclasses.replace(real(version), encoders={"rg2d": "other", "rg2d_seq": "bilstm"})

    monkeypatch.setattr(core, "protocol", other_encoders)
    [b] = run_specs(man, ["hopper/clean"], [10000], train_steps=50)
    assert a["identity"]["encoder"]["rg2d"] == "conv" and b["identity"]["encoder"]["rg2d"] == "other"
    from residual_bench.protocol.store import identity_diff

    assert identity_diff(a["identity"], b["identity"]) == ["encoder"]


def test_encoders_are_checked_where_they_are_chosen():
    from residual_bench.features.encoders import make_encoder

    assert benchmark.protocol("v2").encoders == {"rg2d": "conv", "rg2d_seq": "bilstm"}
    with pytest.raises(ValueError, match="unknown rg2d encoder 'bands'; choose one of \\['band', 'conv'\\]"):
        make_encoder({}, rg2d="bands")
    with pytest.raises(ValueError, match="unknown rg2d_seq encoder 'lstm'; choose one of \\['mix', 'bilstm'\\]"):
        make_encoder({}, rg2d_seq="lstm")
