"""Reconstruction metrics with ONet's definitions (`MeshEvaluator`), as pure numpy functions.

Frame: the normalised object frame, in which the shape's bounding box has its longest side 1 (the unit cube)
and ONet's sampling box is [-0.55, 0.55]^3 (side 1.1, with padding). Distances are Euclidean (not squared).
  accuracy     = mean over predicted surface points of the distance to the nearest GT point
  completeness = mean over GT surface points of the distance to the nearest predicted point
  Chamfer-L1   = (accuracy + completeness) / 2, reported raw and x10 (the unit of ONet's paper tables)
  normal consistency = mean of |n_gt . n_pred| over both directions' nearest neighbours (unit normals)
  IoU          = |inside_pred & occ_gt| / |inside_pred | occ_gt| on the GT occupancy points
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


# ------------------------------------------------------------------------------------------------ inside test
def _is_closed_cycle(faces: np.ndarray) -> bool:
    """True when every directed edge (a, b) is matched by a (b, a): the winding number is then an integer,
    constant on every connected region that the surface does not cross (closed, consistently oriented mesh,
    self-intersections allowed)."""
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    n = int(faces.max()) + 1
    forward = np.sort(edges[:, 0] * n + edges[:, 1])
    backward = np.sort(edges[:, 1] * n + edges[:, 0])
    return bool(np.array_equal(forward, backward))


def _surface_free_labels(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, cell: float, grid: int, max_marks: int
) -> np.ndarray | None:
    """Label the cells of a grid^3 grid that no triangle's bounding box touches (0 = touched, 1.. = region)."""
    from scipy import ndimage

    corners = vertices[faces]  # (F, 3, 3)
    slack = 1e-6 * grid
    lo = np.floor((corners.min(axis=1) - origin) / cell - slack).astype(np.int64).clip(0, grid - 1)
    hi = np.floor((corners.max(axis=1) - origin) / cell + slack).astype(np.int64).clip(0, grid - 1)
    extent = hi - lo + 1  # (F, 3) cells per axis covered by each triangle's box
    count = extent.prod(axis=1)
    total = int(count.sum())
    if total > max_marks:
        return None
    tri = np.repeat(np.arange(len(faces)), count)
    rank = np.arange(total) - np.repeat(np.cumsum(count) - count, count)  # position inside the triangle's box
    ex, ey = extent[tri, 0], extent[tri, 1]
    ix = lo[tri, 0] + rank % ex
    iy = lo[tri, 1] + (rank // ex) % ey
    iz = lo[tri, 2] + rank // (ex * ey)
    touched = np.zeros((grid,) * 3, dtype=bool)
    touched[ix, iy, iz] = True
    labels, _ = ndimage.label(~touched)
    return labels


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of a triangle soup at query points (point-cloud-utils' fast approximation).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; points: (N, 3) float, same frame.

    Returns:
        (N,) float32: ~1 inside, ~0 outside, fractional near holes of open meshes (sign follows orientation).
    """
    import point_cloud_utils as pcu

    return pcu.triangle_soup_fast_winding_number(
        np.ascontiguousarray(vertices, dtype=np.float32),
        np.ascontiguousarray(faces, dtype=np.int32),
        np.ascontiguousarray(points, dtype=np.float32),
    )


def inside_mesh(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *, grid: int = 64, fast: bool = True
) -> np.ndarray:
    """Inside test: winding number > 0.5, robust to open, self-intersecting and multi-part meshes.

    With `fast` and a closed, consistently oriented mesh, points in grid cells that no triangle's bounding box
    touches take the winding number of one representative point of their surface-free region (the winding
    number of such a mesh is constant there); the other points are tested one by one. The answer equals the
    one-by-one test; only the time changes.

    Args:
        vertices: (V, 3) float mesh vertices; faces: (F, 3) int.
        points: (N, 3) float query points.
        grid: cells per axis of the acceleration grid over the points' bounding box.
        fast: use the grid shortcut when it applies.

    Returns:
        (N,) bool, True inside.
    """
    points = np.asarray(points, dtype=np.float32)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if len(faces) == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    labels = None
    if fast and len(points) > 8 * grid**2 and _is_closed_cycle(faces):
        columns = np.ascontiguousarray(points.T)  # (3, N): per-axis reductions ~10x faster than axis=0
        origin = columns.min(axis=1).astype(np.float64)
        cell = float((columns.max(axis=1) - origin).max()) / grid * (1 + 1e-6) + 1e-12
        labels = _surface_free_labels(vertices, faces, origin, cell, grid, max_marks=8 * grid**3)
    if labels is None:
        return winding_number(vertices, faces, points) > 0.5
    index = np.floor((points - origin) / cell).astype(np.int64).clip(0, grid - 1)
    point_label = labels[index[:, 0], index[:, 1], index[:, 2]]
    near = point_label == 0
    n_regions = int(labels.max())
    some_cell = np.zeros(n_regions + 1, dtype=np.int64)
    some_cell[labels.ravel()] = np.arange(labels.size)  # any one cell of each region
    centres = origin + (np.stack(np.unravel_index(some_cell[1:], labels.shape), axis=1) + 0.5) * cell
    n_near = int(near.sum())
    queries = np.concatenate([points[near], centres.astype(np.float32)])
    inside_queries = winding_number(vertices, faces, queries) > 0.5
    region_inside = np.concatenate([[False], inside_queries[n_near:]])
    inside = region_inside[point_label]
    inside[near] = inside_queries[:n_near]
    return inside


def iou(occupancy_pred: np.ndarray, occupancy_gt: np.ndarray) -> float:
    """Intersection over union of two occupancy vectors (N,) (bool, or probabilities thresholded at 0.5).

    Returns NaN when both are empty (undefined)."""
    a = np.asarray(occupancy_pred) >= 0.5
    b = np.asarray(occupancy_gt) >= 0.5
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else float("nan")


# ---------------------------------------------------------------------------------------------- point clouds
def sample_surface(
    mesh: trimesh.Trimesh, count: int, *, seed: int | np.random.Generator = 0, shuffle: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples on a mesh with the normals of the faces they lie on.

    The number of samples per face is drawn from the multinomial over face areas (the counts of `count` iid
    area-weighted draws), then each sample gets a uniform position in its triangle.

    Args:
        mesh: triangle mesh (any frame); count: number of samples; seed: int or numpy Generator.
        shuffle: return the samples in random order; False leaves them grouped by face in the order of
            `mesh.faces` (same distribution; spatially coherent for marching-cubes meshes, which speeds up
            nearest-neighbour queries).

    Returns:
        points (count, 3) float32, normals (count, 3) float32 unit length (right-hand rule of the face order).
    """
    rng = np.random.default_rng(seed)
    corners = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]  # (F, 3, 3)
    edge1 = corners[:, 1] - corners[:, 0]
    edge2 = corners[:, 2] - corners[:, 0]
    cross = np.cross(edge1, edge2)
    double_area = np.linalg.norm(cross, axis=1)
    total = float(double_area.sum())
    if len(double_area) == 0 or not total > 0:
        raise ValueError("cannot sample a mesh with no surface area")
    per_face = rng.multinomial(count, double_area / total)
    face = np.repeat(np.arange(len(double_area)), per_face)
    u, v = rng.random((2, count), dtype=np.float32)
    fold = u + v > 1.0  # reflect into the triangle
    u[fold], v[fold] = 1.0 - u[fold], 1.0 - v[fold]
    base, e1, e2 = (x.astype(np.float32)[face] for x in (corners[:, 0], edge1, edge2))
    points = base + u[:, None] * e1 + v[:, None] * e2
    normals = (cross / np.maximum(double_area, 1e-300)[:, None]).astype(np.float32)[face]
    if shuffle:
        order = rng.permutation(count)
        points, normals = points[order], normals[order]
    return points, normals


def _spatial_order(points: np.ndarray, bits: int = 8) -> np.ndarray:
    """Permutation that sorts (N, 3) points along a Morton (Z-order) curve over their bounding box, so that
    consecutive points are close: nearest-neighbour queries in that order share tree paths in cache."""
    if len(points) < 2:
        return np.arange(len(points))
    columns = np.ascontiguousarray(points.T)  # (3, N): fast per-axis reductions
    low = columns.min(axis=1, keepdims=True)
    scale = ((1 << bits) - 1e-3) / max(float((columns.max(axis=1, keepdims=True) - low).max()), 1e-12)
    key = np.zeros(points.shape[0], dtype=np.uint32)
    for axis in range(3):
        cell = ((columns[axis] - low[axis]) * scale).astype(np.uint32)
        for bit in range(bits):  # interleave: bit b of axis a -> bit 3b + (2 - a)
            key |= ((cell >> bit) & 1) << (3 * bit + 2 - axis)
    return np.argsort(key)


def _kdtree(points: np.ndarray) -> Any:
    from pykdtree.kdtree import KDTree

    return KDTree(np.ascontiguousarray(points, dtype=np.float32), leafsize=32)


def nearest_neighbours(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each source point (N, 3), the Euclidean distance (N,) float to and index (N,) of its nearest target
    point (M, 3) (exact, pykdtree). Queries run in Morton order (about 1.4x faster than random order on 100k)."""
    source = np.ascontiguousarray(source, dtype=np.float32)
    order = _spatial_order(source)
    distance, index = _kdtree(target).query(source[order], k=1)
    out_distance = np.empty(len(source), dtype=np.float64)
    out_index = np.empty(len(source), dtype=np.int64)
    out_distance[order] = distance
    out_index[order] = index
    return out_distance, out_index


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
        order = _spatial_order(points)
        clouds.append((points[order], None if normals is None else _unit(normals)[order]))
    (pred, n_pred), (gt, n_gt) = clouds
    with ThreadPoolExecutor(1) as pool:  # pykdtree builds single-threaded without the GIL: build both at once
        gt_tree = pool.submit(_kdtree, gt)
        pred_tree = _kdtree(pred)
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
    return 0.5 * (float(nearest_neighbours(points_a, points_b)[0].mean()) + float(nearest_neighbours(points_b, points_a)[0].mean()))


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
        inside = pool.submit(inside_mesh, np.asarray(mesh.vertices), np.asarray(mesh.faces), points)
        samples, sample_normals = sample_surface(mesh, n_samples, seed=seed, shuffle=False)
        out: dict[str, Any] = eval_pointcloud(
            samples, sample_normals, pointcloud, normals, fscore_threshold=fscore_threshold
        )
        out["iou"] = iou(inside.result(), occupancies)
    out["empty"] = False
    return out
