"""Choy-style views of a mesh by embree ray casting (trimesh + embreex): no OpenGL, no display.

Camera convention of the `cameras.npz` we write (K in pixels of the 137 px image, as ONet's ``fix_K_camera``
expects of its release; the axes below are ours, proven by the silhouette test in tests/test_data_render.py):
- camera frame is OpenCV's: x to the image's right, y down the image, z along the viewing direction;
- a point X maps to the camera frame as ``R @ X + t`` with ``world_mat = [R | t]`` (3x4), then to pixels as
  ``z * (u, v, 1) = K @ (R @ X + t)`` with ``camera_mat = K = [[f, 0, c], [0, f, c], [0, 0, 1]]``;
- (u, v) are continuous pixel coordinates with the origin at the top-left corner of the image: u grows along
  columns (rightwards), v along rows (downwards), so pixel ``image[i, j]`` covers u in [j, j+1), v in [i, i+1)
  and its centre is (j + 0.5, i + 0.5). For 137 px, f = 35/32 * 137 = 149.84 px and c = 68.5 px (Choy et
  al.'s 35 mm lens on a 32 mm sensor: a 49.1 degree field of view).
Scenes are Y-up (ShapeNet's convention): cameras orbit the origin at an elevation above the xz-plane.
Frames: the renderer works in the normalised object frame; `cameras.npz` stores world_mat for the input mesh's
frame like ONet's release, and `normalized_world_mat` / `input_frame_world_mat` convert between the two.
"""

from __future__ import annotations

import numpy as np
import trimesh

#: folder of the views and cameras.npz inside a model folder (ONet's name)
IMAGE_DIR = "img_choy2016"
#: focal length over image size of Choy et al.'s renders (35 mm lens, 32 mm sensor)
FOCAL_PER_PIXEL = 35.0 / 32.0
#: default mesh colour (RGB in [0, 1]) when the mesh has none of its own
NEUTRAL_COLOR = (0.72, 0.72, 0.75)

# Lights, given in the camera frame as unit directions *towards* the light: a headlight and a key light from
# the upper left; brightness = AMBIENT + sum(weight * max(0, n . l)), capped at 1.
_AMBIENT = 0.25
_LIGHTS_CAM = (
    (np.array([0.0, 0.0, -1.0]), 0.45),
    (np.array([-0.45, -0.75, -0.5]) / np.linalg.norm([-0.45, -0.75, -0.5]), 0.4),
)


