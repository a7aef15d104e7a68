"""Per-episode mismatch draws: what decides whether a draw costs the expert, and whether the oracle wins it back.

    python tasks/candidates/mismatch_draws.py ENV SEED0 N [--set ENV/mismatch.KEY=VALUE ...] > report.md

For each seed: the drawn ``a = M u + c`` (from ``privileged_info()``), per actuator its bias c_j and
the reach of its applied control at full command, ``lo_j = sum_i |M_ji| - c_j`` (how far negative
``a_j`` can go) and ``hi_j = sum_i |M_ji| + c_j`` (how far positive; below 1 is authority no command
restores), the expert's return and the oracle's (exact inverse through the residual env, alpha of the
protocol), on the v2 mismatch task with the same overrides ``residual-bench calibrate --set`` takes.
Rows are sorted by the smallest reach over actuators. Scratch analysis behind ``tasks/candidates/``,
not part of the package.
"""
import argparse
import sys

import numpy as np

from residual_bench.calibration import OracleResidual, parse_overrides, task_overrides
from residual_bench.protocol.core import expert_return, residual_env, run_episode
from residual_bench.registry import resolve

VERSION = "v2"


def draws(spec, seeds):
    """``(seed, lo, hi, c, expert, oracle)`` per seed of the resolved mismatch task ``spec``."""
    rows = []
    for seed in seeds:
        expert = expert_return(spec, seed)
        e = residual_env(spec, seed)
        oracle = run_episode(e, OracleResidual(e))
        params = e.privileged_info()["params"]      # the draw of this seed's episode
        m, c = np.asarray(params["matrix"]), np.asarray(params["biases"])
        k = np.abs(m).sum(1)
        rows.append((seed, k - c, k + c, c, expert, oracle))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("env")
    ap.add_argument("seed0", type=int)
    ap.add_argument("n", type=int)
    ap.add_argument("--set", action="append", default=[], metavar="ENV/mismatch.KEY=VALUE")
    ap.add_argument("--sort", type=int, default=None, metavar="J",
                    help="sort by actuator J's lo (default: the smallest reach over actuators)")
    args = ap.parse_args(argv)
    over = task_overrides(parse_overrides(args.set).get(args.env, {}), "mismatch")
    spec = resolve(f"{args.env}/mismatch-{VERSION}", **over)
    names = list(residual_env(spec, args.seed0).plant.layout.actuator_names)
    if args.sort is not None and not 0 <= args.sort < len(names):
        raise SystemExit(f"--sort {args.sort}: {args.env} has actuators 0..{len(names) - 1} ({', '.join(names)})")
    seeds = range(args.seed0, args.seed0 + args.n)
    rows = draws(spec, seeds)
    clean = [expert_return(f"{args.env}/clean-{VERSION}", s) for s in seeds]
    m = len(names)
    print(f"# {args.env} mismatch-{VERSION} draws, seeds {seeds[0]}..{seeds[-1]}, overrides {over or 'none'}\n")
    print(f"`python tasks/candidates/mismatch_draws.py {' '.join(sys.argv[1:] if argv is None else argv)}`; "
          f"clean return on these seeds {np.mean(clean):.0f} ± {np.std(clean):.0f}.\n")
    head = " | ".join(f"c{j} | lo{j} | hi{j}" for j in range(m))
    print("Actuators: " + ", ".join(f"{j} `{n}`" for j, n in enumerate(names)) + ".\n")
    print(f"| seed | {head} | expert | oracle |")
    print("| ---: " * (2 + 3 * m + 1) + "|")
    if args.sort is None:
        key = lambda r: min(r[1].min(), r[2].min())  # noqa: E731
    else:
        key = lambda r: r[1][args.sort]  # noqa: E731
    for seed, lo, hi, c, x, o in sorted(rows, key=key):
        cells = " | ".join(f"{c[j]:+.3f} | {lo[j]:.3f} | {hi[j]:.3f}" for j in range(m))
        print(f"| {seed} | {cells} | {x:.0f} | {o:.0f} |")


if __name__ == "__main__":
    main()
