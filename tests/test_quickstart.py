"""`aonet quickstart --fast` end to end: data, two models, reconstructions, evaluation, report with grids; training
is measured in steps, and a model stopped short by the safety time limit is reported as degraded."""

from __future__ import annotations

import dataclasses
import json
import logging

import pytest

pytestmark = pytest.mark.usefixtures("one_thread")


def test_quickstart_fast_writes_a_report_with_a_grid_per_test_shape(tmp_path):
    from PIL import Image

    from aonet.cli import main
    from aonet.data import ShapeNetDataset
    from aonet.quickstart import FAST

    assert main(["quickstart", "--fast", "--out", str(tmp_path / "qs"), "--no-progress"]) == 0
    qs = tmp_path / "qs"
    shapes = ShapeNetDataset(qs / "data", "test", n_points=1).models
    grids = sorted((qs / "grids").glob("*.png"))
    assert len(grids) == len(shapes) >= 2
    with Image.open(grids[0]) as img:
        assert img.width > 3.5 * img.height  # input | ground truth | 2 models
    md = (qs / "report.md").read_text()
    assert "no attention — test split" in md and "attention (attn12) — test split" in md
    assert "IoU" in md and all(g.name in md for g in grids)
    html = (qs / "report.html").read_text()
    assert "<table>" in html and "<img" in html
    # a time limit far above the run's time: every model trains exactly its steps, and nothing is called degraded
    for variant in FAST.variants:
        summary = json.loads((qs / "runs" / variant / "summary.json").read_text())
        assert (summary["step"], summary["stopped"]) == (FAST.max_steps, "max_steps")
    assert f"{FAST.max_steps} steps" in md and "Warning" not in md and "degraded" not in html


def test_a_model_stopped_by_the_safety_limit_is_reported_degraded_and_a_rerun_trains_it_to_its_steps(
    tmp_path, caplog
):
    from aonet.quickstart import FAST, run_quickstart

    small = dataclasses.replace(
        FAST, categories=("chair",), variants=("none",), max_steps=12, validate_every=6
    )
    out = tmp_path / "qs"
    with caplog.at_level(logging.WARNING, logger="aonet"):
        run_quickstart(out, dataclasses.replace(small, train_seconds=1e-6), progress=False)
    summary = json.loads((out / "runs" / "none" / "summary.json").read_text())
    assert summary["stopped"] == "max_time" and summary["step"] < small.max_steps
    md, html = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert md.startswith("# aonet quickstart report\n\n> **Warning:**") and "degraded" in md
    assert f"only {summary['step']} of its {small.max_steps} steps" in md
    assert "class='warning'" in html and "degraded" in html
    assert any("degraded" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    mesh = next((out / "gen" / "none" / "meshes").rglob("*.off"))
    before = mesh.stat().st_mtime_ns

    run_quickstart(
        out, small, progress=False
    )  # same folder, generous limit: trains on, regenerates, no warning
    summary = json.loads((out / "runs" / "none" / "summary.json").read_text())
    assert (summary["step"], summary["stopped"]) == (small.max_steps, "max_steps")
    assert "Warning" not in (out / "report.md").read_text()
    assert mesh.stat().st_mtime_ns != before  # the degraded model's meshes were replaced


@pytest.mark.parametrize(
    "option, value", [("--steps", "0"), ("--train-seconds", "-5"), ("--train-seconds", "nan")]
)
def test_bad_step_and_time_options_are_one_line_errors_before_any_work(tmp_path, capsys, option, value):
    from badinput import assert_clean_failure, run_cli

    from aonet.errors import EXIT_USAGE

    result = run_cli(["quickstart", "--out", tmp_path / "qs", option, value], capsys)
    assert_clean_failure(result, EXIT_USAGE, option, value)
    assert not (tmp_path / "qs").exists()
