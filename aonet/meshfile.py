"""Read predicted mesh files strictly: a file that is cut short, points at vertices it does not have or holds
non-finite coordinates is an error with a name (`MeshFileError.kind`), never a silently different mesh.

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

MeshProblem = Literal["unreadable", "truncated", "bad_index", "non_finite", "out_of_range"]

_OFF_HEADER = re.compile(r"^(ST)?C?N?OFF$", re.IGNORECASE)  # [ST][C][N]OFF; the 4D / nD variants are refused


_LABELS = {"unreadable": "unreadable", "truncated": "truncated", "bad_index": "bad face index",
           "non_finite": "non-finite coordinates", "out_of_range": "coordinates out of range"}


class MeshFileError(AonetError):
    """A mesh file that cannot be used as it is; `kind` names the problem, the message says where.

    kinds: "unreadable" (I/O error, not the format, malformed), "truncated" (fewer vertices / faces than the
    header announces), "bad_index" (a face index < 0, >= the vertex count, or not an integer), "non_finite"
    (NaN / inf coordinates), "out_of_range" (a coordinate beyond the bound the caller allows).
    """

    def __init__(self, path: str | os.PathLike, kind: MeshProblem, detail: str):
        super().__init__(f"{path}: {_LABELS[kind]} ({detail})")
        self.path, self.kind, self.detail = str(path), kind, detail


def _int_tokens(tokens: list[str], path: str, what: str) -> list[int]:
    try:
        return [int(t) for t in tokens]
    except ValueError:
        raise MeshFileError(path, "unreadable", f"{what}: expected integers, got {' '.join(tokens)!r}") from None


def _check_arrays(vertices: np.ndarray, faces: np.ndarray, path: str) -> None:
    """Face indices in [0, V) and finite vertices, else MeshFileError."""
    if len(faces):
        low, high = int(faces.min()), int(faces.max())
        if low < 0 or high >= len(vertices):
            bad = low if low < 0 else high
            raise MeshFileError(path, "bad_index", f"index {bad}, {len(vertices)} vertices")
    finite = np.isfinite(vertices)
    if not finite.all():
        raise MeshFileError(path, "non_finite", f"NaN or inf in {int((~finite.all(axis=1)).sum())} of {len(vertices)} vertices")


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
    if head[0].upper() == "OFF":  # fast path: an all-triangle file is 3 V + 4 F numbers, each face starting with 3
        mesh = _parse_triangles(text)
        if mesh is not None:
            _check_arrays(*mesh, path)
            return mesh
    lines = [line.split() for line in head[1].splitlines()] if len(head) > 1 else []
    lines = [tokens for tokens in lines if tokens]
    if not lines:
        raise MeshFileError(path, "truncated", "no vertex and face counts after the header")
    counts = _int_tokens(lines[0][:3], path, "counts line")
    if len(counts) < 2 or min(counts) < 0:
        raise MeshFileError(path, "unreadable", f"counts line: expected 'vertices faces edges', got {lines[0]}")
    n_vertices, n_faces = counts[0], counts[1]
    body = lines[1:]

    # line by line: polygons, per-face colours, variants, and every malformed file (for a precise error)
    if len(body) < n_vertices:
        raise MeshFileError(path, "truncated", f"{len(body)} of {n_vertices} vertex lines")
    if len(body) < n_vertices + n_faces:
        raise MeshFileError(path, "truncated", f"{len(body) - n_vertices} of {n_faces} face lines")
    if len(body) > n_vertices + n_faces:
        raise MeshFileError(path, "unreadable", f"{len(body) - n_vertices - n_faces} lines after the {n_faces} "
                                                "faces its header announces")  # fmt: skip
    try:
        vertices = np.array([tokens[:3] for tokens in body[:n_vertices]], dtype=np.float64)
    except ValueError:
        bad = next(i for i, t in enumerate(body[:n_vertices]) if len(t) < 3 or not _all_float(t[:3]))
        raise MeshFileError(path, "unreadable", f"vertex {bad}: expected x y z, got {' '.join(body[bad])!r}") from None
    vertices = vertices.reshape(n_vertices, 3)
    polygons: list[list[int]] = []
    for i, tokens in enumerate(body[n_vertices:]):
        size = _int_tokens(tokens[:1], path, f"face {i}")[0]
        if size < 3 or len(tokens) < 1 + size:
            raise MeshFileError(path, "unreadable", f"face {i}: {' '.join(tokens)!r} is not 'k i_1 ... i_k', k >= 3")
        indices = tokens[1 : 1 + size]
        if not all(re.fullmatch(r"[+-]?\d+", t) for t in indices):
            raise MeshFileError(path, "bad_index", f"face {i}: non-integer index in {' '.join(tokens)!r}")
        polygons.append([int(t) for t in indices])
    for polygon in polygons:  # before splitting, which would carry a bad index into other triangles
        if min(polygon) < 0 or max(polygon) >= n_vertices:
            bad = min(polygon) if min(polygon) < 0 else max(polygon)
            raise MeshFileError(path, "bad_index", f"index {bad}, {n_vertices} vertices")
    if polygons and all(len(p) == 3 for p in polygons):
        faces = np.array(polygons, dtype=np.int64)
    else:
        from trimesh.geometry import triangulate_quads

        faces = np.asarray(triangulate_quads(polygons), dtype=np.int64).reshape(-1, 3)
    _check_arrays(vertices, faces, path)
    return vertices, faces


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
    except OSError as exc:
        raise MeshFileError(path, "unreadable", exc.strerror or str(exc)) from exc


def _off_mesh(data: bytes, path: Path) -> trimesh.Trimesh:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise MeshFileError(path, "unreadable", f"not ASCII OFF (byte {exc.start}); binary OFF is not read") from None
    vertices, faces = parse_off(text, path)
    return trimesh.Trimesh(vertices, faces, process=False)


def read_off(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read an OFF file strictly (`parse_off`) into an unprocessed trimesh (no merging or reordering).

    Raises:
        MeshFileError naming the file and the problem (an OS error reading it: kind "unreadable").
    """
    path = Path(path)
    return _off_mesh(_read_bytes(path), path)


def read_mesh(path: str | os.PathLike, data: bytes | None = None) -> trimesh.Trimesh:
    """Read a mesh file (OFF strictly; .ply / .obj / .stl / .glb through trimesh) and check its arrays.

    Args:
        path: the file (its suffix picks the format); data: its bytes when already read.

    Returns:
        unprocessed trimesh.Trimesh, possibly without faces.

    Raises:
        MeshFileError: kinds as in `parse_off`; for trimesh formats, whatever trimesh refuses is "unreadable".
    """
    path = Path(path)
    if data is None:
        data = _read_bytes(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix == "off":
        return _off_mesh(data, path)
    import io

    try:
        mesh = trimesh.load(io.BytesIO(data), file_type=suffix, force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 — trimesh raises many kinds for corrupt files
        raise MeshFileError(path, "unreadable", f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshFileError(path, "unreadable", f"no triangle mesh in it ({type(mesh).__name__})")
    vertices = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    _check_arrays(vertices, faces, str(path))
    return mesh


def check_coordinates(mesh: trimesh.Trimesh, bound: float, path: str | os.PathLike) -> None:
    """Raise MeshFileError "out_of_range" when a vertex has |coordinate| > bound (see metrics.MAX_ABS_COORDINATE)."""
    vertices = np.asarray(mesh.vertices)
    if len(vertices):
        largest = float(np.abs(vertices).max())
        if not largest <= bound:
            raise MeshFileError(path, "out_of_range", f"|coordinate| up to {largest:.3g}, more than {bound:g}")
