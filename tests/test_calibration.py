"""The oracle residual inverts the invertible modes; the calibration bounds (slow)."""

import shutil
import types

import numpy as np
import pytest

import residual_bench as rb
from residual_bench import calibration, registry

# the v2 tables were tuned on seeds 0..19; seeds 20..39 are held out (tasks/v2/CALIBRATION.md
# reports seeds 0..9 and 20..29)
TUNING_SEEDS = range(0, 20)
HELD_OUT_SEEDS = range(20, 40)


@pytest.mark.parametrize("task", ["walker2d/mismatch-v1", "walker2d/nonlinear-v1", "walker2d/ramp-nonlinear-v1",
                                  "walker2d/switch-mismatch-v1", "walker2d/mismatch-v2", "hopper/mismatch-v2",
                                  "ant/ramp-mismatch-v2", "ant/switch-mismatch-v2", "ant/nonlinear-v2"])
def test_oracle_command_restores_the_expert_action(task):
    """Through the hidden map, the oracle's command applies exactly b (where reachable)."""
    kw = {"ramp_steps": 10} if "ramp" in task else {"switch_low": 5, "switch_high": 5} if "switch" in task else {}
    plant = rb.load(task, seed=0, **kw)
    plant.reset()
    rng = np.random.default_rng(0)
    for t in range(20):
        b = rng.uniform(-0.3, 0.3, plant.num_actuators)  # reachable: inside every table's range
        u = calibration.oracle_command(b, plant.privileged_info() | {"severity": plant.task._schedules[0](t)})
        plant.step(u)
        np.testing.assert_allclose(plant.physics.control(), b, atol=1e-9)


def test_coupled_oracle_solves_the_full_matrix():
    plant = rb.load("ant/mismatch-v2", seed=1)
    plant.reset()
    info = plant.privileged_info() | {"severity": 1.0}  # the fixed task's severity from the first step
    M, c = info["params"]["matrix"], info["params"]["biases"]
    b = np.linspace(-0.5, 0.5, 8)
    u = calibration.oracle_command(b, info)
    np.testing.assert_allclose(M @ u + c, b, atol=1e-12)
    # the diagonal alone would not invert it: the cross-coupling matters
    assert np.max(np.abs((b - c) / np.diag(M) - u)) > 1e-3
    # beyond the range: clipped to the actuator range
    assert np.all(np.abs(calibration.oracle_command(np.full(8, 5.0), info)) <= 1.0)


def test_oracle_refuses_modes_without_inverse():
    for task in ("hopper/delay-v1", "hopper/delay-v2", "hopper/stress-v2"):
        plant = rb.load(task)
        plant.reset()
        info = plant.privileged_info() | {"severity": 1.0}
        with pytest.raises(ValueError, match="no exact inverse"):
            calibration.oracle_command(np.zeros(3), info)


# Bounds the v2 tables miss, measured (tasks/v2/CALIBRATION.md, tuning seeds 0-9 and
# held-out seeds 20-29, against the shipped experts, the ant at action scale 0.75);
# xfail until the tables or the experts change.
V2_MISSES = {  # tasks/v2/CALIBRATION.md, measured 2026-12-17 (MuJoCo 4.1.0, NumPy 2.4.6, AMD EPYC)
    "hopper": "mismatch: oracle recovers 0.23 of a 40% loss on seeds 20-29 (bound 0.5; met on 0-9): "
              "with the full range reachable hopper loses <= 4%; costly draws remove push-off authority "
              "no |u| <= 1 restores",
    "walker2d": "mismatch costs 19% and switch-mismatch 9% on seeds 20-29 (bounds 20% / 10%; met on 0-9): "
                "per-episode SD 650-1200 on 10 seeds",
    "ant": "nonlinear costs 84% (bound 80%) on both seed sets: the shipped ant acts 0.75 tanh(.), so more "
           "of its commands fall in the 0.15 dead zone; the oracle recovers 70% of the loss",
}


@pytest.mark.slow
@pytest.mark.parametrize("env", [pytest.param(e, marks=pytest.mark.xfail(reason=V2_MISSES[e]))
                                 if e in V2_MISSES else e for e in registry.protocol().envs])
