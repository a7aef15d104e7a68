"""Verify a board entry without retraining: reload its shipped residual
policies and re-run their paired episodes.

``verify_entry_file(entry_path)``:

1. rebuilds a store in memory from the board's exported runs
   (:mod:`protocol.export`: ``runs/<id>.json``, ``policies/<id>.msgpack``) --
   a run whose fields or identity were edited no longer hashes to its id, a
   policy whose bytes changed no longer matches the run's sha256 -- and
   checks the entry against it (``board.entry.verify_entry``: episodes
   checksum, aggregates, privilege), so an edited entry or episode fails;
2. checks that the installed benchmark is the one the runs were made under:
   the task tables' fingerprint, the expert's sha256 and the submission
   folder's sha256;
3. re-runs a seeded random sample of each run's paired episodes (``sample``
   per run; ``all_episodes`` for every one) with the shipped policy, and the
   expert alone on the same task and seed, and compares both returns with the
   stored ones.

On the platform the runs were made on (``protocol.platform``: the numeric
stack and the CPU, recorded in each run's info) the returns are reproduced
exactly (every random draw is seeded, the evaluation actor is deterministic),
or within ``tolerance`` (return points); a mismatch fails. Elsewhere a
last-bit difference can decide whether a chaotic episode falls, so no single
episode is expected to match (the hashes, the checksum and the identities
above are checked on every platform). But an honest re-run there is another
draw of the same episode, as likely to come out above the stored one as below:
the differences ``stored diff - re-run diff`` of one entry (a curve row: one
env, mixture, representation and checkpoint) are symmetric about 0. A sample
whose differences lean to one side (exact sign test, :func:`check_drift`,
p < :data:`DRIFT_P` over all the groups one call tests, Bonferroni) fails:
stored returns that are systematically higher (or lower) than the policy gives.
It has power only with enough differing episodes: 11 at the least for one
group, so ``--all`` rather than the default sample. A few edited episodes
among many, on another platform, still pass. Any failure raises
:class:`VerificationError` naming the entry, run, task and seed (or, for a
lean, the entry and the counts).

``verify_board`` also takes the board's learning-curve rows by ``ENV/NAME``
(``hopper/action_rg``; ``ENV/NAME@STEPS`` for another checkpoint than the
standard budget's): the curve runs of that row, at that checkpoint, through
``curves.verify_curves`` (policy sha256, run identity, re-run returns; its
later evaluations on the ramp and switch suites included).
"""

from __future__ import annotations

import os
import re

import numpy as np

from residual_bench._resources import data_dir
from residual_bench.protocol import core, export, platform, stats
from residual_bench.protocol.board.entry import read_entry, verify_entry

__all__ = ["VerificationError", "verify_entry_file", "verify_board", "verify_curve_row", "residual_actor",
           "check_installed", "submission_folder", "spec_of", "rerun_paired", "elsewhere_tally", "count_elsewhere",
           "DRIFT_P", "check_drift"]

#: Family-wise level of :func:`check_drift`: over all the groups one verify
#: call tests, the chance that honest results made on another platform fail.
DRIFT_P = 1e-3


class VerificationError(ValueError):
    """A board entry, one of its runs, episodes or policies does not verify."""


def submission_folder(row, submission_dir=None):
    """The submission folder a run was trained with, checked by its sha256."""
    ident = row["identity"]
    want = ident.get("submission_sha256")
    if submission_dir is not None:
        candidates = [submission_dir]
    else:
        root = data_dir("agents") / "baselines"
        candidates = [root / row["entry"], root / row["representation"]]
    for folder in candidates:
        if os.path.isdir(folder) and (want is None or core.folder_sha256(folder) == want):
            return os.fspath(folder)
    raise VerificationError(
        f"run {row['run_id']} ({row['entry']}): no submission folder with sha256 {want} "
        f"(looked at {[os.fspath(c) for c in candidates]}); pass the submission's folder "
        f"(--submission) as it was when the run was trained")


def spec_of(row, folder):
    """The run-spec fields a representation env and its actor are rebuilt from."""
    ident = row["identity"]
    return {"entry_point": ident["entry_point"], "submission_dir": folder,
            "hyperparameters": ident.get("hyperparameters") or {},
            "representation": row["representation"], "benchmark_version": row["benchmark_version"],
            "env": row["env"], "kind": ident["kind"]}


