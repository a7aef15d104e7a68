"""Every representation x env x mode: finite, constant spec, hidden; registration errors."""

import collections

import numpy as np
import pytest
from dm_env import specs

import residual_bench as rb
from residual_bench.features import (BUILTINS, EnvInfo, RepresentationEnv, channel_layout,
                                     make_representation, register_representation)
from residual_bench.features import representations as reps

ENVS = ("hopper", "walker2d", "ant")
MODES = ("clean", "stress", "switch-delay")
EP_LEN = 72  # > the 64-record window, so every block sees a full window


def expert_for(env):
    plant = rb.load(f"{env}/clean")
    n, m = plant.observation_spec()["observation"].shape[0], plant.num_actuators
    w = np.random.default_rng(0).normal(0, 0.2, (m, n))
    return lambda o: np.tanh(w @ o)


@pytest.mark.parametrize("env", ENVS)
def test_every_representation_every_mode(env):
    expert = expert_for(env)
    rng = np.random.default_rng(0)
    for name in BUILTINS:
        spec0 = None
        for mode in MODES:
            res = rb.load_residual(f"{env}/{mode}", seed=1, expert=expert, episode_length=EP_LEN)
            e = RepresentationEnv(res, name)
            spec = e.observation_spec()
            assert list(spec)[:2] == ["observation", "expert_action"], name
            spec0 = spec0 or repr(spec)
            assert repr(spec) == spec0, (name, mode)  # same spec across modes
            ts = e.reset()
            steps = 0
            while not ts.last():
                for k, s in spec.items():
                    v = ts.observation[k]
                    assert v.shape == s.shape and np.isfinite(v).all(), (name, mode, k, steps)
                ts = e.step(rng.uniform(-1, 1, res.m))
                steps += 1
            assert steps >= 1


def _run_features(env, task, name, actions, **kw):
    res = rb.load_residual(f"{env}/{task}", seed=5, expert=expert_for(env), **kw)
    e = RepresentationEnv(res, name)
    out = [e.reset().observation]
    for a in actions:
        ts = e.step(a)
        out.append(ts.observation)
        if ts.last():
            break
    return out


@pytest.mark.parametrize("name", [n for n in BUILTINS if n != "oracle"])
def test_no_privileged_value_reaches_features(name):
    """Clean vs switch-delay (t_s = 20): features identical until the applied controls differ."""
    env = "walker2d"
    actions = np.random.default_rng(1).uniform(-0.5, 0.5, (40, 6))
    a = _run_features(env, "clean", name, actions)
    b = _run_features(env, "switch-delay", name, actions, switch_low=20, switch_high=20)
    n = min(len(a), len(b))
    assert n > 25
    for t in range(21):  # phi_0..phi_20 only depend on transitions before t_s
        for k in a[t]:
            assert np.array_equal(a[t][k], b[t][k]), (name, t, k)
    assert any(not np.array_equal(a[t][k], b[t][k]) for t in range(21, n) for k in a[t])


def test_oracle_sees_privileged_and_is_flagged():
    env = "hopper"
    info = EnvInfo.from_env(rb.load_residual(f"{env}/clean", expert=expert_for(env)))
    assert make_representation("oracle", info).privileged
    assert not make_representation("action_rg", info).privileged
    a = _run_features(env, "clean", "oracle", np.zeros((3, 3)))
    b = _run_features(env, "mismatch", "oracle", np.zeros((3, 3)))
    assert not np.array_equal(a[0]["features"], b[0]["features"])


def test_channel_layouts():
    res = rb.load_residual("ant/clean", expert=expert_for("ant"))
    info = EnvInfo.from_env(res)
    idx, names = channel_layout(info, "actuated")
    assert len(idx) == 32 and names[:2] == ["b[0]", "b[1]"] and names[24] == "dqd[0]"
    assert idx[24] == 3 * 8 + res.plant.actuated_qvel_index()[0]
    idx, names = channel_layout(info, "full")
    assert len(idx) == 3 * 8 + 105
    for env, c in (("hopper", 12), ("walker2d", 24)):
        info = EnvInfo.from_env(rb.load_residual(f"{env}/clean", expert=expert_for(env)))
        assert len(channel_layout(info)[0]) == c
    with pytest.raises(ValueError, match="unknown channel set 'partial'"):
        channel_layout(info, "partial")


def test_window_fill_and_zero_padding():
    res = rb.load_residual("walker2d/clean", expert=expert_for("walker2d"))
    e = RepresentationEnv(res, "action_moments")
    ts = e.reset()
    assert ts.observation["features"][-1] == 0.0
    for i in range(10):
        ts = e.step(np.zeros(6))
    assert ts.observation["features"][-1] == pytest.approx(10 / 64)
    assert np.count_nonzero(e.rep._win[:-10]) == 0


def test_rg2d_is_rg_tensor_of_the_actuated_window():
    from residual_bench.features import rg_tensor
    res = rb.load_residual("hopper/stress", seed=0, expert=expert_for("hopper"))
    e = RepresentationEnv(res, "action_rg2d_full")
    e.reset()
    for _ in range(30):
        ts = e.step(np.random.default_rng(0).uniform(-1, 1, 3))
    idx, _ = channel_layout(EnvInfo.from_env(res))
    np.testing.assert_allclose(ts.observation["rg2d"], np.asarray(rg_tensor(e.rep._win[:, idx])), atol=1e-4)


