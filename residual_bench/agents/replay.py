"""In-process replay: a seeded ring buffer of nested transitions (no Reverb).

Memory layout (exact: what ``sample`` returns is bit-for-bit what a buffer
storing every ``(obs, action, reward, discount, next_obs)`` in full returns)
-----------------------------------------------------------------------------
* **Each observation is stored once.** Transition ``t`` keeps its observation
  in slot ``t mod (N + 1)`` of an observation ring (``N`` = capacity); its next
  observation is slot ``t + 1`` -- the observation of transition ``t + 1``.
  ``add`` writes the next observation there right away, and when the following
  ``add`` brings a *different* observation (bitwise compare: an episode ended
  and a new one started) that stored observation -- the terminal one -- moves to
  a small side store, and transition ``t`` points at it. So a stream of
  episodes costs one observation per transition plus one per episode.
* **Symmetric tensors** (leaves named in ``symmetric``; their last two axes
  square and symmetric, like the RG tensors ``rg2d``) keep only the upper
  triangle with the diagonal: ``C (C + 1) / 2`` of the ``C * C`` entries.
  Symmetry is checked bitwise on every ``add``; a leaf that turns out not to be
  symmetric is converted back to full storage (with a warning), never corrupted.
* **Rolling sequences** (leaves named in ``sequences``, like ``rg2d_seq``: the
  last S tensors, shifted by one when a new one arrives) are stored as frames
  shared between observations: each observation keeps S frame indices, and a
  new frame is stored only when the sequence shifted (detected by comparing
  with the previous observation bitwise; anything else stores all S frames).
  A sequence leaf also named in ``symmetric`` stores each frame as upper
  triangles (frames checked bitwise as they are stored; one that is not
  symmetric converts the frames back to full, with a warning). ``sample``
  expands them; ``sample_compact`` hands them to the jitted update as
  :class:`Triangles`, which the encoders read without expanding them (half
  the bytes to gather and to read).
* **float16** (leaves named in ``float16``, opt-in): stored at half precision
  (relative rounding error <= 2**-11, values must be finite and below 65504 in
  magnitude). This is the only lossy option; it is off by default.

float64 is stored as float32; other dtypes are kept. Sampling draws positions
uniformly with replacement from the seeded generator -- the same draws, hence
the same batches, as before these layouts existed.

:meth:`ReplayBuffer.footprint` projects the bytes per transition from a spec;
built with ``observation_spec`` the buffer refuses (``ReplayMemoryError``)
a capacity whose projected size exceeds the memory available on the machine,
before anything is allocated.
"""

from __future__ import annotations

import collections
import numbers
import os
import warnings
from typing import Any, NamedTuple

import jax
import numpy as np

MEMORY_CHECK_ENV = "RESIDUAL_BENCH_REPLAY_MEMORY_CHECK"


class Transition(NamedTuple):
    observation: Any
    action: Any
    reward: Any
    discount: Any
    next_observation: Any


class ReplayMemoryError(MemoryError):
    """The replay of a run would not fit the memory available on this machine."""


def _storage_dtype(dtype):
    dtype = np.dtype(dtype)
    return np.dtype(np.float32) if dtype == np.float64 else dtype


def _bits(a):
    """A flat unsigned-integer view of ``a`` (bitwise comparisons: -0.0 != 0.0, NaN == NaN)."""
    a = np.ascontiguousarray(a).reshape(-1)
    if a.dtype.itemsize in (1, 2, 4, 8):
        return a.view(f"u{a.dtype.itemsize}")
    return a.view(np.uint8)


def _same(a, b):
    """Bitwise equality of two arrays (shape, dtype and every bit)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.nbytes <= 65536:          # small: one bytes comparison is cheapest
        return a.tobytes() == b.tobytes()
    return np.array_equal(_bits(a), _bits(b))


def _leaf_name(path):
    """The last dict key of a leaf path (what ``symmetric=`` etc. refer to), else its keystr."""
    for k in reversed(path):
        if isinstance(k, jax.tree_util.DictKey):
            return str(k.key)
    return jax.tree_util.keystr(path) or "<root>"


def _hash_header(h, dtype, shape):
    """Feed an array's dtype and shape to hash ``h`` (what precedes its bytes)."""
    h.update(f"{np.dtype(dtype).str}{tuple(int(v) for v in shape)}".encode())


def _hash_array(h, a):
    """Feed array ``a`` to hash ``h``: its dtype and shape, then its bytes (C order)."""
    a = np.ascontiguousarray(a)
    _hash_header(h, a.dtype, a.shape)
    h.update(a.tobytes())


