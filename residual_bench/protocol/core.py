"""One run of the protocol: train a residual on a mixture, evaluate it paired.

Budgets are named profiles (:data:`BUDGETS`); each fixes the training steps,
the training seeds, the evaluation episodes per task and the evaluation suites.

============  ===========  =====================  ==============  =========================
budget        train steps  training seeds          eval episodes   cost on 2 cores (approx.)
============  ===========  =====================  ==============  =========================
smoke         2 000        0, 1                    2 per task      ~1-3 min per run (CI, main job)
quick         20 000       0, 1, 2                 5 per task      ~15-30 min per run
standard      100 000      0..4                    10 per task     ~2-4 h per run
paper         300 000      0..9                    20 per task     ~8-12 h per run
============  ===========  =====================  ==============  =========================

The standard residual SAC config (:func:`residual_config`): alpha = 0.3,
policy and critics 128x128 (the expert's are 256x256), Acme's SAC defaults
otherwise, the policy's last layer zero-initialised so pi0 + pi_theta ~ pi0 at
the start, no uniform-random warm-up (a random residual is a perturbation of its
own), ``min_replay_size`` 1 000 (500 for smoke).

Evaluation seeds are ``EVAL_SEED_BASE + i`` (disjoint from training seeds); for
each task and eval seed the residual's return is paired with the expert's on
the same seed. The expert's returns are deterministic per (task, seed,
benchmark version, expert sha256): the driver computes them once and the store
caches them (:func:`expert_return`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import subprocess
import sys
import time

import numpy as np

EVAL_SEED_BASE = 10_000


@dataclasses.dataclass(frozen=True)
class Budget:
    name: str
    train_steps: int
    train_seeds: tuple
    eval_episodes: int
    suites: tuple = ("eval-fixed", "eval-ramp", "eval-switch")
    min_replay_size: int = 1000

    @property
    def eval_seeds(self):
        return tuple(EVAL_SEED_BASE + i for i in range(self.eval_episodes))


BUDGETS = {
    "smoke": Budget("smoke", 2_000, (0, 1), 2, min_replay_size=500),
    "quick": Budget("quick", 20_000, (0, 1, 2), 5),
    "standard": Budget("standard", 100_000, tuple(range(5)), 10),
    "paper": Budget("paper", 300_000, tuple(range(10)), 20),
}


def get_budget(name):
    if name not in BUDGETS:
        raise ValueError(f"unknown budget {name!r}; allowed: {list(BUDGETS)}")
    return BUDGETS[name]


def residual_config(budget, **overrides):
    from residual_bench.agents.sac import SACConfig

    b = get_budget(budget) if isinstance(budget, str) else budget
    kw = dict(hidden_sizes=(128, 128), zero_init_last=True, random_warmup=False,
              min_replay_size=b.min_replay_size, max_replay_size=max(b.train_steps, 1000))
    kw.update(overrides)
    return SACConfig(**kw)


def eval_tasks(env, budget, version="v1"):
    from residual_bench import suite

    b = get_budget(budget) if isinstance(budget, str) else budget
    out = []
    for s in b.suites:
        out += [t for t in suite(f"{version}/{s}") if t.startswith(env + "/")]
    return out


def code_version():
    """The git commit of the checkout when there is one, else the package version."""
    import residual_bench

    here = os.path.dirname(os.path.abspath(residual_bench.__file__))
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
        if out.returncode == 0:
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return f"residual-bench {residual_bench.__version__}"


# ----------------------------------------------------------------------------
# episodes
# ----------------------------------------------------------------------------

def run_episode(env, actor):
    """Undiscounted return of one episode of an Acme-style actor."""
    ts = env.reset()
    actor.observe_first(ts)
    ret = 0.0
    while not ts.last():
        a = actor.select_action(ts.observation)
        ts = env.step(a)
        actor.observe(a, ts)
        ret += float(ts.reward)
    return ret


class PassiveActor:
    """Acme ``Actor`` base for evaluation-only actors: observes and learns nothing."""

    def select_action(self, observation):
        raise NotImplementedError

    def observe_first(self, timestep):
        pass

    def observe(self, action, next_timestep):
        pass

    def update(self, wait=False):
        pass


class _ZeroResidual(PassiveActor):
    """delta == 0: the expert alone."""

    def __init__(self, m):
        self._a = np.zeros(m)

    def select_action(self, observation):
        return self._a


def expert_return(task, eval_seed, expert=None):
    """R(pi0) on (task, seed): the residual env with delta == 0."""
    from residual_bench import load_residual

    env = load_residual(task, seed=int(eval_seed), expert=expert)
    return run_episode(env, _ZeroResidual(env.m))


def expert_sha256(env):
    from residual_bench import experts

    return experts.load(env).manifest["sha256"]


def expert_returns_worker(spec):
    """Worker computing the expert's returns for a list of (task, seed)."""
    return [{"task": t, "eval_seed": int(s), "return_expert": expert_return(t, s)}
            for t, s in spec["items"]]


