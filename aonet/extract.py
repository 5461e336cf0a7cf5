"""Mesh extraction from an occupancy field: MISE (ONet's multiresolution isosurface extraction) + marching cubes.

A *field* maps points (N, 3) of the normalised object frame, inside the box [-box/2, box/2]^3, to occupancy
logits (N,). MISE follows ONet's `libmise` rule for rule (same points, same grid, same mesh) but keeps its state
in dense boolean lattices updated with numpy instead of a pointer octree, so no Python loop runs over voxels.
Marching cubes is scikit-image's (Lewiner); its faces are flipped so that normals point outward.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import trimesh

from aonet.device import fast_bf16
from aonet.errors import AonetError
from aonet.models.folded import FoldedDecoder, can_fold

Field = Callable[[torch.Tensor], torch.Tensor]
"""(N, 3) float32 points in the box -> (N,) occupancy logits (any float dtype, same device)."""

CPU_CHUNK = 4096
"""Default points per field call on the CPU: 4096 x 256 activations stay in cache (2-3x faster than 65536)."""
GPU_CHUNK = 65536
"""Default points per field call on CUDA / MPS."""

PAD_VALUE = -1e6
"""Logit written around the grid before marching cubes, so every mesh is closed (ONet's choice)."""


def probability_to_logit(threshold: float) -> float:
    """Occupancy probability threshold tau in (0, 1) -> logit log(tau) - log(1 - tau) (tau=0.2 -> -1.3863)."""
    if not 0.0 < threshold < 1.0:
        raise AonetError(f"threshold must be a probability in (0, 1), got {threshold}")
    return math.log(threshold) - math.log1p(-threshold)


ROW_MULTIPLE = 512
"""ModelField pads each decoder call to a multiple of this many points, so that the few distinct shapes keep
their oneDNN kernels cached (a new shape costs ~10 ms in bf16 on the CPU)."""


def _pad_rows(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """(N, ...) -> (ceil(N / multiple) * multiple, ...) by repeating the last row (N >= 1)."""
    extra = -len(x) % multiple
    if extra == 0 or len(x) == 0:
        return x
    return torch.cat([x, x[-1:].expand(extra, *x.shape[1:])])


class ModelField:
    """Wraps an occupancy network and one shape's code into a `Field`.

    Args:
        model: object with `decode(points (B, T, 3), code (B, c_dim)) -> logits (B, T)` (an OccupancyNetwork in
            eval mode).
        code: (c_dim,) or (1, c_dim) latent code of one shape, from `model.encode`.
        bf16: run the decoder's 256x256 matrix products in bfloat16 (AMX CPUs, GPUs: ~3x faster decoding).
        check_bf16: with `bf16`, recompute in fp32 every point whose bf16 logit lies within a margin of the
            surface level (`level`, which `extract_mesh` sets): the margin is `margin_factor` (2) times the
            largest bf16 error on 4096 points spread over the first call (MISE's coarse lattice). Wherever the
            bf16 error stays under that margin, every inside/outside decision (so MISE's refinement and the mesh
            topology) is the fp32 one and vertices move by a fraction of a cell at most. Costs little for trained
            (steep) fields; on nearly flat fields (random weights) most points would be recomputed, so once more
            than half of the points so far needed it the field switches to plain fp32 for good (`bf16` becomes
            False).
        margin_factor: see `check_bf16`.
        compile: run the main decoding path (bf16 if `bf16`, else fp32) through torch.compile (see
            `aonet.models.folded.FoldedDecoder`; opt-in: the first call compiles, which needs a C++ compiler).

    Attributes:
        level: logit of the surface (None: no check). points_rechecked: points recomputed in fp32 so far.
    """

    def __init__(
        self,
        model: Any,
        code: torch.Tensor,
        *,
        bf16: bool = False,
        check_bf16: bool = True,
        margin_factor: float = 2.0,
        compile: bool = False,
    ) -> None:
        self.model = model
        self.margin_factor = margin_factor
        self.code = code.reshape(1, -1)
        self.device = self.code.device
        self.bf16 = bf16
        self.check_bf16 = check_bf16
        self.level: float | None = None
        self.margin: float | None = None
        self.points_checked = 0
        self.points_rechecked = 0
        # An eval-mode CBN decoder specialised to this code (aonet.models.folded.FoldedDecoder): same logits,
        # fewer passes. Other models go through model.decode (under autocast for bf16).
        self._folded: dict[bool, Any] = {}
        decoder = getattr(model, "decoder", None)
        if can_fold(decoder):
            self._folded[False] = FoldedDecoder(decoder, self.code, compile=compile and not bf16)
            if bf16:
                self._folded[True] = FoldedDecoder(decoder, self.code, dtype=torch.bfloat16, compile=compile)

    def _decode(self, points: torch.Tensor, bf16: bool) -> torch.Tensor:
        n = len(points)
        padded = _pad_rows(points, ROW_MULTIPLE)
        if bf16 in self._folded:
            return self._folded[bf16](padded)[:n]
        if bf16:
            with torch.autocast(self.device.type, dtype=torch.bfloat16):
                return self.model.decode(padded[None], self.code)[0, :n].float()
        return self.model.decode(padded[None], self.code)[0, :n]

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 3) points -> (N,) logits; differentiable in the points (fp32 `model.decode`) when they require grad."""
        if points.requires_grad and torch.is_grad_enabled():  # refinement: the folded decoder has no autograd
            return self.model.decode(points[None], self.code)[0]
        return self.evaluate(points, chunk=max(len(points), 1))

    def evaluate(self, points: torch.Tensor, *, chunk: int) -> torch.Tensor:
        """(N, 3) points on the field's device -> (N,) logits, decoding `chunk` points per call; with bf16 and a
        level set, the near-surface points of all chunks are re-checked in fp32 together (few, full calls)."""
        bf16 = self.bf16
        logits = torch.cat([self._decode(points[i : i + chunk], bf16) for i in range(0, len(points), chunk)])
        if not bf16 or not self.check_bf16 or self.level is None or len(points) == 0:
            return logits
        if self.margin is None:
            probe = torch.arange(0, len(points), max(1, len(points) // 4096), device=points.device)[:4096]
            error = (self._decode(points[probe], bf16=False) - logits[probe]).abs().max()
            self.margin = max(self.margin_factor * float(error), 1e-4)
        near = ((logits - self.level).abs() < self.margin).nonzero().squeeze(1)
        self.points_checked += len(points)
        self.points_rechecked += len(near)
        for i in range(0, len(near), chunk):
            index = near[i : i + chunk]
            logits[index] = self._decode(points[index], bf16=False).to(logits.dtype)
        if self.points_checked >= 8192 and 2 * self.points_rechecked > self.points_checked:
            self.bf16 = False  # a flat field: checking costs more than fp32
        return logits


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
        if isinstance(field, ModelField):  # chunks itself, so that its fp32 re-checks are batched
            out[:] = field.evaluate(points.to(device or points.device), chunk=chunk).float().cpu().numpy()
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
    """np.argwhere (same (M, ndim) int64 indices, same C order) in ~40% of its time on large sparse masks."""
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
        raise AonetError(f"need resolution0 >= 1 and upsampling_steps >= 0, got {resolution0}, {upsampling_steps}")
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
                children = leaves[lvl + 1][2 * lo[0] : 2 * hi[0], 2 * lo[1] : 2 * hi[1], 2 * lo[2] : 2 * hi[2]]
                children |= split.repeat(2, 0).repeat(2, 1).repeat(2, 2)
            half = 1 << (depth - lvl - 1)
            corners = _voxel_lattice_points(split)  # at half spacing, from lattice point 2 * lo of the sub-lattice
            sub_exists = exists[::half, ::half, ::half][
                2 * lo[0] : 2 * hi[0] + 1, 2 * lo[1] : 2 * hi[1] + 1, 2 * lo[2] : 2 * hi[2] + 1
            ]  # view
            created.append((_argwhere(corners & ~sub_exists) + 2 * np.array(lo)) * half)
            sub_exists |= corners
        pending = np.concatenate(created) if created else np.zeros((0, 3), dtype=np.int64)
    _fill_from_lower_corners(values, exists, depth)
    return values, counts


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
    vertices = lattice_to_points(vertices.astype(np.float64) + (np.array(lo) - 1.0), cells, box)  # undo pad, crop
    return vertices, faces.astype(np.int64)


def simplify_mesh(mesh: trimesh.Trimesh, n_faces: int) -> trimesh.Trimesh:
    """Quadric decimation (fast-simplification) to about `n_faces` faces; orientation is kept."""
    import fast_simplification

    if n_faces < 4:
        raise AonetError(f"simplify target must be >= 4 faces, got {n_faces}")
    if len(mesh.faces) <= n_faces:
        return mesh
    vertices, faces = fast_simplification.simplify(
        np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32), target_count=n_faces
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
    return trimesh.Trimesh(vertices.detach().cpu().numpy().astype(np.float64), np.asarray(mesh.faces), process=False)


# ------------------------------------------------------------------------------------------------------ main API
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
        chunk: points per field call; default 4096 on the CPU (cache-sized activations: measured fastest for the
            full-size decoder) and 65536 on GPUs.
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
        n = dense + 1
        grid = np.empty((n, n, n), dtype=np.float32)
        axis = np.arange(n)
        plane = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)  # (n*n, 2): y, z
        slab = max(1, chunk // (n * n))  # x planes per batch, so that memory stays ~ chunk points
        for x0 in range(0, n, slab):
            xs = np.arange(x0, min(x0 + slab, n))
            index = np.concatenate([np.repeat(xs, len(plane))[:, None], np.tile(plane, (len(xs), 1))], axis=1)
            grid[xs] = evaluate(index).reshape(len(xs), n, n)
        counts = [n**3]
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
    stats = {"points_evaluated": int(sum(counts)), "points_per_round": counts, "cells": cells, "seconds": seconds}
    return mesh, stats


@dataclass
class ExtractOptions:
    """How a model's meshes are extracted (`aonet generate`, `aonet reconstruct`, the demo); ONet's defaults."""

    resolution0: int = 32
    upsampling_steps: int = 2
    threshold: float | None = None
    """Occupancy probability of the surface; None = the run's `train.threshold` (0.2 in every preset)."""
    dense: int | None = None
    """Evaluate a full (dense+1)^3 grid instead of MISE."""
    simplify: int | None = None
    """Decimate to about this many faces."""
    refine_steps: int = 0
    bf16: bool | None = None
    """bfloat16 decoder matmuls with points near the surface re-checked in fp32 (see ModelField); None = where
    bf16 is fast (`aonet.device.fast_bf16`: AMX CPUs, CUDA GPUs), False = plain fp32."""
    chunk: int | None = None
    """Points per decoder call; None = 4096 on the CPU, 65536 on GPUs."""
    compile: bool = False
    """torch.compile the folded decoder (faster decoding after a ~10 s first call; needs a C++ compiler)."""

    def extract(self, model: Any, code: torch.Tensor, *, tau: float = 0.2,
                device: torch.device | str | None = None) -> tuple[trimesh.Trimesh, dict[str, Any]]:
        """Mesh of one code (c_dim,) of `model` (eval mode) -> (mesh, `extract_mesh` stats).

        `tau` is the surface probability used when `threshold` is None (the run's own)."""
        return extract_mesh(
            ModelField(model, code, bf16=fast_bf16(code.device) if self.bf16 is None else self.bf16,
                       compile=self.compile),
            resolution0=self.resolution0,
            upsampling_steps=self.upsampling_steps,
            threshold=self.threshold if self.threshold is not None else tau,
            dense=self.dense,
            simplify=self.simplify,
            refine_steps=self.refine_steps,
            chunk=self.chunk,
            device=device,
        )
