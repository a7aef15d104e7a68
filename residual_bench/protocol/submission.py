"""Submissions: the ``submission.toml`` manifest, its entry point, its runs.

A submission is a folder holding ``submission.toml`` and the code it names::

    schema_version    = 1                       # required, = 1
    benchmark_version = "v1"                    # required: a shipped version (tasks/v<N>/)
    kind              = "representation"        # required: "representation" | "agent"
    name              = "my-rep"                # required slug [a-z0-9][a-z0-9_.-]*
    version           = "1.0.0"                 # required, non-empty str
    authors           = ["Ada <ada@x.org>"]     # required, non-empty list of str
    license           = "MIT"                   # required, non-empty str
    entry_point       = "my_rep:make"           # required "module:callable"
    train_seeds       = [0, 1, 2, 3, 4]         # required, distinct ints >= 0
    budget            = "standard"              # required: a budget of that version
                                                #   (v1: smoke | quick | standard | paper)
    envs              = ["hopper"]              # optional: the version's envs (default all;
                                                #   v1: hopper/walker2d/ant)
    mixtures          = ["train-mixed"]         # optional, representations only: the
                                                #   version's mixtures (v1: train-clean/
                                                #   -stress/-mixed/-safe-mix)
    description       = "..."                   # optional str
    privileged        = false                   # optional bool: must equal the representation
                                                #   object's ``privileged`` (checked on a probe
                                                #   env before any training); shown apart
    [code]                                      # optional (both keys if present)
    repository        = "https://github.com/..."
    commit            = "<40 hex digits>"
    [hyperparameters]                           # optional table, passed to the entry point
    lr = 3e-4

:func:`load_manifest` validates all of it **without importing or running any
submission code** (it parses TOML, nothing else); unknown keys and bad values
raise :class:`SubmissionError` naming the field and what is allowed.  The
allowed benchmark versions, budgets, envs and mixtures are the data of
:mod:`residual_bench.benchmark` (``tasks/v<N>/protocol.toml``).

:func:`load_entry_point` (:func:`resolve_entry_point` for a manifest) is the
one loader of submission code, called only after validation: a module found
in the submission folder is imported *by file path* under a unique module
name (``residual_bench_submission_<sha256 of the folder path>_<module>``); the
folder is on ``sys.path`` only while it is imported, and the modules it
imports from the folder by their plain names are kept out of ``sys.modules``
afterwards (same-named modules imported before are hidden meanwhile and then
restored), so two submissions whose modules share a file name each run their
own code.  Submission modules should therefore import their sibling modules
at import time (not lazily inside functions).  A module not in the folder
(e.g. ``residual_bench.baselines``) is imported normally.
:func:`check_privileged` instantiates a representation on a probe env and
refuses a manifest whose ``privileged`` disagrees with the object's.

:func:`run_specs` expands a manifest into run specs (env x mixture x train
seed; agents use mixture ``"none"``), each with its identity (every input
that changes its result, hashed into its run id; ``core.run_identity``), and
:func:`check_complete` refuses an entry unless every declared train seed was
run to completion on every eval task and eval seed -- no seed cherry-picking
-- and returns exactly the run ids of that request, the only runs its entry
may aggregate.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import importlib
import importlib.util
import json
import math
import os
import re
import sys
import tomllib
from pathlib import Path

import residual_bench.benchmark as benchmark

from .aggregate import canonical_task, format_pairs, missing_pairs, parse_task
from .store import RUN_ID_FIELDS, run_id_for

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
    "load_entry_point",
    "adapt_manifest",
    "resolve_entry_point",
    "check_privileged",
    "run_specs",
    "check_complete",
]

MANIFEST_NAME = "submission.toml"
SCHEMA_VERSION = 1
KINDS = ("representation", "agent")


def __getattr__(name):
    # The version-dependent choices are data (residual_bench.benchmark); these
    # names give the default version's, for callers that used the constants.
    if name == "BENCHMARK_VERSIONS":
        return tuple(benchmark.versions())
    P = benchmark.protocol()
    values = {"BUDGETS": tuple(P.budgets), "ENVS": P.envs, "MIXTURES": P.mixtures,
              "DEFAULT_MIXTURES": P.default_mixtures}
    if name in values:
        return values[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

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
    envs: tuple = ()        # validate_manifest: the version's envs when not given
    mixtures: tuple = ()    # validate_manifest: the version's default mixtures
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
    bv = _choice(data, "benchmark_version", benchmark.versions())
    P = benchmark.protocol(bv)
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
    budget = _choice(data, "budget", tuple(P.budgets))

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

    envs = _subset(data, "envs", P.envs, P.envs)
    if "mixtures" in data and kind == "agent":
        raise _err("mixtures", data["mixtures"],
                   "only representations declare training mixtures (agents train "
                   f"their own way; their runs use mixture {AGENT_MIXTURE!r})")
    mixtures = _subset(data, "mixtures", P.mixtures, P.default_mixtures)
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


#: Prefix of the unique module names submission modules are imported under.
MODULE_PREFIX = "residual_bench_submission_"


def _local_modules(folder: Path) -> set:
    """Top-level module names a folder provides (``x.py``, ``x/__init__.py``)."""
    out = set()
    for p in folder.iterdir():
        if p.name.startswith((".", "__pycache__")):
            continue
        if p.is_file() and p.suffix == ".py" and p.stem.isidentifier():
            out.add(p.stem)
        elif p.is_dir() and p.name.isidentifier() and (p / "__init__.py").is_file():
            out.add(p.name)
    return out


def _isolated_name(folder: Path, module_name: str) -> str:
    tag = hashlib.sha256(str(folder).encode("utf-8")).hexdigest()[:16]
    return f"{MODULE_PREFIX}{tag}_{module_name}"


def _import_isolated(folder: Path, module_name: str, local: set):
    """Import ``module_name`` (its top-level part is in ``folder``) by file
    path under a unique name; see the module docstring."""
    top, _, rest = module_name.partition(".")
    unique = _isolated_name(folder, top)
    pkg = folder / top
    if (pkg / "__init__.py").is_file():
        spec = importlib.util.spec_from_file_location(
            unique, pkg / "__init__.py", submodule_search_locations=[str(pkg)])
    else:
        spec = importlib.util.spec_from_file_location(unique, folder / f"{top}.py")

    def ours(name):
        return name == unique or name.startswith(unique + ".")

    def plain(name):
        return name.split(".")[0] in local

    # Same-named modules imported before (e.g. another submission's siblings)
    # are hidden while this folder is imported, then restored.
    hidden = {k: sys.modules.pop(k) for k in list(sys.modules) if plain(k)}
    for k in [k for k in sys.modules if ours(k)]:
        del sys.modules[k]  # an earlier import of this folder: import the files afresh
    entry = str(folder)
    sys.path.insert(0, entry)
    dont_write = sys.dont_write_bytecode
    sys.dont_write_bytecode = True  # no __pycache__ in the submission (and no stale one)
    importlib.invalidate_caches()
    try:
        module = importlib.util.module_from_spec(spec)
        sys.modules[unique] = module
        try:
            spec.loader.exec_module(module)
            if rest:
                module = importlib.import_module(f"{unique}.{rest}")
        except BaseException:
            for k in [k for k in sys.modules if ours(k)]:
                del sys.modules[k]
            raise
    finally:
        sys.dont_write_bytecode = dont_write
        try:
            sys.path.remove(entry)
        except ValueError:
            pass
        for k in [k for k in sys.modules if plain(k)]:
            del sys.modules[k]  # the folder's modules imported by their plain names
        sys.modules.update(hidden)
        importlib.invalidate_caches()
    return module


def load_entry_point(entry_point: str, folder=None):
    """The one loader of submission code: import and return the callable
    ``entry_point`` (``"module:attr"``) of the submission in ``folder``.

    A module whose top-level name is a ``.py`` file or package in ``folder``
    is imported in isolation (by file path, under a unique name, see the
    module docstring); any other module is imported normally (built-in
    baselines: ``residual_bench.baselines:raw``).  A malformed spec, a module
    that cannot be imported, a missing attribute or a non-callable raise
    :class:`SubmissionError` naming it.
    """
    ep = entry_point
    m = _ENTRY_RE.fullmatch(ep) if isinstance(ep, str) else None
    if m is None:
        raise _err("entry_point", ep, "expected 'module:callable' (dotted Python "
                                      "identifiers, e.g. 'my_rep:make')")
    module_name, attr = m["module"], m["attr"]
    root = None if folder is None else Path(folder).resolve()
    if root is not None and not root.is_dir():
        raise SubmissionError(f"entry_point {ep!r}: submission folder {str(root)!r} "
                              f"is not a directory")
    local = set() if root is None else _local_modules(root)
    isolated = module_name.split(".")[0] in local
    try:
        if isolated:
            obj = _import_isolated(root, module_name, local)
        else:
            obj = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        names = {module_name, _isolated_name(root, module_name.split(".")[0])
                 + module_name[len(module_name.split(".")[0]):]} if isolated else {module_name}
        if exc.name and any(n == exc.name or n.startswith(exc.name + ".") for n in names):
            where = (f"the submission folder {str(root)}" if isolated else
                     f"the submission folder {root} and sys.path" if root else "sys.path")
            raise SubmissionError(
                f"entry_point {ep!r}: module {module_name!r} not found "
                f"(searched {where})") from None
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


def resolve_entry_point(manifest: Manifest, folder=None):
    """:func:`load_entry_point` of ``manifest.entry_point`` in ``folder``
    (default ``manifest.folder``)."""
    return load_entry_point(manifest.entry_point,
                            folder if folder is not None else manifest.folder)


def check_privileged(manifest: Manifest, folder=None) -> None:
    """Refuse (:class:`SubmissionError`) a representation whose object's
    ``privileged`` disagrees with the manifest's ``privileged``.

    The representation is instantiated (with the manifest's representation
    hyperparameters) on a probe residual env of each declared env (the first
    training mixture, seed 0), before any training: a representation object
    with ``privileged = True`` is handed the hidden actuator state by
    ``RepresentationEnv``, so a manifest saying ``false`` would rank it among
    the unprivileged ones.  Agents are not checked (they are handed no
    privileged information).
    """
    if manifest.kind != "representation":
        return
    import numpy as np

    from . import core

    factory = resolve_entry_point(manifest, folder)
    version = manifest.benchmark_version
    hp = manifest.hyperparameters or {}
    kwargs = hp.get("representation") or {}
    for env in manifest.envs:
        task = f"{env}/{manifest.mixtures[0]}-{version}"
        probe = core.residual_env(task, 0, alpha=core.resolved_alpha(hp, version))
        try:
            rep = core.make_representation(factory, probe, kwargs, manifest.name)
        except Exception as exc:
            raise SubmissionError(f"submission {manifest.name!r}: entry_point "
                                  f"{manifest.entry_point!r} failed on a probe {task} "
                                  f"env: {exc!r}") from exc
        actual = getattr(rep, "privileged", None)
        if not isinstance(actual, (bool, np.bool_)):
            raise SubmissionError(f"submission {manifest.name!r}: its representation's "
                                  f"'privileged' on {env} is {actual!r}; expected True or "
                                  f"False")
        if bool(actual) != manifest.privileged:
            raise SubmissionError(
                f"submission {manifest.name!r}: its representation on {env} has "
                f"privileged = {bool(actual)}, but submission.toml says privileged = "
                f"{str(manifest.privileged).lower()}; a privileged representation is "
                f"handed the hidden actuator state and is listed apart, not ranked: "
                f"make them agree (privileged = {str(bool(actual)).lower()} in "
                f"submission.toml, or a representation that does not read it)")


# --------------------------------------------------------------------------- #
# Runs
# --------------------------------------------------------------------------- #


def _env_tasks(eval_tasks, env, version):
    """``env``'s tasks among ``eval_tasks``, as canonical ids of ``version``."""
    return [canonical_task(t, version) for t in eval_tasks if parse_task(t, version)[0] == env]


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
              folder=None, *, train_steps: int | None = None) -> list[dict]:
    """One run spec per env x mixture x train seed, in that order.

    ``eval_tasks`` may span all envs (e.g. ``suite("v1/eval-fixed")``); each
    spec gets the tasks of its own env.  ``entry`` defaults to the manifest
    name.  Agents use mixture and representation ``"none"``.  Extra keys:
    ``entry_point``, ``hyperparameters``, ``privileged``, ``submission_dir``
    (``folder`` or ``manifest.folder``), ``submission_version`` (the
    manifest's ``version``), ``train_steps`` (``train_steps`` or the budget's;
    None for agents) and ``identity`` (``core.run_identity``: every input that
    changes the run's result; part of its run id).  A declared env without
    any eval task raises :class:`SubmissionError`.
    """
    from . import core

    eval_tasks, eval_seeds = _check_eval(eval_tasks, eval_seeds)
    if train_steps is not None and (isinstance(train_steps, bool)
                                    or not isinstance(train_steps, int) or train_steps < 1):
        raise SubmissionError(f"train_steps: got {train_steps!r}; expected a positive int "
                              f"(or None for the budget's)")
    entry = manifest.name if entry is None else entry
    folder = folder if folder is not None else manifest.folder
    version = manifest.benchmark_version
    budget = benchmark.protocol(version).budget(manifest.budget)
    steps = None
    if manifest.kind == "representation":
        steps = int(train_steps or budget.train_steps)
    specs = []
    for env in manifest.envs:
        tasks = _env_tasks(eval_tasks, env, version)
        if not tasks:
            raise SubmissionError(f"no eval task for declared env {env!r} among "
                                  f"{len(eval_tasks)} eval task(s)")
        for mixture in manifest.effective_mixtures:
            for seed in manifest.train_seeds:
                spec = {
                    "entry": entry, "kind": manifest.kind, "env": env,
                    "mixture": mixture, "representation": manifest.representation,
                    "seed": int(seed), "budget": manifest.budget,
                    "benchmark_version": version,
                    "eval_tasks": list(tasks), "eval_seeds": list(eval_seeds),
                    "entry_point": manifest.entry_point,
                    "hyperparameters": json.loads(json.dumps(manifest.hyperparameters)),
                    "privileged": manifest.privileged,
                    "submission_dir": None if folder is None else os.fspath(folder),
                    "submission_version": manifest.version,
                    "train_steps": steps,
                }
                spec["identity"] = core.run_identity(spec)
                specs.append(spec)
    return specs