def residual_actor(row, policy, spec, factory, task, seed):
    """The deterministic evaluation actor of a run's shipped ``policy`` (bytes),
    built as training built it: the run's SAC config and encoders on the
    representation's observation spec. Only the policy network is built (its
    parameter shapes traced, not computed): no replay, critic or optimiser state,
    nothing compiled but the act function, which every actor of that network shares."""
    import flax.serialization
    import jax

    from residual_bench.agents import make_environment_spec
    from residual_bench.agents.sac import SACConfig
    from residual_bench.agents.sac.acting import SACActor, dummy_batch
    from residual_bench.agents.sac.networks import SACNetworks
    from residual_bench.features.encoders import make_encoder

    ident = row["identity"]
    cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in ident["residual_sac"].items()}
    env = core.make_rep_env(core.residual_env(task, seed, alpha=ident["alpha"]), spec, factory)
    env_spec = make_environment_spec(env)
    encoder = make_encoder(env_spec.observations, **ident["encoder"])
    networks = SACNetworks(env_spec.actions.shape[0], SACConfig(**cfg), encoder)
    template = jax.eval_shape(networks.policy.init, jax.random.PRNGKey(0), dummy_batch(env_spec.observations))
    try:
        params = flax.serialization.from_bytes(template, policy)
    except (ValueError, KeyError, TypeError) as exc:
        raise VerificationError(f"run {row['run_id']}: the shipped policy does not fit the run's "
                                f"network ({exc})") from None
    return SACActor(networks, params=params, deterministic=True)


def rerun_paired(where, row, spec, factory, actor, episode, tolerance, strict=True):
    """Re-run one stored paired episode (``task``, ``eval_seed``, ``return_residual``,
    ``return_expert``): the residual ``actor`` and the expert alone on the same task
    and seed. Raises :class:`VerificationError` (``where``, task, seed) when either
    return is further than ``tolerance`` from the stored one (unless ``strict`` is
    false: an episode stored on another platform). Returns ``(deviation, drift)``:
    the larger of the two returns' deviations, and the stored paired diff minus
    the re-run one (0.0 where both returns are within ``tolerance``)."""
    task, s = episode["task"], int(episode["eval_seed"])
    env = core.make_rep_env(core.residual_env(task, s, alpha=row["identity"]["alpha"]), spec, factory)
    worst = 0.0
    got = {}
    for what, value, want in (("residual", core.run_episode(env, actor), episode["return_residual"]),
                              ("expert", core.expert_return(task, s), episode["return_expert"])):
        got[what] = float(value)
        dev = abs(float(value) - float(want))
        worst = max(worst, dev)
        if strict and dev > tolerance:
            raise VerificationError(f"{where} {task} seed {s}: re-run {what} return {value!r} != stored "
                                    f"{want!r} (|diff| {dev:.6g} > tolerance {tolerance})")
    if worst <= tolerance:
        return worst, 0.0
    stored = float(episode["return_residual"]) - float(episode["return_expert"])
    return worst, stored - (got["residual"] - got["expert"])


def elsewhere_tally():
    """An empty count of re-run episodes whose results were made on another platform
    (``drifts``: group -> the episodes' ``stored diff - re-run diff``, see
    :func:`check_drift`; ``lean``: group -> its sign test, filled by it)."""
    return {"episodes": 0, "within_tolerance": 0, "max_abs_deviation": 0.0, "differences": [],
            "drifts": {}, "lean": {}}


def count_elsewhere(tally, dev, tolerance, elsewhere, drift, group):
    """Count one re-run episode of a result made on another platform (``elsewhere``:
    what differs, from ``platform.difference``), whose deviation ``dev`` was not
    failed, and its ``drift`` (from :func:`rerun_paired`) under ``group`` (what
    :func:`check_drift` tests together: one entry, one curve row)."""
    tally["episodes"] += 1
    tally["within_tolerance"] += int(dev <= tolerance)
    tally["max_abs_deviation"] = max(tally["max_abs_deviation"], dev)
    tally["drifts"].setdefault(group, []).append(float(drift))
    if elsewhere not in tally["differences"]:
        tally["differences"].append(elsewhere)


def add_elsewhere(into, tally):
    """Add the counts of ``tally`` (:func:`elsewhere_tally`, before :func:`check_drift`)
    into ``into``, as if its episodes had been counted there with :func:`count_elsewhere`."""
    into["episodes"] += tally["episodes"]
    into["within_tolerance"] += tally["within_tolerance"]
    into["max_abs_deviation"] = max(into["max_abs_deviation"], tally["max_abs_deviation"])
    for group, drifts in tally["drifts"].items():
        into["drifts"].setdefault(group, []).extend(drifts)
    into["differences"] += [d for d in tally["differences"] if d not in into["differences"]]


