"""Tests for aonet.mise: MISE against ONet's numbers and a naive octree re-statement of its rules, meshes."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
import trimesh

from aonet.geometry import probability_to_logit
from aonet.mise import extract_mesh, marching_cubes, mise

LEVEL = probability_to_logit(0.2)
H = 1.1 / 128  # finest cell of MISE 32/2 in the 1.1 box
BIG = 1 << 17  # chunk for analytic fields: fewer, larger calls (the default suits the decoder's cache)


def sphere_field(points: torch.Tensor, radius: float = 0.4) -> torch.Tensor:
    """The issue's analytic field: logits(p) = 50 (R - |p|) + logit(0.2), so the level set is |p| = R."""
    return 50.0 * (radius - points.norm(dim=1)) + LEVEL


def _min(*terms: torch.Tensor) -> torch.Tensor:
    return torch.stack(terms).min(dim=0).values


def plate_field(normal, offset: float, half_thickness: float):
    n = torch.tensor(normal, dtype=torch.float32)
    n = n / n.norm()

    def field(p: torch.Tensor) -> torch.Tensor:
        inside = _min(half_thickness - (p @ n - offset).abs(), *(0.35 - p[:, i].abs() for i in range(3)))
        return 50.0 * inside + LEVEL

    return field


def rod_field(direction, radius: float):
    u = torch.tensor(direction, dtype=torch.float32)
    u = u / u.norm()

    def field(p: torch.Tensor) -> torch.Tensor:
        along = p @ u
        return 50.0 * _min(radius - (p - along[:, None] * u).norm(dim=1), 0.35 - along.abs()) + LEVEL

    return field


def blobs_field(seed: int = 0, n: int = 6):
    """A random union of balls of different radii (several components, thin necks): a generic test field."""
    g = torch.Generator().manual_seed(seed)
    centres = (torch.rand(n, 3, generator=g) - 0.5) * 0.7
    radii = 0.05 + 0.12 * torch.rand(n, generator=g)

    def field(p: torch.Tensor) -> torch.Tensor:
        d = (p[:, None, :] - centres[None]).norm(dim=2) - radii[None]
        return -30.0 * d.min(dim=1).values + LEVEL

    return field


def same_mesh(a: trimesh.Trimesh, b: trimesh.Trimesh, atol: float = 1e-6) -> bool:
    return (
        a.faces.shape == b.faces.shape
        and np.array_equal(a.faces, b.faces)
        and np.allclose(a.vertices, b.vertices, atol=atol)
    )


# ---------------------------------------------------------------------------------------- naive reference MISE
class NaiveMise:
    """ONet's libmise rules restated with an explicit octree and Python loops (slow; small grids only)."""

    def __init__(self, resolution0: int, depth: int, level: float) -> None:
        self.r0, self.depth, self.level = resolution0, depth, level
        self.cells = resolution0 << depth
        size0 = 1 << depth
        # voxel: [origin (x, y, z), level, children (list of 8 voxel ids) or None]
        self.voxels = [
            [(i * size0, j * size0, k * size0), 0, None]
            for i, j, k in itertools.product(range(resolution0), repeat=3)
        ]
        self.points: dict[tuple[int, int, int], float | None] = {}
        for ijk in itertools.product(range(resolution0 + 1), repeat=3):
            self.points[tuple(size0 * c for c in ijk)] = None

    def leaf_at(self, cell):
        """Leaf voxel id containing the finest cell `cell` (its lower corner), None outside the grid."""
        if not all(0 <= c < self.cells for c in cell):
            return None
        coarse = [c >> self.depth for c in cell]
        vid = (coarse[0] * self.r0 + coarse[1]) * self.r0 + coarse[2]
        size = 1 << self.depth
        while self.voxels[vid][2] is not None:
            size //= 2
            origin = self.voxels[vid][0]
            child = [int(c - o >= size) for c, o in zip(cell, origin, strict=True)]
            vid = self.voxels[vid][2][child[0] * 4 + child[1] * 2 + child[2]]
        return vid

    def query(self):
        return [p for p, v in self.points.items() if v is None]

    def update(self, points, values):
        for p, v in zip(points, values, strict=True):
            self.points[p] = float(v)
        positive, negative = set(), set()
        for p, v in self.points.items():
            if v is None:
                continue
            for offset in itertools.product((-1, 0), repeat=3):
                vid = self.leaf_at(tuple(c + o for c, o in zip(p, offset, strict=True)))
                if vid is None:
                    continue
                if v >= self.level:
                    positive.add(vid)
                if v <= self.level:
                    negative.add(vid)
        for vid in range(len(self.voxels)):  # voxels created below are not visited in this round
            origin, lvl, children = self.voxels[vid]
            if children is not None or lvl == self.depth or vid not in positive or vid not in negative:
                continue
            size = 1 << (self.depth - lvl - 1)
            self.voxels[vid][2] = []
            for a, b, c in itertools.product(range(2), repeat=3):
                self.voxels[vid][2].append(len(self.voxels))
                self.voxels.append(
                    [(origin[0] + a * size, origin[1] + b * size, origin[2] + c * size), lvl + 1, None]
                )
            for a, b, c in itertools.product(range(3), repeat=3):
                self.points.setdefault(
                    (origin[0] + a * size, origin[1] + b * size, origin[2] + c * size), None
                )

    def to_dense(self):
        """ONet's fill: a missing value is the previous one along x, then along y, then along z."""
        n = self.cells + 1
        out = np.full((n, n, n), np.nan)
        for p, v in self.points.items():
            out[p] = v
        for axis in range(3):
            view = np.moveaxis(out, axis, 0)
            for i in range(1, n):
                view[i] = np.where(np.isnan(view[i]), view[i - 1], view[i])
        assert not np.isnan(out).any()
        return out


