"""Acme-shaped agent API: EnvironmentSpec, Actor protocol, EnvironmentLoop, replay, checkpoints."""

import os

import numpy as np
import pytest

import residual_bench as rb
from residual_bench.agents import (Actor, EnvironmentLoop, EnvironmentSpec, Learner, ReplayBuffer,
                                   Transition, make_environment_spec)
from residual_bench.agents import checkpoint


class MinimalRandomActor:
    """An Acme-style actor written against Acme's interface only (nothing of ours)."""

    def __init__(self, num_actions, seed=0):
        self.rng = np.random.default_rng(seed)
        self.num_actions = num_actions
        self.calls = {"select_action": 0, "observe_first": 0, "observe": 0, "update": 0}
        self.first_seen = []

    def select_action(self, observation):
        self.calls["select_action"] += 1
        return self.rng.uniform(-1.0, 1.0, self.num_actions)

    def observe_first(self, timestep):
        self.calls["observe_first"] += 1
        self.first_seen.append(timestep.first())

    def observe(self, action, next_timestep):
        self.calls["observe"] += 1

    def update(self, wait=False):
        self.calls["update"] += 1


# -- EnvironmentSpec -----------------------------------------------------------------

def test_make_environment_spec_matches_env():
    env = rb.load("hopper/clean")
    spec = make_environment_spec(env)
    assert isinstance(spec, EnvironmentSpec)
    assert spec.observations == env.observation_spec()
    assert spec.actions == env.action_spec()
    assert spec.rewards == env.reward_spec()
    assert spec.discounts == env.discount_spec()
    assert spec._fields == ("observations", "actions", "rewards", "discounts")


def test_minimal_actor_satisfies_protocol():
    assert isinstance(MinimalRandomActor(3), Actor)
    assert not isinstance(object(), Actor)


def test_learner_is_abstract():
    with pytest.raises(TypeError):
        Learner()

    class Count(Learner):
        def __init__(self):
            self.n = 0

        def step(self):
            self.n += 1

        def get_variables(self, names):
            return [self.n for _ in names]

    c = Count()
    c.run(num_steps=3)
    assert c.get_variables(["n", "m"]) == [3, 3]


# -- EnvironmentLoop -----------------------------------------------------------------

@pytest.mark.parametrize("kind", ["plant", "residual"])
def test_minimal_actor_runs_unchanged(kind):
    if kind == "plant":
        env = rb.load("hopper/clean", seed=0)
    else:
        env = rb.load_residual("hopper/stress", seed=0, expert=lambda o: np.zeros(3))
    actor = MinimalRandomActor(env.action_spec().shape[0])
    logged = []
    loop = EnvironmentLoop(env, actor, logger=logged.append, progress=False)
    results = loop.run(num_episodes=3)
    assert len(results) == 3 and logged == results
    for r in results:
        assert set(r) >= {"episode_return", "episode_length", "steps_per_second", "terminated"}
        assert r["episode_length"] >= 1 and np.isfinite(r["episode_return"]) and r["steps_per_second"] > 0
        # an episode that ends before the 1000-step limit can only have ended in a fall
        assert r["terminated"] == (r["episode_length"] < 1000)
    total = sum(r["episode_length"] for r in results)
    assert results[-1]["steps"] == total and results[-1]["episodes"] == 3
    assert actor.calls == {"select_action": total, "observe_first": 3, "observe": total, "update": total}
    assert all(actor.first_seen)


def test_loop_step_budget_and_no_update():
    env = rb.load("hopper/clean", seed=1)
    actor = MinimalRandomActor(3, seed=1)
    loop = EnvironmentLoop(env, actor, should_update=False, progress=False)
    cut = loop.run_episode(max_steps=5)
    assert cut["episode_length"] == 5 and cut["terminated"] is False      # cut short is not a fall
    loop = EnvironmentLoop(env, actor, should_update=False, progress=False)
    results = loop.run(num_steps=60)
    steps = sum(r["episode_length"] for r in results)
    assert steps >= 60 and steps - results[-1]["episode_length"] < 60  # whole episodes, stops once past
    assert actor.calls["update"] == 0
    assert loop.steps == steps


def test_loop_episode_return_is_sum_of_rewards():
    env = rb.load("hopper/clean", seed=2)

    class Recorder(MinimalRandomActor):
        rewards = []

        def observe(self, action, next_timestep):
            self.rewards.append(next_timestep.reward)

    actor = Recorder(3, seed=2)
    r = EnvironmentLoop(env, actor, progress=False).run_episode()
    assert r["episode_return"] == pytest.approx(sum(actor.rewards))
    assert r["episode_length"] == len(actor.rewards)


