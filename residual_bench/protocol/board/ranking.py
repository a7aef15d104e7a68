"""Which entries are ranked, and against which.

Entries are only compared within one **benchmark version and budget**: the
board has one group per ``(version, budget)``, the default benchmark version's
groups first (then newer versions before older), and within a version the
larger budgets first (``paper``, ``standard``, ``quick``, ``smoke``).  Inside
a group every entry falls in exactly one section, tested in this order:

1. ``privileged`` -- the entry is privileged (its manifest declares it, or one
   of its runs was handed privileged information; see
   :func:`entry.entry_privileged`): shown apart, never ranked;
2. ``few_seeds`` -- fewer than :data:`MIN_RANKED_SEEDS` training seeds:
   listed, never ranked.  The seeds counted are those evaluated on every one
   of the entry's (task, representation, mixture) cells (the headline's
   ``n_runs``), capped by the manifest's ``train_seeds``;
3. ``few_tasks`` -- its headline lacks cells of its group's table (the entry's
   ``tasks_missing``, which the learning-curve board sets: a curve run not yet
   evaluated on the ramp and switch suites at that checkpoint): listed, never
   ranked, since ranks compare headlines over the same cells;
4. ``unmeasured`` -- a schema-1 entry, written before privilege was measured:
   listed, never ranked (rebuild it with ``write_entry``);
5. ``ranked`` -- ranked by headline IQM, highest first (an entry without a
   headline last; ties by name), ranks 1, 2, ... within the group.

Each ranked row but the last carries ``gap``: its headline IQM minus the next
row's, with a stratified-bootstrap 95 % interval (:func:`stats.difference_ci`
over the two headlines' runs x tasks matrices, each resampled independently
within each task; widened below 5 runs).  An interval that contains 0 means
the two ranks are not separated at these seeds.  ``gap`` is None when the two
headlines are not over the same (env, task) cells, one cell each (e.g. an
entry that spans two mixtures), or a row has no headline.

A group holding the entry named :data:`REFERENCE_ENTRY` (``raw``: the built-in
baseline that sees the expert's observation only) records it as the group's
``reference``, and every other row of every section carries ``vs_ref``: its
headline IQM minus the reference's, the same interval as ``gap`` (None under
the same conditions).  That is the study's question per row -- does this
representation beat raw observations? -- asked of the privileged and the
listed rows too.

Other sections are ordered the same way, without ranks.  A group whose budget
is in :data:`PIPELINE_CHECK_BUDGETS` (``smoke``) is a pipeline check, not a
result: renderers label it with :data:`PIPELINE_CHECK_LABEL`.
"""

from __future__ import annotations

import dataclasses
import re

from .. import stats
from ..aggregate import env_sort_key, headline_matrices
from ..submission import BUDGETS
from .entry import entry_privileged, privilege_measured

__all__ = [
    "MIN_RANKED_SEEDS",
    "PIPELINE_CHECK_BUDGETS",
    "PIPELINE_CHECK_LABEL",
    "BUDGET_ORDER",
    "SECTIONS",
    "SECTION_TITLES",
    "RANKED_TITLE",
    "PRIVILEGED_TITLE",
    "BoardGroup",
    "entry_row",
    "counted_seeds",
    "section_of",
    "board_groups",
    "is_pipeline_check",
    "budget_label",
    "headline_cells",
    "rank_gap",
    "group_reading",
    "REFERENCE_ENTRY",
]

#: An entry needs this many training seeds (in every cell) to be ranked.
MIN_RANKED_SEEDS = 3
#: Budgets at which residuals are not expected to learn.
PIPELINE_CHECK_BUDGETS = frozenset({"smoke"})
PIPELINE_CHECK_LABEL = "pipeline check, not a result"
#: Display order of budgets within a benchmark version: the largest first.
BUDGET_ORDER = tuple(reversed(BUDGETS))

#: Sections of a group, in display order.
SECTIONS = ("ranked", "few_seeds", "few_tasks", "unmeasured", "privileged")
SECTION_TITLES = {
    "ranked": "Ranked entries",
    "few_seeds": f"Not ranked: fewer than {MIN_RANKED_SEEDS} training seeds",
    "few_tasks": "Not ranked: not evaluated on every task of the table",
    "unmeasured": "Not ranked: privilege not measured (entry schema 1)",
    "privileged": "Privileged references (not ranked)",
}
RANKED_TITLE = SECTION_TITLES["ranked"]
PRIVILEGED_TITLE = SECTION_TITLES["privileged"]
#: The entry every other row of its group is compared with (``vs_ref``).
REFERENCE_ENTRY = "raw"


