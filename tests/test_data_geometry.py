"""Inside test and surface sampling of the dataset builder, checked against analytic shapes."""

import numpy as np
import point_cloud_utils as pcu
import pytest
import trimesh

from aonet.data.build import normalize_mesh, occupancy
from aonet.metrics import sample_surface

HALF = 0.55  # ONet's box [-0.55, 0.55]^3


def stratified_points(n_per_axis: int = 64, seed: int = 0) -> np.ndarray:
    """One uniform point per cell of an n^3 grid over the box: the fraction inside has tiny variance."""
    rng = np.random.default_rng(seed)
    edges = np.linspace(-HALF, HALF, n_per_axis + 1)[:-1]
    cell = 2 * HALF / n_per_axis
    grid = np.stack(np.meshgrid(edges, edges, edges, indexing="ij"), -1).reshape(-1, 3)
    return grid + rng.uniform(0, cell, grid.shape)


def in_boxes(points: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Analytic inside test of a union of axis-aligned boxes given as (centre, extents)."""
    inside = np.zeros(len(points), dtype=bool)
    for centre, extents in boxes:
        inside |= (np.abs(points - centre) <= np.asarray(extents) / 2).all(axis=1)
    return inside


BOX_VOLUME = 1.331  # (2 * 0.55)^3


def test_box_fraction_matches_volume():
    extents = (0.8, 0.6, 0.4)
    points = stratified_points()
    frac = occupancy(trimesh.creation.box(extents=extents), points).mean()
    expected = np.prod(extents) / BOX_VOLUME
    assert abs(frac - expected) / expected < 0.01


def test_sphere_fraction_matches_volume():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    frac = occupancy(sphere, stratified_points()).mean()
    expected = 4 / 3 * np.pi * 0.5**3 / BOX_VOLUME
    assert abs(frac - expected) / expected < 0.01


def test_open_box_matches_watertight_box():
    closed = trimesh.creation.box(extents=(0.9, 0.7, 0.5))
    top = np.flatnonzero(closed.face_normals[:, 1] > 0.5)
    assert len(top) == 2
    open_box = trimesh.Trimesh(closed.vertices, np.delete(closed.faces, top, axis=0), process=False)
    assert not open_box.is_watertight
    points = stratified_points(48)
    disagreement = (occupancy(open_box, points) != occupancy(closed, points)).mean()
    assert disagreement < 0.005


def test_overlapping_union_matches_analytic_union():
    boxes = [
        (np.array([0.0, 0.0, 0.0]), (0.9, 0.2, 0.2)),
        (np.array([0.0, 0.1, 0.0]), (0.2, 0.8, 0.2)),
        (np.array([0.1, 0.0, 0.1]), (0.3, 0.3, 0.6)),
    ]
    union = trimesh.util.concatenate([trimesh.creation.box(extents=e).apply_translation(c) for c, e in boxes])
    points = stratified_points(48)
    truth = in_boxes(points, boxes)
    assert truth.mean() > 0.03
    disagreement = (occupancy(union, points) != truth).mean()
    assert disagreement < 0.005


def test_inward_oriented_mesh_is_still_inside():
    box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    flipped = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    points = stratified_points(32)
    assert (occupancy(flipped, points) == occupancy(box, points)).all()


@pytest.mark.parametrize(
    "mesh",
    [
        trimesh.creation.box(extents=(1.0, 0.6, 0.3)),
        trimesh.creation.icosphere(subdivisions=3, radius=0.4),
        trimesh.creation.cylinder(radius=0.2, height=0.9, sections=24),
    ],
    ids=["box", "sphere", "cylinder"],
)
def test_surface_samples_on_surface_with_unit_normals(mesh):
    points, normals = sample_surface(mesh, 20_000, seed=0)
    assert points.shape == normals.shape == (20_000, 3)
    dist, face, _ = pcu.closest_points_on_mesh(points.astype(np.float64), np.asarray(mesh.vertices), np.asarray(mesh.faces))
    assert np.abs(dist).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # each normal is the normal of the face the point lies on (up to coplanar neighbours)
    cos = np.einsum("ij,ij->i", normals, mesh.face_normals[face])
    assert (cos > 0.99).mean() > 0.99


def test_surface_samples_are_area_weighted():
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.25))  # faces of area 0.5, 0.25, 0.125 (x2 each)
    _, normals = sample_surface(box, 70_000, seed=1)
    areas = {0: 0.5 * 0.25, 1: 1.0 * 0.25, 2: 1.0 * 0.5}  # axis of the normal -> area of that face
    total = 2 * sum(areas.values())
    for axis, area in areas.items():
        frac = (np.abs(normals[:, axis]) > 0.5).mean()
        assert abs(frac - 2 * area / total) < 0.01


def test_normalize_mesh_centres_and_scales():
    mesh = trimesh.creation.box(extents=(4.0, 2.0, 1.0)).apply_translation([10.0, -3.0, 2.0])
    original = mesh.vertices.copy()
    mesh, loc, scale = normalize_mesh(mesh)
    np.testing.assert_allclose(loc, [10.0, -3.0, 2.0])
    assert scale == pytest.approx(4.0)
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -0.25, -0.125], [0.5, 0.25, 0.125]], atol=1e-12)
    np.testing.assert_allclose(mesh.vertices * scale + loc, original, atol=1e-12)
