"""Feature cost per env step vs one residual SAC update, walker2d, default channels.

Prints, measured in one run on this machine:
  * the RG tensor's time per env step: one window (24 actuated channels, W=64,
    K=4), and vmapped over 8 windows (per window);
  * the literal NumPy reference's time (tests/rg_reference.py) and the speed-up;
  * the full per-step cost of the ``action_rg2d_full`` representation
    (window push + one jitted feature call, as the residual env runs it);
  * one residual SAC update with the standard residual config
    (128x128, batch 256, CNN encoder over the K x C x C tensor);
  * the ratios (goals: >= 50x vs the reference; feature cost <= 25% of an update).

    python benchmarks/features_speed.py [--reps 30]
"""

import argparse
import os
import statistics
import sys
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(_ROOT, "tests"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import residual_bench as rb  # noqa: E402
from rg_reference import rg_tensor_reference  # noqa: E402
from residual_bench.agents import make_environment_spec  # noqa: E402
from residual_bench.agents.sac import SACAgent  # noqa: E402
from residual_bench.features import RepresentationEnv, rg_tensor  # noqa: E402
from residual_bench.features.encoders import make_encoder  # noqa: E402
from residual_bench.protocol.core import residual_config  # noqa: E402


def timed(fn, reps):
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=30)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    res = rb.load_residual("walker2d/stress", seed=0, expert=lambda o: np.zeros(6))
    env = RepresentationEnv(res, "action_rg2d_full")
    ts = env.reset()
    for _ in range(70):  # fill the window with real records
        ts = env.step(rng.uniform(-1, 1, 6))
        if ts.last():
            ts = env.reset()
    rep = env.rep
    idx = rep._act_idx
    win = np.asarray(rep._win[:, idx], np.float32)
    wins = np.stack([win + 0.01 * i for i in range(8)])
    f1 = jax.jit(rg_tensor)
    f8 = jax.jit(jax.vmap(rg_tensor))
    f1(win).block_until_ready()
    f8(wins).block_until_ready()

    # residual SAC update on phi_t of this representation
    agent = SACAgent(make_environment_spec(env), residual_config("standard", min_replay_size=256),
                     seed=0, encoder=make_encoder(env.observation_spec()))
    obs = ts.observation
    for i in range(300):
        agent.replay.add(obs, rng.uniform(-1, 1, 6), 1.0, 1.0, obs)
    batch = agent.replay.sample(256)
    upd = agent.learner._update
    state = agent.learner.state
    jax.block_until_ready(upd(state, batch))

    res_obs = res._observe(res._obs, np.zeros(res._zeros_record.size))

    def feature_step():
        return rep(res_obs)

    t_one, t_vmap, t_step, t_upd = [], [], [], []
    for _ in range(3):  # interleaved rounds
        t_one.append(timed(lambda: f1(win), args.reps))
        t_vmap.append(timed(lambda: f8(wins), max(5, args.reps // 4)) / 8)
        t_step.append(timed(feature_step, args.reps))
        t_upd.append(timed(lambda: upd(state, batch)[1]["critic_loss"], args.reps))
    t_one, t_vmap, t_step, t_upd = map(statistics.median, (t_one, t_vmap, t_step, t_upd))
    t0 = time.perf_counter()
    rg_tensor_reference(win.astype(np.float64))
    t_ref = time.perf_counter() - t0

    print(f"walker2d, actuated channels C={win.shape[1]}, W={win.shape[0]}, K=4")
    print(f"rg_tensor, one window           {t_one * 1e3:8.2f} ms")
    print(f"rg_tensor, vmap(8) per window   {t_vmap * 1e3:8.2f} ms")
    print(f"literal NumPy reference         {t_ref * 1e3:8.2f} ms   speed-up {t_ref / t_one:6.0f}x (goal >= 50x)")
    print(f"action_rg2d_full per env step   {t_step * 1e3:8.2f} ms")
    print(f"residual SAC update (128x128+CNN, batch 256) {t_upd * 1e3:8.2f} ms")
    print(f"feature step / update           {t_step / t_upd:8.1%}   (goal <= 25%)")


if __name__ == "__main__":
    main()
