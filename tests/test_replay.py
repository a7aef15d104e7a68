"""The compact replay returns exactly what a naive store-everything buffer returns."""

import warnings

import jax
import numpy as np
import pytest

from residual_bench.agents.replay import ReplayBuffer, ReplayMemoryError, Transition, Triangles

K, C, S = 2, 5, 4


class NaiveReplay:
    """The previous implementation's semantics: every obs and next obs stored in full."""

    def __init__(self, capacity, seed=0, float16=()):
        self.capacity, self.rng, self.float16 = capacity, np.random.default_rng(seed), set(float16)
        self.data, self.next = [], 0

    def _cast(self, obs):
        out = {}
        for k, v in obs.items():
            v = np.asarray(v)
            v = v.astype(np.float32) if v.dtype == np.float64 else v.copy()
            if k in self.float16:
                v = v.astype(np.float16).astype(np.float32)
            out[k] = v
        return out

    def add(self, o, a, r, d, o2):
        item = (self._cast(o), np.asarray(a, np.float32), np.float32(r), np.float32(d), self._cast(o2))
        if len(self.data) < self.capacity:
            self.data.append(item)
        else:
            self.data[self.next] = item
        self.next = (self.next + 1) % self.capacity

    def sample(self, n):
        idx = self.rng.integers(0, len(self.data), size=n)
        rows = [self.data[i] for i in idx]
        obs = {k: np.stack([r[0][k] for r in rows]) for k in rows[0][0]}
        nxt = {k: np.stack([r[4][k] for r in rows]) for k in rows[0][4]}
        return Transition(obs, np.stack([r[1] for r in rows]), np.array([r[2] for r in rows]),
                          np.array([r[3] for r in rows]), nxt)


def _sym(rng):
    a = rng.standard_normal((K, C, C))
    return a + np.swapaxes(a, -1, -2)


def stream(seed, n, max_episode=9, stride=3):
    """(obs, action, reward, discount, next_obs) of random episodes (1..max_episode
    steps), with a symmetric tensor, a rolling sequence of them (shifting every
    ``stride`` steps), an int scalar and signed zeros."""
    rng = np.random.default_rng(seed)
    out, t = [], 0
    while len(out) < n:
        length = int(rng.integers(1, max_episode + 1))
        seq = np.zeros((S, K, C, C))
        obs = None
        for step in range(length + 1):
            if step % stride == 1:
                seq = np.concatenate([seq[1:], _sym(rng)[None]])
            vec = rng.standard_normal(3)
            if rng.random() < 0.2:
                vec[0] = -0.0 if rng.random() < 0.5 else 0.0
            o = {"observation": vec, "rg2d": _sym(rng), "rg2d_seq": seq.copy(), "phase": np.int32(t)}
            t += 1
            if obs is not None:
                terminal = step == length and rng.random() < 0.5
                out.append((obs, rng.uniform(-1, 1, 2), float(rng.standard_normal()),
                            0.0 if terminal else 1.0, o))
            obs = o
    return out[:n]


def _assert_same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        assert np.array_equal(x.view(f"u{x.itemsize}"), y.view(f"u{y.itemsize}")), (x, y)


LAYOUT = dict(symmetric=("rg2d", "rg2d_seq"), sequences=("rg2d_seq",))


# (capacity, transitions, longest episode): wrap-around of the ring, a ring of 1 and
# 2, and short episodes that make the frame and terminal stores grow
@pytest.mark.parametrize("capacity, n, max_episode", [(7, 60, 9), (64, 40, 9), (1, 5, 9), (2, 30, 9),
                                                      (300, 900, 2), (50, 1200, 1)])
def test_matches_naive_buffer_bit_for_bit(capacity, n, max_episode):
    ref = NaiveReplay(capacity, seed=3)
    buf = ReplayBuffer(capacity, seed=3, **LAYOUT)
    for i, tr in enumerate(stream(capacity, n, max_episode=max_episode)):
        ref.add(*tr)
        buf.add(*tr)
        assert len(buf) == len(ref.data)
        if i % 29 == 4 or i == n - 1:  # sample as the ring fills and wraps
            _assert_same(buf.sample(16), ref.sample(16))