def check_complete(manifest: Manifest, store, entry: str | None, eval_tasks,
                   eval_seeds, *, train_steps: int | None = None, folder=None) -> list[str]:
    """The run ids of this request, once complete; else :class:`SubmissionError`.

    The request is the manifest's runs (:func:`run_specs` with the same
    ``eval_tasks``, ``eval_seeds``, ``train_steps`` and ``folder``), each
    identified by all its inputs.  Each must be done in the store with an
    episode for every eval task (of its env) x eval seed; the message lists
    what is missing (and, for a run absent under these inputs, which identity
    fields differ in the runs the store holds with the same readable fields).
    The returned ids, in spec order, are the only runs an entry of this
    request may aggregate (``aggregate(..., run_ids=...)``): runs of the same
    entry made under other inputs stay out.
    """
    eval_tasks, eval_seeds = _check_eval(eval_tasks, eval_seeds)
    entry = manifest.name if entry is None else entry
    version = manifest.benchmark_version
    problems, ids = [], []
    for spec in run_specs(manifest, eval_tasks, eval_seeds, entry=entry, folder=folder,
                          train_steps=train_steps):
        rid = run_id_for(*(spec[k] for k in RUN_ID_FIELDS), spec["identity"])
        ids.append(rid)
        what = (f"{spec['env']} mixture={spec['mixture']} seed={spec['seed']} "
                f"budget={spec['budget']}")
        rows = store.runs(run_id=rid)
        if not rows:
            others = store.find_runs_like(spec)
            hint = ""
            if others:
                fields = sorted({f for r in others for f in r["differs"]})
                hint = (f" (the store holds {len(others)} run(s) of it under other "
                        f"inputs, differing in {', '.join(fields)}; they do not count)")
            problems.append(f"run {what}: not in the store{hint}")
            continue
        if rows[0]["status"] != "done":
            problems.append(f"run {what}: status {rows[0]['status']!r}")
            continue
        lacking = missing_pairs(spec["eval_tasks"], eval_seeds,
                                store.episodes(run_ids=[rid]), version)
        if lacking:
            problems.append(f"run {what}: missing episode(s) {format_pairs(lacking, 8)}")
    if problems:
        shown = "\n  ".join(problems[:30])
        more = f"\n  (+{len(problems) - 30} more)" if len(problems) > 30 else ""
        raise SubmissionError(
            f"submission {manifest.name!r} (entry {entry!r}) is incomplete: every "
            f"declared train seed {list(manifest.train_seeds)} must be evaluated on "
            f"every eval task and eval seed ({len(problems)} problem(s)):\n  "
            f"{shown}{more}")
    return ids


