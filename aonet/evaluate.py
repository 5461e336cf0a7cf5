"""Score generated meshes against a dataset split and aggregate per category, in the layout of the paper tables.

`evaluate(meshes, data_root, split, out)` reads ``<meshes>/meshes/<synset>/<model>.off`` (ours or ONet's
`generate.py` output), scores each shape with `aonet.metrics.eval_mesh` against its ``points.npz`` and
``pointcloud.npz``, and writes ``per_shape.csv``, ``summary.json`` and ``table.md``. A missing or unreadable mesh
counts as an empty prediction (ONet's worst-case values) and is named in the summary. `summarize` and
`format_table` do the aggregation for any list of per-shape rows, so training and experiments can reuse them.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from aonet.errors import AonetError
from aonet.fileio import atomic_write_json, atomic_write_text
from aonet.metrics import FSCORE_THRESHOLD

METRICS = ("iou", "chamfer_l1", "chamfer_l1_x10", "normal_consistency", "fscore")
"""Metrics aggregated by `summarize` (all per shape; means over shapes)."""

ROW_FIELDS = (
    "synset", "category", "model", "empty", "missing", "unreadable", "iou", "chamfer_l1", "chamfer_l1_x10",
    "normal_consistency", "fscore", "precision", "recall", "accuracy", "completeness", "vertices", "faces",
    "seconds",
)  # fmt: skip

MESH_EXTENSIONS = (".off", ".ply", ".obj", ".stl", ".glb")


# --------------------------------------------------------------------------------------------- aggregation
def _bootstrap_means(values: np.ndarray, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(n_resamples,) means of `values` resampled with replacement (NaNs ignored)."""
    values = values[~np.isnan(values)]
    if len(values) == 0:
        return np.full(n_resamples, np.nan)
    index = rng.integers(len(values), size=(n_resamples, len(values)))
    return values[index].mean(axis=1)


def _estimate(point: float, resamples: np.ndarray | None, confidence: float) -> dict[str, Any]:
    out: dict[str, Any] = {"mean": point}
    if resamples is not None and not np.isnan(resamples).all():
        tail = 50.0 * (1.0 - confidence)
        lo, hi = np.nanpercentile(resamples, [tail, 100.0 - tail])
        out["ci"] = [float(lo), float(hi)]
    else:
        out["ci"] = None
    return out


def summarize(
    rows: list[dict[str, Any]],
    *,
    category_names: dict[str, str] | None = None,
    bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    fscore_threshold: float = FSCORE_THRESHOLD,
) -> dict[str, Any]:
    """Per-category, mean-of-categories and instance means of per-shape metrics, with bootstrap intervals.

    Args:
        rows: one dict per shape with "synset", "model", the `METRICS` keys and optionally "empty" / "missing".
            Empty predictions are included with their worst-case values (never dropped).
        category_names: synset -> short name for display (default: `aonet.data.categories.NAMES`).
        bootstrap: resamples for the percentile confidence intervals (0 = none). A category's interval
            resamples its shapes; the "mean" row resamples within every category (stratified) and averages the
            category means; the instance mean resamples all shapes.
        confidence: interval coverage (0.95 = 95%).
        seed: resampling seed (deterministic summaries).
        fscore_threshold: recorded in the summary (the rows were computed with it).

    Returns:
        {"categories": {synset: {"name", "n", "empty", "missing", metric: {"mean", "ci"}}},
         "mean": {metric: {"mean", "ci"}} (unweighted mean of category means, ONet's "mean" row),
         "instance_mean": {metric: {"mean", "ci"}}, "n_shapes", "n_categories", "n_empty", "n_missing",
         "empty": ["synset/model", ...], "missing": [...], "unreadable": [...], "units": {...}, "confidence",
         "bootstrap"}.
    """
    if category_names is None:
        from aonet.data.categories import NAMES

        category_names = dict(NAMES)
    rng = np.random.default_rng(seed)
    by_category: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        by_category.setdefault(str(row["synset"]), []).append(row)
    categories: dict[str, Any] = {}
    category_resamples: dict[str, dict[str, np.ndarray]] = {}
    for synset in sorted(by_category):
        group = by_category[synset]
        entry: dict[str, Any] = {
            "name": category_names.get(synset, synset),
            "n": len(group),
            "empty": sum(bool(r.get("empty")) for r in group),
            "missing": sum(bool(r.get("missing")) for r in group),
        }
        category_resamples[synset] = {}
        for metric in METRICS:
            values = np.array([float(r[metric]) for r in group], dtype=np.float64)
            resamples = _bootstrap_means(values, bootstrap, rng) if bootstrap else None
            category_resamples[synset][metric] = resamples
            point = float(np.nanmean(values)) if (~np.isnan(values)).any() else float("nan")
            entry[metric] = _estimate(point, resamples, confidence)
        categories[synset] = entry
    mean_row: dict[str, Any] = {}
    instance_row: dict[str, Any] = {}
    for metric in METRICS:
        points = [categories[s][metric]["mean"] for s in categories]
        stacked = np.stack([category_resamples[s][metric] for s in categories]) if bootstrap and categories else None
        mean_row[metric] = _estimate(
            float(np.nanmean(points)) if points else float("nan"),
            np.nanmean(stacked, axis=0) if stacked is not None else None,
            confidence,
        )
        values = np.array([float(r[metric]) for r in rows], dtype=np.float64)
        instance_row[metric] = _estimate(
            float(np.nanmean(values)) if len(values) and (~np.isnan(values)).any() else float("nan"),
            _bootstrap_means(values, bootstrap, rng) if bootstrap and len(values) else None,
            confidence,
        )
    return {
        "categories": categories,
        "mean": mean_row,
        "instance_mean": instance_row,
        "n_shapes": len(rows),
        "n_categories": len(categories),
        "n_empty": sum(bool(r.get("empty")) for r in rows),
        "n_missing": sum(bool(r.get("missing")) for r in rows),
        "empty": [f"{r['synset']}/{r['model']}" for r in rows if r.get("empty")],
        "missing": [f"{r['synset']}/{r['model']}" for r in rows if r.get("missing")],
        "unreadable": [f"{r['synset']}/{r['model']}" for r in rows if r.get("unreadable")],
        "confidence": confidence,
        "bootstrap": bootstrap,
        "units": {
            "iou": "volumetric IoU on the GT occupancy points",
            "chamfer_l1": "raw: mean nearest-neighbour Euclidean distance, normalised frame (longest bbox side 1)",
            "chamfer_l1_x10": "chamfer_l1 x 10: the unit of ONet's paper tables",
            "normal_consistency": "mean |cos| between nearest-neighbour normals",
            "fscore": f"F-score at d = {fscore_threshold:g} (1% of the unit cube side when 0.01)",
        },
    }


