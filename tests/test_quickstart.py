"""`aonet quickstart --fast` end to end: data, two models, reconstructions, evaluation, report with grids."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.usefixtures("one_thread")


def test_quickstart_fast_writes_a_report_with_a_grid_per_test_shape(tmp_path):
    from PIL import Image

    from aonet.cli import main
    from aonet.data import ShapeNetDataset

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
