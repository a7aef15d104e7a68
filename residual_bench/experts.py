"""Frozen experts: training (SAC on the clean plant) and loading the shipped ones.

Shipped experts live in the package's ``agents/experts/<env>/``:
``policy.msgpack`` (flax msgpack of the policy parameters), its
``policy.msgpack.sha256`` and ``manifest.json`` (env, training steps, seed,
config, sha256, clean return). ``load(env)`` verifies the sha256 before it
deserialises anything.

Retrain one with::

    residual-bench train-expert hopper --steps 300000 --seed 0 --out runs/experts/hopper
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import pickle
import time

import dm_env
import jax
import jax.numpy as jnp
import numpy as np

from residual_bench._resources import data_dir
from residual_bench.agents import checkpoint
from residual_bench.agents.sac import SACConfig
from residual_bench.agents.sac.networks import SACNetworks

ENVS = ("hopper", "walker2d", "ant")
#: Experts are trained and measured on the clean plant. It is the same in every
#: benchmark version; the id is pinned to v1 so that shipping a new task
#: version never changes an expert's training or its measured clean return.
CLEAN_TASK = "clean-v1"


def _clean_plant(env, seed=0):
    from residual_bench.envs import build_plant
    from residual_bench.registry import resolve

    return build_plant(resolve(f"{env}/{CLEAN_TASK}"), int(seed))


def _dims(env):
    p = _clean_plant(env)
    return p.observation_spec()["observation"].shape[0], p.num_actuators


#: The qpos entry holding each env's torso height (what its healthy rule bounds).
HEIGHT_QPOS = {"hopper": 1, "walker2d": 1, "ant": 2}


class _HeightCap:
    """The clean plant for training, ending an episode (discount 0, like a fall) once
    the torso rises above ``cap``: a margin below the healthy rule's upper bound
    (ant: z <= 1.0), so that the learned gait keeps away from it. Only the
    training plant has it; every evaluation, selection and check uses the clean
    plant itself."""

    def __init__(self, plant, env, cap):
        self._plant, self._index, self._cap = plant, HEIGHT_QPOS[env], float(cap)

    def reset(self):
        return self._plant.reset()

    def step(self, action):
        ts = self._plant.step(action)
        if not ts.last() and self._plant.physics.data.qpos[self._index] > self._cap:
            return ts._replace(step_type=dm_env.StepType.LAST, discount=0.0)
        return ts

    def __getattr__(self, name):     # specs, physics, ... are the plant's
        return getattr(self._plant, name)


class Expert:
    """A frozen deterministic policy: numpy observation in, numpy action out.

    ``backend="numpy"`` (default) evaluates the policy MLP with float32 numpy
    matmuls on the same weights; ``backend="jax"`` calls the jitted flax
    policy. Both compute ``tanh(loc(o))`` and agree to float32 rounding (a test
    checks it); numpy is the default because a batch-1 jitted call on CPU pays
    JAX's dispatch (~100+ us here) while the numpy path takes ~20 us.
    """

    def __init__(self, env, params, config, manifest=None, backend="numpy"):
        if backend not in ("numpy", "jax"):
            raise ValueError(f"unknown expert backend {backend!r}; allowed: 'numpy', 'jax'")
        self.env = env
        self.config = config
        self.manifest = manifest or {}
        self.backend = backend
        #: a = action_scale * tanh(loc(o)); the manifest's ``action_scale`` (default 1)
        self.action_scale = action_scale(self.manifest)
        obs_dim, act_dim = _dims(env)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        policy = SACNetworks(act_dim, config).policy

        def act(p, o):
            loc, _ = policy.apply(p, {"observation": o[None].astype(jnp.float32)})
            return jnp.tanh(loc[0])

        self._params = params
        self._act = jax.jit(act)
        p = params["params"]
        mlp = p["MLP_0"]
        self._layers = [(np.asarray(mlp[f"Dense_{i}"]["kernel"], np.float32),
                         np.asarray(mlp[f"Dense_{i}"]["bias"], np.float32)) for i in range(len(mlp))]
        self._head = (np.asarray(p["Dense_0"]["kernel"], np.float32), np.asarray(p["Dense_0"]["bias"], np.float32))
        if backend == "jax":
            self._act(params, np.zeros(obs_dim, np.float32)).block_until_ready()

    def act_numpy(self, o):
        h = o.astype(np.float32)
        for w, b in self._layers:
            h = h @ w
            h += b
            np.maximum(h, 0.0, out=h)
        w, b = self._head
        a = np.tanh(h @ w + b).astype(np.float64)
        return a if self.action_scale == 1.0 else a * self.action_scale

    def act_jax(self, o):
        a = np.asarray(self._act(self._params, o.astype(np.float32)), dtype=np.float64)
        return a if self.action_scale == 1.0 else a * self.action_scale

    def __call__(self, observation):
        o = np.asarray(observation)
        if o.shape != (self.obs_dim,):
            raise ValueError(f"{self.env} expert: observation has shape {o.shape}, expected ({self.obs_dim},)")
        return self.act_numpy(o) if self.backend == "numpy" else self.act_jax(o)

    @property
    def params(self):
        return self._params


def _valid_scale(k, what="action_scale"):
    if isinstance(k, bool) or not isinstance(k, (int, float)) or not 0.0 < float(k) <= 1.0:
        raise ValueError(f"{what} must be a number in (0, 1], got {k!r}")
    return float(k)


def action_scale(manifest):
    """The expert's action scale k from its manifest (a = k tanh(loc(o)); 1 when absent)."""
    return _valid_scale(manifest.get("action_scale", 1.0), "manifest action_scale")