def test_calibration_bounds_hold_on_held_out_seeds(env):
    """The default version's bounds, on seeds 20..39: not the seeds the tables were tuned on
    (0..19), every task, fixed, ramp and switch. Fewer seeds guard nothing: per-episode
    SDs reach 75% of the mean (ant, walker2d mismatch in v1)."""
    results = calibration.measure(env, seeds=HELD_OUT_SEEDS, log=lambda s: None)
    assert set(results) == set(calibration.ALL_NAMES)
    bad = [(t, b, round(v, 3)) for t, b, v, ok in calibration.check_bounds(results, calibration.version_bounds())
           if not ok]
    assert not bad, bad


def _fake(clean, rows):
    out = {"clean": {"expert": [clean, clean], "oracle": None}}
    for mode, (e, o) in rows.items():
        out[mode] = {"expert": [e, e], "oracle": None if o is None else [o, o]}
    return out


V2_BOUNDS = {"min_drop": 0.2, "max_drop": 0.8, "min_recovery": 0.5, "min_transition_drop": 0.1}
V1_BOUNDS = {"min_drop": 0.2, "max_drop": None, "min_recovery": 0.5, "min_transition_drop": None}


def test_bounds_come_from_the_versions_protocol():
    assert calibration.version_bounds("v2") == V2_BOUNDS
    assert calibration.version_bounds("v1") == V1_BOUNDS
    assert calibration.version_bounds() == calibration.version_bounds(registry.protocol().version)
    assert not hasattr(calibration, "MIN_DROP") and not hasattr(calibration, "MIN_RECOVERY")


def test_check_bounds_applies_every_bound():
    res = _fake(100.0, {"delay": (10.0, None), "mismatch": (50.0, 90.0), "nonlinear": (70.0, 80.0),
                        "stress": (5.0, None), "ramp-delay": (95.0, None), "switch-stress": (80.0, None)})
    rows = {(t, b): (v, ok) for t, b, v, ok in calibration.check_bounds(res, V2_BOUNDS)}
    assert rows[("mismatch", "oracle recovers >= 50% of the loss")] == (pytest.approx(0.8), True)
    assert rows[("nonlinear", "oracle recovers >= 50% of the loss")] == (pytest.approx(1 / 3), False)
    assert rows[("nonlinear", "drop >= 20%")] == (pytest.approx(0.3), True)
    assert rows[("delay", "drop <= 80%")] == (pytest.approx(0.9), False)  # too much: nothing left to lose
    assert rows[("stress", "drop <= 80%")] == (pytest.approx(0.95), False)
    assert rows[("mismatch", "drop <= 80%")] == (pytest.approx(0.5), True)
    assert rows[("ramp-delay", "drop >= 10%")] == (pytest.approx(0.05), False)
    assert rows[("switch-stress", "drop >= 10%")] == (pytest.approx(0.2), True)
    # v1's bounds set no maximum and no transition bound
    v1 = {(t, b) for t, b, _, _ in calibration.check_bounds(res, V1_BOUNDS)}
    assert ("delay", "drop >= 20%") in v1 and not any("<=" in b or t.startswith(("ramp", "switch")) for t, b in v1)


