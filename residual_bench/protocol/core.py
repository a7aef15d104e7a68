"""One run of the protocol: train a residual on a mixture, evaluate it paired.

The protocol's constants are data: ``tasks/v<N>/protocol.toml``, read through
:func:`residual_bench.benchmark.protocol`.  A *budget* is a named profile of
one benchmark version (:func:`get_budget`); it fixes the training steps, the
training seeds, the evaluation episodes per task and the evaluation suites.
For v1:

============  ===========  =====================  ==============  =========================
budget        train steps  training seeds          eval episodes   cost on 2 cores (approx.)
============  ===========  =====================  ==============  =========================
smoke         2 000        0, 1                    2 per task      ~1-3 min per run (CI, main job)
quick         20 000       0, 1, 2                 5 per task      ~15-30 min per run
standard      100 000      0..4                    10 per task     ~2-4 h per run
paper         300 000      0..9                    20 per task     ~8-12 h per run
============  ===========  =====================  ==============  =========================

The standard residual SAC config (:func:`residual_config`) is the version's
``[residual_sac]`` table over SACConfig's defaults (v1: policy and critics
128x128, the policy's last layer zero-initialised so pi0 + pi_theta ~ pi0 at
the start, no uniform-random warm-up), ``min_replay_size`` from the budget and
``max_replay_size = max(train_steps, max_replay_floor)``; alpha is the
version's ``alpha`` (v1: 0.3) unless the submission's hyperparameters set it.

Evaluation seeds are ``eval_seed_base + i`` (disjoint from training seeds); for
each task and eval seed the residual's return is paired with the expert's on
the same seed. The expert's returns are deterministic per (task, seed,
benchmark version, expert sha256): the driver computes them once and the store
caches them (:func:`expert_return`).

:func:`run_identity` computes a run's identity: every input that changes its
result (listed in ``store.IDENTITY_FIELDS``), hashed into its run id.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import time

import numpy as np

from residual_bench.benchmark import Budget, protocol  # noqa: F401  (Budget re-exported)
from residual_bench.agents.loop import PassiveActor, evaluate_episode  # noqa: F401  (PassiveActor re-exported)
from residual_bench.protocol import platform

__all__ = [
    "Budget", "get_budget", "residual_config", "resolved_alpha", "resolved_encoders", "eval_tasks",
    "code_version", "run_episode", "PassiveActor", "ZeroResidual", "residual_env",
    "expert_return", "expert_sha256", "folder_sha256", "run_identity",
    "make_representation", "flat_rg_kernel_of", "make_rep_env", "entry_point", "policy_bytes", "training_setup", "train_residual",
    "paired_episodes", "evaluate_paired",
    "execute_run",
]


def get_budget(name, version=None):
    """The :class:`Budget` ``name`` of benchmark ``version`` (default: the
    latest); a Budget is returned as is.  ValueError names the allowed ones."""
    return protocol(version).budget(name)


def residual_config(budget, *, version=None, **overrides):
    """The standard residual SACConfig of ``version`` at ``budget`` (a name or
    a :class:`Budget`), with ``overrides`` (SACConfig fields) applied last."""
    from residual_bench.agents.sac import SACConfig

    P = protocol(version)
    b = P.budget(budget)
    kw = dict(P.residual_sac)
    kw.update(min_replay_size=b.min_replay_size,
              max_replay_size=max(b.train_steps, P.max_replay_floor))
    kw.update(overrides)
    fields = {f.name for f in dataclasses.fields(SACConfig)}
    unknown = sorted(set(kw) - fields)
    if unknown:
        raise ValueError(f"unknown SAC hyperparameter(s) {unknown}; allowed: {sorted(fields)}")
    return SACConfig(**kw)


def resolved_alpha(hyperparameters, version=None) -> float:
    """The residual scale alpha of a run: ``hyperparameters["alpha"]`` if set,
    else the version's standard alpha."""
    alpha = (hyperparameters or {}).get("alpha")
    return float(protocol(version).alpha if alpha is None else alpha)