# ----------------------------------------------------------------------------
# representation / agent factories from specs
# ----------------------------------------------------------------------------

def _import_entry_point(entry_point, folder=None):
    module, _, attr = entry_point.partition(":")
    if folder and folder not in sys.path:
        sys.path.insert(0, folder)
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def make_rep_env(residual_env, spec):
    from residual_bench.features import EnvInfo, RepresentationEnv
    from residual_bench.features.representations import validate_representation

    factory = _import_entry_point(spec["entry_point"], spec.get("submission_dir"))
    kwargs = dict((spec.get("hyperparameters") or {}).get("representation", {}))
    rep = validate_representation(factory(EnvInfo.from_env(residual_env), **kwargs), spec["representation"])
    return RepresentationEnv(residual_env, rep)


def _sha(tree):
    import flax.serialization

    return hashlib.sha256(flax.serialization.to_bytes(tree)).hexdigest()


def train_residual(spec, log=None):
    """Train the residual of a representation run spec. Returns (agent, info)."""
    from residual_bench import load_residual
    from residual_bench.agents import EnvironmentLoop, make_environment_spec
    from residual_bench.agents.sac import SACAgent
    from residual_bench.features.encoders import make_encoder

    budget = get_budget(spec["budget"])
    steps = int(spec.get("train_steps") or budget.train_steps)
    hp = dict((spec.get("hyperparameters") or {}).get("sac", {}))
    config = residual_config(budget, **{k: tuple(v) if isinstance(v, list) else v for k, v in hp.items()})
    alpha = (spec.get("hyperparameters") or {}).get("alpha")
    train_env = make_rep_env(load_residual(f"{spec['env']}/{spec['mixture']}", seed=int(spec["seed"]),
                                           alpha=alpha), spec)
    env_spec = make_environment_spec(train_env)
    encoder = make_encoder(env_spec.observations)
    agent = SACAgent(env_spec, config, seed=int(spec["seed"]), encoder=encoder)
    t0 = time.time()
    results = EnvironmentLoop(train_env, agent, logger=log).run(num_steps=steps)
    info = {"train_steps": sum(r["episode_length"] for r in results), "train_episodes": len(results),
            "train_wall_s": time.time() - t0,
            "train_return_last": float(np.mean([r["episode_return"] for r in results[-5:]]))}
    return agent, info


def execute_run(spec):
    """Worker: one training run (or agent evaluation) -> paired episodes.

    ``spec`` is a run spec (see ``protocol.submission.run_specs``) plus
    ``expert_returns``: ``{"<task>|<seed>": R(pi0)}`` precomputed by the driver.
    """
    from residual_bench import load_residual
    from residual_bench.agents import make_environment_spec

    t0 = time.time()
    expert_rets = spec.get("expert_returns") or {}
    checksums = {}
    if spec["kind"] == "representation":
        agent, info = train_residual(spec)
        actor = agent.eval_actor()
        checksums["policy"] = _sha(agent.learner.get_variables(["policy"])[0])

        def make_env(task, seed):
            return make_rep_env(load_residual(task, seed=int(seed), alpha=(spec.get("hyperparameters") or {}).get("alpha")), spec)

        def get_actor(env):
            return actor
    elif spec["kind"] == "agent":
        factory = _import_entry_point(spec["entry_point"], spec.get("submission_dir"))
        info = {}

        def make_env(task, seed):
            return load_residual(task, seed=int(seed))

        def get_actor(env):
            return factory(make_environment_spec(env), seed=int(spec["seed"]))
    else:
        raise ValueError(f"unknown run kind {spec['kind']!r}; allowed: 'representation', 'agent'")
    episodes = []
    for task in spec["eval_tasks"]:
        for seed in spec["eval_seeds"]:
            env = make_env(task, seed)
            r_res = run_episode(env, get_actor(env))
            key = f"{task}|{int(seed)}"
            r_exp = expert_rets[key] if key in expert_rets else expert_return(task, seed)
            episodes.append({"task": task, "eval_seed": int(seed), "return_residual": r_res,
                             "return_expert": float(r_exp)})
    info["wall_s"] = round(time.time() - t0, 1)
    checksums["run_info"] = json.dumps(info, sort_keys=True)  # training steps, episodes, wall time
    return {"episodes": episodes, "checksums": checksums, "code_version": code_version()}
