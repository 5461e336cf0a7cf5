"""Retrieval baselines (Tatarchenko et al., CVPR 2019): the nearest training shape by image, and the oracle.

`retrieve` embeds images with a fixed encoder and, for every test image, writes the mesh of the training shape
whose image embedding is nearest (cosine) as that test shape's prediction; `oracle_nn` writes, for every test
shape, the training shape with the best IoU against its ground truth (an upper bound for any retrieval). Both
write ``out/meshes/<synset>/<model>.off`` (`aonet.generate`'s layout), so `aonet.evaluate.evaluate` scores them
like any prediction.

Which mesh stands for a training shape: the ``model.off`` that `aonet build-data` writes into every shape folder
(the normalised GT mesh the occupancy and surface points were computed from). ONet's released data holds no mesh;
there a shape's mesh is reconstructed from its own labelled occupancy points (`occupancy_mesh`: nearest-neighbour
labels on a grid, marching cubes), which is what its points.npz says about it at that resolution. Points cannot
be compared across shapes directly (each shape has its own random points), so a retrieved shape is always scored
through a mesh, on the test shape's points, exactly as a network's prediction is. Meshes stay in the normalised
object frame (ONet's object-centred protocol): a retrieved mesh is placed as stored.
"""

from __future__ import annotations

import csv
import functools
import io
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh

from aonet import threads
from aonet.errors import AonetError
from aonet.fileio import atomic_write_bytes, atomic_write_json

log = logging.getLogger(__name__)

__all__ = [
    "ImageEmbedder",
    "embed_shapes",
    "embedder_from_spec",
    "list_shapes",
    "model_embedder",
    "nearest_embeddings",
    "occupancy_grid",
    "occupancy_mesh",
    "oracle_nn",
    "retrieve",
    "router_embedder",
    "shape_mesh_bytes",
]

Shape = tuple[str, str]
"""(synset, model id) of one shape folder."""
GT_MESH = "model.off"
"""The normalised GT mesh `aonet.data.build.write_shape` writes into each shape folder."""
PADDING = 0.1
"""ONet's occupancy box is [-(1 + PADDING) / 2, (1 + PADDING) / 2]^3."""


# --------------------------------------------------------------------------------------------- embeddings
@dataclass(frozen=True)
class ImageEmbedder:
    """A fixed image encoder: `embed(images (B, 3, S, S) float in [0, 1]) -> (B, D)`, at input size `img_size`."""

    embed: Callable[[torch.Tensor], torch.Tensor]
    img_size: int
    name: str


def model_embedder(run_dir: str | os.PathLike, device: str | torch.device | None = None) -> ImageEmbedder:
    """The encoder of a trained reconstruction run: the global code c of `model.encode(images)` (B, c_dim).

    c is what conditions the decoder, so images whose codes are close give similar occupancy fields: the
    embedding the network itself uses for shape (Tatarchenko et al. retrieve with a network's own features too).
    An `xattn` network's code also carries its image tokens after c (`XAttnDecoder.split_code`); only c is used.
    """
    from aonet.checkpoint import load_model, read_config
    from aonet.device import select_device

    dev = select_device(device)
    model = load_model(run_dir, device=dev)
    cfg = read_config(run_dir)
    size, c_dim = cfg.data.img_size, cfg.model.c_dim

    def embed(images: torch.Tensor) -> torch.Tensor:
        return model.encode(images.to(dev))[:, :c_dim].float().cpu()

    return ImageEmbedder(embed, size, f"encoder of {run_dir}")


def router_embedder(router_dir: str | os.PathLike, device: str | torch.device | None = None) -> ImageEmbedder:
    """A category router's backbone (`aonet.router`): the average-pooled layer-4 features before its linear
    classifier, (B, 8 * width). Trained from scratch by `train-router`, it is an ImageNet-free classifier embedding
    that never saw a 3-D target."""
    from aonet.device import select_device
    from aonet.router import load_router

    dev = select_device(device)
    router = load_router(router_dir, device=dev)
    net = router.net

    def embed(images: torch.Tensor) -> torch.Tensor:
        maps = net.feature_maps(images.to(dev))[4]
        return torch.flatten(net.features.avgpool(maps), 1).float().cpu()

    return ImageEmbedder(embed, router.img_size, f"router features of {router_dir}")


EMBEDDER_KINDS = {"model": "model.safetensors", "router": "router.json"}
"""`embedder_from_spec` kinds and the file that marks a folder of that kind."""


