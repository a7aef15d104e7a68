"""Verifiable without retraining (issue 12 §4): a board entry ships its runs and
residual policies; `verify` re-runs their paired episodes and reproduces the
stored returns exactly; a tampered entry, episode or policy fails, naming which."""

import json
import shutil

import pytest

from residual_bench.protocol import api, export
from residual_bench.protocol.verify import VerificationError, verify_board, verify_entry_file

TASKS = ["hopper/clean", "hopper/mismatch"]


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    root = tmp_path_factory.mktemp("verify")
    out = root / "leaderboard"
    summary = api.run_baselines(budget="smoke", envs=["hopper"], representations=["raw"],
                                address="local-serial", store=str(root / "results.sqlite"), out=str(out),
                                tasks=TASKS, train_steps=600, render=False, log=lambda *a: None)
    assert summary.ok and len(summary.done) == 2
    return out


def _copy(board, tmp_path):
    dst = tmp_path / "leaderboard"
    shutil.copytree(board, dst)
    return dst


def test_a_fresh_entry_verifies_exactly_from_its_shipped_policies(board):
    data = json.loads((board / "entries" / "raw.json").read_text())
    for rid in data["run_ids"]:   # what the entry needs is shipped beside it
        assert (board / "runs" / f"{rid}.json").exists()
        assert (board / "policies" / f"{rid}.msgpack").exists()
        assert (board / "policies" / f"{rid}.msgpack.sha256").exists()
    (report,) = verify_board(str(board), all_episodes=True, log=lambda *a: None)
    assert report == {"entry": "raw", "runs": 2, "episodes_checked": 8, "episodes_total": 8,
                      "max_abs_deviation": 0.0,
                      "other_platform": {"episodes": 0, "within_tolerance": 0, "max_abs_deviation": 0.0,
                                         "differences": [], "drifts": {}, "lean": {}}}
    sampled = verify_entry_file(board / "entries" / "raw.json", sample=1, log=lambda *a: None)
    assert sampled["episodes_checked"] == 2


def test_an_edited_entry_fails(board, tmp_path):
    b = _copy(board, tmp_path)
    path = b / "entries" / "raw.json"
    data = json.loads(path.read_text())
    data["aggregates"]["n_episodes"] = data["aggregates"]["n_episodes"] + 1
    path.write_text(json.dumps(data))
    with pytest.raises(VerificationError, match="entry 'raw': aggregates differ"):
        verify_board(str(b), log=lambda *a: None)


def test_an_edited_episode_fails(board, tmp_path):
    b = _copy(board, tmp_path)
    rid = json.loads((b / "entries" / "raw.json").read_text())["run_ids"][0]
    path = b / "runs" / f"{rid}.json"
    blob = json.loads(path.read_text())
    blob["episodes"][0]["return_residual"] += 100.0
    path.write_text(json.dumps(blob))
    with pytest.raises(VerificationError, match="episodes_checksum"):
        verify_board(str(b), log=lambda *a: None)


def test_an_edited_or_swapped_policy_fails(board, tmp_path):
    b = _copy(board, tmp_path)
    r0, r1 = json.loads((b / "entries" / "raw.json").read_text())["run_ids"]
    # another run's policy in its place: the bytes do not match the run's sha256
    shutil.copy(b / "policies" / f"{r1}.msgpack", b / "policies" / f"{r0}.msgpack")
    with pytest.raises(VerificationError, match=f"run {r0}: policy .* has sha256 .*tampered"):
        verify_board(str(b), log=lambda *a: None)
    # the swapped policy *and* its checksum rewritten: the re-run episodes no longer match
    path = b / "runs" / f"{r0}.json"
    blob = json.loads(path.read_text())
    blob["run"]["checksums"]["policy"] = json.loads((b / "runs" / f"{r1}.json").read_text())["run"][
        "checksums"]["policy"]
    path.write_text(json.dumps(blob))
    with pytest.raises(VerificationError, match=f"run {r0} hopper/.* seed .*: re-run residual return"):
        verify_board(str(b), all_episodes=True, log=lambda *a: None)


def test_a_missing_run_or_an_edited_identity_fails(board, tmp_path):
    b = _copy(board, tmp_path)
    r0, r1 = json.loads((b / "entries" / "raw.json").read_text())["run_ids"]
    path = b / "runs" / f"{r1}.json"
    blob = json.loads(path.read_text())
    blob["run"]["identity"]["train_steps"] = 100000       # claims a longer training
    path.write_text(json.dumps(blob))
    with pytest.raises(VerificationError, match=f"run {r1}: run_id .* does not match"):
        verify_board(str(b), log=lambda *a: None)
    (b / "runs" / f"{r0}.json").unlink()
    with pytest.raises(VerificationError, match=f"run {r0}: .* is missing"):
        verify_board(str(b), log=lambda *a: None)