def check_drift(tally, level=DRIFT_P):
    """Sign-test each group's drifts (:func:`stats.sign_test`) and record it in
    ``tally["lean"]``; raises :class:`VerificationError` for the first group whose
    p-value is below ``level`` divided by the number of groups (Bonferroni), i.e.
    whose stored paired diffs are systematically above (or below) their re-runs."""
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0 < level <= 1:
        raise ValueError(f"drift level must be a probability in (0, 1], got {level!r}")
    cut = level / max(1, len(tally["drifts"]))
    for g in sorted(tally["drifts"]):
        t = tally["lean"][g] = stats.sign_test(tally["drifts"][g]).to_dict()
        if t["p"] < cut:
            side = "above" if t["above"] > t["below"] else "below"
            raise VerificationError(
                f"{g}: made on another platform, its stored paired diffs are systematically {side} what "
                f"the shipped policies give here: of {t['n']} re-run episodes {t['above']} stored higher, "
                f"{t['below']} lower, mean stored - re-run {t['mean']:+.1f} (sign test p = {t['p']:.2g} < "
                f"{cut:.2g}); a re-run on another CPU comes out above or below at random "
                f"({' | '.join(tally['differences'])})")


def check_installed(row):
    """The installed task tables and expert are the ones the run was made under."""
    from residual_bench.registry import tables_fingerprint

    ident, rid = row["identity"], row["run_id"]
    fp = tables_fingerprint(row["benchmark_version"])
    if ident.get("tables_fingerprint") != fp:
        raise VerificationError(f"run {rid}: made under task tables {ident.get('tables_fingerprint')}, "
                                f"the installed {row['benchmark_version']} tables are {fp}")
    sha = core.expert_sha256(row["env"])
    if ident.get("expert_sha256") != sha:
        raise VerificationError(f"run {rid}: made with expert {ident.get('expert_sha256')}, the shipped "
                                f"{row['env']} expert is {sha}")


