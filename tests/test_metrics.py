"""Tests for aonet.metrics: ONet's reference numbers, naive O(N*M) re-computations, inside-test robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from aonet import geometry as G
from aonet import metrics as M


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=5, radius=0.4)  # 20,480 faces


@pytest.fixture(scope="module")
def uniform_points() -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.55, 0.55, (100_000, 3))


def subdivided_box(extents=(0.8, 0.6, 0.4)) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    for _ in range(5):
        box = box.subdivide()
    assert len(box.faces) == 12_288
    return box


def test_identical_sphere_is_at_the_noise_floor(sphere, uniform_points):
    gt_points, gt_normals = G.sample_surface(sphere, 100_000, seed=1)
    occupancy = G.inside(sphere.vertices, sphere.faces, uniform_points)
    out = M.eval_mesh(sphere, gt_points, gt_normals, uniform_points, occupancy, seed=2)
    assert out["iou"] == 1.0 and out["empty"] is False
    assert 0.0020 < out["chamfer_l1"] < 0.0025  # ONet's noise floor: 0.00224 for two 100k samplings
    assert out["chamfer_l1_x10"] == pytest.approx(10 * out["chamfer_l1"])
    assert out["normal_consistency"] > 0.995
    assert out["fscore"] > 0.99


def jittered_grid(n: int = 47, seed: int = 0) -> np.ndarray:
    """n^3 points, one uniform point per cell of an n^3 grid over [-0.55, 0.55]^3 (stratified: low-noise volumes)."""
    rng = np.random.default_rng(seed)
    cells = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    return 1.1 * ((cells + rng.random(cells.shape)) / n - 0.5)


def test_sphere_against_scaled_sphere_gives_analytic_iou(sphere, uniform_points):
    scale = 1.05
    big = sphere.copy()
    big.vertices = big.vertices * scale
    gt_points, gt_normals = G.sample_surface(big, 100_000, seed=1)
    analytic = scale**-3
    points = jittered_grid()  # 103,823 points
    occupancy = np.linalg.norm(points, axis=1) < 0.4 * scale
    out = M.eval_mesh(sphere, gt_points, gt_normals, points, occupancy)
    assert abs(out["iou"] / analytic - 1) < 0.005
    assert out["chamfer_l1"] == pytest.approx(0.02, abs=0.001)  # the surfaces are 0.4 * 0.05 apart
    # with i.i.d. uniform points the IoU is the exact one of that sample (the draw itself is ~0.3% noisy)
    radius = np.linalg.norm(uniform_points, axis=1)
    occupancy = radius < 0.4 * scale
    sample_iou = np.count_nonzero(radius < 0.4) / np.count_nonzero(occupancy)
    out = M.eval_mesh(sphere, gt_points, gt_normals, uniform_points, occupancy)
    assert out["iou"] == pytest.approx(sample_iou, rel=0.001)


def test_box_against_scaled_box_matches_onet():
    """ONet's evaluator on this case: IoU 0.8599, Chamfer-L1 0.01422 (raw), NC 0.970."""
    box = subdivided_box()
    big = box.copy()
    big.vertices = big.vertices * 1.05
    points = np.random.default_rng(0).uniform(-0.55, 0.55, (100_000, 3))
    occupancy = (np.abs(points) < 1.05 * np.array([0.4, 0.3, 0.2])).all(axis=1)
    gt_points, gt_normals = G.sample_surface(big, 100_000, seed=1)
    out = M.eval_mesh(box, gt_points, gt_normals, points, occupancy)
    assert abs(out["iou"] - 0.8599) < 0.008  # sampling noise of 100k points: ~0.0027 per draw
    assert abs(out["iou"] - 1.05**-3) < 0.005
    assert out["chamfer_l1"] == pytest.approx(0.01422, abs=0.0002)
    assert out["normal_consistency"] == pytest.approx(0.970, abs=0.003)
    assert out["fscore"] < 0.01  # every offset (0.01-0.02) is at or beyond the 1% threshold


def naive_nearest(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.sqrt(((source[:, None, :] - target[None, :, :]) ** 2).sum(axis=-1))
    return d.min(axis=1), d.argmin(axis=1)


def test_surface_metrics_equal_naive_computation():
    rng = np.random.default_rng(3)
    pred, gt = rng.normal(size=(300, 3)).astype(np.float32), rng.normal(size=(500, 3)).astype(np.float32)
    n_pred, n_gt = rng.normal(size=(300, 3)), rng.normal(size=(500, 3))
    acc_d, acc_i = naive_nearest(pred, gt)
    com_d, com_i = naive_nearest(gt, pred)
    out = M.eval_pointcloud(pred, n_pred, gt, n_gt, fscore_threshold=0.3)
    assert out["accuracy"] == pytest.approx(acc_d.mean(), rel=1e-5)
    assert out["completeness"] == pytest.approx(com_d.mean(), rel=1e-5)
    assert out["chamfer_l1"] == pytest.approx(0.5 * (acc_d.mean() + com_d.mean()), rel=1e-5)
    assert M.chamfer_l1(pred, gt) == pytest.approx(out["chamfer_l1"], rel=1e-6)
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)  # noqa: E731
    nc = 0.5 * (
        np.abs((unit(n_pred) * unit(n_gt)[acc_i]).sum(1)).mean()
        + np.abs((unit(n_gt) * unit(n_pred)[com_i]).sum(1)).mean()
    )
    assert out["normal_consistency"] == pytest.approx(nc, rel=1e-5)
    precision, recall = (acc_d < 0.3).mean(), (com_d < 0.3).mean()
    assert out["precision"] == pytest.approx(precision) and out["recall"] == pytest.approx(recall)
    assert out["fscore"] == pytest.approx(2 * precision * recall / (precision + recall))


