"""Leaderboard: entry files (JSON, reviewed in git) and the rendered board.

* :func:`write_entry` freezes one entry -- its validated manifest, the
  aggregates recomputed from the store (:func:`aggregate.aggregate`), the
  store's checksum of the entry's episodes, the benchmark version, the date and
  the episode count -- into ``<entries_dir>/<name>.json``.
  :func:`verify_entry` recomputes both from a store and reports any mismatch,
  so a reviewer holding the store can check an entry.
* :func:`read_entries` loads and validates every ``*.json`` of an entries
  folder (schema keys present, manifest re-validated, file name = name).
* :func:`render_board` writes, into the board folder,

  - ``README.md``: a Markdown table of the ranked entries -- rank, entry, kind,
    number of runs and of seeds, headline IQM of the normalized diff with its
    95 % interval, harm rate, mean diff per env and per regime (return
    points), date -- in descending headline IQM (entries without a headline
    last, ties by name); a ``provisional`` badge marks entries with fewer than
    5 seeds per task.  Privileged (oracle) entries follow in a separate table
    titled "Privileged references (not ranked)";
  - ``index.html``: the same tables as HTML, plus the plots;
  - ``diff_by_task.png``: mean diff +/- 95 % t-interval per task, one marker
    series per entry / representation / mixture;
  - ``heatmap_<env>.png``: entries x tasks of that env, mean normalized diff.

  Plots are drawn with matplotlib's Agg canvas (no pyplot, no global backend
  change) at a fixed size.  The output depends only on the entries (no render
  timestamp), so re-rendering unchanged entries changes no text file.
* :func:`parse_board` reads the Markdown tables back into dicts.

Every file is written atomically (temporary file in the same folder, then
``os.replace``): a reader never sees half a file.
"""

from __future__ import annotations

import datetime as _dt
import html
import io
import json
import math
import os
import re
from pathlib import Path

from .aggregate import REGIMES, aggregate, env_sort_key, parse_task, task_sort_key
from .submission import Manifest, SubmissionError, check_complete, validate_manifest

__all__ = [
    "ENTRY_SCHEMA_VERSION",
    "ENTRY_KEYS",
    "PRIVILEGED_TITLE",
    "build_entry",
    "write_entry",
    "read_entry",
    "read_entries",
    "verify_entry",
    "board_rows",
    "render_board",
    "parse_board",
]

ENTRY_SCHEMA_VERSION = 1
#: Keys every entry file must have.
ENTRY_KEYS = ("schema_version", "entry", "manifest", "aggregates", "episodes_checksum",
              "benchmark_version", "date", "n_episodes")
_AGG_KEYS = ("n_runs", "groups", "headline", "per_env", "per_regime")
RANKED_TITLE = "Ranked entries"
PRIVILEGED_TITLE = "Privileged references (not ranked)"
FIGSIZE_DIFF = (14.0, 6.0)
FIGSIZE_HEATMAP = (12.0, 6.0)
DPI = 100
_DASH = "—"
_BADGE = "provisional"


# --------------------------------------------------------------------------- #
# Atomic writes
# --------------------------------------------------------------------------- #


def _atomic_write(path, data) -> Path:
    from residual_bench.agents.checkpoint import atomic_write

    return atomic_write(Path(path), data)


# --------------------------------------------------------------------------- #
# Entries
# --------------------------------------------------------------------------- #


def _today() -> str:
    return _dt.datetime.now(_dt.timezone.utc).date().isoformat()


def build_entry(store, manifest: Manifest, entry: str | None = None, *,
                date: str | None = None) -> dict:
    """The entry dict :func:`write_entry` writes (see the module doc)."""
    entry = manifest.name if entry is None else entry
    agg = aggregate(store, entry)
    if agg["n_episodes"] == 0:
        raise SubmissionError(f"entry {entry!r} has no episodes in the store")
    return {
        "schema_version": ENTRY_SCHEMA_VERSION,
        "entry": entry,
        "manifest": manifest.to_dict(),
        "aggregates": agg,
        "episodes_checksum": store.episodes_checksum(entry),
        "benchmark_version": manifest.benchmark_version,
        "date": date or _today(),
        "n_episodes": agg["n_episodes"],
    }


