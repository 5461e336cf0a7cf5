"""generate + eval end to end on a tiny synthetic set (untrained and briefly trained tiny models), the
aggregation (`summarize`, `format_table`) against hand computations, and ONet-layout inputs."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from aonet.evaluate import evaluate, format_table, read_rows, summarize

METRICS = ("iou", "chamfer_l1", "chamfer_l1_x10", "normal_consistency", "fscore")


@pytest.fixture(scope="module")
def tiny_data(synthetic_data) -> Path:
    """2 categories x 5 synthetic shapes, 2 views of 64 px, 20k occupancy / 20k surface points (this module's own
    set, in place of conftest's `tiny_data`)."""
    return synthetic_data(["chair", "lamp"], 5, n_views=2, img_size=64, n_points=20_000, n_surface=20_000)


@pytest.fixture(scope="module")
def untrained_run(tmp_path_factory) -> Path:
    from aonet.checkpoint import save_model
    from aonet.config import get_config
    from aonet.models import build_model

    torch.manual_seed(0)
    cfg = get_config("tiny")
    run = tmp_path_factory.mktemp("untrained")
    save_model(build_model(cfg.model), run, config=cfg)
    return run


def test_summarize_matches_hand_computation():
    rows = []
    for synset, values in (("03001627", [0.2, 0.4, 0.6]), ("03636649", [0.9])):
        for i, v in enumerate(values):
            rows.append({"synset": synset, "model": f"m{i}", "empty": v == 0.9, "missing": False,
                         **{m: v for m in METRICS}})  # fmt: skip
    summary = summarize(rows, bootstrap=200)
    chairs, lamps = summary["categories"]["03001627"], summary["categories"]["03636649"]
    assert chairs["name"] == "chair" and chairs["n"] == 3 and lamps["empty"] == 1
    assert chairs["iou"]["mean"] == pytest.approx(0.4)
    assert summary["mean"]["iou"]["mean"] == pytest.approx((0.4 + 0.9) / 2)  # mean of category means
    assert summary["instance_mean"]["iou"]["mean"] == pytest.approx((0.2 + 0.4 + 0.6 + 0.9) / 4)
    lo, hi = chairs["iou"]["ci"]
    assert 0.2 <= lo <= 0.4 <= hi <= 0.6
    assert lamps["iou"]["ci"] == [pytest.approx(0.9), pytest.approx(0.9)]
    assert summary["n_empty"] == 1 and summary["empty"] == ["03636649/m0"]
    table = format_table(summary)
    assert "| chair |" in table and "| **mean** |" in table and "| instance mean |" in table
    assert "Chamfer-L1 ×10" in table and "Chamfer-L1 raw" in table and "F@1%" in table
    again = summarize(rows, bootstrap=200)
    assert again["categories"]["03001627"]["iou"]["ci"] == chairs["iou"]["ci"]  # seeded


def test_generate_and_eval_untrained_end_to_end(tiny_data, untrained_run, tmp_path):
    from aonet.cli import main

    gen, out = tmp_path / "gen", tmp_path / "eval"
    assert main(["generate", "--run", str(untrained_run), "--data", str(tiny_data), "--split", "test",
                 "--out", str(gen), "--device", "cpu", "--no-progress"]) == 0  # fmt: skip
    meshes = sorted((gen / "meshes").glob("*/*.off"))
    test_models = [
        line for s in ("03001627", "03636649") for line in (tiny_data / s / "test.lst").read_text().split()
    ]
    assert len(meshes) == len(test_models) > 0
    assert len(list((gen / "input").glob("*/*.png"))) == len(test_models)
    timing = list(csv.DictReader((gen / "generation.csv").open()))
    assert len(timing) == len(test_models) and float(timing[0]["seconds_extract"]) > 0
    assert json.loads((gen / "generation.json").read_text())["generated"] == len(test_models)

    assert main(["eval", "--meshes", str(gen), "--data", str(tiny_data), "--split", "test", "--out", str(out),
                 "--n-samples", "20000", "--bootstrap", "100", "--no-progress"]) == 0  # fmt: skip
    rows = read_rows(out / "per_shape.csv")
    assert len(rows) == len(test_models)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["categories"]) == {"03001627", "03636649"}
    assert summary["n_shapes"] == len(test_models) and summary["n_missing"] == 0
    for row in rows:
        assert 0.0 <= row["iou"] <= 1.0 and row["chamfer_l1_x10"] == pytest.approx(
            10 * row["chamfer_l1"], rel=1e-4
        )
    assert "| **mean** |" in (out / "table.md").read_text()