def is_pipeline_check(budget: str) -> bool:
    return budget in PIPELINE_CHECK_BUDGETS


def budget_label(budget: str) -> str:
    """``"smoke (pipeline check, not a result)"``; other budgets as they are."""
    return f"{budget} ({PIPELINE_CHECK_LABEL})" if is_pipeline_check(budget) else budget


def counted_seeds(data: dict) -> int:
    """Training seeds of an entry that count for ranking (see the module doc)."""
    head = data["aggregates"].get("headline") or {}
    n = int(head.get("n_runs") or 0)
    return min(n, len(data["manifest"]["train_seeds"]))


def section_of(data: dict) -> str:
    """The section an entry falls in (see the module doc)."""
    if entry_privileged(data):
        return "privileged"
    if counted_seeds(data) < MIN_RANKED_SEEDS:
        return "few_seeds"
    if data.get("tasks_missing"):
        return "few_tasks"
    if not privilege_measured(data):
        return "unmeasured"
    return "ranked"


def entry_row(data: dict) -> dict:
    """The display fields of one entry (no rank yet)."""
    m, agg = data["manifest"], data["aggregates"]
    h = agg.get("headline") or {}
    return {
        "name": m["name"], "kind": m["kind"],
        "benchmark_version": data["benchmark_version"], "budget": m["budget"],
        "privileged": entry_privileged(data),
        "section": section_of(data),
        "n_runs": int(agg["n_runs"]),
        "n_seeds": h.get("n_runs"),
        "iqm": h.get("iqm"), "ci_low": h.get("ci_low"), "ci_high": h.get("ci_high"),
        "harm_rate": h.get("harm_rate"),
        "provisional": bool(h.get("provisional", True)),
        "per_env": {k: v.get("mean_diff") for k, v in agg["per_env"].items()},
        "per_regime": {k: v.get("mean_diff") for k, v in agg["per_regime"].items()},
        "date": data["date"],
        "link": data.get("link"),
        "file": data.get("file") or m["name"],
        "rank": None,
        "gap": None,
        "vs_ref": None,
    }


@dataclasses.dataclass
class BoardGroup:
    """The entries of one (benchmark version, budget), by section."""

    benchmark_version: str
    budget: str
    #: section -> rows in display order (every section of :data:`SECTIONS`).
    sections: dict
    #: row name -> entry dict, for the plots.
    entries: dict
    #: what the group is restricted to beyond version and budget (the curve groups:
    #: one env), shown in its title; None for the entries' groups.
    scope: str | None = None
    #: built-in baselines with no run in the group (the curve groups), for the text.
    missing: list = dataclasses.field(default_factory=list)
    #: the name of the entry the rows' ``vs_ref`` compare with, None without one.
    reference: str | None = None

    @property
    def pipeline_check(self) -> bool:
        return is_pipeline_check(self.budget)

    @property
    def rows(self) -> list[dict]:
        """Every row, section by section."""
        return [r for s in SECTIONS for r in self.sections[s]]

    @property
    def envs(self) -> list[str]:
        return sorted({env for r in self.rows for env in r["per_env"]}, key=env_sort_key)

    @property
    def title(self) -> str:
        head = f"{self.benchmark_version} · budget {self.budget}"
        return head if self.scope is None else f"{head} · {self.scope}"


def _cells_by_task(data: dict):
    """``{(env, task): column}`` and the scores matrix of an entry's headline, or
    None when it has none or two columns share a task (see the module doc)."""
    keys, scores, _, _ = headline_matrices(data["aggregates"].get("groups") or [])
    by_task = {(k[0], k[1]): i for i, k in enumerate(keys)}
    if scores is None or len(by_task) != len(keys):
        return None
    return by_task, scores


def headline_cells(data: dict) -> frozenset:
    """The (env, task) cells of an entry's headline; empty when it has none or two
    columns share a task (see :func:`_cells_by_task`)."""
    c = _cells_by_task(data)
    return frozenset(c[0]) if c is not None else frozenset()


def rank_gap(a: dict, b: dict) -> dict | None:
    """Headline IQM of entry ``a`` minus entry ``b``'s with its 95 % interval
    (:meth:`stats.Difference.to_dict`), or None when their headlines are not
    over the same (env, task) cells (see the module doc): a row's ``gap`` to
    the next rank, and its ``vs_ref``."""
    ca, cb = _cells_by_task(a), _cells_by_task(b)
    if ca is None or cb is None or set(ca[0]) != set(cb[0]):
        return None
    sb = cb[1][:, [cb[0][k] for k in ca[0]]]            # b's columns in a's task order
    return stats.difference_ci(ca[1], sb).to_dict()