def embedder_from_spec(spec: str, device: str | torch.device | None = None) -> ImageEmbedder:
    """The embedder a "KIND:FOLDER" string names: "model:RUN" (`model_embedder` of a trained run) or
    "router:ROUTER" (`router_embedder` of a `train-router` folder).

    Raises:
        AonetError: an unknown kind, a missing folder, or a folder that is not a run / router of that kind.
    """
    kind, sep, folder = spec.partition(":")
    if not sep or kind not in EMBEDDER_KINDS or not folder:
        raise AonetError(f"--embedder {spec!r}: expected model:RUN (a trained run) or router:ROUTER")
    path = Path(folder)
    if not path.is_dir():
        raise AonetError(f"--embedder {spec!r}: {path}: no such folder")
    if not (path / EMBEDDER_KINDS[kind]).is_file():
        made_by = "`aonet train`" if kind == "model" else "`aonet train-router`"
        raise AonetError(
            f"--embedder {spec!r}: {path} is not a {kind} folder (no {EMBEDDER_KINDS[kind]}; made by {made_by})"
        )
    return model_embedder(path, device) if kind == "model" else router_embedder(path, device)


def list_shapes(
    data_root: str | os.PathLike,
    split: str,
    categories: Sequence[str] | str | None = None,
    limit: int | None = None,
) -> list[Shape]:
    """The (synset, model) of a split in dataset order (the first `limit` per category if given)."""
    from aonet.data import ShapeNetDataset

    dataset = ShapeNetDataset(data_root, split, categories, n_points=1, random_view=False)
    shapes = [dataset.models[i] for i in dataset.first_per_category(limit)]
    if not shapes:
        raise AonetError(f"{data_root}: split {split!r} has no shapes")
    return shapes


def _view_files(model_dir: Path) -> list[Path]:
    from aonet.data.render import IMAGE_DIR

    folder = model_dir / IMAGE_DIR
    files = (
        sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        if folder.is_dir()
        else []
    )
    if not files:
        raise FileNotFoundError(f"{folder}: no images")
    return files


