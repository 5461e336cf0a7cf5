"""`aonet experiment` on a tiny synthetic set: the grid runs, selection uses validation, tables and the
ensemble manifest are written, and a finished experiment is resumed without retraining."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.usefixtures("one_thread")


def test_grid_selects_on_validation_writes_tables_and_resumes(tiny_data, tmp_path, monkeypatch):
    from aonet.ensemble import load_manifest
    from aonet.experiment import run_experiment
    from aonet.extract import ExtractOptions

    kw = dict(
        categories=["chair", "table"],
        variants=["none", "attn12"],
        preset="tiny",
        max_steps=20,
        overrides=["train.validate_every=10"],
        limit=1,
        progress=False,
        generate_options=ExtractOptions(resolution0=16, upsampling_steps=0),
    )
    result = run_experiment(tiny_data, tmp_path / "exp", **kw)
    exp = tmp_path / "exp"
    assert len(result["cells"]) == 4
    for cat in ("chair", "table"):
        cells = [c for c in result["cells"] if c["category"] == cat]
        best = max(cells, key=lambda c: c["val_iou"])
        assert result["selected"][cat] == best["variant"]
    for stem in ("table1", "table2", "table3"):
        assert (exp / f"{stem}.md").is_file() and (exp / f"{stem}.csv").is_file()
    table1 = (exp / "table1.md").read_text()
    assert "published, not re-run" in table1 and "Chamfer-L1 ×10" in table1
    assert "0.571" in table1  # ONet's published mean IoU (Table I)
    manifest = json.loads((exp / "ensemble.json").read_text())
    assert set(manifest["categories"]) == {"03001627", "04379243"}  # keyed by synset (chair, table)
    with pytest.raises(Exception, match="router"):  # two categories need a router (not trained here)
        load_manifest(exp / "ensemble.json")

    # resumable: finished cells are not retrained
    import aonet.training

    monkeypatch.setattr(aonet.training, "train", lambda *a, **k: pytest.fail("retrained a finished cell"))
    again = run_experiment(tiny_data, tmp_path / "exp", **kw)
    assert again["selected"] == result["selected"]