def test_empty_prediction_gets_onet_values():
    gt_points = np.random.default_rng(0).normal(size=(100, 3))
    occupancy = np.ones(50, dtype=bool)
    for empty in (None, trimesh.Trimesh(), trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]])):
        out = M.eval_mesh(empty, gt_points, gt_points, gt_points[:50], occupancy)
        assert out["empty"] is True
        assert out["iou"] == 0.0 and out["normal_consistency"] == -1.0 and out["fscore"] == 0.0
        assert out["accuracy"] == out["completeness"] == out["chamfer_l1"] == pytest.approx(math.sqrt(3))
        assert out["chamfer_l1_x10"] == pytest.approx(10 * math.sqrt(3))


def test_iou_definition():
    assert M.iou(np.array([1, 1, 0, 0]), np.array([1, 0, 1, 0])) == pytest.approx(1 / 3)
    assert M.iou(np.array([0.7, 0.2]), np.array([True, False])) == 1.0
    assert math.isnan(M.iou(np.zeros(3), np.zeros(3)))


def _test_meshes() -> dict[str, trimesh.Trimesh]:
    a = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    b = trimesh.creation.box(extents=(0.3, 0.3, 0.8))
    b.apply_translation((0.15, 0.1, 0.1))
    union = trimesh.util.concatenate([a, b])  # self-intersecting, winding number 2 in the overlap
    inward = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    inward.faces = inward.faces[:, ::-1]
    mixed = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    flip = np.random.default_rng(0).random(len(mixed.faces)) < 0.2
    mixed.faces[flip] = mixed.faces[flip][:, ::-1]  # no longer a closed cycle: the fast path must step aside
    return {
        "union": union,
        "capsule": trimesh.creation.capsule(height=0.4, radius=0.2),
        "inward": inward,
        "mixed": mixed,
    }


@pytest.mark.parametrize("name", ["union", "capsule", "inward", "mixed"])
def test_fast_inside_test_equals_point_by_point(name, uniform_points):
    mesh = _test_meshes()[name]
    fast = G.inside(mesh.vertices, mesh.faces, uniform_points)
    slow = G.inside(mesh.vertices, mesh.faces, uniform_points, fast=False)
    assert np.array_equal(fast, slow)
    if name == "union":
        in_a = (np.abs(uniform_points) < 0.25).all(axis=1)
        in_b = (np.abs(uniform_points - (0.15, 0.1, 0.1)) < (0.15, 0.15, 0.4)).all(axis=1)
        assert np.array_equal(fast, in_a | in_b)


def test_inside_test_handles_an_open_box():
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    top = box.face_normals[:, 2] > 0.9
    open_box = trimesh.Trimesh(box.vertices, box.faces[~top], process=False)  # lid removed
    assert not open_box.is_watertight
    points = np.random.default_rng(1).uniform(-0.29, 0.2, (5000, 3))  # inside, below the opening
    assert G.inside(open_box.vertices, open_box.faces, points).all()
    outside = np.random.default_rng(2).uniform(0.32, 0.5, (5000, 3))
    assert not G.inside(open_box.vertices, open_box.faces, outside).any()


def test_sample_surface_is_area_weighted_on_the_surface_with_unit_normals():
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.25))
    points, normals = G.sample_surface(box, 60_000, seed=0)
    assert points.dtype == np.float32 and points.shape == normals.shape == (60_000, 3)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    # every sample lies on the face its normal belongs to, and the faces are hit in proportion to area
    axis = np.abs(normals).argmax(axis=1)
    half = np.array([0.5, 0.25, 0.125])
    assert np.allclose(np.abs(points[np.arange(len(points)), axis]), half[axis], atol=1e-6)
    share = np.bincount(axis, minlength=3) / len(points)
    area = np.array([0.5 * 0.25, 1.0 * 0.25, 1.0 * 0.5])
    assert np.allclose(share, area / area.sum(), atol=0.01)
    again, _ = G.sample_surface(box, 60_000, seed=0)
    assert np.array_equal(points, again)
