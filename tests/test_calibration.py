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
    results = calibration.measure(env, seeds=range(3), log=lambda s: None,
                                  names=["clean", "delay", "mismatch", "nonlinear", "stress"])
    bad = [(t, b, v) for t, b, v, ok in calibration.check_bounds(results) if not ok]
    assert not bad, bad
