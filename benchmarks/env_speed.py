"""Plant step rate vs Gymnasium's v5 env on the same model, measured in one run.

Prints, per env: steps/s of the plant under ``clean`` and ``stress``, of
Gymnasium's ``<Env>-v5`` (the reference), their ratios, and the actuator hook's
cost (``Actuator.apply`` for ``stress``) as a fraction of one plant step.

A second table splits each step (resets included) into MuJoCo's own time
(``mj_step``, timed in a separate pass) and everything else: the stressed
controls make the simulation itself dearer (more contacts), which no plant code
can remove, so the "other" column is the part the plant's code decides.

    python benchmarks/env_speed.py [--steps 5000] [--repeats 5]
"""

import argparse
import os
import statistics
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import gymnasium as gym
import numpy as np

import residual_bench as rb

GYM = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "ant": "Ant-v5"}


def rate_plant(plant, actions):
    plant.reset()
    t = time.perf_counter()
    for a in actions:
        ts = plant.step(a)
        if ts.last():
            plant.reset()
    return len(actions) / (time.perf_counter() - t)


def rate_gym(env, actions):
    env.reset(seed=0)
    t = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return len(actions) / (time.perf_counter() - t)


def hook_cost(plant, actions):
    """Seconds per call of the stress actuator map (what before_step adds)."""
    plant.reset()
    act = plant.task._actuators[0]
    low, high = -np.ones(actions.shape[1]), np.ones(actions.shape[1])
    t = time.perf_counter()
    for i, a in enumerate(actions):
        if i % 900 == 0:
            act.new_episode(np.random.default_rng(i))
        act.apply(a, 1.0, low, high)
    return (time.perf_counter() - t) / len(actions)


def split_mujoco(run, *args):
    """(MuJoCo seconds, total seconds) of one ``run(*args)``: ``mujoco.mj_step`` timed."""
    import mujoco

    inner, spent = mujoco.mj_step, [0.0]

    def timed(*a, **k):
        t = time.perf_counter()
        inner(*a, **k)
        spent[0] += time.perf_counter() - t

    mujoco.mj_step = timed
    try:
        t = time.perf_counter()
        run(*args)
        return spent[0], time.perf_counter() - t
    finally:
        mujoco.mj_step = inner


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"{'env':<9} {'gym v5 st/s':>12} {'clean st/s':>11} {'stress st/s':>12} "
          f"{'clean/gym':>10} {'stress/gym':>11} {'hook/step':>10}")
    split = {}
    for env, gid in GYM.items():
        genv = gym.make(gid).unwrapped  # no wrappers: the bare model step as reference
        clean, stress = rb.load(f"{env}/clean"), rb.load(f"{env}/stress")
        m = clean.num_actuators
        # small actions keep episodes alive, so resets do not dominate
        actions = np.random.default_rng(0).uniform(-0.3, 0.3, (args.steps, m))
        r = {"gym": [], "clean": [], "stress": [], "hook": []}
        split[env] = {"gym": split_mujoco(rate_gym, genv, actions), "clean": split_mujoco(rate_plant, clean, actions),
                      "stress": split_mujoco(rate_plant, stress, actions)}
        for _ in range(args.repeats):  # interleaved, so drift in machine load hits all alike
            r["gym"].append(rate_gym(genv, actions))
            r["clean"].append(rate_plant(clean, actions))
            r["stress"].append(rate_plant(stress, actions))
            r["hook"].append(hook_cost(stress, actions))
        g, c, s = (statistics.median(r[k]) for k in ("gym", "clean", "stress"))
        hook = statistics.median(r["hook"])
        print(f"{env:<9} {g:>12.0f} {c:>11.0f} {s:>12.0f} {c / g:>10.2f} {s / g:>11.2f} {hook * s:>10.1%}")
    print(f"\nus per step (resets included): MuJoCo mj_step / other\n{'env':<9} {'gym v5':>15} {'clean':>15} {'stress':>15}")
    for env, parts in split.items():
        cells = [f"{mj / args.steps * 1e6:6.0f} / {(tot - mj) / args.steps * 1e6:5.0f}"
                 for mj, tot in (parts[k] for k in ("gym", "clean", "stress"))]
        print(f"{env:<9} " + " ".join(f"{c:>15}" for c in cells))


if __name__ == "__main__":
    main()
