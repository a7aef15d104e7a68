"""Benchmark v2: the graded delay, the coupled mismatch and the v2 stress, step by
step through ``physics.control()``, their per-episode draws, and v2's tables."""

import math

import numpy as np
import pytest

import residual_bench as rb
from residual_bench import actuators, registry
from residual_bench.actuators import Actuator, dead_zone_power

ENVS = ("hopper", "walker2d", "ant")


def drive(plant, n, seed=7, scale=0.3):
    """Step ``n`` random commands (small, so episodes last); return (u, a, infos)."""
    rng = np.random.default_rng(seed)
    plant.reset()
    us, applied, infos = [], [], []
    for _ in range(n):
        u = rng.uniform(-scale, scale, plant.num_actuators)
        ts = plant.step(u)
        us.append(u)
        applied.append(plant.physics.control().copy())
        infos.append(plant.privileged_info())
        if ts.last():
            break
    return np.array(us), np.array(applied), infos


def graded(u, t, delay):
    """The graded delay's formula, written out: (1 - f) u_{t-k} + f u_{t-k-1}."""
    k = math.floor(delay)
    f = delay - k
    past = lambda j: u[j] if j >= 0 else np.zeros_like(u[0])  # noqa: E731
    return (1 - f) * past(t - k) + f * past(t - k - 1)


def table(task):
    return registry.resolve(task).components[0].params


# -- graded delay ---------------------------------------------------------------

@pytest.mark.parametrize("env", ENVS)
def test_graded_delay_uses_the_tables_fractional_delay(env):
    d = table(f"{env}/delay-v2")["fractional_delay"]
    plant = rb.load(f"{env}/delay-v2", seed=0)
    u, a, infos = drive(plant, 30)
    assert infos[0]["params"]["fractional_delay"] == d and "delay" not in infos[0]["params"]
    for t in range(len(u)):
        np.testing.assert_allclose(a[t], np.clip(graded(u, t, d), -1, 1), rtol=0, atol=1e-12, err_msg=f"step {t}")


@pytest.mark.parametrize("d", [0.3, 1.5, 2.75])
def test_graded_delay_formula_step_by_step(d):
    plant = rb.load("hopper/delay-v2", seed=0, fractional_delay=d)
    u, a, _ = drive(plant, 20)
    assert len(u) == 20
    for t in range(len(u)):
        np.testing.assert_allclose(a[t], graded(u, t, d), rtol=0, atol=1e-12, err_msg=f"step {t}")
    # zeros before the first command reaches the motor; a blend of two commands after
    assert np.array_equal(a[0], np.zeros(3)) if d >= 1 else not np.array_equal(a[0], np.zeros(3))
    assert not np.allclose(a[5], u[5 - math.floor(d)])


@pytest.mark.parametrize("d", [1, 2, 3])
def test_integer_graded_delay_is_v1s_integer_delay_exactly(d):
    u2, a2, _ = drive(rb.load("hopper/delay-v2", seed=0, fractional_delay=float(d)), 25)
    u1, a1, _ = drive(rb.load("hopper/delay-v1", seed=0, delay=d), 25)
    assert np.array_equal(u1, u2) and np.array_equal(a1, a2)


def test_graded_delay_is_continuous_in_d():
    """A small change of d moves the applied control a little: no all-or-nothing step."""
    base = drive(rb.load("walker2d/delay-v2", seed=0, fractional_delay=1.0), 20)
    for eps in (0.01, 0.1):
        u, a, _ = drive(rb.load("walker2d/delay-v2", seed=0, fractional_delay=1.0 + eps), 20)
        jump = np.max(np.abs(a - base[1]))
        steps = np.abs(np.diff(np.vstack([np.zeros(6), u]), axis=0))  # |u_{t-1} - u_{t-2}|, u_{-1} = 0
        assert 0 < jump <= eps * np.max(steps) + 1e-12


def test_graded_delay_under_a_ramp_scales_continuously_with_lambda():
    d = 3.0
    plant = rb.load("hopper/ramp-delay-v2", seed=0, ramp_steps=20, fractional_delay=d)
    u, a, infos = drive(plant, 30)
    lam = np.array([i["severity"] for i in infos])
    assert lam[0] == 0.0 and lam[-1] == 1.0 and np.all(np.diff(lam) >= 0)
    fractions = set()
    for t in range(len(u)):
        e = lam[t] * d
        fractions.add(round(e - math.floor(e), 6))
        np.testing.assert_allclose(a[t], graded(u, t, e), rtol=0, atol=1e-12, err_msg=f"step {t}")
    assert len(fractions) > 3  # the effective delay passes through non-integer values


