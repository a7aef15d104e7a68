"""Shipped experts: sha256-verified loading, numpy/jax agreement, residual env default."""

import csv
import json
import shutil

import numpy as np
import pytest

import residual_bench as rb
from residual_bench import experts
from residual_bench.agents import checkpoint

ENVS = ("hopper", "walker2d", "ant")


@pytest.mark.parametrize("env", ENVS)
def test_shipped_expert_loads_and_backends_agree(env):
    e = experts.load(env)
    man = e.manifest
    for key in ("env", "training_steps", "seed", "config", "sha256"):
        assert key in man, key
    assert man["env"] == env and man["sha256"] == checkpoint.sha256_file(str(experts.expert_dir(env) / "policy.msgpack"))
    rng = np.random.default_rng(0)
    for _ in range(5):
        o = rng.normal(size=e.obs_dim)
        a = e(o)
        assert a.shape == (e.act_dim,) and a.dtype == np.float64 and np.all(np.abs(a) <= 1)
        np.testing.assert_allclose(a, e.act_jax(o), atol=1e-5)
    with pytest.raises(ValueError, match="observation has shape"):
        e(np.zeros(e.obs_dim + 1))


def test_tampered_expert_is_refused(tmp_path):
    src = experts.expert_dir("hopper")
    dst = tmp_path / "hopper"
    shutil.copytree(src, dst)
    data = bytearray((dst / "policy.msgpack").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (dst / "policy.msgpack").write_bytes(bytes(data))
    with pytest.raises(checkpoint.ChecksumError, match=r"sha256 mismatch for .*policy.msgpack"):
        experts.load_from(dst)


def test_manifest_sha_mismatch_is_refused(tmp_path):
    dst = tmp_path / "walker2d"
    shutil.copytree(experts.expert_dir("walker2d"), dst)
    man = json.loads((dst / "manifest.json").read_text())
    man["sha256"] = "0" * 64
    (dst / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(checkpoint.ChecksumError, match="policy.msgpack"):
        experts.load_from(dst)


def test_unknown_env_and_backend():
    with pytest.raises(ValueError, match="unknown env 'cheetah'"):
        experts.load("cheetah")
    e = experts.load("hopper")
    with pytest.raises(ValueError, match="unknown expert backend"):
        experts.Expert("hopper", e.params, experts._config_from(e.manifest["config"]), backend="torch")


def test_residual_env_uses_shipped_expert_by_default():
    env = rb.load_residual("hopper/clean", seed=3)
    ts = env.reset()
    np.testing.assert_allclose(ts.observation["expert_action"],
                               np.clip(experts.load("hopper")(ts.observation["observation"]), -1, 1))
    assert env.alpha == 0.3


def _tiny_config():
    from residual_bench.agents.sac import SACConfig

    return SACConfig(batch_size=16, min_replay_size=100, hidden_sizes=(16, 16), max_replay_size=5000)


def _steps(path, name):
    import csv

    with open(path / name) as f:
        return [int(r["steps"]) for r in csv.DictReader(f)]


def test_train_writes_a_loadable_expert_and_resume_continues_at_the_checkpoint(tmp_path):
    out = tmp_path / "run"
    best = experts.train("hopper", steps=400, seed=0, out=str(out), config=_tiny_config(),
                         eval_every=150, eval_episodes=2, log=lambda s: None)
    for name in ("log.csv", "evals.csv", "policy.msgpack", "policy.msgpack.sha256", "manifest.json",
                 "last.msgpack", "last.msgpack.sha256"):
        assert (out / name).exists(), name
    man = json.loads((out / "manifest.json").read_text())
    assert man["training_steps"] == best["steps"] and man["selection_return"] == best["return"]
    expert = experts.load_from(out, "hopper")
    assert expert(np.zeros(11)).shape == (3,)

    evals = _steps(out, "evals.csv")
    last_eval = evals[-1]
    assert _steps(out, "log.csv")[-1] > last_eval  # episodes after the last checkpoint
    experts.train("hopper", steps=300, seed=0, out=str(out), config=_tiny_config(),
                  eval_every=150, eval_episodes=2, log=lambda s: None, resume=True)
    log = _steps(out, "log.csv")
    # the episodes after the checkpoint were dropped; logging continues from it, in order
    assert log == sorted(log)
    assert last_eval in log
    after = [s for s in log if s > last_eval]
    assert after and after[0] - last_eval <= 300
    new_evals = _steps(out, "evals.csv")
    assert new_evals[:len(evals)] == evals and len(new_evals) > len(evals)
    man2 = json.loads((out / "manifest.json").read_text())
    assert man2["selection_return"] >= man["selection_return"]  # best kept unless beaten
    assert man2["selection_rule"] == "mean"

    # resuming under another selection rule re-scores the stored best first
    experts.train("hopper", steps=150, seed=0, out=str(out), config=_tiny_config(),
                  eval_every=150, eval_episodes=2, log=lambda s: None, resume=True, select="no-fall")
    man3 = json.loads((out / "manifest.json").read_text())
    assert man3["selection_rule"] == "no-fall" and len(man3["selection_score"]) == 2
    assert man3["selection_score"][0] <= 0  # minus the number of falls
    with pytest.raises(ValueError, match="unknown selection rule 'best'.*allowed"):
        experts.train("hopper", steps=10, out=str(out), select="best")


def test_height_cap_ends_training_episodes_only(tmp_path):
    """hopper starts with its torso at z = 1.25: under a cap of 1.0 every training
    episode ends at its first step, as a fall; the evaluations, on the clean plant,
    run on past it."""
    import csv

    out = tmp_path / "run"
    experts.train("hopper", steps=300, seed=0, out=str(out), config=_tiny_config(), eval_every=150,
                  eval_episodes=2, log=lambda s: None, height_cap=1.0)
    with open(out / "log.csv") as f:
        lengths = [int(r["length"]) for r in csv.DictReader(f)]
    assert lengths and set(lengths) == {1}
    man = json.loads((out / "manifest.json").read_text())
    assert man["training_height_cap"] == 1.0
    rets, lens = experts.rollouts("hopper", experts.load_from(out, "hopper"), seeds=range(2))
    assert np.all(lens > 1)
    plant = experts._HeightCap(experts._clean_plant("hopper"), "hopper", 1.0)
    plant.reset()
    ts = plant.step(np.zeros(3))
    assert ts.last() and ts.discount == 0.0 and plant.observation_spec()["observation"].shape == (11,)
    for bad in (0, -1.0, True, "0.9"):
        with pytest.raises(ValueError, match=f"height_cap must be a positive number.*{bad!r}"):
            experts.train("hopper", steps=10, out=str(out), height_cap=bad)


def test_every_evaluated_policy_is_kept_and_rescoring_makes_the_best_on_new_seeds_the_policy(tmp_path):
    out = tmp_path / "run"
    experts.train("hopper", steps=450, seed=0, out=str(out), config=_tiny_config(),
                  eval_every=150, eval_episodes=2, log=lambda s: None)
    evals = _steps(out, "evals.csv")
    cands = out / "candidates"
    with open(cands / "candidates.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in rows] == evals and all(r["episodes"] == "2" for r in rows)
    for st in evals:
        assert checkpoint.verify(str(cands / f"{st}.msgpack"))
    lines = []
    man = experts.rescore("hopper", str(out), episodes=3, top=2, log=lines.append)
    assert len(lines) == 2 and all("seeds 2000..2002" in m for m in lines)
    # the chosen one is the best of the rescored by the rule, on the rescoring seeds, and is now the policy
    chosen = max(man["rescored"], key=lambda r: (-r["falls"], r["mean_return"]))
    assert man["training_steps"] == chosen["steps"] and man["selection_seeds"] == [2000, 2002]
    expert = experts.load_from(out, "hopper")
    rets, _ = experts.rollouts("hopper", expert, range(2000, 2003))
    assert float(rets.mean()) == pytest.approx(man["selection_return"])
    with pytest.raises(ValueError, match="top must be a positive int"):
        experts.rescore("hopper", str(out), top=0)
    with pytest.raises(FileNotFoundError, match="no candidates"):
        experts.rescore("hopper", str(tmp_path / "nothing"))
    # the command line runs the same (it once failed on a missing import)
    from residual_bench.cli import main

    assert main(["rescore-expert", "hopper", "--from", str(out), "--episodes", "2", "--top", "1"]) == 0
    assert json.loads((out / "manifest.json").read_text())["selection_seeds"] == [2000, 2001]


def test_resume_restores_the_saved_replay_or_refills_for_the_asked_steps(tmp_path):
    out = tmp_path / "run"
    experts.train("hopper", steps=400, seed=0, out=str(out), config=_tiny_config(),
                  eval_every=150, eval_episodes=2, log=lambda s: None)
    last_eval = _steps(out, "evals.csv")[-1]
    assert (out / "replay.pkl").exists() and not (out / "replay.pkl.tmp").exists()
    assert not [p.name for p in out.iterdir() if p.name.startswith(".tmp-")]    # no temp file left
    lines = []
    experts.train("hopper", steps=10, seed=0, out=str(out), config=_tiny_config(),
                  eval_every=150, eval_episodes=2, log=lines.append, resume=True)
    # the replay written at the last evaluation holds every transition up to it
    assert f"replay restored ({last_eval} transitions)" in lines[0], lines

    (out / "replay.pkl").unlink()
    lines = []
    experts.train("hopper", steps=10, seed=0, out=str(out), config=_tiny_config(),
                  eval_every=150, eval_episodes=2, log=lines.append, resume=True, refill=77)
    assert "replay refills for 77 steps" in lines[0], lines
    with pytest.raises(ValueError, match="refill must be a positive int.*0"):
        experts.train("hopper", steps=10, out=str(out), resume=True, refill=0)


def test_action_scale_scales_the_actions_and_is_part_of_the_identity(tmp_path, monkeypatch):
    dst = tmp_path / "hopper"
    shutil.copytree(experts.expert_dir("hopper"), dst)
    base = experts.load_from(dst, "hopper")
    man = json.loads((dst / "manifest.json").read_text())
    assert base.action_scale == 1.0 and experts.identity_sha256(man) == man["sha256"]
    man["action_scale"] = 0.6
    (dst / "manifest.json").write_text(json.dumps(man))
    scaled = experts.load_from(dst, "hopper")
    o = np.random.default_rng(0).normal(size=base.obs_dim)
    np.testing.assert_array_equal(scaled(o), 0.6 * base(o))
    np.testing.assert_allclose(scaled.act_jax(o), 0.6 * base.act_jax(o), rtol=1e-12)
    # the same weights at another scale are another expert: results keyed by it never mix
    ids = {experts.identity_sha256(dict(man, action_scale=k)) for k in (1.0, 0.6, 0.7)}
    assert len(ids) == 3 and man["sha256"] in ids
    from residual_bench.protocol import core

    monkeypatch.setattr(experts, "expert_dir", lambda env: dst)
    assert core.expert_sha256("hopper") == experts.identity_sha256(man) != man["sha256"]
    for bad in (0, 1.5, -0.1, "0.5", True):
        (dst / "manifest.json").write_text(json.dumps(dict(man, action_scale=bad)))
        with pytest.raises(ValueError, match=r"action_scale must be a number in \(0, 1\], got " + repr(bad)):
            experts.load_from(dst, "hopper")


def test_choose_action_scale_keeps_the_best_on_the_rescoring_seeds_and_remeasures_the_clean_check(tmp_path):
    dst = tmp_path / "hopper"
    shutil.copytree(experts.expert_dir("hopper"), dst)
    man = json.loads((dst / "manifest.json").read_text())
    man.update({"clean_return_seeds": [0, 1], "clean_returns": man["clean_returns"][:2]})
    (dst / "manifest.json").write_text(json.dumps(man))
    lines = []
    out = experts.choose_action_scale("hopper", dst, scales=(0.5, 1.0), episodes=2, log=lines.append)
    sel = out["action_scale_selection"]
    assert [t["action_scale"] for t in sel["tried"]] == [0.5, 1.0] and sel["seeds"] == [2000, 2001]
    assert len(lines) == 2 and all("seeds 2000..2001" in m for m in lines)
    best = max(sel["tried"], key=lambda t: (-t["falls"], t["mean_return"]))
    assert out["action_scale"] == best["action_scale"]
    # what the manifest says is what loading it gives: the scale, and the clean check of the scaled policy
    expert = experts.load_from(dst, "hopper")
    assert expert.action_scale == out["action_scale"]
    rets, _ = experts.rollouts("hopper", expert, range(2000, 2002))
    assert float(rets.mean()) == pytest.approx(best["mean_return"])
    assert experts.evaluate_policy("hopper", expert, seeds=[0])[0] == pytest.approx(out["clean_returns"][0])
    assert out["clean_return_mean"] == pytest.approx(np.mean(out["clean_returns"]))
    with pytest.raises(ValueError, match=r"every action scale must be a number in \(0, 1\], got 1.2"):
        experts.choose_action_scale("hopper", dst, scales=(0.5, 1.2), episodes=1)
    from residual_bench.cli import main

    with pytest.raises(ValueError, match="--scales must be comma-separated numbers"):
        main(["scale-expert", "hopper", "--from", str(dst), "--scales", "0.5,big"])
    assert main(["scale-expert", "hopper", "--from", str(dst), "--scales", "0.9", "--episodes", "1"]) == 0
    assert json.loads((dst / "manifest.json").read_text())["action_scale"] == 0.9


def test_selection_rules():
    # 'no-fall': fewer terminated episodes beat a higher mean
    steady = experts.selection_score([900.0, 950.0], [1000, 1000], "no-fall")
    fast = experts.selection_score([3000.0, 200.0], [1000, 40], "no-fall")
    assert steady > fast
    assert experts.selection_score([3000.0, 200.0], [1000, 40], "mean") > \
        experts.selection_score([900.0, 950.0], [1000, 1000], "mean")
    with pytest.raises(ValueError, match="unknown selection rule"):
        experts.selection_score([1.0], [1000], "median")


@pytest.mark.parametrize("env", ENVS)
def test_manifest_clean_return_is_reproduced(env):
    # the shipped manifest's per-seed clean returns are what the expert really gets -- on the
    # platform they were measured on (chaotic episodes: elsewhere they differ; protocol.platform)
    from residual_bench.protocol import platform

    man = experts.load(env).manifest
    elsewhere = platform.difference(man.get("clean_check_platform"))
    if elsewhere is not None:
        pytest.skip(f"{env} expert's clean check was measured on another platform: {elsewhere}")
    assert man["clean_return_seeds"][0] == 0
    r = experts.evaluate_policy(env, experts.load(env), seeds=[0])
    assert r[0] == pytest.approx(man["clean_returns"][0], rel=1e-6)
    assert man["clean_return_mean"] == pytest.approx(np.mean(man["clean_returns"]))


# Tasks v2's bars: every clean episode on seeds 0-19 completes (no fall) and the
# mean clean return reaches the bar. Measured for the shipped experts with
# `experts.rollouts(env, experts.load(env), seeds=range(20))`.
QUALITY_BAR = {"hopper": 3000.0, "walker2d": 4000.0, "ant": 3000.0}
NOT_MET = {  # measured reason, until the expert is retrained and re-shipped
    # Falls are chaotic: the same walker2d policy fell on seed 14 of 0-19 on the machine it
    # was shipped from and on none of them on another (AMD EPYC); on seeds 2000-2039 it
    # fell on none there and once (seed 2020) on the other. Not strict: the machine decides it.
    "walker2d": "shipped walker2d expert: 4444 +- 277 on seeds 0-19 with 1 fall in 20 on one machine, "
                "4513 +- 66 with none on another (bar 4000, no falls)",
}


@pytest.mark.slow
@pytest.mark.parametrize("env", [pytest.param(e, marks=pytest.mark.xfail(reason=NOT_MET[e], strict=False))
                                 if e in NOT_MET else e for e in ENVS])
def test_shipped_expert_meets_the_quality_bar(env):
    r, lengths = experts.rollouts(env, experts.load(env), seeds=range(20))
    assert (lengths == 1000).all(), (env, "falls on seeds", [s for s, n in enumerate(lengths) if n < 1000])
    assert r.mean() >= QUALITY_BAR[env], (env, r.mean())
