"""The ``residual-bench`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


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
                         eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                         resume=args.resume, select=args.select, refill=args.refill,
                         height_cap=args.height_cap)
    print(f"best evaluation: {best}")
    return 0


def _common(p):
    p.add_argument("--budget", default=None, help="smoke | quick | standard | paper")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local instance); "
                   "'local-serial' runs in-process")
    p.add_argument("--store", default="results.sqlite", help="results store (SQLite file)")
    p.add_argument("--num-cpus", type=int, default=None, help="local Ray instance size (default: all cores)")


def _cmd_baselines(args):
    from residual_bench.protocol import api

    summary = api.run_baselines(budget=args.budget or "smoke", envs=args.envs.split(","),
                                representations=args.representations.split(","),
                                mixtures=_split(args.mixtures), address=args.address,
                                store=args.store, out=args.out, num_cpus=args.num_cpus)
    print(summary)
    return 0 if summary.ok else 1


def _split(text):
    return None if text is None else [t for t in text.split(",") if t]


def _print_diffs(store_path, run_ids):
    """Per-task paired diff of this request's runs: mean ± SD over runs, n episodes."""
    import numpy as np

    from residual_bench.protocol.store import ResultsStore

    with ResultsStore(store_path) as store:
        eps = store.episodes(run_ids=run_ids)
    by_task = {}
    for e in eps:
        by_task.setdefault(e["task"], {}).setdefault(e["run_id"], []).append(e["diff"])
    print(f"{'task':<28} {'diff = R(expert+residual) - R(expert)':>40}  runs  episodes")
    for task in sorted(by_task):
        per_run = [float(np.mean(v)) for v in by_task[task].values()]
        n_ep = sum(len(v) for v in by_task[task].values())
        sd = float(np.std(per_run, ddof=1)) if len(per_run) > 1 else float("nan")
        print(f"{task:<28} {np.mean(per_run):>+31.1f} ± {sd:>6.1f}  {len(per_run):>4}  {n_ep:>8}")


def _cmd_evaluate(args):
    from residual_bench.protocol import api

    summary, *_ = api.evaluate(args.path, budget=args.budget, address=args.address, store=args.store,
                               num_cpus=args.num_cpus, tasks=_split(args.tasks), train_steps=args.train_steps)
    print(summary)
    if summary.ok and (summary.done or summary.skipped):
        _print_diffs(args.store, summary.done + summary.skipped)
    return 0 if summary.ok else 1


def _cmd_submit(args):
    from residual_bench.protocol import api

    path = api.submit(args.path, budget=args.budget, address=args.address, store=args.store,
                      out=args.out, num_cpus=args.num_cpus, tasks=_split(args.tasks),
                      train_steps=args.train_steps)
    print(f"wrote {path}; render the board with `residual-bench board`")
    return 0


def _cmd_rescore_expert(args):
    from residual_bench import experts

    man = experts.rescore(args.env, args.run_dir or f"runs/experts/{args.env}", episodes=args.episodes,
                          top=args.top, rule=args.select)
    print(f"[{args.env}] policy.msgpack is now the candidate at {man['training_steps']} steps: "
          f"{man['selection_return']:.1f} on seeds {man['selection_seeds'][0]}..{man['selection_seeds'][1]}")
    return 0


def _cmd_scale_expert(args):
    from residual_bench import experts

    try:
        scales = [float(x) for x in args.scales.split(",") if x] if args.scales else experts.ACTION_SCALES
    except ValueError:
        raise ValueError(f"--scales must be comma-separated numbers in (0, 1], got {args.scales!r}") from None
    man = experts.choose_action_scale(args.env, args.run_dir or experts.expert_dir(args.env), scales=scales,
                                      episodes=args.episodes, rule=args.select)
    sel = man["action_scale_selection"]
    print(f"[{args.env}] action scale {man['action_scale']:g} (best by {sel['rule']} on seeds "
          f"{sel['seeds'][0]}..{sel['seeds'][1]})"
          + (f"; clean return {man['clean_return_mean']:.1f} ± {man['clean_return_sd']:.1f}"
             if "clean_return_mean" in man else ""))
    return 0