def resolved_encoders(hyperparameters, version=None) -> dict:
    """The tensor-block encoders of a run: the version's (``protocol(version).encoders``)
    with ``hyperparameters["encoder"]`` (e.g. ``{"rg2d": "band"}``) over them."""
    from residual_bench.benchmark import DEFAULT_ENCODERS

    asked = (hyperparameters or {}).get("encoder") or {}
    if not isinstance(asked, dict):
        raise ValueError(f"hyperparameters.encoder must be a table, got {asked!r}")
    unknown = sorted(set(asked) - set(DEFAULT_ENCODERS))
    if unknown:
        raise ValueError(f"hyperparameters.encoder: unknown block(s) {unknown}; allowed: {sorted(DEFAULT_ENCODERS)}")
    return {**protocol(version).encoders, **asked}


def eval_tasks(env, budget, version=None):
    """Canonical ids of ``env``'s tasks in the budget's evaluation suites."""
    from residual_bench.registry import suite

    P = protocol(version)
    b = P.budget(budget)
    out = []
    for s in b.suites:
        out += [t for t in suite(f"{P.version}/{s}") if t.startswith(env + "/")]
    return out


def today():
    """Today's date (UTC), ISO: the date a result is recorded with."""
    import datetime

    return datetime.datetime.now(datetime.timezone.utc).date().isoformat()


def code_version():
    """The git commit of the checkout when there is one, else the package version."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
        if out.returncode == 0:
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"residual-bench {version('residual-bench')}"
    except PackageNotFoundError:
        return "residual-bench (unknown version)"


# ----------------------------------------------------------------------------
# episodes
# ----------------------------------------------------------------------------

def run_episode(env, actor):
    """Undiscounted return of one episode of an Acme-style actor (no learning)."""
    return evaluate_episode(env, actor)["episode_return"]


class ZeroResidual(PassiveActor):
    """delta == 0: the expert alone (``m`` actuators)."""

    def __init__(self, m):
        self._a = np.zeros(m)

    def select_action(self, observation):
        return self._a


def residual_env(task, seed, expert=None, alpha=None):
    """The residual env of a (canonical) task id or a resolved ``TaskSpec`` (e.g. one
    with parameter overrides), built from the defining modules (registry, envs, residual)."""
    from residual_bench.envs import build_plant
    from residual_bench.registry import TaskSpec, resolve
    from residual_bench.residual import ResidualEnv

    spec = task if isinstance(task, TaskSpec) else resolve(task)
    return ResidualEnv(build_plant(spec, int(seed)), expert=expert, alpha=alpha)


def expert_return(task, eval_seed, expert=None):
    """R(pi0) on (task, seed): the residual env with delta == 0."""
    env = residual_env(task, int(eval_seed), expert=expert)
    return run_episode(env, ZeroResidual(env.m))


def expert_sha256(env):
    """The identity of ``env``'s shipped expert (part of a run's identity and of
    every cached expert return), from its manifest: the policy's sha256, or with
    an action scale other than 1 the sha256 of both (``experts.identity_sha256``);
    ``experts.load`` verifies the policy file against the manifest before any run
    uses the expert."""
    from residual_bench.experts import expert_dir, identity_sha256

    with open(expert_dir(env) / "manifest.json", encoding="utf-8") as f:
        return identity_sha256(json.load(f))


# ----------------------------------------------------------------------------
# run identity
# ----------------------------------------------------------------------------

def _skipped(rel_parts):
    return any(p.startswith(".") or p == "__pycache__" for p in rel_parts) \
        or rel_parts[-1].endswith((".pyc", ".pyo"))


def folder_sha256(folder) -> str:
    """sha256 hex over a submission folder's files: for each file, sorted by
    relative POSIX path, the path and the contents (each length-prefixed).
    ``__pycache__/``, ``*.pyc``/``*.pyo`` and dot files/folders are skipped."""
    from pathlib import Path

    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"submission folder {str(folder)!r} is not a directory")
    h = hashlib.sha256()
    files = []
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if p.is_file() and not _skipped(rel.parts):
            files.append((rel.as_posix(), p))
    for rel, p in sorted(files):
        data = p.read_bytes()
        name = rel.encode("utf-8")
        h.update(len(name).to_bytes(8, "big") + name + len(data).to_bytes(8, "big") + data)
    return h.hexdigest()


def _jsonable(x):
    return json.loads(json.dumps(x, sort_keys=True, allow_nan=False))


def _sac_overrides(hp):
    return {k: tuple(v) if isinstance(v, list) else v for k, v in dict(hp.get("sac") or {}).items()}


#: SACConfig fields added after runs were first identified (the residual-recipe
#: options), with their defaults: left out of ``residual_sac`` while at the
#: default, so a run made before they existed -- necessarily at the default --
#: keeps its id, and any run that sets one is told apart.
_LATER_SAC_FIELDS = {"critic_layer_norm": False, "delta_l2": 0.0, "critic_warmup_updates": 0}


def run_identity(spec) -> dict:
    """Every input of a run spec that changes its result (``store.IDENTITY_FIELDS``).

    ``spec`` is a run spec of ``submission.run_specs`` (``kind``, ``env``,
    ``budget``, ``benchmark_version``, ``entry_point``, ``hyperparameters``,
    ``submission_dir``, ``submission_version``, ``eval_tasks``,
    ``eval_seeds``, optional ``train_steps``).  The readable fields (entry,
    env, mixture, representation, seed, budget, benchmark_version) are not
    repeated here.
    """
    from residual_bench.registry import tables_fingerprint

    from .aggregate import canonical_task

    version = spec["benchmark_version"]
    hp = dict(spec.get("hyperparameters") or {})
    b = get_budget(spec["budget"], version)
    folder = spec.get("submission_dir")
    ident = {
        "kind": spec["kind"],
        "entry_point": spec["entry_point"],
        "submission_version": spec.get("submission_version"),
        "submission_sha256": None if folder is None else folder_sha256(folder),
        "hyperparameters": _jsonable(hp),
        "alpha": resolved_alpha(hp, version),
        "expert_sha256": expert_sha256(spec["env"]),
        "tables_fingerprint": tables_fingerprint(version),
        "eval_tasks": sorted({canonical_task(t, version) for t in spec["eval_tasks"]}),
        "eval_seeds": sorted({int(s) for s in spec["eval_seeds"]}),
    }
    if spec["kind"] == "representation":
        steps = int(spec.get("train_steps") or b.train_steps)
        config = residual_config(b, version=version, **_sac_overrides(hp))
        sac = dataclasses.asdict(config)
        for k, default in _LATER_SAC_FIELDS.items():
            if sac[k] == default:
                del sac[k]
        ident.update(train_steps=steps, residual_sac=_jsonable(sac),
                     encoder=_jsonable(resolved_encoders(hp, version)),
                     representation_kwargs=_jsonable(dict(hp.get("representation") or {})))
    else:  # agents train their own way: no residual SAC here
        ident.update(train_steps=None, residual_sac=None, encoder=None, representation_kwargs=None)
    return ident


# ----------------------------------------------------------------------------
# representation / agent factories from specs
# ----------------------------------------------------------------------------

def make_representation(factory, residual, kwargs, name):
    """``factory(EnvInfo, **kwargs)`` on a residual env, validated."""
    from residual_bench.features import EnvInfo, validate_representation

    return validate_representation(factory(EnvInfo.from_env(residual), **dict(kwargs or {})), name)


def entry_point(spec):
    """The spec's resolved entry point (through the isolated loader)."""
    from .submission import load_entry_point

    return load_entry_point(spec["entry_point"], spec.get("submission_dir"))


