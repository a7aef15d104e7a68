"""Replay memory per representation and env: bytes per stored transition, old vs new,
and the peak resident memory of a training run at 400k steps.

Table 1 (every registered representation on hopper, walker2d and ant; shapes from
``residual_bench.features.make_representation``):

* ``old B/tr``: the previous replay -- observation and next observation in full,
  float32, plus action, reward, discount;
* ``new B/tr``: the compact replay (each observation once, next observation by
  index, RG tensors as upper triangles, ``rg2d_seq`` as shared frames; exact):
  for a sequence leaf the projection counts one new frame per transition (the
  most a shifting sequence needs), ``meas`` the bytes actually stored per
  transition on a real stream of the representation (``--stream`` steps,
  random residual actions, episode ends included);
* ``f16 B/tr``: the same with ``SACConfig.replay_float16`` (tensor blocks float16);
* projected replay size at ``--steps`` transitions (400k) for old and new.

Table 2 (``--measure``, one subprocess per (env, representation); default the
tensor representations and raw): build the representation env and a residual
SAC agent with ``max_replay_size = --steps``, record a real stream, compile
and run a few updates, fill the replay to ``--steps`` transitions by cycling
the stream, run updates again, and report the process's peak RSS
(``ru_maxrss``) with the replay's own byte count. The recorded stream (whole
observations, kept to cycle through while filling) is this benchmark's, not a
run's: ``run GB`` is the peak less the stream's bytes, what a training run at
``--steps`` holds -- the goal is <= 4 GB.

    python benchmarks/replay_memory.py [--steps 400000] [--stream 1500] [--measure] [--only ant/action_rg2d_full]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

ENVS = ("hopper", "walker2d", "ant")
MEASURE_DEFAULT = ("raw", "action_rg", "action_rg2d_full", "action_rg2d_seq")
GOAL = 4e9


def _rss_bytes():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def _peak_bytes():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _residual(env):
    import residual_bench as rb

    m = rb.load(f"{env}/clean").action_spec().shape[0]
    return rb.load_residual(f"{env}/stress", seed=0, expert=lambda o: np.zeros(m)), m


def _record(rep_env, m, n, seed=0):
    """n real transitions (obs, action, reward, discount, next_obs) with random actions."""
    rng = np.random.default_rng(seed)
    out = []
    ts = rep_env.reset()
    while len(out) < n:
        a = rng.uniform(-1, 1, m)
        ts2 = rep_env.step(a)
        out.append((ts.observation, a, ts2.reward, ts2.discount, ts2.observation))
        ts = rep_env.reset() if ts2.last() else ts2
    return out


def table(args):
    from residual_bench.agents.replay import ReplayBuffer
    from residual_bench.agents.sac.acting import replay_layout
    from residual_bench.features import EnvInfo, RepresentationEnv, list_representations, make_representation

    n = args.steps
    rows = []
    for env in ENVS:
        res, m = _residual(env)
        info = EnvInfo.from_env(res)
        for name in list_representations():
            try:
                rep = make_representation(name, info)
            except Exception as e:  # noqa: BLE001 - report and go on
                print(f"  {env}/{name}: cannot build ({e})")
                continue
            spec = rep.spec
            buf = ReplayBuffer(n, **replay_layout(spec))
            fp = buf.footprint(spec, (m,))
            fp16 = ReplayBuffer(n, **replay_layout(spec, float16=True)).footprint(spec, (m,))
            meas = None
            if any(k.endswith("_seq") for k in spec) and args.stream:
                stream = _record(RepresentationEnv(res, name), m, args.stream)
                b = ReplayBuffer(args.stream, **replay_layout(spec))
                for tr in stream:
                    b.add(*tr)
                meas = b.nbytes / len(stream)
            shapes = " ".join(f"{k}{tuple(s.shape)}" for k, s in spec.items()
                              if k not in ("observation", "expert_action"))
            rows.append((env, name, shapes, fp["old"], fp["total"], meas, fp16["total"]))
    print(f"\nTable 1: bytes per stored transition and projected replay size at {n} transitions")
    print(f"{'env/representation':38s} {'old B/tr':>9s} {'new B/tr':>9s} {'meas':>8s} {'f16 B/tr':>9s} "
          f"{'old GB':>7s} {'new GB':>7s} {'f16 GB':>7s}  blocks")
    for env, name, shapes, old, new, meas, f16 in rows:
        eff = meas if meas is not None else new
        print(f"{env + '/' + name:38s} {old:9.0f} {new:9.0f} {('%8.0f' % meas) if meas else '       -'} "
              f"{f16:9.0f} {old * n / 1e9:7.2f} {eff * n / 1e9:7.2f} {f16 * n / 1e9:7.2f}  {shapes}")


def measure_one(env, name, steps, stream_n, float16):
    """Runs in a subprocess: the peak RSS of a training process at `steps` transitions."""
    import jax

    from residual_bench.agents import make_environment_spec
    from residual_bench.agents.sac import SACAgent
    from residual_bench.features import RepresentationEnv
    from residual_bench.features.encoders import make_encoder
    from residual_bench.protocol.core import residual_config

    t0 = time.time()
    res, m = _residual(env)
    rep_env = RepresentationEnv(res, name)
    spec = make_environment_spec(rep_env)
    config = residual_config("standard", max_replay_size=steps, min_replay_size=256,
                             replay_float16=float16)
    agent = SACAgent(spec, config, seed=0, encoder=make_encoder(spec.observations))
    stream = _record(rep_env, m, stream_n)
    rb = agent.replay
    for tr in stream[:300]:
        rb.add(*tr)
    for _ in range(3):
        agent.learner.step()
    jax.block_until_ready(agent.learner.state)
    rss_ready = _rss_bytes()
    i = 300
    while len(rb) < steps:
        tr = stream[i % len(stream)]
        rb.add(*tr)
        i += 1
    for _ in range(3):
        agent.learner.step()
    jax.block_until_ready(agent.learner.state)
    stream_bytes = sum(np.asarray(x).nbytes for tr in stream for x in jax.tree_util.tree_leaves(tr))
    return {"env": env, "name": name, "float16": float16, "steps": len(rb),
            "replay_bytes": rb.nbytes, "rss_ready": rss_ready, "rss_end": _rss_bytes(),
            "peak": _peak_bytes(), "stream_bytes": stream_bytes, "wall_s": time.time() - t0}


def measure(args):
    configs = []
    if args.only:
        for item in args.only.split(","):
            env, name = item.split("/")
            configs.append((env, name))
    else:
        configs = [(e, n) for e in ENVS for n in MEASURE_DEFAULT]
    print(f"\nTable 2: measured peak RSS of a training process with {args.steps} transitions in its replay "
          f"(goal <= {GOAL / 1e9:.0f} GB)")
    print(f"{'env/representation':38s} {'f16':>4s} {'replay B/tr':>11s} {'replay GB':>9s} {'RSS before':>10s} "
          f"{'peak RSS GB':>11s} {'stream GB':>9s} {'run GB':>7s}  goal (run GB)")
    for env, name in configs:
        for f16 in ((False, True) if args.float16 else (False,)):
            cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{env}/{name}", "--steps",
                   str(args.steps), "--stream", str(args.stream)] + (["--child-float16"] if f16 else [])
            out = subprocess.run(cmd, capture_output=True, text=True)
            line = [x for x in out.stdout.splitlines() if x.startswith("{")]
            if out.returncode != 0 or not line:
                err = (out.stderr.strip().splitlines() or ["?"])[-1]
                print(f"{env + '/' + name:38s} {str(f16):>4s}  failed: {err}")
                continue
            r = json.loads(line[-1])
            run = r["peak"] - r["stream_bytes"]
            print(f"{env + '/' + name:38s} {'yes' if f16 else 'no':>4s} {r['replay_bytes'] / r['steps']:11.0f} "
                  f"{r['replay_bytes'] / 1e9:9.2f} {r['rss_ready'] / 1e9:10.2f} {r['peak'] / 1e9:11.2f} "
                  f"{r['stream_bytes'] / 1e9:9.2f} {run / 1e9:7.2f}  "
                  f"{'met' if run <= GOAL else 'NOT met'}  ({r['wall_s']:.0f} s)", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400_000)
    ap.add_argument("--stream", type=int, default=1500, help="real steps recorded per representation")
    ap.add_argument("--measure", action="store_true", help="also measure peak RSS in subprocesses")
    ap.add_argument("--float16", action="store_true", help="measure with replay_float16 too")
    ap.add_argument("--only", default="", help="comma-separated env/representation to measure")
    ap.add_argument("--no-table", action="store_true")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--child-float16", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        env, name = args.child.split("/")
        print(json.dumps(measure_one(env, name, args.steps, args.stream, args.child_float16)))
        return
    load = os.getloadavg()
    print(f"replay memory benchmark: {args.steps} transitions; {os.cpu_count()} CPUs, load avg "
          f"{load[0]:.1f}; memory sizes do not depend on load")
    if not args.no_table:
        table(args)
    if args.measure or args.only:
        measure(args)


if __name__ == "__main__":
    main()
