"""Training S seeds in lockstep vs S separate processes, end to end (issue 10 §3).

For each S in ``--seeds``, the same S training runs (one representation on
one env, its training mixture, the residual SAC of the benchmark's recipe,
seeds 0..S-1) are timed two ways on this machine, all cores available:

* **processes** -- S separate processes started together (what ``residual-bench
  curves --workers N`` or several queues do);
* **lockstep** -- one process, one thread per seed, the S updates of each step
  in one program (``residual-bench curves --lockstep S``,
  ``residual_bench.agents.lockstep``: bit-identical to the runs alone).

Each run first takes ``--warmup`` steps (random warm-up, the first updates
and their compilation), then all of them wait at a barrier and take
``--steps`` more steps, timed. The **aggregate rate** is S x steps over the
time from the barrier to the last run's end; **lockstep / processes** > 1
means lockstep wins here.

    python benchmarks/lockstep_training.py [--env hopper] [--representation raw] [--seeds 1,3,5]
                                           [--warmup 1300] [--steps 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")


def _stepper(env, representation, seed):
    """The training loop of one run (``sac_speed``'s resumable step loop) on its
    env and agent as ``core.train_residual`` builds them."""
    from sac_speed import _Stepper

    from residual_bench.protocol import core, curves

    (spec,) = curves.curve_specs([env], [representation], [seed], [100_000])
    return _Stepper(*core.training_setup(spec))


def _file_barrier(folder, name, parties, timeout=900):
    open(os.path.join(folder, f"{name}.ready"), "w").close()
    end = time.time() + timeout
    while sum(f.endswith(".ready") for f in os.listdir(folder)) < parties:
        if time.time() > end:
            raise TimeoutError("the other benchmark processes did not get ready")
        time.sleep(0.005)


def _worker_alone(args):
    from residual_bench import _quiet  # noqa: F401

    st = _stepper(args.env, args.representation, args.seed)
    st.run(args.warmup)
    _file_barrier(args.barrier, f"seed{args.seed}", args.parties)
    t0 = time.perf_counter_ns()
    st.run(args.steps)
    t1 = time.perf_counter_ns()
    print(json.dumps({"t0": t0, "t1": t1}))


def _worker_lockstep(args):
    from residual_bench import _quiet  # noqa: F401
    from residual_bench.agents import lockstep

    S = args.parties
    group, barrier, times = lockstep.Lockstep(), threading.Barrier(S), [None] * S
    errors = []

    def work(seed):
        try:
            st = _stepper(args.env, args.representation, seed)
            with lockstep.joined(group):
                st.run(args.warmup)
                with lockstep.away():
                    barrier.wait()
                t0 = time.perf_counter_ns()
                st.run(args.steps)
                times[seed] = (t0, time.perf_counter_ns())
        except Exception as e:  # noqa: BLE001
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=work, args=(s,)) for s in range(S)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    print(json.dumps({"t0": min(t for t, _ in times), "t1": max(t for _, t in times),
                      "per_program": group.updates / max(1, group.dispatches)}))


def _run(cmd):
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(p):
    out, err = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"benchmark worker failed:\n{err[-2000:]}")
    return json.loads(out.strip().splitlines()[-1])


def measure(args, S):
    base = [sys.executable, __file__, "--env", args.env, "--representation", args.representation,
            "--warmup", str(args.warmup), "--steps", str(args.steps), "--parties", str(S)]
    with tempfile.TemporaryDirectory() as folder:
        procs = [_run(base + ["--_worker", "alone", "--seed", str(s), "--barrier", folder]) for s in range(S)]
        res = [_result(p) for p in procs]
    t_proc = (max(r["t1"] for r in res) - min(r["t0"] for r in res)) / 1e9
    lock = _result(_run(base + ["--_worker", "lockstep"]))
    t_lock = (lock["t1"] - lock["t0"]) / 1e9
    return S * args.steps / t_proc, S * args.steps / t_lock, lock["per_program"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="hopper")
    ap.add_argument("--representation", default="raw")
    ap.add_argument("--seeds", default="1,3,5")
    ap.add_argument("--warmup", type=int, default=1300, help="steps before timing (past min_replay_size)")
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per seed")
    ap.add_argument("--_worker", choices=["alone", "lockstep"], help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--parties", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--barrier", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._worker == "alone":
        return _worker_alone(args)
    if args._worker == "lockstep":
        return _worker_lockstep(args)
    print(f"lockstep training: {args.env}/{args.representation}, {os.cpu_count()} CPUs, load avg "
          f"{os.getloadavg()[0]:.1f}; {args.warmup} warm-up + {args.steps} timed steps per seed")
    print(f"{'S':>3s} {'processes steps/s':>18s} {'lockstep steps/s':>17s} {'lockstep / processes':>21s} "
          f"{'updates per program':>20s}")
    for S in (int(x) for x in args.seeds.split(",")):
        proc, lock, per = measure(args, S)
        print(f"{S:3d} {proc:18.0f} {lock:17.0f} {lock / proc:20.2f}x {per:20.2f}", flush=True)


if __name__ == "__main__":
    main()
