"""What a jitted update pays to take in a replay batch: aligned vs numpy's own arrays, in one run.

JAX on CPU reads a numpy argument in place (zero copy) when its data start on a
64-byte boundary and copies it at every call otherwise; numpy's allocations are
16-byte aligned. ``ReplayBuffer.sample_compact`` therefore gathers every batch
array into a 64-byte-aligned one (``agents.replay.aligned_empty``).

For each (env, representation) below, a residual SAC agent is built as
``benchmarks/encoder_speed.py`` builds it (task ``<env>/stress``, a zero
expert, the standard residual config, batch 256; its replay filled with
random observations, RG tensors symmetric) and, in interleaved rounds:

* **sample** -- ``replay.sample_compact(256)``, ms per batch;
* **ingest aligned / numpy** -- a jitted function that reads one element of
  every batch leaf, called on the sampled batch as it is (aligned) and on a
  copy of it at numpy's alignment (each leaf copied to an address 16 bytes past
  a 64-byte boundary, as numpy's allocator gives): the cost of taking the batch
  in, ms per call;
* **update aligned / numpy** -- the agent's own jitted SAC update (the
  learner's fused program) on the two batches: what one training step pays.

Both batches hold the same values bit for bit (checked), so the updates
return the same state. Ratios are per round, medians reported.

    python benchmarks/batch_ingest.py [--cases ant/action_rg2d_seq,...] [--rounds 5] [--calls 10]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from encoder_speed import Case, learner_update  # noqa: E402

from residual_bench.agents.replay import ALIGN, aligned_empty  # noqa: E402
from residual_bench.features.encoders import make_encoder  # noqa: E402

CASES = ("hopper/raw", "ant/action_rg2d_full", "walker2d/action_rg2d_seq", "ant/action_rg2d_seq")


def numpy_aligned_copy(x):
    """A copy of ``x`` whose data start 16 bytes past an ALIGN boundary (numpy's usual alignment)."""
    x = np.asarray(x)
    out = aligned_empty((x.nbytes + ALIGN,), np.uint8)[16:16 + x.nbytes].view(x.dtype).reshape(x.shape)
    out[...] = x
    return out


def _touch(batch):
    return sum(jnp.ravel(x)[0].astype(jnp.float32) for x in jax.tree_util.tree_leaves(batch))


touch = jax.jit(_touch)


def timed(fn, n):
    t = time.perf_counter()
    for _ in range(n):
        out = fn()
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / n


def run_case(name, args):
    env_name, rep = name.split("/")
    case = Case(env_name, rep, make_encoder, args.batch)
    replay = case.agent.replay
    _, update = learner_update(case.agent.learner)
    batch = replay.sample_compact(args.batch)
    leaves = jax.tree_util.tree_leaves(batch)
    if not all(x.ctypes.data % ALIGN == 0 for x in leaves):
        raise SystemExit(f"{name}: sample_compact returned an array not on a {ALIGN}-byte boundary")
    other = jax.tree_util.tree_map(numpy_aligned_copy, batch)
    assert all(a.tobytes() == b.tobytes() for a, b in zip(leaves, jax.tree_util.tree_leaves(other)))
    state = case.state
    for b in (batch, other):                       # compile (same shapes: one program each)
        jax.block_until_ready(touch(b))
        jax.block_until_ready(update(state, b))
    mb = sum(x.nbytes for x in leaves) / 1e6
    rows = {k: [] for k in ("sample", "ingest_a", "ingest_n", "update_a", "update_n")}
    for r in range(args.rounds):
        order = ("a", "n") if r % 2 == 0 else ("n", "a")
        rows["sample"].append(timed(lambda: replay.sample_compact(args.batch), args.calls))
        for o in order:
            b = batch if o == "a" else other
            rows[f"ingest_{o}"].append(timed(lambda b=b: touch(b), args.calls))
            rows[f"update_{o}"].append(timed(lambda b=b: update(state, b)[0], args.calls))
    med = {k: statistics.median(v) * 1e3 for k, v in rows.items()}
    ri = statistics.median(n / a for n, a in zip(rows["ingest_n"], rows["ingest_a"]))
    ru = statistics.median(n / a for n, a in zip(rows["update_n"], rows["update_a"]))
    print(f"{name:<26s} {mb:8.1f} {med['sample']:9.2f} {med['ingest_a']:8.2f} {med['ingest_n']:8.2f} {ri:7.1f}x "
          f"{med['update_a']:9.2f} {med['update_n']:9.2f} {ru:7.2f}x", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated ENV/REPRESENTATION")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=10, help="calls per timing window")
    args = ap.parse_args()
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c.count("/") != 1]
    if bad:
        ap.error(f"--cases: {bad} are not ENV/REPRESENTATION (e.g. ant/action_rg2d_seq)")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; batch {args.batch}; {args.rounds} rounds x "
          f"{args.calls} calls; load average {os.getloadavg()[0]:.1f}; ms per call, 'x' = numpy's / aligned")
    print(f"{'case':<26s} {'MB':>8s} {'sample':>9s} {'ingest':>8s} {'(numpy)':>8s} {'x':>8s} "
          f"{'update':>9s} {'(numpy)':>9s} {'x':>8s}")
    for c in cases:
        run_case(c, args)


if __name__ == "__main__":
    main()