def test_loop_max_steps_and_acme_logger():
    class AcmeLogger:
        def __init__(self):
            self.rows = []

        def write(self, data):
            self.rows.append(data)

    log = AcmeLogger()
    env = rb.load("hopper/clean", seed=0)
    r = EnvironmentLoop(env, MinimalRandomActor(3), logger=log, progress=False).run_episode(max_steps=5)
    assert r["episode_length"] <= 5 and log.rows == [r]


def test_loop_progress_bar(capsys):
    env = rb.load("hopper/clean", seed=0)
    EnvironmentLoop(env, MinimalRandomActor(3), progress=True, label="bar-test").run(num_episodes=2)
    assert "bar-test" in capsys.readouterr().err


def test_loop_progress_auto_only_for_long_runs_on_a_terminal(monkeypatch):
    env = rb.load("hopper/clean")
    loop = EnvironmentLoop(env, MinimalRandomActor(3))  # progress=None: automatic
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    assert loop._want_bar(None, 1_000_000) and loop._want_bar(100, None)
    assert not loop._want_bar(None, 1_000) and not loop._want_bar(3, None)
    monkeypatch.setattr("sys.stderr.isatty", lambda: False, raising=False)
    assert not loop._want_bar(None, 1_000_000)
    assert not EnvironmentLoop(env, MinimalRandomActor(3), progress=False)._want_bar(None, 10**7)


def test_loop_errors():
    env = rb.load("hopper/clean")
    with pytest.raises(TypeError, match="observe_first"):
        EnvironmentLoop(env, object())
    loop = EnvironmentLoop(env, MinimalRandomActor(3))
    with pytest.raises(ValueError, match="exactly one"):
        loop.run()
    with pytest.raises(ValueError, match="exactly one"):
        loop.run(num_episodes=1, num_steps=1)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="positive int"):
            loop.run(num_episodes=bad)


# -- ReplayBuffer ---------------------------------------------------------------------

def _obs(i):
    return {"observation": np.full(4, float(i)), "nested": {"record": np.full((2, 3), float(i)),
                                                           "phase": np.int32(i)}}


def _fill(buf, n, start=0):
    for i in range(start, start + n):
        buf.add(_obs(i), np.full(2, float(i)), float(i), 1.0 - (i % 2), _obs(i + 1))


def test_replay_nested_observations_and_dtypes():
    buf = ReplayBuffer(10, seed=0)
    _fill(buf, 5)
    b = buf.sample(7)
    assert isinstance(b, Transition)
    assert b.observation["observation"].shape == (7, 4) and b.observation["observation"].dtype == np.float32
    assert b.observation["nested"]["record"].shape == (7, 2, 3)
    assert b.observation["nested"]["phase"].dtype == np.int32
    assert b.action.shape == (7, 2) and b.reward.shape == (7,) and b.discount.shape == (7,)
    # every sampled row is one consistent transition
    i = b.reward.astype(int)
    np.testing.assert_array_equal(b.observation["observation"][:, 0], i)
    np.testing.assert_array_equal(b.observation["nested"]["record"][:, 1, 2], i)
    np.testing.assert_array_equal(b.observation["nested"]["phase"], i)
    np.testing.assert_array_equal(b.next_observation["observation"][:, 0], i + 1)
    np.testing.assert_array_equal(b.action[:, 1], i)
    np.testing.assert_array_equal(b.discount, 1.0 - (i % 2))


def test_replay_wraps_around():
    buf = ReplayBuffer(4, seed=0)
    _fill(buf, 3)
    assert len(buf) == 3
    _fill(buf, 7, start=3)  # 10 added in all
    assert len(buf) == 4
    seen = set(buf.sample(400).reward.astype(int).tolist())
    assert seen == {6, 7, 8, 9}  # only the last `capacity` transitions, all of them


def test_replay_uniform():
    buf = ReplayBuffer(5, seed=3)
    _fill(buf, 5)
    counts = np.bincount(buf.sample(20_000).reward.astype(int), minlength=5)
    assert counts.min() > 3_600 and counts.max() < 4_400


def test_replay_deterministic_per_seed():
    def draws(seed):
        buf = ReplayBuffer(8, seed=seed)
        _fill(buf, 8)
        return np.concatenate([buf.sample(16).reward for _ in range(3)])

    np.testing.assert_array_equal(draws(0), draws(0))
    assert not np.array_equal(draws(0), draws(1))