def intrinsics(img_size: int = 137) -> np.ndarray:
    """Choy et al.'s pinhole intrinsics for a square image of `img_size` pixels.

    Returns:
        K: (3, 3) float64, ``[[f, 0, c], [0, f, c], [0, 0, 1]]`` with f = 35/32 * img_size and c = img_size / 2
        (149.84 and 68.5 for 137 px).
    """
    f = FOCAL_PER_PIXEL * img_size
    c = img_size / 2.0
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray | None = None, up: np.ndarray | None = None) -> np.ndarray:
    """World-to-camera extrinsics of a camera at `eye` looking at `target` with `up` pointing up in the image.

    Args:
        eye: (3,) camera centre in world coordinates.
        target: (3,) point at the image centre; default the origin.
        up: (3,) world direction that appears upwards (towards smaller v); default +Y.

    Returns:
        world_mat: (3, 4) float64 ``[R | t]`` in the OpenCV camera frame (x right, y down, z forward).
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.zeros(3) if target is None else np.asarray(target, dtype=np.float64)
    up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    return np.concatenate([rotation, (-rotation @ eye)[:, None]], axis=1)


def choy_cameras(
    n_views: int,
    radius: float,
    rng: np.random.Generator,
    img_size: int = 137,
    elevation_deg: tuple[float, float] = (25.0, 30.0),
    distance_factor: tuple[float, float] = (1.0, 1.1),
) -> tuple[np.ndarray, np.ndarray]:
    """Random cameras like Choy et al.'s: uniform azimuth, elevation 25-30 degrees, looking at the origin.

    The distance puts a sphere of `radius` about the origin (the object's bounding sphere) just inside the
    field of view, times a random factor in `distance_factor`, so objects fill the frame similarly.

    Args:
        n_views: number of cameras V.
        radius: bounding-sphere radius of the object about the origin (world units).
        rng: source of the random azimuths, elevations and distances.
        img_size: image size the intrinsics are for.
        elevation_deg: (low, high) elevation range in degrees above the xz-plane.
        distance_factor: (low, high) multiplier of the just-fitting distance.

    Returns:
        camera_mats: (V, 3, 3) float64 intrinsics K; world_mats: (V, 3, 4) float64 extrinsics [R | t].
    """
    half_fov = np.arctan(0.5 / FOCAL_PER_PIXEL)
    azimuth = rng.uniform(0.0, 2.0 * np.pi, n_views)
    elevation = np.deg2rad(rng.uniform(*elevation_deg, n_views))
    distance = radius / np.sin(half_fov) * rng.uniform(*distance_factor, n_views)
    eyes = distance[:, None] * np.stack(
        [np.cos(elevation) * np.sin(azimuth), np.sin(elevation), np.cos(elevation) * np.cos(azimuth)], axis=1
    )
    world_mats = np.stack([look_at(eye) for eye in eyes]) if n_views else np.zeros((0, 3, 4))
    camera_mats = np.repeat(intrinsics(img_size)[None], n_views, axis=0)
    return camera_mats, world_mats


def project(
    points: np.ndarray, camera_mat: np.ndarray, world_mat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to pixel coordinates, ``z * (u, v, 1) = K (R X + t)``.

    Args:
        points: (N, 3) world points.
        camera_mat: (3, 3) K. world_mat: (3, 4) [R | t].

    Returns:
        uv: (N, 2) pixel coordinates (u along columns, v along rows, origin at the image's top-left corner);
        depth: (N,) z in the camera frame (positive in front of the camera).
    """
    cam = points @ world_mat[:, :3].T + world_mat[:, 3]
    pix = cam @ camera_mat.T
    return pix[:, :2] / pix[:, 2:3], cam[:, 2]


def normalized_world_mat(world_mat: np.ndarray, loc: np.ndarray, scale: float) -> np.ndarray:
    """Extrinsics acting on input-frame points -> the same camera acting on normalised-frame points.

    With ``x_in = x_norm * scale + loc``: ``R x_in + t = scale * (R x_norm + (t + R loc) / scale)``, so the
    result ``[R | (t + R loc) / scale]`` projects normalised points exactly where ``[R | t]`` projects input
    points, keeps R a rotation, and gives depths in normalised units. It equals ONet's ``fix_Rt_camera``
    (``[R * scale | t + R loc]``) up to the factor `scale`, which the perspective division cancels.

    Args:
        world_mat: (3, 4) [R | t] acting on input-frame points. loc: (3,). scale: scalar > 0.

    Returns:
        (3, 4) float64 [R | (t + R loc) / scale] acting on normalised-frame points (the frame of points.npz).
    """
    rotation, t = (
        np.asarray(world_mat, dtype=np.float64)[:, :3],
        np.asarray(world_mat, dtype=np.float64)[:, 3],
    )
    return np.concatenate(
        [rotation, ((t + rotation @ np.asarray(loc, dtype=np.float64)) / scale)[:, None]], axis=1
    )


def input_frame_world_mat(world_mat: np.ndarray, loc: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of `normalized_world_mat`: [R | t] for normalised points -> [R | scale t - R loc] for input points."""
    rotation, t = (
        np.asarray(world_mat, dtype=np.float64)[:, :3],
        np.asarray(world_mat, dtype=np.float64)[:, 3],
    )
    return np.concatenate(
        [rotation, (scale * t - rotation @ np.asarray(loc, dtype=np.float64))[:, None]], axis=1
    )


def _surface_colors(mesh: trimesh.Trimesh) -> tuple[str, np.ndarray]:
    """The mesh's own colours: ("face", (F, 3)) or ("vertex", (V, 3)) floats in [0, 1]; ("none", neutral)."""
    visual = mesh.visual
    try:
        kind = visual.kind
        if kind == "texture":
            visual = visual.to_color()
            kind = visual.kind
        if kind == "face":
            return "face", np.asarray(visual.face_colors, dtype=np.float64)[:, :3] / 255.0
        if kind == "vertex":
            return "vertex", np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
    except Exception:  # a broken material or texture is not worth failing a render for
        pass
    return "none", np.asarray(NEUTRAL_COLOR, dtype=np.float64)


class Renderer:
    """Ray-casting renderer for one mesh: builds the embree BVH once, then renders any number of views.

    Shading is Lambertian and two-sided (ShapeNet's face orientation is unreliable) with a headlight and a key
    light fixed to the camera, on a white background; colours are the mesh's face or vertex colours (textures
    are reduced to vertex colours) or `NEUTRAL_COLOR`. Supersampling s casts s x s rays per pixel and averages
    them (anti-aliased edges).
    """

    def __init__(self, mesh: trimesh.Trimesh, supersample: int = 2):
        self.mesh = mesh
        self.supersample = int(supersample)
        self._vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self._faces = np.asarray(mesh.faces, dtype=np.int64)
        self._normals = np.asarray(mesh.face_normals, dtype=np.float32)
        self._ray_cache: dict = {}
        self._color_kind, colors = _surface_colors(mesh)
        self._colors = colors.astype(np.float32)
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcore_scene.EmbreeScene()  # what trimesh's embree ray module wraps, minus its copies
        TriangleMesh(
            scene=self._scene,
            vertices=self._vertices.astype(np.float32),
            indices=self._faces.astype(np.int32),
        )

    def render(self, camera_mat: np.ndarray, world_mat: np.ndarray, img_size: int) -> np.ndarray:
        """Render one view.

        Args:
            camera_mat: (3, 3) K in pixels of an `img_size` image. world_mat: (3, 4) [R | t].
            img_size: output width = height in pixels.

        Returns:
            image: (img_size, img_size, 3) uint8 RGB, white where no surface is hit.
        """
        rotation, t = world_mat[:, :3], world_mat[:, 3]
        rays, pixel = self._camera_rays(camera_mat, img_size)
        dirs = rays @ rotation.astype(np.float32)  # rows R^T d_cam: world directions (n_rays, 3)
        eye = -rotation.T @ t
        origins = np.broadcast_to(eye.astype(np.float32), dirs.shape)
        tri = self._scene.run(np.ascontiguousarray(origins), dirs)  # (n_rays,) face index, -1 = miss
        hit = np.flatnonzero(tri >= 0)
        n_pix = img_size * img_size
        coverage = np.bincount(pixel[hit], minlength=n_pix)  # hit sub-rays per pixel
        image = np.repeat(((self.supersample**2 - coverage) / self.supersample**2)[:, None], 3, axis=1)
        if len(hit):
            faces, d = tri[hit], dirs[hit]
            normals = self._normals[faces]
            facing = np.einsum("ij,ij->i", normals, d)
            normals = normals * np.where(facing > 0, -1.0, 1.0).astype(np.float32)[:, None]  # two-sided
            lights = np.stack([rotation.T @ light for light, _ in _LIGHTS_CAM], axis=1).astype(np.float32)
            weights = np.array([w for _, w in _LIGHTS_CAM], dtype=np.float32)
            shade = np.minimum(_AMBIENT + np.clip(normals @ lights, 0.0, None) @ weights, 1.0)
            rgb = shade[:, None] * self._hit_colors(faces, eye, d)  # (n_hits, 3)
            for c in range(3):  # average the sub-rays of each pixel: background 1, hits their colour
                image[:, c] += (
                    np.bincount(pixel[hit], weights=rgb[:, c], minlength=n_pix) / self.supersample**2
                )
        image = image.reshape(img_size, img_size, 3)
        return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)

    def _camera_rays(self, camera_mat: np.ndarray, img_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Unit camera-frame rays through the sub-pixel centres, (n_rays, 3) float32, and each ray's pixel
        index (row-major, i * img_size + j) (n_rays,) int64."""
        key = (camera_mat.tobytes(), img_size)
        if key not in self._ray_cache:
            s = self.supersample
            sub = (np.arange(img_size * s) + 0.5) / s  # sub-pixel centres in pixel units
            u, v = np.meshgrid(sub, sub)  # u varies along columns, v along rows
            pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
            rays = pix @ np.linalg.inv(camera_mat).T
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            pixel = np.floor(v.ravel()).astype(np.int64) * img_size + np.floor(u.ravel()).astype(np.int64)
            self._ray_cache = {key: (rays.astype(np.float32), pixel)}
        return self._ray_cache[key]

    def _hit_colors(self, tri: np.ndarray, eye: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """(H, 3) base colour at each hit: per face, barycentric vertex colours, or the neutral colour."""
        if self._color_kind == "face":
            return self._colors[tri]
        if self._color_kind == "vertex":
            dirs = dirs.astype(np.float64)
            corners = self._vertices[self._faces[tri]]  # (H, 3, 3)
            normals = self._normals[tri].astype(np.float64)
            denom = np.einsum("ij,ij->i", dirs, normals)
            denom = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
            dist = np.einsum("ij,ij->i", corners[:, 0] - eye, normals) / denom
            points = eye + dist[:, None] * dirs
            bary = trimesh.triangles.points_to_barycentric(corners, points)
            bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)
            bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
            return np.einsum("ij,ijk->ik", bary, self._colors[self._faces[tri]])
        return np.broadcast_to(self._colors, (len(tri), 3))


def render_views(
    mesh: trimesh.Trimesh,
    camera_mats: np.ndarray,
    world_mats: np.ndarray,
    img_size: int = 137,
    supersample: int = 2,
) -> np.ndarray:
    """Render V views of `mesh` (see `Renderer`).

    Args:
        mesh: the mesh in world coordinates.
        camera_mats: (V, 3, 3) intrinsics. world_mats: (V, 3, 4) extrinsics (module docstring convention).
        img_size: width = height of each image in pixels.
        supersample: rays per pixel along each axis.

    Returns:
        images: (V, img_size, img_size, 3) uint8 RGB on white.
    """
    renderer = Renderer(mesh, supersample=supersample)
    out = np.empty((len(camera_mats), img_size, img_size, 3), dtype=np.uint8)
    for i, (k, rt) in enumerate(zip(camera_mats, world_mats, strict=True)):
        out[i] = renderer.render(k, rt, img_size)
    return out
