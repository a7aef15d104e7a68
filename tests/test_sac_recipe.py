"""The residual-RL recipe options of SACConfig (issue 12 §2): LayerNorm critics,
an L2 penalty on the residual action, and a critic warm-up on delta = 0
rollouts. Each off by default, leaving the default update unchanged."""

import dataclasses

import jax
import numpy as np
import pytest

import residual_bench as rb
from residual_bench.agents import EnvironmentLoop, make_environment_spec
from residual_bench.agents.sac import SACAgent, SACConfig

SMALL = SACConfig(min_replay_size=200, batch_size=32, hidden_sizes=(32, 32), learning_rate=3e-3,
                  random_warmup=False)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def _agent(config, seed=0):
    env = rb.load("hopper/clean", seed=seed)
    return env, SACAgent(make_environment_spec(env), config, seed=seed)


@pytest.mark.parametrize("bad", [dict(delta_l2=-0.1), dict(delta_l2=float("inf")), dict(critic_warmup_updates=-1),
                                 dict(critic_warmup_updates=1.5), dict(critic_layer_norm=1)])
def test_recipe_options_are_checked(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        SACConfig(**bad)


def test_layer_norm_critic_adds_layer_norms_to_the_critics_only():
    _, plain = _agent(SMALL)
    _, ln = _agent(dataclasses.replace(SMALL, critic_layer_norm=True))
    names = lambda tree: {"/".join(str(k.key) for k in path)  # noqa: E731
                          for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]}
    q_plain, q_ln = names(plain.learner.state.q_params), names(ln.learner.state.q_params)
    assert not any("LayerNorm" in n for n in q_plain)
    assert {n for n in q_ln if "LayerNorm" in n} and q_plain < q_ln
    assert names(plain.learner.state.policy_params) == names(ln.learner.state.policy_params)


def test_delta_l2_pulls_the_residual_action_towards_zero():
    base = dataclasses.replace(SMALL, zero_init_last=False)
    sizes = []
    for l2 in (0.0, 10.0):
        env, agent = _agent(dataclasses.replace(base, delta_l2=l2))
        EnvironmentLoop(env, agent, should_update=False, progress=False).run(num_steps=250)
        obs = agent.replay.sample(64).observation
        for _ in range(150):
            agent.learner.step()
        actor = agent.eval_actor()
        acts = np.stack([actor.select_action(jax.tree_util.tree_map(lambda x: x[i], obs)) for i in range(64)])
        sizes.append(float(np.mean(np.sum(acts ** 2, axis=-1))))
    assert sizes[1] < 0.5 * sizes[0], sizes


def test_critic_warmup_trains_the_critics_on_delta_zero_before_the_actor():
    config = dataclasses.replace(SMALL, zero_init_last=True, critic_warmup_updates=100)
    env, agent = _agent(config)
    p0 = agent.learner.state.policy_params
    actions = []
    loop = EnvironmentLoop(env, agent, progress=False)
    orig = agent.select_action

    def spy(obs):
        a = orig(obs)
        actions.append((agent.num_updates, np.asarray(a)))
        return a

    agent.select_action = spy
    loop.run(num_steps=300)        # 200 steps to fill the replay, then 100 warm-up updates
    assert agent.num_updates >= 100
    during = [a for n, a in actions if n < 100]
    assert len(during) >= 290 and all(np.all(a == 0.0) for a in during)   # delta = 0 rollouts
    loop.run(num_steps=50)                                  # then the actor learns too
    assert not _leaves_equal(agent.learner.state.policy_params, p0)
    assert any(np.any(a != 0.0) for n, a in actions if n > 100)


def test_critic_warmup_freezes_policy_and_temperature_for_exactly_n_updates():
    env, agent = _agent(dataclasses.replace(SMALL, zero_init_last=True, critic_warmup_updates=20))
    EnvironmentLoop(env, agent, should_update=False, progress=False).run(num_steps=250)
    s0 = agent.learner.state
    for _ in range(20):
        agent.learner.step()
    s20 = agent.learner.state
    assert _leaves_equal(s20.policy_params, s0.policy_params) and _leaves_equal(s20.policy_opt, s0.policy_opt)
    assert np.asarray(s20.log_alpha) == np.asarray(s0.log_alpha)
    assert not _leaves_equal(s20.q_params, s0.q_params)           # the critics learned meanwhile
    agent.learner.step()
    s21 = agent.learner.state
    assert not _leaves_equal(s21.policy_params, s0.policy_params)
    assert np.asarray(s21.log_alpha) != np.asarray(s0.log_alpha)


def test_the_default_update_is_unchanged_by_the_options_existing():
    # a config that sets the options to their defaults is the default config
    assert dataclasses.replace(SMALL, critic_layer_norm=False, delta_l2=0.0, critic_warmup_updates=0) == SMALL
