"""The platform a result was made on: the numeric stack and the CPU.

Every random draw is seeded, so on one platform a paired episode re-runs to the
same return, bit for bit. Across platforms it does not: locomotion is chaotic,
and a last-bit difference in one matmul or contact solve (another MuJoCo or
NumPy build, another CPU's vector units) can decide whether an episode falls.
Measured: the shipped walker2d expert's clean return on seed 0 is 4474.50 on
the machine it was shipped from and 4456.87 on another (MuJoCo 4.1.0, NumPy
2.4.6); a curve episode differed by 137 return points.

So results record the platform (:func:`signature`) and verification compares
it (:func:`difference`): exact where it is the same, and where it differs the
re-run returns are reported, not failed -- the hashes and identities are still
checked everywhere.

The CPU is named by its model name *and* its identity (``cpu_id``: vendor, family,
model, stepping and the vector extensions the numeric libraries dispatch on).
A virtualised CPU's model name can be as vague as "AMD EPYC": measured on
2026-12-20, two such machines (one of them family 25 model 17, with AVX-512) gave
the hopper expert 3199.48 and 3199.44 on clean seed 0 and an ant curve episode
-173.6 and -81.4 under one model name. A result recorded without ``cpu_id``
(before 2026-12-20) counts as made elsewhere everywhere.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import platform as _platform

__all__ = ["PACKAGES", "signature", "difference", "key"]

#: the packages whose version can change a trajectory's floating-point values
PACKAGES = ("mujoco", "dm-control", "numpy", "jax", "jaxlib", "flax", "optax")
#: /proc/cpuinfo flags naming the vector units a numeric library may dispatch on
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
             "avx512_vnni", "avx512_bf16", "amx_tile")
#: what :func:`difference` compares besides the packages
FIELDS = ("python", "machine", "cpu", "cpu_id")


def _cpuinfo():
    """The first processor's fields in /proc/cpuinfo (``{}`` where it cannot be read)."""
    fields = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if not line.strip():
                    break                                  # the first processor's block
                k, _, v = line.partition(":")
                fields[k.strip()] = v.strip()
    except OSError:
        pass
    return fields


def _cpu(fields):
    return fields.get("model name") or _platform.processor() or "unknown"


def _cpu_id(fields):
    """``"<vendor> family F model M stepping S; <ISA flags>"`` of the first CPU, or
    "unknown" where /proc/cpuinfo cannot be read."""
    if not fields:
        return "unknown"
    flags = set(fields.get("flags", "").split())
    return (f"{fields.get('vendor_id', '?')} family {fields.get('cpu family', '?')} model "
            f"{fields.get('model', '?')} stepping {fields.get('stepping', '?')}; "
            + " ".join(f for f in ISA_FLAGS if f in flags))


def _version(package):
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def _signature():
    cpu = _cpuinfo()
    return {"python": _platform.python_version(), "machine": _platform.machine(), "cpu": _cpu(cpu),
            "cpu_id": _cpu_id(cpu), "packages": {p: _version(p) for p in PACKAGES}}


def signature() -> dict:
    """This process's platform: Python, machine, CPU model name and identity
    (:func:`_cpu_id`) and the versions of :data:`PACKAGES` (a fresh dict)."""
    s = _signature()
    return {**s, "packages": dict(s["packages"])}


@functools.lru_cache(maxsize=1)
def key() -> str:
    """16 hex digits naming this platform: part of every cache key of expert
    returns, so a value measured elsewhere is never paired with a return made here."""
    return hashlib.sha256(json.dumps(_signature(), sort_keys=True).encode()).hexdigest()[:16]


def difference(stored, here=None) -> str | None:
    """None when ``stored`` (a :func:`signature`) is this platform (or ``here``);
    else what differs, in words ("not recorded" for a result made before
    platforms were recorded)."""
    here = signature() if here is None else here
    if not stored:
        return "platform not recorded"
    parts = []
    for k in FIELDS:
        if k not in stored:
            parts.append(f"{k} not recorded")
        elif stored.get(k) != here.get(k):
            parts.append(f"{k} {stored.get(k)!r} stored, {here.get(k)!r} here")
    sp, hp = stored.get("packages") or {}, here.get("packages") or {}
    for p in sorted(set(sp) | set(hp)):
        if sp.get(p) != hp.get(p):
            parts.append(f"{p} {sp.get(p)} stored, {hp.get(p)} here")
    return "; ".join(parts) or None
