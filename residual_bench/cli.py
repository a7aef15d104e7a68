"""The ``residual-bench`` command line."""

from __future__ import annotations

import argparse
import sys


def _cmd_tasks(args):
    from residual_bench import list_suites, list_tasks, resolve

    rows = []
    for tid in list_tasks():
        spec = resolve(tid)
        if spec.is_mixture:
            modes = "+".join(c.mode for c in spec.components)
            params = "weights=" + ",".join(f"{w:g}" for w in spec.weights)
        else:
            modes = spec.mode
            params = ", ".join(f"{k}={v:g}" for k, v in sorted(spec.components[0].params.items()))
        rows.append((tid, spec.env, modes, spec.schedule, params))
    w = [max(len(r[i]) for r in rows + [("id", "env", "mode", "schedule", "params")]) for i in range(4)]
    print(f"{'id':<{w[0]}}  {'env':<{w[1]}}  {'mode':<{w[2]}}  {'schedule':<{w[3]}}  params")
    for r in rows:
        print(f"{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]:<{w[2]}}  {r[3]:<{w[3]}}  {r[4]}")
    print(f"\n{len(rows)} tasks; suites: {', '.join(list_suites())}")
    return 0


def _cmd_train_expert(args):
    from residual_bench import experts

    best = experts.train(args.env, steps=args.steps, seed=args.seed, out=args.out,
                         eval_every=args.eval_every)
    print(f"best evaluation: {best}")
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog="residual-bench", description="Residual RL under hidden actuator drift")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("tasks", help="print the task table").set_defaults(func=_cmd_tasks)
    t = sub.add_parser("train-expert", help="train a frozen expert with SAC on the clean plant")
    t.add_argument("env", choices=["hopper", "walker2d", "ant"])
    t.add_argument("--steps", type=int, default=300_000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", default=None, help="output folder (default runs/experts/<env>)")
    t.add_argument("--eval-every", type=int, default=25_000)
    t.set_defaults(func=_cmd_train_expert)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    if getattr(args, "out", "") is None:
        args.out = f"runs/experts/{args.env}"
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
