"""Safe checkpoints: flax msgpack bytes with a sha256 file beside each.

``save(path, tree)`` writes ``path`` (via a temporary file and rename) and
``path + ".sha256"``; ``restore(path, target)`` verifies the digest first and
raises ``ChecksumError`` naming the file on a mismatch. Never pickle.
"""

from __future__ import annotations

import hashlib
import os
import tempfile

import flax.serialization


class ChecksumError(ValueError):
    pass


def sha256_file(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write(path, data: bytes):
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save(path, tree):
    data = flax.serialization.to_bytes(tree)
    digest = hashlib.sha256(data).hexdigest()
    atomic_write(path, data)
    atomic_write(path + ".sha256", (digest + "\n").encode())
    return digest


def verify(path, expected=None):
    """Check ``path`` against ``expected`` (or its .sha256 file); return the digest."""
    if expected is None:
        side = path + ".sha256"
        if not os.path.exists(side):
            raise ChecksumError(f"checkpoint {path} has no {side}")
        with open(side) as f:
            expected = f.read().split()[0]
    actual = sha256_file(path)
    if actual != expected:
        raise ChecksumError(f"sha256 mismatch for {path}: expected {expected}, file has {actual}")
    return actual


def restore(path, target, expected=None):
    verify(path, expected)
    with open(path, "rb") as f:
        return flax.serialization.from_bytes(target, f.read())