def test_graded_delay_switch_equals_clean_until_t_s_then_full_delay():
    plant = rb.load("walker2d/switch-delay-v2", seed=5, switch_low=10, switch_high=20, fractional_delay=1.5)
    u, a, infos = drive(plant, 40, scale=0.1)
    t_s = infos[0]["switch_step"]
    assert 10 <= t_s <= 20
    assert np.array_equal(a[:t_s], u[:t_s])
    for t in range(t_s, len(u)):
        np.testing.assert_allclose(a[t], graded(u, t, 1.5), rtol=0, atol=1e-12)


# -- coupled mismatch -----------------------------------------------------------

@pytest.mark.parametrize("env", ENVS)
def test_coupled_mismatch_formula_and_draw_bounds(env):
    plant = rb.load(f"{env}/mismatch-v2", seed=1)
    u, a, infos = drive(plant, 30)
    p, t = infos[0]["params"], table(f"{env}/mismatch-v2")
    M, c, m = p["matrix"], p["biases"], plant.num_actuators
    assert M.shape == (m, m) and np.array_equal(np.diag(M), p["gains"])
    assert np.all((np.diag(M) >= t["gain_low"]) & (np.diag(M) <= t["gain_high"]))
    off = M[~np.eye(m, dtype=bool)]
    assert np.all(np.abs(off) <= t["coupling"]) and np.all(off != 0.0)  # full M: cross-coupled
    assert np.all(np.abs(c) <= t["bias"])
    np.testing.assert_allclose(a, np.clip(u @ M.T + c, -1, 1), rtol=0, atol=1e-12)
    assert all(np.array_equal(i["params"]["matrix"], M) for i in infos)  # fixed within the episode


@pytest.mark.parametrize("env", ENVS)
def test_every_coupled_draw_has_an_effect_and_an_exact_bounded_inverse(env):
    """No draw is a no-op, and every target |b| <= reach has a command |u| <= 1 within
    max_correction of b (checked here by sampling targets, not by the library's vertex rule)."""
    t = table(f"{env}/mismatch-v2")
    assert t["min_effect"] > 0
    plant = rb.load(f"{env}/mismatch-v2", seed=3)
    m = plant.num_actuators
    rng = np.random.default_rng(0)
    targets = rng.uniform(-t["reach"], t["reach"], (2000, m))
    targets[:64] = t["reach"] * rng.choice([-1.0, 1.0], (64, m))  # corners
    seen = []
    for _ in range(10):
        plant.reset()
        p = plant.privileged_info()["params"]
        M, c = p["matrix"], p["biases"]
        effect = np.mean(np.abs(M - np.eye(m)).sum(axis=1) + np.abs(c))
        assert effect >= t["min_effect"]
        cmd = np.linalg.solve(M, (targets - c).T).T
        assert np.max(np.abs(cmd)) <= 1 + 1e-9
        assert np.max(np.abs(cmd - targets)) <= t["max_correction"] + 1e-9
        seen.append(M)
    assert len({m_.tobytes() for m_ in seen}) == 10  # a new draw every episode


def test_coupled_mismatch_interpolates_with_severity():
    lam = 0.5
    plant = rb.load("walker2d/mismatch-v2", seed=4, severity=lam)
    u, a, infos = drive(plant, 10)
    p = infos[0]["params"]
    M = np.eye(6) + lam * (p["matrix"] - np.eye(6))
    np.testing.assert_allclose(a, np.clip(u @ M.T + lam * p["biases"], -1, 1), rtol=0, atol=1e-12)