def test_render_reports_tuning_and_held_out_seeds():
    main = _fake(100.0, {"delay": (10.0, None), "mismatch": (50.0, 90.0), "nonlinear": (70.0, 80.0),
                         "stress": (5.0, None)})
    held = _fake(100.0, {"delay": (10.0, None), "mismatch": (50.0, 55.0), "nonlinear": (70.0, 95.0),
                         "stress": (5.0, None), "ramp-mismatch": (99.0, 100.0)})
    text = calibration.render({"hopper": main}, [0, 1], {"hopper": {"delay": {"fractional_delay": 1.5}}}, {},
                              {"hopper": held}, [2, 3], version="v2", bounds=V2_BOUNDS)
    assert text.startswith("# v2 calibration") and "Tuning seeds 0..1" in text
    assert "held-out seeds 2..3" in text and "≤ 80%" in text and "every ramp and switch task" in text
    tuning_part, held_part = text.split("Held-out check on seeds 2..3")
    assert "| oracle recovers >= 50% of the loss | mismatch | 0.80 | yes |" in tuning_part
    assert "| oracle recovers >= 50% of the loss | mismatch | 0.10 | **no** |" in held_part
    assert "| oracle recovers >= 50% of the loss | nonlinear | 0.83 | yes |" in held_part
    assert "| drop >= 10% | ramp-mismatch | 0.01 | **no** |" in held_part
    assert "| drop <= 80% | delay | 0.90 | **no** |" in held_part
    assert "delay: fractional_delay=1.5" in text
    # the numbers are per platform (chaotic episodes): the file says which one
    from residual_bench.protocol import platform

    sig = platform.signature()
    assert f"Measured on {sig['cpu']}" in text and f"mujoco {sig['packages']['mujoco']}" in text


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_calibrate_writes_the_versions_file_and_checks_held_out_seeds(version, tmp_path, monkeypatch):
    root = tmp_path / "tasks"
    shutil.copytree(registry.data_dir("tasks"), root)
    calls = []

    def fake_measure(env, seeds=range(10), log=print, names=None, version=None, overrides=None):
        calls.append((env, list(seeds), version))
        held = min(seeds) >= 2
        out = {"clean": {"expert": [1000.0, 1000.0], "oracle": None}}
        for name in calibration.ALL_NAMES[1:]:
            e = 300.0 if (held and name == "mismatch") else 600.0
            o = [900.0, 900.0] if name.split("-")[-1] in calibration.INVERTIBLE else None
            out[name] = {"expert": [e, e], "oracle": o}
        return out

    from residual_bench import _resources, experts
    monkeypatch.setattr(calibration, "measure", fake_measure)
    monkeypatch.setattr(experts, "load", lambda env: types.SimpleNamespace(
        manifest={"training_steps": 123, "sha256": "ab" * 32}))
    monkeypatch.setattr(_resources, "data_dir", lambda name: root)
    results, out = calibration.calibrate(envs=("hopper",), episodes=2, holdout=2, version=version, log=lambda s: None)
    assert out == str(root / version / "CALIBRATION.md")
    assert calls == [("hopper", [0, 1], version), ("hopper", [2, 3], version)]
    text = (root / version / "CALIBRATION.md").read_text()
    assert text.startswith(f"# {version} calibration") and "Expert: 123 SAC steps" in text
    held_part = text.split("Held-out check on seeds 2..3")[1]
    if version == "v2":
        assert "| drop >= 10% | switch-stress | 0.40 | yes |" in text
        assert "| drop <= 80% | mismatch | 0.70 | yes |" in held_part
        assert "| oracle recovers >= 50% of the loss | mismatch | 0.86 | yes |" in held_part
    else:
        assert "drop <= " not in text and "| drop >= 10%" not in text
    assert [p.name for p in (root / version).iterdir() if p.name.startswith(".tmp")] == []
    # the command line passes the held-out start (the 2026-12 calibrations needed 20..29)
    from residual_bench.cli import main

    calls.clear()
    assert main(["calibrate", "--version", version, "--envs", "hopper", "--episodes", "2", "--holdout", "2",
                 "--holdout-start", "20"]) == 0
    assert calls == [("hopper", [0, 1], version), ("hopper", [20, 21], version)]
    assert "held-out seeds 20..21" in (root / version / "CALIBRATION.md").read_text()


@pytest.mark.parametrize("kw,match", [
    ({"episodes": 1}, r"episodes = 1 is invalid: must be an int >= 2"),
    ({"holdout": 1}, r"holdout = 1 is invalid"),
    ({"holdout": -2}, r"holdout = -2 is invalid"),
    ({"workers": 0}, r"workers = 0 is invalid"),
    ({"episodes": 5, "holdout_start": 3}, r"holdout_start = 3 is invalid: must be an int >= episodes = 5"),
    ({"holdout_start": True}, r"holdout_start = True is invalid"),
    ({"envs": ("cheetah",)}, r"envs = \['cheetah'\] is invalid: must be a non-empty subset of \['hopper'"),
    ({"version": "v9"}, r"unknown benchmark version 'v9'"),
])
def test_calibrate_refuses_bad_arguments(kw, match, tmp_path):
    kw = {"envs": ("hopper",), **kw}
    with pytest.raises(ValueError, match=match):
        calibration.calibrate(out=str(tmp_path / "c.md"), **kw)
    assert not (tmp_path / "c.md").exists()


