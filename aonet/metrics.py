"""Reconstruction metrics with ONet's definitions (`MeshEvaluator`), as pure numpy functions.

Frame: the normalised object frame, in which the shape's bounding box has its longest side 1 (the unit cube)
and ONet's sampling box is [-0.55, 0.55]^3 (side 1.1, with padding). Distances are Euclidean (not squared).
  accuracy     = mean over predicted surface points of the distance to the nearest GT point
  completeness = mean over GT surface points of the distance to the nearest predicted point
  Chamfer-L1   = (accuracy + completeness) / 2, reported raw and x10 (the unit of ONet's paper tables)
  normal consistency = mean of |n_gt . n_pred| over both directions' nearest neighbours (unit normals)
  IoU          = |inside_pred & occ_gt| / |inside_pred | occ_gt| on the GT occupancy points, inside_pred by
                 `aonet.geometry.inside` (the inside test that labelled the ground truth)
  F-score      = harmonic mean of precision (pred points within d of GT) and recall (GT within d of pred),
                 with d = 0.01 = 1% of the side of the unit cube the shape is normalised into (Tatarchenko
                 et al. 2019). This is NOT 1% of ONet's padded 1.1 box (that would be d = 0.011).
An empty prediction scores ONet's values (accuracy = completeness = Chamfer = sqrt(3), NC = -1, IoU = 0) plus
F = 0, and is flagged `empty` so it can be counted (ONet silently dropped such meshes from its Chamfer mean).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import trimesh

from aonet.geometry import inside, kdtree, nearest_neighbours, sample_surface, spatial_order

FSCORE_THRESHOLD = 0.01
"""F-score distance: 1% of the side of the unit cube (the shape's longest bounding-box side is 1)."""

EMPTY_VALUES: dict[str, float] = {
    "iou": 0.0,
    "chamfer_l1": math.sqrt(3.0),
    "chamfer_l1_x10": 10.0 * math.sqrt(3.0),
    "normal_consistency": -1.0,
    "fscore": 0.0,
    "precision": 0.0,
    "recall": 0.0,
    "accuracy": math.sqrt(3.0),
    "completeness": math.sqrt(3.0),
}
"""Metric values of an empty prediction (ONet's `EMPTY_PCL_DICT`; F-score, precision, recall 0)."""

MAX_ABS_COORDINATE = 1e4
"""Largest |coordinate| a predicted or GT point may have. The metrics run in float32 (KD-tree, surface samples,
winding numbers), whose spacing at 1e4 is ~1e-3, a tenth of the F-score distance; beyond ~1e19 squared distances
overflow and the KD-tree returns no neighbour at all. Shapes are normalised to a unit bounding box (ONet's box is
[-0.55, 0.55]^3) and marching cubes cannot leave it, so a coordinate of 10,000 object sizes is a broken file or a
mesh in another frame, never a prediction to score."""


def coordinate_problem(points: np.ndarray) -> str | None:
    """What is wrong with an (N, 3) array of coordinates ("N non-finite values", "|coordinate| up to X"), or None."""
    points = np.asarray(points)
    if points.size == 0:
        return None
    finite = np.isfinite(points)
    if not finite.all():
        return f"{int((~finite).sum())} non-finite values (NaN or inf)"
    largest = float(np.abs(points).max())
    if largest > MAX_ABS_COORDINATE:
        return f"|coordinate| up to {largest:.3g}, more than {MAX_ABS_COORDINATE:g}"
    return None


def iou(occupancy_pred: np.ndarray, occupancy_gt: np.ndarray) -> float:
    """Intersection over union of two occupancy vectors (N,) (bool, or probabilities thresholded at 0.5).

    Returns NaN when both are empty (undefined)."""
    a = np.asarray(occupancy_pred) >= 0.5
    b = np.asarray(occupancy_gt) >= 0.5
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else float("nan")


# ---------------------------------------------------------------------------------------------- point clouds
def _unit(vectors: np.ndarray) -> np.ndarray:
    vectors = np.asarray(vectors, dtype=np.float32)
    return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)


def fscore(
    accuracy_distances: np.ndarray, completeness_distances: np.ndarray, threshold: float = FSCORE_THRESHOLD
) -> tuple[float, float, float]:
    """F-score at distance `threshold` from per-point nearest-neighbour distances.

    Args:
        accuracy_distances: (N,) predicted -> GT distances; completeness_distances: (M,) GT -> predicted.
        threshold: distance in the normalised frame (default 0.01, 1% of the unit cube side).

    Returns:
        (fscore, precision, recall), each in [0, 1].

    Raises:
        ValueError: threshold not a positive finite number.
    """
    if not (math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"F-score threshold must be a positive distance, got {threshold}")
    precision = float(np.mean(np.asarray(accuracy_distances) < threshold))
    recall = float(np.mean(np.asarray(completeness_distances) < threshold))
    f = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return f, precision, recall