def _cmd_ship_expert(args):
    from residual_bench import experts

    man = experts.ship(args.env, args.run_dir or f"runs/experts/{args.env}")
    print(f"shipped {args.env}: {man['training_steps']} steps, clean return "
          f"{man['clean_return_mean']:.1f} ± {man['clean_return_sd']:.1f}")
    return 0


def _cmd_calibrate(args):
    from residual_bench import calibration

    _, out = calibration.calibrate(envs=args.envs.split(","), episodes=args.episodes, out=args.out,
                                   holdout=args.holdout, workers=args.workers, version=args.version,
                                   holdout_start=args.holdout_start, overrides=args.set or None,
                                   tasks=args.tasks.split(",") if args.tasks else None)
    print(f"wrote {out}")
    return 0


def _cmd_curves(args):
    from residual_bench.protocol import curves

    out = args.out or curves.default_out(args.version)
    if not args.collect_only:
        reps = curves.builtin_baselines() if args.representations == "all" else args.representations.split(",")
        specs = curves.curve_specs(args.envs.split(","), reps,
                                   [int(s) for s in args.seeds.split(",")],
                                   [int(c) for c in args.checkpoints.split(",")], mixture=args.mixture,
                                   version=args.version, eval_episodes=args.eval_episodes,
                                   suites=args.suites.split(","),
                                   hyperparameters=json.loads(args.hyperparameters or "{}"))
        deadline = None
        if args.time_limit is not None:
            if not args.time_limit > 0:
                raise SystemExit(f"--time-limit must be a positive number of minutes, got {args.time_limit}")
            deadline = time.time() + 60.0 * args.time_limit
        summary = curves.run_curves(specs, out, workers=args.workers, deadline=deadline, lockstep=args.lockstep,
                                    restart_unportable=args.restart_unportable)
        print(summary)
    if args.verify:
        from residual_bench.protocol.verify import VerificationError

        try:
            rep = curves.verify_curves(out, sample=args.verify, workers=args.workers)
        except VerificationError as exc:
            print(f"NOT VERIFIED: {exc}")
            return 1
        oth = rep["other_platform"]
        same = rep["checkpoints"] - oth["checkpoints"]
        print(f"verified {rep['runs']} curve runs: {rep['episodes']} paired episodes at {rep['checkpoints']} "
              f"checkpoints re-run from the shipped policies"
              + (f"; {same} checkpoint(s) made on this platform reproduced, max |re-run - stored| = "
                 f"{rep['max_abs_deviation']:.2g}" if same else ""))
        lat = rep["later"]
        if lat["evaluations"]:
            print(f"  later evaluations (curves-eval): {lat['evaluations']} checked, {lat['episodes']} episodes "
                  f"re-run, {lat['this_platform']} of them made on this platform (compared, included above)")
        if oth["checkpoints"]:
            print(f"  {oth['checkpoints']} checkpoint(s) were made on another platform: policies and identities "
                  f"verified, {oth['within_tolerance']} of {oth['episodes']} re-run episodes equal the stored "
                  f"ones (max |re-run - stored| = {oth['max_abs_deviation']:.3g}; chaotic episodes reproduce "
                  f"exactly only on their platform). Differences: " + " | ".join(oth["differences"]))
            print("  " + _lean_line(oth))
    rows = curves.collect(out)
    print(f"{'env':<9} {'mixture':<15} {'representation':<28} {'steps':>7} {'runs':>4} {'n':>4} "
          f"{'mean diff':>10} {'95% CI':>20}")
    for r in rows:
        print(f"{r['env']:<9} {r['mixture']:<15} {r['representation']:<28} {r['checkpoint']:>7} "
              f"{r['runs']:>4} {r['episodes']:>4} {float(r['mean_diff']):>+10.1f} "
              f"[{float(r['ci95_low']):+8.1f}, {float(r['ci95_high']):+8.1f}]")
    print(f"wrote {out}/curves.csv, summary.csv and curve_<env>.png")
    return 0


