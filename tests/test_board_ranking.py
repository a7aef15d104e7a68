"""Ranking rules and the board layout, on hand-written entry dicts (no store)."""

import numpy as np
import pytest

from residual_bench._resources import data_dir
from residual_bench.protocol.board import plots
from residual_bench.protocol import stats
from residual_bench.protocol.board.ranking import (
    MIN_RANKED_SEEDS,
    PIPELINE_CHECK_LABEL,
    board_groups,
)
from residual_bench.protocol.board.render import layout, parse_board, to_html, to_markdown
from residual_bench.protocol.leaderboard import read_entries, render_board


def entry(name, iqm, seeds, budget="standard", version="v1", schema=2, declared=False,
          used=False, n_runs=None):
    """A minimal entry dict: ``seeds`` training seeds in every cell."""
    n = len(seeds) if n_runs is None else n_runs
    d = {
        "schema_version": schema, "entry": name, "benchmark_version": version,
        "date": "2026-01-02", "n_episodes": 4 * n, "episodes_checksum": "0" * 64,
        "manifest": {"name": name, "kind": "representation", "budget": budget,
                     "benchmark_version": version, "train_seeds": list(seeds),
                     "privileged": declared},
        "aggregates": {
            "n_runs": n, "groups": [], "budgets": [budget], "benchmark_versions": [version],
            "headline": None if iqm is None else {
                "iqm": iqm, "ci_low": iqm - 0.1, "ci_high": iqm + 0.1, "harm_rate": 0.25,
                "n_runs": n, "n_tasks": 2, "provisional": n < 5},
            "per_env": {"hopper": {"mean_diff": 10.0 * (iqm or 0)}},
            "per_regime": {"fixed": {"mean_diff": 1.0}}},
    }
    if schema >= 2:
        d.update(run_ids=[f"{name}{i}" for i in range(n)], privileged=declared or used,
                 privileged_runs=[f"{name}0"] if used else [])
    return d


def sections(groups):
    return {(g.benchmark_version, g.budget): {s: [(r["name"], r["rank"]) for r in rows]
                                               for s, rows in g.sections.items() if rows}
            for g in groups}


def test_rank_only_within_one_budget_and_version():
    es = [entry("a", 0.5, range(5)), entry("b", 0.9, range(3), budget="quick"),
          entry("c", 0.1, range(5)), entry("d", 2.0, range(10), budget="paper", version="v2"),
          entry("e", 0.7, range(3), budget="quick")]
    groups = board_groups(es, default_version="v1")
    # default version first, larger budgets first; ranks restart in each group
    assert [(g.benchmark_version, g.budget) for g in groups] == [
        ("v1", "standard"), ("v1", "quick"), ("v2", "paper")]
    assert sections(groups) == {
        ("v1", "standard"): {"ranked": [("a", 1), ("c", 2)]},
        ("v1", "quick"): {"ranked": [("b", 1), ("e", 2)]},
        ("v2", "paper"): {"ranked": [("d", 1)]},
    }
    assert [(g.benchmark_version) for g in board_groups(es, default_version="v2")] == [
        "v2", "v1", "v1"]


def test_fewer_than_3_seeds_listed_never_ranked():
    assert MIN_RANKED_SEEDS == 3
    es = [entry("two", 9.0, [0, 1]), entry("three", 0.1, [0, 1, 2]),
          # declares 5 seeds, but only 2 are in every cell (the headline's n_runs)
          entry("gappy", 5.0, range(5), n_runs=2), entry("nohead", None, range(5))]
    (g,) = board_groups(es, default_version="v1")
    assert [(r["name"], r["rank"]) for r in g.sections["ranked"]] == [("three", 1)]
    assert [(r["name"], r["rank"]) for r in g.sections["few_seeds"]] == [
        ("two", None), ("gappy", None), ("nohead", None)]