def _sign(lo, hi) -> int:
    """+1 when an interval lies above 0, -1 below, 0 when it holds 0 (or is unknown)."""
    if lo is None or hi is None or lo != lo or hi != hi:
        return 0
    return 1 if lo > 0 else -1 if hi < 0 else 0


def group_reading(g: "BoardGroup") -> dict:
    """What a group's intervals say at its seeds, for the text above its tables
    (no judgement beyond the intervals already shown in them):

    * ``gain`` / ``harm`` / ``unclear``: the ranked entries whose headline
      interval lies above 0 (they improve on the expert), below 0 (they harm
      it), or holds 0;
    * ``above_ref`` / ``below_ref``: the ranked entries whose ``vs_ref``
      interval lies above / below 0 (empty without a reference);
    * ``top_separated``: whether rank 1's gap to rank 2 excludes 0 (None with
      fewer than 2 ranks or no gap);
    * ``privileged``: ``(name, iqm, ci_low, ci_high, sign)`` per privileged row.

    Names keep the ranked order."""
    ranked = g.sections["ranked"]
    sign = {r["name"]: _sign(r["ci_low"], r["ci_high"]) for r in ranked}
    ref = {r["name"]: _sign(r["vs_ref"]["low"], r["vs_ref"]["high"]) if r.get("vs_ref") else 0
           for r in ranked}
    gap = ranked[0].get("gap") if len(ranked) > 1 else None
    return {
        "n_ranked": len(ranked),
        "gain": [n for n in sign if sign[n] > 0],
        "harm": [n for n in sign if sign[n] < 0],
        "unclear": [n for n in sign if sign[n] == 0],
        "reference": g.reference,
        "above_ref": [n for n in ref if ref[n] > 0],
        "below_ref": [n for n in ref if ref[n] < 0],
        "top": ranked[0]["name"] if ranked else None,
        "top_separated": None if gap is None else bool(gap["separated"]),
        "privileged": [(r["name"], r["iqm"], r["ci_low"], r["ci_high"], _sign(r["ci_low"], r["ci_high"]))
                       for r in g.sections["privileged"]],
    }


def _headline_key(r):
    return (r["iqm"] is None, -(r["iqm"] if r["iqm"] is not None else 0.0), r["name"])


def _version_number(v: str):
    m = re.fullmatch(r"v(\d+)", v)
    return int(m[1]) if m else -1


def _default_version() -> str:
    from residual_bench import benchmark

    return benchmark.default_version()


def board_groups(entries: list[dict], default_version: str | None = None) -> list[BoardGroup]:
    """Group, section and order entries (see the module doc).

    ``default_version`` (default: :func:`benchmark.default_version`, the
    latest) is shown first.
    """
    if default_version is None:
        default_version = _default_version()
    by_key: dict = {}
    for data in entries:
        row = entry_row(data)
        key = (row["benchmark_version"], row["budget"])
        g = by_key.get(key)
        if g is None:
            g = by_key[key] = BoardGroup(key[0], key[1], {s: [] for s in SECTIONS}, {})
        if row["name"] in g.entries:
            raise ValueError(f"two entries named {row['name']!r} in {g.title}")
        g.sections[row["section"]].append(row)
        g.entries[row["name"]] = data
    for g in by_key.values():
        for s in SECTIONS:
            g.sections[s].sort(key=_headline_key)
        ranked = g.sections["ranked"]
        for i, r in enumerate(ranked, 1):
            r["rank"] = i
        for r, nxt in zip(ranked, ranked[1:]):
            r["gap"] = rank_gap(g.entries[r["name"]], g.entries[nxt["name"]])
        if REFERENCE_ENTRY in g.entries:
            g.reference = REFERENCE_ENTRY
            for s in SECTIONS:
                for r in g.sections[s]:
                    if r["name"] != REFERENCE_ENTRY:
                        r["vs_ref"] = rank_gap(g.entries[r["name"]], g.entries[REFERENCE_ENTRY])

    def group_key(g):
        v, b = g.benchmark_version, g.budget
        border = BUDGET_ORDER.index(b) if b in BUDGET_ORDER else len(BUDGET_ORDER)
        return (v != default_version, -_version_number(v), v, border, b)

    return sorted(by_key.values(), key=group_key)
