"""The public names DESIGN.md promises exist at the top level."""

import residual_bench as rb


def test_public_api_names():
    for name in ("list_tasks", "load", "load_residual", "register_representation", "evaluate",
                 "run_baselines", "submit", "list_representations", "suite"):
        assert callable(getattr(rb, name)), name


def test_evaluate_validates_the_manifest_first(tmp_path):
    import pytest

    from residual_bench.protocol.submission import SubmissionError

    (tmp_path / "submission.toml").write_text('schema_version = 1\nkind = "robot"\n')
    with pytest.raises(SubmissionError, match="kind"):
        rb.evaluate(tmp_path, store=str(tmp_path / "s.sqlite"))
