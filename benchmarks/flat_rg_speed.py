"""Per-env-step cost of the flat RG features (``rg``, ``action_rg``): the ``pairs``
kernel (only the kept pairs and the diagonal) vs ``full`` (the whole K x C x C
tensor, then the kept entries read from it), with ``raw`` as the reference.

For each env, one ``RepresentationEnv`` per (representation, kernel) on
``<env>/nonlinear`` with a zero expert, stepped with the same random residual
actions (resets included); the time per env step is the median over
``--rounds`` windows of ``--steps`` steps, after a warm-up that compiles. Also
prints the largest |pairs - full| feature difference over the stream (float32
rounding: the kernels sum in another order).

    python benchmarks/flat_rg_speed.py [--envs hopper,walker2d,ant] [--steps 300] [--rounds 3]
"""

import argparse
import os
import statistics
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

import residual_bench as rb  # noqa: E402
from residual_bench.features import RepresentationEnv, flat_rg_kernel  # noqa: E402


def _env(env, rep, kernel):
    m = rb.load(f"{env}/clean").action_spec().shape[0]
    with flat_rg_kernel(kernel):
        e = RepresentationEnv(rb.load_residual(f"{env}/nonlinear", seed=0, expert=lambda o: np.zeros(m)), rep)
    return e, m


def _stream(e, m, steps, seed):
    """(seconds per step, features per step) for ``steps`` steps from a reset."""
    rng = np.random.default_rng(seed)
    ts, feats = e.reset(), []
    t = time.perf_counter()
    for _ in range(steps):
        ts = e.reset() if ts.last() else e.step(rng.uniform(-1, 1, m) * 0.3)
        feats.append(np.asarray(ts.observation.get("features", np.zeros(1))))
    return (time.perf_counter() - t) / steps, np.stack(feats)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", default="hopper,walker2d,ant")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"{'env/representation':<22} {'raw ms':>7} {'full ms':>8} {'pairs ms':>9} {'full/pairs':>10} "
          f"{'pairs/raw':>9} {'max |diff|':>10}")
    for env in args.envs.split(","):
        raw, m = _env(env, "raw", "pairs")
        _stream(raw, m, 50, 0)
        t_raw = statistics.median(_stream(raw, m, args.steps, r)[0] for r in range(args.rounds))
        for rep in ("rg", "action_rg"):
            envs = {k: _env(env, rep, k)[0] for k in ("full", "pairs")}
            for e in envs.values():
                _stream(e, m, 50, 0)                                   # compile
            t, f = {}, {}
            for k, e in envs.items():
                runs = [_stream(e, m, args.steps, r) for r in range(args.rounds)]
                t[k] = statistics.median(r[0] for r in runs)
                f[k] = runs[0][1]
            diff = float(np.abs(f["full"] - f["pairs"]).max())
            print(f"{env + '/' + rep:<22} {t_raw * 1e3:>7.2f} {t['full'] * 1e3:>8.2f} {t['pairs'] * 1e3:>9.2f} "
                  f"{t['full'] / t['pairs']:>9.1f}x {t['pairs'] / t_raw:>8.2f}x {diff:>10.1e}")


if __name__ == "__main__":
    main()