def flat_rg_kernel_of(spec):
    """The flat RG kernel a run spec's results are made (and re-run) with: its
    ``flat_rg_kernel``, or for a spec recorded without one
    ``features.blocks.UNRECORDED_FLAT_RG_KERNEL``."""
    from residual_bench.features.blocks import UNRECORDED_FLAT_RG_KERNEL

    return spec.get("flat_rg_kernel", UNRECORDED_FLAT_RG_KERNEL)


def make_rep_env(residual, spec, factory=None):
    """The residual env seen through the spec's representation (``factory``:
    the resolved entry point; resolved from the spec when None), its flat RG
    features computed with the spec's kernel (:func:`flat_rg_kernel_of`)."""
    from residual_bench.features import RepresentationEnv, flat_rg_kernel

    factory = entry_point(spec) if factory is None else factory
    kwargs = (spec.get("hyperparameters") or {}).get("representation", {})
    with flat_rg_kernel(flat_rg_kernel_of(spec)):
        return RepresentationEnv(residual, make_representation(factory, residual, kwargs,
                                                               spec["representation"]))


def _privileged_used(rep_env) -> bool:
    """Whether ``RepresentationEnv`` handed privileged info to the representation."""
    return bool(rep_env.privileged_used)


def policy_bytes(agent):
    """The trained residual policy's parameters as flax msgpack bytes."""
    import flax.serialization

    return flax.serialization.to_bytes(agent.learner.get_variables(["policy"])[0])


