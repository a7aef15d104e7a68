"""Per-training-step cost of the RG encoders vs raw, walker2d (C=24) and ant (C=32), in one run.

For each env and each variant below, a real ``SACAgent`` is built with the
standard residual config (policy and critics 128x128, batch 256) on the
representation's observation spec (task ``<env>/stress``, a zero expert), with
the encoder ``make_encoder`` gives it (as ``protocol.core.train_residual`` builds it):

  raw                          observation + expert action, MLP only
  action_rg                    + the flat RG features, MLP only
  action_rg2d_full conv (v1)   + the (K, C, C) tensor, v1 CNN (``kind="conv"``)
  action_rg2d_full band        + the (K, C, C) tensor, default band CNN
  action_rg2d_seq bilstm (v1)  + the (S, K, C, C) sequence, v1 BiLSTM (``kind="conv"``)
  action_rg2d_seq bilstm x^T g the same, its embedding's kernel gradient as XLA computes it
                               for a plain ``nn.Dense`` (the v1 BiLSTM before ``wide_input_dot``)
  action_rg2d_seq mix          + the (S, K, C, C) sequence, default per-step embedding + temporal mixing
  ... (full frames)            the same encoder with the replay keeping the sequence's frames in full
                               (the layout before 2026-12-25: batches of full frames, not triangles)
  ... (two reads)              the same encoder, but the policy and the critics each apply their own to
                               every batch (the learner before its shared reads: networks.encode_pair)

Two per-training-step costs of each agent are timed:

* **update** -- the agent's own jitted SAC update as its learner runs it (the
  learner's fused program: critics, actor, temperature, Polyak; replay batches
  in the replay's compact layout, decoded inside the program), on one batch of
  256 drawn from the agent's replay (filled with random observations, RG
  tensors symmetric), chained (``state = update(state, batch)[0]``),
  ``block_until_ready`` at the end;
* **act** -- ``agent.select_action`` on one observation (the policy and its
  encoder at batch 1, as the training loop calls it every env step).

``step = update + act`` is what the encoder adds to one training step. The env
step, the features and the replay sampling are not timed here: the same for
both encoders of a representation, they are measured by
``benchmarks/features_speed.py`` and ``benchmarks/replay_memory.py``.

With ``--floor``, two more rows per env: the tensor read by a parameter-free encoder
(its sum times one weight, one output), the cost of merely reading the input
in the encoder's forward passes, which no encoder of the full tensor gets under.

With ``--end-to-end N``, a second table per env times N steps of the training
loop per round as well (``select_action``, the env step with the
representation's features, replay add, ``agent.update()``: replay sample and
update), the issue's "per training step" -- but that also counts the feature
and replay costs, which are not the encoder's.

The variants of an env are timed in interleaved rounds (each round times every
variant once, in alternating order); "x raw" is the median over rounds of
(variant / raw in the same round), so drifts in machine load hit both alike.
Process CPU time per step is printed too (steadier on a crowded machine).
Absolute numbers depend on the machine and its load; the ratios are what the
benchmark is about. Goals (issue 10, item 1), per training step:
``action_rg`` <= 2x raw, ``action_rg2d_full`` <= 2x raw, ``action_rg2d_seq`` <= 3x raw.

    python benchmarks/encoder_speed.py [--envs walker2d,ant] [--rounds 5] [--updates 20] [--acts 50]
                                       [--floor] [--no-v1] [--end-to-end 50] [--variants LABELS]
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import residual_bench as rb  # noqa: E402
from residual_bench.agents import make_environment_spec  # noqa: E402
from residual_bench.agents.replay import Triangles  # noqa: E402
from residual_bench.agents.sac import SACAgent  # noqa: E402
from residual_bench.agents.sac import acting  # noqa: E402
from residual_bench.features import RepresentationEnv  # noqa: E402
from residual_bench.features.encoders import FLAT_KEYS, RepresentationEncoder, RGBiLSTM, make_encoder  # noqa: E402
from residual_bench.protocol.core import residual_config  # noqa: E402

TENSOR_KEYS = ("rg2d", "rg2d_seq")


class ReadOnlyEncoder(nn.Module):
    """Flat keys concatenated, each tensor block read as ``sum(x) * w`` (one output)."""

    keys: tuple

    @nn.compact
    def __call__(self, obs):
        parts = []
        for k in self.keys:
            x = obs[k].astype(jnp.float32)
            if k in FLAT_KEYS:
                parts.append(x)
            else:
                x = x.entries if isinstance(x, Triangles) else x         # read what the replay hands over
                s = jnp.sum(x.reshape(x.shape[:1] + (-1,)), axis=-1, keepdims=True)
                parts.append(s * self.param(f"{k}_w", nn.initializers.ones, (1, 1)))
        return jnp.concatenate(parts, axis=-1)


def read_only(spec):
    return ReadOnlyEncoder(tuple(spec))


class PlainGradBiLSTMEncoder(nn.Module):
    """The v1 BiLSTM encoder with the plain ``nn.Dense`` embedding it had before its
    kernel gradient became ``g^T x`` (:func:`encoders.wide_input_dot`): the reference."""

    keys: tuple

    @nn.compact
    def __call__(self, obs):
        return jnp.concatenate([RGBiLSTM(name="rg2d_bilstm", embed_dot=jax.lax.dot_general)(obs[k].astype(jnp.float32))
                                if k == "rg2d_seq" else obs[k].astype(jnp.float32) for k in self.keys], axis=-1)


def plain_grad_bilstm(spec):
    return PlainGradBiLSTMEncoder(tuple(make_encoder(spec, kind="conv").keys))


def full_frames(factory):
    """``factory`` with a replay that keeps sequence frames in full (the reference layout)."""
    def make(spec):
        return factory(spec)
    make.full_frames = True
    return make


def _full_frames_layout(observation_spec, float16=False):
    layout = _replay_layout(observation_spec, float16)
    if "symmetric" in layout:
        layout["symmetric"] = tuple(k for k in layout["symmetric"] if k not in layout["sequences"])
    return layout


_replay_layout = acting.replay_layout


class _CriticsOwn(RepresentationEncoder):
    """:class:`RepresentationEncoder` under another class: unequal to the policy's, so the
    learner does not share its reads (``networks.shared_encoder``)."""


def two_reads(factory):
    """``factory``, its encoder applied by the policy and by the critics each on its own
    (the learner before 2026-12-25's shared reads: every network reads every batch)."""
    def make(spec):
        return factory(spec)
    make.critic_encoder = lambda spec: _CriticsOwn(**{f: getattr(factory(spec), f)
                                                     for f in ("keys", "rg2d", "rg2d_seq")})
    return make


# (label, representation, encoder factory, goal in x raw, v1?, floor?)
VARIANTS = (
    ("raw", "raw", make_encoder, None, False, False),
    ("action_rg", "action_rg", make_encoder, 2.0, False, False),
    ("action_rg2d_full conv (v1)", "action_rg2d_full", lambda s: make_encoder(s, kind="conv"), None, True, False),
    ("action_rg2d_full conv (two reads)", "action_rg2d_full", two_reads(lambda s: make_encoder(s, kind="conv")),
     None, True, False),
    ("action_rg2d_full band", "action_rg2d_full", make_encoder, 2.0, False, False),
    ("action_rg2d_full band (two reads)", "action_rg2d_full", two_reads(make_encoder), None, False, False),
    ("action_rg2d_full read floor", "action_rg2d_full", read_only, None, False, True),
    ("action_rg2d_seq bilstm (v1)", "action_rg2d_seq", lambda s: make_encoder(s, kind="conv"), None, True, False),
    ("action_rg2d_seq bilstm x^T g", "action_rg2d_seq", plain_grad_bilstm, None, True, False),
    ("action_rg2d_seq bilstm (two reads)", "action_rg2d_seq", two_reads(lambda s: make_encoder(s, kind="conv")),
     None, True, False),
    ("action_rg2d_seq mix", "action_rg2d_seq", make_encoder, 3.0, False, False),
    ("action_rg2d_seq mix (two reads)", "action_rg2d_seq", two_reads(make_encoder), None, False, False),
    ("action_rg2d_seq mix (full frames)", "action_rg2d_seq", full_frames(make_encoder), None, False, False),
    ("action_rg2d_seq bilstm (full frames)", "action_rg2d_seq", full_frames(lambda s: make_encoder(s, kind="conv")),
     None, True, False),
    ("action_rg2d_seq read floor", "action_rg2d_seq", read_only, None, False, True),
)


def random_obs(spec, rng, lead=()):
    """Observations of ``spec`` (RG tensor blocks symmetric in their last two axes), with
    the environment's structure (an OrderedDict in spec order)."""
    out = collections.OrderedDict()
    for k, s in spec.items():
        x = rng.standard_normal(lead + tuple(s.shape)).astype(np.float32)
        if k in TENSOR_KEYS:
            x = 0.5 * (x + np.swapaxes(x, -1, -2))
        out[k] = x
    return out


def learner_update(learner):
    """``(sample, update)``: the learner's own batch sampler and jitted update
    (``update(state, batch) -> (state, metrics)``), compact replay batches decoded
    inside the update where the learner does that."""
    if hasattr(learner, "_steps"):          # (sample, policy_step, critic_step, fused_step)
        sample, _, _, fused = learner._steps()
        return sample, lambda state, batch: fused(state, batch, None, None)[:2]
    if hasattr(learner, "_step_fn"):
        return learner._step_fn()
    return learner.replay.sample, learner._update


class Case:
    """One agent (representation x encoder) with a batch from its own replay."""

    def __init__(self, env_name, rep_name, encoder_factory, batch_size, seed=0):
        plant = rb.load(f"{env_name}/stress", seed=seed)
        res = rb.load_residual(f"{env_name}/stress", seed=seed,
                               expert=lambda o, m=plant.num_actuators: np.zeros(m))
        env = self.env = RepresentationEnv(res, rep_name)
        spec = make_environment_spec(env)
        self.obs_spec = dict(spec.observations)
        config = residual_config("standard", min_replay_size=batch_size, batch_size=batch_size,
                                 max_replay_size=batch_size + 64)
        if getattr(encoder_factory, "full_frames", False):
            acting.replay_layout = _full_frames_layout
        try:
            critic = getattr(encoder_factory, "critic_encoder", None)
            self.agent = SACAgent(spec, config, seed=seed, encoder=encoder_factory(self.obs_spec),
                                  critic_encoder=critic(self.obs_spec) if critic else None)
        finally:
            acting.replay_layout = _replay_layout
        rng = np.random.default_rng(seed)
        m = spec.actions.shape[0]
        for _ in range(batch_size + 32):
            self.agent.replay.add(random_obs(self.obs_spec, rng), rng.uniform(-1, 1, m),
                                  float(rng.standard_normal()), 1.0, random_obs(self.obs_spec, rng))
        learner = self.agent.learner
        sample, self.update = learner_update(learner)
        self.batch = jax.device_put(sample(batch_size))
        self.one = random_obs(self.obs_spec, rng)
        self.state = learner.state
        self.shapes = {k: tuple(s.shape) for k, s in self.obs_spec.items()}
        jax.block_until_ready(self.update(self.state, self.batch))   # compile
        self.agent.select_action(self.one)

    def time_updates(self, n):
        state, metrics = self.state, None
        t, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            state, metrics = self.update(state, self.batch)
        jax.block_until_ready((state, metrics))
        return (time.perf_counter() - t) / n, (time.process_time() - c) / n

    def time_loop(self, n):
        """``n`` steps of the training loop (act, env step with the features, replay add,
        replay sample + update), resumable across calls."""
        env, agent = self.env, self.agent
        if getattr(self, "_ts", None) is None:
            self._ts = env.reset()
            agent.observe_first(self._ts)
        ts = self._ts
        t, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            if ts.last():
                ts = env.reset()
                agent.observe_first(ts)
            action = agent.select_action(ts.observation)
            ts = env.step(action)
            agent.observe(action, ts)
            agent.update()
        jax.block_until_ready(agent.learner.state)
        self._ts = ts
        return (time.perf_counter() - t) / n, (time.process_time() - c) / n

    def time_acts(self, n):
        act, obs = self.agent.select_action, self.one
        t, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            act(obs)
        return (time.perf_counter() - t) / n, (time.process_time() - c) / n


def _med(xs):
    return statistics.median(xs)


def run_env(env_name, variants, args):
    cases = []
    for label, rep, factory, goal in variants:
        t = time.perf_counter()
        cases.append((label, goal, Case(env_name, rep, factory, args.batch)))
        print(f"  [{env_name}] built and compiled {label:<36s} {time.perf_counter() - t:6.1f} s", flush=True)
    rows = {label: {"upd": [], "act": [], "upd_cpu": [], "act_cpu": [], "loop": [], "loop_cpu": []}
            for label, _, _ in cases}
    if args.end_to_end:
        for _, _, case in cases:
            case.time_loop(5)                                  # compile the acting / feature paths
    for r in range(args.rounds):
        for label, _, case in (cases if r % 2 == 0 else cases[::-1]):
            u, uc = case.time_updates(args.updates)
            a, ac = case.time_acts(args.acts)
            d = rows[label]
            d["upd"].append(u)
            d["upd_cpu"].append(uc)
            d["act"].append(a)
            d["act_cpu"].append(ac)
            if args.end_to_end:
                lw, lc = case.time_loop(args.end_to_end)
                d["loop"].append(lw)
                d["loop_cpu"].append(lc)
    shapes = {k: v for _, _, c in cases for k, v in c.shapes.items()}
    print(f"\n{env_name}: observation {shapes['observation']}, rg2d {shapes.get('rg2d')}, "
          f"rg2d_seq {shapes.get('rg2d_seq')}; batch {args.batch}; {args.rounds} rounds of "
          f"({args.updates} updates + {args.acts} acts) per variant; load average {os.getloadavg()[0]:.1f}")
    hdr = (f"{'variant':<36s} {'update ms':>9s} {'act ms':>7s} {'step ms':>8s} {'x raw':>6s} "
           f"{'update x raw':>12s} {'step CPU ms':>11s} {'CPU x raw':>9s}  goal")
    print(hdr)
    print("-" * len(hdr))
    raw = rows["raw"]
    step_raw = [u + a for u, a in zip(raw["upd"], raw["act"])]
    cpu_raw = [u + a for u, a in zip(raw["upd_cpu"], raw["act_cpu"])]
    results = []
    for label, goal, _ in cases:
        d = rows[label]
        step = [u + a for u, a in zip(d["upd"], d["act"])]
        cpu = [u + a for u, a in zip(d["upd_cpu"], d["act_cpu"])]
        x = _med([s / s0 for s, s0 in zip(step, step_raw)])
        xu = _med([s / s0 for s, s0 in zip(d["upd"], raw["upd"])])
        xc = _med([s / s0 for s, s0 in zip(cpu, cpu_raw)])
        verdict = "" if goal is None else f"<= {goal:g}x: {'met' if x <= goal else 'NOT met'}"
        print(f"{label:<36s} {_med(d['upd']) * 1e3:9.2f} {_med(d['act']) * 1e3:7.3f} {_med(step) * 1e3:8.2f} "
              f"{x:6.2f} {xu:12.2f} {_med(cpu) * 1e3:11.2f} {xc:9.2f}  {verdict}", flush=True)
        results.append((label, x, goal))
    if args.end_to_end:
        print(f"\n{env_name}, end to end ({args.end_to_end} training-loop steps per round: act, env step with "
              f"the features, replay add, replay sample + update)")
        hdr = f"{'variant':<36s} {'ms/step':>8s} {'x raw':>6s} {'CPU ms':>8s} {'CPU x raw':>9s}"
        print(hdr)
        print("-" * len(hdr))
        for label, _, _ in cases:
            d = rows[label]
            x = _med([s / s0 for s, s0 in zip(d["loop"], raw["loop"])])
            xc = _med([s / s0 for s, s0 in zip(d["loop_cpu"], raw["loop_cpu"])])
            print(f"{label:<36s} {_med(d['loop']) * 1e3:8.2f} {x:6.2f} {_med(d['loop_cpu']) * 1e3:8.2f} {xc:9.2f}",
                  flush=True)
    return results


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", default="walker2d,ant")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=20, help="chained updates per timing window")
    ap.add_argument("--acts", type=int, default=50, help="select_action calls per timing window")
    ap.add_argument("--floor", action="store_true", help="also time the parameter-free read-only encoders")
    ap.add_argument("--no-v1", action="store_true", help="skip the v1 encoders (they take minutes to compile)")
    ap.add_argument("--end-to-end", type=int, default=0, metavar="N",
                    help="also time N training-loop steps per round (env, features, replay included)")
    ap.add_argument("--variants", default=None, metavar="LABELS",
                    help="comma-separated labels (or their beginnings) to time; raw, the reference, always")
    args = ap.parse_args()
    variants = [(label, rep, f, goal) for label, rep, f, goal, v1, floor in VARIANTS
                if (args.floor or not floor) and not (args.no_v1 and v1)]
    if args.variants:
        want = [w.strip() for w in args.variants.split(",") if w.strip()]
        unknown = [w for w in want if not any(label.startswith(w) for label, *_ in VARIANTS)]
        if unknown:
            ap.error(f"--variants: no variant label begins with {unknown}; labels: {[v[0] for v in VARIANTS]}")
        variants = [v for v in variants if v[0] == "raw" or any(v[0].startswith(w) for w in want)]
    print(f"python {' '.join(sys.argv)}")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}; ratios are measured in one run on this machine: compare ratios", flush=True)
    allres = []
    for env_name in args.envs.split(","):
        allres += [(env_name.strip(),) + r for r in run_env(env_name.strip(), variants, args)]
    failed = [f"{e} {label}: {x:.2f}x > {g:g}x" for e, label, x, g in allres if g is not None and x > g]
    print("\nall goals met" if not failed else "\ngoals not met: " + "; ".join(failed))


if __name__ == "__main__":
    main()