def test_calibrate_holdout_start_and_report_order(tmp_path, monkeypatch):
    """Held-out seeds can start past every seed tuned on; sections follow the protocol's env order
    whatever order the envs are measured in; per-schedule mode parameters are reported."""
    calls = []

    def fake_measure(env, seeds=range(10), log=print, names=None, version=None, overrides=None):
        calls.append((env, list(seeds)))
        return {name: {"expert": [1000.0 if name == "clean" else 600.0] * 2, "oracle": None}
                for name in calibration.ALL_NAMES}

    from residual_bench import experts
    monkeypatch.setattr(calibration, "measure", fake_measure)
    monkeypatch.setattr(experts, "load", lambda env: types.SimpleNamespace(manifest={}))
    out = tmp_path / "c.md"
    calibration.calibrate(envs=("walker2d", "hopper"), episodes=2, holdout=3, holdout_start=20, version="v2",
                          out=str(out), log=lambda s: None)
    assert calls == [("walker2d", [0, 1]), ("walker2d", [20, 21, 22]), ("hopper", [0, 1]), ("hopper", [20, 21, 22])]
    text = out.read_text()
    assert "held-out seeds 20..22" in text and text.index("## hopper") < text.index("## walker2d")
    for env in ("hopper", "walker2d"):
        d = registry.resolve(f"{env}/switch-delay-v2").components[0].params["fractional_delay"]
        if d != registry.resolve(f"{env}/delay-v2").components[0].params["fractional_delay"]:
            assert f"switch-delay: fractional_delay={d:g}" in text.split(f"## {env}")[1]


def test_a_candidates_overrides_reach_every_task_of_their_mode():
    """An override of a mode's parameters changes its fixed, ramp and switch tasks: the nonlinear map
    with no dead zone, power 1 and scale 1 is the identity, so the expert then earns its clean return
    exactly (fixed) or to rounding (ramp, blending u with h(u) = u); the version's own tables cost it."""
    ident = {"nonlinear": {"dead_zone": 0.0, "power": 1.0, "scale": 1.0}}
    names = ["clean", "nonlinear", "ramp-nonlinear"]
    cand = calibration.measure("hopper", [0], log=lambda s: None, names=names, version="v2", overrides=ident)
    clean = cand["clean"]["expert"][0]
    assert cand["nonlinear"]["expert"] == [clean] and cand["nonlinear"]["oracle"] == [clean]
    assert abs(cand["ramp-nonlinear"]["expert"][0] - clean) < 1.0
    table = calibration.measure("hopper", [0], log=lambda s: None, names=names[1:], version="v2")
    assert table["nonlinear"]["expert"][0] < 0.8 * clean and table["ramp-nonlinear"]["expert"][0] < 0.9 * clean
    # a task's own override goes over its mode's, for that task only
    over = calibration.parse_overrides(["hopper/nonlinear.power=1", "hopper/switch-nonlinear.power=3"], "v2")
    assert calibration.task_overrides(over["hopper"], "switch-nonlinear") == {"power": 3}
    assert calibration.task_overrides(over["hopper"], "ramp-nonlinear") == {"power": 1}
    assert calibration.task_overrides(over["hopper"], "mismatch") == {}


@pytest.mark.parametrize("item,match", [
    ("hopper/nonlinear.power", r"malformed: expected ENV/TASK\.KEY=VALUE"),
    ("cheetah/nonlinear.power=1", r"unknown env 'cheetah'; allowed: \['hopper'"),
    ("hopper/nonlin.power=1", r"unknown task 'nonlin'; allowed: a mode \['delay'"),
    ("hopper/nonlinear.dead=0.1", r"unknown override\(s\) \['dead'\] for task 'hopper/nonlinear-v2'; allowed: \['dead_zone'"),
    ("hopper/nonlinear.dead_zone=1.5", r"'dead_zone'.* = 1.5 is invalid"),
    ("hopper/nonlinear.power=abc", r"value 'abc' is not a number or boolean"),
])
def test_bad_overrides_are_refused_naming_what_is_allowed(item, match):
    with pytest.raises(ValueError, match=match):
        calibration.parse_overrides([item], "v2")


