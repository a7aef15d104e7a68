"""The rendered board: ``README.md``, ``index.html`` and the plots; parsing it back.

The page is laid out once (:func:`layout`: headings, paragraphs, tables and
images made of inline *spans*) and written twice: :func:`to_markdown` and
:func:`to_html` only know how each format spells a span or a block.

Layout of ``README.md``::

    # residual-bench leaderboard
    <how to read the board>
    ## v1 · budget standard                       one section per (version, budget)
    <what the group's intervals say at its seeds> (ranking.group_reading; not for smoke)
    ### Ranked entries                            Rank | Entry | Budget | Kind | ...
    ### Not ranked: fewer than 3 training seeds   the same columns without Rank
    ### Not ranked: privilege not measured (entry schema 1)
    ### Privileged references (not ranked)
    ## v1 · budget smoke — pipeline check, not a result
    ...
    ## Plots

(empty "not ranked" sections are left out; see
:mod:`residual_bench.protocol.board.ranking` for which entry goes where).
Columns: rank, entry (linked to its JSON file, ``provisional`` badge with
fewer than 5 seeds), budget (``smoke (pipeline check, not a result)``), kind,
runs, seeds, headline IQM of the normalized diff with its 95 % interval, in
ranked tables the gap to the next rank with its interval (``ranking.rank_gap``;
``*`` when it excludes 0), in every table of a group with a reference entry the
difference to it (``vs raw``, the same format; "—" on the reference's own row),
harm rate, mean diff per env and per regime (return points), date.

The output depends only on the entries (no render timestamp), so re-rendering
unchanged entries changes no text file.  Every file is written atomically.
"""

from __future__ import annotations

import html
import os
import re
from pathlib import Path

from residual_bench import benchmark

from ..aggregate import REGIMES, regime_of
from . import plots
from .curve_board import (
    CURVE_BUDGET_PREFIX,
    MIN_LONGER_RANKED,
    curve_groups,
    default_checkpoints,
    joins_curve_board,
)
from .entry import atomic_write, read_entries
from .ranking import (
    MIN_RANKED_SEEDS,
    PIPELINE_CHECK_LABEL,
    SECTION_TITLES,
    SECTIONS,
    BoardGroup,
    board_groups,
    budget_label,
    group_reading,
)

__all__ = ["TITLE", "layout", "to_markdown", "to_html", "render_board", "parse_board"]

TITLE = "residual-bench leaderboard"
_DASH = "—"
_BADGE = "provisional"
_HEADLINE = "IQM normalized diff [95% CI]"
_GAP = "vs next [95% CI]"
_TEXT_COLUMNS = ("Entry", "Budget", "Kind", "Date")
_PIPELINE_NOTE = (
    "The smoke budget trains for minutes so that the whole pipeline (training, paired "
    "evaluation, store, entries, board) can be checked end to end; residuals do not learn "
    "at this budget, so these numbers say nothing about the entries.")

# --------------------------------------------------------------------------- #
# Layout: blocks of spans
# --------------------------------------------------------------------------- #
# A span is a plain str, or a tuple ("code", s) | ("b", s) | ("badge", s) |
# ("link", text, href).  A block is ("h", level, spans) | ("p", spans, css class
# or None) | ("table", columns, rows of span lists) | ("img", src, alt).


def _fmt(x, spec: str) -> str:
    return _DASH if x is None else format(x, spec)


def _fmt_headline(r) -> str:
    if r["iqm"] is None:
        return _DASH
    if r["ci_low"] is None or r["ci_high"] is None:
        return f"{r['iqm']:.3f} [n/a]"
    return f"{r['iqm']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def _fmt_gap(g) -> str:
    """A ranked row's gap to the next (``ranking.rank_gap``); ``*`` marks an
    interval that excludes 0."""
    if g is None:
        return _DASH
    if g["low"] is None or g["high"] is None or g["low"] != g["low"]:
        return f"{g['diff']:+.3f} [n/a]"
    return f"{g['diff']:+.3f} [{g['low']:+.3f}, {g['high']:+.3f}]" + (" *" if g["separated"] else "")


def _vs_ref_column(reference: str) -> str:
    return f"vs {reference} [95% CI]"


def _columns(envs, ranked: bool, reference: str | None = None) -> list[str]:
    cols = (["Rank"] if ranked else []) + ["Entry", "Budget", "Kind", "Runs", "Seeds",
                                            _HEADLINE] + ([_GAP] if ranked else [])
    cols += ([_vs_ref_column(reference)] if reference else []) + ["Harm rate"]
    return cols + list(envs) + list(REGIMES) + ["Date"]


