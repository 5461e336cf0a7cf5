"""Renders and cameras: the silhouettes in the images agree with projecting the mesh through cameras.npz."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from skimage.draw import polygon

from aonet.data.build import BuildSettings, write_shape
from aonet.data.render import (
    Renderer,
    input_frame_world_mat,
    intrinsics,
    look_at,
    normalized_world_mat,
    project,
)


def asymmetric_mesh() -> trimesh.Trimesh:
    """A box with a post on its +x side and a sphere on top, off the origin and not unit-sized."""
    parts = [
        trimesh.creation.box(extents=(2.0, 1.0, 1.2)),
        trimesh.creation.cylinder(radius=0.15, segment=[[1.3, -0.5, 0.3], [1.3, 1.4, 0.3]]),
        trimesh.creation.icosphere(subdivisions=2, radius=0.35).apply_translation([-0.5, 0.8, -0.2]),
    ]
    return trimesh.util.concatenate(parts).apply_translation([3.0, -1.0, 0.5])


def rasterize(
    mesh_vertices: np.ndarray, faces: np.ndarray, k: np.ndarray, rt: np.ndarray, size: int
) -> np.ndarray:
    """Silhouette by filling every projected triangle (independent of the ray caster)."""
    uv, depth = project(mesh_vertices, k, rt)
    assert (depth > 0).all()
    mask = np.zeros((size, size), dtype=bool)
    for tri in faces:
        # skimage treats integer coordinates as pixel centres; ours are at +0.5
        rr, cc = polygon(uv[tri, 1] - 0.5, uv[tri, 0] - 0.5, shape=mask.shape)
        mask[rr, cc] = True
    return mask


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, trimesh.Trimesh]:
    mesh = asymmetric_mesh()
    out = tmp_path_factory.mktemp("render") / "shape"
    out.mkdir()
    settings = BuildSettings(n_points=2000, n_surface=2000, n_views=24)
    rngs = [np.random.default_rng(i) for i in range(3)]
    write_shape(mesh.copy(), out, settings, rngs)
    return out, mesh


def test_intrinsics_match_choy():
    k = intrinsics(137)
    assert k[0, 0] == k[1, 1] == pytest.approx(149.84, abs=0.01)
    assert k[0, 2] == k[1, 2] == 68.5
    np.testing.assert_array_equal(k[2], [0, 0, 1])


def test_24_views_137px_and_cameras(built):
    out, _ = built
    images = sorted((out / "img_choy2016").glob("*.jpg"))
    assert [p.name for p in images] == [f"{i:03d}.jpg" for i in range(24)]
    for p in images:
        with Image.open(p) as img:
            assert img.size == (137, 137) and img.mode == "RGB"
    cams = np.load(out / "img_choy2016" / "cameras.npz")
    assert sorted(cams.files) == sorted(
        [f"camera_mat_{i}" for i in range(24)] + [f"world_mat_{i}" for i in range(24)]
    )
    for i in range(24):
        assert cams[f"camera_mat_{i}"].shape == (3, 3) and cams[f"world_mat_{i}"].shape == (3, 4)
        np.testing.assert_allclose(cams[f"camera_mat_{i}"], intrinsics(137))


def test_silhouettes_agree_with_projection_in_every_view(built):
    """The stored matrices act on the input mesh's frame (ONet's convention); the normalised-frame matrices
    (what the dataset returns) act on model.off. Both must reproduce each image's silhouette."""
    out, mesh = built
    cams = np.load(out / "img_choy2016" / "cameras.npz")
    pts = np.load(out / "points.npz")
    normalised = trimesh.load(out / "model.off", process=False)
    ious = []
    for i in range(24):
        image = np.asarray(Image.open(out / "img_choy2016" / f"{i:03d}.jpg"), dtype=np.int32)
        rendered = image.min(axis=2) < 200  # the neutral colour is at most ~190 even when fully lit
        k, rt = cams[f"camera_mat_{i}"], cams[f"world_mat_{i}"]
        projected = rasterize(np.asarray(mesh.vertices), mesh.faces, k, rt, 137)
        rt_norm = normalized_world_mat(rt, pts["loc"].astype(np.float64), float(pts["scale"]))
        projected_norm = rasterize(np.asarray(normalised.vertices), normalised.faces, k, rt_norm, 137)
        ious.append(min(iou(rendered, projected), iou(rendered, projected_norm)))
        assert projected.sum() > 0.1 * 137 * 137  # the object fills a good part of the frame
    assert min(ious) >= 0.95, ious  # measured: min 0.979; a 1 px error in c drops it to 0.935


