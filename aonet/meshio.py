"""Mesh files: strict reading (`load_mesh`, `read_off`), ONet's OFF writer (`write_off`) and the export formats
(`export_mesh`). A file that is cut short, points at vertices it does not have or holds non-finite coordinates
is an error naming the file and the problem (`MeshFileError.kind`), never a silently different mesh.

OFF is parsed here (numpy for the usual all-triangle file, a line-by-line reader for polygons, colours and the
COFF/NOFF variants; polygons are split as trimesh splits them); other formats go through trimesh and get the
same checks on the arrays it returns.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from aonet.errors import AonetError
from aonet.fileio import atomic_write_bytes

MESH_EXTENSIONS = (".off", ".ply", ".obj", ".stl", ".glb", ".gltf")
"""File suffixes that `load_mesh` reads (any case): OFF by the strict parser here, the others through trimesh (an
.obj's materials and a .gltf's buffers are looked up beside the file). The order is the preference of
`aonet.evaluate.find_mesh` when one shape has several files (ONet's .off first)."""

MESH_FORMATS = ("obj", "ply", "off", "glb", "stl")
"""Formats that `export_mesh` writes (a .gltf needs side files, so it is read but not written)."""

MeshProblem = Literal["unreadable", "truncated", "bad_index", "non_finite", "out_of_range"]

_OFF_HEADER = re.compile(r"^(ST)?C?N?OFF$", re.IGNORECASE)  # [ST][C][N]OFF; the 4D / nD variants are refused


_LABELS = {
    "unreadable": "unreadable",
    "truncated": "truncated",
    "bad_index": "bad face index",
    "non_finite": "non-finite coordinates",
    "out_of_range": "coordinates out of range",
}


class MeshFileError(AonetError):
    """A mesh file that cannot be used as it is; `kind` names the problem, the message says where.

    kinds: "unreadable" (I/O error, not the format, malformed), "truncated" (fewer vertices / faces than the
    header announces), "bad_index" (a face index < 0, >= the vertex count, or not an integer), "non_finite"
    (NaN / inf coordinates), "out_of_range" (a coordinate beyond the bound the caller allows).
    """

    def __init__(self, path: str | os.PathLike, kind: MeshProblem, detail: str):
        super().__init__(f"{path}: {_LABELS[kind]} ({detail})")
        self.path, self.kind, self.detail = str(path), kind, detail

    @property
    def reason(self) -> str:
        """The message without the file name: "<problem> (<detail>)", for lists that name the file already."""
        return f"{_LABELS[self.kind]} ({self.detail})"


def _int_tokens(tokens: list[str], path: str, what: str) -> list[int]:
    try:
        return [int(t) for t in tokens]
    except ValueError:
        raise MeshFileError(
            path, "unreadable", f"{what}: expected integers, got {' '.join(tokens)!r}"
        ) from None


def _check_arrays(vertices: np.ndarray, faces: np.ndarray, path: str) -> None:
    """Face indices in [0, V) and finite vertices, else MeshFileError."""
    if len(faces):
        low, high = int(faces.min()), int(faces.max())
        if low < 0 or high >= len(vertices):
            bad = low if low < 0 else high
            raise MeshFileError(path, "bad_index", f"index {bad}, {len(vertices)} vertices")
    finite = np.isfinite(vertices)
    if not finite.all():
        raise MeshFileError(
            path,
            "non_finite",
            f"NaN or inf in {int((~finite.all(axis=1)).sum())} of {len(vertices)} vertices",
        )


def parse_off(text: str, path: str | os.PathLike = "<OFF>") -> tuple[np.ndarray, np.ndarray]:
    """Parse ASCII OFF text strictly.

    The header keyword ([ST][C][N]OFF) is followed by the vertex, face and edge counts (on its line or the next;
    the edge count may be left out); then one vertex per line (the first three numbers are x y z, any further
    ones are colours / normals / texture coordinates) and one face per line ("k i_1 ... i_k", then optional
    colour values). Comments (#) and blank lines are ignored. Faces of more than three vertices are split as
    trimesh splits them (quads into (0, 1, 2), (2, 3, 0), larger polygons into fans; triangles first).

    Args:
        text: the file's contents; path: named in errors.

    Returns:
        vertices (V, 3) float64, faces (F, 3) int64 (F may be 0).

    Raises:
        MeshFileError: kind "unreadable" (no OFF header, malformed counts or lines, data after the last face),
            "truncated" (fewer vertex or face lines than the header announces), "bad_index", "non_finite".
    """
    path = str(path)
    if "#" in text:
        text = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    head = text.split(None, 1)
    if not head or not _OFF_HEADER.match(head[0]):
        detail = f"not an OFF file: starts with {head[0][:20]!r}" if head else "empty file"
        raise MeshFileError(path, "unreadable", detail)
    if (
        head[0].upper() == "OFF"
    ):  # fast path: an all-triangle file is 3 V + 4 F numbers, each face starting with 3
        mesh = _parse_triangles(text)
        if mesh is not None:
            _check_arrays(*mesh, path)
            return mesh
    # line by line: polygons, per-face colours, variants, and every malformed file (for a precise error)
    n_vertices, vertex_lines, face_lines = _off_sections(head[1] if len(head) > 1 else "", path)
    vertices = _off_vertices(vertex_lines, path)
    polygons = _off_polygons(face_lines, n_vertices, path)
    if polygons and all(len(p) == 3 for p in polygons):
        faces = np.array(polygons, dtype=np.int64)
    else:
        from trimesh.geometry import triangulate_quads

        faces = np.asarray(triangulate_quads(polygons), dtype=np.int64).reshape(-1, 3)
    _check_arrays(vertices, faces, path)
    return vertices, faces


def _off_sections(body_text: str, path: str) -> tuple[int, list[list[str]], list[list[str]]]:
    """(vertex count, vertex lines, face lines) as token lists, from the OFF text after its keyword."""
    lines = [tokens for tokens in (line.split() for line in body_text.splitlines()) if tokens]
    if not lines:
        raise MeshFileError(path, "truncated", "no vertex and face counts after the header")
    counts = _int_tokens(lines[0][:3], path, "counts line")
    if len(counts) < 2 or min(counts) < 0:
        raise MeshFileError(
            path, "unreadable", f"counts line: expected 'vertices faces edges', got {lines[0]}"
        )
    n_vertices, n_faces = counts[0], counts[1]
    body = lines[1:]
    if len(body) < n_vertices:
        raise MeshFileError(path, "truncated", f"{len(body)} of {n_vertices} vertex lines")
    if len(body) < n_vertices + n_faces:
        raise MeshFileError(path, "truncated", f"{len(body) - n_vertices} of {n_faces} face lines")
    if len(body) > n_vertices + n_faces:
        raise MeshFileError(path, "unreadable", f"{len(body) - n_vertices - n_faces} lines after the {n_faces} "
                                                "faces its header announces")  # fmt: skip
    return n_vertices, body[:n_vertices], body[n_vertices:]


def _off_vertices(lines: list[list[str]], path: str) -> np.ndarray:
    """(V, 3) float64 from the first three numbers of each vertex line."""
    try:
        vertices = np.array([tokens[:3] for tokens in lines], dtype=np.float64)
    except ValueError:
        bad = next(i for i, t in enumerate(lines) if len(t) < 3 or not _all_float(t[:3]))
        raise MeshFileError(
            path, "unreadable", f"vertex {bad}: expected x y z, got {' '.join(lines[bad])!r}"
        ) from None
    return vertices.reshape(len(lines), 3)


def _off_polygons(lines: list[list[str]], n_vertices: int, path: str) -> list[list[int]]:
    """The vertex indices of each face line ("k i_1 ... i_k [colour]"), checked against the vertex count."""
    polygons: list[list[int]] = []
    for i, tokens in enumerate(lines):
        size = _int_tokens(tokens[:1], path, f"face {i}")[0]
        if size < 3 or len(tokens) < 1 + size:
            raise MeshFileError(
                path, "unreadable", f"face {i}: {' '.join(tokens)!r} is not 'k i_1 ... i_k', k >= 3"
            )
        indices = tokens[1 : 1 + size]
        if not all(re.fullmatch(r"[+-]?\d+", t) for t in indices):
            raise MeshFileError(path, "bad_index", f"face {i}: non-integer index in {' '.join(tokens)!r}")
        polygons.append([int(t) for t in indices])
    for polygon in polygons:  # before splitting, which would carry a bad index into other triangles
        if min(polygon) < 0 or max(polygon) >= n_vertices:
            bad = min(polygon) if min(polygon) < 0 else max(polygon)
            raise MeshFileError(path, "bad_index", f"index {bad}, {n_vertices} vertices")
    return polygons


def _parse_triangles(text: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices, faces) of a plain all-triangle OFF with its three counts, parsed by numpy; None otherwise."""
    tokens = text.split(None, 4)  # keyword, V, F, E, the rest
    if len(tokens) < 4 or not all(t.isdigit() for t in tokens[1:4]):
        return None
    n_vertices, n_faces = int(tokens[1]), int(tokens[2])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy stops at the first non-number, with a warning
            numbers = np.fromstring(tokens[4], sep=" ") if len(tokens) > 4 else np.zeros(0)
    except (ValueError, DeprecationWarning):
        return None
    if len(numbers) != 3 * n_vertices + 4 * n_faces:
        return None
    face_numbers = numbers[3 * n_vertices :].reshape(n_faces, 4)
    faces = face_numbers[:, 1:].astype(np.int64)
    if not (np.all(face_numbers[:, 0] == 3) and np.array_equal(faces, face_numbers[:, 1:])):
        return None  # polygons, colours or non-integer indices: the line reader says which
    return numbers[: 3 * n_vertices].reshape(n_vertices, 3), faces


def _all_float(tokens: list[str]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise MeshFileError(path, "unreadable", "no such file") from None
    except OSError as exc:
        raise MeshFileError(path, "unreadable", exc.strerror or str(exc)) from exc


def _off_mesh(data: bytes, path: Path) -> trimesh.Trimesh:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise MeshFileError(
            path, "unreadable", f"not ASCII OFF (byte {exc.start}); binary OFF is not read"
        ) from None
    vertices, faces = parse_off(text, path)
    return trimesh.Trimesh(vertices, faces, process=False)


def _trimesh_mesh(data: bytes, path: Path) -> trimesh.Trimesh:
    """A non-OFF file through trimesh (scenes flattened, nothing merged), with side files found beside `path`."""
    import io

    from trimesh.resolvers import FilePathResolver

    try:
        mesh = trimesh.load(io.BytesIO(data), file_type=path.suffix.lower().lstrip("."), force="mesh",
                            process=False, resolver=FilePathResolver(str(path.absolute())))  # fmt: skip
    except Exception as exc:  # noqa: BLE001 — trimesh raises many kinds for corrupt files
        raise MeshFileError(path, "unreadable", f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshFileError(path, "unreadable", f"no triangle mesh in it ({type(mesh).__name__})")
    vertices = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    _check_arrays(vertices, faces, str(path))
    return mesh


def read_off(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read an OFF file strictly (`parse_off`) into an unprocessed trimesh (no merging or reordering).

    Raises:
        MeshFileError naming the file and the problem (an OS error reading it: kind "unreadable").
    """
    path = Path(path)
    return _off_mesh(_read_bytes(path), path)


def load_mesh(
    path: str | os.PathLike,
    data: bytes | None = None,
    *,
    up: Literal["y", "z"] = "y",
    max_abs_coordinate: float | None = None,
) -> trimesh.Trimesh:
    """Read a mesh file strictly, unprocessed (vertices and faces as stored: no merging, no reorientation).

    The one mesh reader of the package: the dataset builder reads its input meshes with it, evaluation its
    predictions. A file without faces is returned as it is (evaluation scores it as an empty prediction, the
    builder refuses it with `aonet.data.build.check_mesh`).

    Args:
        path: the file; its suffix picks the format (`MESH_EXTENSIONS`). data: its bytes when already read.
        up: the file's up axis; "z" rotates +z to +y (ShapeNet's up), after the checks.
        max_abs_coordinate: refuse a vertex with a larger |coordinate| (kind "out_of_range"); None: no bound.

    Returns:
        trimesh.Trimesh (V, 3) float64 vertices, (F, 3) faces, F possibly 0; colours / textures kept for the
        trimesh formats.

    Raises:
        MeshFileError naming the file: kind "unreadable" (no such file, an OS error, not the format, malformed,
            anything trimesh refuses), "truncated", "bad_index", "non_finite" (see `parse_off`), "out_of_range".
    """
    path = Path(path)
    if data is None:
        data = _read_bytes(path)
    mesh = _off_mesh(data, path) if path.suffix.lower() == ".off" else _trimesh_mesh(data, path)
    if max_abs_coordinate is not None:
        check_coordinates(mesh, max_abs_coordinate, path)
    if up == "z":
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1.0, 0.0, 0.0]))
    return mesh