def test_a_candidate_is_reported_to_its_own_file_never_the_versions(tmp_path, monkeypatch):
    calls = []

    def fake_measure(env, seeds=range(10), log=print, names=None, version=None, overrides=None):
        calls.append((env, names, overrides))
        return {name: {"expert": [1000.0 if name == "clean" else 500.0] * 2,
                       "oracle": [900.0] * 2 if name.split("-")[-1] in calibration.INVERTIBLE else None}
                for name in names}

    from residual_bench import experts
    monkeypatch.setattr(calibration, "measure", fake_measure)
    monkeypatch.setattr(experts, "load", lambda env: types.SimpleNamespace(manifest={}))
    published = (registry.data_dir("tasks") / "v2" / "CALIBRATION.md").read_bytes()
    sets = ["ant/nonlinear.dead_zone=0.05", "ant/nonlinear.power=1.5"]
    own = str(registry.data_dir("tasks") / "v2" / "CALIBRATION.md")
    for kw in ({"overrides": sets}, {"tasks": ["nonlinear"]}, {"overrides": sets, "out": own}):
        with pytest.raises(ValueError, match=r"is not tasks/v2/CALIBRATION.md.*give out=PATH"):  # not the version's
            calibration.calibrate(envs=("ant",), episodes=2, holdout=0, version="v2", log=lambda s: None, **kw)
    with pytest.raises(ValueError, match=r"overrides for env\(s\) \['ant'\] that are not calibrated here"):
        calibration.calibrate(envs=("hopper",), episodes=2, holdout=0, version="v2", overrides=sets,
                              out=str(tmp_path / "x.md"))
    with pytest.raises(ValueError, match=r"tasks = \['nonlinar'\] is invalid: must be a non-empty subset of"):
        calibration.calibrate(envs=("ant",), episodes=2, holdout=0, version="v2", tasks=["nonlinar"],
                              out=str(tmp_path / "x.md"))
    with pytest.raises(ValueError, match=r"unknown override\(s\) \['dead'\] for task 'ant/nonlinear-v2'"):
        calibration.calibrate(envs=("ant",), episodes=2, holdout=0, version="v2",  # a dict: refused before measuring
                              overrides={"ant": {"nonlinear": {"dead": 0.1}}}, out=str(tmp_path / "x.md"))
    assert calls == [] and not (tmp_path / "x.md").exists()
    from residual_bench.cli import main

    out = tmp_path / "cand.md"
    assert main(["calibrate", "--version", "v2", "--envs", "ant", "--episodes", "2", "--holdout", "2",
                 "--holdout-start", "30", "--tasks", "switch-nonlinear,nonlinear", "--out", str(out),
                 "--set", sets[0], "--set", sets[1]]) == 0
    want = {"nonlinear": {"dead_zone": 0.05, "power": 1.5}}
    assert calls == [("ant", ["clean", "nonlinear", "switch-nonlinear"], want)] * 2
    text = out.read_text()
    assert text.startswith("# candidate: v2's tables with 2 parameter(s) changed")
    assert ("`residual-bench calibrate --version v2 --envs ant --episodes 2 --holdout 2 --holdout-start 30 "
            "--tasks nonlinear,switch-nonlinear --set ant/nonlinear.dead_zone=0.05 --set ant/nonlinear.power=1.5`") in text
    assert "nonlinear: dead_zone=0.05, power=1.5, scale=0.7" in text  # the candidate's parameters, not v2's
    assert "| oracle recovers >= 50% of the loss | nonlinear | 0.80 | yes |" in text and "| mismatch |" not in text
    assert (registry.data_dir("tasks") / "v2" / "CALIBRATION.md").read_bytes() == published


def test_mismatch_draws_reports_each_draw_with_its_expert_return(capsys):
    """tasks/candidates/mismatch_draws.py (the evidence behind hopper-mismatch-draws.md): one row per
    seed whose bias and ranges are the drawn M, c and whose expert return is the protocol's."""
    import importlib.util
    from pathlib import Path

    from residual_bench.protocol.core import expert_return, residual_env

    path = Path(__file__).resolve().parents[1] / "tasks" / "candidates" / "mismatch_draws.py"
    spec = importlib.util.spec_from_file_location("mismatch_draws", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["hopper", "3", "1", "--sort", "2", "--set", "hopper/mismatch.bias=0.1"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 3 |")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    task = registry.resolve("hopper/mismatch-v2", bias=0.1)
    env = residual_env(task, 3)
    env.reset()
    p = env.privileged_info()["params"]
    m, c = np.asarray(p["matrix"]), np.asarray(p["biases"])
    assert np.max(np.abs(c)) <= 0.1  # the override reached the draw
    k = np.abs(m).sum(1)
    for j in range(3):
        assert float(cells[1 + 3 * j]) == pytest.approx(c[j], abs=5e-4)
        assert float(cells[2 + 3 * j]) == pytest.approx(k[j] - c[j], abs=5e-4)
        assert float(cells[3 + 3 * j]) == pytest.approx(k[j] + c[j], abs=5e-4)
    assert float(cells[-2]) == pytest.approx(expert_return(task, 3), abs=0.5)
    with pytest.raises(SystemExit, match="foot_joint"):
        mod.main(["hopper", "3", "1", "--sort", "5"])