@torch.inference_mode()
def embed_shapes(
    embedder: ImageEmbedder,
    data_root: str | os.PathLike,
    shapes: Sequence[Shape],
    *,
    views: Literal["all"] | int = "all",
    batch_size: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """L2-normalised embeddings of the images of `shapes`.

    Args:
        embedder: the fixed encoder; images are loaded as the dataset loads them (white background, bilinear
            resize to `embedder.img_size`).
        shapes: (synset, model) folders under `data_root`.
        views: "all" (every view of each shape) or one view index (sorted file order: 0 = "000.jpg").
        batch_size: images per forward pass.

    Returns:
        embeddings (N, D) float32 with unit rows, owner (N,) int64: the index into `shapes` of each row.
    """
    from aonet.data.shapenet import _load_image

    files: list[Path] = []
    owner: list[int] = []
    for i, (synset, model) in enumerate(shapes):
        found = _view_files(Path(data_root) / synset / model)
        if views == "all":
            picked = found
        elif 0 <= int(views) < len(found):
            picked = [found[int(views)]]
        else:
            raise AonetError(f"{Path(data_root) / synset / model}: no view {views} ({len(found)} views)")
        files += picked
        owner += [i] * len(picked)
    chunks = []
    for start in range(0, len(files), batch_size):
        threads.adapt()  # per batch (aonet.threads)
        images = torch.stack([_load_image(f, embedder.img_size) for f in files[start : start + batch_size]])
        chunks.append(embedder.embed(images).float())
    embeddings = torch.nn.functional.normalize(torch.cat(chunks), dim=1).numpy()
    return np.ascontiguousarray(embeddings, dtype=np.float32), np.asarray(owner, dtype=np.int64)


def nearest_embeddings(
    queries: np.ndarray, keys: np.ndarray, *, chunk: int = 8192
) -> tuple[np.ndarray, np.ndarray]:
    """Cosine nearest neighbour of every query among the keys, in chunks of keys (memory Q x chunk).

    Args:
        queries: (Q, D); keys: (K, D) float; rows are L2-normalised here (zero rows stay zero).
        chunk: keys per similarity block.

    Returns:
        index (Q,) int64 of the nearest key (the first one on ties), similarity (Q,) float32 in [-1, 1].
    """

    def unit(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    q, k = unit(queries), unit(keys)
    if len(k) == 0:
        raise AonetError("nearest_embeddings: no keys to search")
    best = np.full(len(q), -np.inf, dtype=np.float32)
    index = np.zeros(len(q), dtype=np.int64)
    for start in range(0, len(k), chunk):
        sim = q @ k[start : start + chunk].T  # (Q, chunk)
        j = sim.argmax(axis=1)
        s = sim[np.arange(len(q)), j]
        better = s > best  # strict: an earlier chunk keeps its ties
        best[better], index[better] = s[better], start + j[better]
    return index, best


# --------------------------------------------------------------------------------------------- shape meshes
def _cell_centres(resolution: int) -> np.ndarray:
    """(R^3, 3) centres of a resolution^3 grid over ONet's box, x-major (index i, j, k -> row (i*R + j)*R + k)."""
    half = (1.0 + PADDING) / 2.0
    axis = -half + (np.arange(resolution) + 0.5) * (2 * half / resolution)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)


def occupancy_grid(points: np.ndarray, occupancies: np.ndarray, resolution: int = 32) -> np.ndarray:
    """A shape's occupancy on a resolution^3 grid over ONet's box, each cell labelled like its nearest point.

    Args:
        points: (N, 3) occupancy points (normalised frame); occupancies: (N,) bool labels.

    Returns:
        (R, R, R) bool, axis 0 = x.
    """
    from pykdtree.kdtree import KDTree

    tree = KDTree(np.ascontiguousarray(points, dtype=np.float32))
    _, nearest = tree.query(_cell_centres(resolution), k=1)
    return np.asarray(occupancies, dtype=bool)[nearest].reshape((resolution,) * 3)


def occupancy_mesh(points: np.ndarray, occupancies: np.ndarray, resolution: int = 32) -> trimesh.Trimesh:
    """A closed mesh of a shape from its labelled occupancy points alone (marching cubes on `occupancy_grid`).

    Returns:
        trimesh.Trimesh in the normalised frame, outward-oriented; no faces when no point is inside.
    """
    from skimage.measure import marching_cubes

    grid = occupancy_grid(points, occupancies, resolution)
    if not grid.any():
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    padded = np.pad(grid.astype(np.float32), 1)  # closed surface at the box
    vertices, faces, _, _ = marching_cubes(padded, 0.5, gradient_direction="ascent")
    half = (1.0 + PADDING) / 2.0
    vertices = -half + (vertices - 0.5) * (2 * half / resolution)  # padded index 1 = the first cell centre
    return trimesh.Trimesh(vertices, faces, process=False)


def shape_mesh_bytes(model_dir: str | os.PathLike, resolution: int = 32) -> bytes:
    """The OFF bytes that stand for a training shape: its ``model.off`` as stored, else `occupancy_mesh` of its
    points.npz (ONet's release has no mesh)."""
    model_dir = Path(model_dir)
    if (model_dir / GT_MESH).is_file():
        return (model_dir / GT_MESH).read_bytes()
    from aonet.data import load_sample_dir

    sample = load_sample_dir(model_dir)
    mesh = occupancy_mesh(sample["points"], sample["occupancies"], resolution)
    return trimesh.exchange.off.export_off(mesh, digits=7).encode()


def _write_predictions(
    out: Path, pairs: Sequence[tuple[Shape, Shape]], data_root: Path, resolution: int
) -> None:
    """out/meshes/<test synset>/<test model>.off = the mesh bytes of each pair's training shape."""
    for (synset, model), (train_synset, train_model) in pairs:
        target = out / "meshes" / synset / f"{model}.off"
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, shape_mesh_bytes(data_root / train_synset / train_model, resolution))


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_bytes(path, text.getvalue().encode())