def write_entry(store, manifest: Manifest, entry: str | None, out_dir, *,
                eval_tasks=None, eval_seeds=None, date: str | None = None) -> Path:
    """Write ``<out_dir>/<manifest.name>.json`` atomically; return its path.

    ``out_dir`` is the entries folder (``leaderboard/entries``); ``entry``
    (default: the manifest name) is the store's entry field.  With
    ``eval_tasks`` and ``eval_seeds`` the submission is first checked complete
    (:func:`submission.check_complete`).  ``date`` defaults to today (UTC, ISO).
    """
    if (eval_tasks is None) != (eval_seeds is None):
        raise ValueError("pass both eval_tasks and eval_seeds, or neither")
    if eval_tasks is not None:
        check_complete(manifest, store, entry, eval_tasks, eval_seeds)
    data = build_entry(store, manifest, entry, date=date)
    text = json.dumps(data, indent=1, sort_keys=True, allow_nan=False,
                      ensure_ascii=False) + "\n"
    return _atomic_write(Path(out_dir) / f"{manifest.name}.json", text)


def _validate_entry(data, where: str) -> dict:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: an entry must be a JSON object")
    missing = [k for k in ENTRY_KEYS if k not in data]
    if missing:
        raise ValueError(f"{where}: entry is missing key(s) {missing}; required: "
                         f"{list(ENTRY_KEYS)}")
    if data["schema_version"] != ENTRY_SCHEMA_VERSION:
        raise ValueError(f"{where}: schema_version {data['schema_version']!r}, "
                         f"expected {ENTRY_SCHEMA_VERSION}")
    try:
        validate_manifest(data["manifest"])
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
    if data["benchmark_version"] != data["manifest"]["benchmark_version"]:
        raise ValueError(f"{where}: benchmark_version differs from the manifest's")
    return data