def eval_pointcloud(
    points_pred: np.ndarray,
    normals_pred: np.ndarray | None,
    points_gt: np.ndarray,
    normals_gt: np.ndarray | None,
    *,
    fscore_threshold: float = FSCORE_THRESHOLD,
) -> dict[str, float]:
    """Surface metrics between two oriented point clouds (predicted (N, 3), GT (M, 3); normals optional).

    Returns:
        dict with accuracy, completeness, chamfer_l1, chamfer_l1_x10, normal_consistency (NaN without normals),
        fscore, precision, recall. An empty prediction gives `EMPTY_VALUES` (without iou).
    """
    if len(points_pred) == 0:
        return {k: v for k, v in EMPTY_VALUES.items() if k != "iou"}
    # Both clouds in Morton order (with their normals): each serves as the other's queries, in cache-friendly
    # order, and every metric below is a mean, so nothing needs to be put back in the input order.
    clouds = []
    for points, normals in ((points_pred, normals_pred), (points_gt, normals_gt)):
        points = np.ascontiguousarray(points, dtype=np.float32)
        order = spatial_order(points)
        clouds.append((points[order], None if normals is None else _unit(normals)[order]))
    (pred, n_pred), (gt, n_gt) = clouds
    with ThreadPoolExecutor(1) as pool:  # pykdtree builds single-threaded without the GIL: build both at once
        gt_tree = pool.submit(kdtree, gt)
        pred_tree = kdtree(pred)
        accuracy_d, accuracy_i = gt_tree.result().query(pred, k=1)
    completeness_d, completeness_i = pred_tree.query(gt, k=1)
    accuracy = float(accuracy_d.mean(dtype=np.float64))
    completeness = float(completeness_d.mean(dtype=np.float64))
    chamfer = 0.5 * (accuracy + completeness)
    if n_pred is not None and n_gt is not None:
        nc_accuracy = np.abs(np.einsum("ij,ij->i", n_pred, n_gt[accuracy_i])).mean(dtype=np.float64)
        nc_completeness = np.abs(np.einsum("ij,ij->i", n_gt, n_pred[completeness_i])).mean(dtype=np.float64)
        normal_consistency = float(0.5 * (nc_accuracy + nc_completeness))
    else:
        normal_consistency = float("nan")
    f, precision, recall = fscore(accuracy_d, completeness_d, fscore_threshold)
    return {
        "accuracy": accuracy,
        "completeness": completeness,
        "chamfer_l1": chamfer,
        "chamfer_l1_x10": 10.0 * chamfer,
        "normal_consistency": normal_consistency,
        "fscore": f,
        "precision": precision,
        "recall": recall,
    }


def chamfer_l1(points_a: np.ndarray, points_b: np.ndarray) -> float:
    """Chamfer-L1 (ONet): mean of the two directions' mean nearest-neighbour Euclidean distances."""
    return 0.5 * (
        float(nearest_neighbours(points_a, points_b)[0].mean())
        + float(nearest_neighbours(points_b, points_a)[0].mean())
    )


def is_empty(mesh: trimesh.Trimesh | None) -> bool:
    """True for a missing mesh, one without vertices or faces, or one whose faces have no area."""
    if mesh is None or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        return True
    return not float(np.asarray(mesh.area_faces).sum()) > 0


def eval_mesh(
    mesh: trimesh.Trimesh | None,
    pointcloud: np.ndarray,
    normals: np.ndarray | None,
    points: np.ndarray,
    occupancies: np.ndarray,
    *,
    n_samples: int = 100_000,
    seed: int = 0,
    fscore_threshold: float = FSCORE_THRESHOLD,
    check_inputs: bool = True,
) -> dict[str, Any]:
    """All metrics of one predicted mesh against one GT shape (ONet's `MeshEvaluator.eval_mesh`).

    Args:
        mesh: prediction in the normalised object frame (None or empty = empty prediction).
        pointcloud: (M, 3) GT surface points (ONet: the 100k of pointcloud.npz); normals: (M, 3) or None.
        points: (N, 3) GT occupancy query points (ONet: the 100k of points.npz, in [-0.55, 0.55]^3).
        occupancies: (N,) GT occupancy (bool, or float thresholded at 0.5), unpacked.
        n_samples: surface samples drawn on the prediction (ONet: 100,000); seed: their seed.
        fscore_threshold: F-score distance (default 0.01 = 1% of the unit cube side).
        check_inputs: check the coordinates (False when the caller has, as `aonet.evaluate` does: ~1 ms).

    Returns:
        dict: iou, chamfer_l1, chamfer_l1_x10, normal_consistency, fscore, precision, recall, accuracy,
        completeness (floats) and empty (bool).

    Raises:
        ValueError: n_samples < 1, fscore_threshold <= 0, or non-finite / larger than `MAX_ABS_COORDINATE`
            coordinates in the mesh or the GT (which would give meaningless numbers or none at all).
    """
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValueError(f"n_samples must be a positive integer, got {n_samples}")
    if not (math.isfinite(fscore_threshold) and fscore_threshold > 0):
        raise ValueError(f"fscore_threshold must be a positive distance, got {fscore_threshold}")
    for name, array in (("pointcloud", pointcloud), ("normals", normals), ("points", points),
                        ("mesh vertices", None if mesh is None else mesh.vertices)):  # fmt: skip
        problem = None if array is None or not check_inputs else coordinate_problem(array)
        if problem:
            raise ValueError(f"{name}: {problem}")
    if is_empty(mesh):
        return {**EMPTY_VALUES, "empty": True}
    with ThreadPoolExecutor(1) as pool:  # the inside test overlaps the single-threaded parts of the rest
        inside_gt_points = pool.submit(inside, np.asarray(mesh.vertices), np.asarray(mesh.faces), points)
        samples, sample_normals = sample_surface(mesh, n_samples, seed=seed, shuffle=False)
        out: dict[str, Any] = eval_pointcloud(
            samples, sample_normals, pointcloud, normals, fscore_threshold=fscore_threshold
        )
        out["iou"] = iou(inside_gt_points.result(), occupancies)
    out["empty"] = False
    return out