def identity_sha256(manifest):
    """The expert's identity in every stored result and run key: the policy file's sha256,
    or -- with an action scale other than 1, since the same weights scaled act otherwise --
    the sha256 of both."""
    k = action_scale(manifest)
    if k == 1.0:
        return manifest["sha256"]
    key = json.dumps({"policy_sha256": manifest["sha256"], "action_scale": k}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()


def expert_dir(env):
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; allowed: {list(ENVS)}")
    return data_dir("agents") / "experts" / env


def _config_from(d):
    d = dict(d)
    for k in ("hidden_sizes", "critic_hidden_sizes"):
        if d.get(k) is not None:
            d[k] = tuple(d[k])
    return SACConfig(**d)


def _write_manifest(directory, manifest):
    """``directory/manifest.json``, written atomically (temporary file, then rename)."""
    checkpoint.atomic_write(os.path.join(str(directory), "manifest.json"), json.dumps(manifest, indent=2).encode())


def load_from(directory, env=None):
    """Load an expert from a folder holding manifest.json + policy.msgpack(.sha256)."""
    directory = str(directory)
    man_path = os.path.join(directory, "manifest.json")
    if not os.path.exists(man_path):
        raise FileNotFoundError(f"no expert manifest at {man_path}")
    with open(man_path) as f:
        manifest = json.load(f)
    env = env or manifest["env"]
    config = _config_from(manifest["config"])
    path = os.path.join(directory, "policy.msgpack")
    checkpoint.verify(path)  # the .sha256 beside the file; restore checks the manifest's digest
    obs_dim, act_dim = _dims(env)
    template = SACNetworks(act_dim, config).policy.init(
        jax.random.PRNGKey(0), {"observation": jnp.zeros((1, obs_dim), jnp.float32)})
    params = checkpoint.restore(path, template, manifest["sha256"])
    return Expert(env, params, config, manifest)


_CACHE = {}


def load(env):
    """The shipped expert for ``env`` (hopper, walker2d, ant), sha256-verified."""
    if env not in _CACHE:
        _CACHE[env] = load_from(expert_dir(env), env)
    return _CACHE[env]


def rollouts(env, policy, seeds=range(10), task=CLEAN_TASK):
    """Undiscounted returns and episode lengths of ``policy`` (obs -> action) on seeds."""
    from residual_bench.agents.loop import PolicyActor, evaluate_episode
    from residual_bench.envs import build_plant
    from residual_bench.registry import resolve

    actor = PolicyActor(policy)
    results = [evaluate_episode(build_plant(resolve(f"{env}/{task}"), int(s)), actor) for s in seeds]
    return (np.asarray([r["episode_return"] for r in results]),
            np.asarray([r["episode_length"] for r in results]))


def evaluate_policy(env, policy, seeds=range(10), task=CLEAN_TASK):
    """Undiscounted returns of ``policy`` (obs vector -> action) on seeds."""
    return rollouts(env, policy, seeds, task)[0]


SELECTION_RULES = ("mean", "no-fall")


def selection_score(returns, lengths, rule, horizon=1000):
    """Comparable score of one evaluation: higher is better.

    ``mean``: the mean return. ``no-fall``: fewer terminated (fallen) episodes
    first, then the mean return, so a policy that never falls beats a faster
    one that sometimes does.
    """
    return _score(int(np.sum(np.asarray(lengths) < horizon)), float(np.mean(returns)), rule)


def _score(falls, mean_return, rule):
    """:func:`selection_score` from an evaluation's fall count and mean return."""
    if rule == "mean":
        return (mean_return,)
    if rule == "no-fall":
        return (-falls, mean_return)
    raise ValueError(f"unknown selection rule {rule!r}; allowed: {list(SELECTION_RULES)}")


def train(env, steps=300_000, seed=0, out="runs/experts", config=None, eval_every=25_000,
          eval_episodes=5, log=print, resume=False, select="mean", refill=None, height_cap=None):
    """Train an expert with SAC on ``<env>/clean``; checkpoint the best as it goes.

    Writes into ``out``: ``log.csv`` (episode returns), ``evals.csv``,
    ``policy.msgpack`` + sha256 + ``manifest.json`` for the best evaluation so
    far (deterministic actions, ``eval_episodes`` seeds 1000..), and
    ``last.msgpack`` (full learner state, written at every evaluation).

    ``resume=True`` continues a run in ``out`` from its ``last.msgpack``: the
    learner state (parameters, optimiser states, temperature) is restored, and
    so is the replay buffer from ``replay.pkl`` (a local pickle written next to
    ``last.msgpack`` at each evaluation; never shipped or committed) when it was
    written at the same step. Without it the replay refills by acting with the
    restored (stochastic) policy for ``refill`` steps (default
    ``config.min_replay_size``) before updates resume: a refill of 10k steps
    collapsed walker2d from 3475 to 457 within 10k steps, so pass a larger one
    (e.g. 100k). Step counts and logs continue where they were, and the best
    evaluation so far is kept unless beaten.

    ``select`` is the rule that decides "best" (see ``selection_score``).
    When resuming under another rule or evaluation seeds than the stored best
    was selected with, the stored best is re-evaluated under the current ones
    first, so the comparison is like with like.

    ``height_cap`` (training only) ends a training episode as a fall once the
    torso is higher than that (see ``_HeightCap``): ant's falls are jumps past the
    healthy bound z = 1.0, so a cap of 0.95 teaches it a margin. Evaluations use
    the clean plant. The manifest records the cap.
    """
    from residual_bench.agents import EnvironmentLoop, make_environment_spec
    from residual_bench.agents.sac import SACAgent

    import dataclasses

    if select not in SELECTION_RULES:
        raise ValueError(f"unknown selection rule {select!r}; allowed: {list(SELECTION_RULES)}")
    if refill is not None and (isinstance(refill, bool) or not isinstance(refill, int) or refill < 1):
        raise ValueError(f"refill must be a positive int (steps), got {refill!r}")
    if height_cap is not None and (isinstance(height_cap, bool) or not isinstance(height_cap, (int, float))
                                   or not height_cap > 0):
        raise ValueError(f"height_cap must be a positive number (torso height), got {height_cap!r}")
    config = config or SACConfig()
    os.makedirs(out, exist_ok=True)
    eval_seeds = range(1000, 1000 + eval_episodes)
    best = {"return": -np.inf, "score": (-np.inf,) * 2}
    offset = 0
    if resume:
        # last.msgpack is written at each evaluation, so the run resumes at the
        # last evaluated step; episodes logged after it are dropped, their
        # experience having been lost with the unsaved replay.
        with open(os.path.join(out, "evals.csv")) as f:
            evals = list(csv.DictReader(f))
        offset = int(evals[-1]["steps"]) if evals else 0
        log_path = os.path.join(out, "log.csv")
        with open(log_path) as f:
            reader = csv.DictReader(f)
            kept = [r for r in reader if int(r["steps"]) <= offset]
            fields = reader.fieldnames
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=fields)
        w.writeheader()
        w.writerows(kept)
        checkpoint.atomic_write(log_path, buf.getvalue().encode())
        man_path = os.path.join(out, "manifest.json")
        if os.path.exists(man_path):
            with open(man_path) as f:
                man = json.load(f)
            best.update({"return": man["selection_return"], "steps": man["training_steps"]})
            if (man.get("selection_rule", "mean") == select
                    and man.get("selection_seeds") == [eval_seeds[0], eval_seeds[-1]]
                    and "selection_score" in man):
                best["score"] = tuple(man["selection_score"])
            else:
                prev = load_from(out, env)
                rets, lens = rollouts(env, prev, eval_seeds)
                best.update({"return": float(rets.mean()), "score": selection_score(rets, lens, select)})
                man.update({"selection_return": best["return"], "selection_rule": select,
                            "selection_seeds": [eval_seeds[0], eval_seeds[-1]],
                            "selection_score": list(best["score"])})
                checkpoint.atomic_write(man_path, json.dumps(man, indent=2).encode())
                log(f"[{env}] stored best re-evaluated under select={select}: {best['score']}")
        config = dataclasses.replace(config, random_warmup=False)
        saved_replay = _load_replay(out, offset)
        if saved_replay is None and refill is not None:
            config = dataclasses.replace(config, min_replay_size=refill)
    plant = _clean_plant(env, seed)
    agent = SACAgent(make_environment_spec(plant), config, seed=seed)
    if height_cap is not None:
        plant = _HeightCap(plant, env, height_cap)
        log(f"[{env}] training episodes end once the torso is above {float(height_cap)}")
    if resume:
        agent.learner.restore(checkpoint.restore(os.path.join(out, "last.msgpack"), agent.learner.state))
        agent.actor.update()
        if saved_replay is not None:
            # the learner samples from this same object: fill it in place
            agent.replay.__dict__.update(saved_replay.__dict__)
            how = f"replay restored ({len(agent.replay)} transitions)"
        else:
            how = f"replay refills for {config.min_replay_size} steps"
        log(f"[{env}] resumed at step {offset} (best so far {best['return']:.1f}); {how}")
    t0 = time.time()
    next_eval = [offset + eval_every]
    mode = "a" if resume else "w"
    log_f = open(os.path.join(out, "log.csv"), mode, newline="")
    log_w = csv.writer(log_f)
    evals_f = open(os.path.join(out, "evals.csv"), mode, newline="")
    evals_w = csv.writer(evals_f)
    if not resume:
        log_w.writerow(["steps", "episode", "return", "length", "wall_s"])
        evals_w.writerow(["steps", "mean_return", "sd_return", "wall_s"])

    def on_episode(r):
        r = dict(r, steps=r["steps"] + offset)
        log_w.writerow([r["steps"], r["episodes"], f"{r['episode_return']:.2f}", r["episode_length"],
                        f"{time.time() - t0:.1f}"])
        log_f.flush()
        if r["steps"] >= next_eval[0]:
            next_eval[0] += eval_every
            actor = agent.eval_actor()
            rets, lens = rollouts(env, lambda o: actor.select_action({"observation": o}), eval_seeds)
            score = selection_score(rets, lens, select)
            evals_w.writerow([r["steps"], f"{rets.mean():.2f}", f"{rets.std(ddof=1):.2f}",
                              f"{time.time() - t0:.1f}"])
            evals_f.flush()
            log(f"[{env}] steps={r['steps']} eval={rets.mean():.1f}±{rets.std(ddof=1):.1f} "
                f"falls={int(np.sum(lens < 1000))}/{len(lens)} "
                f"alpha={float(agent.learner.metrics.get('alpha', np.nan)):.3f} wall={time.time() - t0:.0f}s")
            if score > best["score"]:
                best.update({"return": float(rets.mean()), "steps": r["steps"], "score": score})
                params = agent.learner.get_variables(["policy"])[0]
                digest = checkpoint.save(os.path.join(out, "policy.msgpack"), params)
                manifest = {"env": env, "training_steps": r["steps"], "seed": seed,
                            "config": config.to_dict(), "sha256": digest,
                            "selection_return": float(rets.mean()),
                            "selection_seeds": [eval_seeds[0], eval_seeds[-1]],
                            "selection_rule": select, "selection_score": list(score),
                            "algorithm": "SAC (residual_bench.agents.sac)"}
                if height_cap is not None:
                    manifest["training_height_cap"] = float(height_cap)
                _write_manifest(out, manifest)
            checkpoint.save(os.path.join(out, "last.msgpack"), agent.learner.state)
            _save_replay(out, r["steps"], agent.replay)
            _save_candidate(out, r["steps"], agent.learner.get_variables(["policy"])[0], rets, lens)

    loop = EnvironmentLoop(plant, agent, logger=on_episode)
    loop.run(num_steps=steps)
    log_f.close()
    evals_f.close()
    return best