def test_redraws_do_not_shift_the_episode_stream():
    """The coupled draw takes one number from the episode's generator however many
    redraws it needs, so the draws after it (noise, switch step, mixture) stay put."""
    # about 2% of these draws pass: the strict one redraws many times, the loose one never
    strict_params = {"gain_low": 0.95, "gain_high": 1.1, "coupling": 0.02, "bias": 0.25, "min_effect": 0.2,
                     "reach": 0.75, "max_correction": 0.3}
    loose = Actuator("mismatch", 8, dict(strict_params, min_effect=0.0, reach=0.01, max_correction=2.0))
    strict = Actuator("mismatch", 8, strict_params)
    r1, r2 = np.random.default_rng(0), np.random.default_rng(0)
    loose.new_episode(r1)
    strict.new_episode(r2)
    assert not np.array_equal(loose.episode_params()["matrix"], strict.episode_params()["matrix"])
    assert r1.random() == r2.random()


def _draw_one_at_a_time(rng, m, gain_low, gain_high, bias, coupling, min_effect, reach, max_correction):
    """The coupled draw as the module docstring states it: one candidate at a time."""
    sub = np.random.default_rng(int(rng.integers(0, 2**63)))
    off = ~np.eye(m, dtype=bool)
    for _ in range(actuators.MAX_REDRAWS):
        matrix = np.diag(sub.uniform(gain_low, gain_high, size=m))
        matrix[off] = sub.uniform(-coupling, coupling, size=m * (m - 1))
        biases = sub.uniform(-bias, bias, size=m)
        if actuators.mismatch_effect(matrix, biases) < min_effect:
            continue
        command, correction = actuators.inverse_reach(matrix, biases, reach)
        if command <= 1.0 + 1e-9 and correction <= max_correction + 1e-9:
            return matrix, biases
    raise AssertionError("no draw")


@pytest.mark.parametrize("task", [f"{e}/{t}-v2" for e in ENVS for t in ("mismatch", "stress")])
def test_batched_coupled_draw_is_the_one_at_a_time_draw_bit_for_bit(task):
    """draw_coupled checks candidates in batches (walker2d's mismatch accepts about one
    in 1500); the draw must be exactly the literal loop's, or every v2 episode changes."""
    t = table(task)
    m = rb.load(task).num_actuators
    keys = ("gain_low", "gain_high", "bias", "coupling", "min_effect", "reach", "max_correction")
    for seed in range(12 if task.startswith("walker2d/mismatch") else 40):
        want = _draw_one_at_a_time(np.random.default_rng(seed), m, *(t[k] for k in keys))
        got = actuators.draw_coupled(np.random.default_rng(seed), m, *(t[k] for k in keys))
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), seed


def test_batched_reach_checks_handle_a_singular_candidate():
    mats = np.stack([np.diag([1.5, 1.0]), np.zeros((2, 2)), np.diag([1.1, 0.9])])
    biases = np.array([[0.25, 0.0], [0.0, 0.0], [0.1, -0.1]])
    got = actuators._reaches(mats, biases, 0.8)
    assert got[1] == (math.inf, math.inf)
    for i in (0, 2):
        assert tuple(got[i]) == actuators.inverse_reach(mats[i], biases[i], 0.8)
    assert actuators._may_reach(mats, biases, 0.8, 0.3).all()  # singular stack: nothing dropped unchecked
    ok = actuators._may_reach(mats[[0, 2]], biases[[0, 2]], 0.8, 0.3)
    exact = [c <= 1 + 1e-9 and k <= 0.3 + 1e-9 for c, k in (actuators.inverse_reach(mats[i], biases[i], 0.8)
                                                           for i in (0, 2))]
    assert all(o or not e for o, e in zip(ok, exact))  # the filter never drops a draw the check keeps


def test_impossible_coupled_parameters_are_refused_clearly(monkeypatch):
    monkeypatch.setattr(actuators, "MAX_REDRAWS", 50)
    params = dict(table("hopper/mismatch-v2"), gain_low=0.5, gain_high=0.6, reach=1.0)
    act = Actuator("mismatch", 3, params)
    with pytest.raises(ValueError, match=r"no draw in 50 .*gains U\[0.5, 0.6\].*reach = 1.0"):
        act.new_episode(np.random.default_rng(0))


def test_inverse_reach_is_exact_on_a_diagonal_map():
    # a = 1.5 u + 0.25: targets in [-1, 1] need u in [-5/6, 1/2]; the correction u - b is
    # 1/6 at b = -1 and -1/2 at b = 1
    reach, corr = actuators.inverse_reach(np.diag([1.5]), np.array([0.25]))
    assert reach == pytest.approx(5 / 6) and corr == pytest.approx(0.5)
    assert actuators.full_range_reachable(np.diag([1.5]), np.array([0.25]))
    assert not actuators.full_range_reachable(np.diag([1.1]), np.array([0.25]))
    assert actuators.full_range_reachable(np.diag([1.1]), np.array([0.25]), reach=0.8)
    assert actuators.inverse_reach(np.zeros((2, 2)), np.zeros(2)) == (math.inf, math.inf)