def test_bad_arguments_are_named(board):
    with pytest.raises(ValueError, match="unknown entry 'rawr'; entries in .*'raw'"):
        verify_board(str(board), ["rawr"])
    with pytest.raises(ValueError, match="sample must be a positive int"):
        verify_board(str(board), sample=0)
    with pytest.raises(ValueError, match="tolerance must be a finite number"):
        verify_board(str(board), tolerance=-1.0)


def test_export_round_trips_the_store(board, tmp_path):
    from residual_bench.protocol.store import ResultsStore

    data = json.loads((board / "entries" / "raw.json").read_text())
    with ResultsStore(":memory:") as store:
        export.import_runs(str(board), store, data["run_ids"])
        assert store.episodes_checksum("raw", run_ids=data["run_ids"]) == data["episodes_checksum"]
        out = tmp_path / "again"
        export.export_runs(store, data["run_ids"], str(out))
    for rid in data["run_ids"]:
        assert (out / "runs" / f"{rid}.json").read_text() == (board / "runs" / f"{rid}.json").read_text()
        assert (out / "policies" / f"{rid}.msgpack").read_bytes() == \
            (board / "policies" / f"{rid}.msgpack").read_bytes()


def test_a_run_made_on_another_platform_is_re_run_but_not_compared(board, tmp_path):
    # each run records its platform (numeric stack and CPU) in its run info; chaotic
    # episodes reproduce exactly only there, so elsewhere verify reports, not fails
    from residual_bench.protocol import platform

    b = _copy(board, tmp_path)
    r0, r1 = json.loads((b / "entries" / "raw.json").read_text())["run_ids"]
    path = b / "runs" / f"{r0}.json"
    blob = json.loads(path.read_text())
    info = json.loads(blob["run"]["checksums"]["run_info"])
    assert info["platform"] == platform.signature()
    info["platform"]["packages"]["mujoco"] = "0.0"
    blob["run"]["checksums"]["run_info"] = json.dumps(info, sort_keys=True)
    path.write_text(json.dumps(blob))
    (report,) = verify_board(str(b), all_episodes=True, log=lambda *a: None)
    oth = report["other_platform"]
    assert report["episodes_checked"] == 8 and oth["episodes"] == 4 and oth["within_tolerance"] == 4
    assert oth["differences"] == [f"mujoco 0.0 stored, {platform.signature()['packages']['mujoco']} here"]
    assert oth["lean"] == {"entry 'raw'": {"n": 4, "above": 0, "below": 0, "mean": 0.0, "p": 1.0}}
    # the swapped policy is still caught by its sha256 on any platform
    shutil.copy(b / "policies" / f"{r1}.msgpack", b / "policies" / f"{r0}.msgpack")
    with pytest.raises(VerificationError, match=f"run {r0}: policy .* has sha256 .*tampered"):
        verify_board(str(b), log=lambda *a: None)


def test_elsewhere_stored_diffs_that_lean_one_way_fail(board, tmp_path, monkeypatch):
    # on another platform no episode has to match, but an honest re-run is as likely to come out
    # above the stored return as below: stored diffs all above what the policy gives here fail
    from residual_bench.protocol import core

    b = _copy(board, tmp_path)
    for rid in json.loads((b / "entries" / "raw.json").read_text())["run_ids"]:
        path = b / "runs" / f"{rid}.json"
        blob = json.loads(path.read_text())
        info = json.loads(blob["run"]["checksums"]["run_info"])
        info["platform"]["cpu"] = "another CPU"
        blob["run"]["checksums"]["run_info"] = json.dumps(info, sort_keys=True)
        path.write_text(json.dumps(blob))
    honest = core.expert_return         # the expert alone does 50 better here than the entry says
    monkeypatch.setattr(core, "expert_return", lambda *a, **k: honest(*a, **k) + 50.0)
    # 8 episodes all one way: p = 2 / 2^8 = 0.0078, under a level of 0.01, not under the default 0.001
    with pytest.raises(VerificationError, match=r"entry 'raw': made on another platform, its stored paired "
                                                r"diffs are systematically above .* 8 stored higher, 0 lower, "
                                                r"mean stored - re-run \+50\.0"):
        verify_board(str(b), all_episodes=True, drift_level=0.01, log=lambda *a: None)
    (report,) = verify_board(str(b), all_episodes=True, log=lambda *a: None)
    assert report["other_platform"]["lean"]["entry 'raw'"]["above"] == 8
    with pytest.raises(ValueError, match="drift level must be a probability in \\(0, 1\\], got 0"):
        verify_board(str(b), all_episodes=True, drift_level=0, log=lambda *a: None)
