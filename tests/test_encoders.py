"""The RG tensor encoders: shapes, determinism, gradients, the conv-as-matmul identity, kinds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from dm_env import specs

import residual_bench as rb
from residual_bench.features import EnvInfo, channel_layout
from residual_bench.features import encoders as E
from residual_bench.features.state import NUM_DEPTHS, SEQ_LEN

# the actuated-channel count C of the RG tensors of each env (checked below)
ENV_C = {"walker2d": 24, "ant": 32}
K, S = NUM_DEPTHS, SEQ_LEN


def _sym(rng, shape):
    x = rng.standard_normal(shape).astype(np.float32)
    return jnp.asarray(0.5 * (x + np.swapaxes(x, -1, -2)))


def _spec(obs_dim, m, **tensors):
    out = {"observation": specs.Array((obs_dim,), np.float32, "observation"),
           "expert_action": specs.Array((m,), np.float32, "expert_action")}
    for k, shape in tensors.items():
        out[k] = specs.Array(shape, np.float32, k)
    return out


@pytest.mark.parametrize("env", sorted(ENV_C))
def test_tested_shapes_are_the_envs_tensor_shapes(env):
    res = rb.load_residual(f"{env}/clean", expert=lambda o: np.zeros(8))
    idx, _ = channel_layout(EnvInfo.from_env(res))
    assert len(idx) == ENV_C[env]


@pytest.mark.parametrize("env", sorted(ENV_C))
def test_fast_encoders_give_their_declared_output_shapes(env):
    c = ENV_C[env]
    rng = np.random.default_rng(0)
    cnn, seq = E.RGBandCNN(), E.RGSeqMix()
    x = _sym(rng, (3, K, c, c))
    p = cnn.init(jax.random.PRNGKey(0), x)
    assert cnn.apply(p, x).shape == (3, cnn.out)
    assert cnn.apply(p, _sym(rng, (2, 3, K, c, c))).shape == (2, 3, cnn.out)   # any leading axes
    xs = _sym(rng, (3, S, K, c, c))
    q = seq.init(jax.random.PRNGKey(0), xs)
    assert seq.apply(q, xs).shape == (3, seq.out)
    assert seq.apply(q, xs[:1]).shape == (1, seq.out)                           # the actor's batch of 1
    # through make_encoder: the flat entries followed by the embeddings
    for key, shape, out in (("rg2d", (K, c, c), cnn.out), ("rg2d_seq", (S, K, c, c), seq.out)):
        enc = E.make_encoder(_spec(10, 4, **{key: shape}))
        obs = {"observation": jnp.ones((3, 10)), "expert_action": jnp.ones((3, 4)),
               key: _sym(rng, (3,) + shape)}
        v = enc.init(jax.random.PRNGKey(1), obs)
        y = enc.apply(v, obs)
        assert y.shape == (3, 10 + 4 + out)
        np.testing.assert_array_equal(np.asarray(y[:, :10]), 1.0)               # flat entries pass through


@pytest.mark.parametrize("module,shape", [(E.RGBandCNN(), (4, K, 24, 24)), (E.RGSeqMix(), (4, S, K, 24, 24))])
def test_fast_encoders_are_deterministic_for_a_seed(module, shape):
    x = _sym(np.random.default_rng(2), shape)
    a = module.init(jax.random.PRNGKey(7), x)
    b = module.init(jax.random.PRNGKey(7), x)
    c = module.init(jax.random.PRNGKey(8), x)
    la, lb, lc = (jax.tree_util.tree_leaves(v) for v in (a, b, c))
    assert all(np.array_equal(u, w) for u, w in zip(la, lb))
    assert any(not np.array_equal(u, w) for u, w in zip(la, lc))
    np.testing.assert_array_equal(np.asarray(module.apply(a, x)), np.asarray(module.apply(b, x)))
    np.testing.assert_array_equal(np.asarray(module.apply(a, x)), np.asarray(module.apply(a, x)))


@pytest.mark.parametrize("env", sorted(ENV_C))
@pytest.mark.parametrize("kind", ["rg2d", "rg2d_seq"])
def test_fast_encoders_read_the_whole_tensor(env, kind):
    """Gradients w.r.t. the input tensor are finite and reach every depth, every
    channel row (and every step of a sequence): the encoder reads all of it."""
    c = ENV_C[env]
    module, shape = ((E.RGBandCNN(), (16, K, c, c)) if kind == "rg2d"
                     else (E.RGSeqMix(), (16, S, K, c, c)))
    x = _sym(np.random.default_rng(3), shape)
    params = module.init(jax.random.PRNGKey(0), x)
    g = np.asarray(jax.grad(lambda x: jnp.sum(module.apply(params, x)))(x))
    assert g.shape == x.shape and np.all(np.isfinite(g))
    mag = np.abs(g).sum(axis=0)                          # (K, C, C) or (S, K, C, C)
    assert np.all(mag.sum(axis=(-2, -1)) > 0)            # every depth (of every step)
    assert np.all(mag.sum(axis=tuple(range(mag.ndim - 1))) > 0)   # every column
    assert np.all(mag.sum(axis=tuple(range(mag.ndim - 2)) + (mag.ndim - 1,)) > 0)  # every row
    assert np.count_nonzero(mag) > 0.99 * mag.size
    # and the output moves when the tensor does
    assert not np.allclose(np.asarray(module.apply(params, x)), np.asarray(module.apply(params, 1.5 * x)))


@pytest.mark.parametrize("h,w,cin,band,f", [(24, 24, 4, 2, 8), (32, 32, 4, 2, 8), (7, 5, 3, 2, 4),
                                             (12, 1, 8, 2, 16), (9, 9, 2, 4, 3), (6, 6, 4, 1, 5)])
def test_band_conv_equals_lax_conv(h, w, cin, band, f):
    x = jnp.asarray(np.random.default_rng(4).standard_normal((3, h, w, cin)), jnp.float32)
    conv = E.BandConv(f, band)
    v = conv.init(jax.random.PRNGKey(5), x)
    kernel, bias = v["params"]["kernel"], v["params"]["bias"]
    assert kernel.shape == (f, band, w, cin)
    xp = jnp.pad(x, ((0, 0), (0, (-h) % band), (0, 0), (0, 0)))
    ref = jax.lax.conv_general_dilated(xp, kernel, (band, w), "VALID",
                                       dimension_numbers=("NHWC", "OHWI", "NHWC"),
                                       precision=jax.lax.Precision.HIGHEST)[:, :, 0] + bias
    y = conv.apply(v, x)
    assert y.shape == (3, -(-h // band), f)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("c", [24, 32, 6])
def test_band_cnn_is_the_cnn_written_with_lax_conv(c):
    """RGBandCNN(x) == the same CNN (same parameters) written with lax.conv on the
    channels-last tensor: two stride = kernel convolutions and a dense layer."""
    x = _sym(np.random.default_rng(6), (5, K, c, c))
    cnn = E.RGBandCNN()
    p = cnn.init(jax.random.PRNGKey(9), x)["params"]
    hi = jax.lax.Precision.HIGHEST

    def conv(z, layer, stride):
        k = p[layer]["kernel"]
        z = jnp.pad(z, ((0, 0), (0, (-z.shape[1]) % stride[0]), (0, 0), (0, 0)))
        return jax.nn.relu(jax.lax.conv_general_dilated(z, k, stride, "VALID", dimension_numbers=(
            "NHWC", "OHWI", "NHWC"), precision=hi) + p[layer]["bias"])

    z = conv(jnp.moveaxis(x, 1, -1), "BandConv_0", (2, c))        # (N, C/2, 1, 4)
    z = conv(z, "BandConv_1", (2, 1))                               # (N, C/4, 1, 16)
    ref = jax.nn.relu(jnp.dot(z.reshape(5, -1), p["Dense_0"]["kernel"], precision=hi) + p["Dense_0"]["bias"])
    np.testing.assert_allclose(np.asarray(cnn.apply({"params": p}, x)), np.asarray(ref), rtol=1e-5, atol=1e-5)


def test_dense_t_is_a_dense_layer():
    x = jnp.asarray(np.random.default_rng(7).standard_normal((6, 40)), jnp.float32)
    layer = E.DenseT(3)
    v = layer.init(jax.random.PRNGKey(0), x)
    k, b = v["params"]["kernel"], v["params"]["bias"]
    assert k.shape == (3, 40)
    np.testing.assert_allclose(np.asarray(layer.apply(v, x)), np.asarray(x) @ np.asarray(k).T + np.asarray(b),
                               rtol=1e-5, atol=1e-5)
    assert 0.5 / 40 < float(jnp.var(k)) < 2.0 / 40        # LeCun scale over the fan-in (40), as nn.Dense


def test_make_encoder_kinds():
    spec = _spec(5, 2, rg2d=(2, 6, 6), rg2d_seq=(3, 2, 6, 6))
    rng = np.random.default_rng(8)
    obs = {"observation": jnp.ones((2, 5)), "expert_action": jnp.ones((2, 2)),
           "rg2d": _sym(rng, (2, 2, 6, 6)), "rg2d_seq": _sym(rng, (2, 3, 2, 6, 6))}

    def tree(enc):
        return enc.init(jax.random.PRNGKey(0), obs)["params"], enc

    p, enc = tree(E.make_encoder(spec))                  # default: the fast encoders
    assert set(p) == {"rg2d_band_cnn", "rg2d_seq_mix"}
    assert enc.apply({"params": p}, obs).shape == (2, 5 + 2 + 32 + 32)
    p, enc = tree(E.make_encoder(spec, kind="conv"))      # the v1 encoders, parameters named as before
    assert set(p) == {"rg2d_cnn", "rg2d_bilstm"}
    assert enc.apply({"params": p}, obs).shape == (2, 5 + 2 + 64 + 64)
    p, _ = tree(E.make_encoder(spec, rg2d="conv"))
    assert set(p) == {"rg2d_cnn", "rg2d_seq_mix"}
    p, _ = tree(E.make_encoder(spec, kind="conv", rg2d_seq="mix"))
    assert set(p) == {"rg2d_cnn", "rg2d_seq_mix"}
    # equal (hashable) for equal specs: agents share one compiled update
    assert E.make_encoder(spec) == E.make_encoder(spec) and hash(E.make_encoder(spec)) == hash(E.make_encoder(spec))
    assert E.make_encoder(spec) != E.make_encoder(spec, kind="conv")
    with pytest.raises(ValueError, match="unknown encoder kind 'cnn'"):
        E.make_encoder(spec, kind="cnn")
    with pytest.raises(ValueError, match="unknown rg2d encoder 'patch'"):
        E.make_encoder(spec, rg2d="patch")
    with pytest.raises(ValueError, match="unknown rg2d_seq encoder 'lstm'"):
        E.make_encoder(spec, rg2d_seq="lstm")
    with pytest.raises(ValueError, match="'rg2d' must have 3 dimensions"):
        E.make_encoder(_spec(5, 2, rg2d=(6, 6)))
    with pytest.raises(ValueError, match="no encoder for non-flat observation keys"):
        E.make_encoder(_spec(5, 2, image=(6, 6)))


def test_sac_agent_learns_through_the_fast_encoders():
    from residual_bench.agents.sac import SACAgent, SACConfig
    from residual_bench.agents.specs import EnvironmentSpec

    obs_spec = _spec(5, 2, rg2d=(2, 6, 6), rg2d_seq=(3, 2, 6, 6))
    spec = EnvironmentSpec(obs_spec, specs.BoundedArray((2,), np.float64, -1.0, 1.0),
                           specs.Array((), np.float64), specs.BoundedArray((), np.float64, 0.0, 1.0))
    config = SACConfig(min_replay_size=40, batch_size=16, hidden_sizes=(16, 16), learning_rate=3e-3)
    agent = SACAgent(spec, config, seed=0, encoder=E.make_encoder(obs_spec))
    rng = np.random.default_rng(0)

    def obs():
        return {"observation": rng.standard_normal(5), "expert_action": rng.uniform(-1, 1, 2),
                "rg2d": np.asarray(_sym(rng, (2, 6, 6))), "rg2d_seq": np.asarray(_sym(rng, (3, 2, 6, 6)))}

    for _ in range(48):
        agent.replay.add(obs(), rng.uniform(-1, 1, 2), rng.standard_normal(), 1.0, obs())
    before = agent.learner.get_variables(["policy", "critic"])
    for _ in range(3):
        agent.learner.step()
    assert all(np.isfinite(float(v)) for v in agent.learner.metrics.values())
    after = agent.learner.get_variables(["policy", "critic"])
    for b, a in zip(before, after):
        for enc in ("rg2d_band_cnn", "rg2d_seq_mix"):
            moved = [not np.array_equal(np.asarray(u), np.asarray(w)) for u, w in
                     zip(jax.tree_util.tree_leaves(b["params"]["encoder"][enc]),
                         jax.tree_util.tree_leaves(a["params"]["encoder"][enc]))]
            assert any(moved), enc
    a = agent.select_action(obs())
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)


def test_the_bilstm_embedding_is_a_dense_layer_with_a_faster_kernel_gradient():
    """RGBiLSTM's embedding keeps nn.Dense's parameters (names, shapes, init) and its
    forward values exactly; only the kernel gradient is computed another way (g^T x,
    then transposed), equal up to float rounding."""
    import flax.linen as nn

    class PlainDense(nn.Module):      # the v1 BiLSTM as it was written, with a plain nn.Dense
        @nn.compact
        def __call__(self, x):
            s = x.shape[-4]
            x = nn.relu(nn.Dense(64)(x.reshape((-1, s, int(np.prod(x.shape[-3:]))))))
            y = nn.Bidirectional(nn.RNN(nn.OptimizedLSTMCell(32)), nn.RNN(nn.OptimizedLSTMCell(32)))(x)
            return jnp.concatenate([y[:, -1, :32], y[:, 0, 32:]], axis=-1)

    x = jnp.asarray(np.random.default_rng(10).standard_normal((4, 3, 2, 6, 6)), jnp.float32)
    new, old = E.RGBiLSTM(), PlainDense()
    pn, po = new.init(jax.random.PRNGKey(1), x), old.init(jax.random.PRNGKey(1), x)
    assert jax.tree_util.tree_structure(pn) == jax.tree_util.tree_structure(po)
    for a, b in zip(jax.tree_util.tree_leaves(pn), jax.tree_util.tree_leaves(po)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(jax.jit(new.apply)(pn, x)), np.asarray(jax.jit(old.apply)(po, x)))
    gn = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(new.apply(p, x)))))(pn)
    go = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(old.apply(p, x)))))(po)
    for a, b in zip(jax.tree_util.tree_leaves(gn), jax.tree_util.tree_leaves(go)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(gn["params"]["Dense_0"]["kernel"]))) > 0
    with pytest.raises(ValueError, match="dense layer's dot"):
        E.wide_input_dot(jnp.ones((2, 3)), jnp.ones((2, 4)), (((0,), (0,)), ((), ())))


@pytest.mark.parametrize("module", [E.RGSeqMix, E.RGBiLSTM])
def test_sequence_encoders_read_triangle_frames_as_the_full_tensors(module):
    """A replay batch of sequence frames kept as upper triangles (``Triangles``) meets the
    same parameters (names, shapes, init) and gives the same outputs and gradients as the
    full symmetric tensors, up to float32 rounding: the learner trains the same model."""
    from residual_bench.agents.replay import Triangles

    c = 6
    x = _sym(np.random.default_rng(11), (4, 3, 2, c, c))
    iu, ju = np.triu_indices(c)
    t = Triangles(x[..., iu, ju], c)
    np.testing.assert_array_equal(np.asarray(t.full()), np.asarray(x))
    m = module()
    pf, pt = m.init(jax.random.PRNGKey(2), x), m.init(jax.random.PRNGKey(2), t)
    assert jax.tree_util.tree_structure(pf) == jax.tree_util.tree_structure(pt)
    for a, b in zip(jax.tree_util.tree_leaves(pf), jax.tree_util.tree_leaves(pt)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    yf, yt = jax.jit(m.apply)(pf, x), jax.jit(m.apply)(pf, t)
    assert yf.shape == yt.shape == (4, m.out if module is E.RGSeqMix else 2 * m.hidden)
    np.testing.assert_allclose(np.asarray(yt), np.asarray(yf), rtol=1e-5, atol=1e-5)
    gf = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(m.apply(p, x)))))(pf)
    gt = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(m.apply(p, t)))))(pf)
    for a, b in zip(jax.tree_util.tree_leaves(gf), jax.tree_util.tree_leaves(gt)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)


def test_fold_triangles_gives_each_entry_both_weights():
    c = 4
    w = jnp.arange(2 * 2 * c * c, dtype=jnp.float32).reshape(2, 2 * c * c)     # (features, L C C), L = 2
    folded = np.asarray(E.fold_triangles(w, c, axis=1))
    iu, ju = np.triu_indices(c)
    full = np.asarray(w).reshape(2, 2, c, c)
    want = full[..., iu, ju] + np.where(iu != ju, full[..., ju, iu], 0)
    np.testing.assert_array_equal(folded, want.reshape(2, -1))
    np.testing.assert_array_equal(np.asarray(E.fold_triangles(w.T, c, axis=0)), folded.T)


def test_fold_triangles_gradient_is_the_plain_folds_bit_for_bit():
    """The fold's backward pass is a gather written by hand; it must be the gradient
    that autodiff of the plain gather-and-add gives (the scatter-add it replaces)."""
    c, rng = 5, np.random.default_rng(4)
    w = jnp.asarray(rng.standard_normal((3, 2 * c * c)), jnp.float32)
    iu, ju = np.triu_indices(c)

    def plain(w):
        full = w.reshape(3, 2, c * c)
        return (full[..., iu * c + ju] + jnp.where(iu != ju, full[..., ju * c + iu], 0.0)).reshape(3, -1)

    g = jnp.asarray(rng.standard_normal((3, 2 * iu.size)), jnp.float32)
    for axis, (ww, gg) in ((1, (w, g)), (0, (w.T, g.T))):
        want = jax.vjp(plain, w)[1](g)[0]
        got = jax.jit(lambda w, g: jax.vjp(lambda v: E.fold_triangles(v, c, axis=axis), w)[1](g)[0])(ww, gg)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want if axis == 1 else want.T))


def test_sac_update_on_triangle_frames_matches_the_update_on_full_frames(monkeypatch):
    """The replay hands the learner its sequence frames as triangles; two agents of one seed,
    one whose replay keeps the frames in full, reach the same parameters (float32 rounding)."""
    from residual_bench.agents.replay import Triangles
    from residual_bench.agents.sac import SACAgent, SACConfig, acting
    from residual_bench.agents.specs import EnvironmentSpec

    obs_spec = _spec(5, 2, rg2d_seq=(3, 2, 6, 6))
    spec = EnvironmentSpec(obs_spec, specs.BoundedArray((2,), np.float64, -1.0, 1.0),
                           specs.Array((), np.float64), specs.BoundedArray((), np.float64, 0.0, 1.0))
    config = SACConfig(min_replay_size=40, batch_size=16, hidden_sizes=(16, 16), learning_rate=3e-3)
    layout = acting.replay_layout

    def agent(full_frames, kind):
        if full_frames:
            monkeypatch.setattr(acting, "replay_layout", lambda s, f=False: {**layout(s, f), "symmetric": ()})
        a = SACAgent(spec, config, seed=0, encoder=E.make_encoder(obs_spec, kind=kind))
        monkeypatch.setattr(acting, "replay_layout", layout)
        rng = np.random.default_rng(3)
        for _ in range(48):
            o = {"observation": rng.standard_normal(5), "expert_action": rng.uniform(-1, 1, 2),
                 "rg2d_seq": np.asarray(_sym(rng, (3, 2, 6, 6)))}
            o2 = dict(o, rg2d_seq=np.asarray(_sym(rng, (3, 2, 6, 6))))
            a.replay.add(o, rng.uniform(-1, 1, 2), rng.standard_normal(), 1.0, o2)
        for _ in range(3):
            a.learner.step()
        return a

    for kind in ("fast", "conv"):
        tri, full = agent(False, kind), agent(True, kind)
        decoded = jax.jit(tri.replay.decoder)(tri.replay.sample_compact(4))
        assert isinstance(decoded.observation["rg2d_seq"], Triangles)
        assert not isinstance(jax.jit(full.replay.decoder)(full.replay.sample_compact(4)).observation["rg2d_seq"],
                              Triangles)
        for a, b in zip(jax.tree_util.tree_leaves(tri.learner.get_variables(["policy", "critic"])),
                        jax.tree_util.tree_leaves(full.learner.get_variables(["policy", "critic"]))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