def available_memory_bytes():
    """Memory a new allocation can use: /proc/meminfo's MemAvailable, capped by a
    cgroup (v2 or v1) limit when one is set; None where neither is readable."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    for path, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                        ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                         "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(path) as f:
                raw = f.read().strip()
            if raw == "max":
                continue
            limit = int(raw)
            with open(usage) as f:
                used = int(f.read().strip())
            if limit < 1 << 60:
                left = max(limit - used, 0)
                avail = left if avail is None else min(avail, left)
        except (OSError, ValueError):
            continue
    return avail


def _gb(n):
    return f"{n / 1e9:.2f} GB"


#: batch arrays start on this boundary: JAX on CPU then reads an argument in place
#: (zero copy) where it copies a less aligned one at every jitted call (numpy's own
#: allocations are 16-byte aligned): ~35 ms per update for ant's 67 MB
#: ``action_rg2d_seq`` batches (benchmarks/batch_ingest.py)
ALIGN = 64


def aligned_empty(shape, dtype):
    """An uninitialised C-contiguous array whose data starts on an :data:`ALIGN`-byte boundary."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.empty(n + ALIGN, np.uint8)
    off = (-raw.ctypes.data) % ALIGN
    return raw[off:off + n].view(dtype).reshape(shape)


def _take(a, idx, axis=0):
    """``a.take(idx, axis)`` (same values, bit for bit) into an :func:`aligned_empty` array."""
    idx = np.asarray(idx)
    out = aligned_empty(a.shape[:axis] + idx.shape + a.shape[axis + 1:], a.dtype)
    return a.take(idx, axis=axis, out=out, mode="clip")     # in range: clip changes nothing, 'raise' buffers


# ----------------------------------------------------------------------------
# per-leaf codecs
# ----------------------------------------------------------------------------

@jax.tree_util.register_pytree_node_class
class Triangles:
    """A compact batch's symmetric tensors as their upper triangles (with the diagonal).

    ``entries``: ``(..., C (C + 1) / 2)``, the entries of the last two axes of the
    tensors ``(..., C, C)`` in ``numpy.triu_indices(C)`` order; ``c``: C. What
    :meth:`ReplayBuffer.sample_compact` gives for a sequence leaf stored as
    triangles, decoded inside the jitted update by its :class:`BatchDecoder`; an
    encoder that reads it (``features.encoders``) sees every entry once, where
    the full tensor holds each off-diagonal entry twice. :meth:`full` expands it.
    """

    def __init__(self, entries, c):
        self.entries = entries
        self.c = int(c)

    def tree_flatten(self):
        return (self.entries,), self.c

    @classmethod
    def tree_unflatten(cls, c, children):
        return cls(children[0], c)

    @property
    def lead(self):
        """The shape before the two tensor axes."""
        return tuple(self.entries.shape[:-1])

    def astype(self, dtype):
        return Triangles(self.entries.astype(dtype), self.c)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("entries", "c"):
            raise AttributeError(name)
        raise AttributeError(
            f"'Triangles' has no attribute {name!r}: the replay hands a sequence's symmetric frames to the "
            f"jitted update as their upper triangles (.entries, shape lead + (C (C + 1) / 2,), C = .c); "
            f".full() gives the full tensors, or read the entries as features.encoders' sequence encoders do")

    def full(self):
        """The tensors ``lead + (C, C)`` (a gather; jax or numpy, as the entries are)."""
        expand = triangle_expand(self.c)
        return self.entries[..., expand].reshape(self.lead + (self.c, self.c))


def triangle_expand(c):
    """Indices into ``triu_indices(c)`` entries that give the flat symmetric ``c x c`` tensor."""
    iu, ju = np.triu_indices(c)
    pos = np.zeros((c, c), np.intp)
    pos[iu, ju] = np.arange(iu.size)
    pos[ju, iu] = np.arange(iu.size)
    return pos.reshape(-1)