def _format_cell(estimate: dict[str, Any], digits: int) -> str:
    mean = estimate["mean"]
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    text = f"{mean:.{digits}f}"
    if estimate.get("ci"):
        lo, hi = estimate["ci"]
        text += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    return text


def format_table(summary: dict[str, Any], *, title: str | None = None) -> str:
    """Markdown table of a `summarize` result: one row per category, then "mean" and "instance mean".

    Columns: IoU, Chamfer-L1 x10 (ONet's table unit), Chamfer-L1 raw, NC, F@1%, shapes, empty; cells are
    "mean [low, high]" with the bootstrap interval.
    """
    header = ["category", "IoU ↑", "Chamfer-L1 ×10 ↓", "Chamfer-L1 raw ↓", "NC ↑", "F@1% ↑", "shapes", "empty"]
    digits = {"iou": 3, "chamfer_l1_x10": 3, "chamfer_l1": 4, "normal_consistency": 3, "fscore": 3}
    order = ("iou", "chamfer_l1_x10", "chamfer_l1", "normal_consistency", "fscore")
    lines = []
    if title:
        lines += [f"## {title}", ""]
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for entry in summary["categories"].values():
        cells = [_format_cell(entry[m], digits[m]) for m in order]
        lines.append(f"| {entry['name']} | " + " | ".join(cells) + f" | {entry['n']} | {entry['empty']} |")
    for label, key in (("**mean**", "mean"), ("instance mean", "instance_mean")):
        cells = [_format_cell(summary[key][m], digits[m]) for m in order]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {summary['n_shapes']} | {summary['n_empty']} |")
    confidence = int(round(100 * summary.get("confidence", 0.95)))
    cells = (f"mean [{confidence}% bootstrap interval, {summary['bootstrap']} resamples of shapes]"
             if summary.get("bootstrap") else "mean")  # fmt: skip
    lines += [
        "",
        f"Cells: {cells}. "
        "**mean** = unweighted mean of the category means (ONet's \"mean\" row; its interval resamples within "
        "each category); instance mean = mean over all shapes.",
        "Chamfer-L1 raw: mean nearest-neighbour Euclidean distance in the normalised frame (longest bounding-box "
        "side 1), ½(accuracy + completeness); ×10 is the unit of ONet's paper tables. "
        f"F@1%: {summary['units']['fscore']}.",
        f"Empty meshes (counted with IoU 0, Chamfer √3, NC −1, F 0): {summary['n_empty']}"
        + (f", of which missing files: {summary['n_missing']}" if summary.get("n_missing") else "")
        + (f", unreadable files: {len(summary['unreadable'])}" if summary.get("unreadable") else "")
        + ".",
    ]
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------------------- evaluation
def find_mesh(meshes_dir: str | os.PathLike, synset: str, model: str) -> Path | None:
    """The mesh file of one shape: <meshes_dir>/meshes/<synset>/<model>.<ext> or <meshes_dir>/<synset>/<model>.<ext>."""
    root = Path(meshes_dir)
    for base in (root / "meshes", root):
        for ext in MESH_EXTENSIONS:
            path = base / synset / f"{model}{ext}"
            if path.is_file():
                return path
    return None