def verify_entry_file(entry_path, board_dir=None, *, sample=3, all_episodes=False, seed=0,
                      tolerance=0.0, submission_dir=None, log=print, drift_level=DRIFT_P):
    """Verify one entry file (see the module docstring); returns a report dict
    ``{"entry", "runs", "episodes_checked", "episodes_total", "max_abs_deviation",
    "other_platform"}``. ``drift_level``: :func:`check_drift`'s level."""
    from residual_bench.protocol.store import ResultsStore

    if isinstance(sample, bool) or not isinstance(sample, int) or sample < 1:
        raise ValueError(f"sample must be a positive int (episodes per run), got {sample!r}")
    if not (isinstance(tolerance, (int, float)) and np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a finite number >= 0 (return points), got {tolerance!r}")
    entry_path = os.fspath(entry_path)
    board_dir = board_dir or os.path.dirname(os.path.dirname(os.path.abspath(entry_path)))
    try:
        data = read_entry(entry_path)
    except ValueError as exc:
        raise VerificationError(str(exc)) from None
    name = data["entry"]
    run_ids = data.get("run_ids")
    if not run_ids:
        raise VerificationError(f"entry {name!r}: lists no run ids (schema 1); it cannot be verified")
    with ResultsStore(":memory:") as store:
        try:
            rows = export.import_runs(board_dir, store, run_ids)
        except export.ExportError as exc:
            raise VerificationError(f"entry {name!r}: {exc}") from None
        try:
            verify_entry(data, store)
        except ValueError as exc:
            raise VerificationError(str(exc)) from None
        policies = {rid: store.policy(rid) for rid in run_ids}
        episodes = {rid: store.episodes(run_ids=[rid]) for rid in run_ids}
    rng = np.random.default_rng(seed)
    checked, total, worst = 0, 0, 0.0
    other = elsewhere_tally()
    for row in sorted(rows, key=lambda r: r["run_id"]):
        rid = row["run_id"]
        eps = episodes[rid]
        total += len(eps)
        if row["identity"].get("kind") != "representation":
            log(f"[verify] {name} run {rid}: an agent run ships no residual policy; episodes not re-run")
            continue
        if policies[rid] is None:
            raise VerificationError(f"entry {name!r}: run {rid} shipped no policy; it cannot be verified")
        check_installed(row)
        folder = submission_folder(row, submission_dir)
        spec = spec_of(row, folder)
        factory = core.entry_point(spec)
        pick = range(len(eps)) if all_episodes else sorted(rng.choice(len(eps), min(sample, len(eps)),
                                                                      replace=False))
        elsewhere = platform.difference(_run_platform(row))
        actor = None
        for i in pick:
            ep = eps[int(i)]
            task, s = ep["task"], int(ep["eval_seed"])
            if actor is None:
                actor = residual_actor(row, policies[rid][0], spec, factory, task, s)
            dev, drift = rerun_paired(f"entry {name!r}: run {rid}", row, spec, factory, actor, ep, tolerance,
                                      strict=elsewhere is None)
            if elsewhere is None:
                worst = max(worst, dev)
            else:
                count_elsewhere(other, dev, tolerance, elsewhere, drift, f"entry {name!r}")
            checked += 1
        log(f"[verify] {name} run {rid} ({row['env']}, seed {row['seed']}): {len(pick)} of {len(eps)} "
            + ("episodes reproduced" if elsewhere is None else
               f"episodes re-run; made on another platform ({elsewhere}): policy and identity verified, "
               "returns compared as a sample (check_drift)"))
    check_drift(other, drift_level)
    return {"entry": name, "runs": len(rows), "episodes_checked": checked, "episodes_total": total,
            "max_abs_deviation": worst, "other_platform": other}


def _run_platform(row):
    """The platform a run was made on, from its run info (None before it was recorded)."""
    import json

    try:
        return json.loads((row.get("checksums") or {}).get("run_info") or "{}").get("platform")
    except (TypeError, ValueError):
        return None


_CURVE_ROW = re.compile(r"(?P<env>[a-z0-9_]+)/(?P<name>[^@/]+)(?:@(?P<steps>\d+))?")


def verify_curve_row(board_dir, name, *, sample=3, all_episodes=False, seed=0, tolerance=0.0,
                     submission_dir=None, drift_level=DRIFT_P, workers=1):
    """Verify one learning-curve row of the board, ``ENV/NAME[@STEPS]`` (see the
    module doc), its runs in ``workers`` processes; returns a report shaped like
    :func:`verify_entry_file`'s."""
    from residual_bench import benchmark
    from residual_bench.protocol import curves
    from residual_bench.protocol.board.curve_board import curve_budget, curve_entries, default_checkpoints

    m = _CURVE_ROW.fullmatch(name)
    if m is None:
        raise ValueError(f"not a learning-curve row {name!r}: expected ENV/NAME or ENV/NAME@STEPS, "
                         "e.g. 'hopper/action_rg' or 'hopper/action_rg@50000'")
    if submission_dir is not None:
        raise ValueError(f"{name!r} is a learning-curve row of the board, trained from a built-in "
                         "baseline: --submission applies to a third party's entry")
    version = benchmark.default_version()
    cdir = curves.default_out(version, board_dir)
    cp = int(m["steps"]) if m["steps"] else default_checkpoints(version)[0]
    rows = curve_entries(cdir, cp, version=version) if curves.has_runs(cdir) else []
    match = [e for e in rows if e["env"] == m["env"] and e["entry"] == m["name"]]
    if not match:
        known = [f"{e['env']}/{e['entry']}" for e in rows]
        raise ValueError(f"unknown learning-curve row {name!r}: the rows of {cdir} at {cp} steps are "
                         f"{known}")
    (row,) = match
    rep = curves.verify_curves(cdir, sample=sample, seed=seed, tolerance=tolerance, log=lambda *a: None,
                               runs=row["run_ids"], checkpoints=[cp], all_episodes=all_episodes,
                               drift_level=drift_level, workers=workers)
    return {"entry": f"{m['env']}/{m['name']} @ {curve_budget(cp)}", "runs": rep["runs"],
            "episodes_checked": rep["episodes"], "episodes_total": rep["episodes_total"],
            "max_abs_deviation": rep["max_abs_deviation"], "other_platform": rep["other_platform"]}


def verify_board(board_dir="leaderboard", entries=None, *, workers=1, **kw):
    """Verify the named entries (default: every entry under ``board_dir/entries``);
    a name ``ENV/NAME[@STEPS]`` is a learning-curve row (:func:`verify_curve_row`,
    its runs in ``workers`` processes). Returns the reports."""
    from residual_bench.protocol import curves

    curves.check_workers(workers)
    entries_dir = os.path.join(board_dir, "entries")
    if entries is None:
        if not os.path.isdir(entries_dir):
            raise ValueError(f"no entries folder {entries_dir}")
        entries = sorted(n[:-5] for n in os.listdir(entries_dir) if n.endswith(".json"))
    reports = []
    for e in entries:
        if "/" in e and not os.path.exists(e):
            reports.append(verify_curve_row(board_dir, e, workers=workers, **kw))
            continue
        path = e if e.endswith(".json") and os.path.exists(e) else os.path.join(entries_dir, f"{e}.json")
        if not os.path.exists(path):
            known = sorted(n[:-5] for n in os.listdir(entries_dir)) if os.path.isdir(entries_dir) else []
            raise ValueError(f"unknown entry {e!r}; entries in {entries_dir}: {known}")
        reports.append(verify_entry_file(path, board_dir, **kw))
    return reports