def test_replay_errors():
    for bad in (0, -3, 2.5, True, "10"):
        with pytest.raises(ValueError, match="capacity"):
            ReplayBuffer(bad)
    buf = ReplayBuffer(4)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    _fill(buf, 1)
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="batch_size"):
            buf.sample(bad)
    with pytest.raises(ValueError, match="structure"):
        buf.add({"observation": np.zeros(4)}, np.zeros(2), 0.0, 1.0, {"observation": np.zeros(4)})
    bad_shape = _obs(0)
    bad_shape["nested"]["record"] = np.zeros((3, 2))
    with pytest.raises(ValueError, match=r"record.*\(3, 2\).*\(2, 3\)"):
        buf.add(bad_shape, np.zeros(2), 0.0, 1.0, _obs(1))
    with pytest.raises(ValueError, match="action has shape"):
        buf.add(_obs(0), np.zeros(3), 0.0, 1.0, _obs(1))
    assert len(buf) == 1  # failed adds store nothing
    with pytest.raises(ValueError, match="next_observation"):
        ReplayBuffer(2).add(_obs(0), np.zeros(2), 0.0, 1.0, {"observation": np.zeros(4)})


# -- checkpoints ----------------------------------------------------------------------

def _tree():
    return {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": {"x": np.ones(3, np.float32)},
            "step": np.int32(7)}


def test_checkpoint_roundtrip_and_sidecar(tmp_path):
    path = str(tmp_path / "sub" / "ckpt.msgpack")
    digest = checkpoint.save(path, _tree())
    assert os.path.exists(path + ".sha256")
    with open(path + ".sha256") as f:
        assert f.read().split() == [digest, "ckpt.msgpack"]
    assert checkpoint.verify(path) == digest == checkpoint.sha256_file(path)
    target = {"w": np.zeros((2, 3), np.float32), "b": {"x": np.zeros(3, np.float32)}, "step": np.int32(0)}
    out = checkpoint.restore(path, target)
    np.testing.assert_array_equal(out["w"], _tree()["w"])
    np.testing.assert_array_equal(out["b"]["x"], 1.0)
    assert int(out["step"]) == 7
    with open(path, "rb") as f:  # msgpack, not pickle
        assert b"pickle" not in f.read()


def test_checkpoint_tampered_file_names_it(tmp_path):
    path = str(tmp_path / "ckpt.msgpack")
    checkpoint.save(path, _tree())
    with open(path, "r+b") as f:
        data = bytearray(f.read())
        data[-1] ^= 0xFF
        f.seek(0)
        f.write(data)
    with pytest.raises(checkpoint.ChecksumError, match="ckpt.msgpack"):
        checkpoint.restore(path, _tree())
    with pytest.raises(checkpoint.ChecksumError, match="ckpt.msgpack"):
        checkpoint.verify(path)
    with pytest.raises(checkpoint.ChecksumError, match="mismatch"):
        checkpoint.restore(path, _tree(), expected="0" * 64)


def test_checkpoint_missing_or_empty_sidecar(tmp_path):
    path = str(tmp_path / "ckpt.msgpack")
    checkpoint.save(path, _tree())
    open(path + ".sha256", "w").close()
    with pytest.raises(checkpoint.ChecksumError, match="no sha256"):
        checkpoint.restore(path, _tree())
    os.unlink(path + ".sha256")
    with pytest.raises(checkpoint.ChecksumError, match="has no"):
        checkpoint.restore(path, _tree())


def test_checkpoint_save_is_atomic(tmp_path, monkeypatch):
    path = str(tmp_path / "ckpt.msgpack")
    checkpoint.save(path, _tree())
    before = open(path, "rb").read(), open(path + ".sha256").read()

    # a failure while serialising writes nothing
    with pytest.raises(Exception):
        checkpoint.save(path, {"bad": object()})
    # a crash at the rename leaves the old file intact and no temporary behind
    def boom(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(checkpoint.os, "replace", boom)
    with pytest.raises(OSError, match="disk gone"):
        checkpoint.save(path, {"w": np.zeros(100, np.float32)})
    monkeypatch.undo()
    assert (open(path, "rb").read(), open(path + ".sha256").read()) == before
    assert sorted(os.listdir(tmp_path)) == ["ckpt.msgpack", "ckpt.msgpack.sha256"]
    checkpoint.verify(path)

