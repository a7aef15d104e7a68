"""Safe checkpoints: flax msgpack bytes with a sha256 file beside each.

``save(path, tree)`` writes ``path`` and ``path + ".sha256"`` (each via a
temporary file in the same folder, fsync and rename, so a crash leaves either
the old file or the new one, never half of one); ``restore(path, target)``
reads the bytes once, checks their digest against the ``.sha256`` file (or an
``expected`` digest) and only then deserialises them; a mismatch raises
:class:`ChecksumError` naming the file. msgpack holds arrays and plain
containers only: nothing is pickled, nothing executes on load.

The ``.sha256`` file is ``<hex digest>  <file name>`` (``sha256sum -c`` reads it).

Typical use::

    checkpoint.save("run/learner.msgpack", learner.save())
    learner.restore(checkpoint.restore("run/learner.msgpack", learner.save()))
    checkpoint.save("run/policy.msgpack", learner.get_variables(["policy"])[0])
"""

from __future__ import annotations

import hashlib
import os
import pickle
import tempfile

import flax.serialization


class ChecksumError(ValueError):
    """A checkpoint's bytes do not match their recorded sha256 (or it has none)."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write(path, data):
    """Write ``data`` (bytes, or str as UTF-8) to ``path`` atomically; return ``path``.

    Temp file in the same folder, fsync, mode 0644, rename: a reader never
    sees half a file and a failure leaves nothing behind.
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    return _atomic(path, lambda f: f.write(data))


def atomic_pickle(path, obj):
    """Pickle ``obj`` (protocol 5) to ``path`` atomically, as :func:`atomic_write`
    does, streaming to the temp file (no copy of a large state in memory)."""
    return _atomic(path, lambda f: pickle.dump(obj, f, protocol=5))


def _atomic(path, write):
    out = path
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-" + os.path.basename(path) + "-")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; checkpoints are shipped/shared files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out


def _sidecar(path):
    return os.fspath(path) + ".sha256"


def save(path, tree):
    """Serialise ``tree`` (flax msgpack), write it and its sha256 file; return the digest."""
    path = os.fspath(path)
    data = flax.serialization.to_bytes(tree)  # fails before anything is written
    digest = sha256_bytes(data)
    atomic_write(path, data)
    atomic_write(_sidecar(path), f"{digest}  {os.path.basename(path)}\n".encode())
    return digest


def _expected_digest(path, expected):
    if expected is not None:
        return str(expected).strip().lower()
    side = _sidecar(path)
    if not os.path.exists(side):
        raise ChecksumError(f"checkpoint {path} has no {side}")
    with open(side) as f:
        fields = f.read().split()
    if not fields or len(fields[0]) != 64:
        raise ChecksumError(f"checkpoint {path}: {side} holds no sha256 digest")
    return fields[0].lower()


def _check(path, actual, expected):
    if actual != expected:
        raise ChecksumError(f"sha256 mismatch for {path}: expected {expected}, file has {actual}")
    return actual


def verify(path, expected=None):
    """Check ``path`` against ``expected`` (or its .sha256 file); return the digest."""
    path = os.fspath(path)
    want = _expected_digest(path, expected)
    return _check(path, sha256_file(path), want)


def restore(path, target, expected=None):
    """Verify, then deserialise ``path`` into the structure of ``target``.

    The bytes are read once and the digest is computed on exactly those
    bytes, so the file cannot change between the check and the load.
    """
    path = os.fspath(path)
    want = _expected_digest(path, expected)
    with open(path, "rb") as f:
        data = f.read()
    _check(path, sha256_bytes(data), want)
    return flax.serialization.from_bytes(target, data)