def _cells(r, envs, ranked: bool, entries_link: str, reference: str | None = None) -> list[list]:
    """One table row as span lists, in :func:`_columns` order."""
    entry = [("link", r["name"], r.get("link") or f"{entries_link}/{r['file']}.json")]
    if r["provisional"]:
        entry += [" ", ("badge", _BADGE)]
    c = {"Rank": str(r["rank"]), "Entry": entry, "Budget": budget_label(r["budget"]),
         "Kind": r["kind"], "Runs": str(r["n_runs"]),
         "Seeds": _DASH if r["n_seeds"] is None else str(r["n_seeds"]),
         _HEADLINE: _fmt_headline(r), _GAP: _fmt_gap(r.get("gap")),
         "Harm rate": _DASH if r["harm_rate"] is None else f"{100 * r['harm_rate']:.1f}%",
         "Date": r["date"]}
    if reference:
        c[_vs_ref_column(reference)] = _fmt_gap(r.get("vs_ref"))
    for env in envs:
        c[env] = _fmt(r["per_env"].get(env), "+.1f")
    for reg in REGIMES:
        c[reg] = _fmt(r["per_regime"].get(reg), "+.1f")
    return [c[k] if isinstance(c[k], list) else [c[k]] for k in _columns(envs, ranked, reference)]


def _table(rows, envs, ranked: bool, entries_link: str, reference: str | None = None):
    return ("table", _columns(envs, ranked, reference),
            [_cells(r, envs, ranked, entries_link, reference) for r in rows])


def group_heading(g: BoardGroup) -> str:
    return g.title + (f" — {PIPELINE_CHECK_LABEL}" if g.pipeline_check else "")


def _curve_note(g: BoardGroup) -> list:
    """What a learning-curve group is (see :mod:`.curve_board`), and what it still lacks."""
    steps = g.budget[len(CURVE_BUDGET_PREFIX):]
    standard = [str(c) for c in default_checkpoints(g.benchmark_version)]
    row = f"{g.scope}/NAME" + ("" if steps in standard else f"@{steps}")
    blocks = [("p", [
        ("b", "Learning-curve runs"), f" at {steps} training steps on {g.scope}: each baseline "
        "trained with the version's own recipe, its policy shipped at this checkpoint and its "
        "paired episodes evaluated there (the fixed suite while it trained, the ramp and switch "
        "suites afterwards, ", ("code", "residual-bench curves-eval"), "). Ranked within this env "
        "only. A seed without every task at this checkpoint counts in the env and regime means, "
        "not in the headline. Verify a row with ", ("code", f"residual-bench verify {row}"),
        " (its runs at this checkpoint; ", ("code", "--all"), " for every episode), all of them with ",
        ("code", "residual-bench curves --verify N"), "."], None)]
    submitted = sorted(n for n, e in g.entries.items() if e.get("submitted"))
    if submitted:
        blocks.append(("p", [
            "Submitted entries trained for the same steps (their budget's) are ranked beside the "
            "baselines, one row per env on that env's cells: " + ", ".join(submitted) + ". Verify one "
            "with ", ("code", "residual-bench verify NAME"), "."], None))
    if steps not in standard:
        longer = int(steps) > max(int(c) for c in standard)
        blocks.append(("p", [
            f"A {'longer' if longer else 'shorter'} budget than the standard {' / '.join(standard)} steps: "
            f"the same runs {'trained on' if longer else 'earlier in training'}"
            + (f" (the default board shows a longer budget where an env ranks at least {MIN_LONGER_RANKED} "
               "entries on the tasks of its standard table)" if longer else "")
            + ". Compare rows within this table only."], None))
    per_cell = sorted({round(e["n_episodes"] / n) for e in g.entries.values()
                       if (n := sum(len(c["seeds"]) for c in e["aggregates"]["groups"]))})
    if per_cell:
        span = str(per_cell[0]) if len(per_cell) == 1 else f"{per_cell[0]}–{per_cell[-1]}"
        blocks.append(("p", [f"Paired episodes per (run, task): {span}."], None))
    if g.missing:
        blocks.append(("p", [f"Not trained to {steps} steps on {g.scope} yet: "
                             + ", ".join(g.missing) + " (", ("code", f"residual-bench plan --envs {g.scope} "
                                                                  f"--checkpoint {steps}"),
                             " gives the commands and their cost at the paces measured so far)."], None))
    return blocks