def test_rg2d_seq_holds_every_stride_th_tensor_and_computes_only_those():
    """``action_rg2d_seq`` holds the last S tensors taken one every ``seq_stride`` records,
    bit for bit those ``action_rg2d_full`` shows at those steps, and computes a tensor only
    on those steps (the others' tensor no observation holds)."""
    actions = np.random.default_rng(3).uniform(-1, 1, (3 * 8 * 8 + 5, 3))
    full = _run_features("hopper", "stress", "action_rg2d_full", actions, episode_length=len(actions) + 1)
    res = rb.load_residual("hopper/stress", seed=5, expert=expert_for("hopper"), episode_length=len(actions) + 1)
    e = RepresentationEnv(res, "action_rg2d_seq")
    rep = e.rep
    s, stride = rep.seq_len, rep.seq_stride
    calls = []
    real = rep._plan

    class Spy:
        def __getattr__(self, name):
            return getattr(real, name)

        def fn(self, *a):
            calls.append(rep._count)
            return real.fn(*a)

    rep._plan = Spy()
    seq = [e.reset().observation["rg2d_seq"]]
    for a in actions:
        ts = e.step(a)
        seq.append(ts.observation["rg2d_seq"])
        if ts.last():
            break
    assert len(seq) == len(full) > 3 * s * stride
    want = np.zeros((s,) + full[0]["rg2d"].shape, np.float32)
    for t, (got, f) in enumerate(zip(seq, full)):
        if t > 0 and (t - 1) % stride == 0:
            want = np.concatenate([want[1:], f["rg2d"][None]])
        assert got.tobytes() == want.tobytes(), t
    assert calls == [t for t in range(1, len(seq)) if (t - 1) % stride == 0]
    assert np.count_nonzero(seq[-1]) > 0


class ConstantRep:
    privileged = False

    def __init__(self, info, value=1.0, bad_shape=False):
        self.info, self.value, self.bad_shape = info, value, bad_shape
        self.spec = collections.OrderedDict(
            observation=specs.Array((info.obs_dim,), np.float32),
            expert_action=specs.Array((info.num_actuators,), np.float32),
            features=specs.Array((2,), np.float32))

    def reset(self):
        pass

    def __call__(self, obs, info=None, first=False):
        return {"observation": obs["observation"].astype(np.float32),
                "expert_action": obs["expert_action"].astype(np.float32),
                "features": np.full(3 if self.bad_shape else 2, self.value, np.float32)}


def test_register_third_party_representation():
    register_representation("test_constant", ConstantRep, overwrite=True)
    assert "test_constant" in rb.list_representations()
    res = rb.load_residual("hopper/clean", expert=expert_for("hopper"))
    ts = RepresentationEnv(res, "test_constant").reset()
    assert np.array_equal(ts.observation["features"], [1.0, 1.0])


def test_registration_errors():
    with pytest.raises(ValueError, match="already registered"):
        register_representation("raw", ConstantRep)
    with pytest.raises(ValueError, match="name 'Bad Name' is invalid"):
        register_representation("Bad Name", ConstantRep)
    with pytest.raises(ValueError, match="must be callable"):
        register_representation("not_callable", 3)
    res = rb.load_residual("hopper/clean", expert=expert_for("hopper"))
    with pytest.raises(ValueError, match="unknown representation 'action_rgg'.*action_rg"):
        RepresentationEnv(res, "action_rgg")
    register_representation("test_nan", lambda info: ConstantRep(info, value=np.nan), overwrite=True)
    with pytest.raises(ValueError, match="'test_nan': 'features' has non-finite values"):
        RepresentationEnv(res, "test_nan").reset()
    register_representation("test_shape", lambda info: ConstantRep(info, bad_shape=True), overwrite=True)
    with pytest.raises(ValueError, match=r"'features' has shape \(3,\), spec says \(2,\)"):
        RepresentationEnv(res, "test_shape").reset()

    class NoSpec:
        privileged = False

        def __init__(self, info):
            pass

        def reset(self):
            pass
    register_representation("test_nospec", NoSpec, overwrite=True)
    with pytest.raises(ValueError, match="lacks required member 'spec'"):
        RepresentationEnv(res, "test_nospec")


def test_representation_env_passes_dm_env_conformance():
    from absl.testing import absltest
    from dm_env import test_utils

    class T(test_utils.EnvironmentTestMixin, absltest.TestCase):
        def make_object_under_test(self):
            return RepresentationEnv(rb.load_residual("hopper/stress", expert=expert_for("hopper")),
                                     "phase_action_rg2d_full_actmap")

        def make_action_sequence(self):
            for _ in range(40):
                yield np.zeros(3)

    for name in [n for n in dir(T) if n.startswith("test_")]:
        t = T(name)
        t.setUp()
        getattr(t, name)()
        t.tearDown()


@pytest.mark.parametrize("name", ["action_rg", "rg", "phase_action_rg"])
def test_flat_rg_kernels_give_the_same_features_and_the_default_computes_only_the_kept_pairs(name):
    from residual_bench.features import FLAT_RG_KERNELS, flat_rg_kernel

    assert FLAT_RG_KERNELS == ("pairs", "full")
    plant = lambda: rb.load_residual("hopper/nonlinear", seed=0, expert=expert_for("hopper"))  # noqa: E731
    fast = RepresentationEnv(plant(), name)
    with flat_rg_kernel("full"):
        slow = RepresentationEnv(plant(), name)
    assert fast.rep._ctx.flat_rg_kernel == "pairs" and slow.rep._ctx.flat_rg_kernel == "full"
    rng = np.random.default_rng(0)
    fast.reset(), slow.reset()
    for _ in range(80):
        a = rng.uniform(-1, 1, 3)
        f, s = fast.step(a).observation["features"], slow.step(a).observation["features"]
        np.testing.assert_allclose(f, s, atol=1e-5, rtol=0)
    assert np.abs(f).max() > 0.01                              # real features, not zeros
    with pytest.raises(ValueError, match=r"flat_rg_kernel must be one of \('pairs', 'full'\), got 'pair'"):
        with flat_rg_kernel("pair"):
            pass