def _checkpoint_steps(checkpoints, steps, what="checkpoints"):
    cps = [int(c) for c in checkpoints]
    bad = [c for c in checkpoints if isinstance(c, bool) or int(c) != c or c < 1 or c > steps]
    if bad or cps != sorted(set(cps)):
        raise ValueError(f"{what} {list(checkpoints)} must be increasing positive ints "
                         f"no larger than the run's {steps} training steps")
    return cps


#: the format of :func:`train_residual`'s training states
TRAINING_STATE_FORMAT = 1


def training_lineage(spec) -> dict:
    """What a run's training up to any step depends on: its readable fields and
    identity without ``train_steps`` (the replay's capacity comes from the
    budget, not from ``train_steps``). Runs of one lineage take the same steps
    until the shorter one stops, so a state of one continues another
    (:func:`train_residual` ``resume``)."""
    from .store import RUN_ID_FIELDS

    ident = dict(spec["identity"] if "identity" in spec else run_identity(spec))
    ident.pop("train_steps", None)
    readable = {k: spec[k] for k in RUN_ID_FIELDS if k in spec}
    return _jsonable({**readable, "identity": ident})


def training_setup(spec, factory=None):
    """``(train_env, agent)`` of a representation run spec, untrained: its
    training mixture's residual env under its representation, and the residual
    SAC agent of its budget, settings and seed (what :func:`train_residual`
    trains; ``benchmarks/`` time the same)."""
    from residual_bench.agents import make_environment_spec
    from residual_bench.agents.sac import SACAgent
    from residual_bench.features.encoders import make_encoder

    version = spec["benchmark_version"]
    hp = spec.get("hyperparameters") or {}
    config = residual_config(get_budget(spec["budget"], version), version=version, **_sac_overrides(hp))
    task = f"{spec['env']}/{spec['mixture']}-{version}"
    train_env = make_rep_env(residual_env(task, int(spec["seed"]), alpha=resolved_alpha(hp, version)),
                             spec, factory)
    env_spec = make_environment_spec(train_env)
    encoder = make_encoder(env_spec.observations, **resolved_encoders(hp, version))
    return train_env, SACAgent(env_spec, config, seed=int(spec["seed"]), encoder=encoder)