def test_privileged_by_run_shown_apart_even_when_manifest_says_false():
    es = [entry("honest", 0.2, range(5)), entry("sneaky", 3.0, range(5), used=True),
          entry("oracle", 1.0, range(5), declared=True)]
    (g,) = board_groups(es, default_version="v1")
    assert [r["name"] for r in g.sections["ranked"]] == ["honest"]
    assert [(r["name"], r["rank"], r["privileged"]) for r in g.sections["privileged"]] == [
        ("sneaky", None, True), ("oracle", None, True)]
    rows = parse_board(to_markdown(layout([g], "entries", [])))
    assert [(r["name"], r["section"]) for r in rows] == [
        ("honest", "ranked"), ("sneaky", "privileged"), ("oracle", "privileged")]


def test_schema_1_entries_never_ranked():
    # Written before privilege was measured: the manifest's word is all there is.
    es = [entry("old", 1.0, range(5), schema=1), entry("new", 0.1, range(5))]
    (g,) = board_groups(es, default_version="v1")
    assert [r["name"] for r in g.sections["ranked"]] == ["new"]
    assert [r["name"] for r in g.sections["unmeasured"]] == ["old"]
    md = to_markdown(layout([g], "entries", []))
    assert "### Not ranked: privilege not measured (entry schema 1)" in md
    assert [(r["name"], r["section"]) for r in parse_board(md)] == [
        ("new", "ranked"), ("old", "unmeasured")]


def test_smoke_labelled_pipeline_check_everywhere():
    es = [entry("s", 0.5, range(3), budget="smoke"), entry("q", 0.4, range(3), budget="quick")]
    groups = board_groups(es, default_version="v1")
    md = to_markdown(layout(groups, "entries", []))
    html = to_html(layout(groups, "entries", []))
    label = PIPELINE_CHECK_LABEL
    assert label == "pipeline check, not a result"
    assert f"## v1 · budget smoke — {label}" in md
    assert f"<h2>v1 · budget smoke — {label}</h2>" in html
    for text in (md, html):
        (s_row,) = [ln for ln in text.splitlines() if "s.json" in ln]
        (q_row,) = [ln for ln in text.splitlines() if "q.json" in ln]
        assert f"smoke ({label})" in s_row and label not in q_row
    assert f"budget quick — {label}" not in md
    quick, smoke = groups
    assert label.upper() in plots.panel_title(smoke, "x")
    assert label.upper() not in plots.panel_title(quick, "x")
    rows = parse_board(md)
    assert [(r["budget"], r["pipeline_check"]) for r in rows] == [
        ("quick", False), ("smoke", True)]


def test_parse_board_round_trips_the_layout():
    es = [entry("a", 0.5, range(5)), entry("b", -0.25, range(3), budget="quick"),
          entry("c", 0.25, [0, 1]), entry("o", 1.0, range(5), declared=True),
          entry("z", 0.3, range(5), version="v2")]
    groups = board_groups(es, default_version="v1")
    rows = parse_board(to_markdown(layout(groups, "entries", ["diff_by_task.png"])))
    want = [(r["benchmark_version"], r["budget"], r["section"], r["rank"], r["name"],
             r["n_runs"], r["n_seeds"], r["iqm"], r["harm_rate"], r["provisional"],
             r["per_env"], r["per_regime"]) for g in groups for r in g.rows]
    got = [(r["benchmark_version"], r["budget"], r["section"], r["rank"], r["name"],
            r["n_runs"], r["n_seeds"], r["iqm"], r["harm_rate"], r["provisional"],
            r["per_env"], {k: v for k, v in r["per_regime"].items() if v is not None})
           for r in rows]
    assert got == want and len(got) == 5
    assert parse_board(to_markdown(layout([], "entries", []))) == []


