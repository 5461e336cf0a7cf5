"""Model-free mesh extraction from an occupancy field: MISE (ONet's multiresolution isosurface extraction),
marching cubes, simplification and gradient refinement.

A *field* maps points (N, 3) of the normalised object frame, inside the box [-box/2, box/2]^3, to occupancy
logits (N,). MISE follows ONet's `libmise` (im2mesh/utils/libmise, Mescheder et al. CVPR 2019) rule for rule
(same points, same grid, same mesh) but keeps its state in dense boolean lattices updated with numpy instead of a
pointer octree, so no Python loop runs over voxels. Marching cubes is scikit-image's (Lewiner); its faces are
flipped so that normals point outward. Fields of a model: `aonet.extract.ModelField`.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import trimesh

from aonet.errors import AonetError
from aonet.geometry import probability_to_logit

Field = Callable[[torch.Tensor], torch.Tensor]
"""(N, 3) float32 points in the box -> (N,) occupancy logits (any float dtype, same device). A field may also
offer `evaluate(points, *, chunk) -> logits` (it splits the points into calls itself; `evaluate_field` then
hands it all of them), a `level` attribute (set to the surface logit by `extract_mesh`) and a `device`."""

CPU_CHUNK = 4096
"""Default points per field call on the CPU: 4096 x 256 activations of the decoder stay in cache."""
GPU_CHUNK = 65536
"""Default points per field call on CUDA / MPS."""

PAD_VALUE = -1e6
"""Logit written around the grid before marching cubes, so every mesh is closed (ONet's choice)."""


def lattice_to_points(index: np.ndarray | torch.Tensor, cells: int, box: float) -> np.ndarray | torch.Tensor:
    """Lattice index i in [0, cells] -> coordinate box * (i / cells - 0.5) (so 0 -> -box/2, cells -> +box/2)."""
    return box * (index / cells - 0.5)


def evaluate_field(
    field: Field, points: torch.Tensor, *, chunk: int = 65536, device: torch.device | str | None = None
) -> np.ndarray:
    """Evaluate a field on many points in chunks, without autograd.

    Args:
        field: see `Field`.
        points: (N, 3) float32 points.
        chunk: points per field call (memory ~ chunk x hidden width x 4 bytes per activation).
        device: where the field runs; points are moved there.

    Returns:
        (N,) float64 logits on the CPU.
    """
    out = np.empty(len(points), dtype=np.float64)
    with torch.inference_mode():
        chunked = getattr(field, "evaluate", None)
        if callable(chunked):  # a field that chunks itself (ModelField: its fp32 re-checks are batched)
            out[:] = chunked(points.to(device or points.device), chunk=chunk).float().cpu().numpy()
            return out
        for start in range(0, len(points), chunk):
            part = points[start : start + chunk]
            if device is not None:
                part = part.to(device)
            logits = field(part)
            out[start : start + chunk] = logits.detach().float().cpu().numpy().reshape(-1)
    return out


# ----------------------------------------------------------------------------------------------------------- MISE
def _closed_cube_or(code: np.ndarray, size: int) -> np.ndarray:
    """(n, n, n) uint8 lattice codes, n = r*size + 1 -> (r, r, r): bitwise OR over each closed cube of side `size`."""
    for axis in range(3):
        m = np.moveaxis(code, axis, 0)
        r = (m.shape[0] - 1) // size
        out = m[0 : r * size : size].copy()
        for offset in range(1, size + 1):  # lattice planes size*i + offset, offset = 1..size
            out |= m[offset : offset + r * size : size]
        code = np.moveaxis(out, 0, axis)
    return code


def _voxel_lattice_points(voxels: np.ndarray) -> np.ndarray:
    """(r, r, r) voxel mask -> (2r+1,)^3 mask of the 3x3x3 lattice points of each marked voxel at half spacing."""
    for axis in range(3):
        v = np.moveaxis(voxels, axis, 0)
        r = v.shape[0]
        out = np.zeros((2 * r + 1, *v.shape[1:]), dtype=bool)
        for offset in range(3):
            out[offset : offset + 2 * r : 2] |= v
        voxels = np.moveaxis(out, 0, axis)
    return voxels


def _argwhere(mask: np.ndarray) -> np.ndarray:
    """np.argwhere (same (M, ndim) int64 indices, same C order), faster on large sparse masks."""
    return np.stack(np.unravel_index(np.flatnonzero(mask), mask.shape), axis=1)


def _bounds(mask: np.ndarray, margin: int = 0) -> tuple[list[int], list[int]]:
    """Bounding box of the True entries of a non-empty 3-D mask, grown by `margin` and clipped to the array:
    per-axis start (inclusive) and stop (exclusive) indices."""
    lo, hi = [], []
    for axis in range(3):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        lo.append(max(int(hit[0]) - margin, 0))
        hi.append(min(int(hit[-1]) + 1 + margin, mask.shape[axis]))
    return lo, hi


def _fill_from_lower_corners(values: np.ndarray, exists: np.ndarray, depth: int) -> None:
    """In place: give every lattice point that was never created the value of its lower corner, coarse to fine.

    At level l (spacing s = 2**(depth-l)), a missing point on the s/2 sub-lattice takes the value at
    floor(i / s) * s, which lies in the same leaf voxel and is either evaluated or filled at an earlier level.
    When MISE stops, every leaf coarser than the finest level has all its evaluated boundary values strictly on
    one side of the level, so each filled value has its leaf's side: marching cubes then gives the same mesh as
    with ONet's `to_dense` fill (previous value along x, then y, then z), at a fraction of the cost.
    """
    for lvl in range(depth):
        half = 1 << (depth - lvl - 1)
        sub_values = values[::half, ::half, ::half]  # (2r+1)^3 views
        missing = ~exists[::half, ::half, ::half]
        if not missing.any():
            continue
        coarse = sub_values[::2, ::2, ::2]  # (r+1)^3: the level-l lattice, complete by now
        for px, py, pz in itertools.product((0, 1), repeat=3):  # sub-lattice points 2i + p take coarse[i]
            if px or py or pz:
                target = sub_values[px::2, py::2, pz::2]
                lower = coarse[: target.shape[0], : target.shape[1], : target.shape[2]]
                np.copyto(target, lower, where=missing[px::2, py::2, pz::2])


def mise(
    evaluate: Callable[[np.ndarray], np.ndarray], resolution0: int, upsampling_steps: int, level: float
) -> tuple[np.ndarray, list[int]]:
    """ONet's multiresolution isosurface extraction on a lattice of R = resolution0 * 2**upsampling_steps cells.

    Rules (as ONet's libmise): evaluate the (resolution0+1)^3 coarse lattice points; then, until a round creates
    no new point, subdivide every leaf voxel of level < upsampling_steps whose closed boundary holds an evaluated
    value >= level and one <= level into 8 children (all decisions of a round are taken before any voxel of that
    round is split), and evaluate the lattice points of the children that did not exist yet. Lattice points never
    created are filled with a value of their leaf voxel's side (see `_fill_from_lower_corners`).

    Args:
        evaluate: (M, 3) int64 lattice indices in [0, R] -> (M,) values (e.g. logits).
        resolution0: coarse cells per axis.
        upsampling_steps: number of subdivision levels.
        level: iso-value (e.g. the logit of the probability threshold).

    Returns:
        values: (R+1, R+1, R+1) float32 lattice values, axis 0 = x.
        counts: number of points evaluated in each round (sum = points evaluated).
    """
    if resolution0 < 1 or upsampling_steps < 0:
        raise AonetError(
            f"need resolution0 >= 1 and upsampling_steps >= 0, got {resolution0}, {upsampling_steps}"
        )
    depth = upsampling_steps
    n = (resolution0 << depth) + 1
    values = np.zeros((n, n, n), dtype=np.float32)
    exists = np.zeros((n, n, n), dtype=bool)  # lattice point created (a corner of some voxel) and evaluated
    side = np.zeros((n, n, n), dtype=np.uint8)  # bit 0: value >= level, bit 1: value <= level (0 = unknown)
    coarse = 1 << depth
    exists[::coarse, ::coarse, ::coarse] = True
    pending = _argwhere(exists)  # (M, 3) points to evaluate next
    # leaves[l]: leaf voxels of level l, a (resolution0 * 2**l)^3 mask; voxels of level `depth` are never split
    leaves = [np.zeros((resolution0 << lvl,) * 3, dtype=bool) for lvl in range(depth)]
    if depth:
        leaves[0][:] = True
    counts: list[int] = []
    while len(pending):
        new_values = np.asarray(evaluate(pending), dtype=np.float64).reshape(-1)
        flat = np.ravel_multi_index(pending.T, values.shape)
        values.ravel()[flat] = new_values
        side.ravel()[flat] = (new_values >= level) | ((new_values <= level) << 1)
        counts.append(len(pending))
        splits = []
        for lvl in range(depth):
            if leaves[lvl].any():
                straddles = _closed_cube_or(side, 1 << (depth - lvl)) == 3
                splits.append(leaves[lvl] & straddles)
            else:
                splits.append(None)
        created = []
        for lvl, split in enumerate(splits):
            if split is None or not split.any():
                continue
            leaves[lvl] &= ~split
            lo, hi = _bounds(split)  # work on the split voxels' bounding box only
            split = split[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
            if lvl + 1 < depth:
                children = leaves[lvl + 1][
                    2 * lo[0] : 2 * hi[0], 2 * lo[1] : 2 * hi[1], 2 * lo[2] : 2 * hi[2]
                ]
                children |= split.repeat(2, 0).repeat(2, 1).repeat(2, 2)
            half = 1 << (depth - lvl - 1)
            corners = _voxel_lattice_points(
                split
            )  # at half spacing, from lattice point 2 * lo of the sub-lattice
            sub_exists = exists[::half, ::half, ::half][
                2 * lo[0] : 2 * hi[0] + 1, 2 * lo[1] : 2 * hi[1] + 1, 2 * lo[2] : 2 * hi[2] + 1
            ]  # view
            created.append((_argwhere(corners & ~sub_exists) + 2 * np.array(lo)) * half)
            sub_exists |= corners
        pending = np.concatenate(created) if created else np.zeros((0, 3), dtype=np.int64)
    _fill_from_lower_corners(values, exists, depth)
    return values, counts


def dense_lattice(evaluate: Callable[[np.ndarray], np.ndarray], cells: int, chunk: int) -> np.ndarray:
    """Every point of the (cells+1)^3 lattice, evaluated x-plane slabs of about `chunk` points at a time.

    Args:
        evaluate: (M, 3) int64 lattice indices in [0, cells] -> (M,) values.
        cells: cells per axis.
        chunk: points per `evaluate` call (at least one x plane).

    Returns:
        (cells+1, cells+1, cells+1) float32 values, axis 0 = x.
    """
    n = cells + 1
    grid = np.empty((n, n, n), dtype=np.float32)
    axis = np.arange(n)
    plane = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)  # (n*n, 2): y, z
    slab = max(1, chunk // (n * n))  # x planes per batch, so that memory stays ~ chunk points
    for x0 in range(0, n, slab):
        xs = np.arange(x0, min(x0 + slab, n))
        index = np.concatenate([np.repeat(xs, len(plane))[:, None], np.tile(plane, (len(xs), 1))], axis=1)
        grid[xs] = evaluate(index).reshape(len(xs), n, n)
    return grid


# ------------------------------------------------------------------------------------------------ marching cubes
def marching_cubes(grid: np.ndarray, level: float, box: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward-oriented iso-surface of an inside-positive lattice grid.

    Args:
        grid: (n, n, n) values on the lattice i -> box * (i / (n-1) - 0.5) per axis (axis 0 = x).
        level: iso-value; inside is grid > level.
        box: side of the cube the lattice spans.

    Returns:
        vertices (V, 3) float64 in the box frame, faces (F, 3) int64 with outward normals (right-hand rule).
        Both empty when the grid has no value above `level`.
    """
    from skimage.measure import marching_cubes as skimage_marching_cubes

    grid = np.asarray(grid, dtype=np.float32)
    if not (grid > level).any():
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    # Crop to the lattice points >= level plus one on each side: every cell left out has all corners below the
    # level (no triangle), so the mesh is the same, for the cost of the object's bounding box only.
    lo, hi = _bounds(grid >= level, margin=1)
    crop = grid[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    padded = np.pad(crop, 1, mode="constant", constant_values=PAD_VALUE)
    try:
        # 'ascent': values increase into the object; skimage then orients faces with normals towards lower values
        vertices, faces, _, _ = skimage_marching_cubes(padded, level, gradient_direction="ascent")
    except RuntimeError:  # "No surface found" (cannot happen with the padding, kept for safety)
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    cells = grid.shape[0] - 1
    vertices = lattice_to_points(
        vertices.astype(np.float64) + (np.array(lo) - 1.0), cells, box
    )  # undo pad, crop
    return vertices, faces.astype(np.int64)


def simplify_mesh(mesh: trimesh.Trimesh, n_faces: int) -> trimesh.Trimesh:
    """Quadric decimation (fast-simplification) to about `n_faces` faces; orientation is kept."""
    import fast_simplification

    if n_faces < 4:
        raise AonetError(f"simplify target must be >= 4 faces, got {n_faces}")
    if len(mesh.faces) <= n_faces:
        return mesh
    vertices, faces = fast_simplification.simplify(
        np.asarray(mesh.vertices, dtype=np.float64),
        np.asarray(mesh.faces, dtype=np.int32),
        target_count=n_faces,
    )
    return trimesh.Trimesh(vertices, faces, process=False)


def refine_mesh(
    mesh: trimesh.Trimesh,
    field: Field,
    *,
    threshold: float = 0.2,
    steps: int = 30,
    lr: float = 1e-4,
    normal_weight: float = 0.01,
    device: torch.device | str | None = None,
    seed: int = 0,
) -> trimesh.Trimesh:
    """ONet-style refinement: move vertices so the surface sits on the level set with matching normals.

    Each step samples one point per face (Dirichlet(1/2) barycentric weights) and minimises
    mean((sigmoid(f(p)) - tau)^2) + normal_weight * mean(|n_face - n_field|^2), with n_field = -grad sigmoid(f)
    normalised (outward), by RMSprop on the vertex positions. The field must be differentiable in the points;
    the model's own parameter gradients are left untouched. Stochastic: seeded by `seed`.

    Returns:
        a new mesh with the same faces and moved vertices.
    """
    if len(mesh.faces) == 0 or steps <= 0:
        return mesh
    rng = np.random.default_rng(seed)
    vertices = torch.nn.Parameter(torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32, device=device))
    faces = torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long, device=device)
    optimizer = torch.optim.RMSprop([vertices], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            corners = vertices[faces]  # (F, 3, 3)
            weights = torch.as_tensor(rng.dirichlet((0.5, 0.5, 0.5), size=len(faces)), dtype=torch.float32)
            points = (corners * weights.to(corners.device)[:, :, None]).sum(dim=1)  # (F, 3)
            face_normal = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1])
            face_normal = face_normal / (face_normal.norm(dim=1, keepdim=True) + 1e-10)
            occupancy = torch.sigmoid(field(points).float())
            (gradient,) = torch.autograd.grad(occupancy.sum(), points, create_graph=True)
            target_normal = -gradient / (gradient.norm(dim=1, keepdim=True) + 1e-10)
            loss = (occupancy - threshold).pow(2).mean()
            loss = loss + normal_weight * (face_normal - target_normal).pow(2).sum(dim=1).mean()
            (vertices.grad,) = torch.autograd.grad(loss, [vertices])
            optimizer.step()
    return trimesh.Trimesh(
        vertices.detach().cpu().numpy().astype(np.float64), np.asarray(mesh.faces), process=False
    )


def extract_mesh(
    field: Field,
    *,
    resolution0: int = 32,
    upsampling_steps: int = 2,
    threshold: float = 0.2,
    box: float = 1.1,
    chunk: int | None = None,
    dense: int | None = None,
    simplify: int | None = None,
    refine_steps: int = 0,
    device: torch.device | str | None = None,
) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """Extract the surface {p : sigmoid(field(p)) = threshold} as a closed triangle mesh.

    Args:
        field: (N, 3) float32 points -> (N,) logits; see `Field`. Called under `torch.inference_mode` except for
            refinement, which needs gradients w.r.t. the points. If it has a `level` attribute (`ModelField`),
            it is set to the surface logit first.
        resolution0: MISE coarse cells per axis (ONet: 32).
        upsampling_steps: MISE subdivision levels (ONet: 2, so 32 -> 128 cells, a 129^3 lattice).
        threshold: occupancy probability tau in (0, 1); the level set is at logit(tau) (tau = 0.2 -> -1.386).
        box: side of the cube [-box/2, box/2]^3 (ONet: 1 + padding 0.1).
        chunk: points per field call; default `CPU_CHUNK` on the CPU (cache-sized activations) and `GPU_CHUNK`
            on GPUs.
        dense: if set, skip MISE and evaluate the full (dense+1)^3 lattice (dense=128 is MISE 32/2's lattice).
        simplify: if set, decimate to about this many faces (ONet's demo: 5000).
        refine_steps: ONet-style gradient refinement steps (0 = off; ONet's option uses 30).
        device: where query points are created; default: the field's `.device` attribute if any, else CPU.

    Returns:
        mesh: `trimesh.Trimesh` in the field's frame, watertight, faces oriented with outward normals; empty
            (0 vertices) when no point is inside.
        stats: "points_evaluated" (int), "points_per_round" (list), "cells" (final cells per axis),
            "seconds": {"field", "mise" (bookkeeping without the field), "marching_cubes", "simplify", "refine",
            "total"}.
    """
    if device is None:
        device = getattr(field, "device", None) or "cpu"
    device = torch.device(device)
    if chunk is None:
        chunk = CPU_CHUNK if device.type == "cpu" else GPU_CHUNK
    level = probability_to_logit(threshold)
    if hasattr(field, "level"):  # fields that check reduced-precision values near the surface (ModelField)
        field.level = level
    seconds = {"field": 0.0, "mise": 0.0, "marching_cubes": 0.0, "simplify": 0.0, "refine": 0.0}
    t_start = time.perf_counter()
    cells = dense if dense is not None else resolution0 << upsampling_steps
    if cells < 1:
        raise AonetError(f"need at least one cell per axis, got {cells}")

    def evaluate(index: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        points = lattice_to_points(torch.from_numpy(index).to(device).float(), cells, box)
        logits = evaluate_field(field, points, chunk=chunk)
        seconds["field"] += time.perf_counter() - t0
        return logits

    if dense is not None:
        grid, counts = dense_lattice(evaluate, dense, chunk), [(dense + 1) ** 3]
    else:
        grid, counts = mise(evaluate, resolution0, upsampling_steps, level)
    seconds["mise"] = time.perf_counter() - t_start - seconds["field"]

    t0 = time.perf_counter()
    vertices, faces = marching_cubes(grid, level, box)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    seconds["marching_cubes"] = time.perf_counter() - t0

    if simplify is not None and len(mesh.faces):
        t0 = time.perf_counter()
        mesh = simplify_mesh(mesh, simplify)
        seconds["simplify"] = time.perf_counter() - t0
    if refine_steps > 0 and len(mesh.faces):
        t0 = time.perf_counter()
        mesh = refine_mesh(mesh, field, threshold=threshold, steps=refine_steps, device=device)
        seconds["refine"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    stats = {
        "points_evaluated": int(sum(counts)),
        "points_per_round": counts,
        "cells": cells,
        "seconds": seconds,
    }
    return mesh, stats