def test_world_mats_are_rotations_and_match_onet_fix_rt_camera(built):
    out, mesh = built
    cams = np.load(out / "img_choy2016" / "cameras.npz")
    pts = np.load(out / "points.npz")
    loc, scale = pts["loc"].astype(np.float64), float(pts["scale"])
    points = np.asarray(trimesh.load(out / "model.off", process=False).vertices)
    for i in range(24):
        rt = cams[f"world_mat_{i}"]
        np.testing.assert_allclose(rt[:, :3] @ rt[:, :3].T, np.eye(3), atol=1e-9)
        norm = normalized_world_mat(rt, loc, scale)
        np.testing.assert_allclose(input_frame_world_mat(norm, loc, scale), rt, atol=1e-9)
        # ONet's fix_Rt_camera: [R * scale | t + R loc] -- the same projection of normalised points
        onet = np.concatenate([rt[:, :3] * scale, (rt[:, 3] + rt[:, :3] @ loc)[:, None]], axis=1)
        k = cams[f"camera_mat_{i}"]
        np.testing.assert_allclose(project(points, k, norm)[0], project(points, k, onet)[0], atol=1e-6)
        np.testing.assert_allclose(
            project(points, k, norm)[0], project(np.asarray(mesh.vertices), k, rt)[0], atol=1e-4
        )


def test_image_axes_follow_the_documented_convention():
    """World +y (up) appears towards row 0, and for a camera on +z, world +x appears towards larger u."""
    grey = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    red = trimesh.creation.icosphere(subdivisions=2, radius=0.15)
    red.visual.face_colors = [255, 0, 0, 255]
    grey.visual.face_colors = [150, 150, 150, 255]
    k = intrinsics(137)
    rt = look_at(np.array([0.0, 0.0, 3.0]))
    for offset, axis, sign in (([0, 0.5, 0], 0, -1), ([0.5, 0, 0], 1, 1)):
        mesh = trimesh.util.concatenate([grey.copy(), red.copy().apply_translation(offset)])
        image = Renderer(mesh, supersample=1).render(k, rt, 137).astype(int)
        red_px = np.argwhere((image[..., 0] > 120) & (image[..., 1] < 60))
        grey_px = np.argwhere((np.abs(image[..., 0] - image[..., 1]) < 10) & (image[..., 0] < 200))
        assert len(red_px) > 20
        assert sign * (red_px[:, axis].mean() - grey_px[:, axis].mean()) > 10
        uv, _ = project(np.array([offset], dtype=float), k, rt)
        centroid = red_px.mean(axis=0)[::-1] + 0.5  # (row, col) -> (u, v) at pixel centres
        assert np.abs(uv[0] - centroid).max() < 3.0


def test_renderer_uses_vertex_and_face_colours():
    box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    k, rt = intrinsics(64), look_at(np.array([1.0, 1.2, 1.5]))
    box.visual.vertex_colors = np.tile([0, 0, 255, 255], (len(box.vertices), 1))
    image = Renderer(box, supersample=1).render(k, rt, 64).astype(int)
    obj = image.min(axis=2) < 250
    assert obj.any() and (image[obj][:, 2] > image[obj][:, 0] + 50).all()
    plain = (
        Renderer(trimesh.creation.box(extents=(0.5, 0.5, 0.5)), supersample=1).render(k, rt, 64).astype(int)
    )
    corners = plain[[0, 0, -1, -1], [0, -1, 0, -1]]
    assert (corners == 255).all()  # white background
