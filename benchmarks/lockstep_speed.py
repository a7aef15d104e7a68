"""Would training S seeds in lockstep pay on this machine? (issue 10 §3)

Lockstep means one vmapped SAC update over the S parameter sets instead of S
separate updates. It pays only where one update leaves the hardware idle (a
GPU; dispatch-bound small programs). This measures, in one process, per
``--hidden`` size (batch 256, hopper raw's observation and action sizes):

* **single** -- ms per jitted update of one parameter set, chained,
  ``block_until_ready`` at the end;
* **vmapped S** -- ms per jitted ``vmap`` of the same update over S parameter
  sets and S batches;
* **lockstep gain** = S x single / vmapped: env-steps/s of S seeds in
  lockstep relative to the same S seeds trained one after the other in one
  process (> 1: lockstep wins).

Rounds alternate single and vmapped, the median of ``--repeats`` rounds is
reported, so drift in machine load hits both alike.

    python benchmarks/lockstep_speed.py [--hidden 128,256] [--seeds 1,3,5] [--updates 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from residual_bench.agents.replay import Transition  # noqa: E402
from residual_bench.agents.sac import SACConfig  # noqa: E402
from residual_bench.agents.sac.learning import make_update  # noqa: E402
from residual_bench.agents.sac.networks import SACNetworks  # noqa: E402

OBS, ACT, BATCH = 15, 3, 256      # hopper raw: observation 11 + expert action 3 + fill 1


def _batch(seed, lead=()):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.standard_normal(lead + (BATCH,) + s), jnp.float32)  # noqa: E731
    return Transition({"observation": f(OBS)}, jnp.tanh(f(ACT)), f(), jnp.ones(lead + (BATCH,)),
                      {"observation": f(OBS)})


def _time(fn, state, batch, n):
    t = time.perf_counter()
    for _ in range(n):
        state, _ = fn(state, batch)
    jax.block_until_ready(state)
    return (time.perf_counter() - t) / n


def measure(hidden, seeds, updates, repeats):
    cfg = SACConfig(hidden_sizes=(hidden, hidden), zero_init_last=True)
    init, update = make_update(SACNetworks(ACT, cfg), cfg, -float(ACT))
    dummy = {"observation": jnp.zeros((1, OBS), jnp.float32)}
    one = jax.jit(update)
    s1, b1 = init(jax.random.PRNGKey(0), dummy), _batch(0)
    _time(one, s1, b1, 5)
    rows = []
    for S in seeds:
        many = jax.jit(jax.vmap(update))
        sS = jax.vmap(lambda k: init(k, dummy))(jax.random.split(jax.random.PRNGKey(1), S))
        bS = _batch(1, (S,))
        _time(many, sS, bS, 5)
        rounds = [(_time(one, s1, b1, updates), _time(many, sS, bS, updates)) for _ in range(repeats)]
        t1 = float(np.median([a for a, _ in rounds]))
        tS = float(np.median([b for _, b in rounds]))
        rows.append((hidden, S, t1, tS, S * t1 / tS))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--hidden", default="128,256")
    ap.add_argument("--seeds", default="1,3,5")
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"lockstep: vmapped SAC update over S seeds vs one update; {jax.devices()[0].platform}, "
          f"{os.cpu_count()} CPUs, load avg {load:.1f}, batch {BATCH}")
    print(f"{'hidden':>6s} {'S':>3s} {'single ms':>10s} {'vmapped ms':>11s} {'lockstep gain':>14s}")
    for h in (int(x) for x in args.hidden.split(",")):
        for hidden, S, t1, tS, gain in measure(h, [int(x) for x in args.seeds.split(",")], args.updates,
                                               args.repeats):
            print(f"{hidden:6d} {S:3d} {t1 * 1e3:10.2f} {tS * 1e3:11.2f} {gain:13.2f}x", flush=True)


if __name__ == "__main__":
    main()