def check_coordinates(mesh: trimesh.Trimesh, bound: float, path: str | os.PathLike) -> None:
    """Raise MeshFileError "out_of_range" when a vertex has |coordinate| > bound (see metrics.MAX_ABS_COORDINATE)."""
    vertices = np.asarray(mesh.vertices)
    if len(vertices):
        largest = float(np.abs(vertices).max())
        if not largest <= bound:
            raise MeshFileError(
                path, "out_of_range", f"|coordinate| up to {largest:.3g}, more than {bound:g}"
            )


# --------------------------------------------------------------------------------------------------- writing
def write_off(mesh: trimesh.Trimesh, path: str | os.PathLike) -> None:
    """Write a triangle mesh (possibly empty) atomically as ASCII OFF (ONet's format), vertices with 7
    significant digits (~1e-7 in the normalised frame)."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    lines = [f"OFF\n{len(vertices)} {len(faces)} 0\n"]
    if len(vertices):
        lines.append(("%.7g %.7g %.7g\n" * len(vertices)) % tuple(vertices.ravel()))
    if len(faces):
        lines.append(("3 %d %d %d\n" * len(faces)) % tuple(faces.ravel()))
    atomic_write_bytes(path, "".join(lines).encode())  # a crash never leaves a half-written mesh


def write_obj(mesh: trimesh.Trimesh, path: str | os.PathLike) -> None:
    """Write a triangle mesh atomically as Wavefront OBJ: `v x y z` lines with 8 decimals (trimesh's own OBJ
    precision) and 1-based `f a b c` lines, nothing else. One formatting call per block instead of trimesh's
    per-array string conversion: 0.3-0.4 s instead of 0.6-1.3 s for MISE's 132k faces, a visible part of a cold
    one-image `aonet reconstruct` (BENCHMARKS.md "Cold start")."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64) + 1
    text = [f"# aonet: {len(vertices)} vertices, {len(faces)} faces\n"]
    text.append(("v %.8f %.8f %.8f\n" * len(vertices)) % tuple(vertices.ravel()))
    text.append(("f %d %d %d\n" * len(faces)) % tuple(faces.ravel()))
    atomic_write_bytes(path, "".join(text).encode())


def export_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike, file_type: str | None = None) -> Path:
    """Write a non-empty mesh atomically in one of `MESH_FORMATS` (from the suffix unless `file_type` is given);
    OFF and OBJ through `write_off` / `write_obj`, the others through trimesh.

    Returns:
        the path written.

    Raises:
        AonetError: an unknown format, or a mesh without faces (the message suggests what to change).
    """
    path = Path(path)
    file_type = (file_type or path.suffix.lstrip(".")).lower()
    if file_type not in MESH_FORMATS:
        raise AonetError(f"{path}: mesh format must be one of {', '.join(MESH_FORMATS)}, got {file_type!r}")
    if len(mesh.faces) == 0:
        raise AonetError(
            f"{path.name}: the mesh is empty (no point is occupied at this threshold; "
            "try a lower --threshold or check the image framing)"
        )
    if file_type in ("off", "obj"):
        (write_off if file_type == "off" else write_obj)(mesh, path)
        return path
    data = mesh.export(file_type=file_type)
    atomic_write_bytes(path, data.encode() if isinstance(data, str) else data)
    return path