# -- v2 stress --------------------------------------------------------------------

@pytest.mark.parametrize("env", ENVS)
def test_v2_stress_formula_step_by_step(env):
    plant = rb.load(f"{env}/stress-v2", seed=2)
    u, a, infos = drive(plant, 30)
    p = infos[0]["params"]
    d, beta, sigma = p["fractional_delay"], p["lag"], p["noise"]
    M, c = p["matrix"], p["biases"]
    assert 0 < d and "delay" not in p and M.shape == (plant.num_actuators,) * 2
    prev = np.zeros(plant.num_actuators)
    for t in range(len(u)):
        x = dead_zone_power(M @ graded(u, t, d) + c, p["dead_zone"], p["power"], p["scale"])
        x = x + sigma * p["noise_draws"][t]
        expect = np.clip(prev + beta * (x - prev), -1, 1)
        np.testing.assert_allclose(a[t], expect, rtol=0, atol=1e-12, err_msg=f"step {t}")
        prev = a[t]


# -- tables, ids, suites, versions -------------------------------------------------

def test_v2_is_the_default_and_lists_every_task_of_both_versions():
    assert registry.latest_version() == 2
    assert registry.resolve("hopper/nonlinear").id == "hopper/nonlinear-v2"
    assert rb.load("hopper/delay").task_id == "hopper/delay-v2"
    ids = set(rb.list_tasks())
    names = {t.rsplit("-v", 1)[0] for t in ids}
    assert {f"{n}-v1" for n in names} | {f"{n}-v2" for n in names} == ids
    assert len(ids) == 2 * 3 * (5 + 8 + 4)
    assert rb.list_tasks(2) == sorted(t for t in ids if t.endswith("-v2"))
    assert rb.list_tasks("v1") == sorted(t for t in ids if t.endswith("-v1"))
    with pytest.raises(ValueError, match=r"unknown benchmark version 7; available: \['v1', 'v2'\]"):
        rb.list_tasks(7)


def test_v2_suites():
    assert rb.registry.list_suites() == ["v2/eval-fixed", "v2/eval-ramp", "v2/eval-switch", "v2/train"]
    fixed = rb.suite("v2/eval-fixed")
    assert len(fixed) == 15 and "ant/stress-v2" in fixed and all(t.endswith("-v2") for t in fixed)
    assert len(rb.suite("v2/eval-ramp")) == 12 and len(rb.suite("v2/eval-switch")) == 12
    assert len(rb.suite("v2/train")) == 12


def test_v2_protocol_has_the_v2_calibration_bounds():
    cal = registry.protocol("v2").calibration
    assert cal == {"min_drop": 0.2, "max_drop": 0.8, "min_recovery": 0.5, "min_transition_drop": 0.1}
    assert registry.protocol().version == "v2"
    assert registry.protocol("v1").calibration["max_drop"] is None


def test_v2_folder_is_complete():
    root = registry.data_dir("tasks") / "v2"
    assert sorted(p.name for p in root.glob("*.toml")) == ["ant.toml", "hopper.toml", "protocol.toml",
                                                          "suites.toml", "walker2d.toml"]


def test_v2_mixture_draws_every_component():
    plant = rb.load("ant/train-mixed-v2", seed=0)
    modes = set()
    for _ in range(20):
        plant.reset()
        info = plant.privileged_info()
        modes.add(info["mode"])
        if info["mode"] in ("mismatch", "stress"):
            assert "matrix" in info["params"]
    assert modes == {"delay", "mismatch", "nonlinear", "stress"}