def with_cells(d, scores, tasks=("hopper/clean-v2", "hopper/delay-v2", "hopper/nonlinear-v2"),
               mixtures=None):
    """Give a hand-written entry the aggregate groups of a seeds x tasks score matrix
    (its headline IQM set to the matrix's)."""
    seeds = list(range(scores.shape[0]))
    mixtures = mixtures or ["train-mixed"] * len(tasks)
    d["aggregates"]["groups"] = [
        {"env": t.split("/")[0], "task": t, "representation": "r", "mixture": m, "seeds": seeds,
         "run_normalized": scores[:, j].tolist(), "run_diffs": scores[:, j].tolist()}
        for j, (t, m) in enumerate(zip(tasks, mixtures))]
    d["aggregates"]["headline"]["iqm"] = stats.iqm(scores)
    return d


def test_ranked_rows_carry_the_gap_to_the_next_rank():
    rng = np.random.default_rng(0)
    top, mid = rng.normal(1.0, 0.1, (5, 3)), rng.normal(0.2, 0.1, (6, 3))
    low = mid[::-1] - 1e-3                                        # mid's runs, a hair lower
    es = [with_cells(entry("top", 0, range(5)), top), with_cells(entry("mid", 0, range(6)), mid),
          with_cells(entry("low", 0, range(6)), low)]
    (g,) = board_groups(es, default_version="v1")
    (t, m, lo) = g.sections["ranked"]
    assert [t["name"], m["name"], lo["name"]] == ["top", "mid", "low"]
    assert t["gap"] == stats.difference_ci(top, mid).to_dict() and t["gap"]["separated"]
    assert m["gap"]["diff"] == pytest.approx(1e-3) and not m["gap"]["separated"]
    assert lo["gap"] is None                                      # the last rank
    md = to_markdown(layout([g], "entries", []))
    (row,) = [ln for ln in md.splitlines() if "top.json" in ln]
    assert f"{t['gap']['diff']:+.3f} [{t['gap']['low']:+.3f}, {t['gap']['high']:+.3f}] *" in row
    parsed = {r["name"]: r["gap"] for r in parse_board(md)}
    assert parsed["top"]["separated"] and not parsed["mid"]["separated"]
    assert parsed["top"]["diff"] == pytest.approx(t["gap"]["diff"], abs=5e-4)
    assert parsed["low"] is None
    # tasks reordered in one entry: aligned by (env, task), the same gap
    perm = with_cells(entry("mid", 0, range(6)), mid[:, [2, 0, 1]],
                      tasks=("hopper/nonlinear-v2", "hopper/clean-v2", "hopper/delay-v2"))
    (g2,) = board_groups([es[0], perm], default_version="v1")
    assert g2.sections["ranked"][0]["gap"] == t["gap"]