def test_compact_batches_decode_to_the_same_batch():
    ref = NaiveReplay(11, seed=5)
    buf = ReplayBuffer(11, seed=5, **LAYOUT)
    for tr in stream(1, 50):
        ref.add(*tr)
        buf.add(*tr)
    decode = jax.jit(buf.decoder)
    for _ in range(3):
        compact = buf.sample_compact(32)
        assert compact.observation["rg2d"].shape == (32, C, C, K)  # entries-major: one take
        assert compact.next_observation["rg2d_seq"].shape == (32, S, K, C * (C + 1) // 2)
        decoded = decode(compact)
        assert isinstance(decoded.observation["rg2d_seq"], Triangles)   # the encoders read it as is
        _assert_same(_full(decoded), ref.sample(32))


def _full(batch):
    """A decoded compact batch with its :class:`Triangles` expanded: what ``sample`` gives."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x.full() if isinstance(x, Triangles) else x), batch,
                                  is_leaf=lambda x: isinstance(x, Triangles))


def test_sequence_frames_are_kept_as_triangles_and_digest_as_full_frames():
    """Half the bytes per new frame, and the same digests as frames kept in full (a portable
    training state saved before frames were triangles rebuilds to its saved digest)."""
    tri = ReplayBuffer(30, seed=3, **LAYOUT)
    full = ReplayBuffer(30, seed=3, symmetric=("rg2d",), sequences=("rg2d_seq",))
    for tr in stream(6, 25):
        tri.add(*tr)
        full.add(*tr)
    fr_tri, fr_full = tri._frames[tri._names.index("['rg2d_seq']")], full._frames[full._names.index("['rg2d_seq']")]
    assert fr_tri.data.shape[1:] == (K, C * (C + 1) // 2) and fr_full.data.shape[1:] == (K, C, C)
    assert tri.nbytes < full.nbytes
    assert tri.content_digest() == full.content_digest()
    assert tri.leaf_digests() == full.leaf_digests()
    _assert_same(tri.sample(20), full.sample(20))


def test_a_buffer_pickled_before_triangle_frames_still_samples_the_same():
    import pickle

    old = ReplayBuffer(12, seed=4, **LAYOUT)
    ref = NaiveReplay(12, seed=4)
    for tr in stream(8, 30):
        old.add(*tr)
        ref.add(*tr)
    k = old._names.index("['rg2d_seq']")
    lf, fr = old._leaves[k], old._frames[k]
    fr.data = lf.expand_frames(fr.data)           # as such a buffer stored them: in full
    lf.frame_tri = False
    for attr in ("frame_tri", "frame_enc_shape", "c", "iu", "ju", "expand"):
        lf.__dict__.pop(attr, None)
    back = pickle.loads(pickle.dumps(old))
    assert not back._leaves[k].frame_tri
    _assert_same(back.sample(25), ref.sample(25))
    for tr in stream(9, 10):
        back.add(*tr)
        ref.add(*tr)
    _assert_same(back.sample(25), ref.sample(25))


@pytest.mark.parametrize("layout", [{}, LAYOUT])
def test_compact_batch_arrays_start_on_a_64_byte_boundary(layout):
    """JAX on CPU takes a jitted argument in place only when its data are 64-byte aligned
    (numpy's own allocations are 16-byte aligned, and copying ant's 67 MB sequence batch
    cost more than the update itself); the episode ends' fix-up keeps the alignment."""
    from residual_bench.agents.replay import ALIGN, aligned_empty

    buf = ReplayBuffer(13, seed=2, **layout)
    for tr in stream(3, 40, max_episode=5):
        buf.add(*tr)
    assert buf._term_owner                    # live episode ends: next observations patched in place
    for _ in range(5):
        for x in jax.tree_util.tree_leaves(buf.sample_compact(7)):
            assert x.ctypes.data % ALIGN == 0 and x.flags.c_contiguous, (x.shape, x.ctypes.data % ALIGN)
    a = aligned_empty((3, 5), np.float64)
    assert a.shape == (3, 5) and a.dtype == np.float64 and a.ctypes.data % ALIGN == 0


def test_plain_layout_and_float16():
    # no layout hints: obs once, next by index, everything else as before
    ref, buf = NaiveReplay(9, seed=1), ReplayBuffer(9, seed=1)
    ref16 = NaiveReplay(9, seed=1, float16=("rg2d", "rg2d_seq"))
    buf16 = ReplayBuffer(9, seed=1, float16=("rg2d", "rg2d_seq"), **LAYOUT)
    for tr in stream(2, 40):
        for b in (ref, buf, ref16, buf16):
            b.add(*tr)
    _assert_same(buf.sample(20), ref.sample(20))
    _assert_same(buf16.sample(20), ref16.sample(20))
    compact = buf16.sample_compact(4)
    assert compact.observation["rg2d"].dtype == np.float16
    assert compact.observation["rg2d_seq"].dtype == np.float16
    big = stream(2, 1)[0]
    big[0]["rg2d"][:] = 1e6
    with pytest.raises(ValueError, match="float16"):
        buf16.add(*big)


def test_each_observation_stored_once():
    n, cap = 300, 1000
    buf = ReplayBuffer(cap, seed=0, **LAYOUT)
    plain = ReplayBuffer(cap, seed=0)
    tr = stream(0, n, max_episode=50, stride=4)
    for x in tr:
        buf.add(*x)
        plain.add(*x)
    episodes = 1 + sum(1 for a, b in zip(tr, tr[1:]) if a[4] is not b[0])
    old = n * 2 * (3 * 4 + 4 + K * C * C * 4 + S * K * C * C * 4)
    assert plain.nbytes < 0.5 * old + episodes * (S + 1) * K * C * C * 4 * 2
    assert buf.nbytes < 0.25 * old
    assert buf._term_next == episodes - 1  # one side-store entry per episode end but the last


def test_in_place_mutation_after_add_does_not_leak():
    ref, buf = NaiveReplay(5, seed=0), ReplayBuffer(5, seed=0, **LAYOUT)
    tr = stream(4, 12, max_episode=20)
    for o, a, r, d, o2 in tr:
        ref.add(o, a, r, d, o2)
        buf.add(o, a, r, d, o2)
        o2["observation"] += 1.0  # the caller reuses its arrays: the stored copy must not change
        o2["rg2d"] *= 2.0
    _assert_same(buf.sample(40), ref.sample(40))


# (capacity and seed, stream, the transition whose next observation is made not symmetric)
NOT_SYMMETRIC = {"rg2d": (6, 2, dict(seed=5, n=20), 11), "rg2d_seq": (7, 3, dict(seed=10, n=24, stride=1), 13)}


@pytest.mark.parametrize("leaf", sorted(NOT_SYMMETRIC))
def test_a_tensor_that_is_not_symmetric_is_stored_in_full(leaf):
    """A symmetric leaf, or a sequence's new frame, that is not symmetric: the buffer warns,
    keeps that leaf (its frames) in full from then on, and returns exactly what was added."""
    cap, seed, stream_args, at = NOT_SYMMETRIC[leaf]
    ref, buf = NaiveReplay(cap, seed=seed), ReplayBuffer(cap, seed=seed, **LAYOUT)
    for i, x in enumerate(stream(**stream_args)):
        if i == at:
            bad = x[4][leaf].copy()
            if leaf == "rg2d_seq":
                bad[-1] += np.triu(np.ones((C, C)), 1)        # the sequence's newest frame
            else:
                bad += np.triu(np.ones((C, C)), 1)
            x[4][leaf] = bad
            with pytest.warns(RuntimeWarning, match="not symmetric"):
                buf.add(*x)
        else:
            buf.add(*x)
        ref.add(*x)
    _assert_same(buf.sample(30), ref.sample(30))
    _assert_same(_full(jax.jit(buf.decoder)(buf.sample_compact(30))), ref.sample(30))


def test_same_seed_same_draws():
    def draws(seed):
        buf = ReplayBuffer(8, seed=seed, **LAYOUT)
        for x in stream(0, 20):
            buf.add(*x)
        return np.concatenate([buf.sample(16).reward for _ in range(3)])

    np.testing.assert_array_equal(draws(0), draws(0))
    assert not np.array_equal(draws(0), draws(1))


def test_footprint_and_memory_check():
    spec = {"observation": np.zeros(105), "expert_action": np.zeros(8, np.float32),
            "rg2d_seq": np.zeros((8, 4, 32, 32), np.float32)}
    buf = ReplayBuffer(400_000, symmetric=("rg2d_seq",), sequences=("rg2d_seq",))
    fp = buf.footprint(spec, (8,))
    assert fp["old"] == 2 * (105 * 4 + 8 * 4 + 8 * 4 * 32 * 32 * 4) + 8 * 4 + 8
    # once: obs + expert action + 8 frame ids + one new frame per step (at most), its upper triangles
    assert fp["total"] == pytest.approx(105 * 4 + 32 + 64 + 4 * 528 * 4 + 32 + 16, rel=1e-4)
    with pytest.raises(ReplayMemoryError, match=r"KB per transition x max_replay_size 400000 = .* GB.*"
                                                r"only 1.00 GB"):
        buf.check_memory(spec, (8,), available=1e9)
    assert buf.check_memory(spec, (8,), available=1e12) == pytest.approx(fp["total"] * 400_000)
    with pytest.raises(ReplayMemoryError):
        ReplayBuffer(10_000_000, observation_spec={"x": np.zeros((64, 64, 64))}, action_shape=(1,))
    with pytest.raises(ValueError, match="symmetric"):
        ReplayBuffer(4, symmetric="rg2d")


def test_memory_check_can_be_skipped(monkeypatch):
    monkeypatch.setenv("RESIDUAL_BENCH_REPLAY_MEMORY_CHECK", "0")
    ReplayBuffer(10_000_000, observation_spec={"x": np.zeros((64, 64, 64))}, action_shape=(1,))


def test_no_warning_on_a_normal_stream():
    buf = ReplayBuffer(10, **LAYOUT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for x in stream(7, 30):
            buf.add(*x)
        buf.sample(5)


def test_triangles_say_what_they_are_when_read_as_an_array():
    t = Triangles(np.zeros((2, 3, 15), np.float32), 5)
    assert t.lead == (2, 3) and t.full().shape == (2, 3, 5, 5)
    with pytest.raises(AttributeError, match=r"upper triangles.*\.full\(\) gives the full tensors"):
        t.reshape(-1)
