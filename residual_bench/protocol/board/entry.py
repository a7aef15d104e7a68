"""Leaderboard entries: the JSON file schema, building, writing, reading, verifying.

An entry file ``<entries_dir>/<name>.json`` (reviewed in git) freezes one
submission's result:

* ``schema_version`` -- :data:`ENTRY_SCHEMA_VERSION` (2);
* ``entry`` -- the store's entry field; ``manifest`` -- the validated manifest;
* ``run_ids`` -- the store run ids the entry is built from (sorted);
* ``aggregates`` -- :func:`aggregate.aggregate` over exactly those runs;
* ``episodes_checksum`` -- the store's checksum of those runs' episodes;
* ``privileged`` -- True if the manifest declares privileged information
  **or** any of those runs was handed privileged information (the store's
  per-run ``privileged_used``): privilege is measured, not only declared;
* ``privileged_runs`` -- the run ids that were handed privileged information;
* ``benchmark_version``, ``date`` (ISO), ``n_episodes``.

:func:`verify_entry` recomputes the checksum, the aggregates and the privilege
flag from a store over the recorded run ids and names whatever differs, so a
reviewer holding the store can check an entry; an entry that understates its
privilege fails.

Schema-1 entries (written before privilege was measured: no ``run_ids``,
``privileged`` or ``privileged_runs``) are still read; :func:`privilege_measured`
is False for them and the board never ranks them (see
:mod:`residual_bench.protocol.board.ranking`).

Files are written atomically (temporary file in the same folder, then rename).
"""

from __future__ import annotations

import datetime as _dt
import json
import re
from pathlib import Path

from ..aggregate import aggregate
from ..submission import Manifest, SubmissionError, check_complete, validate_manifest

__all__ = [
    "ENTRY_SCHEMA_VERSION",
    "ENTRY_KEYS",
    "LEGACY_ENTRY_KEYS",
    "build_entry",
    "write_entry",
    "read_entry",
    "read_entries",
    "verify_entry",
    "validate_entry",
    "entry_privileged",
    "privilege_measured",
    "atomic_write",
]

ENTRY_SCHEMA_VERSION = 2
#: Keys of a schema-1 entry (still readable, never ranked).
LEGACY_ENTRY_KEYS = ("schema_version", "entry", "manifest", "aggregates", "episodes_checksum",
                     "benchmark_version", "date", "n_episodes")
#: Keys every current (schema 2) entry file must have.
ENTRY_KEYS = LEGACY_ENTRY_KEYS + ("run_ids", "privileged", "privileged_runs")
_KEYS_BY_SCHEMA = {1: LEGACY_ENTRY_KEYS, 2: ENTRY_KEYS}
_AGG_KEYS = ("n_runs", "groups", "headline", "per_env", "per_regime")


def atomic_write(path, data) -> Path:
    """Write ``data`` (str or bytes) to ``path`` atomically; return ``path``."""
    from residual_bench.agents.checkpoint import atomic_write as _atomic

    return _atomic(Path(path), data)


def _today() -> str:
    from ..core import today

    return today()


# --------------------------------------------------------------------------- #
# Run selection (forwarded to aggregate and the store only when given)
# --------------------------------------------------------------------------- #


def _check_run_ids(run_ids) -> list[str] | None:
    if run_ids is None:
        return None
    if isinstance(run_ids, (str, bytes)) or not hasattr(run_ids, "__iter__"):
        raise ValueError(f"run_ids must be a list of run id strings, got {run_ids!r}")
    ids = list(run_ids)
    bad = [r for r in ids if not isinstance(r, str) or not r]
    if bad:
        raise ValueError(f"run_ids must be non-empty strings; got {bad!r}")
    if not ids:
        raise ValueError("run_ids is empty; pass the run ids of the request, or None for "
                         "all of the entry's done runs")
    return sorted(set(ids))


def _selected_runs(store, entry: str, run_ids: list[str] | None) -> list[dict]:
    """The entry's done runs (only ``run_ids`` when given); raise naming any
    requested id that is not a done run of ``entry``."""
    if run_ids is None:
        return store.runs(entry=entry, status="done")
    rows = store.runs(entry=entry, run_id=run_ids, status="done")
    missing = sorted(set(run_ids) - {r["run_id"] for r in rows})
    if missing:
        raise ValueError(f"entry {entry!r}: run id(s) {missing} are not done runs of "
                         f"{entry!r} in the store")
    return rows


def _selection(run_ids: list[str] | None) -> dict:
    """Keyword arguments selecting the runs: ``run_ids`` only when given."""
    return {} if run_ids is None else {"run_ids": list(run_ids)}


def _privileged_runs(runs: list[dict]) -> list[str]:
    return sorted(r["run_id"] for r in runs if bool(r.get("privileged_used")))


def _jsonable(data):
    return json.loads(json.dumps(data, allow_nan=False))


# --------------------------------------------------------------------------- #
# Build and write
# --------------------------------------------------------------------------- #