REPLAY_FILE = "replay.pkl"
CANDIDATES = "candidates"      # every evaluated policy of a run (local: rescore picks among them)
#: rescoring seeds: disjoint from the selection seeds (1000..) and the clean check (0..19)
RESCORE_SEED_BASE = 2000


def _save_candidate(out, steps, params, rets, lens):
    """The policy evaluated at ``steps`` and its evaluation, under ``out/candidates/``."""
    d = os.path.join(out, CANDIDATES)
    os.makedirs(d, exist_ok=True)
    checkpoint.save(os.path.join(d, f"{int(steps)}.msgpack"), params)
    path = os.path.join(d, "candidates.csv")
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["steps", "mean_return", "sd_return", "falls", "episodes"])
        w.writerow([int(steps), f"{rets.mean():.2f}", f"{rets.std(ddof=1):.2f}", int(np.sum(lens < 1000)),
                    len(lens)])


def rescore(env, run_dir, episodes=20, top=5, rule="no-fall", log=print):
    """Re-evaluate a run's best candidates on more seeds and make the best its policy.

    The ``top`` candidates by their training evaluation (``rule``, see
    ``selection_score``) are rolled out on ``episodes`` further clean seeds
    (``RESCORE_SEED_BASE``.., disjoint from the selection seeds and from the
    clean seeds 0..19 the bars are checked on); the best by ``rule`` on those
    becomes ``policy.msgpack`` + ``manifest.json`` in ``run_dir`` (the manifest
    records the rescoring seeds and every candidate's score). Ten selection
    seeds were too few: walker2d's best by them (4084 +- 70, 0/10 falls) fell
    on 9 of 20 clean seeds. Returns the chosen manifest."""
    if rule not in SELECTION_RULES:
        raise ValueError(f"unknown selection rule {rule!r}; allowed: {list(SELECTION_RULES)}")
    for name, v in (("episodes", episodes), ("top", top)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    d = os.path.join(run_dir, CANDIDATES)
    path = os.path.join(d, "candidates.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no candidates in {d} (train-expert keeps one per evaluation)")
    with open(path) as f:
        rows = {int(r["steps"]): r for r in csv.DictReader(f)}      # the last line per step wins
    ranked = sorted((r for st, r in rows.items() if os.path.exists(os.path.join(d, f"{st}.msgpack"))),
                    key=lambda r: _score(int(r["falls"]), float(r["mean_return"]), rule), reverse=True)[:top]
    with open(os.path.join(run_dir, "manifest.json")) as f:
        manifest = json.load(f)
    config = _config_from(manifest["config"])
    obs_dim, act_dim = _dims(env)
    template = SACNetworks(act_dim, config).policy.init(
        jax.random.PRNGKey(0), {"observation": jnp.zeros((1, obs_dim), jnp.float32)})
    seeds = range(RESCORE_SEED_BASE, RESCORE_SEED_BASE + episodes)
    scored = []
    for r in ranked:
        steps = int(r["steps"])
        cand = os.path.join(d, f"{steps}.msgpack")
        params = checkpoint.restore(cand, template)
        rets, lens = rollouts(env, Expert(env, params, config, manifest), seeds)
        scored.append((selection_score(rets, lens, rule), steps, rets, lens, params))
        log(f"[{env}] candidate {steps}: {rets.mean():.1f} ± {rets.std(ddof=1):.1f}, "
            f"falls {int(np.sum(lens < 1000))}/{len(lens)} on seeds {seeds[0]}..{seeds[-1]}")
    best_score, steps, rets, lens, params = max(scored, key=lambda x: x[0])
    digest = checkpoint.save(os.path.join(run_dir, "policy.msgpack"), params)
    manifest.update({"training_steps": steps, "sha256": digest, "selection_return": float(rets.mean()),
                     "selection_seeds": [seeds[0], seeds[-1]], "selection_rule": rule,
                     "selection_score": list(best_score),
                     "rescored": [{"steps": st, "mean_return": float(x.mean()), "falls": int(np.sum(ln < 1000))}
                                  for _, st, x, ln, _ in scored]})
    _write_manifest(run_dir, manifest)
    return manifest


#: the action scales ``choose_action_scale`` tries by default: 0.5, 0.55, ..., 1.0
ACTION_SCALES = tuple(round(0.5 + 0.05 * i, 2) for i in range(11))


def choose_action_scale(env, directory, scales=ACTION_SCALES, episodes=40, rule="no-fall", log=print):
    """Pick the expert's action scale k (its actions are k * tanh(loc(o))) on the
    rescoring seeds and record it in ``directory``'s manifest (a training run's
    folder, or a shipped expert's).

    SAC's policy drives its motors near saturation; on ant some clean episodes
    end in a jump past the healthy height (z > 1), and the same weights with a
    smaller k walk without jumping. Each k in ``scales`` is rolled out on
    ``episodes`` clean seeds ``RESCORE_SEED_BASE``.. (disjoint from the selection
    seeds and from the clean check 0..19); the best by ``rule`` (see
    ``selection_score``) becomes the manifest's ``action_scale``, with every
    tried scale's mean and falls in ``action_scale_selection``. The scale is part
    of the expert's identity (``identity_sha256``), so results of the scaled and
    the unscaled expert never mix. A shipped manifest's clean returns are
    re-measured with the new scale. Returns the manifest."""
    if rule not in SELECTION_RULES:
        raise ValueError(f"unknown selection rule {rule!r}; allowed: {list(SELECTION_RULES)}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    scales = [_valid_scale(k, "every action scale") for k in scales]
    if not scales:
        raise ValueError("scales must name at least one action scale in (0, 1]")
    src = load_from(directory, env)
    seeds = range(RESCORE_SEED_BASE, RESCORE_SEED_BASE + episodes)
    tried = []
    for k in scales:
        expert = Expert(env, src.params, src.config, dict(src.manifest, action_scale=k))
        rets, lens = rollouts(env, expert, seeds)
        falls = int(np.sum(lens < 1000))
        tried.append({"action_scale": k, "mean_return": float(rets.mean()), "falls": falls,
                      "score": list(selection_score(rets, lens, rule))})
        sd = f" ± {rets.std(ddof=1):.1f}" if len(rets) > 1 else ""
        log(f"[{env}] action scale {k:g}: {rets.mean():.1f}{sd}, "
            f"falls {falls}/{len(lens)} on seeds {seeds[0]}..{seeds[-1]}")
    best = max(tried, key=lambda t: tuple(t["score"]))
    manifest = dict(src.manifest)
    manifest.update({"action_scale": best["action_scale"],
                     "action_scale_selection": {"seeds": [seeds[0], seeds[-1]], "rule": rule, "tried": tried}})
    if "clean_returns" in manifest:      # a shipped expert: its clean check is of the scaled policy
        manifest.update(_clean_check(env, Expert(env, src.params, src.config, manifest),
                                     _clean_seeds(manifest)))
    _write_manifest(directory, manifest)
    _CACHE.pop(env, None)
    return manifest


def _save_replay(out, steps, replay):
    """The replay at ``steps``, next to last.msgpack (atomic; a local file, not shipped)."""
    checkpoint.atomic_pickle(os.path.join(out, REPLAY_FILE), {"steps": int(steps), "replay": replay})


def _load_replay(out, steps):
    """The saved replay if it was written at ``steps`` (the resumed step), else None."""
    path = os.path.join(out, REPLAY_FILE)
    if not os.path.exists(path):
        return None
    with open(path, "rb") as f:
        saved = pickle.load(f)
    return saved["replay"] if saved.get("steps") == int(steps) else None


def plot_curve(run_dir, out_png, env):
    """Learning curve (training episode returns, evaluation means) as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    steps, rets = [], []
    with open(os.path.join(run_dir, "log.csv")) as f:
        for row in csv.DictReader(f):
            steps.append(int(row["steps"]))
            rets.append(float(row["return"]))
    ev_s, ev_m, ev_sd = [], [], []
    with open(os.path.join(run_dir, "evals.csv")) as f:
        for row in csv.DictReader(f):
            ev_s.append(int(row["steps"]))
            ev_m.append(float(row["mean_return"]))
            ev_sd.append(float(row["sd_return"]))
    fig = Figure(figsize=(7, 4), dpi=100)
    ax = fig.add_subplot(111)
    ax.plot(steps, rets, ".", ms=2, alpha=0.4, label="training episodes")
    ax.errorbar(ev_s, ev_m, yerr=ev_sd, fmt="o-", ms=4, label="evaluation (deterministic, 5 seeds)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("undiscounted return")
    ax.set_title(f"{env} expert: SAC on {env}/clean")
    ax.legend(loc="upper left")
    fig.tight_layout()
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    checkpoint.atomic_write(out_png, buf.getvalue())


def _clean_check(env, expert, seeds):
    """The manifest's clean check: per-seed clean returns on ``seeds`` and the
    platform they were measured on (``protocol.platform``: episodes reproduce
    exactly only there)."""
    from residual_bench.protocol import platform

    rets = evaluate_policy(env, expert, seeds=seeds)
    return {"clean_return_mean": float(rets.mean()),
            "clean_return_sd": float(rets.std(ddof=1)) if len(rets) > 1 else 0.0,
            "clean_return_seeds": [int(seeds[0]), int(seeds[-1])], "clean_returns": [float(r) for r in rets],
            "clean_check_platform": platform.signature()}


def _clean_seeds(manifest):
    """The seeds of a manifest's clean check."""
    first, last = manifest["clean_return_seeds"]
    return range(first, last + 1)


def remeasure_clean(env, directory=None):
    """Re-measure a shipped expert's clean check (same seeds) on this platform and
    rewrite its manifest; the policy and its identity do not change. Returns the
    manifest."""
    directory = str(directory or expert_dir(env))
    src = load_from(directory, env)
    man = dict(src.manifest)
    man.update(_clean_check(env, src, _clean_seeds(man)))
    _write_manifest(directory, man)
    _CACHE.pop(env, None)
    return man


def ship(env, run_dir, episodes=10):
    """Copy a training run's best policy into the package with a full manifest.

    Measures the clean return (seeds 0..episodes-1, deterministic) and writes
    ``manifest.json``, the policy and its sha256, ``curve.png`` and
    ``evals.csv`` (the training log's evaluation summary).
    """
    src = load_from(run_dir, env)
    check = _clean_check(env, src, range(episodes))
    dst = expert_dir(env)
    os.makedirs(dst, exist_ok=True)
    for name in ("policy.msgpack", "policy.msgpack.sha256", "evals.csv"):
        with open(os.path.join(run_dir, name), "rb") as f:
            checkpoint.atomic_write(os.path.join(dst, name), f.read())
    manifest = dict(src.manifest)
    manifest.update(check)
    _write_manifest(dst, manifest)
    plot_curve(run_dir, os.path.join(dst, "curve.png"), env)
    _CACHE.pop(env, None)
    return manifest