class _Leaf:
    """How one observation leaf is stored.

    ``kind``: ``plain`` (the array as is), ``tri`` (upper triangle of the last two
    axes, stored entries-major: ``(ntri,) + lead``, so that expanding a batch is
    one contiguous take), or ``seq`` (S frame indices into a shared frame store;
    frames plain, or with ``frame_tri`` their upper triangles, ``frame_enc_shape``
    ``lead + (ntri,)``). ``enc_shape``: the per-observation stored shape.
    """

    frame_tri = False          # leaves pickled before frames could be triangles

    def __setstate__(self, d):
        self.__dict__.update(d)
        if self.kind == "seq" and "frame_enc_shape" not in d:
            self.frame_enc_shape = self.frame_shape      # pickled before: frames in full

    def __init__(self, name, shape, dtype, symmetric, sequence, half):
        self.name = name
        self.shape = tuple(shape)
        self.dtype = _storage_dtype(dtype)            # what sample() returns
        self.half = bool(half) and np.issubdtype(self.dtype, np.floating)
        self.store_dtype = np.dtype(np.float16) if self.half else self.dtype
        self.kind = "plain"
        if sequence and len(self.shape) >= 2 and self.shape[0] >= 1:
            self.kind = "seq"
            self.frame_tri = bool(symmetric) and len(self.shape) >= 3 and \
                self.shape[-1] == self.shape[-2] and self.shape[-1] > 1
        elif symmetric and len(self.shape) >= 2 and self.shape[-1] == self.shape[-2] and self.shape[-1] > 1:
            self.kind = "tri"
        self._setup()

    def _setup(self):
        shape = self.shape
        if self.kind == "seq":
            self.seq_len = shape[0]
            self.frame_shape = shape[1:]
            self.enc_shape = (self.seq_len,)
            self.frame_enc_shape = self.frame_shape
            if self.frame_tri:
                self._triangles(shape[-1])
                self.frame_enc_shape = shape[1:-2] + (self.iu.size,)
        elif self.kind == "tri":
            self._triangles(shape[-1])
            self.lead = shape[:-2]
            self.enc_shape = (self.iu.size,) + self.lead
        else:
            self.enc_shape = shape

    def _triangles(self, c):
        """The index tables of a C x C upper triangle: ``iu, ju`` to encode, ``expand`` to decode."""
        self.c = c
        self.iu, self.ju = np.triu_indices(c)
        self.expand = triangle_expand(c)

    # -- encoding one observation leaf -------------------------------------------
    def cast(self, x):
        x = np.asarray(x)
        if self.half:
            x32 = x.astype(self.dtype, copy=False)
            if not np.all(np.abs(x32) <= 65504.0):
                raise ValueError(f"replay: leaf {self.name} is stored as float16 but has values that are "
                                 f"not finite or exceed 65504 in magnitude (max |x| = {np.max(np.abs(x32))})")
            return x32.astype(np.float16)
        return x.astype(self.dtype)       # a copy: later in-place changes by the caller cannot leak in

    def symmetric_ok(self, x):
        return _same(x, np.swapaxes(x, -1, -2))

    def encode(self, x):
        """``x`` already cast: the per-observation stored array (seq: the frames)."""
        if self.kind == "tri":
            return np.ascontiguousarray(np.moveaxis(x[..., self.iu, self.ju], -1, 0))
        return x

    def encode_frames(self, frames):
        """Frames ``(n,) + frame_shape`` (cast) -> as the frame store keeps them."""
        if self.frame_tri:
            return np.ascontiguousarray(frames[..., self.iu, self.ju])
        return frames

    def expand_frames(self, stored):
        """Stored frames ``(n,) + frame_enc_shape`` -> ``(n,) + frame_shape`` (a take)."""
        if self.frame_tri:
            return _take(stored, self.expand, axis=stored.ndim - 1).reshape(stored.shape[:-1] + (self.c, self.c))
        return stored

    # -- decoding batches ---------------------------------------------------------
    def decode_fast(self, enc):
        """Batch of stored arrays -> the array handed to the jitted update.

        tri: ``(B, C, C) + lead`` (one contiguous take; :meth:`jit_decode`
        moves the axes back inside the jitted function, where XLA can fold the
        transpose into the encoder's own). Others: as returned by ``sample``.
        """
        if self.kind == "tri":
            b = enc.shape[0]
            out = _take(enc, self.expand, axis=1)
            return out.reshape((b, self.c, self.c) + self.lead)
        return enc

    def decode_full(self, enc):
        """Batch of stored arrays -> ``(B,) + shape`` in the leaf's dtype (the public sample)."""
        out = self.decode_fast(enc)
        if self.kind == "tri":
            nl = len(self.lead)
            out = np.ascontiguousarray(np.moveaxis(out, (1, 2), (nl + 1, nl + 2)))
        if self.half:
            out = out.astype(self.dtype)
        return out

    def jit_spec(self):
        """Hashable description of the in-jit decoding (None: nothing to do)."""
        if self.kind == "seq" and self.frame_tri:
            return ("triangles", self.c, str(self.dtype) if self.half else None)
        if self.kind == "tri" or self.half:
            return (self.kind == "tri", len(self.lead) if self.kind == "tri" else 0,
                    str(self.dtype) if self.half else None)
        return None

    def nbytes_per_obs(self):
        return int(np.prod(self.enc_shape, dtype=np.int64)) * (8 if self.kind == "seq" else
                                                             self.store_dtype.itemsize)

    def nbytes_per_frame(self):
        return int(np.prod(self.frame_enc_shape, dtype=np.int64)) * self.store_dtype.itemsize


def _jit_decode_leaf(x, spec):
    import jax.numpy as jnp

    if spec[0] == "triangles":
        _, c, dtype = spec
        return Triangles(x if dtype is None else x.astype(dtype), c)
    tri, nl, dtype = spec
    if tri:
        x = jnp.moveaxis(x, (1, 2), (nl + 1, nl + 2))
    if dtype is not None:
        x = x.astype(dtype)
    return x


class BatchDecoder:
    """In-jit decoding of :meth:`ReplayBuffer.sample_compact` batches (hashable).

    ``decoder(batch)`` inside a jitted function turns a compact batch into the
    batch ``sample`` returns (same values, bit for bit), but for sequences stored
    as triangles, which it leaves as :class:`Triangles` (``.full()`` is what
    ``sample`` returns).
    """

    def __init__(self, treedef, specs):
        self.treedef = treedef
        self.specs = tuple(specs)

    @property
    def identity(self):
        return all(s is None for s in self.specs)

    def _key(self):
        return (self.treedef, self.specs)

    def __eq__(self, other):
        return isinstance(other, BatchDecoder) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    def decode_obs(self, obs):
        leaves = self.treedef.flatten_up_to(obs)
        return self.treedef.unflatten([x if s is None else _jit_decode_leaf(x, s)
                                       for x, s in zip(leaves, self.specs)])

    def __call__(self, batch):
        if self.identity:
            return batch
        return batch._replace(observation=self.decode_obs(batch.observation),
                              next_observation=self.decode_obs(batch.next_observation))


