"""The recipe table (issue 12 §2): each probe run beside the plain run of its training seed."""

import pytest

from residual_bench.protocol import recipe

HP = {"sac": {"delta_l2": 1.0}}
TASKS = ("hopper/clean-v2", "hopper/nonlinear-v2", "hopper/ramp-mismatch-v2")


@pytest.fixture
def folders(tmp_path, write_curve_run):
    root = tmp_path / "curves"
    base, probe, plain_elsewhere, kept = (root / n / "runs" for n in ("v2", "v2-probe-l2", "v2-more-plain",
                                                                      "v2-keep12"))
    for d in (base, probe, plain_elsewhere, kept):
        d.mkdir(parents=True)
    write_curve_run(base, "b0", "oracle", 0, {100: [10.0, 20.0], 200: [100.0, 100.0]}, tasks=TASKS)
    write_curve_run(base, "b1", "oracle", 1, {100: [0.0, 0.0]}, tasks=TASKS)
    write_curve_run(probe, "p0", "oracle", 0, {100: [40.0, 50.0], 200: [50.0, 50.0]}, hyperparameters=HP, tasks=TASKS)
    write_curve_run(probe, "p1", "oracle", 1, {100: [-10.0, -10.0], 200: [0.0, 0.0]}, hyperparameters=HP, tasks=TASKS)
    write_curve_run(probe, "p2", "oracle", 2, {100: [5.0]}, hyperparameters=HP, tasks=TASKS)
    write_curve_run(plain_elsewhere, "q0", "oracle", 0, {100: [0.0]}, tasks=TASKS)
    # a representation's kwargs make another representation, not another recipe
    write_curve_run(kept, "k0", "oracle", 0, {100: [70.0]}, tasks=TASKS, hyperparameters={"representation": {"keep": 12}})
    return root


def test_each_probe_run_is_compared_with_the_plain_run_of_its_seed(folders):
    path, result = recipe.write_recipe(str(folders / "v2"))
    assert path == str(folders / "RECIPE.md")
    got = {(p["seed"], p["checkpoint"]): p for p in result["pairs"]}
    # seed 0 at 100: probe 45 vs plain 15 (the ramp task is not in the fixed-suite mean, but per task)
    assert set(got) == {(0, 100), (0, 200), (1, 100)}        # seed 1 plain never reached 200
    assert got[(0, 100)]["delta"] == pytest.approx(30.0) and got[(0, 200)]["delta"] == pytest.approx(-50.0)
    assert got[(1, 100)]["delta"] == pytest.approx(-10.0)
    assert got[(0, 100)]["tasks"]["hopper/ramp-mismatch-v2"] == pytest.approx(30.0)
    assert [u["seed"] for u in result["unpaired"]] == [2]
    md = (folders / "RECIPE.md").read_text()
    assert "| v2-probe-l2 | `{\"sac\": {\"delta_l2\": 1.0}}` | hopper | oracle (train-mixed) | 100 | 2 | +10 | [-244, +264] |" in md
    assert "| hopper | oracle (train-mixed) | 200 | 1 | -50 | — |" in md        # one seed: no interval
    assert "s0 +30*, s1 -10*" in md             # no platform recorded: flagged
    assert "v2-probe-l2: hopper/train-mixed/oracle seed 2" in md
    assert "v2-more-plain" not in md            # a folder of the plain recipe is no probe
    assert "v2-keep12" not in md                # nor one of a representation's kwargs


def test_bad_folders_are_named(folders, tmp_path):
    with pytest.raises(ValueError, match="no curve runs under"):
        recipe.write_recipe(str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="probe folder\\(s\\) without curve runs: .*nope"):
        recipe.write_recipe(str(folders / "v2"), [str(folders / "nope")])


def test_a_probe_folder_can_be_the_base_of_a_probe_that_adds_to_its_recipe(tmp_path, write_curve_run):
    """e.g. a float16 replay on top of the band encoder: compared with the band run of
    its seed (not the plain one), and the change shown is the float16 setting alone."""
    band = {"encoder": {"rg2d": "band"}}
    band16 = {"encoder": {"rg2d": "band"}, "sac": {"replay_float16": True}}
    root = tmp_path / "curves"
    for n in ("v2", "v2-band", "v2-band-f16"):
        (root / n / "runs").mkdir(parents=True)
    write_curve_run(root / "v2" / "runs", "c0", "action_rg2d_full", 0, {100: [0.0, 0.0]}, tasks=TASKS)
    write_curve_run(root / "v2-band" / "runs", "b0", "action_rg2d_full", 0, {100: [20.0, 20.0]},
                    hyperparameters=band, tasks=TASKS)
    write_curve_run(root / "v2-band-f16" / "runs", "f0", "action_rg2d_full", 0, {100: [25.0, 25.0]},
                    hyperparameters=band16, tasks=TASKS)
    _, result = recipe.write_recipe(str(root / "v2-band"), [str(root / "v2-band-f16")])
    (pair,) = result["pairs"]
    assert pair["delta"] == pytest.approx(5.0)                       # against band, not the plain 0
    assert pair["hyperparameters"] == {"sac": {"replay_float16": True}}
    # against the plain recipe the same probe run changes both settings
    _, result = recipe.write_recipe(str(root / "v2"), [str(root / "v2-band-f16")])
    (pair,) = result["pairs"]
    assert pair["delta"] == pytest.approx(25.0) and pair["hyperparameters"] == band16
    # a base run of the probe's own recipe is not its twin
    _, result = recipe.write_recipe(str(root / "v2-band-f16"), [str(root / "v2-band-f16")])
    assert result["pairs"] == [] and [u["seed"] for u in result["unpaired"]] == [0]
