"""The results store: one SQLite file holding every evaluated training run.

Layout (``SCHEMA_VERSION`` 2, created if missing)::

    meta(key TEXT PRIMARY KEY, value TEXT)            -- schema_version, tables_<version>
    runs(run_id TEXT PRIMARY KEY, entry, env, mixture, representation,
         seed INTEGER, budget, code_version, benchmark_version,
         identity TEXT /*canonical JSON*/, privileged_used INTEGER /*0, 1, NULL*/,
         status TEXT CHECK(status IN ('done','failed')),
         checksums TEXT /*JSON*/, error TEXT, created_at TEXT)
    episodes(run_id TEXT REFERENCES runs, task TEXT, eval_seed INTEGER,
             return_residual REAL, return_expert REAL,
             PRIMARY KEY(run_id, task, eval_seed))
    expert_returns(task, eval_seed, benchmark_version, expert_sha256,
                   return_expert REAL,
                   PRIMARY KEY(task, eval_seed, benchmark_version, expert_sha256))
    (the driver keys this cache by ``<expert identity>@<platform key>``:
    ``api.ensure_expert_returns``)

A *run* is one training run (one training seed) of one entry on one
environment / perturbation mixture / representation / budget.  Its identity
is everything that changes its result:

* the readable fields :data:`RUN_ID_FIELDS` (entry, env, mixture,
  representation, seed, budget, benchmark_version), kept as columns; and
* the ``identity`` dict (a JSON column), which the protocol's driver fills
  with :data:`IDENTITY_FIELDS` (see ``protocol.core.run_identity``):
  ``kind``, ``entry_point``, ``submission_version`` (the manifest's
  ``version``), ``submission_sha256`` (sha256 over the submission folder's
  files), ``hyperparameters`` (the manifest's table, verbatim),
  ``train_steps`` (resolved), ``residual_sac`` (the full resolved SACConfig,
  after overrides), ``representation_kwargs``, ``alpha`` (resolved),
  ``expert_sha256`` (of the env's shipped expert), ``tables_fingerprint``
  (``registry.tables_fingerprint(benchmark_version)``), ``eval_tasks``
  (canonical ids, sorted) and ``eval_seeds`` (sorted).

:func:`run_id_for` hashes both (the readable fields and the canonical JSON of
the identity) into the run id, so two runs that differ in any input never
share an id: a request never skips as done, nor aggregates, a run made under
other inputs.  :meth:`ResultsStore.find_runs_like` finds the runs that share
the readable fields but not the identity, and names the identity fields that
differ.  ``code_version`` (the git commit) is recorded but is not part of the
identity.  Its *episodes* are the paired evaluation episodes: for each task and
eval seed, the return of expert + residual and of the expert alone, so that
``diff = return_residual - return_expert``.  ``privileged_used`` records
whether privileged information was handed to the run's representation (NULL:
not reported).

Guarantees:

* :meth:`ResultsStore.record_run` writes the run row (status ``'done'``) and all
  its episodes in one transaction; on any error -- invalid input, constraint
  violation, an exception raised by the episodes iterable midway -- nothing of
  that run is written (a previous failed row, if any, is left as it was).
* Failed runs (:meth:`ResultsStore.record_failure`) are not done:
  :meth:`ResultsStore.is_done` is False, so a driver redoes them on its next
  invocation and a successful ``record_run`` replaces the failed row.
* ``expert_returns`` caches the expert's (deterministic) return per
  (task, eval seed, benchmark version, expert checksum).
* A store of another schema version (e.g. a schema-1 file, whose run ids
  did not cover the run's inputs) is refused with :class:`StoreSchemaError`;
  nothing in it is changed.

The store assumes a single writer (the driver process).  File-backed stores use
WAL journaling so readers can look while the driver writes; foreign keys are
enforced.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import math
import numbers
import sqlite3
from typing import Iterable, Iterator

__all__ = [
    "SCHEMA_VERSION",
    "RUN_ID_FIELDS",
    "ResultsStore",
    "RunAlreadyRecordedError",
    "StoreSchemaError",
    "IDENTITY_FIELDS",
    "identity_diff",
    "run_id_for",
]

SCHEMA_VERSION = 2

#: The readable fields of a run's identity (kept as columns), in the order
#: hashed by :func:`run_id_for`.  The rest of the identity -- every other input
#: that changes the run's result, :data:`IDENTITY_FIELDS` -- is the run's
#: ``identity`` dict, hashed into the id as well (see the module docstring).
RUN_ID_FIELDS = ("entry", "env", "mixture", "representation", "seed", "budget",
                 "benchmark_version")

#: The keys of the ``identity`` dict the protocol's driver records for a run
#: (``protocol.core.run_identity``): kind, entry point, submission version and
#: sha256 of its folder's files, hyperparameters, resolved train steps, full
#: resolved residual SAC config, the tensor-block encoders, representation kwargs, alpha, the env's
#: expert sha256, the task tables' fingerprint, the eval task and seed sets.
#: The store itself accepts any JSON object as identity.
IDENTITY_FIELDS = ("kind", "entry_point", "submission_version", "submission_sha256",
                   "hyperparameters", "train_steps", "residual_sac", "encoder",
                   "representation_kwargs", "alpha", "expert_sha256",
                   "tables_fingerprint", "eval_tasks", "eval_seeds")

_RUN_COLUMNS = ("run_id", "entry", "env", "mixture", "representation", "seed",
                "budget", "code_version", "benchmark_version", "identity",
                "privileged_used", "status", "checksums", "error", "created_at")
#: Keys a caller may put in the ``run`` dict of record_run / record_failure.
_RUN_INPUT_KEYS = frozenset(RUN_ID_FIELDS) | {"run_id", "code_version", "identity",
                                              "privileged_used", "checksums",
                                              "created_at"}
_RUN_REQUIRED = RUN_ID_FIELDS + ("code_version",)
_EPISODE_KEYS = ("task", "eval_seed", "return_residual", "return_expert")
_EXPERT_KEYS = ("task", "eval_seed", "benchmark_version", "expert_sha256",
                "return_expert")
#: Run fields joined onto episode rows by :meth:`ResultsStore.episodes`.
_JOINED_RUN_FIELDS = ("entry", "env", "mixture", "representation", "seed",
                      "budget", "benchmark_version")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT
);
CREATE TABLE IF NOT EXISTS runs (
    run_id            TEXT PRIMARY KEY,
    entry             TEXT NOT NULL,
    env               TEXT NOT NULL,
    mixture           TEXT NOT NULL,
    representation    TEXT NOT NULL,
    seed              INTEGER NOT NULL,
    budget            TEXT NOT NULL,
    code_version      TEXT,
    benchmark_version TEXT NOT NULL,
    identity          TEXT NOT NULL,
    privileged_used   INTEGER CHECK(privileged_used IN (0, 1)),
    status            TEXT NOT NULL CHECK(status IN ('done','failed')),
    checksums         TEXT,
    error             TEXT,
    created_at        TEXT
);
CREATE INDEX IF NOT EXISTS runs_entry ON runs(entry);
CREATE TABLE IF NOT EXISTS episodes (
    run_id          TEXT NOT NULL REFERENCES runs(run_id),
    task            TEXT NOT NULL,
    eval_seed       INTEGER NOT NULL,
    return_residual REAL NOT NULL,
    return_expert   REAL NOT NULL,
    PRIMARY KEY (run_id, task, eval_seed)
);
CREATE TABLE IF NOT EXISTS policies (
    run_id TEXT PRIMARY KEY REFERENCES runs(run_id),
    sha256 TEXT NOT NULL,
    data   BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS expert_returns (
    task              TEXT NOT NULL,
    eval_seed         INTEGER NOT NULL,
    benchmark_version TEXT NOT NULL,
    expert_sha256     TEXT NOT NULL,
    return_expert     REAL NOT NULL,
    PRIMARY KEY (task, eval_seed, benchmark_version, expert_sha256)
);
"""