# --------------------------------------------------------------------------------------------- retrieval
def retrieve(
    embedder: ImageEmbedder,
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    split: str = "test",
    train_split: str = "train",
    categories: Sequence[str] | str | None = None,
    train_categories: Sequence[str] | str | None = None,
    views: Literal["all"] | int = "all",
    limit: int | None = None,
    resolution: int = 32,
    batch_size: int = 64,
    train_root: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Retrieval baseline: each test image's prediction is the mesh of the training shape of its nearest image.

    Test images are view 000, as in ONet's test protocol (`aonet.generate`). Training images are all views by
    default: the training views are random cameras per shape, so the test viewpoint is best met by some view
    of a similar shape, and each training shape was seen by the encoder from all of them; a shape's similarity
    is that of its nearest view. `views=0` keeps one view per shape (memory: training shapes x views x D x 4
    bytes for the embeddings).

    Args:
        embedder: fixed encoder (`model_embedder`, `router_embedder`).
        data_root: dataset in ONet's layout. out_dir: output folder (created).
        split / categories / limit: the test shapes (as `aonet.generate`). train_split / train_categories:
            the pool searched (default: the test categories; all-class retrieval crosses categories).
        resolution: grid of `occupancy_mesh` for shapes without model.off.
        train_root: dataset holding the training pool (default: `data_root`).

    Returns:
        {"pairs": [(test (synset, model), retrieved (synset, model))], "similarity": [...], "embedder", ...};
        also written to out/retrieval.json, with one row per test shape in out/retrieval.csv.
    """
    out, root = Path(out_dir), Path(data_root)
    pool_root = root if train_root is None else Path(train_root)
    tests = list_shapes(root, split, categories, limit)
    pool = list_shapes(pool_root, train_split, categories if train_categories is None else train_categories)
    keys, owner = embed_shapes(embedder, pool_root, pool, views=views, batch_size=batch_size)
    queries, _ = embed_shapes(embedder, root, tests, views=0, batch_size=batch_size)
    index, similarity = nearest_embeddings(queries, keys)
    pairs = [(t, pool[owner[i]]) for t, i in zip(tests, index, strict=True)]
    out.mkdir(parents=True, exist_ok=True)
    _write_predictions(out, pairs, pool_root, resolution)
    _write_csv(
        out / "retrieval.csv",
        ("synset", "model", "train_synset", "train_model", "train_view_row", "cosine"),
        [(*t, *r, int(i), float(s)) for (t, r), i, s in zip(pairs, index, similarity, strict=True)],
    )
    result = {"embedder": embedder.name, "data": str(root), "train_data": str(pool_root), "split": split,
              "train_split": train_split,
              "views": views, "n_test": len(tests), "n_train_shapes": len(pool), "n_train_images": len(keys),
              "pairs": pairs, "similarity": [float(s) for s in similarity]}  # fmt: skip
    atomic_write_json(out / "retrieval.json", result)
    return result


# --------------------------------------------------------------------------------------------- oracle
def _grids(root: Path, shapes: Sequence[Shape], resolution: int) -> np.ndarray:
    """(len(shapes), resolution^3 / 8) uint8: each shape's `occupancy_grid`, bit-packed."""
    from aonet.data import load_sample_dir

    packed = []
    for synset, model in shapes:
        sample = load_sample_dir(root / synset / model)
        packed.append(
            np.packbits(occupancy_grid(sample["points"], sample["occupancies"], resolution).ravel())
        )
    return np.stack(packed)


def grid_shortlist(
    test_grids: np.ndarray, train_grids: np.ndarray, k: int, *, chunk: int = 512
) -> np.ndarray:
    """The `k` training shapes of highest grid IoU for each test shape, in chunks of training shapes.

    Args:
        test_grids: (Q, M/8) and train_grids: (N, M/8) bit-packed occupancy grids (`np.packbits`).
        k: shortlist size (capped at N). chunk: training shapes unpacked at once (memory chunk x M x 4 bytes).

    Returns:
        (Q, min(k, N)) int64 indices into the training shapes, best first.
    """
    tests = np.unpackbits(test_grids, axis=1).astype(np.float32)  # (Q, M)
    test_count = tests.sum(axis=1, keepdims=True)
    k = min(k, len(train_grids))
    best_iou = np.full((len(tests), 0), -1.0, dtype=np.float32)
    best_index = np.zeros((len(tests), 0), dtype=np.int64)
    for start in range(0, len(train_grids), chunk):
        train = np.unpackbits(train_grids[start : start + chunk], axis=1).astype(np.float32)  # (C, M)
        inter = tests @ train.T  # (Q, C)
        union = test_count + train.sum(axis=1)[None, :] - inter
        grid_iou = np.where(union > 0, inter / np.maximum(union, 1.0), 0.0).astype(np.float32)
        iou_all = np.concatenate([best_iou, grid_iou], axis=1)
        index_all = np.concatenate(
            [best_index, start + np.broadcast_to(np.arange(len(train)), grid_iou.shape)], axis=1
        )
        keep = np.argsort(-iou_all, axis=1, kind="stable")[:, :k]
        best_iou = np.take_along_axis(iou_all, keep, axis=1)
        best_index = np.take_along_axis(index_all, keep, axis=1)
    return best_index


def _exact_iou(mesh: trimesh.Trimesh, points: np.ndarray, occupancies: np.ndarray) -> float:
    """The IoU `aonet.metrics.eval_mesh` gives `mesh` against one GT shape (same inside test, same points)."""
    from aonet.geometry import inside
    from aonet.metrics import EMPTY_VALUES, iou, is_empty

    if is_empty(mesh):
        return float(EMPTY_VALUES["iou"])
    return iou(inside(np.asarray(mesh.vertices), np.asarray(mesh.faces), points), occupancies)


def oracle_nn(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    split: str = "test",
    train_split: str = "train",
    categories: Sequence[str] | str | None = None,
    train_categories: Sequence[str] | str | None = None,
    limit: int | None = None,
    include: dict[Shape, Shape] | None = None,
    shortlist: int = 8,
    grid: int = 32,
    resolution: int = 32,
    cache: int = 256,
    train_root: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Oracle nearest neighbour: for each test shape, the training shape with the best IoU against its GT.

    IoU is computed exactly as `aonet.evaluate` computes it for a prediction: the candidate's mesh (the bytes
    `shape_mesh_bytes` gives, which are also what is written) through `aonet.geometry.inside` on the test
    shape's own occupancy points. Scoring every (test, train) pair that way costs one inside test per pair, so
    the candidates are the `shortlist` training shapes of highest IoU on a common `grid`^3 (each shape's points
    labelled onto it, `occupancy_grid`; one matrix product per chunk), plus `include[test]` (pass the retrieval's
    picks: the oracle's IoU is then >= the retrieval's on every shape by construction). With shortlist >= the
    number of training shapes it is the exact oracle.

    Args:
        data_root / out_dir / split / train_split / categories / train_categories / limit / resolution: as
            `retrieve`. include: {test shape: training shape} always scored. cache: parsed candidate meshes kept.
        train_root: dataset holding the training pool (default: `data_root`).

    Returns:
        {"pairs": [(test, best training shape)], "iou": [...], ...}; also out/oracle.json and out/oracle.csv
        (per test shape: the best candidate, its IoU, its rank in the grid shortlist (-1: from `include` only)).
    """
    from aonet.data import load_sample_dir
    from aonet.meshio import load_mesh

    out, root = Path(out_dir), Path(data_root)
    pool_root = root if train_root is None else Path(train_root)
    tests = list_shapes(root, split, categories, limit)
    pool = list_shapes(pool_root, train_split, categories if train_categories is None else train_categories)
    position = {shape: j for j, shape in enumerate(pool)}
    outside = [f"{t[0]}/{t[1]} -> {r[0]}/{r[1]}" for t, r in (include or {}).items() if r not in position]
    if outside:
        raise AonetError(
            f"oracle_nn: include names training shapes outside the {train_split!r} pool ({outside[0]})"
        )
    candidates = grid_shortlist(_grids(root, tests, grid), _grids(pool_root, pool, grid), shortlist)

    @functools.lru_cache(maxsize=cache)
    def mesh_of(j: int) -> trimesh.Trimesh:
        synset, model = pool[j]
        return load_mesh(Path(f"{model}.off"), shape_mesh_bytes(pool_root / synset / model, resolution))

    rows, pairs, ious = [], [], []
    for t, shape in enumerate(tests):
        sample = load_sample_dir(root / shape[0] / shape[1])
        listed = [int(j) for j in candidates[t]]
        extra = [position[include[shape]]] if include and shape in include else []
        scored = [
            (j, _exact_iou(mesh_of(j), sample["points"], sample["occupancies"]))
            for j in dict.fromkeys(listed + extra)
        ]
        best, best_iou = max(scored, key=lambda s: -1.0 if np.isnan(s[1]) else s[1])
        pairs.append((shape, pool[best]))
        ious.append(best_iou)
        rows.append((*shape, *pool[best], best_iou, listed.index(best) if best in listed else -1))
    out.mkdir(parents=True, exist_ok=True)
    _write_predictions(out, pairs, pool_root, resolution)
    _write_csv(
        out / "oracle.csv", ("synset", "model", "train_synset", "train_model", "iou", "shortlist_rank"), rows
    )
    result = {"data": str(root), "train_data": str(pool_root), "split": split, "train_split": train_split,
              "shortlist": shortlist, "grid": grid,
              "n_test": len(tests), "n_train_shapes": len(pool), "pairs": pairs, "iou": ious}  # fmt: skip
    atomic_write_json(out / "oracle.json", result)
    return result