def build_entry(store, manifest: Manifest, entry: str | None = None, *,
                date: str | None = None, run_ids=None) -> dict:
    """The entry dict :func:`write_entry` writes (see the module doc).

    ``run_ids`` (the run ids of the current request) selects the runs the
    entry is built from; ``None`` means every done run of ``entry`` in the
    store.  Either way the entry records the run ids it was built from.
    """
    entry = manifest.name if entry is None else entry
    run_ids = _check_run_ids(run_ids)
    runs = _selected_runs(store, entry, run_ids)
    sel = _selection(run_ids)
    agg = aggregate(store, entry, **sel)
    if agg["n_episodes"] == 0:
        raise SubmissionError(f"entry {entry!r} has no episodes in the store")
    privileged_runs = _privileged_runs(runs)
    return {
        "schema_version": ENTRY_SCHEMA_VERSION,
        "entry": entry,
        "manifest": manifest.to_dict(),
        "run_ids": sorted(r["run_id"] for r in runs),
        "aggregates": _jsonable(agg),
        "episodes_checksum": store.episodes_checksum(entry, **sel),
        "privileged": bool(manifest.privileged) or bool(privileged_runs),
        "privileged_runs": privileged_runs,
        "benchmark_version": manifest.benchmark_version,
        "date": date or _today(),
        "n_episodes": agg["n_episodes"],
    }


def write_entry(store, manifest: Manifest, entry: str | None, out_dir, *,
                eval_tasks=None, eval_seeds=None, date: str | None = None,
                run_ids=None, train_steps: int | None = None, folder=None) -> Path:
    """Write ``<out_dir>/<manifest.name>.json`` atomically; return its path.

    ``out_dir`` is the entries folder (``leaderboard/entries``); ``entry``
    (default: the manifest name) is the store's entry field.  With
    ``eval_tasks`` and ``eval_seeds`` the request is first checked complete
    (:func:`submission.check_complete`, given ``train_steps`` and ``folder``
    when set) and the entry is built from the run ids it returns; an explicit
    ``run_ids`` must then be those same runs.  Without them, ``run_ids``
    selects the runs (see :func:`build_entry`).  ``date`` defaults to today
    (UTC, ISO).
    """
    if (eval_tasks is None) != (eval_seeds is None):
        raise ValueError("pass both eval_tasks and eval_seeds, or neither")
    run_ids = _check_run_ids(run_ids)
    if eval_tasks is not None:
        request = {k: v for k, v in (("train_steps", train_steps), ("folder", folder))
                   if v is not None}
        complete = check_complete(manifest, store, entry, eval_tasks, eval_seeds, **request)
        if complete is not None:
            complete = sorted(set(complete))
            if run_ids is not None and run_ids != complete:
                raise ValueError(
                    f"run_ids differ from the request's runs: not in the request "
                    f"{sorted(set(run_ids) - set(complete))}, missing "
                    f"{sorted(set(complete) - set(run_ids))}")
            run_ids = complete
    elif train_steps is not None or folder is not None:
        raise ValueError("train_steps and folder describe the request checked by "
                         "eval_tasks/eval_seeds; pass those too")
    data = build_entry(store, manifest, entry, date=date, run_ids=run_ids)
    text = json.dumps(data, indent=1, sort_keys=True, allow_nan=False,
                      ensure_ascii=False) + "\n"
    return atomic_write(Path(out_dir) / f"{manifest.name}.json", text)


# --------------------------------------------------------------------------- #
# Schema
# --------------------------------------------------------------------------- #


def _id_list(value, key: str, where: str) -> list[str]:
    if (not isinstance(value, list) or not all(isinstance(x, str) and x for x in value)
            or len(set(value)) != len(value)):
        raise ValueError(f"{where}: {key} must be a list of distinct run id strings, "
                         f"got {value!r}")
    return value


