"""The protocol's constants as versioned data: ``tasks/v<N>/protocol.toml``.

A benchmark version is a folder of data: the task tables (``<env>.toml``),
the mixtures and suites (``suites.toml``) and the protocol (this module's
``protocol.toml``): environments, mixtures, eval suites, eval-seed base,
alpha, the standard residual SAC config, the budgets and the calibration
bounds. A new benchmark version is therefore a data change::

    from residual_bench.benchmark import protocol
    P = protocol()              # the default (latest) version
    P.budget("quick").train_steps
    protocol("v1").alpha

Published versions never change in place (a test pins each one's
fingerprint, :func:`protocol_fingerprint`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
import tomllib

from residual_bench._resources import data_dir

PROTOCOL_FILE = "protocol.toml"

_TOP_KEYS = {"envs", "mixtures", "default_mixtures", "eval_suites", "eval_seed_base", "alpha",
             "max_replay_floor", "residual_sac", "encoders", "budgets", "calibration"}
#: the residual's tensor-block encoders when a version's protocol has no
#: [encoders] table (v1's): the CNN over K x C x C and the BiLSTM over sequences
DEFAULT_ENCODERS = {"rg2d": "conv", "rg2d_seq": "bilstm"}
_BUDGET_KEYS = {"train_steps", "train_seeds", "eval_episodes", "min_replay_size", "purpose", "suites"}
_CALIBRATION_KEYS = {"min_drop", "max_drop", "min_recovery", "min_transition_drop"}


@dataclasses.dataclass(frozen=True)
class Budget:
    """A named training/evaluation profile of one benchmark version."""

    name: str
    train_steps: int
    train_seeds: tuple
    eval_episodes: int
    suites: tuple = ("eval-fixed", "eval-ramp", "eval-switch")
    min_replay_size: int = 1000
    eval_seed_base: int = 10_000
    purpose: str = ""

    @property
    def eval_seeds(self):
        return tuple(self.eval_seed_base + i for i in range(self.eval_episodes))

    @property
    def is_pipeline_check(self):
        """True for budgets at which residuals are not expected to learn (``smoke``)."""
        return self.name == "smoke"


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One version's protocol constants (see the module docstring)."""

    version: str
    envs: tuple
    mixtures: tuple
    default_mixtures: tuple
    eval_suites: tuple
    eval_seed_base: int
    alpha: float
    residual_sac: dict = dataclasses.field(hash=False)
    budgets: dict = dataclasses.field(hash=False)
    calibration: dict = dataclasses.field(hash=False)
    max_replay_floor: int = 1000
    encoders: dict = dataclasses.field(hash=False, default_factory=lambda: dict(DEFAULT_ENCODERS))

    def budget(self, name):
        """The :class:`Budget` called ``name`` (a Budget is returned as is)."""
        if isinstance(name, Budget):
            return name
        if name not in self.budgets:
            raise ValueError(f"unknown budget {name!r} in benchmark {self.version}; "
                             f"allowed: {list(self.budgets)}")
        return self.budgets[name]


def _tasks_root():
    return data_dir("tasks")


def versions():
    """The benchmark versions shipped, oldest first: ``["v1", "v2", ...]``."""
    root = _tasks_root()
    nums = sorted(int(p.name[1:]) for p in root.iterdir()
                  if p.is_dir() and re.fullmatch(r"v\d+", p.name) and (p / PROTOCOL_FILE).is_file())
    if not nums:
        raise FileNotFoundError(f"no benchmark version with a {PROTOCOL_FILE} under {root}")
    return [f"v{n}" for n in nums]


def default_version():
    """The version an unversioned request means: the latest."""
    return versions()[-1]


def normalize_version(version=None):
    """``None`` -> the default; ``1`` / ``"1"`` / ``"v1"`` -> ``"v1"``; else ValueError."""
    if version is None:
        return default_version()
    if isinstance(version, bool):
        raise ValueError(f"benchmark version must be like 'v1', got {version!r}")
    text = str(version)
    if not re.fullmatch(r"v?\d+", text):
        raise ValueError(f"benchmark version must be like 'v1', got {version!r}; "
                         f"allowed: {versions()}")
    v = "v" + text.lstrip("v")
    if v not in versions():
        raise ValueError(f"unknown benchmark version {version!r}; allowed: {versions()}")
    return v


def _err(where, key, got, allowed):
    return ValueError(f"{where}: {key} = {got!r}; {allowed}")