def _few_tasks_note(g: BoardGroup, rows) -> list:
    """Under a learning-curve group's ``few_tasks`` rows: what each lacks, and the
    command that evaluates a built-in baseline's shipped policies on it."""
    parts, baselines = [], []
    for r in rows:
        e = g.entries[r["name"]]
        miss = e.get("tasks_missing") or []
        regimes = [reg for reg in REGIMES if any(regime_of(t) == reg for t in miss)]
        parts.append(f"{r['name']} ({len(miss)} task{'' if len(miss) == 1 else 's'}: {', '.join(regimes)})")
        if e.get("baseline"):
            baselines.append(e["baseline"])
    text = ["Their headlines lack tasks other rows here have, so they are not compared with them: "
            + "; ".join(parts) + "."]
    if baselines:     # (only curve_groups sets tasks_missing: g.budget is curve-<steps>)
        from ..curve_evals import command

        text += [" ", ("code", command(g.scope, sorted(set(baselines)), g.budget[len(CURVE_BUDGET_PREFIX):],
                                       version=g.benchmark_version)),
                 " evaluates their shipped policies there."]
    return [("p", text, None)]


_SIDE = {1: "above 0", -1: "below 0", 0: "holds 0"}


def _reading(g: BoardGroup) -> list:
    """One paragraph on what the group's intervals say (``ranking.group_reading``);
    none for a pipeline check or a group with nothing ranked."""
    rd = group_reading(g)
    n = rd["n_ranked"]
    if g.pipeline_check or n == 0:
        return []
    def k(names, one, many):
        return f"{len(names)} {one if len(names) == 1 else many}"

    spans = [("b", "At these seeds:"),
             f" of the {n} ranked entries, {k(rd['gain'], 'improves', 'improve')} on the expert (headline "
             f"interval above 0), {k(rd['harm'], 'harms', 'harm')} it (interval below 0) and "
             f"{k(rd['unclear'], 'is', 'are')} not separated from 0."]
    if rd["reference"]:
        ref = rd["reference"]
        spans.append(f" {k(rd['above_ref'], 'beats', 'beat')} {ref} (vs {ref} interval above 0)"
                     + (": " + ", ".join(rd["above_ref"]) if rd["above_ref"] else "")
                     + f"; {k(rd['below_ref'], 'falls', 'fall')} below it"
                     + (": " + ", ".join(rd["below_ref"]) if rd["below_ref"] else "") + ".")
    if rd["top_separated"] is not None:
        spans.append(f" Rank 1 ({rd['top']}) is " + ("separated from rank 2." if rd["top_separated"] else
                     "not separated from rank 2: read the top ranks as tied."))
    for name, iqm, lo, hi, side in rd["privileged"]:
        if iqm is not None:
            head = (f"{iqm:.3f} [n/a]" if lo is None or hi is None
                    else f"{iqm:.3f} [{lo:.3f}, {hi:.3f}], interval {_SIDE[side]}")
            spans.append(f" Privileged reference {name}: {head}.")
    return [("p", spans, None)]


def _intro() -> list:
    return [("p", [
        "Scores are paired differences ", ("code", "diff = R(expert + residual) - R(expert)"),
        " (same task, same eval seeds). ", ("b", "IQM normalized diff"),
        " is the interquartile mean over (run, task) cells of the diff divided by the return "
        "the perturbation took from the expert (floored), with a stratified-bootstrap 95% "
        "interval; ", ("b", "harm rate"), " is the share of cells with diff < 0. ",
        ("b", "Runs"), ": training runs (env x mixture x seed); ", ("b", "Seeds"),
        ": training seeds per task in the headline. Env columns and regime columns "
        f"({', '.join(REGIMES)}) are mean diffs in return points. ", ("badge", _BADGE),
        ": fewer than 5 seeds (interval widened). ", ("b", "vs next"), ": in a ranked table, "
        "the IQM minus the next rank's, with a stratified-bootstrap 95% interval (both "
        "entries' runs resampled independently within each task); ", ("code", "*"),
        " marks an interval that excludes 0. Without it the two ranks are not separated at "
        "these seeds: read them as tied. ", ("b", "vs raw"), ": in the tables of a section that "
        "holds the ", ("code", "raw"), " baseline (the expert's observation only), the IQM "
        "minus raw's with the same interval: whether the row's representation beats raw "
        "observations at these seeds (", ("code", "*"), ": it is separated from raw)."], None),
        ("p", [
            "Entries are ranked only against entries of the same benchmark version and "
            f"budget: one section per (version, budget). Entries with fewer than "
            f"{MIN_RANKED_SEEDS} training seeds are listed, never ranked. Privileged entries "
            "(the manifest declares privileged information, or a run was handed it) are "
            "shown apart. ", ("b", "Smoke-budget sections are pipeline checks, not results."),
        ], None)]


