"""SAC speed on hopper: end-to-end env-steps/s vs the pure jitted update, in one run.

Prints, with 256x256 networks and batch 256 (SACConfig defaults):

* **end to end** -- env-steps/s of the full training path after warm-up past
  ``min_replay_size``: ``select_action`` (policy, sampled), ``env.step``,
  ``observe`` (replay add), ``update`` (replay sample + one jitted update);
* **pure update** -- updates/s of the same jitted update on a pre-sampled batch
  of the same shapes already on the device, chained, ``block_until_ready`` at
  the end;
* their **ratio** (goal >= 0.85: the per-step Python, replay and transfer cost
  is then at most ~15 % of one update);
* the shipped-expert-style callable: ``residual_bench.experts.Expert.__call__``
  (numpy in, jitted deterministic policy, numpy out) on freshly initialised
  256x256 parameters, microseconds per call (goal < 100 us).

The two rates are measured in adjacent windows, ``--repeats`` pairs in ABBA
order; the ratio reported is the median of the paired window ratios (and the
ratio of the medians), so drift in machine load hits both alike. Process CPU
time per step / per update is printed too: on a crowded machine it is the
steadier measure of the work each path does. Absolute numbers depend on
the machine and its load; the ratio is what the benchmark is about.

    python benchmarks/sac_speed.py [--steps 150] [--repeats 9] [--min-replay 1000] [--cpu-sync-dispatch]

``--cpu-sync-dispatch`` sets ``jax_cpu_enable_async_dispatch=False`` before
JAX starts (a process-wide setting, so it is a flag, not an interleaved
variant): on CPU, a jitted program containing a dot is otherwise handed to a
worker thread, which costs tens of microseconds per call -- most of a batch-1
policy call.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import residual_bench as rb  # noqa: E402
from residual_bench.agents import make_environment_spec  # noqa: E402
from residual_bench.agents.sac import SACAgent, SACConfig  # noqa: E402
from residual_bench.agents.sac.networks import SACNetworks  # noqa: E402


class _Stepper:
    """The EnvironmentLoop's inner step, kept resumable across timing windows."""

    def __init__(self, env, agent):
        self.env, self.agent = env, agent
        self.ts = env.reset()
        agent.observe_first(self.ts)

    def run(self, n):
        env, agent = self.env, self.agent
        ts = self.ts
        for _ in range(n):
            if ts.last():
                ts = env.reset()
                agent.observe_first(ts)
            action = agent.select_action(ts.observation)
            ts = env.step(action)
            agent.observe(action, ts)
            agent.update()
        self.ts = ts


def end_to_end_rate(stepper, n):
    """(env-steps per wall second, process CPU seconds per step)."""
    t, c = time.perf_counter(), time.process_time()
    stepper.run(n)
    jax.block_until_ready(stepper.agent.learner.state)
    return n / (time.perf_counter() - t), (time.process_time() - c) / n


def pure_update_rate(learner, batch, n):
    """(updates per wall second, process CPU seconds per update)."""
    update, state = learner._update, learner.state
    jax.block_until_ready(state)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n):
        state, _ = update(state, batch)
    jax.block_until_ready(state)
    return n / (time.perf_counter() - t), (time.process_time() - c) / n


def expert_call_time(n, repeats):
    from residual_bench.experts import Expert

    config = SACConfig()
    obs_dim = rb.load("hopper/clean").observation_spec()["observation"].shape[0]
    params = SACNetworks(3, config).policy.init(
        jax.random.PRNGKey(0), {"observation": jnp.zeros((1, obs_dim), jnp.float32)})
    expert = Expert("hopper", params, config)
    obs = np.random.default_rng(0).normal(size=(n, obs_dim))
    for o in obs[:50]:
        expert(o)
    times, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for o in obs:
            expert(o)
        times.append((time.perf_counter() - t) / n)
        cpu.append((time.process_time() - c) / n)
    return statistics.median(times), statistics.median(cpu)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cpu-sync-dispatch", action="store_true",
                    help="jax_cpu_enable_async_dispatch=False (process-wide; set before JAX starts)")
    ap.add_argument("--steps", type=int, default=150, help="env steps (and updates) per timing window")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--min-replay", type=int, default=1000)
    ap.add_argument("--expert-calls", type=int, default=2000)
    args = ap.parse_args()
    if args.cpu_sync_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)

    env = rb.load("hopper/clean", seed=0)
    config = SACConfig(min_replay_size=args.min_replay)  # 256x256, batch 256
    agent = SACAgent(make_environment_spec(env), config, seed=0)
    stepper = _Stepper(env, agent)
    t0 = time.perf_counter()
    stepper.run(args.min_replay)  # random warm-up, fills replay; no updates yet
    stepper.run(20)  # compiles the update and the policy
    jax.block_until_ready(agent.learner.state)
    batch = jax.device_put(agent.replay.sample(config.batch_size))  # pre-sampled, same shapes, on device
    pure_update_rate(agent.learner, batch, 3)  # warm
    print(f"warm-up {time.perf_counter() - t0:.1f}s; jax {jax.__version__} on {jax.devices()[0].platform}; "
          f"hidden {config.hidden_sizes}, batch {config.batch_size}; "
          f"cpu async dispatch {jax.config.values['jax_cpu_enable_async_dispatch']}")

    e2e, pure, e2e_cpu, pure_cpu = [], [], [], []
    for i in range(args.repeats):  # interleaved in ABBA order, so load drift hits both alike
        order = ("e2e", "pure") if i % 2 == 0 else ("pure", "e2e")
        for what in order:
            if what == "e2e":
                rate, cpu = end_to_end_rate(stepper, args.steps)
                e2e.append(rate)
                e2e_cpu.append(cpu)
            else:
                rate, cpu = pure_update_rate(agent.learner, batch, args.steps)
                pure.append(rate)
                pure_cpu.append(cpu)
    ratios = [a / b for a, b in zip(e2e, pure)]
    e, p = statistics.median(e2e), statistics.median(pure)
    print(f"end to end      {e:8.1f} env-steps/s  (median of {args.repeats} x {args.steps} steps; "
          f"all: {', '.join(f'{x:.0f}' for x in e2e)})")
    print(f"pure update     {p:8.1f} updates/s    (all: {', '.join(f'{x:.0f}' for x in pure)})")
    print(f"ratio           {statistics.median(ratios):8.3f}  (goal >= 0.85; median of paired windows "
          f"{', '.join(f'{r:.2f}' for r in ratios)}; ratio of medians {e / p:.3f})")
    ec, pc = statistics.median(e2e_cpu), statistics.median(pure_cpu)
    print(f"process CPU     {ec * 1e3:8.2f} ms/env-step vs {pc * 1e3:.2f} ms/update "
          f"(CPU-time ratio {pc / ec:.3f}; less sensitive to other processes' load)")
    print(f"overhead        {(1 / e - 1 / p) * 1e6:8.0f} us/step beyond the update (wall)")

    wall, cpu = expert_call_time(args.expert_calls, args.repeats)
    print(f"Expert.__call__ {wall * 1e6:8.1f} us/call wall, {cpu * 1e6:.1f} us process CPU "
          f"(median of {args.repeats} x {args.expert_calls}; goal < 100 us)")
    if os.cpu_count() and os.getloadavg()[0] > os.cpu_count():
        print(f"note: load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs: absolute numbers "
              "are depressed and noisy; compare the ratio")

if __name__ == "__main__":
    main()