def train_residual(spec, log=None, factory=None, checkpoints=(), on_checkpoint=None, on_state=None,
                   resume=None, pauses=()):
    """Train the residual of a representation run spec.

    ``checkpoints`` (increasing step counts up to the run's training steps) and
    ``on_checkpoint(agent, steps, train_env)``: training pauses at the first
    episode boundary at or after each checkpoint -- where a run of that many
    steps would stop -- and calls ``on_checkpoint`` with the steps done so far
    (evaluation at a checkpoint reads the agent, never changes its training).

    Training states (to continue a run in another process): ``on_state(state)``
    is called after each checkpoint's ``on_checkpoint`` with a picklable dict:
    ``steps``, ``episodes``, the agent's state (``SACAgent.save_state``), the
    env's generators, the checkpoints evaluated so far and the run's
    :func:`training_lineage`; also at each of ``pauses`` (step counts, none of
    them a checkpoint), where training pauses the same way without an evaluation
    -- a state there lets a stopped run lose fewer steps. ``resume=state``
    continues from it bit for bit --
    an interrupted run, or one extended to more steps or checkpoints:
    ``state["lineage"]`` must be this spec's and the checkpoints must begin with
    the state's ``checkpoints_done`` (those get no ``on_checkpoint`` again; a new
    one the state's steps already passed is evaluated right there, where an
    unbroken run pauses for it too).

    Returns ``(agent, info, train_env)``; ``info`` holds the training steps,
    episodes, wall time and last returns (from the start of the run, resumed
    or not)."""
    from residual_bench.agents import EnvironmentLoop, lockstep

    budget = get_budget(spec["budget"], spec["benchmark_version"])
    steps = int(spec.get("train_steps") or budget.train_steps)
    cps = _checkpoint_steps(checkpoints, steps)
    stops = _checkpoint_steps(pauses, steps, "pauses")
    if set(stops) & set(cps):
        raise ValueError(f"pauses {sorted(set(stops) & set(cps))} are also checkpoints; a pause is a step "
                         f"count between checkpoints")
    if stops and not callable(on_state):
        raise ValueError("pauses given without an on_state callable (a pause only saves a training state)")
    if cps and not callable(on_checkpoint):
        raise ValueError("checkpoints given without an on_checkpoint callable")
    if on_state is not None and not callable(on_state):
        raise ValueError(f"on_state must be callable, got {on_state!r}")
    lineage = training_lineage(spec) if (on_state is not None or resume is not None) else None
    if resume is not None:
        if not isinstance(resume, dict) or resume.get("format") != TRAINING_STATE_FORMAT:
            raise ValueError(f"resume: not a training state of format {TRAINING_STATE_FORMAT}")
        if resume["lineage"] != lineage:
            raise ValueError("resume: the state is of another training lineage than this spec "
                             f"(state: {json.dumps(resume['lineage'], sort_keys=True)[:300]}...)")
    train_env, agent = training_setup(spec, factory)
    t0 = time.time()
    loop = EnvironmentLoop(train_env, agent, logger=log)
    results, wall0, done = [], 0.0, []
    if resume is not None:
        done = [int(c) for c in resume["checkpoints_done"]]
        if cps[:len(done)] != done:
            raise ValueError(f"resume: the state was taken after checkpoints {done}; this run's checkpoints "
                             f"{cps} must begin with them")
        agent.load_state(resume["agent"])
        train_env.set_rng_state(resume["env"])
        loop.resume_at(resume["steps"], resume["episodes"])
        results, wall0 = list(resume["results"]), float(resume["train_wall_s"])
        train_env.carry_privileged_used(resume.get("privileged_used", False))
    for target in sorted(set(cps) | set(stops) | {steps}):
        if target in done or (target in stops and target <= loop.steps):
            continue                        # evaluated, or passed, before the state was taken
        if target > loop.steps:             # run(num_steps) stops at the first episode boundary >= target
            results += loop.run(num_steps=target - loop.steps)
        if target in cps:                   # (a target already passed pauses here, as it would have)
            with lockstep.away():           # no updates here: seeds in lockstep do not wait for this one
                on_checkpoint(agent, loop.steps, train_env)
            done.append(target)
        if target in cps or target in stops:
            if on_state is not None:
                with lockstep.away():
                    on_state({"format": TRAINING_STATE_FORMAT, "lineage": lineage, "steps": loop.steps,
                              "episodes": loop.episodes, "checkpoints_done": list(done), "results": list(results),
                              "agent": agent.save_state(), "env": train_env.rng_state(),
                              "privileged_used": train_env.privileged_used,
                              "train_wall_s": wall0 + time.time() - t0})
    info = {"train_steps": sum(r["episode_length"] for r in results), "train_episodes": len(results),
            "train_wall_s": wall0 + time.time() - t0,
            "train_return_last": float(np.mean([r["episode_return"] for r in results[-5:]]))}
    return agent, info, train_env


def paired_episodes(tasks, seeds, make_env, get_actor, expert_returns=None):
    """One paired episode per task x seed: the return of ``get_actor(env)`` on
    ``make_env(task, seed)`` beside R(pi0) on the same task and seed (from
    ``expert_returns`` ``{"<task>|<seed>": R}`` when there, else computed)."""
    expert_returns = expert_returns or {}
    episodes = []
    for task in tasks:
        for seed in seeds:
            env = make_env(task, seed)
            r_res = run_episode(env, get_actor(env))
            key = f"{task}|{int(seed)}"
            r_exp = expert_returns[key] if key in expert_returns else expert_return(task, seed)
            episodes.append({"task": task, "eval_seed": int(seed), "return_residual": r_res,
                             "return_expert": float(r_exp)})
    return episodes


def evaluate_paired(spec, actor, tasks, seeds, factory=None, expert_returns=None):
    """Paired episodes of a trained residual ``actor`` of a representation run
    spec on ``tasks`` x ``seeds`` (see :func:`paired_episodes`).  Returns
    ``(episodes, rep_envs)``: the representation envs built, for
    ``privileged_used``."""
    factory = entry_point(spec) if factory is None else factory
    alpha = resolved_alpha(spec.get("hyperparameters") or {}, spec["benchmark_version"])
    rep_envs = []

    def make_env(task, seed):
        env = make_rep_env(residual_env(task, seed, alpha=alpha), spec, factory)
        rep_envs.append(env)
        return env

    return paired_episodes(tasks, seeds, make_env, lambda env: actor, expert_returns), rep_envs


