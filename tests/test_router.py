"""Category router: training on a tiny synthetic split, per-category accuracy, save/load, head-on-encoder mode."""

from __future__ import annotations

import json

import pytest
import torch

import aonet
from aonet.cli import main
from aonet.config import get_config
from aonet.errors import AonetError
from aonet.router import Router, RouterConfig, load_router, save_router, train_router


@pytest.fixture(scope="module")
def data_root(synthetic_data):
    return synthetic_data(
        ["chair", "airplane"], 5, n_views=2, img_size=64, n_points=500, n_surface=500, supersample=1
    )


def test_save_load_roundtrip(tmp_path):
    torch.manual_seed(0)
    router = Router(
        RouterConfig(categories=["03001627", "02691156"], img_size=32, width=8, blocks=(1, 1, 1, 1))
    )
    save_router(router, tmp_path / "r", metrics={"note": "x"})
    back = load_router(tmp_path / "r")
    x = torch.rand(3, 3, 32, 32)
    assert torch.allclose(router.eval()(x), back(x))
    probs = back.predict(x)
    assert probs.shape == (3, 2) and torch.allclose(probs.sum(-1), torch.ones(3))
    assert json.loads((tmp_path / "r" / "router.json").read_text())["metrics"] == {"note": "x"}
    with pytest.raises(FileNotFoundError, match="train-router"):
        load_router(tmp_path / "missing")
    (tmp_path / "r" / "router.json").write_text("{}")
    with pytest.raises(AonetError, match="not a valid router config"):
        load_router(tmp_path / "r")
    with pytest.raises(AonetError, match="at least 2"):
        Router(RouterConfig(categories=["03001627"]))


def test_train_router_cli_reports_per_category_accuracy(data_root, tmp_path, capsys):
    code = main(
        [
            "train-router",
            "--data",
            str(data_root),
            "--out",
            str(tmp_path / "router"),
            "--steps",
            "30",
            "--batch-size",
            "8",
            "--width",
            "8",
            "--img-size",
            "32",
            "--device",
            "cpu",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "top-1" in out and "chair" in out and "airplane" in out
    metrics = json.loads((tmp_path / "router" / "router.json").read_text())["metrics"]["test"]
    assert set(metrics["per_category"]) == {"chair", "airplane"}
    assert sum(metrics["counts"].values()) == 2  # 5 shapes per class, 20% test -> 1 each, view 000
    assert all(0.0 <= a <= 1.0 for a in metrics["per_category"].values())
    router = load_router(tmp_path / "router")
    assert router.categories == ["02691156", "03001627"] and router.category_names["03001627"] == "chair"


def test_head_on_trained_encoder(data_root, tmp_path):
    torch.manual_seed(0)
    cfg = get_config("tiny")
    cfg.data.img_size = 32
    model = aonet.build_model(cfg.model)
    aonet.save_model(model, tmp_path / "run", config=cfg)
    report = train_router(
        data_root,
        tmp_path / "router",
        init_run=tmp_path / "run",
        steps=5,
        batch_size=4,
        progress=False,
        device="cpu",
    )
    router = load_router(tmp_path / "router")
    assert router.config.init_run == str(tmp_path / "run") and router.img_size == 32
    # frozen: the backbone is still the run's encoder, only the linear head changed
    enc = model.encoder.state_dict()
    for k, v in router.net.state_dict().items():
        if not k.startswith("fc."):
            assert torch.equal(v, enc[k]), k
    assert report.steps == 5 and set(report.per_category) == {"chair", "airplane"}


@pytest.mark.slow
def test_router_learns_synthetic_categories(tmp_path):
    from aonet.data import BuildSettings, build_synthetic

    root = tmp_path / "syn"  # 12 shapes per category: 2 unseen test shapes each (the module fixture has 1)
    build_synthetic(
        root,
        ["chair", "airplane"],
        settings=BuildSettings(n_views=4, img_size=64, n_points=500, n_surface=500, supersample=1),
        shapes_per_category=12,
        progress=False,
    )
    report = train_router(
        root,
        tmp_path / "router",
        steps=300,
        batch_size=16,
        width=8,
        img_size=32,
        progress=False,
        device="cpu",
    )
    assert report.accuracy == 1.0, report.table()


def test_thread_cap_lowers_an_adaptive_count_keeps_an_explicit_one_and_is_lifted_after(monkeypatch):
    """`train_router` runs under `threads.capped(MAX_THREADS)` (the cap the CLI used to set for good)."""
    import os

    from aonet import threads

    ncpu = threads.cpu_count()
    if ncpu < 2:
        pytest.skip("needs 2 CPUs")
    monkeypatch.delenv("AONET_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(ncpu)  # OpenMP's default: the policy adapts it
        monkeypatch.setattr(threads, "_POLICY", threads.ThreadPolicy(read_stat=lambda: None))
        monkeypatch.setattr(threads, "_PID", os.getpid())
        with threads.capped(1):
            assert torch.get_num_threads() == 1 and threads.policy().limit == 1
        assert threads.policy().limit == ncpu
        threads.policy().fix(2, "--threads/AONET_THREADS")
        with threads.capped(1):
            assert torch.get_num_threads() == 2  # an explicit count stays
    finally:
        torch.set_num_threads(before)