def run_naive(field, resolution0: int, depth: int):
    ref = NaiveMise(resolution0, depth, LEVEL)
    counts = []
    points = ref.query()
    while points:
        index = torch.tensor(points, dtype=torch.float32)
        values = field(1.1 * (index / ref.cells - 0.5)).numpy().astype(np.float64)
        ref.update(points, values)
        counts.append(len(points))
        points = ref.query()
    return ref.to_dense(), counts


# ----------------------------------------------------------------------------------------------------- tests
def test_sphere_matches_onet_counts_and_dense_mesh():
    mesh, stats = extract_mesh(sphere_field, resolution0=32, upsampling_steps=2, threshold=0.2, chunk=BIG)
    assert stats["points_per_round"] == [35937, 25298, 102026]
    assert stats["points_evaluated"] == 163261
    dense_mesh, dense_stats = extract_mesh(sphere_field, dense=128, chunk=BIG)
    assert dense_stats["points_evaluated"] == 129**3
    assert same_mesh(mesh, dense_mesh)
    radius = 0.4
    assert abs(mesh.volume / (4 / 3 * math.pi * radius**3) - 1) < 0.005
    assert abs(mesh.area / (4 * math.pi * radius**2) - 1) < 0.005
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert (np.einsum("ij,ij->i", mesh.vertex_normals, mesh.vertices) > 0).all()  # outward everywhere
    assert set(stats["seconds"]) >= {"field", "mise", "marching_cubes", "total"}


@pytest.mark.parametrize(
    "field",
    [
        plate_field((1, 0, 0), 1.1 * (72 / 128 - 0.5), 0.6 * H),  # one lattice plane thick, on a coarse plane
        plate_field((1, 2, 3), 0.05, 0.5 * H),  # tilted, one voxel thick
        rod_field((0, 0, 1), 0.6 * H),  # one lattice line thick
        rod_field((1, 2, 3), 0.6 * H),
    ],
    ids=["plate", "tilted-plate", "rod", "tilted-rod"],
)
def test_one_voxel_thin_features_survive_mise_as_dense(field):
    mesh, stats = extract_mesh(field, chunk=BIG)
    dense_mesh, _ = extract_mesh(field, dense=128, chunk=BIG)
    assert len(dense_mesh.faces) > 0
    assert same_mesh(mesh, dense_mesh)
    assert mesh.is_watertight and mesh.volume > 0
    assert stats["points_evaluated"] < 129**3 / 10


def test_mise_misses_features_between_coarse_samples_as_onet_does():
    """Documented limitation of ONet's MISE: a plate touching no coarse (33^3) point is never refined."""
    field = plate_field((1, 0, 0), 1.1 * (66 / 128 - 0.5), 0.6 * H)
    mesh, stats = extract_mesh(field, chunk=BIG)
    assert len(mesh.faces) == 0 and stats["points_evaluated"] == 33**3
    assert len(extract_mesh(field, dense=128, chunk=BIG)[0].faces) > 0


@pytest.mark.parametrize(
    "field", [sphere_field, blobs_field(0), blobs_field(1, n=10)], ids=["sphere", "blobs", "blobs10"]
)
def test_mise_equals_naive_octree_restatement(field):
    """Same points per round as an explicit octree following ONet's rules; same mesh as its x/y/z fill."""
    values, counts = mise(
        lambda index: field(1.1 * (torch.from_numpy(index).float() / 32 - 0.5)).numpy(), 8, 2, LEVEL
    )
    ref_values, ref_counts = run_naive(field, 8, 2)
    assert counts == ref_counts
    assert np.array_equal(values > LEVEL, ref_values > LEVEL)
    v, f = marching_cubes(values, LEVEL, 1.1)
    rv, rf = marching_cubes(ref_values, LEVEL, 1.1)
    assert np.array_equal(f, rf) and np.allclose(v, rv, atol=1e-6)