@pytest.mark.parametrize("task,overrides,match", [
    ("hopper/delay-v2", {"delay": 2}, r"unknown override\(s\) \['delay'\].*allowed: \[.*'fractional_delay'"),
    ("hopper/delay-v2", {"fractional_delay": -0.5}, r"'fractional_delay'.*-0.5.*float in \[0.0, 1000.0\]"),
    ("hopper/delay-v1", {"fractional_delay": 1.5}, r"unknown override\(s\) \['fractional_delay'\].*'delay'"),
    ("hopper/mismatch-v2", {"coupling": 1.5}, r"'coupling'.*1.5.*\[0.0, 1.0\]"),
    ("hopper/mismatch-v2", {"reach": 0.0}, r"'reach'.*0.0.*\(0.0, 1.0\]"),
    ("hopper/mismatch-v2", {"max_correction": float("nan")}, r"'max_correction'.*nan"),
    ("hopper/mismatch-v1", {"coupling": 0.1}, r"unknown override\(s\) \['coupling'\]"),
])
def test_bad_v2_overrides(task, overrides, match):
    with pytest.raises(ValueError, match=match):
        rb.load(task, **overrides)


def test_v2_mixture_override():
    mix = registry.resolve("hopper/train-mixed-v2", fractional_delay=0.75)
    assert {c.mode: c.params.get("fractional_delay") for c in mix.components} == {
        "delay": 0.75, "mismatch": None, "nonlinear": None, "stress": 0.75}


@pytest.mark.parametrize("mode,keys,match", [
    ("delay", {"delay", "fractional_delay"}, r"mixes variants: \['fractional_delay'\].*integer \['delay'\]"),
    ("mismatch", {"gain_low", "gain_high", "bias", "coupling"},
     r"is missing \['max_correction', 'min_effect', 'reach'\] \(variant coupled\)"),
    ("stress", {"delay"}, r"is missing .*'lag'"),
    ("delay", {"dealy"}, r"unknown key\(s\) \['dealy'\].*integer \['delay'\] or graded \['fractional_delay'\]"),
    ("wobble", set(), r"unknown actuator mode 'wobble'"),
])
def test_mode_variant_errors_name_the_keys(mode, keys, match):
    with pytest.raises(ValueError, match=match):
        actuators.mode_variant(mode, keys)


def test_mode_variants():
    assert actuators.mode_variant("delay", {"delay"}) == "integer"
    assert actuators.mode_variant("delay", {"fractional_delay"}) == "graded"
    assert actuators.mode_variant("mismatch", set(table("hopper/mismatch-v2"))) == "coupled"
    assert actuators.mode_variant("mismatch", set(table("hopper/mismatch-v1"))) == "diagonal"
    assert actuators.mode_variant("stress", set(table("ant/stress-v2"))) == "graded"
    assert actuators.mode_variant("stress", set(table("ant/stress-v1"))) == "integer"


def test_a_v2_table_mixing_variants_is_rejected(tmp_path, monkeypatch):
    import shutil

    root = tmp_path / "tasks"
    shutil.copytree(registry.data_dir("tasks"), root)
    p = root / "v2" / "hopper.toml"
    text = p.read_text()
    edited = text.replace("[modes.delay]\n", "[modes.delay]\ndelay = 2\n", 1)
    assert edited != text
    p.write_text(edited)
    monkeypatch.setattr(registry, "data_dir", lambda name: root)
    registry._load_version.cache_clear()
    try:
        with pytest.raises(ValueError, match=r"mode 'delay' in hopper.toml \[modes.delay\] mixes variants"):
            registry.resolve("hopper/clean-v2")
        registry.resolve("hopper/clean-v1")  # the other version is unaffected
    finally:
        registry._load_version.cache_clear()


# -- per-schedule mode parameters ([schedules.<schedule>.<mode>]) ---------------

def _edited_tables(tmp_path, monkeypatch, old, new, env="hopper"):
    import shutil

    root = tmp_path / "tasks"
    shutil.copytree(registry.data_dir("tasks"), root)
    p = root / "v2" / f"{env}.toml"
    text = p.read_text()
    edited = text.replace(old, new, 1)
    assert edited != text
    p.write_text(edited)
    monkeypatch.setattr(registry, "data_dir", lambda name: root)
    registry._load_version.cache_clear()