#: a run whose spec names a ``state_dir`` saves its training state this often (steps)
STATE_EVERY = 25_000


def _train_with_states(spec, factory):
    """:func:`train_residual`, saving the training state every :data:`STATE_EVERY`
    steps to ``spec["state_dir"]/<run id>.pkl`` when the spec names a state dir
    (not part of the identity: resuming changes nothing, bit for bit), and
    continuing from that file when it holds a state of this run's lineage. The
    file is removed once the run has trained."""
    import pickle

    from residual_bench.agents import checkpoint

    state_dir = spec.get("state_dir")
    if not state_dir:
        return train_residual(spec, factory=factory)
    from .store import RUN_ID_FIELDS, run_id_for

    rid = run_id_for(*(spec[k] for k in RUN_ID_FIELDS), spec.get("identity") or run_identity(spec))
    path = os.path.join(state_dir, f"{rid}.pkl")
    resume = None
    if os.path.exists(path):
        try:
            with open(path, "rb") as f:
                saved = pickle.load(f)
            resume = saved if saved.get("lineage") == training_lineage(spec) else None
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError, KeyError):
            resume = None                  # unreadable or stale: train from zero

    def on_state(state):
        try:
            checkpoint.atomic_pickle(path, state)
        except OSError:
            pass                           # a state that cannot be written only costs a restart

    steps = int(spec.get("train_steps") or get_budget(spec["budget"], spec["benchmark_version"]).train_steps)
    out = train_residual(spec, factory=factory, checkpoints=list(range(STATE_EVERY, steps, STATE_EVERY)),
                         on_checkpoint=lambda *a: None, on_state=on_state, resume=resume)
    if os.path.exists(path):
        os.unlink(path)
    return out


def execute_run(spec):
    """Worker: one training run (or agent evaluation) -> paired episodes.

    ``spec`` is a run spec (see ``protocol.submission.run_specs``) plus
    ``expert_returns``: ``{"<task>|<seed>": R(pi0)}`` precomputed by the driver.
    The entry point is resolved once, through the validated, isolated loader
    (``submission.load_entry_point``).  The result reports
    ``privileged_used``: whether privileged information was handed to the
    representation (during training or evaluation).
    """
    from residual_bench.agents import make_environment_spec

    t0 = time.time()
    expert_rets = spec.get("expert_returns") or {}
    hp = spec.get("hyperparameters") or {}
    alpha = resolved_alpha(hp, spec["benchmark_version"])
    factory = entry_point(spec)
    checksums = {}
    rep_envs = []
    policy = None
    if spec["kind"] == "representation":
        agent, info, train_env = _train_with_states(spec, factory)
        policy = policy_bytes(agent)
        checksums["policy"] = hashlib.sha256(policy).hexdigest()
        episodes, rep_envs = evaluate_paired(spec, agent.eval_actor(), spec["eval_tasks"], spec["eval_seeds"],
                                             factory, expert_rets)
        rep_envs.append(train_env)
    elif spec["kind"] == "agent":
        info = {}
        episodes = paired_episodes(spec["eval_tasks"], spec["eval_seeds"],
                                   lambda task, seed: residual_env(task, seed, alpha=alpha),
                                   lambda env: factory(make_environment_spec(env), seed=int(spec["seed"])),
                                   expert_rets)
    else:
        raise ValueError(f"unknown run kind {spec['kind']!r}; allowed: 'representation', 'agent'")
    info["wall_s"] = round(time.time() - t0, 1)
    info["platform"] = platform.signature()     # verify re-runs exactly only on it
    checksums["run_info"] = json.dumps(info, sort_keys=True)  # training steps, episodes, wall time, platform
    out = {"episodes": episodes, "checksums": checksums, "code_version": code_version(),
           "privileged_used": any(_privileged_used(e) for e in rep_envs)}
    if policy is not None:
        out["policy"] = policy      # kept in the store with the run: verifiable without retraining
    return out