def layout(groups: list[BoardGroup], entries_link: str, plot_names: list[str]) -> list:
    """The board as blocks (see the comment above :func:`_fmt`)."""
    blocks = [("h", 1, [TITLE])] + _intro()
    if not groups:
        blocks.append(("p", ["No entries yet."], None))
    for g in groups:
        envs = g.envs
        blocks.append(("h", 2, [group_heading(g)]))
        if g.pipeline_check:
            blocks.append(("p", [("b", PIPELINE_CHECK_LABEL.capitalize() + "."), " ",
                                 _PIPELINE_NOTE], "pipeline"))
        if g.budget.startswith(CURVE_BUDGET_PREFIX):
            blocks += _curve_note(g)
        blocks += _reading(g)
        for s in SECTIONS:
            rows = g.sections[s]
            if not rows and s != "ranked":
                continue
            blocks.append(("h", 3, [SECTION_TITLES[s]]))
            if s == "privileged":
                blocks.append(("p", ["Entries that use privileged information (e.g. the "
                                     "hidden actuator state); shown for reference only."],
                               None))
            if rows:
                blocks.append(_table(rows, envs, s == "ranked", entries_link, g.reference))
                if s == "few_tasks":
                    blocks += _few_tasks_note(g, rows)
            else:
                blocks.append(("p", ["None yet: every entry of this version and budget is "
                                     "listed below, not ranked."], None))
    if plot_names:
        blocks.append(("h", 2, ["Plots"]))
        blocks += [("img", name, Path(name).stem) for name in plot_names]
    return blocks


# --------------------------------------------------------------------------- #
# Writers
# --------------------------------------------------------------------------- #


def _md_span(s) -> str:
    if isinstance(s, str):
        return s
    kind = s[0]
    if kind == "link":
        return f"[{s[1]}]({s[2]})"
    if kind == "b":
        return f"**{s[1]}**"
    return f"`{s[1]}`"  # code, badge


def _html_span(s) -> str:
    if isinstance(s, str):
        return html.escape(s)
    kind, text = s[0], html.escape(s[1])
    if kind == "link":
        return f'<a href="{html.escape(s[2])}">{text}</a>'
    if kind == "b":
        return f"<strong>{text}</strong>"
    if kind == "badge":
        return f'<span class="badge">{text}</span>'
    return f"<code>{text}</code>"


def to_markdown(blocks) -> str:
    out = []
    for b in blocks:
        if b[0] == "h":
            out += ["#" * b[1] + " " + "".join(map(_md_span, b[2])), ""]
        elif b[0] == "p":
            out += ["".join(map(_md_span, b[1])), ""]
        elif b[0] == "img":
            out.append(f"![{b[2]}]({b[1]})")
        else:
            _, cols, rows = b
            out.append("| " + " | ".join(cols) + " |")
            out.append("|" + "|".join("---" if c in _TEXT_COLUMNS else "---:"
                                      for c in cols) + "|")
            out += ["| " + " | ".join("".join(map(_md_span, cell)) for cell in row) + " |"
                    for row in rows]
            out.append("")
    while out and out[-1] == "":
        out.pop()
    return "\n".join(out) + "\n"


_CSS = ("body{font-family:sans-serif;margin:2em}"
        "table{border-collapse:collapse;margin-bottom:2em}"
        "th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}"
        "td.text{text-align:left}"
        ".badge{background:#f0ad4e;color:#fff;border-radius:4px;padding:1px 5px;font-size:80%}"
        ".pipeline{background:#fcf8e3;border-left:4px solid #f0ad4e;padding:.5em 1em}"
        "img{max-width:100%;display:block;margin:1em 0}")


