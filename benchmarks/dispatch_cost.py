"""What a jitted call costs per argument and per result buffer, for the residual SAC state.

The fused SAC update takes and returns the whole ``TrainingState`` (policy, two
critics, their targets, Adam moments and counts, temperature, key, step count:
~80 leaves at 128x128). This prints, in one run, microseconds per call of:

* ``in N -> 1``: a jitted function reading the state's N leaves, returning a scalar;
* ``1 -> N small``: one small input, N results of 4 floats each (the count alone);
* ``1 -> N state``: N results shaped like the state's leaves (count and bytes);
* ``1 -> packed state``: the same bytes as one flat buffer per dtype;
* ``1 -> 1``: one small input, one small result (the floor).

Measured here (2026-12-17, load average 7 on 2 cores): 80 inputs 74 us against
the 1 -> 1 floor's 26 us; 80 small results 330 us; the state's bytes as 80
buffers 585 us against 483 us packed. So packing the state between updates
would save ~0.1 ms per training step here (of ~7 ms) -- and it changes the
update's XLA program (the pack / unpack fuse into it) and with it the float32
rounding: after one update the parameters differ by 1 ulp (1.5e-8) from the
unpacked update's, so the fused, split and sequential paths would no longer
train bit-identically, nor resume states bit for bit. Not adopted; kept as a
measurement (issue 10 item 2).

    python benchmarks/dispatch_cost.py [--hidden 128] [--calls 500]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import residual_bench as rb  # noqa: E402
from residual_bench.agents import make_environment_spec  # noqa: E402
from residual_bench.agents.sac import SACAgent, SACConfig  # noqa: E402


def np_prod(shape):
    return int(np.prod(shape, dtype=np.int64))


def per_call_us(fn, arg, calls):
    out = fn(arg)
    jax.block_until_ready(out)
    t = time.perf_counter()
    for _ in range(calls):
        out = fn(arg)
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / calls * 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--calls", type=int, default=500)
    args = ap.parse_args()
    env = rb.load("hopper/clean", seed=0)
    agent = SACAgent(make_environment_spec(env), SACConfig(hidden_sizes=(args.hidden, args.hidden)), seed=0)
    leaves = jax.tree_util.tree_leaves(agent.learner.state)
    n = len(leaves)
    shapes = [(jnp.shape(x), jnp.asarray(x).dtype) for x in leaves]
    small = jnp.ones((4,), jnp.float32)
    dtypes = sorted({d for _, d in shapes}, key=str)
    sizes = {d: sum(int(np_prod(s)) for s, d2 in shapes if d2 == d) for d in dtypes}
    fns = {
        f"in {n} -> 1": (jax.jit(lambda ls: ls[0].ravel()[0].astype(jnp.float32) + 1), leaves),
        f"1 -> {n} small": (jax.jit(lambda x: [x + i for i in range(n)]), small),
        f"1 -> {n} state": (jax.jit(lambda x: [jnp.full(s, x[0], d) for s, d in shapes]), small),
        "1 -> packed state": (jax.jit(lambda x: tuple(jnp.full((sizes[d],), x[0], d) for d in dtypes)), small),
        "1 -> 1": (jax.jit(lambda x: x + 1), small),
    }
    print(f"jax {jax.__version__} on {jax.default_backend()}; residual SAC state at {args.hidden}x{args.hidden}: "
          f"{n} leaves; load average {os.getloadavg()[0]:.1f}")
    res = {k: per_call_us(f, a, args.calls) for k, (f, a) in fns.items()}
    for k, v in res.items():
        print(f"{k:18s} {v:8.1f} us/call   ({v / res['1 -> 1']:.1f}x the 1 -> 1 floor)")


if __name__ == "__main__":
    main()