def load_mesh(path: Path):
    """Read a predicted mesh without processing (no merging, no reorientation); None if it has no triangles.

    Raises whatever the reader raises for a corrupt file."""
    import trimesh

    from aonet.generate import read_off

    if path.suffix.lower() == ".off":
        mesh = read_off(path)
    else:
        mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return None
    return mesh


def evaluate(
    meshes_dir: str | os.PathLike,
    data_root: str | os.PathLike,
    split: str = "test",
    out_dir: str | os.PathLike = "evaluation",
    *,
    categories: list[str] | str | None = None,
    n_samples: int = 100_000,
    seed: int = 0,
    fscore_threshold: float = FSCORE_THRESHOLD,
    bootstrap: int = 1000,
    limit: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Score the meshes of a split and write per_shape.csv, summary.json and table.md into `out_dir`.

    Args:
        meshes_dir: folder holding ``meshes/<synset>/<model>.off`` (or the ``meshes`` folder itself); ONet's
            `generate.py` output works as is. Meshes must be in the data's normalised object frame.
        data_root: dataset in ONet's layout (``points.npz`` and ``pointcloud.npz`` per shape).
        split: which ``<split>.lst`` lists the shapes to score.
        out_dir: output folder (created).
        categories: names or synsets to restrict to (default: all categories of the dataset).
        n_samples: points sampled on each predicted mesh (ONet: 100,000); seed: sampling seed.
        fscore_threshold: F-score distance (default 0.01: 1% of the unit cube side).
        bootstrap: resamples for the confidence intervals.
        limit: only the first `limit` shapes of each category (match `generate(limit=...)`).
        progress: show a progress bar.

    Returns:
        the `summarize` dict, plus "meshes", "data", "split" and "seconds_per_shape".
    """
    from tqdm import tqdm

    from aonet.data import ShapeNetDataset, load_sample_dir
    from aonet.metrics import eval_mesh

    if not Path(meshes_dir).is_dir():
        raise FileNotFoundError(f"{meshes_dir}: no such meshes folder")
    dataset = ShapeNetDataset(data_root, split, categories, n_points=1, random_view=False)
    shapes = [dataset.models[i] for i in dataset.first_per_category(limit)]
    if not shapes:
        raise AonetError(f"{data_root}: split {split!r} has no shapes")
    rows: list[dict[str, Any]] = []
    bar = tqdm(shapes, desc="eval", unit="shape", disable=not progress, dynamic_ncols=True)
    for synset, model in bar:
        t0 = time.perf_counter()
        gt = load_sample_dir(Path(data_root) / synset / model)
        path = find_mesh(meshes_dir, synset, model)
        mesh, unreadable = None, False
        if path is not None:
            try:
                mesh = load_mesh(path)
            except Exception:  # noqa: BLE001 — a corrupt prediction is scored as empty and reported
                unreadable = True
        scores = eval_mesh(
            mesh, gt["pointcloud"], gt["normals"], gt["points"], gt["occupancies"],
            n_samples=n_samples, seed=seed, fscore_threshold=fscore_threshold,
        )  # fmt: skip
        rows.append({
            "synset": synset, "category": dataset.category_names.get(synset, synset), "model": model,
            "missing": path is None, "unreadable": unreadable, **scores,
            "vertices": 0 if mesh is None else len(mesh.vertices), "faces": 0 if mesh is None else len(mesh.faces),
            "seconds": time.perf_counter() - t0,
        })  # fmt: skip
        bar.set_postfix(iou=f"{np.mean([r['iou'] for r in rows]):.3f}")

    summary = summarize(rows, category_names=dataset.category_names, bootstrap=bootstrap, seed=seed,
                        fscore_threshold=fscore_threshold)
    summary.update({
        "meshes": str(meshes_dir), "data": str(data_root), "split": split, "n_samples": n_samples,
        "seconds_per_shape": float(np.mean([r["seconds"] for r in rows])),
    })  # fmt: skip
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_rows(rows, out / "per_shape.csv")
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "table.md", format_table(summary, title=f"{Path(meshes_dir).name} on {split}"))
    return summary


def write_rows(rows: list[dict[str, Any]], path: str | os.PathLike) -> None:
    """Per-shape rows -> CSV with `ROW_FIELDS` columns (floats with 6 significant digits)."""
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=ROW_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def read_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """per_shape.csv -> rows for `summarize` (metrics as floats, flags as bools)."""
    rows = []
    with Path(path).open(newline="") as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = dict(raw)
            for key in ("iou", "chamfer_l1", "chamfer_l1_x10", "normal_consistency", "fscore", "precision",
                        "recall", "accuracy", "completeness", "seconds"):  # fmt: skip
                if key in row:
                    row[key] = float(row[key])
            for key in ("empty", "missing", "unreadable"):
                if key in row:
                    row[key] = row[key] == "True"
            rows.append(row)
    return rows