def to_html(blocks) -> str:
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             f"<title>{html.escape(TITLE)}</title>", f"<style>{_CSS}</style>", "</head>",
             "<body>"]
    for b in blocks:
        if b[0] == "h":
            parts.append(f"<h{b[1]}>" + "".join(map(_html_span, b[2])) + f"</h{b[1]}>")
        elif b[0] == "p":
            cls = f' class="{b[2]}"' if b[2] else ""
            parts.append(f"<p{cls}>" + "".join(map(_html_span, b[1])) + "</p>")
        elif b[0] == "img":
            parts.append(f'<img src="{html.escape(b[1])}" alt="{html.escape(b[2])}">')
        else:
            _, cols, rows = b
            head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
            body = ["<tr>" + "".join(
                (f'<td class="text">' if c in _TEXT_COLUMNS else "<td>")
                + "".join(map(_html_span, cell)) + "</td>" for c, cell in zip(cols, row))
                + "</tr>" for row in rows]
            parts.append(f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n"
                         + "\n".join(body) + "\n</tbody>\n</table>")
    parts += ["</body>", "</html>"]
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- #
# Render
# --------------------------------------------------------------------------- #


def _rel(path, out_dir: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), out_dir.resolve())).as_posix()


def render_board(entries_dir, out_dir, *, default_version: str | None = None, curves_dir=None,
                 curve_checkpoints=None) -> list[Path]:
    """Render the board of the entries in ``entries_dir`` into ``out_dir``
    (README.md, index.html, diff_by_task.png, heatmap_<env>.png); return the
    paths written.  Plots are skipped when there are no entries.
    ``default_version`` (default: the latest) is shown first.

    With ``curves_dir`` (a learning-curve folder of the default version, e.g.
    ``leaderboard/curves/v2``) the board first shows its runs at
    ``curve_checkpoints`` (default: the standard budget's steps, then the longer
    ones where an env can rank: :func:`.curve_board.curve_groups`), one group per
    (checkpoint, env), and links its learning-curve plots."""
    entries = read_entries(entries_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    curve_plots, cgroups = [], []
    if curves_dir is not None:
        cgroups = curve_groups(curves_dir, curve_checkpoints, version=default_version,
                               link=_rel(Path(curves_dir) / "summary.csv", out_dir), entries=entries)
        # an entry ranked in the curve tables is not shown again in a group of its own
        version = benchmark.normalize_version(default_version)
        cps = {int(g.budget[len(CURVE_BUDGET_PREFIX):]) for g in cgroups}
        entries = [e for e in entries if not any(joins_curve_board(e, cp, version) for cp in cps)]
        curve_plots = [_rel(Path(curves_dir) / f"curve_{env}.png", out_dir)
                       for env in dict.fromkeys(g.scope for g in cgroups)
                       if (Path(curves_dir) / f"curve_{env}.png").is_file()]
    groups = cgroups + board_groups(entries, default_version)
    link = _rel(entries_dir, out_dir)
    written = [atomic_write(out_dir / name, data)
               for name, data in plots.board_plots(groups)]
    names = [p.name for p in written] + curve_plots
    blocks = layout(groups, link, names)
    return [atomic_write(out_dir / "README.md", to_markdown(blocks)),
            atomic_write(out_dir / "index.html", to_html(blocks))] + written


# --------------------------------------------------------------------------- #
# Parse
# --------------------------------------------------------------------------- #

_GROUP_RE = re.compile(r"^(?P<version>\S+) · budget (?P<budget>\S+)(?: · (?P<scope>\S+))?"
                       rf"(?: — {re.escape(PIPELINE_CHECK_LABEL)})?$")
_LINK_RE = re.compile(r"^\[(?P<name>[^\]]+)\]\([^)]*\)")
_HEAD_RE = re.compile(r"^(?P<iqm>-?\d+(?:\.\d+)?)\s*\[(?:(?P<lo>-?\d+(?:\.\d+)?),\s*"
                      r"(?P<hi>-?\d+(?:\.\d+)?)|n/a)\]$")
_SECTION_OF_TITLE = {t: s for s, t in SECTION_TITLES.items()}
_GAP_RE = re.compile(r"^(?P<d>[-+]\d+(?:\.\d+)?)\s*\[(?:(?P<lo>[-+]\d+(?:\.\d+)?),\s*"
                     r"(?P<hi>[-+]\d+(?:\.\d+)?)|n/a)\](?P<sep> \*)?$")
_VS_REF_RE = re.compile(r"^vs (?P<ref>.+) \[95% CI\]$")
_FIXED = {"Rank", "Entry", "Budget", "Kind", "Runs", "Seeds", _HEADLINE, _GAP, "Harm rate", "Date"}


def _num(cell: str):
    return None if cell == _DASH else float(cell)


def _parse_gap(cell: str, what: str):
    if cell == _DASH:
        return None
    gm = _GAP_RE.match(cell)
    if gm is None:
        raise ValueError(f"cannot parse {what} cell {cell!r}")
    return {"diff": float(gm["d"]), "low": None if gm["lo"] is None else float(gm["lo"]),
            "high": None if gm["hi"] is None else float(gm["hi"]), "separated": gm["sep"] is not None}


def _parse_row(cols, cells, version: str, budget: str, section: str) -> dict:
    if len(cells) != len(cols):
        raise ValueError(f"table row has {len(cells)} cells, header has {len(cols)}: {cells}")
    c = dict(zip(cols, cells))
    name_cell = c["Entry"]
    provisional = f"`{_BADGE}`" in name_cell
    name_cell = name_cell.replace(f"`{_BADGE}`", "").strip()
    m = _LINK_RE.match(name_cell)
    row_budget = c["Budget"].split(" (", 1)[0]
    if row_budget != budget:
        raise ValueError(f"row budget {c['Budget']!r} under the heading of budget {budget!r}")
    row = {"rank": int(c["Rank"]) if "Rank" in c else None,
           "name": m["name"] if m else name_cell,
           "benchmark_version": version, "budget": row_budget,
           "pipeline_check": c["Budget"] != row_budget,
           "section": section, "privileged": section == "privileged",
           "kind": c["Kind"], "n_runs": int(c["Runs"]),
           "n_seeds": None if c["Seeds"] == _DASH else int(c["Seeds"]),
           "provisional": provisional, "date": c["Date"],
           "iqm": None, "ci_low": None, "ci_high": None}
    head = c[_HEADLINE]
    if head != _DASH:
        hm = _HEAD_RE.match(head)
        if hm is None:
            raise ValueError(f"cannot parse headline cell {head!r}")
        row["iqm"] = float(hm["iqm"])
        row["ci_low"] = None if hm["lo"] is None else float(hm["lo"])
        row["ci_high"] = None if hm["hi"] is None else float(hm["hi"])
    row["gap"] = _parse_gap(c.get(_GAP, _DASH), "vs-next")
    ref_cols = [k for k in cols if k != _GAP and _VS_REF_RE.match(k)]
    row["reference"] = _VS_REF_RE.match(ref_cols[0])["ref"] if ref_cols else None
    row["vs_ref"] = _parse_gap(c[ref_cols[0]], ref_cols[0]) if ref_cols else None
    hr = c["Harm rate"]
    row["harm_rate"] = None if hr == _DASH else float(hr.rstrip("%")) / 100
    row["per_regime"] = {k: _num(c[k]) for k in cols if k in REGIMES}
    row["per_env"] = {k: _num(c[k]) for k in cols
                      if k not in _FIXED and k not in REGIMES and k not in ref_cols}
    return row


def parse_board(readme_text: str) -> list[dict]:
    """Parse the tables of a rendered ``README.md`` back into row dicts, in
    display order.  Each row has ``benchmark_version``, ``budget``,
    ``pipeline_check``, ``section`` (see :data:`ranking.SECTIONS`), ``rank``
    (None unless ranked), ``privileged``, ``reference`` (the ``vs`` column's
    entry, None without one) and the displayed (rounded) numbers (``gap``,
    ``vs_ref``); harm rate as a fraction."""
    rows, group, section, cols = [], None, None, None
    for line in readme_text.splitlines():
        line = line.strip()
        if line.startswith("## "):
            m = _GROUP_RE.match(line[3:].strip())
            group = (m["version"], m["budget"], m["scope"]) if m else None
            section = cols = None
            continue
        if line.startswith("### "):
            section = _SECTION_OF_TITLE.get(line[4:].strip()) if group else None
            cols = None
            continue
        if section is None or not line.startswith("|"):
            continue
        cells = [x.strip() for x in line.strip("|").split("|")]
        if cols is None:
            cols = cells
            continue
        if all(re.fullmatch(r":?-{3,}:?", x) for x in cells):
            continue
        rows.append(dict(_parse_row(cols, cells, group[0], group[1], section), scope=group[2]))
    return rows
