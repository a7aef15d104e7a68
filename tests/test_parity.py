"""The plants reproduce Gymnasium's v5 envs exactly (clean mode)."""

import gymnasium as gym
import numpy as np
import pytest

import residual_bench as rb

GYM_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "ant": "Ant-v5"}


@pytest.mark.parametrize("env", sorted(GYM_IDS))
def test_parity_with_gymnasium(env):
    plant = rb.load(f"{env}/clean", seed=0)
    genv = gym.make(GYM_IDS[env]).unwrapped
    rng = np.random.default_rng(123)
    m = plant.num_actuators
    max_err, steps, terminations = 0.0, 0, 0

    def sync(ts):
        genv.reset(seed=0)  # mj_resetData (clears solver warm-start), as a Gymnasium reset does
        genv.set_state(plant.physics.data.qpos.copy(), plant.physics.data.qvel.copy())
        return np.abs(genv._get_obs() - ts.observation["observation"]).max()

    ts = plant.reset()
    max_err = max(max_err, sync(ts))
    while steps < 300:
        a = rng.uniform(-1, 1, m)
        ts = plant.step(a)
        o, r, terminated, truncated, _ = genv.step(a)
        steps += 1
        max_err = max(max_err, np.abs(o - ts.observation["observation"]).max(), abs(r - ts.reward))
        assert terminated == (ts.last() and ts.discount == 0.0), f"termination differs at step {steps}"
        if terminated:
            terminations += 1
            ts = plant.reset()
            max_err = max(max_err, sync(ts))
    assert max_err <= 1e-9, f"{env}: max |obs/reward difference| = {max_err}"
    assert terminations >= 1  # the comparison crossed at least one termination and reset
    assert ts.observation["observation"].dtype == np.float64


def test_observation_dimensions():
    dims = {"hopper": (11, 3), "walker2d": (17, 6), "ant": (105, 8)}
    for env, (n, m) in dims.items():
        p = rb.load(f"{env}/clean")
        assert p.observation_spec()["observation"].shape == (n,)
        assert p.action_spec().shape == (m,)


def test_time_limit_gives_discount_one():
    plant = rb.load("hopper/clean", seed=0, episode_length=5)
    ts = plant.reset()
    n = 0
    while not ts.last():
        ts = plant.step(np.zeros(3))
        n += 1
    assert n == 5 and ts.discount == 1.0


def test_termination_gives_discount_zero():
    plant = rb.load("hopper/clean", seed=0)
    ts = plant.reset()
    while not ts.last():
        ts = plant.step(np.ones(3))  # falls over quickly
    assert ts.discount == 0.0 and plant._step_count < 1000