def _cmd_verify(args):
    from residual_bench.protocol import api
    from residual_bench.protocol.verify import VerificationError

    try:
        reports = api.verify(args.entries or None, out=args.out, sample=args.sample, all_episodes=args.all,
                             seed=args.seed, tolerance=args.tolerance, submission_dir=args.submission,
                             workers=args.workers)
    except VerificationError as exc:
        print(f"NOT VERIFIED: {exc}")
        return 1
    for r in reports:
        oth = r["other_platform"]
        here = r["episodes_checked"] - oth["episodes"]
        print(f"verified {r['entry']}: {r['runs']} runs, {r['episodes_checked']} of {r['episodes_total']} "
              f"paired episodes re-run"
              + (f"; {here} made on this platform reproduced, max |re-run - stored| = "
                 f"{r['max_abs_deviation']:.3g}" if here else "")
              + (f"; {oth['episodes']} made on another platform: {oth['within_tolerance']} equal the stored "
                 f"returns, max |re-run - stored| = {oth['max_abs_deviation']:.3g}, {_lean_line(oth)} "
                 f"({' | '.join(oth['differences'])})" if oth["episodes"] else ""))
    return 0


def _lean_line(other):
    """One line on the sign tests of episodes made on another platform (``verify.check_drift``)."""
    from residual_bench.protocol.verify import DRIFT_P

    lean = other["lean"].values()
    above, below = sum(t["above"] for t in lean), sum(t["below"] for t in lean)
    p = min((t["p"] for t in lean), default=1.0)
    return (f"stored paired diff above / below its re-run in {above} / {below} episodes, smallest sign-test "
            f"p {p:.2g} over {len(other['lean'])} group(s) (one under {DRIFT_P:g} / groups fails)")


def _cmd_reproduce(args):
    from residual_bench.protocol import api
    from residual_bench.protocol.board.reproduction import write_reproduction

    path, results = write_reproduction(api.leaderboard_dir(args.out), budget=args.budget, version=args.version,
                                       curves_dir=args.curves, checkpoint=args.checkpoint)
    done = sum(r["ours"] is not None for r in results)
    print(f"wrote {path}: {done} of {len(results)} paper rows measured")
    return 0


def _cmd_curves_eval(args):
    from residual_bench.protocol import curve_evals, curves

    out = args.out or curves.default_out(args.version)
    split = lambda v: v.split(",") if v else None  # noqa: E731
    cps = [int(c) for c in args.checkpoints.split(",")] if args.checkpoints else None
    got = curve_evals.evaluate_more(out, args.suites.split(","), checkpoints=cps, envs=split(args.envs),
                                    representations=split(args.representations), episodes=args.episodes)
    curves.collect(out)
    print(f"evaluated {got['runs']} run checkpoint(s) on more tasks: {got['episodes']} paired episodes added "
          f"under {out}/evals/; per-task tables in {out}/BUDGETS.md")
    return 0


def _cmd_plan(args):
    from residual_bench.protocol import curves, plan

    out = args.out or curves.default_out(args.version)
    envs = args.envs.split(",") if args.envs else None
    try:
        items = plan.board_plan(out, envs=envs, checkpoint=args.checkpoint, seeds=args.seeds, version=args.version)
        queues = plan.plan_commands(items, out=args.out, version=args.version, cores=args.cores)
    except ValueError as exc:
        raise SystemExit(f"plan: {exc}")
    print(f"the board at {items[0]['checkpoint'] if items else args.checkpoint} steps, {args.seeds} seeds per "
          f"row, from {out}:")
    print(plan.format_plan(items, show_all=args.all))
    if any(queues):
        print(f"\nto fill it, one queue per core ({args.cores}; each command resumes where it stopped):")
        for k, q in enumerate(queues):
            if q:
                print(f"# core {k}\n" + "\n".join(q))
    return 0