def adapt_manifest(manifest, budget, envs=None, mixtures=None, seeds=None, version=None):
    """The manifest restricted to a budget's seeds and the requested envs/mixtures
    (and moved to benchmark ``version`` when given)."""
    changes = {}
    if version is not None:
        changes["benchmark_version"] = benchmark.normalize_version(version)
    P = benchmark.protocol(changes.get("benchmark_version", manifest.benchmark_version))
    b = P.budget(budget)
    seeds = tuple(seeds) if seeds is not None else b.train_seeds
    missing = [s for s in seeds if s not in manifest.train_seeds]
    if missing:
        raise ValueError(f"{manifest.name}: seeds {missing} are not declared in its manifest "
                         f"(declared: {list(manifest.train_seeds)})")
    changes.update(budget=b.name, train_seeds=seeds)
    if envs is not None:
        bad = [e for e in envs if e not in P.envs]
        if bad:
            raise ValueError(f"unknown env(s) {bad} for benchmark {P.version}; allowed: {list(P.envs)}")
        changes["envs"] = tuple(envs)
    if mixtures is not None and manifest.kind == "representation":
        bad = [m for m in mixtures if m not in P.mixtures]
        if bad:
            raise ValueError(f"unknown mixture(s) {bad} for benchmark {P.version}; "
                             f"allowed: {list(P.mixtures)}")
        changes["mixtures"] = tuple(mixtures)
    return dataclasses.replace(manifest, **changes)
