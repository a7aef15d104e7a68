"""The oracle residual inverts the invertible modes; the calibration bounds (slow)."""

import numpy as np
import pytest

import residual_bench as rb
from residual_bench import calibration


@pytest.mark.parametrize("task", ["walker2d/mismatch", "walker2d/nonlinear", "walker2d/ramp-nonlinear",
                                  "walker2d/switch-mismatch"])
def test_oracle_command_restores_the_expert_action(task):
    """Through the hidden map, the oracle's command applies exactly b (where reachable)."""
    kw = {"ramp_steps": 10} if "ramp" in task else {"switch_low": 5, "switch_high": 5} if "switch" in task else {}
    plant = rb.load(task, seed=0, **kw)
    plant.reset()
    rng = np.random.default_rng(0)
    for t in range(20):
        b = rng.uniform(-0.3, 0.3, 6)  # reachable: |b - c| / g <= 1
        u = calibration.oracle_command(b, plant.privileged_info() | {"severity": plant.task._schedules[0](t)})
        plant.step(u)
        np.testing.assert_allclose(plant.physics.control(), b, atol=1e-9)


def test_oracle_refuses_modes_without_inverse():
    plant = rb.load("hopper/delay")
    plant.reset()
    info = plant.privileged_info() | {"severity": 1.0}
    with pytest.raises(ValueError, match="no exact inverse"):
        calibration.oracle_command(np.zeros(3), info)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["hopper", "walker2d", "ant"])
def test_calibration_bounds_hold_for_shipped_experts(env):
    # The calibration's own seeds 0..9, fixed modes only (about a third of the
    # calibration's episodes). Fewer seeds do not guard anything: per-episode SDs
    # reach 75% of the mean (ant, walker2d mismatch), and on seeds 0..4 the
    # bounds flip on noise alone.
    results = calibration.measure(env, seeds=range(10), log=lambda s: None,
                                  names=["clean", "delay", "mismatch", "nonlinear", "stress"])
    bad = [(t, b, v) for t, b, v, ok in calibration.check_bounds(results) if not ok]
    assert not bad, bad


def _fake(clean, rows):
    out = {"clean": {"expert": [clean, clean], "oracle": None}}
    for mode, (e, o) in rows.items():
        out[mode] = {"expert": [e, e], "oracle": None if o is None else [o, o]}
    return out


def test_bounds_and_render_report_the_held_out_check():
    main = _fake(100.0, {"delay": (10.0, None), "mismatch": (50.0, 90.0), "nonlinear": (70.0, 80.0),
                         "stress": (5.0, None)})
    rows = {(t, b): (v, ok) for t, b, v, ok in calibration.check_bounds(main)}
    assert rows[("mismatch", "oracle recovers >= 50% of the loss")] == (pytest.approx(0.8), True)
    assert rows[("nonlinear", "oracle recovers >= 50% of the loss")] == (pytest.approx(1 / 3), False)
    assert rows[("nonlinear", "drop >= 20%")] == (pytest.approx(0.3), True)
    held = _fake(100.0, {"delay": (10.0, None), "mismatch": (50.0, 55.0), "nonlinear": (70.0, 95.0),
                         "stress": (5.0, None)})
    text = calibration.render({"hopper": main}, [0, 1], {"hopper": {"delay": {"delay": 3}}}, {},
                              {"hopper": held}, [2, 3])
    assert "Held-out check on seeds 2..3" in text
    held_part = text.split("Held-out check")[1]
    assert "| oracle recovers >= 50% of the loss | mismatch | 0.10 | **no** |" in held_part
    assert "| oracle recovers >= 50% of the loss | nonlinear | 0.83 | yes |" in held_part


@pytest.mark.parametrize("kw", [{"episodes": 1}, {"holdout": 1}, {"holdout": -2}, {"workers": 0}])
def test_calibrate_refuses_bad_episode_counts(kw, tmp_path):
    with pytest.raises(ValueError, match="episodes|holdout|workers"):
        calibration.calibrate(envs=("hopper",), out=str(tmp_path / "c.md"), **kw)