def _check_keys(table, allowed, where):
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {where}; allowed: {sorted(allowed)}")


def _names(t, key, where):
    v = t.get(key)
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v) \
            or len(set(v)) != len(v):
        raise _err(where, key, v, "expected a non-empty list of distinct names")
    return tuple(v)


def _positive_int(v, where, key, minimum=1):
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise _err(where, key, v, f"expected an integer >= {minimum}")
    return v


def _fraction(v, where, key):
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
        raise _err(where, key, v, "expected a number in [0, 1]")
    return float(v)


@functools.lru_cache(maxsize=None)
def _raw(version):
    path = _tasks_root() / version / PROTOCOL_FILE
    with open(path, "rb") as f:
        try:
            return tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from None


@functools.lru_cache(maxsize=None)
def _protocol(version):
    t = _raw(version)
    where = f"tasks/{version}/{PROTOCOL_FILE}"
    _check_keys(t, _TOP_KEYS, where)
    missing = sorted(_TOP_KEYS - {"max_replay_floor", "calibration", "encoders"} - set(t))
    if missing:
        raise ValueError(f"{where} is missing {missing}")
    envs = _names(t, "envs", where)
    mixtures = _names(t, "mixtures", where)
    default_mixtures = _names(t, "default_mixtures", where)
    bad = [m for m in default_mixtures if m not in mixtures]
    if bad:
        raise _err(where, "default_mixtures", bad, f"each must be one of mixtures {list(mixtures)}")
    suites = _names(t, "eval_suites", where)
    base = _positive_int(t["eval_seed_base"], where, "eval_seed_base", 0)
    alpha = t["alpha"]
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0.0 < alpha <= 1.0:
        raise _err(where, "alpha", alpha, "expected a number in (0, 1]")
    sac = dict(t["residual_sac"])
    sac = {k: tuple(v) if isinstance(v, list) else v for k, v in sac.items()}
    from residual_bench.agents.sac import SACConfig

    fields = {f.name for f in dataclasses.fields(SACConfig)}
    _check_keys(sac, fields, f"{where} [residual_sac]")
    budgets = {}
    for name, b in t["budgets"].items():
        bw = f"{where} [budgets.{name}]"
        _check_keys(b, _BUDGET_KEYS, bw)
        for k in ("train_steps", "train_seeds", "eval_episodes"):
            if k not in b:
                raise ValueError(f"{bw} is missing {k!r}")
        seeds = b["train_seeds"]
        if (not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds)
                or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds)):
            raise _err(bw, "train_seeds", seeds, "expected distinct non-negative integers")
        budgets[name] = Budget(
            name=name, train_steps=_positive_int(b["train_steps"], bw, "train_steps"),
            train_seeds=tuple(seeds), eval_episodes=_positive_int(b["eval_episodes"], bw, "eval_episodes"),
            suites=tuple(b.get("suites", suites)),
            min_replay_size=_positive_int(b.get("min_replay_size", 1000), bw, "min_replay_size"),
            eval_seed_base=base, purpose=str(b.get("purpose", "")))
    if not budgets:
        raise ValueError(f"{where}: no [budgets.*] table")
    cal = dict(t.get("calibration", {}))
    _check_keys(cal, _CALIBRATION_KEYS, f"{where} [calibration]")
    cal = {k: _fraction(cal.get(k), f"{where} [calibration]", k) for k in sorted(_CALIBRATION_KEYS)}
    enc = dict(t.get("encoders", {}))
    _check_keys(enc, DEFAULT_ENCODERS, f"{where} [encoders]")
    for k, v in enc.items():
        if not isinstance(v, str) or not v:
            raise _err(f"{where} [encoders]", k, v, "expected an encoder name")
    enc = {**DEFAULT_ENCODERS, **enc}
    return Protocol(version=version, envs=envs, mixtures=mixtures, default_mixtures=default_mixtures,
                    eval_suites=suites, eval_seed_base=base, alpha=float(alpha), residual_sac=sac,
                    budgets=budgets, calibration=cal, encoders=enc,
                    max_replay_floor=_positive_int(t.get("max_replay_floor", 1000), where, "max_replay_floor"))


def protocol(version=None):
    """The :class:`Protocol` of ``version`` (default: :func:`default_version`)."""
    return _protocol(normalize_version(version))


def protocol_fingerprint(version=None):
    """sha256 (16 hex) of a version's parsed ``protocol.toml``."""
    blob = json.dumps(_raw(normalize_version(version)), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