def test_every_row_of_a_group_with_raw_is_compared_with_raw():
    """The study's question per row: does it beat raw observations? Asked of the
    ranked, the listed and the privileged rows; raw's own row and a group without
    raw have none."""
    rng = np.random.default_rng(2)
    raw = rng.normal(0.2, 0.1, (5, 3))
    better, same = rng.normal(1.0, 0.1, (5, 3)), raw[::-1] + 1e-3    # raw's runs, a hair higher
    listed, priv = rng.normal(0.9, 0.1, (2, 3)), rng.normal(0.6, 0.1, (5, 3))
    es = [with_cells(entry("raw", 0, range(5)), raw), with_cells(entry("better", 0, range(5)), better),
          with_cells(entry("same", 0, range(5)), same), with_cells(entry("few", 0, range(2)), listed),
          with_cells(entry("oracle", 0, range(5), declared=True), priv)]
    (g,) = board_groups(es, default_version="v1")
    assert g.reference == "raw"
    rows = {r["name"]: r for r in g.rows}
    assert rows["better"]["vs_ref"] == stats.difference_ci(better, raw).to_dict()
    assert rows["better"]["vs_ref"]["separated"]
    assert rows["same"]["vs_ref"]["diff"] == pytest.approx(1e-3) and not rows["same"]["vs_ref"]["separated"]
    assert rows["few"]["section"] == "few_seeds" and rows["few"]["vs_ref"] == stats.difference_ci(listed, raw).to_dict()
    assert rows["oracle"]["section"] == "privileged" and rows["oracle"]["vs_ref"]["separated"]
    assert rows["raw"]["vs_ref"] is None
    md = to_markdown(layout([g], "entries", []))
    assert md.count("| vs raw [95% CI] |") == 3                   # ranked, listed, privileged tables
    (row,) = [ln for ln in md.splitlines() if "better.json" in ln]
    b = rows["better"]["vs_ref"]
    assert f"{b['diff']:+.3f} [{b['low']:+.3f}, {b['high']:+.3f}] *" in row
    assert "vs raw [95% CI]" in to_html(layout([g], "entries", []))
    parsed = {r["name"]: r for r in parse_board(md)}
    assert all(r["reference"] == "raw" for r in parsed.values())
    assert parsed["better"]["vs_ref"]["diff"] == pytest.approx(b["diff"], abs=5e-4)
    assert parsed["better"]["vs_ref"]["separated"] and not parsed["same"]["vs_ref"]["separated"]
    assert parsed["raw"]["vs_ref"] is None
    assert parsed["better"]["per_env"] == {"hopper": rows["better"]["per_env"]["hopper"]}
    # no raw entry: no reference, no column
    (g2,) = board_groups(es[1:], default_version="v1")
    assert g2.reference is None and all(r["vs_ref"] is None for r in g2.rows)
    md2 = to_markdown(layout([g2], "entries", []))
    assert "[95% CI] | Harm rate" in md2 and "| vs raw" not in md2
    assert all(r["reference"] is None and r["vs_ref"] is None for r in parse_board(md2))


def test_no_gap_between_entries_over_other_cells():
    rng = np.random.default_rng(1)
    a = with_cells(entry("a", 0, range(5)), rng.normal(1, 0.1, (5, 3)))
    other_tasks = with_cells(entry("b", 0, range(5)), rng.normal(0, 0.1, (5, 3)),
                             tasks=("hopper/clean-v2", "hopper/delay-v2", "hopper/stress-v2"))
    (g,) = board_groups([a, other_tasks], default_version="v1")
    assert g.sections["ranked"][0]["gap"] is None
    two_mixtures = with_cells(entry("c", 0, range(5)), rng.normal(0, 0.1, (5, 3)),
                              tasks=("hopper/clean-v2", "hopper/clean-v2", "hopper/delay-v2"),
                              mixtures=["train-mixed", "train-safe-mix", "train-mixed"])
    (g,) = board_groups([a, two_mixtures], default_version="v1")
    assert g.sections["ranked"][0]["gap"] is None
    md = to_markdown(layout([g], "entries", []))
    assert [r["gap"] for r in parse_board(md)] == [None, None]


def test_committed_board_ranks_no_smoke_result(tmp_path):
    """The shipped entries (smoke runs) are listed as pipeline checks, unranked."""
    entries = read_entries(data_dir("leaderboard") / "entries")
    render_board(data_dir("leaderboard") / "entries", tmp_path)
    rows = parse_board((tmp_path / "README.md").read_text())
    assert sorted(r["name"] for r in rows) == sorted(e["manifest"]["name"] for e in entries)
    for r in rows:
        if r["budget"] == "smoke":
            assert r["rank"] is None and r["pipeline_check"]
    if any(e["manifest"]["budget"] == "smoke" for e in entries):
        assert f"— {PIPELINE_CHECK_LABEL}" in (tmp_path / "README.md").read_text()


def test_empty_board(tmp_path):
    out = render_board(tmp_path / "missing", tmp_path / "board")
    assert [p.name for p in out] == ["README.md", "index.html"]
    assert "No entries yet." in (tmp_path / "board" / "README.md").read_text()
    assert not [p for p in (tmp_path / "board").iterdir() if p.name.startswith(".tmp")]