# ----------------------------------------------------------------------------
# stores
# ----------------------------------------------------------------------------

class _Frames:
    """A growable ring of frames with monotonically increasing ids (one per seq leaf)."""

    def __init__(self, leaf, size):
        self.leaf = leaf
        self.size = int(size)
        self.data = np.zeros((self.size,) + leaf.frame_enc_shape, leaf.store_dtype)
        self.next_id = 0

    def alloc(self, frames, oldest_live):
        """Store ``frames`` (n, *frame_enc_shape); returns their ids. ``oldest_live``:
        the smallest id any live observation may still reference."""
        n = frames.shape[0]
        while self.next_id + n - self.size > oldest_live:
            self._grow(oldest_live)
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.data[ids % self.size] = frames
        self.next_id += n
        return ids

    def _grow(self, oldest_live):
        new_size = 2 * self.size
        new = np.zeros((new_size,) + self.data.shape[1:], self.data.dtype)
        live = np.arange(max(oldest_live, self.next_id - self.size, 0), self.next_id, dtype=np.int64)
        new[live % new_size] = self.data[live % self.size]
        self.data, self.size = new, new_size

    def gather(self, ids):
        return _take(self.data, ids % self.size)

    @property
    def nbytes_used(self):
        return min(self.next_id, self.size) * int(np.prod(self.data.shape[1:], dtype=np.int64)) * \
            self.data.dtype.itemsize


class _ObsStore:
    """``size`` observation slots: one array per leaf (seq leaves: frame ids)."""

    def __init__(self, leaves, size):
        self.leaves = leaves
        self.size = int(size)
        self.arrays = [self._alloc(lf, self.size) for lf in leaves]

    @staticmethod
    def _alloc(lf, n):
        if lf.kind == "seq":
            return np.zeros((n,) + lf.enc_shape, np.int64)
        return np.zeros((n,) + lf.enc_shape, lf.store_dtype)

    def write(self, slot, stored):
        for arr, x in zip(self.arrays, stored):
            arr[slot] = x

    def read(self, slot):
        return [arr[slot].copy() for arr in self.arrays]

    def gather(self, slots):
        return [_take(arr, slots) for arr in self.arrays]

    def resize(self, new_size, live_ids):
        """Reallocate with ``new_size`` slots keeping entries ``live_ids`` (slot = id mod size)."""
        new = [self._alloc(lf, new_size) for lf in self.leaves]
        for n, a in zip(new, self.arrays):
            n[live_ids % new_size] = a[live_ids % self.size]
        self.arrays, self.size = new, int(new_size)


# ----------------------------------------------------------------------------
# the buffer
# ----------------------------------------------------------------------------