class RunAlreadyRecordedError(ValueError):
    """Raised when recording over a run that is already done (without replace)."""


class StoreSchemaError(RuntimeError):
    """A store file written under another :data:`SCHEMA_VERSION`."""


# --------------------------------------------------------------------------- #
# Validation helpers
# --------------------------------------------------------------------------- #


def _text(value, key: str) -> str:
    if not isinstance(value, str) or value == "":
        raise ValueError(f"{key} must be a non-empty str, got {value!r}")
    return value


def _int(value, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{key} must be an int, got {value!r}")
    return int(value)


def _finite(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{key} must be a real number, got {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise ValueError(f"{key} must be finite, got {value!r}")
    return f


def _budget(value) -> str:
    """Budgets are stored as text; an int budget is canonicalised to str(int)."""
    if isinstance(value, str):
        return _text(value, "budget")
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return str(int(value))
    raise ValueError(f"budget must be a str or an int, got {value!r}")


def _identity(entry, env, mixture, representation, seed, budget,
              benchmark_version) -> tuple:
    return (_text(entry, "entry"), _text(env, "env"), _text(mixture, "mixture"),
            _text(representation, "representation"), _int(seed, "seed"),
            _budget(budget), _text(benchmark_version, "benchmark_version"))


def _canonical_identity(identity, key: str = "identity") -> str:
    """Canonical JSON text of an identity dict (sorted keys, compact, no NaN)."""
    if identity is None:
        identity = {}
    if not isinstance(identity, dict):
        raise ValueError(f"{key} must be a dict (JSON object) or None, got {identity!r}")
    try:
        return json.dumps(identity, sort_keys=True, separators=(",", ":"),
                          allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{key} is not JSON-serializable: {exc}") from None


def run_id_for(entry: str, env: str, mixture: str, representation: str, seed: int,
               budget, benchmark_version: str, identity: dict | None = None) -> str:
    """Deterministic run id: first 16 hex digits of the sha256 of the canonical
    JSON list ``[entry, env, mixture, representation, seed, budget,
    benchmark_version, identity]`` (budget as text, seed as int, ``identity``
    the dict of the run's other inputs, ``{}`` if None, keys sorted)."""
    ident = _identity(entry, env, mixture, representation, seed, budget,
                      benchmark_version)
    text = _canonical_identity(identity)
    blob = json.dumps(list(ident) + [json.loads(text)], sort_keys=True,
                      separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


def identity_diff(a: dict | None, b: dict | None) -> list[str]:
    """The keys (sorted) whose values differ between two identity dicts (a key
    present in one only counts as differing)."""
    a, b = a or {}, b or {}
    return sorted(k for k in set(a) | set(b)
                  if k not in a or k not in b
                  or json.dumps(a[k], sort_keys=True) != json.dumps(b[k], sort_keys=True))


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _validate_run(run: dict) -> dict:
    """Check a run dict and return the normalized column values (no status)."""
    if not isinstance(run, dict):
        raise ValueError(f"run must be a dict, got {type(run).__name__}")
    unknown = sorted(set(run) - _RUN_INPUT_KEYS)
    if unknown:
        raise ValueError(f"run has unknown key(s) {unknown}; allowed: "
                         f"{sorted(_RUN_INPUT_KEYS)}")
    for key in _RUN_REQUIRED:
        if key not in run:
            raise ValueError(f"run is missing required key {key!r}")
    ident = _identity(*(run[k] for k in RUN_ID_FIELDS))
    identity = _canonical_identity(run.get("identity"))
    rid = run_id_for(*ident, json.loads(identity))
    if "run_id" in run and run["run_id"] != rid:
        raise ValueError(f"run_id {run['run_id']!r} does not match its fields "
                         f"(expected {rid!r})")
    checksums = run.get("checksums")
    if checksums is not None:
        if not isinstance(checksums, dict):
            raise ValueError(f"checksums must be a dict or None, got {checksums!r}")
        try:
            checksums = json.dumps(checksums, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"checksums is not JSON-serializable: {exc}") from None
    created_at = run.get("created_at")
    created_at = _now() if created_at is None else _text(created_at, "created_at")
    row = dict(zip(RUN_ID_FIELDS, ident))
    code_version = run["code_version"]
    if code_version is not None:
        code_version = _text(code_version, "code_version")
    privileged_used = run.get("privileged_used")
    if privileged_used is not None:
        if not isinstance(privileged_used, bool):
            raise ValueError(f"privileged_used must be True, False or None, got "
                             f"{privileged_used!r}")
        privileged_used = int(privileged_used)
    row.update(run_id=rid, code_version=code_version, identity=identity,
               privileged_used=privileged_used, checksums=checksums,
               created_at=created_at)
    return row


def _validate_episode(ep, i: int) -> tuple:
    if not isinstance(ep, dict):
        raise ValueError(f"episode {i} must be a dict, got {type(ep).__name__}")
    unknown = sorted(set(ep) - set(_EPISODE_KEYS))
    if unknown:
        raise ValueError(f"episode {i} has unknown key(s) {unknown}")
    for key in _EPISODE_KEYS:
        if key not in ep:
            raise ValueError(f"episode {i} is missing required key {key!r}")
    return (_text(ep["task"], f"episode {i} task"),
            _int(ep["eval_seed"], f"episode {i} eval_seed"),
            _finite(ep["return_residual"], f"episode {i} return_residual"),
            _finite(ep["return_expert"], f"episode {i} return_expert"))


def _decode_run(row: sqlite3.Row) -> dict:
    d = dict(row)
    if d.get("checksums") is not None:
        d["checksums"] = json.loads(d["checksums"])
    if d.get("identity") is not None:
        d["identity"] = json.loads(d["identity"])
    if d.get("privileged_used") is not None:
        d["privileged_used"] = bool(d["privileged_used"])
    return d


# --------------------------------------------------------------------------- #
# The store
# --------------------------------------------------------------------------- #


class ResultsStore:
    """SQLite-backed results store (see the module docstring).

    ``path`` is a file path or ``":memory:"``.  Usable as a context manager
    (closes on exit).
    """

    run_id_for = staticmethod(run_id_for)

    def __init__(self, path):
        self.path = str(path)
        # isolation_level=None: we issue BEGIN/COMMIT/ROLLBACK ourselves, so a
        # transaction spans exactly the block in _transaction().
        self._conn = sqlite3.connect(self.path, isolation_level=None)
        try:
            self._conn.row_factory = sqlite3.Row
            self._conn.execute("PRAGMA foreign_keys=ON")
            if self.path != ":memory:" and not self.path.startswith("file::memory:"):
                self._conn.execute("PRAGMA journal_mode=WAL")
            self._init_schema()
        except BaseException:
            self._conn.close()
            raise

    # -- lifecycle ---------------------------------------------------------- #

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> "ResultsStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: committed if the block succeeds, rolled back
        (nothing written) if it raises anything."""
        conn = self._conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        else:
            conn.execute("COMMIT")

    def _init_schema(self) -> None:
        with self._transaction() as conn:
            has_meta = conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type='table' AND name='meta'").fetchone()
            row = None if has_meta is None else conn.execute(
                "SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is not None and row["value"] != str(SCHEMA_VERSION):
                raise StoreSchemaError(
                    f"{self.path}: results store schema_version {row['value']}; this "
                    f"residual-bench reads schema_version {SCHEMA_VERSION} (runs are "
                    f"identified by every input that changes their result, which "
                    f"schema {row['value']} did not record, so its runs cannot be "
                    f"resumed or ranked): move the file away or pass another store "
                    f"path, and rerun")
            for stmt in filter(None, (s.strip() for s in _SCHEMA.split(";"))):
                conn.execute(stmt)
            if row is None:
                conn.execute("INSERT INTO meta(key, value) VALUES ('schema_version', ?)",
                             (str(SCHEMA_VERSION),))

    def bind_tables(self, version: str, fingerprint: str) -> None:
        """Record the task tables' fingerprint for ``version``, or refuse a store
        whose results were made under different tables (after recalibration,
        old runs and cached expert returns would silently mix with new ones)."""
        key = f"tables_{_text(version, 'version')}"
        fingerprint = _text(fingerprint, "fingerprint")
        with self._transaction() as conn:
            row = conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
            if row is None:
                conn.execute("INSERT INTO meta(key, value) VALUES (?, ?)", (key, fingerprint))
            elif row["value"] != fingerprint:
                raise ValueError(
                    f"{self.path} holds results made under other {version} task tables "
                    f"(fingerprint {row['value']}, the installed tables are {fingerprint}); "
                    f"they are not comparable: use another store or move this one away")

    @property
    def schema_version(self) -> int:
        row = self._conn.execute(
            "SELECT value FROM meta WHERE key='schema_version'").fetchone()
        return int(row["value"])

    # -- runs ---------------------------------------------------------------- #

    def _status(self, run_id: str):
        row = self._conn.execute("SELECT status FROM runs WHERE run_id=?",
                                 (run_id,)).fetchone()
        return None if row is None else row["status"]

    def is_done(self, run_id: str) -> bool:
        """True iff the run is recorded with status 'done' (failed -> False)."""
        return self._status(run_id) == "done"

    def find_runs_like(self, spec: dict) -> list[dict]:
        """Runs that share ``spec``'s readable fields (:data:`RUN_ID_FIELDS`)
        but not its identity: the run rows (see :meth:`runs`) with an extra key
        ``differs``, the identity fields (sorted) in which each differs from
        ``spec.get("identity")``.  Such runs were made under other inputs
        (another train_steps, SAC config, expert, ...): they are neither
        resumed nor aggregated for ``spec``; this tells the caller why."""
        ident = _identity(*(spec[k] for k in RUN_ID_FIELDS))
        identity = json.loads(_canonical_identity(spec.get("identity")))
        rid = run_id_for(*ident, identity)
        out = []
        for r in self.runs(**dict(zip(RUN_ID_FIELDS, ident))):
            if r["run_id"] != rid:
                out.append(dict(r, differs=identity_diff(r["identity"], identity)))
        return out

    def record_run(self, run: dict, episodes: Iterable[dict], *,
                   replace: bool = False, policy: bytes | None = None) -> str:
        """Record a finished run and all its episodes atomically; return run_id.

        ``run`` needs the readable identity fields (:data:`RUN_ID_FIELDS`) and
        ``code_version`` (may be None); optional ``identity`` (dict of the
        run's other inputs, default ``{}``), ``run_id`` (must match the
        fields and identity), ``privileged_used`` (bool or None),
        ``checksums`` (dict, stored as JSON) and ``created_at`` (default: now,
        UTC ISO 8601).  Each episode needs exactly ``task``,
        ``eval_seed``, ``return_residual``, ``return_expert`` with finite
        returns.  At least one episode is required; duplicate (task, eval_seed)
        pairs are rejected.  ``policy`` (bytes: the trained residual policy's
        flax msgpack) is kept with the run (:meth:`policy`); its sha256 must be
        the run's ``checksums["policy"]`` when that is set.

        Raises ``ValueError`` naming the bad key/value, and
        :class:`RunAlreadyRecordedError` if the run is already done and
        ``replace`` is False.  A failed row is replaced.  On any error nothing
        of the run is written.
        """
        row = _validate_run(run)
        rid = row["run_id"]
        digest = None
        if policy is not None:
            if not isinstance(policy, (bytes, bytearray)) or not policy:
                raise ValueError(f"run {rid}: policy must be non-empty bytes, got {type(policy).__name__}")
            policy = bytes(policy)
            digest = hashlib.sha256(policy).hexdigest()
            want = (json.loads(row["checksums"]) if row.get("checksums") else {}).get("policy")
            if want is not None and want != digest:
                raise ValueError(f"run {rid}: policy bytes hash to {digest}, the run's "
                                 f"checksums say {want}")
        with self._transaction() as conn:
            status = self._status(rid)
            if status == "done" and not replace:
                raise RunAlreadyRecordedError(
                    f"run {rid} is already done; pass replace=True to overwrite")
            if status is not None:
                conn.execute("DELETE FROM policies WHERE run_id=?", (rid,))
                conn.execute("DELETE FROM episodes WHERE run_id=?", (rid,))
                conn.execute("DELETE FROM runs WHERE run_id=?", (rid,))
            row = dict(row, status="done", error=None)
            conn.execute(
                f"INSERT INTO runs({','.join(_RUN_COLUMNS)}) "
                f"VALUES ({','.join('?' * len(_RUN_COLUMNS))})",
                tuple(row[c] for c in _RUN_COLUMNS))
            seen = set()
            n = 0
            for i, ep in enumerate(episodes):
                values = _validate_episode(ep, i)
                key = values[:2]
                if key in seen:
                    raise ValueError(
                        f"episode {i}: duplicate (task, eval_seed) = {key!r}")
                seen.add(key)
                conn.execute(
                    "INSERT INTO episodes(run_id, task, eval_seed, return_residual, "
                    "return_expert) VALUES (?,?,?,?,?)", (rid,) + values)
                n += 1
            if n == 0:
                raise ValueError(f"run {rid}: no episodes (a done run needs >= 1)")
            if policy is not None:
                conn.execute("INSERT INTO policies(run_id, sha256, data) VALUES (?,?,?)",
                             (rid, digest, policy))
        return rid

    def policy(self, run_id: str) -> tuple[bytes, str] | None:
        """``(bytes, sha256)`` of the run's trained residual policy, or None
        when the run recorded none (agents, runs recorded before policies were
        kept)."""
        row = self._conn.execute("SELECT data, sha256 FROM policies WHERE run_id=?",
                                 (run_id,)).fetchone()
        return None if row is None else (bytes(row["data"]), row["sha256"])

    def record_failure(self, run: dict, error: str, *, replace: bool = False) -> str:
        """Record a failed run (status 'failed', no episodes); return run_id.

        ``run`` is validated as in :meth:`record_run`.  A previous failed row
        is overwritten; a done run raises :class:`RunAlreadyRecordedError`
        unless ``replace`` (which then drops its episodes).
        """
        row = _validate_run(run)
        if not isinstance(error, str):
            raise ValueError(f"error must be a str, got {error!r}")
        rid = row["run_id"]
        with self._transaction() as conn:
            status = self._status(rid)
            if status == "done" and not replace:
                raise RunAlreadyRecordedError(
                    f"run {rid} is already done; pass replace=True to mark it failed")
            if status is not None:
                conn.execute("DELETE FROM policies WHERE run_id=?", (rid,))
                conn.execute("DELETE FROM episodes WHERE run_id=?", (rid,))
                conn.execute("DELETE FROM runs WHERE run_id=?", (rid,))
            row = dict(row, status="failed", error=error)
            conn.execute(
                f"INSERT INTO runs({','.join(_RUN_COLUMNS)}) "
                f"VALUES ({','.join('?' * len(_RUN_COLUMNS))})",
                tuple(row[c] for c in _RUN_COLUMNS))
        return rid

    def runs(self, entry: str | None = None, **filters) -> list[dict]:
        """Run rows as dicts (``checksums`` and ``identity`` decoded,
        ``privileged_used`` a bool or None), filtered by equality on
        any run column (a list/tuple/set value means "one of").  ``entry=None``
        means all entries.  Ordered by the identity fields, then run_id."""
        if entry is not None:
            filters["entry"] = entry
        where, params = [], []
        for key, value in filters.items():
            if key not in _RUN_COLUMNS:
                raise ValueError(f"unknown run filter {key!r}; columns: {_RUN_COLUMNS}")
            if isinstance(value, (list, tuple, set, frozenset)):
                value = list(value)
                if not value:
                    return []
                where.append(f"{key} IN ({','.join('?' * len(value))})")
                params.extend(value)
            elif value is None:
                where.append(f"{key} IS NULL")
            else:
                where.append(f"{key} = ?")
                params.append(value)
        sql = "SELECT * FROM runs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY " + ", ".join(RUN_ID_FIELDS) + ", run_id"
        return [_decode_run(r) for r in self._conn.execute(sql, params)]

    def episodes(self, run_ids: Iterable[str] | None = None,
                 entry: str | None = None) -> list[dict]:
        """Episode rows joined with their run's fields.

        Each dict has run_id, entry, env, mixture, representation, seed, budget,
        benchmark_version, task, eval_seed, return_residual, return_expert and
        ``diff = return_residual - return_expert``.  Filters combine with AND;
        ordered by run fields, task, eval_seed.
        """
        where, params = [], []
        if run_ids is not None:
            run_ids = list(run_ids)
            if not run_ids:
                return []
            where.append(f"e.run_id IN ({','.join('?' * len(run_ids))})")
            params.extend(run_ids)
        if entry is not None:
            where.append("r.entry = ?")
            params.append(entry)
        cols = ", ".join(f"r.{c}" for c in _JOINED_RUN_FIELDS)
        sql = (f"SELECT e.run_id, {cols}, e.task, e.eval_seed, e.return_residual, "
               f"e.return_expert FROM episodes e JOIN runs r ON r.run_id = e.run_id")
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += (" ORDER BY " + ", ".join(f"r.{c}" for c in _JOINED_RUN_FIELDS)
                + ", e.task, e.eval_seed")
        out = []
        for r in self._conn.execute(sql, params):
            d = dict(r)
            d["diff"] = d["return_residual"] - d["return_expert"]
            out.append(d)
        return out

    def episodes_checksum(self, entry: str, run_ids: Iterable[str] | None = None) -> str:
        """sha256 hex of the canonical JSON of ``entry``'s episode rows
        (restricted to ``run_ids`` when given: the runs of one request).

        Rows are ``{run fields (entry, env, mixture, representation, seed,
        budget, benchmark_version), task, eval_seed, return_residual,
        return_expert}`` sorted by (run fields, task, eval_seed); JSON with
        sorted keys, compact separators, floats as repr.  Independent of
        insertion order, run_id, code_version and timestamps; changes when any
        return changes.  An entry without episodes hashes ``[]``.
        """
        keys = _JOINED_RUN_FIELDS + _EPISODE_KEYS
        rows = [{k: ep[k] for k in keys}
                for ep in self.episodes(run_ids=run_ids, entry=entry)]
        rows.sort(key=lambda d: tuple(d[k] for k in _JOINED_RUN_FIELDS)
                  + (d["task"], d["eval_seed"]))
        blob = json.dumps(rows, sort_keys=True, separators=(",", ":"),
                          allow_nan=False, ensure_ascii=False)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    # -- expert-return cache ------------------------------------------------- #

    def get_expert_return(self, task: str, eval_seed: int, benchmark_version: str,
                          expert_sha256: str) -> float | None:
        """Cached expert return, or None if not cached."""
        row = self._conn.execute(
            "SELECT return_expert FROM expert_returns WHERE task=? AND eval_seed=? "
            "AND benchmark_version=? AND expert_sha256=?",
            (task, _int(eval_seed, "eval_seed"), benchmark_version,
             expert_sha256)).fetchone()
        return None if row is None else float(row["return_expert"])

    def put_expert_returns(self, rows: Iterable[dict], *, replace: bool = False) -> int:
        """Cache expert returns atomically; return how many rows were new.

        Each row needs exactly task, eval_seed, benchmark_version,
        expert_sha256, return_expert (finite).  Re-putting an identical value is
        a no-op; a different value for a cached key means the expert is not
        deterministic and raises ``ValueError`` unless ``replace``.  On any
        error nothing is written.
        """
        new = 0
        with self._transaction() as conn:
            for i, r in enumerate(rows):
                if not isinstance(r, dict):
                    raise ValueError(f"expert row {i} must be a dict")
                unknown = sorted(set(r) - set(_EXPERT_KEYS))
                if unknown:
                    raise ValueError(f"expert row {i} has unknown key(s) {unknown}")
                for key in _EXPERT_KEYS:
                    if key not in r:
                        raise ValueError(f"expert row {i} is missing required key {key!r}")
                key = (_text(r["task"], f"expert row {i} task"),
                       _int(r["eval_seed"], f"expert row {i} eval_seed"),
                       _text(r["benchmark_version"], f"expert row {i} benchmark_version"),
                       _text(r["expert_sha256"], f"expert row {i} expert_sha256"))
                value = _finite(r["return_expert"], f"expert row {i} return_expert")
                old = conn.execute(
                    "SELECT return_expert FROM expert_returns WHERE task=? AND "
                    "eval_seed=? AND benchmark_version=? AND expert_sha256=?",
                    key).fetchone()
                if old is None:
                    new += 1
                elif old["return_expert"] == value:
                    continue
                elif not replace:
                    raise ValueError(
                        f"expert row {i}: cached return_expert {old['return_expert']!r} "
                        f"!= {value!r} for {key!r} (expert not deterministic?)")
                conn.execute(
                    "INSERT OR REPLACE INTO expert_returns(task, eval_seed, "
                    "benchmark_version, expert_sha256, return_expert) VALUES (?,?,?,?,?)",
                    key + (value,))
        return new