@pytest.mark.parametrize("budget", ["smoke", "standard"])
def test_plot_has_one_panel_per_group(budget):
    es = [entry("a", 0.5, range(5), budget=budget)]
    es[0]["aggregates"]["groups"] = [
        {"task": "hopper/delay-v1", "representation": "a", "mixture": "m", "mean": 1.0,
         "ci95_low": 0.0, "ci95_high": 2.0, "mean_normalized": 0.1}]
    out = dict(plots.board_plots(board_groups(es, default_version="v1")))
    assert set(out) == {"diff_by_task.png", "heatmap_hopper.png"}
    assert all(v[:8] == b"\x89PNG\r\n\x1a\n" for v in out.values())


def test_each_group_says_what_its_intervals_show():
    """The paragraph above a group's tables counts what the intervals in them say:
    entries above / below 0 and above / below raw, whether rank 1 is separated,
    the privileged reference; nothing for a pipeline check."""
    from residual_bench.protocol.board.ranking import group_reading

    rng = np.random.default_rng(3)
    raw = rng.normal(0.2, 0.05, (5, 3))
    es = [with_cells(entry("raw", 0, range(5)), raw),
          with_cells(entry("best", 0, range(5)), rng.normal(1.0, 0.05, (5, 3))),
          with_cells(entry("tie", 0, range(5)), raw[::-1] + 1e-3),
          with_cells(entry("bad", 0, range(5)), rng.normal(-0.5, 0.05, (5, 3))),
          with_cells(entry("oracle", 0, range(5), declared=True), rng.normal(0.6, 0.05, (5, 3)))]
    heads = {"raw": (0.1, 0.3), "best": (0.9, 1.1), "tie": (-0.1, 0.4), "bad": (-0.6, -0.4),
             "oracle": (0.5, 0.7)}
    for e in es:
        h = e["aggregates"]["headline"]
        h["ci_low"], h["ci_high"] = heads[e["entry"]]
    (g,) = board_groups(es, default_version="v1")
    rd = group_reading(g)
    assert [r["name"] for r in g.sections["ranked"]] == ["best", "tie", "raw", "bad"]
    assert (rd["n_ranked"], rd["gain"], rd["harm"], rd["unclear"]) == (4, ["best", "raw"], ["bad"], ["tie"])
    assert (rd["reference"], rd["above_ref"], rd["below_ref"]) == ("raw", ["best"], ["bad"])
    assert rd["top"] == "best" and rd["top_separated"] is True
    assert [(p[0], p[4]) for p in rd["privileged"]] == [("oracle", 1)]
    md = to_markdown(layout([g], "entries", []))
    para = next(ln for ln in md.splitlines() if ln.startswith("**At these seeds:**"))
    assert "of the 4 ranked entries, 2 improve on the expert" in para and "1 harms it" in para
    assert "1 beats raw (vs raw interval above 0): best; 1 falls below it: bad." in para
    assert "Rank 1 (best) is separated from rank 2." in para
    assert "Privileged reference oracle:" in para and "interval above 0." in para
    assert "At these seeds" in to_html(layout([g], "entries", []))
    assert len(parse_board(md)) == 5                         # a paragraph, not a table row
    # tied top ranks, no raw: no reference sentence
    (g2,) = board_groups([es[2], with_cells(entry("tie2", 0, range(5)), raw[::-1] + 2e-3)],
                         default_version="v1")
    para2 = next(ln for ln in to_markdown(layout([g2], "entries", [])).splitlines()
                 if ln.startswith("**At these seeds:**"))
    assert "read the top ranks as tied" in para2 and "beat" not in para2
    # a pipeline check says nothing of its intervals
    smoke = [entry("a", 0.5, range(5), budget="smoke"), entry("b", 0.1, range(5), budget="smoke")]
    assert "At these seeds" not in to_markdown(layout(board_groups(smoke, default_version="v1"),
                                                      "entries", []))