def test_schedule_mode_parameters_apply_to_that_schedules_task_only(tmp_path, monkeypatch):
    v1 = registry.tables_fingerprint(1)
    fixed = table("ant/delay-v2")["fractional_delay"]
    _edited_tables(tmp_path, monkeypatch, "[schedules.switch]\n",
                   "[schedules.switch.delay]\nfractional_delay = 2.75\n\n[schedules.switch]\n", env="ant")
    try:
        assert table("ant/switch-delay-v2")["fractional_delay"] == 2.75
        assert table("ant/delay-v2")["fractional_delay"] == fixed
        assert table("ant/ramp-delay-v2")["fractional_delay"] != 2.75
        assert {c.mode: c.params.get("fractional_delay") for c in
                registry.resolve("ant/train-mixed-v2").components}["delay"] == fixed
        sw = registry.resolve("ant/switch-delay-v2").components[0].params
        assert {"switch_low", "switch_high"} <= set(sw) and "delay" not in sw  # no sub-table leaks in
        # the plant applies it: until t_s clean, then the 2.75-step graded delay
        plant = rb.load("ant/switch-delay-v2", seed=0, switch_low=5, switch_high=5)
        u, a, infos = drive(plant, 12)
        assert infos[-1]["params"]["fractional_delay"] == 2.75
        for t in range(len(u)):
            want = u[t] if t < 5 else graded(u, t, 2.75)
            np.testing.assert_allclose(a[t], np.clip(want, -1, 1), rtol=0, atol=1e-12, err_msg=f"step {t}")
        # overrides still take the mode's keys
        assert registry.resolve("ant/switch-delay-v2", fractional_delay=0.5).components[0].params[
            "fractional_delay"] == 0.5
        assert registry.tables_fingerprint(2) != registry.tables_fingerprint(1)
    finally:
        registry._load_version.cache_clear()
    assert registry.tables_fingerprint(1) == v1  # v1 is untouched


@pytest.mark.parametrize("block,match", [
    ("[schedules.switch.wobble]\nfractional_delay = 2.0\n",
     r"unknown key 'wobble' in ant.toml \[schedules.switch\].*\['switch_low', 'switch_high'\].*'delay'"),
    ("[schedules.switch.delay]\ndelay = 2\n",
     r"unknown key\(s\) \['delay'\] in ant.toml \[schedules.switch.delay\]; allowed: \['fractional_delay'\]"),
    ("[schedules.switch.delay]\nfractional_delay = -1.0\n",
     r"'fractional_delay' in ant.toml \[schedules.switch.delay\] = -1.0 is invalid"),
    ("[schedules.switch.mismatch]\ngain_low = 2.0\n", r"gain_low.*\[schedules.switch.mismatch\].*<= gain_high"),
    ("[schedules.switch.delay]\n", r"\[schedules.switch.delay\] is empty"),
    ("[schedules.fixed.delay]\nfractional_delay = 2.0\n", r"\[schedules.fixed.delay\].*ramp and switch only"),
    ("[schedules.ramp.clean]\nfractional_delay = 2.0\n", r"unknown key 'clean'"),
])
def test_bad_schedule_mode_parameters_are_refused_clearly(tmp_path, monkeypatch, block, match):
    sched = block.split(".")[1]  # "[schedules.<sched>.<mode>]"
    anchor = f"[schedules.{sched}]\n"
    _edited_tables(tmp_path, monkeypatch, anchor, block + "\n" + anchor, env="ant")
    try:
        with pytest.raises(ValueError, match=match):
            registry.resolve("ant/clean-v2")
        registry.resolve("ant/clean-v1")  # the other version is unaffected
    finally:
        registry._load_version.cache_clear()


@pytest.mark.parametrize("env", ENVS)
def test_shipped_schedule_mode_parameters_resolve(env):
    """Each [schedules.<s>.<mode>] of the shipped v2 tables reaches that task, and only that task."""
    import tomllib

    with open(registry.data_dir("tasks") / "v2" / f"{env}.toml", "rb") as f:
        raw = tomllib.load(f)
    for sched in ("ramp", "switch"):
        subs = {m: v for m, v in raw["schedules"][sched].items() if isinstance(v, dict)}
        for mode in PERTURBED_V2:
            got = table(f"{env}/{sched}-{mode}-v2")
            want = {**raw["modes"][mode], **subs.get(mode, {})}
            assert {k: got[k] for k in want} == pytest.approx(want), (env, sched, mode)
            assert table(f"{env}/{mode}-v2") == pytest.approx(raw["modes"][mode])


PERTURBED_V2 = ("delay", "mismatch", "nonlinear", "stress")
