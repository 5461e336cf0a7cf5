"""The retrieval baselines for users: `aonet retrieve` / `aonet oracle` -> `aonet eval` -> `aonet compare` on a tiny
synthetic set (the picks' meshes are the training meshes, the one-step --eval equals `aonet eval`, the printed
paired difference equals one computed from the per-shape rows by hand); their bad inputs; and
`aonet experiment --baselines` on an already-run grid: labelled rows, paired differences, nothing retrained, and
numbers equal to a standalone `aonet retrieve --eval` on the same shapes.

The retrieval and oracle must-shows of issue 12 themselves (the nearest embedding's mesh exactly; oracle >=
retrieval on every shape, equal where retrieval finds the oracle's shape) are in tests/test_retrieval.py."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from aonet.errors import EXIT_USAGE
from tests.badinput import assert_clean_failure, run_cli

EVAL = ["--n-samples", "3000", "--bootstrap", "50", "--no-progress"]


@pytest.fixture(scope="module")
def data(synthetic_data) -> Path:
    """2 categories x 5 synthetic shapes (3 train / 1 val / 1 test each; one 32 px view, 4k points): the set of
    tests/test_bad_inputs_eval.py, built once per session."""
    return synthetic_data(["chair", "lamp"], 5, n_views=1, img_size=32, n_points=4000, n_surface=4000)


@pytest.fixture(scope="module")
def encoder_run(tmp_path_factory) -> Path:
    """An untrained tiny model at 32 px: a fixed (random) encoder is all retrieval needs."""
    from aonet.checkpoint import save_model
    from aonet.config import get_config
    from aonet.models import build_model

    torch.manual_seed(0)
    cfg = get_config("tiny")
    cfg.data.img_size = 32
    run = tmp_path_factory.mktemp("encoder")
    save_model(build_model(cfg.model), run, config=cfg)
    return run


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_retrieve_oracle_eval_compare_round_trip(data, encoder_run, tmp_path, capsys):
    from aonet.evaluate import read_rows

    retrieved, oracle = tmp_path / "retrieval", tmp_path / "oracle"
    result = run_cli(["retrieve", "--embedder", f"model:{encoder_run}", "--data", data, "--out", retrieved,
                      "--eval", *EVAL], capsys)  # fmt: skip
    assert result.code == 0, result.stderr
    assert (
        "retrieved 2 test shapes from 6 training shapes" in result.stdout and "| **mean** |" in result.stdout
    )
    picks = read_csv(retrieved / "retrieval.csv")
    assert len(picks) == 2
    for pick in picks:  # the prediction is the picked training shape's mesh, byte for byte
        assert (retrieved / "meshes" / pick["synset"] / f"{pick['model']}.off").read_bytes() == (
            data / pick["train_synset"] / pick["train_model"] / "model.off"
        ).read_bytes()
        assert pick["train_synset"] == pick["synset"]  # the pool is the test shapes' categories

    # the one-step --eval equals scoring the folder with `aonet eval`
    result = run_cli(
        ["eval", "--meshes", retrieved, "--data", data, "--out", tmp_path / "eval", *EVAL], capsys
    )
    assert result.code == 0, result.stderr
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    assert strip(read_rows(tmp_path / "eval" / "per_shape.csv")) == strip(
        read_rows(retrieved / "eval" / "per_shape.csv")
    )

    result = run_cli(
        ["oracle", "--data", data, "--out", oracle, "--include", retrieved, "--eval", *EVAL], capsys
    )
    assert result.code == 0, result.stderr
    result = run_cli(["compare", oracle / "eval", retrieved / "eval", "--json", tmp_path / "c.json"], capsys)
    assert result.code == 0, result.stderr
    assert "2 shapes in 2 categories" in result.stdout

    # the difference by hand: mean over categories of the per-shape differences (one shape per category here)
    a = {(r["synset"], r["model"]): r for r in read_rows(oracle / "eval" / "per_shape.csv")}
    b = {(r["synset"], r["model"]): r for r in read_rows(retrieved / "eval" / "per_shape.csv")}
    assert set(a) == set(b)
    saved = json.loads((tmp_path / "c.json").read_text())["metrics"]
    for metric in ("iou", "chamfer_l1_x10", "normal_consistency", "fscore"):
        by_category: dict[str, list[float]] = {}
        for key in a:
            by_category.setdefault(key[0], []).append(a[key][metric] - b[key][metric])
        expected = np.mean([np.mean(d) for d in by_category.values()])
        assert saved[metric]["mean"] == pytest.approx(expected, abs=1e-12)
        assert saved[metric]["a"] - saved[metric]["b"] == pytest.approx(expected, abs=1e-12)
        assert f"{expected:+.4f}" in result.stdout
    assert all(
        a[k]["iou"] >= b[k]["iou"] for k in a
    )  # the retrieval's picks are among the oracle's candidates
    assert saved["iou"]["mean"] >= 0


def test_retrieve_with_router_features_picks_the_brute_force_nearest(data, tmp_path, capsys):
    """`--embedder router:R`: the router's pooled backbone features; the picks equal a brute-force cosine argmax
    over the same features, computed here image by image."""
    from aonet.data.shapenet import _load_image
    from aonet.retrieval import _view_files, list_shapes, router_embedder
    from aonet.router import Router, RouterConfig, save_router

    torch.manual_seed(0)
    config = RouterConfig(categories=["03001627", "03636649"], img_size=32, width=8, blocks=(1, 1, 1, 1))
    save_router(Router(config), tmp_path / "router")
    out = tmp_path / "out"
    result = run_cli(["retrieve", "--embedder", f"router:{tmp_path / 'router'}", "--data", data, "--out", out,
                      "--views", "0", "--no-progress"], capsys)  # fmt: skip
    assert result.code == 0, result.stderr
    assert "router features" in result.stdout
    embed = router_embedder(tmp_path / "router").embed

    def feature(shape: tuple[str, str]) -> np.ndarray:
        with torch.no_grad():
            v = embed(_load_image(_view_files(data / shape[0] / shape[1])[0], 32)[None])[0].numpy()
        return v / np.linalg.norm(v)

    pool = list_shapes(data, "train")
    keys = np.stack([feature(shape) for shape in pool])
    for pick in read_csv(out / "retrieval.csv"):
        similarity = keys @ feature((pick["synset"], pick["model"]))
        own = [i for i, shape in enumerate(pool) if shape[0] == pick["synset"]]  # the pool: its category
        best = pool[max(own, key=lambda i: similarity[i])]
        assert (pick["train_synset"], pick["train_model"]) == best
        assert float(pick["cosine"]) == pytest.approx(similarity[pool.index(best)], abs=1e-5)
        assert (out / "meshes" / pick["synset"] / f"{pick['model']}.off").read_bytes() == (
            data / best[0] / best[1] / "model.off"
        ).read_bytes()


# ------------------------------------------------------------------------------------------------ bad input


def test_retrieve_bad_inputs_are_one_line_errors(data, encoder_run, tmp_path, capsys):
    args = ["--data", data, "--out", tmp_path / "out", "--no-progress"]
    cases = [
        (["--embedder", "resnet:x"], "--embedder", "model:RUN"),
        (["--embedder", f"model:{tmp_path / 'nope'}"], "--embedder", "no such folder"),
        (["--embedder", f"model:{data}"], "is not a model folder", "model.safetensors"),
        (["--embedder", f"router:{encoder_run}"], "is not a router folder", "router.json"),
    ]
    for extra, *named in cases:
        assert_clean_failure(run_cli(["retrieve", *extra, *args], capsys), EXIT_USAGE, *named)
    embed = ["--embedder", f"model:{encoder_run}"]
    missing = tmp_path / "no_data"
    assert_clean_failure(
        run_cli(["retrieve", *embed, "--data", missing, "--out", tmp_path / "o"], capsys), EXIT_USAGE, missing
    )
    empty = tmp_path / "empty_pool"  # a pool split without shapes
    shutil.copytree(data, empty)
    for synset in ("03001627", "03636649"):
        (empty / synset / "none.lst").write_text("")
    result = run_cli(
        ["retrieve", *embed, "--data", empty, "--train-split", "none", "--out", tmp_path / "o"], capsys
    )
    assert_clean_failure(result, EXIT_USAGE, "'none'", "no shapes")
    result = run_cli(["oracle", "--data", data, "--out", tmp_path / "o", "--include", tmp_path], capsys)
    assert_clean_failure(result, EXIT_USAGE, "--include", "retrieval.json")
    assert not (tmp_path / "o").exists() and not (tmp_path / "out").exists()  # nothing written


def write_evaluation(folder: Path, shapes: list[str], iou: float | list[float] = 0.5, **settings) -> Path:
    """An `aonet eval` folder of chair shapes `shapes` (per_shape.csv with the given IoU, eval_settings.json)."""
    from aonet.evalrows import CSV_NAME, FLOAT_FIELDS, ROW_FIELDS, SETTINGS_NAME, write_rows

    folder.mkdir()
    ious = [iou] * len(shapes) if isinstance(iou, float) else iou
    scores = {"chamfer_l1": 0.1, "chamfer_l1_x10": 1.0, "normal_consistency": 0.8, "fscore": 0.3}
    blank = {**dict.fromkeys(ROW_FIELDS, ""), **dict.fromkeys(FLOAT_FIELDS, 0.0), "synset": "03001627"}
    rows = [
        {**blank, **scores, "iou": v, "model": m, "empty": False, "missing": False, "unreadable": False}
        for m, v in zip(shapes, ious, strict=True)
    ]
    write_rows(rows, folder / CSV_NAME)
    recorded = {"data": "/d", "split": "test", "n_samples": 100, "seed": 0, "fscore_threshold": 0.01}
    (folder / SETTINGS_NAME).write_text(json.dumps({**recorded, **settings}))
    return folder


def test_compare_refuses_what_cannot_be_paired(tmp_path, capsys):
    def evaluation(name: str, shapes: list[str], **settings) -> Path:
        return write_evaluation(tmp_path / name, shapes, **settings)

    a, b = evaluation("a", ["m1", "m2"]), evaluation("b", ["m1", "m3"])
    assert_clean_failure(run_cli(["compare", a, b], capsys), EXIT_USAGE, "different shapes", "m2")
    assert_clean_failure(run_cli(["compare", a, tmp_path / "x"], capsys), EXIT_USAGE, "x: no such")
    (tmp_path / "plain").mkdir()
    assert_clean_failure(run_cli(["compare", a, tmp_path / "plain"], capsys), EXIT_USAGE, "per_shape.csv")
    assert_clean_failure(
        run_cli(["compare", a, evaluation("none", [])], capsys), EXIT_USAGE, "no scored shapes"
    )
    other = evaluation("other", ["m1", "m2"], n_samples=5)
    assert_clean_failure(run_cli(["compare", a, other], capsys), EXIT_USAGE, "n_samples")
    same = evaluation("same", ["m2", "m1"], seed=3)  # another order and seed: paired by name, compared
    result = run_cli(["compare", a, same], capsys)
    assert result.code == 0 and "| IoU ↑ | 0.5000 | 0.5000 | +0.0000" in result.stdout


def test_compare_over_training_runs(tmp_path, capsys):
    """Comma-joined folders are runs of one variant: the difference of the run means, an interval over shapes and
    runs (wider than over shapes alone), and the same refusals as for one run each."""
    shapes = [f"m{i}" for i in range(6)]
    base = np.linspace(0.3, 0.8, 6)
    runs_a = [
        write_evaluation(tmp_path / f"a{r}", shapes, list(base + 0.1 + d)) for r, d in enumerate((0, 0.02))
    ]
    runs_b = [write_evaluation(tmp_path / f"b{r}", shapes, list(base + d)) for r, d in enumerate((0, 0.04))]
    joined = [",".join(str(p) for p in runs) for runs in (runs_a, runs_b)]
    result = run_cli(["compare", *joined, "--json", tmp_path / "runs.json"], capsys)
    assert result.code == 0 and "2 / 2 runs, 6 shapes in 1 categories" in result.stdout
    iou = json.loads((tmp_path / "runs.json").read_text())["metrics"]["iou"]
    assert iou["mean"] == pytest.approx(0.11 - 0.02) and iou["a"] == pytest.approx(np.mean(base) + 0.11)
    assert iou["runs_b_scores"] == pytest.approx([np.mean(base), np.mean(base) + 0.04])
    # pooled run spread of (0, 0.02) and (0, 0.04) around their means: sd sqrt((0.02^2 + 0.04^2) / 2 / 2)
    assert iou["run_sd"] == pytest.approx(np.sqrt((0.02**2 + 0.04**2) / 4)) and iou["se_runs"] > 0
    assert iou["ci"][0] < iou["mean"] < iou["ci"][1]
    other = write_evaluation(tmp_path / "other", shapes, n_samples=5)
    refused = run_cli(["compare", f"{joined[0]},{other}", joined[1]], capsys)
    assert_clean_failure(refused, EXIT_USAGE, "n_samples", "other")
    fewer = write_evaluation(tmp_path / "fewer", shapes[:5])
    assert_clean_failure(
        run_cli(["compare", joined[0], f"{fewer},{runs_b[0]}"], capsys), EXIT_USAGE, "different shapes"
    )


def test_experiment_refuses_bad_baselines_before_training(data, tmp_path, capsys, monkeypatch):
    import aonet.training

    monkeypatch.setattr(aonet.training, "train", lambda *a, **k: pytest.fail("trained before checking"))
    base = ["experiment", "--data", data, "--out", tmp_path / "exp", "--preset", "tiny", "--variants", "none"]
    cases = [
        (["--baselines", "retrieval,nearest"], "--baselines", "'nearest'"),
        (["--baselines", "retrieval-router"], "--baselines retrieval-router", "--router"),
        (["--baselines", "retrieval", "--router", data], "--router", "router.json"),
        (["--baselines", "retrieval", "--retrieval-encoder", "attn34"], "--retrieval-encoder", "'attn34'"),
    ]
    for extra, *named in cases:
        assert_clean_failure(run_cli([*base, *extra], capsys), EXIT_USAGE, *named)
    assert not (tmp_path / "exp").exists()


# ------------------------------------------------------------------------------------------------ experiment


@pytest.mark.usefixtures("one_thread")
def test_experiment_baselines_add_labelled_rows_equal_to_standalone_retrieval(
    tiny_data, tmp_path, monkeypatch, capsys
):
    from aonet.evaluate import read_rows
    from aonet.experiment import run_experiment
    from aonet.extract import ExtractOptions

    exp = tmp_path / "exp"
    kw = dict(categories=["chair", "table"], variants=["none"], all_class=True, preset="tiny", max_steps=4,
              overrides=["train.validate_every=2"], limit=1, progress=False,
              generate_options=ExtractOptions(resolution0=16, upsampling_steps=0))  # fmt: skip
    before = run_experiment(tiny_data, exp, **kw)
    assert before["baselines"] == [] and not (exp / "baselines.md").exists()
    manifest = (exp / "ensemble.json").read_text()

    import aonet.generate
    import aonet.training

    monkeypatch.setattr(aonet.training, "train", lambda *a, **k: pytest.fail("retrained a finished cell"))
    monkeypatch.setattr(
        aonet.generate, "generate", lambda *a, **k: pytest.fail("regenerated a finished cell")
    )
    result = run_experiment(tiny_data, exp, baselines=["oracle", "retrieval"], **kw)
    assert [(c["category"], c["variant"]) for c in result["baselines"]] == [
        (cat, kind) for cat in ("chair", "table", "all") for kind in ("retrieval", "oracle")
    ]
    assert result["selected"] == before["selected"] and (exp / "ensemble.json").read_text() == manifest
    table2, table3 = (exp / "table2.md").read_text(), (exp / "table3.md").read_text()
    for cat in ("chair", "table"):
        assert f"| {cat} | retrieval (baseline; encoder: none) |" in table2
        assert f"| {cat} | oracle NN (baseline; upper bound of retrieval) |" in table2
    assert "| **mean** | retrieval (baseline) |" in table2 and "| **mean** | oracle NN (baseline) |" in table2
    assert not any("✓" in line and "baseline" in line for line in table2.splitlines())  # never selected
    assert "| retrieval (baseline; encoder: none), per category |" in table3
    assert "| all-class oracle NN (baseline; upper bound of retrieval) |" in table3
    paired = (exp / "baselines.md").read_text()
    for label in ("ensemble (selected on val) − retrieval", "none − retrieval", "oracle NN − ensemble",
                  "all-class none − all-class retrieval", "all-class oracle NN − all-class none"):  # fmt: skip
        assert f"| {label}" in paired
    assert {row["variant"] for row in read_csv(exp / "table2.csv")} == {
        "none",
        "baseline:retrieval",
        "baseline:oracle",
    }

    # the cell's numbers are those of a standalone `aonet retrieve --eval` with the same encoder on the same shapes
    for cat, synset in (("chair", "03001627"), ("table", "04379243")):
        cell = next(c for c in result["baselines"] if c["cell"] == f"{cat}__retrieval")
        assert cell["embedder"] == f"model:{exp / 'runs' / cat / 'none'}"
        alone = tmp_path / f"alone_{cat}"
        cli = run_cli(["retrieve", "--embedder", cell["embedder"], "--data", tiny_data, "--categories", cat,
                       "--limit", "1", "--out", alone, "--eval", "--no-progress"], capsys)  # fmt: skip
        assert cli.code == 0, cli.stderr
        summary = json.loads((alone / "eval" / "summary.json").read_text())
        assert summary["categories"][synset] == cell["test"][synset]
        oracle = {
            (r["synset"], r["model"]): r["iou"]
            for r in read_rows(exp / "eval" / f"{cat}__oracle" / "per_shape.csv")
        }
        for row in read_rows(alone / "eval" / "per_shape.csv"):
            assert oracle[(row["synset"], row["model"])] >= row["iou"]

    # cached: a rerun computes nothing again
    import aonet.retrieval

    monkeypatch.setattr(aonet.retrieval, "retrieve", lambda *a, **k: pytest.fail("recomputed a baseline"))
    monkeypatch.setattr(aonet.retrieval, "oracle_nn", lambda *a, **k: pytest.fail("recomputed a baseline"))
    again = run_experiment(tiny_data, exp, baselines=["retrieval", "oracle"], **kw)
    assert [c["test"] for c in again["baselines"]] == [
        json.loads(json.dumps(c["test"])) for c in result["baselines"]
    ]