def _cmd_inspect(args):
    from residual_bench.protocol import curves, inspection

    env, sep, rep = args.run.partition("/")
    if not sep or not env or not rep:
        raise SystemExit(f"inspect: {args.run!r} is not ENV/REPRESENTATION, e.g. ant/oracle")
    out = args.out or curves.default_out(args.version)
    tasks = args.tasks.split(",") if args.tasks else None
    try:
        res = inspection.inspect_run(out, env, rep, args.seed, checkpoint=args.checkpoint, tasks=tasks,
                                     episodes=args.episodes, mixture=args.mixture)
    except ValueError as exc:
        raise SystemExit(f"inspect: {exc}") from None
    print(inspection.format_report(res, f"{env}/{rep} seed {args.seed}"))
    return 0


def _cmd_recipe(args):
    from residual_bench.protocol import curves, recipe

    base = args.base or curves.default_out(args.version)
    probes = args.probes.split(",") if args.probes else None
    path, result = recipe.write_recipe(base, probes, args.out)
    print(f"wrote {path}: {len(result['pairs'])} paired checkpoint(s), {len(result['unpaired'])} probe run(s) "
          f"without a plain twin")
    return 0


def _cmd_board(args):
    from residual_bench.protocol import api

    cps = None if args.curve_checkpoints is None else [int(x) for x in args.curve_checkpoints.split(",")]
    for p in api.board(args.out, curves=args.curves, curve_checkpoints=cps):
        print(p)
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
    t.add_argument("--eval-episodes", type=int, default=5, help="evaluation seeds 1000.. per evaluation")
    t.add_argument("--select", default="mean", choices=["mean", "no-fall"],
                   help="which evaluation is 'best': highest mean, or fewest falls then highest mean")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last.msgpack")
    t.add_argument("--refill", type=int, default=None,
                   help="on --resume without a saved replay: steps to act before updates resume "
                        "(default: the config's min_replay_size, 10000)")
    t.add_argument("--height-cap", type=float, default=None,
                   help="training only: end an episode as a fall once the torso is above this height "
                        "(a margin below the healthy bound, e.g. 0.95 for ant, whose falls are jumps past 1.0)")
    t.set_defaults(func=_cmd_train_expert)
    from residual_bench.protocol.api import BASELINE_DEFAULT
    b = sub.add_parser("baselines", help="train + evaluate the built-in baselines, write entries and the board")
    _common(b)
    b.add_argument("--envs", default="hopper", help="comma-separated envs (default: hopper)")
    b.add_argument("--representations", default=",".join(BASELINE_DEFAULT))
    b.add_argument("--mixtures", default=None, help="training mixtures (default: each baseline's own)")
    b.add_argument("--out", default=None, help="leaderboard folder (default ./leaderboard)")
    b.set_defaults(func=_cmd_baselines)
    for name, fn, helptext in (("evaluate", _cmd_evaluate, "train/evaluate a submission folder"),
                               ("submit", _cmd_submit, "evaluate a submission and write its leaderboard entry")):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("path")
        _common(c)
        c.add_argument("--out", default=None)
        c.add_argument("--tasks", default=None,
                       help="comma-separated eval tasks to run (default: the budget's suites)")
        c.add_argument("--train-steps", type=int, default=None,
                       help="override the budget's training steps (part of the runs' identity)")
        c.set_defaults(func=fn)
    sh = sub.add_parser("ship-expert", help="copy a training run's best policy into agents/experts/ENV")
    sh.add_argument("env", choices=["hopper", "walker2d", "ant"])
    sh.add_argument("--from", dest="run_dir", default=None, help="training run folder (default runs/experts/ENV)")
    sh.set_defaults(func=_cmd_ship_expert)
    rs = sub.add_parser("rescore-expert", help="re-evaluate a training run's best evaluated policies on more "
                        "seeds and make the best its policy (before ship-expert)")
    rs.add_argument("env", choices=["hopper", "walker2d", "ant"])
    rs.add_argument("--from", dest="run_dir", default=None, help="training run folder (default runs/experts/ENV)")
    rs.add_argument("--episodes", type=int, default=20, help="clean seeds 2000.. per candidate")
    rs.add_argument("--top", type=int, default=5, help="candidates rescored (best by their training evaluation)")
    rs.add_argument("--select", default="no-fall", choices=["mean", "no-fall"])
    rs.set_defaults(func=_cmd_rescore_expert)
    sc = sub.add_parser("scale-expert", help="pick an expert's action scale k (actions k*tanh(.)) on the "
                        "rescoring seeds and record it in its manifest (after rescore-expert, before or "
                        "after ship-expert)")
    sc.add_argument("env", choices=["hopper", "walker2d", "ant"])
    sc.add_argument("--from", dest="run_dir", default=None,
                    help="expert folder (default: the shipped agents/experts/ENV)")
    sc.add_argument("--scales", default=None, help="comma-separated scales in (0, 1] (default 0.5,0.55,...,1)")
    sc.add_argument("--episodes", type=int, default=40, help="clean seeds 2000.. per scale")
    sc.add_argument("--select", default="no-fall", choices=["mean", "no-fall"])
    sc.set_defaults(func=_cmd_scale_expert)
    cal = sub.add_parser("calibrate", help="measure the experts on every task and write tasks/<version>/CALIBRATION.md")
    cal.add_argument("--version", default=None, help="task version to calibrate (default: the latest)")
    cal.add_argument("--envs", default="hopper,walker2d,ant")
    cal.add_argument("--episodes", type=int, default=10)
    cal.add_argument("--out", default=None)
    cal.add_argument("--holdout", type=int, default=10,
                     help="also check the fixed-mode bounds on this many further seeds (0: skip)")
    cal.add_argument("--holdout-start", type=int, default=None,
                     help="first held-out seed (default: --episodes; >= --episodes), e.g. 20 to skip "
                          "seeds the tables were tuned on beyond the tuning seeds measured")
    cal.add_argument("--workers", type=int, default=1, help="measure the envs in this many processes")
    cal.add_argument("--set", action="append", metavar="ENV/TASK.KEY=VALUE",
                     help="measure a candidate: the version's tables with this parameter changed (TASK: a mode, "
                          "for its fixed, ramp and switch tasks, or one ramp-/switch- task); repeatable; needs --out")
    cal.add_argument("--tasks", default=None,
                     help="comma-separated task names to measure (clean always), e.g. nonlinear,ramp-nonlinear; "
                          "needs --out")
    cal.set_defaults(func=_cmd_calibrate)
    ce = sub.add_parser("curves-eval", help="evaluate finished curve runs' shipped checkpoint policies on more "
                        "suites (e.g. eval-ramp,eval-switch), without training again")
    ce.add_argument("--suites", required=True, help="comma-separated, e.g. eval-ramp,eval-switch")
    ce.add_argument("--out", default=None, help="the curve folder (default leaderboard/curves/<version>)")
    ce.add_argument("--envs", default=None, help="only these envs (default all)")
    ce.add_argument("--representations", default=None, help="only these (default all)")
    ce.add_argument("--checkpoints", default=None, help="at these checkpoints (default each run's last)")
    ce.add_argument("--episodes", type=int, default=None,
                    help="paired episodes per task (default each run's own, 5); more adds evaluation seeds on "
                         "every task of the suites, e.g. 10 with --suites eval-fixed,eval-ramp,eval-switch")
    ce.add_argument("--version", default=None)
    ce.set_defaults(func=_cmd_curves_eval)
    cv = sub.add_parser("curves", help="learning curves: paired diff vs training steps, evaluated "
                        "during training, for built-in baselines")
    cv.add_argument("--envs", default="hopper")
    cv.add_argument("--representations", default="raw,action_rg,oracle",
                    help="comma-separated built-in baselines, or 'all'")
    cv.add_argument("--seeds", default="0,1,2", help="training seeds")
    cv.add_argument("--checkpoints", default="25000,50000,100000")
    cv.add_argument("--mixture", default=None,
                    help="training mixture of every run (default: each baseline's own, e.g. train-safe-mix "
                         "for history_safe_mix)")
    cv.add_argument("--eval-episodes", type=int, default=5, help="paired episodes per task per checkpoint")
    cv.add_argument("--suites", default="eval-fixed")
    cv.add_argument("--version", default=None)
    cv.add_argument("--workers", type=int, default=1,
                    help="processes: training runs side by side, and with --verify the runs verified in "
                         "parallel (same report for any number)")
    cv.add_argument("--lockstep", type=int, default=1, metavar="S",
                    help="train up to S seeds of one setting side by side in one process, their SAC updates "
                         "in one program per step (results bit-identical to one run at a time; whether it is "
                         "faster depends on the machine: benchmarks/lockstep_training.py)")
    cv.add_argument("--time-limit", type=float, default=None, metavar="MIN",
                    help="begin no training segment that would not end within MIN minutes of now: a run "
                         "stops at the last checkpoint, or training state saved between checkpoints after its "
                         "first, that the time allows, and continues from it on the next call")
    cv.add_argument("--restart-unportable", action="store_true",
                    help="train from zero a run whose committed training state does not rebuild on this "
                         "platform (another CPU or numeric stack); without it such a run is left as it is, "
                         "for a machine where it rebuilds, and listed under not_here")
    cv.add_argument("--hyperparameters", default=None,
                    help='JSON merged over each baseline\'s hyperparameters, e.g. '
                         '\'{"sac": {"critic_layer_norm": true}}\' or \'{"encoder": {"rg2d": "band"}}\'')
    cv.add_argument("--out", default=None, help="default leaderboard/curves/<version>")
    cv.add_argument("--collect-only", action="store_true", help="only gather the runs already there")
    cv.add_argument("--verify", type=int, default=0, metavar="N",
                    help="re-run N paired episodes per checkpoint of every run from its shipped policy")
    cv.set_defaults(func=_cmd_curves)
    vf = sub.add_parser("verify", help="re-run board entries' paired episodes from their shipped policies")
    vf.add_argument("entries", nargs="*",
                    help="entry names (default: every entry), or a learning-curve row of the board as "
                         "ENV/NAME[@STEPS], e.g. hopper/action_rg (its runs at the standard budget's "
                         "100000 steps) or hopper/action_rg@50000")
    vf.add_argument("--out", default=None, help="board folder (default ./leaderboard)")
    vf.add_argument("--all", action="store_true", help="re-run every episode (default: a random sample)")
    vf.add_argument("--sample", type=int, default=3, help="episodes re-run per run (default 3; a curve row: per run, "
                                                                 "checkpoint and later evaluation)")
    vf.add_argument("--seed", type=int, default=0, help="seed of the sample")
    vf.add_argument("--tolerance", type=float, default=0.0,
                    help="allowed |re-run - stored| return (default 0: exact, same platform)")
    vf.add_argument("--submission", default=None, help="a third-party entry's submission folder")
    vf.add_argument("--workers", type=int, default=1,
                    help="a learning-curve row's runs verified in this many processes (same report)")
    vf.set_defaults(func=_cmd_verify)
    ins = sub.add_parser("inspect", help="what a curve run's shipped residual does on paired episodes: returns, "
                         "falls, mean |delta| and saturated actions per task")
    ins.add_argument("run", help="ENV/REPRESENTATION, e.g. ant/oracle")
    ins.add_argument("--seed", type=int, required=True, help="the run's training seed")
    ins.add_argument("--checkpoint", type=int, default=None, help="training step (default the run's last)")
    ins.add_argument("--tasks", default=None,
                     help="comma-separated, e.g. clean,nonlinear or ant/ramp-delay-v2 (default the run's own)")
    ins.add_argument("--episodes", type=int, default=2, help="paired episodes per task (the run's first seeds)")
    ins.add_argument("--mixture", default=None, help="when the seed was trained on several mixtures")
    ins.add_argument("--out", default=None, help="the curve folder (default leaderboard/curves/<version>)")
    ins.add_argument("--version", default=None)
    ins.set_defaults(func=_cmd_inspect)
    pl = sub.add_parser("plan", help="what the learning-curve board still lacks at a checkpoint, its measured "
                        "cost, and the curves / curves-eval commands that fill it")
    pl.add_argument("--envs", default=None, help="comma-separated (default the version's)")
    pl.add_argument("--checkpoint", type=int, default=None,
                    help="training steps (default the standard budget's, the board's first table)")
    pl.add_argument("--seeds", type=int, default=3, help="training seeds per row (default 3, the fewest ranked)")
    pl.add_argument("--all", action="store_true", help="list complete rows too")
    pl.add_argument("--cores", type=int, default=1, help="deal the commands out to this many queues, balanced by "
                    "estimated minutes (default 1)")
    pl.add_argument("--out", default=None, help="the curve folder (default leaderboard/curves/<version>)")
    pl.add_argument("--version", default=None)
    pl.set_defaults(func=_cmd_plan)
    rc = sub.add_parser("recipe", help="recipe probes beside the plain recipe, seed by seed "
                        "(leaderboard/curves/RECIPE.md)")
    rc.add_argument("--base", default=None, help="the plain recipe's curves (default leaderboard/curves/<version>)")
    rc.add_argument("--probes", default=None,
                    help="comma-separated probe curve folders (default: every folder beside --base whose runs "
                         "have hyperparameters)")
    rc.add_argument("--out", default=None, help="default <base>/../RECIPE.md")
    rc.add_argument("--version", default=None)
    rc.set_defaults(func=_cmd_recipe)
    rp = sub.add_parser("reproduce", help="the paper's headline rows beside this benchmark's values "
                        "(leaderboard/REPRODUCTION.md)")
    rp.add_argument("--out", default=None, help="board folder (default ./leaderboard)")
    rp.add_argument("--budget", default=None, help="the budget whose runs count (default: the largest with runs)")
    rp.add_argument("--version", default=None)
    rp.add_argument("--curves", default=None,
                    help="learning curves for rows the board has no runs for (default <out>/curves/<version>)")
    rp.add_argument("--checkpoint", type=int, default=None,
                    help="the curves' training step (default: per row the largest two runs reached)")
    rp.set_defaults(func=_cmd_reproduce)
    bd = sub.add_parser("board", help="render leaderboard/README.md and index.html from the entries")
    bd.add_argument("--out", default=None)
    bd.add_argument("--curves", default=None,
                    help="learning-curve folder shown first, per env (default <out>/curves/<version> if it exists)")
    bd.add_argument("--curve-checkpoints", default=None,
                    help="comma-separated training steps of the curve runs to show (default: the standard "
                         "budget's, 100000, then each larger one where an env ranks at least two entries "
                         "on the tasks of its 100000-step table)")
    bd.set_defaults(func=_cmd_board)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    if args.command == "train-expert" and args.out is None:
        args.out = f"runs/experts/{args.env}"
    return args.func(args)


def run(argv=None):
    """The ``residual-bench`` command: :func:`main`, with a bad input (a
    ``ValueError`` naming the value and what is allowed, a missing file) printed
    as one line and exit status 2 instead of a traceback.
    ``RESIDUAL_BENCH_TRACEBACK=1`` shows the traceback."""
    try:
        return main(argv)
    except (ValueError, FileNotFoundError) as exc:
        if os.environ.get("RESIDUAL_BENCH_TRACEBACK"):
            raise
        print(f"residual-bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(run())