def read_entry(path) -> dict:
    """Load and validate one entry file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from None
    _validate_entry(data, str(path))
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
    """Recompute an entry's aggregates and episode checksum from ``store``;
    raise ``ValueError`` naming what differs."""
    _validate_entry(data, f"entry {data.get('entry')!r}")
    entry = data["entry"]
    cs = store.episodes_checksum(entry)
    if cs != data["episodes_checksum"]:
        raise ValueError(f"entry {entry!r}: episodes_checksum {data['episodes_checksum']} "
                         f"!= store's {cs}")
    fresh = json.loads(json.dumps(aggregate(store, entry), allow_nan=False))
    if fresh != data["aggregates"]:
        keys = sorted(k for k in set(fresh) | set(data["aggregates"])
                      if fresh.get(k) != data["aggregates"].get(k))
        raise ValueError(f"entry {entry!r}: aggregates differ from the store's in {keys}")
    if fresh["n_episodes"] != data["n_episodes"]:
        raise ValueError(f"entry {entry!r}: n_episodes differs from the store's")


# --------------------------------------------------------------------------- #
# Board rows and formatting
# --------------------------------------------------------------------------- #


def board_rows(entries: list[dict]) -> tuple[list[dict], list[dict]]:
    """``(ranked, privileged)`` row dicts in display order (ranked by headline
    IQM descending, entries without a headline last, ties by name; privileged
    by name)."""
    rows = []
    for e in entries:
        m, agg = e["manifest"], e["aggregates"]
        h = agg.get("headline") or {}
        rows.append({
            "name": m["name"], "kind": m["kind"],
            "privileged": bool(m.get("privileged", False)),
            "n_runs": int(agg["n_runs"]),
            "n_seeds": h.get("n_runs"),
            "iqm": h.get("iqm"), "ci_low": h.get("ci_low"), "ci_high": h.get("ci_high"),
            "harm_rate": h.get("harm_rate"),
            "provisional": bool(h.get("provisional", True)),
            "per_env": {k: v.get("mean_diff") for k, v in agg["per_env"].items()},
            "per_regime": {k: v.get("mean_diff") for k, v in agg["per_regime"].items()},
            "date": e["date"],
        })

    def key(r):
        return (r["iqm"] is None, -(r["iqm"] if r["iqm"] is not None else 0.0), r["name"])

    ranked = sorted((r for r in rows if not r["privileged"]), key=key)
    for i, r in enumerate(ranked, 1):
        r["rank"] = i
    privileged = sorted((r for r in rows if r["privileged"]), key=key)
    for r in privileged:
        r["rank"] = None
    return ranked, privileged


def _envs_of(rows) -> list[str]:
    return sorted({env for r in rows for env in r["per_env"]}, key=env_sort_key)


def _fmt(x, spec: str) -> str:
    return _DASH if x is None else format(x, spec)


def _fmt_headline(r) -> str:
    if r["iqm"] is None:
        return _DASH
    if r["ci_low"] is None or r["ci_high"] is None:
        return f"{r['iqm']:.3f} [n/a]"
    return f"{r['iqm']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def _columns(envs, ranked: bool) -> list[str]:
    cols = (["Rank"] if ranked else []) + ["Entry", "Kind", "Runs", "Seeds",
                                            "IQM normalized diff [95% CI]", "Harm rate"]
    return cols + list(envs) + list(REGIMES) + ["Date"]


def _cells(r, envs, ranked: bool) -> dict:
    """Column -> plain-text cell for one row."""
    c = {}
    if ranked:
        c["Rank"] = str(r["rank"])
    c["Entry"] = r["name"]
    c["Kind"] = r["kind"]
    c["Runs"] = str(r["n_runs"])
    c["Seeds"] = _DASH if r["n_seeds"] is None else str(r["n_seeds"])
    c["IQM normalized diff [95% CI]"] = _fmt_headline(r)
    c["Harm rate"] = _DASH if r["harm_rate"] is None else f"{100 * r['harm_rate']:.1f}%"
    for env in envs:
        c[env] = _fmt(r["per_env"].get(env), "+.1f")
    for reg in REGIMES:
        c[reg] = _fmt(r["per_regime"].get(reg), "+.1f")
    c["Date"] = r["date"]
    return c


def _md_table(rows, envs, ranked: bool, entries_link: str) -> list[str]:
    cols = _columns(envs, ranked)
    lines = ["| " + " | ".join(cols) + " |",
             "|" + "|".join("---" if c in ("Entry", "Kind", "Date") else "---:"
                            for c in cols) + "|"]
    for r in rows:
        cells = _cells(r, envs, ranked)
        name = f"[{r['name']}]({entries_link}/{r['name']}.json)"
        if r["provisional"]:
            name += f" `{_BADGE}`"
        cells["Entry"] = name
        lines.append("| " + " | ".join(cells[c] for c in cols) + " |")
    return lines


def _markdown(ranked, privileged, envs, entries_link, plots) -> str:
    out = ["# residual-bench leaderboard", "",
           "Scores are paired differences `diff = R(expert + residual) - R(expert)` "
           "(same task, same eval seeds). **IQM normalized diff** is the interquartile "
           "mean over (run, task) cells of the diff divided by the return the "
           "perturbation took from the expert (floored), with a stratified-bootstrap "
           "95% interval; **harm rate** is the share of cells with diff < 0. **Runs**: "
           "training runs (env x mixture x seed); **Seeds**: training seeds per task "
           "in the headline. "
           f"Env columns ({', '.join(envs) if envs else 'none'}) and regime columns "
           f"({', '.join(REGIMES)}) are mean diffs in return points. "
           f"`{_BADGE}`: fewer than 5 seeds (interval widened).", "",
           f"## {RANKED_TITLE}", ""]
    if ranked:
        out += _md_table(ranked, envs, True, entries_link)
    else:
        out.append("No entries yet.")
    if privileged:
        out += ["", f"## {PRIVILEGED_TITLE}", "",
                "Entries that use privileged information (e.g. the hidden actuator "
                "state); shown for reference only.", ""]
        out += _md_table(privileged, envs, False, entries_link)
    if plots:
        out += ["", "## Plots", ""]
        out += [f"![{Path(p).stem}]({Path(p).name})" for p in plots]
    return "\n".join(out) + "\n"


def _html_table(rows, envs, ranked: bool, entries_link: str) -> str:
    cols = _columns(envs, ranked)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = []
    for r in rows:
        cells = _cells(r, envs, ranked)
        tds = []
        for c in cols:
            if c == "Entry":
                v = (f'<a href="{html.escape(entries_link)}/{html.escape(r["name"])}.json">'
                     f'{html.escape(r["name"])}</a>')
                if r["provisional"]:
                    v += f' <span class="badge">{_BADGE}</span>'
            else:
                v = html.escape(cells[c])
            tds.append(f"<td>{v}</td>")
        body.append("<tr>" + "".join(tds) + "</tr>")
    return (f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n"
            + "\n".join(body) + "\n</tbody>\n</table>")


def _html(ranked, privileged, envs, entries_link, plots) -> str:
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             "<title>residual-bench leaderboard</title>",
             "<style>body{font-family:sans-serif;margin:2em}"
             "table{border-collapse:collapse;margin-bottom:2em}"
             "th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}"
             "td:nth-child(-n+3){text-align:left}"
             ".badge{background:#f0ad4e;color:#fff;border-radius:4px;padding:1px 5px;"
             "font-size:80%}img{max-width:100%;display:block;margin:1em 0}</style>",
             "</head>", "<body>", "<h1>residual-bench leaderboard</h1>",
             "<p>Paired differences <code>diff = R(expert + residual) - R(expert)</code>;"
             " IQM of the normalized diff with a stratified-bootstrap 95% interval; harm"
             " rate = share of (run, task) cells with diff &lt; 0; env and regime columns"
             " are mean diffs in return points.</p>",
             f"<h2>{html.escape(RANKED_TITLE)}</h2>"]
    parts.append(_html_table(ranked, envs, True, entries_link) if ranked
                 else "<p>No entries yet.</p>")
    if privileged:
        parts += [f"<h2>{html.escape(PRIVILEGED_TITLE)}</h2>",
                  _html_table(privileged, envs, False, entries_link)]
    if plots:
        parts.append("<h2>Plots</h2>")
        parts += [f'<img src="{html.escape(Path(p).name)}" alt="{html.escape(Path(p).stem)}">'
                  for p in plots]
    parts += ["</body>", "</html>"]
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- #
# Plots
# --------------------------------------------------------------------------- #


def _series(entries_in_order) -> list[dict]:
    """One series per (entry, representation, mixture)."""
    out = []
    for e in entries_in_order:
        name = e["manifest"]["name"]
        priv = bool(e["manifest"].get("privileged", False))
        configs = {}
        for g in e["aggregates"]["groups"]:
            configs.setdefault((g["representation"], g["mixture"]), []).append(g)
        for (rep, mix), groups in sorted(configs.items()):
            label = name if len(configs) == 1 else f"{name} [{rep}, {mix}]"
            if priv:
                label += " (privileged)"
            out.append({"label": label, "privileged": priv,
                        "by_task": {g["task"]: g for g in groups}})
    return out


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _plot_diff_by_task(series) -> bytes:
    from matplotlib.figure import Figure

    tasks = sorted({t for s in series for t in s["by_task"]}, key=task_sort_key)
    fig = Figure(figsize=FIGSIZE_DIFF)
    ax = fig.add_subplot(1, 1, 1)
    n = max(1, len(series))
    width = 0.8 / n
    for i, s in enumerate(series):
        xs, ys, lo, hi = [], [], [], []
        for j, t in enumerate(tasks):
            g = s["by_task"].get(t)
            if g is None or g["mean"] is None:
                continue
            xs.append(j + (i - (n - 1) / 2) * width)
            ys.append(g["mean"])
            has_ci = g["ci95_low"] is not None and g["ci95_high"] is not None
            lo.append(g["mean"] - g["ci95_low"] if has_ci else 0.0)
            hi.append(g["ci95_high"] - g["mean"] if has_ci else 0.0)
        ax.errorbar(xs, ys, yerr=[lo, hi], fmt="D" if s["privileged"] else "o",
                    markersize=4, capsize=2, linewidth=1,
                    markerfacecolor="none" if s["privileged"] else None,
                    label=s["label"])
    ax.axhline(0.0, color="0.5", linewidth=0.8)
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels(tasks, rotation=90, fontsize=7)
    ax.set_xlim(-0.6, max(0, len(tasks) - 1) + 0.6)
    ax.set_ylabel("mean diff (return points), 95% t-interval")
    ax.set_title("Paired diff R(expert + residual) - R(expert) per task")
    ax.grid(axis="y", alpha=0.3)
    if series:
        ax.legend(fontsize=7, loc="upper left", ncol=max(1, math.ceil(len(series) / 8)))
    fig.subplots_adjust(left=0.07, right=0.99, top=0.94, bottom=0.32)
    return _png(fig)


def _plot_heatmap(series, env: str) -> bytes:
    import numpy as np
    from matplotlib.figure import Figure

    rows = [s for s in series if any(parse_task(t)[0] == env for t in s["by_task"])]
    tasks = sorted({t for s in rows for t in s["by_task"] if parse_task(t)[0] == env},
                   key=task_sort_key)
    z = np.full((len(rows), len(tasks)), np.nan)
    for i, s in enumerate(rows):
        for j, t in enumerate(tasks):
            g = s["by_task"].get(t)
            if g is not None and g["mean_normalized"] is not None:
                z[i, j] = g["mean_normalized"]
    fig = Figure(figsize=FIGSIZE_HEATMAP)
    ax = fig.add_subplot(1, 1, 1)
    finite = z[np.isfinite(z)]
    lim = float(max(1e-9, np.max(np.abs(finite)))) if finite.size else 1.0
    import matplotlib

    cmap = matplotlib.colormaps["RdBu"].with_extremes(bad="0.85")
    im = ax.imshow(np.ma.masked_invalid(z), cmap=cmap, vmin=-lim, vmax=lim,
                   aspect="auto", interpolation="nearest")
    if z.size <= 400:
        for i in range(z.shape[0]):
            for j in range(z.shape[1]):
                if np.isfinite(z[i, j]):
                    ax.text(j, i, f"{z[i, j]:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels([t.split("/", 1)[1] for t in tasks], rotation=60, ha="right",
                       fontsize=7)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([s["label"] for s in rows], fontsize=7)
    ax.set_title(f"{env}: mean normalized diff per task")
    fig.colorbar(im, ax=ax, fraction=0.03, pad=0.02)
    fig.subplots_adjust(left=0.22, right=0.97, top=0.93, bottom=0.25)
    return _png(fig)


# --------------------------------------------------------------------------- #
# Rendering and parsing
# --------------------------------------------------------------------------- #


def render_board(entries_dir, out_dir) -> list[Path]:
    """Render the board of the entries in ``entries_dir`` into ``out_dir``
    (README.md, index.html, diff_by_task.png, heatmap_<env>.png); return the
    paths written.  Plots are skipped when there are no entries."""
    entries = read_entries(entries_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ranked, privileged = board_rows(entries)
    envs = _envs_of(ranked + privileged)
    link = Path(os.path.relpath(Path(entries_dir).resolve(), out_dir.resolve())).as_posix()
    by_name = {e["manifest"]["name"]: e for e in entries}
    order = [by_name[r["name"]] for r in ranked + privileged]

    written, plots = [], []
    series = _series(order)
    if series:
        plots.append(_atomic_write(out_dir / "diff_by_task.png", _plot_diff_by_task(series)))
        for env in envs:
            plots.append(_atomic_write(out_dir / f"heatmap_{env}.png",
                                       _plot_heatmap(series, env)))
    written.append(_atomic_write(out_dir / "README.md",
                                 _markdown(ranked, privileged, envs, link, plots)))
    written.append(_atomic_write(out_dir / "index.html",
                                 _html(ranked, privileged, envs, link, plots)))
    return written + plots


_LINK_RE = re.compile(r"^\[(?P<name>[^\]]+)\]\([^)]*\)")
_HEAD_RE = re.compile(r"^(?P<iqm>-?\d+(?:\.\d+)?)\s*\[(?:(?P<lo>-?\d+(?:\.\d+)?),\s*"
                      r"(?P<hi>-?\d+(?:\.\d+)?)|n/a)\]$")


def _num(cell: str):
    return None if cell == _DASH else float(cell)


def _parse_row(cols, cells, privileged: bool) -> dict:
    if len(cells) != len(cols):
        raise ValueError(f"table row has {len(cells)} cells, header has {len(cols)}")
    c = dict(zip(cols, cells))
    name_cell = c["Entry"]
    provisional = f"`{_BADGE}`" in name_cell
    name_cell = name_cell.replace(f"`{_BADGE}`", "").strip()
    m = _LINK_RE.match(name_cell)
    name = m["name"] if m else name_cell
    row = {"rank": int(c["Rank"]) if "Rank" in c else None, "name": name,
           "kind": c["Kind"], "n_runs": int(c["Runs"]),
           "n_seeds": None if c["Seeds"] == _DASH else int(c["Seeds"]),
           "provisional": provisional,
           "privileged": privileged, "date": c["Date"],
           "iqm": None, "ci_low": None, "ci_high": None}
    head = c["IQM normalized diff [95% CI]"]
    if head != _DASH:
        hm = _HEAD_RE.match(head)
        if hm is None:
            raise ValueError(f"cannot parse headline cell {head!r}")
        row["iqm"] = float(hm["iqm"])
        row["ci_low"] = None if hm["lo"] is None else float(hm["lo"])
        row["ci_high"] = None if hm["hi"] is None else float(hm["hi"])
    hr = c["Harm rate"]
    row["harm_rate"] = None if hr == _DASH else float(hr.rstrip("%")) / 100
    fixed = {"Rank", "Entry", "Kind", "Runs", "Seeds", "IQM normalized diff [95% CI]",
             "Harm rate", "Date"}
    row["per_regime"] = {k: _num(c[k]) for k in cols if k in REGIMES}
    row["per_env"] = {k: _num(c[k]) for k in cols if k not in fixed and k not in REGIMES}
    return row


def parse_board(readme_text: str) -> list[dict]:
    """Parse the tables of a rendered ``README.md`` back into row dicts
    (ranked rows first, then privileged ones, in display order).  Numbers are
    the displayed (rounded) values; harm rate as a fraction."""
    rows, section, cols = [], None, None
    for line in readme_text.splitlines():
        line = line.strip()
        if line.startswith("## "):
            title = line[3:].strip()
            section = ("ranked" if title == RANKED_TITLE
                       else "privileged" if title == PRIVILEGED_TITLE else None)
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
        rows.append(_parse_row(cols, cells, section == "privileged"))
    return rows
