"""A store's runs as files, so a board can be committed, rebuilt and verified
without the SQLite file.

Under a board folder (``leaderboard/``):

* ``runs/<run_id>.json`` -- the run's row (readable fields, identity,
  checksums, privilege, code version, date) and its paired episodes;
* ``policies/<run_id>.msgpack`` + ``.sha256`` -- the trained residual policy
  (flax msgpack), whose sha256 is also the run's ``checksums["policy"]``.

Floats are written with ``repr`` (JSON), so a store rebuilt by
:func:`import_runs` has the same ``episodes_checksum`` as the one exported.
"""

from __future__ import annotations

import json
import os

from residual_bench.agents import checkpoint

__all__ = ["RUNS_DIR", "POLICIES_DIR", "ExportError", "export_runs", "import_runs", "policy_path"]

RUNS_DIR = "runs"
POLICIES_DIR = "policies"
_ROW_KEYS = ("run_id", "entry", "env", "mixture", "representation", "seed", "budget",
             "benchmark_version", "identity", "code_version", "privileged_used", "checksums",
             "created_at")
_EPISODE_KEYS = ("task", "eval_seed", "return_residual", "return_expert")


class ExportError(ValueError):
    """An exported run is missing, malformed or does not match its policy file."""


def policy_path(board_dir, run_id):
    return os.path.join(board_dir, POLICIES_DIR, f"{run_id}.msgpack")


def _run_path(board_dir, run_id):
    return os.path.join(board_dir, RUNS_DIR, f"{run_id}.json")


def export_runs(store, run_ids, board_dir):
    """Write the done runs ``run_ids`` of ``store`` (and their policies) under
    ``board_dir``; returns the run files written."""
    paths = []
    for rid in sorted(set(run_ids)):
        rows = store.runs(run_id=[rid], status="done")
        if not rows:
            raise ExportError(f"run {rid} is not a done run in {store.path}")
        row = {k: rows[0][k] for k in _ROW_KEYS}
        episodes = [{k: ep[k] for k in _EPISODE_KEYS} for ep in store.episodes(run_ids=[rid])]
        pol = store.policy(rid)
        if pol is not None:
            data, _ = pol
            # the sidecar first: a reader never finds a policy without its sha256
            checkpoint.atomic_write(policy_path(board_dir, rid) + ".sha256",
                                    f"{checkpoint.sha256_bytes(data)}  {rid}.msgpack\n")
            checkpoint.atomic_write(policy_path(board_dir, rid), data)
        text = json.dumps({"run": row, "episodes": episodes, "has_policy": pol is not None},
                          indent=1, sort_keys=True, allow_nan=False) + "\n"
        paths.append(checkpoint.atomic_write(_run_path(board_dir, rid), text))
    return paths


def read_run(board_dir, run_id):
    """``(row, episodes, policy_bytes_or_None)`` of an exported run; the policy
    is checked against the run's ``checksums["policy"]``."""
    path = _run_path(board_dir, run_id)
    if not os.path.exists(path):
        raise ExportError(f"run {run_id}: {path} is missing (export the board's runs with its entries)")
    try:
        with open(path, encoding="utf-8") as f:
            blob = json.load(f)
        row, episodes = blob["run"], blob["episodes"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ExportError(f"run {run_id}: {path} is not an exported run ({exc})") from None
    if row.get("run_id") != run_id:
        raise ExportError(f"run {run_id}: {path} holds run {row.get('run_id')!r}")
    policy = None
    if blob.get("has_policy"):
        ppath = policy_path(board_dir, run_id)
        if not os.path.exists(ppath):
            raise ExportError(f"run {run_id}: policy {ppath} is missing")
        with open(ppath, "rb") as f:
            policy = f.read()
        want = (row.get("checksums") or {}).get("policy")
        got = checkpoint.sha256_bytes(policy)
        if want != got:
            raise ExportError(f"run {run_id}: policy {ppath} has sha256 {got}, the run was trained "
                              f"to {want} (checkpoint tampered with or replaced)")
    return row, episodes, policy


def import_runs(board_dir, store, run_ids):
    """Record the exported runs ``run_ids`` (with their policies) into ``store``;
    returns their rows. The store recomputes each run id from its fields and
    identity, so an edited field or identity is refused."""
    rows = []
    for rid in run_ids:
        row, episodes, policy = read_run(board_dir, rid)
        run = {k: row[k] for k in _ROW_KEYS if k in row}
        try:
            store.record_run(run, episodes, policy=policy)
        except ValueError as exc:
            raise ExportError(f"run {rid}: {exc}") from None
        rows.append(row)
    return rows
