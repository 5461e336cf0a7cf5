"""Retrieval baselines on a tiny synthetic set: the nearest embedding's training mesh is returned exactly, the
oracle is >= retrieval on every shape and equal where retrieval finds the oracle's shape; the chunked searches
against brute force; the occupancy-only mesh against the GT mesh."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from aonet.data.splits import format_split_list, read_split_list
from aonet.retrieval import (
    ImageEmbedder,
    grid_shortlist,
    model_embedder,
    nearest_embeddings,
    occupancy_mesh,
    oracle_nn,
    retrieve,
)

CHAIR, LAMP = "03001627", "03636649"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """2 categories x 5 synthetic shapes (3 train / 1 val / 1 test each), 2 views of 32 px, 4k points; plus
    one test shape per category that is a copy of a training shape (its images equal a training shape's)."""
    from aonet.data import BuildSettings, build_synthetic

    root = tmp_path_factory.mktemp("retrieval_data")
    build_synthetic(
        root,
        ["chair", "lamp"],
        5,
        BuildSettings(n_views=2, img_size=32, n_points=4000, n_surface=2000),
        progress=False,
    )
    for synset in (CHAIR, LAMP):
        source = read_split_list(root / synset / "train.lst")[1]
        shutil.copytree(root / synset / source, root / synset / f"copy_of_{source}")
        tests = read_split_list(root / synset / "test.lst") + [f"copy_of_{source}"]
        (root / synset / "test.lst").write_text(format_split_list(tests))
    return root


@pytest.fixture(scope="module")
def encoder_run(tmp_path_factory) -> Path:
    """An untrained tiny model: a fixed (random) encoder is all retrieval needs."""
    from aonet.checkpoint import save_model
    from aonet.config import get_config
    from aonet.models import build_model

    torch.manual_seed(0)
    cfg = get_config("tiny")
    cfg.data.img_size = 32
    run = tmp_path_factory.mktemp("encoder")
    save_model(build_model(cfg.model), run, config=cfg)
    return run


def test_nearest_neighbours_matches_brute_force_across_chunks():
    rng = np.random.default_rng(0)
    keys, queries = rng.normal(size=(50, 8)), rng.normal(size=(7, 8))
    keys[31] = 3.0 * queries[2]  # same direction, other length: cosine 1
    index, similarity = nearest_embeddings(queries, keys, chunk=6)
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    brute = unit(queries) @ unit(keys).T
    assert index.tolist() == brute.argmax(axis=1).tolist() and index[2] == 31
    np.testing.assert_allclose(similarity, brute.max(axis=1), rtol=1e-5)
    tied = np.concatenate([keys[:10], keys[:10]])  # ties across chunks: the first occurrence wins
    assert (nearest_embeddings(queries, tied, chunk=4)[0] < 10).all()


def test_retrieval_returns_the_mesh_of_the_nearest_embedding(data, tmp_path):
    """Hand-made embeddings: each test image is closest to a chosen training shape's second view."""
    from aonet.retrieval import list_shapes

    pool, tests = list_shapes(data, "train"), list_shapes(data, "test", limit=1)  # limit=1: not the copies
    target = {t: pool[(3 * i + 1) % len(pool)] for i, t in enumerate(tests)}  # the answer, known in advance
    codes = {shape: np.random.default_rng(i).normal(size=16) for i, shape in enumerate(pool)}
    seen: dict[str, np.ndarray] = {}

    def embed(images: torch.Tensor) -> torch.Tensor:  # images -> code of a lookup keyed by the pixels
        return torch.from_numpy(np.stack([seen[img.numpy().tobytes()] for img in images])).float()

    from aonet.data.shapenet import _load_image
    from aonet.retrieval import _view_files

    for shape in pool:
        for v, f in enumerate(_view_files(data / shape[0] / shape[1])):
            seen[_load_image(f, 32).numpy().tobytes()] = codes[shape] + (
                0.0 if v else 5.0
            )  # view 0 off-target
    for test, train in target.items():
        seen[_load_image(_view_files(data / test[0] / test[1])[0], 32).numpy().tobytes()] = codes[train] * 2.0
    result = retrieve(ImageEmbedder(embed, 32, "lookup"), data, tmp_path, categories=[CHAIR, LAMP], limit=1)
    assert dict(result["pairs"]) == target
    for (synset, model), (train_synset, train_model) in target.items():
        assert (tmp_path / "meshes" / synset / f"{model}.off").read_bytes() == (
            data / train_synset / train_model / "model.off"
        ).read_bytes()


def test_oracle_is_an_upper_bound_and_equals_retrieval_on_its_own_shape(data, encoder_run, tmp_path):
    from aonet.evaluate import evaluate, read_rows

    picks = retrieve(model_embedder(encoder_run), data, tmp_path / "retrieval", categories=[CHAIR, LAMP])
    pairs = dict(picks["pairs"])
    for synset in (CHAIR, LAMP):  # a copy of a training shape: identical image, so retrieval finds its source
        copy = next(m for s, m in pairs if s == synset and m.startswith("copy_of_"))
        assert pairs[(synset, copy)] == (synset, copy[len("copy_of_") :])
    oracle = oracle_nn(data, tmp_path / "oracle", categories=[CHAIR, LAMP], include=pairs, shortlist=2)
    scores = {}
    for name in ("retrieval", "oracle"):
        summary = evaluate(
            tmp_path / name,
            data,
            "test",
            tmp_path / f"eval_{name}",
            n_samples=2000,
            bootstrap=0,
            progress=False,
        )
        assert summary["n_shapes"] == len(pairs) == 4
        scores[name] = {
            (r["synset"], r["model"]): r["iou"]
            for r in read_rows(tmp_path / f"eval_{name}" / "per_shape.csv")
        }
    own = {test: value for (test, _), value in zip(oracle["pairs"], oracle["iou"], strict=True)}
    assert own == scores["oracle"]  # the oracle's own IoU is exactly the one evaluation gives its mesh
    for shape, retrieved in pairs.items():
        assert scores["oracle"][shape] >= scores["retrieval"][shape]
        oracle_pick = dict(oracle["pairs"])[shape]
        if oracle_pick == retrieved:
            assert scores["oracle"][shape] == scores["retrieval"][shape]
    copies = [s for s in pairs if s[1].startswith("copy_of_")]
    for shape in copies:  # the oracle's shape is the copy's source: both baselines score it the same, near 1
        assert dict(oracle["pairs"])[shape] == pairs[shape]
        assert scores["oracle"][shape] == scores["retrieval"][shape] > 0.95


def test_oracle_shortlist_matches_brute_force_grid_iou():
    rng = np.random.default_rng(1)
    train, test = rng.random((23, 64)) < 0.4, rng.random((5, 64)) < 0.4
    shortlist = grid_shortlist(np.packbits(test, axis=1), np.packbits(train, axis=1), 4, chunk=5)
    inter = (test[:, None] & train[None]).sum(-1)
    union = (test[:, None] | train[None]).sum(-1)
    brute = np.argsort(-(inter / union), axis=1, kind="stable")[:, :4]
    assert shortlist.tolist() == brute.tolist()


def test_occupancy_mesh_recovers_the_shape():
    """ONet's release has no mesh: the mesh made from a shape's labelled points (100k, as in the release) agrees
    with the true shape on fresh points, against the winding-number labels of the mesh itself."""
    import trimesh

    from aonet.geometry import inside
    from aonet.metrics import iou

    ring = trimesh.creation.annulus(r_min=0.25, r_max=0.45, height=0.2)  # a hole and a thin wall
    rng = np.random.default_rng(0)
    points, fresh = rng.uniform(-0.55, 0.55, (100_000, 3)), rng.uniform(-0.55, 0.55, (50_000, 3))

    def ground_truth(p: np.ndarray) -> np.ndarray:  # the builder's labels (aonet.data.build.write_shape)
        return inside(ring.vertices, ring.faces, p, dtype="float64", fast=False)

    mesh = occupancy_mesh(points, ground_truth(points))
    assert mesh.is_watertight
    predicted = inside(np.asarray(mesh.vertices), np.asarray(mesh.faces), fresh)
    assert iou(predicted, ground_truth(fresh)) > 0.85  # 0.908 measured; cells of 1.1 / 32 on a wall of 0.2
    probes = np.array([[0.0, 0.0, 0.0], [0.35, 0.0, 0.0]])  # the hole, the wall
    assert inside(np.asarray(mesh.vertices), np.asarray(mesh.faces), probes).tolist() == [False, True]
    assert len(occupancy_mesh(points, np.zeros(len(points), dtype=bool)).faces) == 0


def test_model_embedder_of_an_xattn_run_is_the_global_code_only(tmp_path):
    """An xattn network's code is c followed by its image tokens; retrieval embeds with c alone (B, c_dim)."""
    from aonet.checkpoint import save_model
    from aonet.config import get_config
    from aonet.models import build_model

    torch.manual_seed(0)
    cfg = get_config("tiny+xattn")
    model = build_model(cfg.model).eval()
    save_model(model, tmp_path, config=cfg)
    images = torch.rand(2, 3, cfg.data.img_size, cfg.data.img_size)
    embedded = model_embedder(tmp_path, device="cpu").embed(images)
    with torch.no_grad():
        code = model.encode(images)
    assert code.shape[1] > cfg.model.c_dim  # the tokens follow c
    assert embedded.shape == (2, cfg.model.c_dim)
    torch.testing.assert_close(embedded, code[:, : cfg.model.c_dim])
