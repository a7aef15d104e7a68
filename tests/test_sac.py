"""SAC in JAX: config, networks, the jitted update, actors, checkpoints, determinism."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tensorflow_probability.substrates.jax as tfp
from dm_env import specs

import residual_bench as rb
from residual_bench.agents import EnvironmentLoop, checkpoint, make_environment_spec
from residual_bench.agents.sac import SACActor, SACAgent, SACConfig, SACNetworks
from residual_bench.agents.sac import networks as nets

tfd, tfb = tfp.distributions, tfp.bijectors

# One small config shared by the tests that run updates: agents with equal
# configs share one compiled update, which keeps this file fast (compiling is
# most of its time). The learning rate is 10x Acme's so that a few dozen
# updates visibly fit a fixed batch.
SMALL = SACConfig(min_replay_size=200, batch_size=32, hidden_sizes=(32, 32), learning_rate=3e-3)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def _plant_spec():
    return make_environment_spec(rb.load("hopper/clean"))


def _filled_agent(seed=0, steps=250, config=SMALL):
    env = rb.load("hopper/clean", seed=seed)
    agent = SACAgent(make_environment_spec(env), config, seed=seed)
    loop = EnvironmentLoop(env, agent, should_update=False, progress=False)
    loop.run(num_steps=steps)
    return env, agent


@pytest.fixture(scope="module")
def filled():
    return _filled_agent()


# -- config ---------------------------------------------------------------------------

def test_config_acme_defaults():
    c = SACConfig()
    assert (c.batch_size, c.learning_rate, c.discount, c.tau) == (256, 3e-4, 0.99, 0.005)
    assert c.min_replay_size == 10_000 and c.max_replay_size == 1_000_000
    assert c.hidden_sizes == (256, 256) and c.init_temperature == 1.0 and c.reward_scale == 1.0
    assert c.target_entropy is None  # -> -|A|
    assert "Deviations" in SACConfig.__doc__ and "min_replay_size" in SACConfig.__doc__


def test_target_entropy_is_minus_action_dim(filled):
    _, agent = filled
    assert agent.learner.target_entropy == -3.0


@pytest.mark.parametrize("bad", [dict(batch_size=0), dict(tau=0.0), dict(tau=1.5), dict(discount=1.1),
                                 dict(learning_rate=-1e-3), dict(hidden_sizes=(0, 4)),
                                 dict(min_replay_size=10, max_replay_size=5), dict(target_entropy=float("nan")),
                                 dict(init_temperature=0.0), dict(batch_size=2.0)])
def test_config_rejects_bad_values(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        SACConfig(**bad)


def test_config_lists_become_tuples():
    c = SACConfig(hidden_sizes=[64, 64])
    assert c.hidden_sizes == (64, 64)
    hash(c)


# -- networks -------------------------------------------------------------------------

def test_tanh_gaussian_log_prob_matches_tfp():
    @jax.jit  # one compile instead of many eager ops
    def compute(key):
        k1, k2, k3 = jax.random.split(key, 3)
        loc = 0.5 * jax.random.normal(k1, (512, 3))
        scale = 0.2 + jax.nn.softplus(jax.random.normal(k2, (512, 3))) * 0.5
        a, logp = nets.sample_and_log_prob(loc, scale, k3)
        ref = tfd.Independent(tfd.TransformedDistribution(tfd.Normal(loc, scale), tfb.Tanh()),
                              reinterpreted_batch_ndims=1).log_prob(a)
        return a, logp, ref, nets.tanh_normal(loc, scale).log_prob(a)

    a, logp, ref, ours = (np.asarray(x) for x in compute(jax.random.PRNGKey(0)))
    ok = np.all(np.abs(a) < 0.99, axis=-1)  # non-saturated: tfp's atanh inverse is accurate there
    assert ok.sum() > 300
    np.testing.assert_allclose(logp[ok], ref[ok], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ours[ok], ref[ok], rtol=1e-5, atol=1e-5)


def test_zero_init_last_gives_zero_mean_and_zero_action():
    config = SACConfig(zero_init_last=True, hidden_sizes=(32, 32))
    networks = SACNetworks(3, config)
    params, _ = networks.init(jax.random.PRNGKey(3), {"observation": jnp.zeros((1, 11))})
    obs = {"observation": np.random.default_rng(0).normal(size=(5, 11)).astype(np.float32)}
    loc, scale = networks.policy.apply(params, obs)
    assert np.all(np.asarray(loc) == 0.0)
    assert np.all(np.asarray(scale) > 0)
    actor = SACActor(networks, params=params, deterministic=True)
    for o in obs["observation"]:
        a = actor.select_action({"observation": o})
        assert a.shape == (3,) and np.all(a == 0.0)
    # the stochastic actor still explores
    assert np.any(SACActor(networks, params=params, seed=1).select_action({"observation": o}) != 0.0)


class OnlyRecord(nn.Module):
    """A custom encoder that reads one key of the observation dict."""

    @nn.compact
    def __call__(self, obs):
        return nn.tanh(nn.Dense(8, name="proj")(obs["record"]))


def test_custom_encoder_is_used():
    env = rb.load_residual("hopper/stress", expert=lambda o: np.zeros(3))
    spec = make_environment_spec(env)
    networks = SACNetworks(3, SMALL, encoder=OnlyRecord())
    dummy = jax.tree_util.tree_map(lambda s: jnp.zeros((1,) + s.shape), dict(spec.observations))
    p, q = networks.init(jax.random.PRNGKey(0), dummy)
    assert "proj" in p["params"]["encoder"] and "proj" in q["params"]["encoder"]
    # the first hidden layer sees the encoder's 8 features, not the 34 flat entries
    assert p["params"]["MLP_0"]["Dense_0"]["kernel"].shape == (8, 32)
    rng = np.random.default_rng(0)
    obs = {k: rng.normal(size=(4,) + s.shape).astype(np.float32) for k, s in spec.observations.items()}
    other = dict(obs, observation=obs["observation"] + 5.0, expert_action=-obs["expert_action"])
    loc1, _ = networks.policy.apply(p, obs)
    loc2, _ = networks.policy.apply(p, other)
    np.testing.assert_array_equal(np.asarray(loc1), np.asarray(loc2))
    a = jnp.zeros((4, 3))
    np.testing.assert_array_equal(np.asarray(networks.critic.apply(q, obs, a)),
                                  np.asarray(networks.critic.apply(q, other, a)))
    changed = dict(obs, record=obs["record"] + 1.0)
    assert not np.array_equal(np.asarray(networks.policy.apply(p, changed)[0]), np.asarray(loc1))
    # and the agent wires it through to its learner
    agent = SACAgent(spec, SMALL, seed=0, encoder=OnlyRecord())
    assert "encoder" in agent.learner.get_variables(["policy"])[0]["params"]


def test_flat_encoder_handles_scalar_and_tensor_entries():
    enc = nets.FlatEncoder()
    obs = {"a": jnp.ones((4,)), "b": jnp.ones((4, 2, 3)), "c": jnp.ones((4, 5))}
    out = enc.apply({}, obs)
    assert out.shape == (4, 1 + 6 + 5)
    out = nets.FlatEncoder(keys=("c",)).apply({}, obs)
    assert out.shape == (4, 5)
    with pytest.raises(KeyError, match="zz"):
        nets.FlatEncoder(keys=("zz",)).apply({}, obs)


# -- the update -----------------------------------------------------------------------

def test_update_reduces_critic_loss_on_fixed_batch(filled):
    _, agent = filled
    learner = agent.learner
    batch = agent.replay.sample(SMALL.batch_size)
    state = learner.state
    losses = []
    for _ in range(40):
        state, metrics = learner._update(state, batch)
        losses.append(float(metrics["critic_loss"]))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])


def test_polyak_step_is_exactly_tau(filled):
    _, agent = filled
    learner = agent.learner
    s0 = learner.state
    assert _leaves_equal(s0.q_params, s0.target_q_params)  # targets start as a copy
    batch = agent.replay.sample(SMALL.batch_size)
    s1, _ = learner._update(s0, batch)
    s2, _ = learner._update(s1, batch)
    tau = SMALL.tau
    for new_t, old_t, q in zip(jax.tree_util.tree_leaves(s2.target_q_params),
                               jax.tree_util.tree_leaves(s1.target_q_params),
                               jax.tree_util.tree_leaves(s2.q_params)):
        new_t, old_t, q = (np.asarray(x, np.float64) for x in (new_t, old_t, q))
        np.testing.assert_allclose(new_t, tau * q + (1 - tau) * old_t, rtol=1e-6, atol=1e-7)
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max()
             for a, b in zip(jax.tree_util.tree_leaves(s2.target_q_params),
                             jax.tree_util.tree_leaves(s1.target_q_params))]
    assert max(moved) > 0


def test_temperature_decreases_when_entropy_above_target(filled):
    _, agent = filled
    learner = agent.learner
    batch = agent.replay.sample(SMALL.batch_size)
    state, metrics = learner._update(learner.state, batch)
    assert float(metrics["entropy"]) > learner.target_entropy  # fresh policy: ~N(., 0.7) per dim vs -3
    assert float(state.log_alpha) < float(learner.state.log_alpha)
    state2, _ = learner._update(state, batch)
    assert float(state2.log_alpha) < float(state.log_alpha)


def test_get_variables(filled):
    _, agent = filled
    p, la = agent.learner.get_variables(["policy", "log_alpha"])
    assert "params" in p and np.shape(la) == ()
    with pytest.raises(ValueError, match="unknown variable names"):
        agent.learner.get_variables(["nope"])
    with pytest.raises(ValueError, match="sequence of names"):
        agent.learner.get_variables("policy")


# -- actors ---------------------------------------------------------------------------

def test_eval_actor_is_deterministic_tanh_of_mean(filled):
    env, agent = filled
    actor = agent.eval_actor()
    obs = env.reset().observation
    a1, a2 = actor.select_action(obs), actor.select_action(obs)
    assert a1.dtype == np.float64 and a1.shape == (3,)
    np.testing.assert_array_equal(a1, a2)
    params = agent.learner.get_variables(["policy"])[0]
    loc, _ = agent.networks.policy.apply(params, {"observation": jnp.asarray(obs["observation"], jnp.float32)[None]})
    np.testing.assert_allclose(a1, np.tanh(np.asarray(loc[0], np.float64)), rtol=1e-6, atol=1e-7)
    # the training actor samples
    s1 = agent.actor.select_action(obs)
    s2 = agent.actor.select_action(obs)
    assert not np.array_equal(s1, s2) and np.all(np.abs(s1) <= 1)


def test_agent_on_residual_env_acts_with_vector_actions():
    # the residual env's action spec has scalar bounds: warm-up actions must still be (m,)
    env = rb.load_residual("hopper/stress", seed=0, expert=lambda o: np.zeros(3))
    agent = SACAgent(make_environment_spec(env), SMALL, seed=0)
    ts = env.reset()
    agent.observe_first(ts)
    a = agent.select_action(ts.observation)
    assert a.shape == (3,)
    ts = env.step(a)
    agent.observe(a, ts)
    assert len(agent.replay) == 1
    wide = _plant_spec()._replace(actions=specs.BoundedArray((3,), float, -2.0, 2.0))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        SACAgent(wide, SMALL)


# -- checkpoints and determinism -------------------------------------------------------

def test_learner_and_actor_checkpoint_roundtrip(filled, tmp_path):
    env, agent = filled
    agent.learner.step()
    lpath, ppath = str(tmp_path / "learner.msgpack"), str(tmp_path / "policy.msgpack")
    checkpoint.save(lpath, agent.learner.save())
    checkpoint.save(ppath, agent.learner.get_variables(["policy"])[0])

    fresh = SACAgent(make_environment_spec(env), SMALL, seed=5)
    assert not _leaves_equal(fresh.learner.state, agent.learner.state)
    fresh.learner.restore(checkpoint.restore(lpath, fresh.learner.save()))
    assert _leaves_equal(fresh.learner.state, agent.learner.state)
    # training continues identically from the restored state
    batch = agent.replay.sample(SMALL.batch_size)
    s_a, _ = agent.learner._update(agent.learner.state, batch)
    s_b, _ = fresh.learner._update(fresh.learner.state, batch)
    assert _leaves_equal(s_a, s_b)

    template = fresh.networks.policy.init(jax.random.PRNGKey(9), {"observation": jnp.zeros((1, 11))})
    params = checkpoint.restore(ppath, template)
    obs = env.reset().observation
    restored = SACActor(fresh.networks, params=params, deterministic=True)
    np.testing.assert_array_equal(restored.select_action(obs), agent.eval_actor().select_action(obs))

    with open(ppath, "r+b") as f:
        f.seek(10)
        f.write(b"\x00\x01")
    with pytest.raises(checkpoint.ChecksumError, match="policy.msgpack"):
        checkpoint.restore(ppath, template)
    with pytest.raises(ValueError, match="structure"):
        fresh.learner.restore(fresh.learner.save()._replace(q_params={"params": {}}))


def _train(seed, steps=600):
    env = rb.load("hopper/clean", seed=seed)
    agent = SACAgent(make_environment_spec(env), SMALL, seed=seed)
    results = EnvironmentLoop(env, agent, progress=False).run(num_steps=steps)
    return [r["episode_return"] for r in results], agent


def test_same_seed_same_training_curve():
    r0, a0 = _train(0)
    r0b, a0b = _train(0)
    r1, a1 = _train(1)
    assert a0.learner.num_steps > 300  # it did learn: steps past min_replay_size
    assert r0 == r0b  # bit-identical episode returns
    assert _leaves_equal(a0.learner.state, a0b.learner.state)  # and final params, optimiser states
    assert r0 != r1
    assert not _leaves_equal(a0.learner.state.policy_params, a1.learner.state.policy_params)


def _rg_agent(seed=0, block="rg2d", kind="fast"):
    """An agent on an observation with an RG-shaped tensor block (``rg2d`` (2, 6, 6) or
    ``rg2d_seq`` (3, 2, 6, 6), encoded by ``make_encoder(spec, kind)``), its replay filled
    with episodes of random symmetric tensors (no env: the replay path only)."""
    from residual_bench.agents.specs import EnvironmentSpec
    from residual_bench.features.encoders import make_encoder

    shape = {"rg2d": (2, 6, 6), "rg2d_seq": (3, 2, 6, 6)}[block]
    obs_spec = {"observation": specs.Array((5,), np.float32, "observation"),
                block: specs.Array(shape, np.float32, block)}
    spec = EnvironmentSpec(obs_spec, specs.BoundedArray((2,), np.float64, -1.0, 1.0),
                           specs.Array((), np.float64), specs.BoundedArray((), np.float64, 0.0, 1.0))
    agent = SACAgent(spec, SMALL, seed=seed, encoder=make_encoder(obs_spec, kind))
    rng = np.random.default_rng(seed)

    def obs():
        a = rng.standard_normal(shape)
        return {"observation": rng.standard_normal(5), block: a + np.swapaxes(a, -1, -2)}

    o = obs()
    for t in range(SMALL.min_replay_size + 20):
        o2 = obs()
        agent.replay.add(o, rng.uniform(-1, 1, 2), rng.standard_normal(), float(t % 37 != 36), o2)
        o = obs() if t % 37 == 36 else o2
    return agent


def test_compact_replay_trains_bit_identically_to_full_batches():
    # the learner samples the replay's compact layout (upper triangles) and decodes
    # it inside the jitted update; that must be the same training as full batches
    a, b = _rg_agent(), _rg_agent()
    assert a.replay.decoder is not None and not a.replay.decoder.identity
    for _ in range(5):
        a.learner.step()
        b.learner.state, _ = b.learner._update(b.learner.state, b.replay.sample(SMALL.batch_size))
    assert _leaves_equal(a.learner.state, b.learner.state)


def _two_halves(policy_step, critic_step, state, batch):
    """``(state, metrics)`` of one update run as its two programs (the "split" pipeline)."""
    from residual_bench.agents.sac import learning

    pol, k_critic, m_pol, _, _ = policy_step(state, batch, None, None)
    cri, m_cri = critic_step(state, batch, k_critic)
    return learning._merge(pol, cri, m_pol, m_cri)


@pytest.mark.parametrize("block,kind", [("rg2d", "fast"), ("rg2d_seq", "fast"), ("rg2d_seq", "conv")])
def test_a_shared_encoder_reads_each_batch_once_with_the_values_of_two_reads(monkeypatch, block, kind):
    """Where the policy and the critics share an encoder with parameters (the RG tensor
    encoders), the update applies it once per batch for both parameter sets
    (networks.encode_pair: observations for policy and critic, next observations for
    policy and target critic) instead of once per network; the losses, the new
    parameters and the acted action are those of the two halves that read it
    separately, up to float32 rounding."""
    from residual_bench.agents.sac import learning

    agent = _rg_agent(seed=2, block=block, kind=kind)     # band; mix on triangle frames; the BiLSTM
    calls = []
    real = nets.encode_pair
    monkeypatch.setattr(nets, "encode_pair", lambda *a: calls.append(1) or real(*a))
    compact = block == "rg2d_seq"     # as the learner samples it: frames as triangles, decoded in the program
    decode = agent.replay.decoder if compact else None
    _, plain = learning.make_update(agent.networks, SMALL, agent.learner.target_entropy)
    update = (lambda s, b: plain(s, decode(b))) if compact else plain
    policy_step, critic_step, fused_step = learning.make_pipelined_update(
        agent.networks, SMALL, agent.learner.target_entropy, decode)
    full = jax.device_put(agent.replay.sample(SMALL.batch_size))
    batch = jax.device_put(agent.replay.sample_compact(SMALL.batch_size)) if compact else full
    state = agent.learner.state
    joint, m_joint = jax.jit(update)(state, batch)
    assert len(calls) == 2                       # one shared read of each observation batch
    halves, m_halves = _two_halves(policy_step, critic_step, state, batch)
    assert len(calls) == 2                       # the halves read it themselves
    for k in m_joint:
        np.testing.assert_allclose(float(m_joint[k]), float(m_halves[k]), rtol=1e-5, atol=1e-6, err_msg=k)
    for a, b in zip(jax.tree_util.tree_leaves(joint), jax.tree_util.tree_leaves(halves)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    obs = jax.tree_util.tree_map(lambda x: x[0], full.observation)      # acting sees full tensors
    fused, _, a_fused, _ = fused_step(state, batch, obs, jax.random.PRNGKey(5))
    assert _leaves_equal(fused, joint)            # the agent's fused program is the update
    _, _, _, a_half, _ = policy_step(state, batch, obs, jax.random.PRNGKey(5))
    np.testing.assert_allclose(np.asarray(a_fused), np.asarray(a_half), rtol=1e-5, atol=1e-6)


def test_only_encoders_that_allow_it_share_their_reads():
    """The v1 CNN's convolutions vmapped over two kernels run ~3x slower on XLA:CPU, so an
    ``rg2d`` block encoded by it keeps one read per network; a custom encoder shares only
    if it says so (``shares_reads``)."""
    from residual_bench.features.encoders import make_encoder

    obs_spec = {"observation": specs.Array((5,), np.float32, "observation"),
                "rg2d": specs.Array((2, 6, 6), np.float32, "rg2d")}
    dummy = {k: jnp.zeros((1,) + s.shape, jnp.float32) for k, s in obs_spec.items()}

    class Custom(nn.Module):
        @nn.compact
        def __call__(self, obs):
            return nn.Dense(3)(obs["rg2d"].reshape(obs["rg2d"].shape[0], -1))

    for encoder, shared in ((make_encoder(obs_spec), True), (make_encoder(obs_spec, kind="conv"), False),
                            (make_encoder(obs_spec, kind="conv", rg2d="band"), True), (Custom(), False)):
        networks = SACNetworks(2, SMALL, encoder)
        p, q = networks.init(jax.random.PRNGKey(0), dummy)
        assert (nets.shared_encoder(networks, p, q) is encoder) == shared, encoder


def test_the_raw_update_still_runs_as_two_halves_bit_for_bit():
    """No parameterised encoder (the flat representations): the update is the two halves
    themselves, so every checkpoint made before the shared reads trains on the same."""
    from residual_bench.agents.sac import learning

    _, agent = _filled_agent(seed=4, steps=240)
    assert nets.shared_encoder(agent.networks, agent.learner.state.policy_params,
                               agent.learner.state.q_params) is None
    _, update = learning.make_update(agent.networks, SMALL, agent.learner.target_entropy)
    policy_step, critic_step, _ = learning.make_pipelined_update(agent.networks, SMALL, agent.learner.target_entropy)
    batch = jax.device_put(agent.replay.sample(SMALL.batch_size))
    state = agent.learner.state
    halves, _ = _two_halves(policy_step, critic_step, state, batch)
    assert _leaves_equal(jax.jit(update)(state, batch)[0], halves)


@pytest.mark.parametrize("pipeline", ["split", "fused"])
def test_pipelined_update_and_act_equal_sequential_training(pipeline):
    # SACAgent.update computes the next action inside the policy half of the
    # update (the env then steps while the critic half runs), or inside one
    # fused program; that must be the same training as the plain sequence:
    # the update, then the actor acts
    env_a, env_b = rb.load("hopper/clean", seed=3), rb.load("hopper/clean", seed=3)
    a = SACAgent(make_environment_spec(env_a), SMALL, seed=3)
    a.learner.pipeline = pipeline
    b = SACAgent(make_environment_spec(env_b), SMALL, seed=3)

    def sequential_update(wait=False):
        if len(b.replay) >= SMALL.min_replay_size:
            b.learner.state, b.learner.metrics = b.learner._update(b.learner.state,
                                                                   b.replay.sample(SMALL.batch_size))
            b.actor.update()

    b.update = sequential_update
    ra = EnvironmentLoop(env_a, a, progress=False).run(num_steps=400)
    rb_ = EnvironmentLoop(env_b, b, progress=False).run(num_steps=400)
    assert a.learner.num_steps > 150
    assert [r["episode_return"] for r in ra] == [r["episode_return"] for r in rb_]
    assert _leaves_equal(a.learner.state, b.learner.state)
    assert _leaves_equal(a.actor._key, b.actor._key)


def test_agent_refuses_a_replay_that_does_not_fit_before_training():
    from residual_bench.agents.replay import ReplayMemoryError
    from residual_bench.agents.specs import EnvironmentSpec

    big = {"observation": specs.Array((200_000,), np.float32, "observation")}   # 0.8 MB per obs
    spec = EnvironmentSpec(big, specs.BoundedArray((2,), np.float64, -1.0, 1.0),
                           specs.Array((), np.float64), specs.BoundedArray((), np.float64, 0.0, 1.0))
    config = SACConfig(min_replay_size=10, max_replay_size=10_000_000, hidden_sizes=(4, 4))
    with pytest.raises(ReplayMemoryError, match=r"KB per transition x max_replay_size 10000000 = .* GB, "
                                                r"but only .* GB of memory is available"):
        SACAgent(spec, config)


def test_learner_returns_the_compile_heap_once_after_its_first_update(monkeypatch):
    """The first update compiles (hundreds of MB of scratch heap on a tensor
    representation); the learner hands the freed heap back to the OS right after
    it, once, so a long run does not carry it beside its replay."""
    from residual_bench.agents import memory
    from residual_bench.agents.sac import learning

    calls = []
    monkeypatch.setattr(learning.memory, "release_freed_memory", lambda: calls.append(1) or True)
    _, agent = _filled_agent(seed=3)
    agent.learner.step()
    assert calls == [1]
    agent.learner.step()
    agent.learner.step()
    assert calls == [1]
    assert isinstance(memory.release_freed_memory(), bool)   # the real one runs (or says it cannot)