class ReplayBuffer:
    """Uniform sampling from a fixed-capacity ring buffer.

    ``add(obs, action, reward, discount, next_obs)`` stores one transition
    (observations may be nested dicts of arrays); ``sample(batch_size)`` draws
    indices uniformly with replacement from the seeded generator and returns a
    :class:`Transition` of arrays with a leading batch axis, observations with
    the structure of the first one added. float64 is stored as float32; other
    dtypes are kept.

    The observation structure is flattened once, at the first ``add``; later
    transitions must have the same structure and leaf shapes (checked: a
    mismatch raises ``ValueError`` naming the leaf).

    Storage (see the module docstring): every observation once, next
    observations by index; ``symmetric``, ``sequences`` and ``float16`` name
    leaves (by their dict key, e.g. ``"rg2d"``) to store as an upper triangle,
    as shared frames of a rolling sequence, or at half precision.
    ``observation_spec`` (the observation spec tree) and ``action_shape``
    enable the memory check at construction: :meth:`footprint` bytes per
    transition times the capacity must fit :func:`available_memory_bytes`, or
    ``ReplayMemoryError`` says by how much it does not (set the environment
    variable ``RESIDUAL_BENCH_REPLAY_MEMORY_CHECK=0`` to skip the check).
    """

    def __init__(self, capacity, seed=0, symmetric=(), sequences=(), float16=(), observation_spec=None,
                 action_shape=None):
        if isinstance(capacity, bool) or not isinstance(capacity, numbers.Integral) or capacity < 1:
            raise ValueError(f"replay capacity must be a positive int, got {capacity!r}")
        for what, v in (("symmetric", symmetric), ("sequences", sequences), ("float16", float16)):
            if isinstance(v, str) or not all(isinstance(k, str) for k in v):
                raise ValueError(f"replay {what} must be a sequence of leaf names, got {v!r}")
        self.capacity = int(capacity)
        self._rng = np.random.default_rng(seed)
        self._symmetric = frozenset(symmetric)
        self._sequences = frozenset(sequences)
        self._float16 = frozenset(float16)
        self._obs_def = None      # treedef of one observation
        self._leaves = None       # list of _Leaf
        self._names = None        # leaf paths, for error messages
        self._count = 0           # transitions ever added
        self._size = 0
        self._decoder = None
        if observation_spec is not None:
            self.check_memory(observation_spec, action_shape)

    # -- sizes -----------------------------------------------------------------
    def __len__(self):
        return self._size

    # -- snapshots (pickling) -------------------------------------------------------
    _FIXED = (("_action", 0), ("_reward", 0), ("_discount", 0), ("_boundary", -1))

    def __getstate__(self):
        """Pickled with only the slots in use while the ring has not wrapped
        (a snapshot at 25k of a 100k-capacity run holds 25k transitions, not 100k)."""
        d = dict(self.__dict__)
        if self._leaves is not None and self._count < self.capacity:
            n = self._count
            main = object.__new__(_ObsStore)
            main.__dict__.update(self._main.__dict__, arrays=[a[:n + 1] for a in self._main.arrays])
            d["_main"] = main
            for name, _ in self._FIXED:
                d[name] = d[name][:n]
            d["_trimmed"] = True
        return d

    def __setstate__(self, d):
        trimmed = d.pop("_trimmed", False)
        self.__dict__.update(d)
        if trimmed:         # back to full size; np.zeros leaves the unused pages unallocated
            def padded(a, rows, fill):
                new = np.zeros((rows,) + a.shape[1:], a.dtype)
                if fill:
                    new[a.shape[0]:] = fill
                new[:a.shape[0]] = a
                return new

            self._main.arrays = [padded(a, self._main.size, 0) for a in self._main.arrays]
            for name, fill in self._FIXED:
                setattr(self, name, padded(getattr(self, name), self.capacity, fill))

    # -- what a portable training state keeps (protocol/portable.py) -------------------
    def record(self):
        """``(actions, rewards, discounts)`` of every transition added, as stored
        (float32 where given float64), in the order added; ValueError once the ring
        has wrapped (the oldest ones are gone)."""
        self._check_unwrapped("the oldest are gone, so the record is incomplete")
        n = self._count
        if n == 0:
            return np.zeros((0,), np.float32), np.zeros((0,), np.float32), np.zeros((0,), np.float32)
        return self._action[:n].copy(), self._reward[:n].copy(), self._discount[:n].copy()

    def content_digest(self):
        """sha256 (hex) of everything stored -- observations in their stored layout,
        actions, rewards, discounts, episode ends, the sampler's generator -- over
        the slots in use: two buffers fed the same adds from the same seed have the
        same digest, and one changed bit changes it. ValueError once the ring has
        wrapped (see :meth:`record`)."""
        import hashlib
        import json

        self._check_unwrapped("its digest covers unwrapped buffers only")
        h = hashlib.sha256()
        n = self._count
        h.update(json.dumps([n, self.capacity, self._rng.bit_generator.state], sort_keys=True).encode())
        if self._leaves is None:
            return h.hexdigest()
        h.update(json.dumps([[lf.name, lf.kind, list(lf.shape)] for lf in self._leaves]).encode())
        for a in self._main.arrays:
            _hash_array(h, a[:n + 1])
        for a in self._term.arrays:
            _hash_array(h, a)
        h.update(json.dumps([self._term_next, self._term.size, list(map(list, self._term_owner))]).encode())
        for k in sorted(self._frames):
            fr = self._frames[k]
            h.update(json.dumps([k, fr.next_id, fr.size]).encode())
            self._hash_frames(h, k)
        for a in (self._action, self._reward, self._discount, self._boundary):
            _hash_array(h, a[:n])
        return h.hexdigest()

    def leaf_digests(self):
        """``{leaf path: sha256 hex}`` of each observation leaf's stored content (its
        slots in use, its terminal observations and, for a sequence leaf, its frames):
        where two :meth:`content_digest` differ, which observations do (a portable
        state's rebuild names them). ``{}`` before the first add; ValueError once
        the ring has wrapped."""
        import hashlib

        self._check_unwrapped("its digests cover unwrapped buffers only")
        if self._leaves is None:
            return {}
        n, out = self._count, {}
        for i, lf in enumerate(self._leaves):
            h = hashlib.sha256()
            for a in (self._main.arrays[i][:n + 1], self._term.arrays[i]):
                _hash_array(h, a)
            if i in self._frames:
                self._hash_frames(h, i)
            out[self._names[i]] = h.hexdigest()
        return out

    def _hash_frames(self, h, k):
        """Feed seq leaf ``k``'s stored frames to ``h`` as full frames (in chunks): a
        digest does not depend on whether the frames are kept as triangles."""
        fr, lf = self._frames[k], self._leaves[k]
        data = fr.data[:min(fr.next_id, fr.size)]
        if not lf.frame_tri:
            _hash_array(h, data)
            return
        _hash_header(h, data.dtype, (data.shape[0],) + lf.frame_shape)
        for s in range(0, data.shape[0], 1024):
            h.update(np.ascontiguousarray(lf.expand_frames(data[s:s + 1024])).tobytes())

    def _check_unwrapped(self, why):
        """ValueError (``why`` says what is lost) once more transitions were added than the ring holds."""
        if self._count > self.capacity:
            raise ValueError(f"replay: {self._count} transitions were added to a ring of {self.capacity}; {why}")

    @property
    def added(self):
        """Transitions ever added (``len`` stops growing at the capacity)."""
        return self._count

    @property
    def observation_structure(self):
        """The treedef of stored observations (None before the first add)."""
        return self._obs_def

    def _make_leaves(self, paths_and_shapes):
        return [_Leaf(name, shape, dtype, name in self._symmetric, name in self._sequences,
                      name in self._float16) for name, shape, dtype in paths_and_shapes]

    def footprint(self, observation_spec, action_shape=None, frames_per_step=1.0):
        """Projected bytes per stored transition for ``observation_spec`` (a tree of
        arrays or ``dm_env`` specs), as ``{"total", "old", "by_leaf", ...}``.

        ``total`` counts the observation once (upper triangles, float16 where
        configured), ``frames_per_step`` new frames per transition for each
        rolling-sequence leaf (1 is the most a shifting sequence needs; an
        episode start stores all S frames, not counted), the action, reward,
        discount and index. ``old``: what storing obs and next obs in full costs.
        """
        leaves = jax.tree_util.tree_flatten_with_path(observation_spec)[0]
        info = [(_leaf_name(p), tuple(s.shape), getattr(s, "dtype", np.float32)) for p, s in leaves]
        act = int(np.prod(action_shape, dtype=np.int64)) * 4 if action_shape is not None else 0
        by_leaf, old = {}, 0
        for lf in self._make_leaves(info):
            b = lf.nbytes_per_obs()
            if lf.kind == "seq":
                b += frames_per_step * lf.nbytes_per_frame()
            by_leaf[lf.name] = b
            old += 2 * int(np.prod(lf.shape, dtype=np.int64)) * lf.dtype.itemsize
        fixed = act + 4 + 4 + 8       # action, reward, discount, terminal index
        total = sum(by_leaf.values()) * (self.capacity + 1) / self.capacity + fixed
        return {"total": float(total), "old": float(old + act + 8), "by_leaf": by_leaf, "fixed": fixed}

    def check_memory(self, observation_spec, action_shape=None, available=None):
        """Raise ``ReplayMemoryError`` if capacity x bytes per transition exceeds the
        available memory (``available`` bytes; measured when None). Returns the
        projected total in bytes."""
        fp = self.footprint(observation_spec, action_shape)
        need = fp["total"] * self.capacity
        if os.environ.get(MEMORY_CHECK_ENV, "1") == "0":
            return need
        if available is None:
            available = available_memory_bytes()
        if available is not None and need > available:
            parts = ", ".join(f"{k} {v / 1e3:.1f} KB" for k, v in fp["by_leaf"].items())
            raise ReplayMemoryError(
                f"replay would need {fp['total'] / 1e3:.1f} KB per transition x max_replay_size "
                f"{self.capacity} = {_gb(need)}, but only {_gb(available)} of memory is available "
                f"on this machine (per-observation leaves: {parts}; action/reward/discount/index "
                f"{fp['fixed']} B). Lower max_replay_size, store the tensor blocks as float16 "
                f"(SACConfig.replay_float16=True), or free memory; {MEMORY_CHECK_ENV}=0 skips this check.")
        return need

    @property
    def nbytes(self):
        """Bytes of replay storage written so far (slots in use, frames, side store)."""
        if self._leaves is None:
            return 0
        slots = min(self._count + 1, self._main.size)
        per_slot = sum(a[0].nbytes for a in self._main.arrays)
        term = sum(a[0].nbytes for a in self._term.arrays) * min(self._term_next, self._term.size)
        frames = sum(f.nbytes_used for f in self._frames.values())
        fixed = sum(a.nbytes for a in (self._action[:1], self._reward[:1], self._discount[:1],
                                       self._boundary[:1])) * min(self._count, self.capacity)
        return int(slots * per_slot + term + frames + fixed)

    # -- allocation ---------------------------------------------------------------
    def _allocate(self, observation, obs_leaves, action):
        paths = jax.tree_util.tree_flatten_with_path(observation)[0]
        self._names = [jax.tree_util.keystr(p) or "<root>" for p, _ in paths]
        info = [(_leaf_name(p), np.shape(x), np.asarray(x).dtype) for (p, _), x in zip(paths, obs_leaves)]
        self._leaves = self._make_leaves(info)
        cap = self.capacity
        self._main = _ObsStore(self._leaves, cap + 1)          # slot t mod (N+1)
        self._term = _ObsStore(self._leaves, min(16, cap))     # terminal observations, ids mod size
        self._term_next = 0
        self._term_owner = collections.deque()                 # (terminal id, transition number)
        self._frames = {k: _Frames(lf, max(4 * lf.seq_len, min(1024, 4 * lf.seq_len * cap)))
                        for k, lf in enumerate(self._leaves) if lf.kind == "seq"}
        self._action = np.zeros((cap,) + action.shape, _storage_dtype(action.dtype))
        self._reward = np.zeros((cap,), np.float32)
        self._discount = np.zeros((cap,), np.float32)
        self._boundary = np.full((cap,), -1, np.int64)         # terminal id of next obs, -1: slot t+1
        self._pending = None                                   # cast leaves of the obs in slot count
        self._pending_stored = None
        self._decoder = BatchDecoder(self._obs_def, [lf.jit_spec() for lf in self._leaves])
        self._update_flags()

    def _update_flags(self):
        self._has_tri = any(lf.kind == "tri" for lf in self._leaves)
        self._plain = all(lf.kind == "plain" and not lf.half for lf in self._leaves)

    @property
    def decoder(self):
        """The :class:`BatchDecoder` for :meth:`sample_compact` batches (None before the first add)."""
        return self._decoder

    # -- checking ------------------------------------------------------------------
    def _flatten(self, obs, what):
        leaves, treedef = jax.tree_util.tree_flatten(obs)
        if self._obs_def is not None and treedef != self._obs_def:
            raise ValueError(f"replay: {what} has structure {treedef}, expected {self._obs_def} "
                             "(the structure of the first observation added)")
        return leaves, treedef

    def _cast_all(self, leaves, what):
        out = []
        for lf, x in zip(self._leaves, leaves):
            x = np.asarray(x)
            if x.shape != lf.shape:
                k = len(out)
                raise ValueError(f"replay: {what} leaf {self._names[k]} has shape {x.shape}, "
                                 f"expected {lf.shape}")
            # a copy: later in-place changes by the caller cannot leak in
            out.append(lf.cast(x) if lf.half else x.astype(lf.dtype))
        return out

    # -- seq frames -------------------------------------------------------------------
    def _oldest_live_frame(self, k):
        """Smallest frame id of seq leaf ``k`` any live observation may reference."""
        if self._count == 0:
            return 0          # nothing was ever evicted: every id allocated so far is live
        t_old = max(0, self._count - self.capacity)
        return int(self._main.arrays[k][t_old % self._main.size][0])

    def _frame_ids(self, k, x, prev_x, prev_ids):
        """Frame ids for seq leaf ``k`` with (cast) value ``x``, given the observation
        it follows (``prev_x``, ``prev_ids``; None for an episode start)."""
        if prev_x is not None:
            if _same(x, prev_x):
                return prev_ids
            if x.shape[0] > 1 and _same(x[:-1], prev_x[1:]):
                new = self._store_frames(k, x[-1:])
                return np.concatenate([prev_ids[1:], new])
        return self._store_frames(k, x)

    def _store_frames(self, k, frames):
        lf = self._leaves[k]
        if lf.frame_tri and not lf.symmetric_ok(frames):
            self._demote_frames(k)
        return self._frames[k].alloc(lf.encode_frames(frames), self._oldest_live_frame(k))

    def _stored(self, cast, prev_cast=None, prev_stored=None):
        if self._plain:
            return cast
        out = []
        for k, (lf, x) in enumerate(zip(self._leaves, cast)):
            if lf.kind == "seq":
                out.append(self._frame_ids(k, x, None if prev_cast is None else prev_cast[k],
                                           None if prev_stored is None else prev_stored[k]))
            else:
                out.append(lf.encode(x))
        return out

    # -- symmetric leaves that are not ----------------------------------------------------
    def _demote(self, k):
        """Leaf ``k`` was stored as an upper triangle and an observation is not
        symmetric: convert every stored entry to full storage (exactly)."""
        lf = self._leaves[k]
        warnings.warn(f"replay: leaf {self._names[k]} is not symmetric; storing it in full from now on",
                      RuntimeWarning, stacklevel=3)

        def full(enc_rows):
            out = enc_rows.take(lf.expand, axis=1).reshape((enc_rows.shape[0], lf.c, lf.c) + lf.lead)
            return np.moveaxis(out, (1, 2), (len(lf.lead) + 1, len(lf.lead) + 2))

        for store in (self._main, self._term):
            old = store.arrays[k]
            new = np.zeros((store.size,) + lf.shape, lf.store_dtype)
            for s in range(0, store.size, 4096):
                new[s:s + 4096] = full(old[s:s + 4096])
            store.arrays[k] = new
        if self._pending_stored is not None:
            self._pending_stored[k] = self._pending[k].copy()
        lf.kind = "plain"
        lf._setup()
        self._decoder = BatchDecoder(self._obs_def, [x.jit_spec() for x in self._leaves])
        self._update_flags()

    def _demote_frames(self, k):
        """Seq leaf ``k`` keeps its frames as triangles and a frame is not symmetric:
        expand every stored frame (exactly) and keep them in full from now on."""
        lf, fr = self._leaves[k], self._frames[k]
        warnings.warn(f"replay: leaf {self._names[k]} has a frame that is not symmetric; storing its "
                      "frames in full from now on", RuntimeWarning, stacklevel=4)
        new = np.zeros((fr.size,) + lf.frame_shape, fr.data.dtype)
        for s in range(0, fr.size, 1024):
            new[s:s + 1024] = lf.expand_frames(fr.data[s:s + 1024])
        fr.data = new
        lf.frame_tri = False
        lf._setup()
        self._decoder = BatchDecoder(self._obs_def, [x.jit_spec() for x in self._leaves])

    # -- adding ----------------------------------------------------------------------
    def add(self, observation, action, reward, discount, next_observation):
        obs, treedef = self._flatten(observation, "observation")
        nxt, next_def = self._flatten(next_observation, "next_observation")
        action = np.asarray(action)
        first = self._obs_def is None
        if first:
            if next_def != treedef:
                raise ValueError(f"replay: next_observation has structure {next_def}, "
                                 f"observation has {treedef}")
            obs = [np.asarray(x) for x in obs]
            if action.dtype == object:
                raise ValueError(f"replay: action must be a numeric array, got {action!r}")
            self._obs_def = treedef
            self._allocate(observation, obs, action)
        o = self._cast_all(obs, "observation")
        o2 = self._cast_all(nxt, "next_observation")
        if action.shape != self._action.shape[1:]:
            raise ValueError(f"replay: action has shape {action.shape}, expected {self._action.shape[1:]}")
        if self._has_tri:
            for k, lf in enumerate(self._leaves):
                if lf.kind == "tri" and not (lf.symmetric_ok(o[k]) and lf.symmetric_ok(o2[k])):
                    self._demote(k)
        # -- validated: from here on nothing raises ---------------------------------------
        t, cap, main = self._count, self.capacity, self._main
        pending = self._pending
        continuing = pending is not None
        if continuing:
            for a, b in zip(o, pending):
                if not _same(a, b):
                    continuing = False
                    break
        if continuing:
            o_stored = self._pending_stored      # already in slot t
        else:
            if self._pending is not None and cap > 1:
                self._push_terminal(t - 1)       # the terminal obs of transition t-1
            o_stored = self._stored(o)
            main.write(t % main.size, o_stored)
        o2_stored = self._stored(o2, o, o_stored)
        main.write((t + 1) % main.size, o2_stored)
        p = t % cap
        self._action[p] = action
        self._reward[p] = reward
        self._discount[p] = discount
        self._boundary[p] = -1
        self._pending, self._pending_stored = o2, o2_stored
        self._count = t + 1
        self._size = min(self._count, cap)

    def _push_terminal(self, owner):
        """Move slot ``owner + 1`` (the next obs of transition ``owner``) to the side store."""
        live_from = self._count + 1 - self.capacity   # transitions live after this add
        q = self._term_owner
        while q and q[0][1] < live_from:
            q.popleft()
        term = self._term
        if len(q) >= term.size:
            lo = q[0][0] if q else self._term_next
            term.resize(min(2 * term.size, self.capacity), np.arange(lo, self._term_next, dtype=np.int64))
        tid = self._term_next
        term.write(tid % term.size, self._main.read((owner + 1) % self._main.size))
        q.append((tid, owner))
        self._term_next = tid + 1
        self._boundary[owner % self.capacity] = tid

    # -- sampling ------------------------------------------------------------------------
    def _draw(self, batch_size):
        if isinstance(batch_size, bool) or not isinstance(batch_size, numbers.Integral) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self._rng.integers(0, self._size, size=batch_size)

    def _gather_stored(self, idx):
        """Per-leaf stored arrays of the observations and next observations at positions idx."""
        cap, m = self.capacity, self._main.size
        if self._count <= cap:       # not wrapped yet: position = transition number < m - 1
            obs = self._main.gather(idx)
            nxt = self._main.gather(idx + 1)
        else:
            base = self._count - cap
            t = base + (idx - base) % cap
            obs = self._main.gather(t % m)
            nxt = self._main.gather((t + 1) % m)
        if not self._term_owner:     # no live episode end: every next obs is in the ring
            return obs, nxt
        tid = self._boundary.take(idx)
        rows = (tid >= 0).nonzero()[0]
        if rows.size:
            term = self._term.gather(tid[rows] % self._term.size)
            for a, b in zip(nxt, term):
                a[rows] = b
        return obs, nxt

    def _frames_of(self, k, ids, full):
        """The sequences of frame ids ``ids (B, S)``: ``(B,) + shape``, or with
        triangle frames and not ``full`` the stored ``(B, S) + frame_enc_shape``."""
        lf = self._leaves[k]
        fr = self._frames[k].gather(ids.reshape(-1))
        if full:
            fr = lf.expand_frames(fr)
        return fr.reshape(ids.shape + fr.shape[1:])

    def _finish(self, stored, full):
        if self._plain:
            return self._obs_def.unflatten(stored)
        out = []
        for k, (lf, x) in enumerate(zip(self._leaves, stored)):
            if lf.kind == "seq":
                x = self._frames_of(k, x, full)
                out.append(x.astype(lf.dtype) if (full and lf.half) else x)
            else:
                out.append(lf.decode_full(x) if full else lf.decode_fast(x))
        return self._obs_def.unflatten(out)

    def _sample(self, batch_size, full):
        idx = self._draw(batch_size)
        obs, nxt = self._gather_stored(idx)
        # ndarray.take is several times faster than fancy indexing for row gathers
        return Transition(self._finish(obs, full), _take(self._action, idx), _take(self._reward, idx),
                          _take(self._discount, idx), self._finish(nxt, full))

    def sample(self, batch_size):
        """A :class:`Transition` batch of ``batch_size`` uniformly drawn transitions."""
        return self._sample(batch_size, full=True)

    def sample_compact(self, batch_size):
        """Like :meth:`sample` (same draws from the generator), but symmetric leaves come
        as ``(B, C, C) + lead``, sequences kept as triangles as their stored entries
        ``(B, S) + lead + (ntri,)``, and float16 leaves stay float16:
        ``self.decoder(batch)`` inside a jitted function gives exactly what ``sample``
        would have returned (sequences as :class:`Triangles`, whose ``full()`` it is)."""
        return self._sample(batch_size, full=False)