def test_generate_and_eval_briefly_trained(tiny_data, tmp_path):
    """A tiny model trained for 60 steps (~3 s) puts surfaces near the shapes (untrained: Chamfer-L1 ~0.3)."""
    from aonet.config import get_config
    from aonet.extract import ExtractOptions
    from aonet.generate import generate
    from aonet.training import train

    cfg = get_config("tiny")
    cfg.data.root = str(tiny_data)
    cfg.train.validate_every = 1000
    cfg.train.tensorboard, cfg.train.n_render = False, 0
    run = train(cfg, tmp_path / "run", max_steps=60, progress=False)
    generate(run, tiny_data, "test", tmp_path / "gen", device="cpu", progress=False,
             options=ExtractOptions(resolution0=16))  # fmt: skip
    summary = evaluate(tmp_path / "gen", tiny_data, "test", tmp_path / "eval", n_samples=20_000, bootstrap=100,
                       progress=False)  # fmt: skip
    assert summary["mean"]["chamfer_l1"]["mean"] < 0.2 and summary["mean"]["iou"]["mean"] > 0.0
    assert (tmp_path / "eval" / "table.md").is_file()


def test_eval_accepts_onet_layout_and_counts_missing_meshes(tiny_data, tmp_path):
    """An ONet-style folder (meshes/<synset>/<model>.off, nothing else): one mesh missing, one corrupt."""
    from pykdtree.kdtree import KDTree

    from aonet.data import load_sample_dir
    from aonet.mise import extract_mesh

    split = "train"  # more shapes than the 1-per-category test split
    shapes = [
        (s, m) for s in ("03001627", "03636649") for m in (tiny_data / s / f"{split}.lst").read_text().split()
    ]
    onet = tmp_path / "onet_generation"
    for synset, model in shapes[1:]:
        gt = load_sample_dir(tiny_data / synset / model)
        tree = KDTree(gt["points"])

        def nearest_label(p: torch.Tensor, occ=gt["occupancies"], tree=tree) -> torch.Tensor:
            return torch.from_numpy(np.where(occ[tree.query(p.numpy())[1]], 5.0, -5.0))

        mesh, _ = extract_mesh(nearest_label, dense=48)  # a plausible closed prediction, normalised frame
        (onet / "meshes" / synset).mkdir(parents=True, exist_ok=True)
        mesh.export(onet / "meshes" / synset / f"{model}.off")  # trimesh's writer, like ONet's
    corrupt = f"{shapes[1][0]}/{shapes[1][1]}"
    (onet / "meshes" / f"{corrupt}.off").write_text("OFF\n3 1 0\n0 0 0\n")
    summary = evaluate(
        onet, tiny_data, split, tmp_path / "eval", n_samples=20_000, bootstrap=50, progress=False
    )
    missing = f"{shapes[0][0]}/{shapes[0][1]}"
    assert summary["missing"] == [missing] and summary["unreadable"] == [corrupt] and summary["n_empty"] == 2
    rows = {f"{r['synset']}/{r['model']}": r for r in read_rows(tmp_path / "eval" / "per_shape.csv")}
    assert len(rows) == len(shapes)
    for key in (missing, corrupt):
        assert rows[key]["empty"] and rows[key]["iou"] == 0.0
        assert rows[key]["chamfer_l1"] == pytest.approx(math.sqrt(3), rel=1e-5)
    others = [r for k, r in rows.items() if k not in (missing, corrupt)]
    assert np.mean([r["iou"] for r in others]) > 0.5
    assert "missing files: 1" in (tmp_path / "eval" / "table.md").read_text()


def test_eval_errors(tiny_data, tmp_path):
    from aonet.cli import main

    with pytest.raises(FileNotFoundError):
        evaluate(tmp_path / "nope", tiny_data, "test", tmp_path / "eval", progress=False)
    assert (
        main(["eval", "--meshes", str(tmp_path / "nope"), "--data", str(tiny_data), "--out", str(tmp_path)])
        == 2
    )
