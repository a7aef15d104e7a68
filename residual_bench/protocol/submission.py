"""Submissions: the ``submission.toml`` manifest, its entry point, its runs.

A submission is a folder holding ``submission.toml`` and the code it names::

    schema_version    = 1                       # required, = 1
    benchmark_version = "v1"                    # required
    kind              = "representation"        # required: "representation" | "agent"
    name              = "my-rep"                # required slug [a-z0-9][a-z0-9_.-]*
    version           = "1.0.0"                 # required, non-empty str
    authors           = ["Ada <ada@x.org>"]     # required, non-empty list of str
    license           = "MIT"                   # required, non-empty str
    entry_point       = "my_rep:make"           # required "module:callable"
    train_seeds       = [0, 1, 2, 3, 4]         # required, distinct ints >= 0
    budget            = "standard"              # required: smoke | quick | standard | paper
    envs              = ["hopper"]              # optional: hopper/walker2d/ant (default all)
    mixtures          = ["train-mixed"]         # optional, representations only:
                                                #   train-clean/-stress/-mixed/-safe-mix
    description       = "..."                   # optional str
    privileged        = false                   # optional bool: oracle rows are shown apart
    [code]                                      # optional (both keys if present)
    repository        = "https://github.com/..."
    commit            = "<40 hex digits>"
    [hyperparameters]                           # optional table, passed to the entry point
    lr = 3e-4

:func:`load_manifest` validates all of it **without importing or running any
submission code** (it parses TOML, nothing else); unknown keys and bad values
raise :class:`SubmissionError` naming the field and what is allowed.  Only
:func:`resolve_entry_point`, called after validation, puts the submission
folder on ``sys.path`` and imports the entry point.

:func:`run_specs` expands a manifest into run specs (env x mixture x train
seed; agents use mixture ``"none"``), and :func:`check_complete` refuses an
entry unless every declared train seed was run to completion on every eval
task and eval seed -- no seed cherry-picking -- and the store holds no extra
runs of that entry outside the manifest.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib
import json
import math
import os
import re
import sys
import tomllib
from pathlib import Path

from .aggregate import canonical_task, parse_task
from .store import run_id_for

__all__ = [
    "SubmissionError",
    "Manifest",
    "MANIFEST_NAME",
    "SCHEMA_VERSION",
    "BENCHMARK_VERSIONS",
    "KINDS",
    "BUDGETS",
    "ENVS",
    "MIXTURES",
    "DEFAULT_MIXTURES",
    "AGENT_MIXTURE",
    "AGENT_REPRESENTATION",
    "load_manifest",
    "validate_manifest",
    "resolve_entry_point",
    "run_specs",
    "check_complete",
]

MANIFEST_NAME = "submission.toml"
SCHEMA_VERSION = 1
BENCHMARK_VERSIONS = ("v1",)
KINDS = ("representation", "agent")
BUDGETS = ("smoke", "quick", "standard", "paper")
ENVS = ("hopper", "walker2d", "ant")
MIXTURES = ("train-clean", "train-stress", "train-mixed", "train-safe-mix")
DEFAULT_MIXTURES = ("train-mixed",)
#: Agents choose their own training: their runs carry this mixture ...
AGENT_MIXTURE = "none"
#: ... and this representation.
AGENT_REPRESENTATION = "none"

_REQUIRED = ("schema_version", "benchmark_version", "kind", "name", "version",
             "authors", "license", "entry_point", "train_seeds", "budget")
_OPTIONAL = ("code", "hyperparameters", "envs", "mixtures", "description",
             "privileged")
_CODE_KEYS = ("repository", "commit")
_NAME_RE = re.compile(r"[a-z0-9][a-z0-9_.-]*")
_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
_ENTRY_RE = re.compile(rf"(?P<module>{_IDENT}(?:\.{_IDENT})*):(?P<attr>{_IDENT}(?:\.{_IDENT})*)")
_COMMIT_RE = re.compile(r"[0-9a-fA-F]{40}")
_URL_RE = re.compile(r"https://[^\s/]+(?:/\S*)?")


class SubmissionError(ValueError):
    """A manifest, entry point or submission that does not validate."""


@dataclasses.dataclass(frozen=True)
class Manifest:
    """A validated ``submission.toml``.  ``folder`` is where it was loaded
    from (not part of :meth:`to_dict`)."""

    schema_version: int
    benchmark_version: str
    kind: str
    name: str
    version: str
    authors: tuple
    license: str
    entry_point: str
    train_seeds: tuple
    budget: str
    envs: tuple = ENVS
    mixtures: tuple = DEFAULT_MIXTURES
    code: dict | None = None
    hyperparameters: dict = dataclasses.field(default_factory=dict)
    description: str | None = None
    privileged: bool = False
    folder: str | None = dataclasses.field(default=None, compare=False)

    def to_dict(self) -> dict:
        """JSON-ready dict of the manifest fields (lists; no ``folder``; unset
        optional fields left out), accepted back by :func:`validate_manifest`."""
        d = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "folder" or (f.name in ("code", "description") and v is None):
                continue
            d[f.name] = list(v) if isinstance(v, tuple) else v
        if self.kind == "agent":
            del d["mixtures"]
        return d

    @property
    def effective_mixtures(self) -> tuple:
        """The training mixtures the runs use (``("none",)`` for agents)."""
        return (AGENT_MIXTURE,) if self.kind == "agent" else self.mixtures

    @property
    def representation(self) -> str:
        """The run's ``representation`` field: the name for representations,
        ``"none"`` for agents."""
        return self.name if self.kind == "representation" else AGENT_REPRESENTATION


# --------------------------------------------------------------------------- #
# Validation (no code of the submission is imported here)
# --------------------------------------------------------------------------- #


def _err(field: str, got, allowed: str):
    return SubmissionError(f"submission field {field!r}: got {got!r}; {allowed}")


def _str(data, field, allowed="expected a non-empty string"):
    v = data[field]
    if not isinstance(v, str) or not v.strip():
        raise _err(field, v, allowed)
    return v


def _choice(data, field, choices):
    v = data[field]
    if v not in choices or not isinstance(v, str):
        raise _err(field, v, f"allowed: {list(choices)}")
    return v


def _subset(data, field, choices, default):
    if field not in data:
        return tuple(default)
    v = data[field]
    allowed = f"expected a non-empty list of distinct values from {list(choices)}"
    if not isinstance(v, list) or not v:
        raise _err(field, v, allowed)
    bad = [x for x in v if not isinstance(x, str) or x not in choices]
    if bad:
        raise _err(field, bad[0], allowed)
    if len(set(v)) != len(v):
        raise _err(field, v, allowed + " (duplicates given)")
    return tuple(x for x in choices if x in v)  # canonical order


def _json_value(v, field):
    """Reject TOML values that do not survive JSON (dates and times)."""
    if isinstance(v, dict):
        return {k: _json_value(x, f"{field}.{k}") for k, x in v.items()}
    if isinstance(v, list):
        return [_json_value(x, f"{field}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, (_dt.date, _dt.time, _dt.datetime)):
        raise _err(field, v, "dates and times are not allowed (use a string)")
    if isinstance(v, float) and not math.isfinite(v):
        raise _err(field, v, "expected a finite number")
    return v


def validate_manifest(data: dict, folder=None) -> Manifest:
    """Validate a parsed manifest table; return a :class:`Manifest`."""
    if not isinstance(data, dict):
        raise SubmissionError(f"a manifest must be a table, got {type(data).__name__}")
    allowed = set(_REQUIRED) | set(_OPTIONAL)
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SubmissionError(f"unknown submission field(s) "
                              f"{', '.join(map(repr, unknown))}; allowed: {sorted(allowed)}")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise SubmissionError(f"submission field(s) {', '.join(map(repr, missing))} "
                              f"missing; required: {list(_REQUIRED)}")

    sv = data["schema_version"]
    if isinstance(sv, bool) or sv != SCHEMA_VERSION or not isinstance(sv, int):
        raise _err("schema_version", sv, f"allowed: [{SCHEMA_VERSION}]")
    bv = _choice(data, "benchmark_version", BENCHMARK_VERSIONS)
    kind = _choice(data, "kind", KINDS)
    name = data["name"]
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or len(name) > 64:
        raise _err("name", name, "expected a slug matching [a-z0-9][a-z0-9_.-]* "
                                 "(at most 64 characters)")
    version = _str(data, "version")
    authors = data["authors"]
    if (not isinstance(authors, list) or not authors
            or any(not isinstance(a, str) or not a.strip() for a in authors)):
        raise _err("authors", authors, "expected a non-empty list of non-empty strings")
    license_ = _str(data, "license")
    ep = data["entry_point"]
    if not isinstance(ep, str) or not _ENTRY_RE.fullmatch(ep):
        raise _err("entry_point", ep, "expected 'module:callable' (dotted Python "
                                      "identifiers, e.g. 'my_rep:make')")
    seeds = data["train_seeds"]
    seeds_allowed = "expected a non-empty list of distinct non-negative integers"
    if not isinstance(seeds, list) or not seeds:
        raise _err("train_seeds", seeds, seeds_allowed)
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise _err("train_seeds", s, seeds_allowed)
    if len(set(seeds)) != len(seeds):
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        raise _err("train_seeds", seeds, seeds_allowed + f" (repeated: {dup})")
    budget = _choice(data, "budget", BUDGETS)

    code = None
    if "code" in data:
        code = data["code"]
        if not isinstance(code, dict):
            raise _err("code", code, "expected a table {repository, commit}")
        unknown = sorted(set(code) - set(_CODE_KEYS))
        if unknown:
            raise SubmissionError(f"unknown submission field(s) "
                                  f"{', '.join(repr('code.' + k) for k in unknown)}; allowed: "
                                  f"{['code.' + k for k in _CODE_KEYS]}")
        for k in _CODE_KEYS:
            if k not in code:
                raise SubmissionError(f"submission field 'code.{k}' missing; "
                                      f"[code] needs both {list(_CODE_KEYS)}")
        repo, commit = code["repository"], code["commit"]
        if not isinstance(repo, str) or not _URL_RE.fullmatch(repo):
            raise _err("code.repository", repo, "expected an https:// URL")
        if not isinstance(commit, str) or not _COMMIT_RE.fullmatch(commit):
            raise _err("code.commit", commit, "expected a full 40-hex-digit commit hash")
        code = {"repository": repo, "commit": commit.lower()}

    hp = data.get("hyperparameters", {})
    if not isinstance(hp, dict):
        raise _err("hyperparameters", hp, "expected a table")
    hp = _json_value(hp, "hyperparameters")

    envs = _subset(data, "envs", ENVS, ENVS)
    if "mixtures" in data and kind == "agent":
        raise _err("mixtures", data["mixtures"],
                   "only representations declare training mixtures (agents train "
                   f"their own way; their runs use mixture {AGENT_MIXTURE!r})")
    mixtures = _subset(data, "mixtures", MIXTURES, DEFAULT_MIXTURES)
    description = None
    if "description" in data:
        description = data["description"]
        if not isinstance(description, str):
            raise _err("description", description, "expected a string")
    privileged = data.get("privileged", False)
    if not isinstance(privileged, bool):
        raise _err("privileged", privileged, "expected true or false")

    return Manifest(
        schema_version=sv, benchmark_version=bv, kind=kind, name=name,
        version=version, authors=tuple(authors), license=license_, entry_point=ep,
        train_seeds=tuple(seeds), budget=budget, envs=envs, mixtures=mixtures,
        code=code, hyperparameters=hp, description=description,
        privileged=privileged, folder=None if folder is None else str(folder))


def load_manifest(path) -> Manifest:
    """Parse and validate ``<folder>/submission.toml`` (``path`` is the folder
    or the file).  Imports nothing from the submission."""
    p = Path(path)
    file = p / MANIFEST_NAME if p.is_dir() else p
    if not file.is_file():
        raise SubmissionError(f"no {MANIFEST_NAME} at {file}")
    try:
        with open(file, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise SubmissionError(f"{file}: not valid TOML: {exc}") from None
    try:
        return validate_manifest(data, folder=file.parent.resolve())
    except SubmissionError as exc:
        raise SubmissionError(f"{file}: {exc}") from None


# --------------------------------------------------------------------------- #
# Entry point (imports code: only after validation)
# --------------------------------------------------------------------------- #


def resolve_entry_point(manifest: Manifest, folder=None):
    """Import and return the manifest's entry-point callable.

    ``folder`` (default ``manifest.folder``) is put at the front of
    ``sys.path`` first, so the module is importable from the submission
    folder.  A malformed spec, a module that cannot be imported, a missing
    attribute or a non-callable raise :class:`SubmissionError` naming it.
    """
    ep = manifest.entry_point
    m = _ENTRY_RE.fullmatch(ep) if isinstance(ep, str) else None
    if m is None:
        raise _err("entry_point", ep, "expected 'module:callable'")
    folder = folder if folder is not None else manifest.folder
    if folder is not None:
        folder = str(Path(folder).resolve())
        if folder not in sys.path:
            sys.path.insert(0, folder)
        importlib.invalidate_caches()
    module_name, attr = m["module"], m["attr"]
    try:
        obj = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise SubmissionError(
                f"entry_point {ep!r}: module {module_name!r} not found "
                f"(searched the submission folder {folder} and sys.path)") from None
        raise SubmissionError(f"entry_point {ep!r}: importing {module_name!r} "
                              f"failed: {exc!r}") from exc
    except Exception as exc:
        raise SubmissionError(f"entry_point {ep!r}: importing {module_name!r} "
                              f"failed: {exc!r}") from exc
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise SubmissionError(f"entry_point {ep!r}: {module_name!r} has no "
                                  f"attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise SubmissionError(f"entry_point {ep!r}: {attr!r} is not callable "
                              f"({type(obj).__name__})")
    return obj


# --------------------------------------------------------------------------- #
# Runs
# --------------------------------------------------------------------------- #


def _env_tasks(eval_tasks, env, version):
    return [t for t in eval_tasks if parse_task(t, version)[0] == env]


def _check_eval(eval_tasks, eval_seeds):
    eval_tasks, eval_seeds = list(eval_tasks), list(eval_seeds)
    if not eval_tasks:
        raise SubmissionError("eval_tasks is empty")
    if not eval_seeds:
        raise SubmissionError("eval_seeds is empty")
    for s in eval_seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise SubmissionError(f"eval_seeds: got {s!r}; expected non-negative ints")
    return eval_tasks, eval_seeds


def run_specs(manifest: Manifest, eval_tasks, eval_seeds, entry: str | None = None,
              folder=None) -> list[dict]:
    """One run spec per env x mixture x train seed, in that order.

    ``eval_tasks`` may span all envs (e.g. ``suite("v1/eval-fixed")``); each
    spec gets the tasks of its own env.  ``entry`` defaults to the manifest
    name.  Agents use mixture and representation ``"none"``.  Extra keys:
    ``entry_point``, ``hyperparameters``, ``privileged``, and
    ``submission_dir`` (``folder`` or ``manifest.folder``).  A declared env
    without any eval task raises :class:`SubmissionError`.
    """
    eval_tasks, eval_seeds = _check_eval(eval_tasks, eval_seeds)
    entry = manifest.name if entry is None else entry
    folder = folder if folder is not None else manifest.folder
    specs = []
    for env in manifest.envs:
        tasks = _env_tasks(eval_tasks, env, manifest.benchmark_version)
        if not tasks:
            raise SubmissionError(f"no eval task for declared env {env!r} among "
                                  f"{len(eval_tasks)} eval task(s)")
        for mixture in manifest.effective_mixtures:
            for seed in manifest.train_seeds:
                specs.append({
                    "entry": entry, "kind": manifest.kind, "env": env,
                    "mixture": mixture, "representation": manifest.representation,
                    "seed": int(seed), "budget": manifest.budget,
                    "benchmark_version": manifest.benchmark_version,
                    "eval_tasks": list(tasks), "eval_seeds": list(eval_seeds),
                    "entry_point": manifest.entry_point,
                    "hyperparameters": json.loads(json.dumps(manifest.hyperparameters)),
                    "privileged": manifest.privileged,
                    "submission_dir": None if folder is None else os.fspath(folder),
                })
    return specs


def check_complete(manifest: Manifest, store, entry: str | None, eval_tasks,
                   eval_seeds) -> None:
    """Raise :class:`SubmissionError` unless the store holds, as done, every
    declared train seed x env x mixture, each with an episode for every eval
    task (of its env) x eval seed; and no other done run of ``entry`` (a run
    with an undeclared seed, env, mixture, representation or budget would
    enter the aggregates without being declared).  The message lists what is
    missing.
    """
    eval_tasks, eval_seeds = _check_eval(eval_tasks, eval_seeds)
    entry = manifest.name if entry is None else entry
    version = manifest.benchmark_version
    problems, expected = [], set()
    for spec in run_specs(manifest, eval_tasks, eval_seeds, entry=entry):
        rid = run_id_for(*(spec[k] for k in ("entry", "env", "mixture",
                                              "representation", "seed", "budget",
                                              "benchmark_version")))
        expected.add(rid)
        what = (f"{spec['env']} mixture={spec['mixture']} seed={spec['seed']} "
                f"budget={spec['budget']}")
        rows = store.runs(run_id=rid)
        if not rows:
            problems.append(f"run {what}: not in the store")
            continue
        if rows[0]["status"] != "done":
            problems.append(f"run {what}: status {rows[0]['status']!r}")
            continue
        have = {(canonical_task(e["task"], version), e["eval_seed"])
                for e in store.episodes(run_ids=[rid])}
        lacking = [f"{t}@{s}" for t in spec["eval_tasks"] for s in eval_seeds
                   if (canonical_task(t, version), s) not in have]
        if lacking:
            shown = ", ".join(lacking[:8]) + (f" (+{len(lacking) - 8} more)"
                                              if len(lacking) > 8 else "")
            problems.append(f"run {what}: missing episode(s) {shown}")
    extra = [r for r in store.runs(entry=entry, status="done")
             if r["run_id"] not in expected]
    for r in extra:
        problems.append(f"undeclared run in the store: {r['env']} mixture={r['mixture']} "
                        f"representation={r['representation']} seed={r['seed']} "
                        f"budget={r['budget']} version={r['benchmark_version']}")
    if problems:
        shown = "\n  ".join(problems[:30])
        more = f"\n  (+{len(problems) - 30} more)" if len(problems) > 30 else ""
        raise SubmissionError(
            f"submission {manifest.name!r} (entry {entry!r}) is incomplete: every "
            f"declared train seed {list(manifest.train_seeds)} must be evaluated on "
            f"every eval task and eval seed ({len(problems)} problem(s)):\n  "
            f"{shown}{more}")
