"""Geometry shared by data building and evaluation: the inside test, surface sampling, normalisation, nearest
neighbours, and the occupancy threshold tau <-> logit.

One inside test (`inside`) serves both the ground truth (`aonet.data.build`: float64, point by point) and the
predictions (`aonet.metrics.eval_mesh`: float32 with a grid shortcut); its sign rule is the same for both:
a point is inside when the generalised winding number has |w(p)| > 0.5. The orientation of a mesh does not
matter, as in ONet's test, which counts ray crossings (Mescheder et al. CVPR 2019, im2mesh
``utils/libmesh/inside_mesh.py``); unlike a parity count, overlapping parts (w = 2) are inside.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
import trimesh

from aonet.errors import AonetError

Precision = Literal["float32", "float64"]


# ------------------------------------------------------------------------------------------------ inside test
def winding_number(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *, dtype: Precision = "float32"
) -> np.ndarray:
    """Generalised winding number of a triangle soup at query points (point-cloud-utils' fast approximation).

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; points: (N, 3) float, same frame.
        dtype: precision of the computation ("float32" or "float64"); vertices and points are cast to it.

    Returns:
        (N,) array of `dtype`: ~1 inside an outward-oriented closed surface, ~-1 inside an inward-oriented one,
        ~0 outside, 2 where two parts overlap, fractional near the holes of open meshes.
    """
    import point_cloud_utils as pcu

    points = np.ascontiguousarray(points, dtype=dtype).reshape(-1, 3)
    winding = pcu.triangle_soup_fast_winding_number(
        np.ascontiguousarray(vertices, dtype=dtype), np.ascontiguousarray(faces, dtype=np.int32), points
    )
    return np.asarray(winding).reshape(len(points))  # pcu returns a 0-d array for a single point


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


def _inside_by_regions(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, grid: int, dtype: Precision
) -> np.ndarray | None:
    """The grid shortcut of `inside` for a closed, consistently oriented mesh; None when it does not apply."""
    columns = np.ascontiguousarray(points.T)  # (3, N): per-axis reductions ~10x faster than axis=0
    origin = columns.min(axis=1).astype(np.float64)
    cell = float((columns.max(axis=1) - origin).max()) / grid * (1 + 1e-6) + 1e-12
    labels = _surface_free_labels(vertices, faces, origin, cell, grid, max_marks=8 * grid**3)
    if labels is None:
        return None
    index = np.floor((points - origin) / cell).astype(np.int64).clip(0, grid - 1)
    point_label = labels[index[:, 0], index[:, 1], index[:, 2]]
    near = point_label == 0
    n_regions = int(labels.max())
    some_cell = np.zeros(n_regions + 1, dtype=np.int64)
    some_cell[labels.ravel()] = np.arange(labels.size)  # any one cell of each region
    centres = origin + (np.stack(np.unravel_index(some_cell[1:], labels.shape), axis=1) + 0.5) * cell
    n_near = int(near.sum())
    queries = np.concatenate([points[near], centres.astype(points.dtype)])
    inside_queries = np.abs(winding_number(vertices, faces, queries, dtype=dtype)) > 0.5
    region_inside = np.concatenate([[False], inside_queries[n_near:]])
    result = region_inside[point_label]
    result[near] = inside_queries[:n_near]
    return result


def inside(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    *,
    dtype: Precision = "float32",
    fast: bool = True,
    grid: int = 64,
) -> np.ndarray:
    """The inside test: |w(p)| > 0.5 for the generalised winding number w of the mesh.

    Robust to open, self-intersecting and multi-part meshes: w is ~1 inside a closed outward-oriented surface,
    ~0 outside, 2 where parts overlap (inside), and degrades gracefully at holes. The absolute value makes
    consistently inward-oriented meshes (w ~ -1) inside too; orientation that is inconsistent within one part
    is not repaired.

    With `fast` and a closed, consistently oriented mesh (and more than 8 grid^2 points), points in grid cells
    that no triangle's bounding box touches take the answer of one representative point of their surface-free
    region (the winding number of such a mesh is constant there); the other points are tested one by one. The
    answer equals the one-by-one test; only the time changes.

    The two callers: the dataset builder labels ground truth with ``dtype="float64", fast=False`` (the reference
    answer for every point); evaluation tests predictions with the defaults (float32 and the grid, for speed).

    Args:
        vertices: (V, 3) float mesh vertices; faces: (F, 3) int; points: (N, 3) float query points, same frame.
        dtype: precision of the winding number ("float32" or "float64"; points are cast to it).
        fast: use the grid shortcut when it applies.
        grid: cells per axis of the shortcut's grid over the points' bounding box.

    Returns:
        (N,) bool, True inside.
    """
    points = np.asarray(points, dtype=dtype)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if len(faces) == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    if fast and len(points) > 8 * grid**2 and _is_closed_cycle(faces):
        result = _inside_by_regions(vertices, faces, points, grid, dtype)
        if result is not None:
            return result
    return np.abs(winding_number(vertices, faces, points, dtype=dtype)) > 0.5


# ------------------------------------------------------------------------------------------ surface sampling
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

    Raises:
        ValueError: the mesh has no faces or no surface area.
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


# ------------------------------------------------------------------------------------------------ normalisation
def normalize_mesh(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """Centre the bounding box at the origin and scale its longest side to 1 (in place): ONet's object frame.

    Returns:
        (mesh, loc (3,) float64, scale float): the input frame is ``x_in = x_normalised * scale + loc``.
    """
    bounds = np.asarray(mesh.bounds)
    loc = (bounds[0] + bounds[1]) / 2.0
    scale = float((bounds[1] - bounds[0]).max())
    mesh.apply_translation(-loc)
    mesh.apply_scale(1.0 / scale)
    return mesh, loc, scale


# ------------------------------------------------------------------------------------------ nearest neighbours
def spatial_order(points: np.ndarray, bits: int = 8) -> np.ndarray:
    """Permutation (N,) that sorts (N, 3) points along a Morton (Z-order) curve over their bounding box, so that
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


def kdtree(points: np.ndarray) -> Any:
    """Exact KD-tree (pykdtree, float32, leaf size 32) over (M, 3) points; ``.query(q, k=1)`` -> (distance, index)."""
    from pykdtree.kdtree import KDTree

    return KDTree(np.ascontiguousarray(points, dtype=np.float32), leafsize=32)


def nearest_neighbours(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each source point (N, 3), the Euclidean distance (N,) float64 to and index (N,) int64 of its nearest
    target point (M, 3) (exact, pykdtree, float32). Queries run in Morton order (`spatial_order`)."""
    source = np.ascontiguousarray(source, dtype=np.float32)
    order = spatial_order(source)
    distance, index = kdtree(target).query(source[order], k=1)
    out_distance = np.empty(len(source), dtype=np.float64)
    out_index = np.empty(len(source), dtype=np.int64)
    out_distance[order] = distance
    out_index[order] = index
    return out_distance, out_index


# ---------------------------------------------------------------------------------------- threshold <-> logit
def probability_to_logit(threshold: float) -> float:
    """Occupancy probability threshold tau in (0, 1) -> logit log(tau) - log(1 - tau) (tau = 0.2 -> -1.3863).

    Raises:
        AonetError: tau not strictly between 0 and 1.
    """
    if not 0.0 < threshold < 1.0:
        raise AonetError(f"threshold must be a probability in (0, 1), got {threshold}")
    return math.log(threshold) - math.log1p(-threshold)


def logit_to_probability(logit: float) -> float:
    """Logit -> occupancy probability sigmoid(logit) = 1 / (1 + exp(-logit)) in [0, 1] (inverse of
    `probability_to_logit`; computed without overflow for large |logit|)."""
    if logit >= 0:
        return 1.0 / (1.0 + math.exp(-logit))
    z = math.exp(logit)
    return z / (1.0 + z)