def test_marching_cubes_crop_gives_the_uncropped_mesh():
    """marching_cubes crops the lattice to the object's bounding box; the mesh must be skimage's on the full grid."""
    from skimage.measure import marching_cubes as skimage_marching_cubes

    from aonet.mise import PAD_VALUE, lattice_to_points

    axis = (np.arange(65) / 64 - 0.5) * 1.1
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    level = probability_to_logit(0.2)
    for centre in ((0.15, -0.1, 0.2), (0.4, 0.0, -0.45)):  # inside the box; cut by the box's faces
        r = np.sqrt(
            ((x - centre[0]) / 1.0) ** 2 + ((y - centre[1]) / 0.6) ** 2 + ((z - centre[2]) / 0.8) ** 2
        )
        grid = (50.0 * (0.25 - r)).astype(np.float32)
        vertices, faces = marching_cubes(grid, level, 1.1)
        padded = np.pad(grid, 1, constant_values=PAD_VALUE)
        ref_v, ref_f, _, _ = skimage_marching_cubes(padded, level, gradient_direction="ascent")
        assert len(faces) > 100 and np.array_equal(faces, ref_f)
        np.testing.assert_allclose(
            vertices, lattice_to_points(ref_v.astype(np.float64) - 1.0, 64, 1.1), atol=1e-6
        )


def test_empty_and_full_fields():
    empty, stats = extract_mesh(lambda p: torch.full((len(p),), -5.0))
    assert len(empty.vertices) == 0 and len(empty.faces) == 0 and stats["points_evaluated"] == 33**3
    full, _ = extract_mesh(lambda p: torch.full((len(p),), 5.0))
    assert full.is_watertight and abs(full.volume - 1.1**3) < 1e-3  # closed by the padding


def test_chunking_dense_and_resolution_options():
    small, stats = extract_mesh(sphere_field, chunk=997)
    reference, _ = extract_mesh(sphere_field)
    assert same_mesh(small, reference)
    coarse, coarse_stats = extract_mesh(sphere_field, resolution0=16, upsampling_steps=1)
    assert coarse_stats["cells"] == 32 and coarse.is_watertight
    dense, dense_stats = extract_mesh(sphere_field, dense=40, chunk=5000)
    assert dense_stats["points_evaluated"] == 41**3 and dense.is_watertight
    assert abs(dense.volume / (4 / 3 * math.pi * 0.4**3) - 1) < 0.02
    with pytest.raises(ValueError):
        extract_mesh(sphere_field, threshold=1.0)


def test_field_runs_without_autograd():
    seen = []

    def field(p):
        seen.append(torch.is_inference_mode_enabled() or not torch.is_grad_enabled())
        return sphere_field(p)

    extract_mesh(field, resolution0=8, upsampling_steps=1)
    assert seen and all(seen)


def test_simplify_keeps_orientation():
    mesh, stats = extract_mesh(sphere_field, simplify=2000)
    assert len(mesh.faces) <= 2100
    assert mesh.volume > 0 and abs(mesh.volume / (4 / 3 * math.pi * 0.4**3) - 1) < 0.02
    assert stats["seconds"]["simplify"] > 0


def test_refinement_moves_vertices_onto_the_level_set():
    mesh, _ = extract_mesh(sphere_field, resolution0=16, upsampling_steps=1)
    mesh.vertices = mesh.vertices * 1.02  # push off the surface |p| = 0.4
    from aonet.mise import refine_mesh

    before = np.abs(np.linalg.norm(mesh.vertices, axis=1) - 0.4).mean()
    refined = refine_mesh(mesh, sphere_field, steps=30)
    after = np.abs(np.linalg.norm(refined.vertices, axis=1) - 0.4).mean()
    assert after < 0.5 * before
    assert refined.volume > 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cpu_mesh, _ = extract_mesh(sphere_field)
    gpu_mesh, stats = extract_mesh(sphere_field, device="cuda")
    assert stats["points_evaluated"] == 163261
    assert len(gpu_mesh.faces) == len(cpu_mesh.faces)
    assert np.allclose(gpu_mesh.vertices, cpu_mesh.vertices, atol=1e-5)


def test_evaluate_field_hands_a_self_chunking_field_all_points():
    """A field with its own `evaluate(points, chunk=)` (ModelField) gets every point in one call, with the chunk
    size; a plain callable is called chunk by chunk."""
    from aonet.mise import evaluate_field

    class Chunking:
        def __init__(self):
            self.calls = []

        def __call__(self, points):
            raise AssertionError("evaluate_field must use evaluate()")

        def evaluate(self, points, *, chunk):
            self.calls.append((len(points), chunk))
            return sphere_field(points)

    points = torch.rand(1000, 3) - 0.5
    field = Chunking()
    out = evaluate_field(field, points, chunk=300)
    assert field.calls == [(1000, 300)] and out.dtype == np.float64
    sizes = []
    plain = evaluate_field(lambda p: sizes.append(len(p)) or sphere_field(p), points, chunk=300)
    assert sizes == [300, 300, 300, 100] and np.array_equal(out, plain)


def test_mise_is_model_free():
    """`aonet.mise` (field -> mesh) imports no model code."""
    import subprocess
    import sys

    code = (
        "import sys, aonet.mise; "
        "print([m for m in sys.modules if m.startswith(('aonet.models', 'aonet.extract'))])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