def validate_entry(data, where: str) -> dict:
    """Check an entry dict's schema (see the module doc); return it unchanged."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: an entry must be a JSON object")
    schema = data.get("schema_version")
    if isinstance(schema, bool) or schema not in _KEYS_BY_SCHEMA:
        raise ValueError(f"{where}: schema_version {schema!r}; allowed: "
                         f"{sorted(_KEYS_BY_SCHEMA)} (current: {ENTRY_SCHEMA_VERSION})")
    required = _KEYS_BY_SCHEMA[schema]
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{where}: entry is missing key(s) {missing}; required: "
                         f"{list(required)}")
    try:
        manifest = validate_manifest(data["manifest"])
    except SubmissionError as exc:
        raise ValueError(f"{where}: manifest: {exc}") from None
    agg = data["aggregates"]
    if not isinstance(agg, dict):
        raise ValueError(f"{where}: aggregates must be an object")
    missing = [k for k in _AGG_KEYS if k not in agg]
    if missing:
        raise ValueError(f"{where}: aggregates is missing key(s) {missing}")
    cs = data["episodes_checksum"]
    if not isinstance(cs, str) or not re.fullmatch(r"[0-9a-f]{64}", cs):
        raise ValueError(f"{where}: episodes_checksum must be 64 lowercase hex digits")
    try:
        _dt.date.fromisoformat(data["date"])
    except (TypeError, ValueError):
        raise ValueError(f"{where}: date {data['date']!r} is not an ISO date") from None
    n = data["n_episodes"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"{where}: n_episodes must be a non-negative int")
    if data["benchmark_version"] != manifest.benchmark_version:
        raise ValueError(f"{where}: benchmark_version {data['benchmark_version']!r} differs "
                         f"from the manifest's {manifest.benchmark_version!r}")
    # The board groups an entry by its manifest's budget and version: the runs
    # aggregated must be of that budget and version.
    for key, want in (("budgets", manifest.budget),
                      ("benchmark_versions", manifest.benchmark_version)):
        got = agg.get(key)
        if got is not None and list(got) not in ([], [want]):
            raise ValueError(f"{where}: aggregates.{key} is {got!r} but the manifest says "
                             f"{want!r}; an entry holds runs of one budget and version")
    if schema >= 2:
        run_ids = _id_list(data["run_ids"], "run_ids", where)
        if not run_ids:
            raise ValueError(f"{where}: run_ids is empty")
        priv_runs = _id_list(data["privileged_runs"], "privileged_runs", where)
        stray = sorted(set(priv_runs) - set(run_ids))
        if stray:
            raise ValueError(f"{where}: privileged_runs {stray} are not in run_ids")
        if not isinstance(data["privileged"], bool):
            raise ValueError(f"{where}: privileged must be true or false, got "
                             f"{data['privileged']!r}")
        want = manifest.privileged or bool(priv_runs)
        if data["privileged"] != want:
            why = ("the manifest declares privileged information" if manifest.privileged
                   else f"run(s) {priv_runs} were handed privileged information"
                   if priv_runs else "neither the manifest nor any run is privileged")
            raise ValueError(f"{where}: privileged is {data['privileged']} but {why}")
    return data


def privilege_measured(data: dict) -> bool:
    """True when the entry records measured privilege (schema >= 2)."""
    return data["schema_version"] >= 2


def entry_privileged(data: dict) -> bool:
    """The entry's privilege flag: the recorded (measured) one, or the
    manifest's for a schema-1 entry."""
    if privilege_measured(data):
        return bool(data["privileged"])
    return bool(data["manifest"].get("privileged", False))


# --------------------------------------------------------------------------- #
# Read and verify
# --------------------------------------------------------------------------- #


def read_entry(path) -> dict:
    """Load and validate one entry file (its name must be the manifest name)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from None
    validate_entry(data, str(path))
    if data["manifest"]["name"] != path.stem:
        raise ValueError(f"{path}: file name does not match manifest name "
                         f"{data['manifest']['name']!r}")
    return data


def read_entries(entries_dir) -> list[dict]:
    """All entries of a folder (``*.json``, sorted by file name), validated.
    A missing folder has no entries."""
    d = Path(entries_dir)
    if not d.is_dir():
        return []
    return [read_entry(p) for p in sorted(d.glob("*.json"))]


def verify_entry(data: dict, store) -> None:
    """Recompute an entry's checksum, aggregates and privilege from ``store``
    over the entry's recorded run ids; raise ``ValueError`` naming what differs.

    A schema-1 entry (no run ids) is checked against all of its entry's runs.
    """
    validate_entry(data, f"entry {data.get('entry')!r}")
    entry = data["entry"]
    run_ids = data.get("run_ids")
    runs = _selected_runs(store, entry, run_ids)
    sel = _selection(run_ids)
    cs = store.episodes_checksum(entry, **sel)
    if cs != data["episodes_checksum"]:
        raise ValueError(f"entry {entry!r}: episodes_checksum {data['episodes_checksum']} "
                         f"!= store's {cs}")
    fresh = _jsonable(aggregate(store, entry, **sel))
    if fresh != data["aggregates"]:
        keys = sorted(k for k in set(fresh) | set(data["aggregates"])
                      if fresh.get(k) != data["aggregates"].get(k))
        raise ValueError(f"entry {entry!r}: aggregates differ from the store's in {keys}")
    if fresh["n_episodes"] != data["n_episodes"]:
        raise ValueError(f"entry {entry!r}: n_episodes differs from the store's")
    priv_runs = _privileged_runs(runs)
    declared = bool(data["manifest"].get("privileged", False))
    if entry_privileged(data) != (declared or bool(priv_runs)):
        raise ValueError(
            f"entry {entry!r}: privileged is {entry_privileged(data)} but the store's runs "
            f"say {declared or bool(priv_runs)} (run(s) handed privileged information: "
            f"{priv_runs})")
    if privilege_measured(data) and data["privileged_runs"] != priv_runs:
        raise ValueError(f"entry {entry!r}: privileged_runs {data['privileged_runs']} != "
                         f"the store's {priv_runs}")
