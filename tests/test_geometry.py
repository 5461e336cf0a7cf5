"""aonet.geometry: the inside test (as the dataset builder labels ground truth and as evaluation tests
predictions), surface sampling, normalisation, nearest neighbours and tau <-> logit, checked against analytic
shapes and naive references."""

import numpy as np
import point_cloud_utils as pcu
import pytest
import trimesh

from aonet.geometry import inside, normalize_mesh, sample_surface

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


def occupancy(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """The ground-truth labels of `aonet.data.build.write_shape`: float64, every point tested."""
    return inside(mesh.vertices, mesh.faces, points, dtype="float64", fast=False)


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
    dist, face, _ = pcu.closest_points_on_mesh(
        points.astype(np.float64), np.asarray(mesh.vertices), np.asarray(mesh.faces)
    )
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


# ---------------------------------------------------------------------------------------- the one inside test
def test_inside_knows_the_inside_of_a_sphere_and_a_box_under_every_setting():
    """Analytic shapes, points well away from the surface: the same answer for both orientations (one sign
    rule, |w| > 0.5), both precisions, with and without the grid shortcut (which needs > 8 grid^2 points)."""
    rng = np.random.default_rng(3)
    points = rng.uniform(-HALF, HALF, (40_000, 3))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    radius = np.linalg.norm(points, axis=1)
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.2))
    depth = (np.array([0.3, 0.2, 0.1]) - np.abs(points)).min(axis=1)  # > 0 inside the box
    for mesh, truth, clear in (
        (sphere, radius < 0.4, np.abs(radius - 0.4) > 0.01),
        (box, depth > 0, np.abs(depth) > 1e-3),
    ):
        inward = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)
        for m in (mesh, inward):
            for dtype in ("float32", "float64"):
                for fast in (True, False):
                    got = inside(m.vertices, m.faces, points, dtype=dtype, fast=fast, grid=32)
                    assert got.dtype == bool and got.shape == (len(points),)
                    assert np.array_equal(got[clear], truth[clear]), (dtype, fast)


def test_winding_number_sign_follows_orientation_and_overlaps_count_twice():
    """Why the rule takes |w|: w ~ +1 inside an outward-oriented surface, ~ -1 inside an inward-oriented one;
    where two parts overlap w ~ 2, inside for |w| > 0.5 (a ray-parity test would call it outside)."""
    from aonet.geometry import winding_number

    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    centre = np.zeros((1, 3))
    assert winding_number(box.vertices, box.faces, centre)[0] == pytest.approx(1.0, abs=1e-3)
    assert winding_number(box.vertices, box.faces[:, ::-1], centre, dtype="float64")[0] == pytest.approx(
        -1.0, abs=1e-6
    )
    both = trimesh.util.concatenate([box, box.copy().apply_translation((0.1, 0, 0))])
    assert winding_number(both.vertices, both.faces, centre)[0] == pytest.approx(2.0, abs=1e-3)
    assert inside(both.vertices, both.faces, centre).all()
    assert not inside(box.vertices, box.faces, np.full((1, 3), 0.3)).any()
    assert inside(box.vertices, box.faces, centre).shape == (1,)  # one point: still an (N,) array
    assert not inside(box.vertices, box.faces[:0], centre).any()


def test_ground_truth_and_evaluation_settings_agree_on_the_synthetic_shapes():
    """The builder's call (float64, every point) and evaluation's (float32, grid shortcut) label a built
    shape's occupancy points identically, so a prediction equal to the GT mesh scores IoU 1."""
    from aonet.data.synthetic import generate_shape

    points = np.random.default_rng(0).uniform(-HALF, HALF, (40_000, 3))
    for name in ("chair", "lamp", "airplane"):
        mesh, _, _ = normalize_mesh(generate_shape(name, 0))
        gt = occupancy(mesh, points)
        assert 50 < gt.sum() < 0.9 * len(gt), name
        assert np.array_equal(inside(mesh.vertices, mesh.faces, points.astype(np.float32), grid=32), gt), name


# ----------------------------------------------------------------------------------- nearest neighbours, tau
def test_nearest_neighbours_equal_brute_force():
    from aonet.geometry import nearest_neighbours

    rng = np.random.default_rng(5)
    source, target = rng.uniform(-0.5, 0.5, (700, 3)), rng.uniform(-0.5, 0.5, (500, 3))
    distances = np.linalg.norm(source[:, None, :] - target[None, :, :], axis=2)  # (700, 500) naive reference
    distance, index = nearest_neighbours(source, target)
    assert index.dtype == np.int64 and np.array_equal(index, distances.argmin(axis=1))
    np.testing.assert_allclose(distance, distances.min(axis=1), atol=1e-6)


def test_probability_and_logit_are_inverse():
    import math

    from aonet.errors import AonetError
    from aonet.geometry import logit_to_probability, probability_to_logit

    assert probability_to_logit(0.2) == pytest.approx(math.log(0.2 / 0.8), abs=1e-15)
    assert probability_to_logit(0.5) == 0.0
    for tau in (1e-9, 0.2, 0.5, 0.73, 1 - 1e-9):
        assert logit_to_probability(probability_to_logit(tau)) == pytest.approx(tau, rel=1e-9)
    assert logit_to_probability(-1000.0) == 0.0 and logit_to_probability(1000.0) == 1.0  # no overflow
    assert logit_to_probability(2.0) == pytest.approx(1 / (1 + math.exp(-2.0)), rel=1e-15)
    for bad in (0.0, 1.0, -0.1, 1.5, float("nan")):
        with pytest.raises(AonetError, match="probability"):
            probability_to_logit(bad)
