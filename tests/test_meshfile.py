"""Strict mesh reading (aonet.meshfile): what it accepts equals what the previous reader and trimesh read; what
it refuses (cut files, bad indices, non-finite coordinates) is refused with the problem named."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from aonet.meshfile import MeshFileError, parse_off, read_mesh, read_off

TRIANGLE = "0 0 0\n1 0 0\n0 1 0\n"


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=0.4)  # 642 vertices, 1280 faces


def test_reads_what_write_off_and_trimesh_write(sphere, tmp_path):
    from aonet.generate import write_off

    write_off(sphere, tmp_path / "a.off")
    ours = read_off(tmp_path / "a.off")
    assert np.allclose(ours.vertices, sphere.vertices, atol=1e-7) and np.array_equal(ours.faces, sphere.faces)
    sphere.export(tmp_path / "b.off")
    theirs = trimesh.load(tmp_path / "b.off", force="mesh", process=False)
    back = read_off(tmp_path / "b.off")
    assert np.array_equal(back.vertices, theirs.vertices) and np.array_equal(back.faces, theirs.faces)
    write_off(trimesh.Trimesh(), tmp_path / "empty.off")
    assert len(read_off(tmp_path / "empty.off").faces) == 0


@pytest.mark.parametrize("text", [
    "OFF\n# a comment\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n3 0 2 3\n",  # quad + triangle
    "OFF\n6 1 0\n0 0 0\n1 0 0\n2 1 0\n1 2 0\n0 2 0\n-1 1 0\n6 0 1 2 3 4 5\n",  # hexagon: fan
    "OFF\n3 1 0\n" + TRIANGLE + "3 0 1 2 255 0 0\n",  # per-face colour
    "COFF\n3 1 0\n0 0 0 9 9 9 1\n1 0 0 9 9 9 1\n0 1 0 9 9 9 1\n3 0 1 2\n",  # per-vertex colour
    "OFF 3 1 0\n" + TRIANGLE + "3 0 1 2\n",  # counts on the header line
    "OFF\n3 1\n" + TRIANGLE + "3 0 1 2\n",  # no edge count
])  # fmt: skip
def test_polygons_and_variants_as_trimesh_reads_them(text, tmp_path):
    path = tmp_path / "m.off"
    path.write_text(text)
    ours, theirs = read_off(path), trimesh.load(path, force="mesh", process=False)
    assert np.array_equal(ours.vertices, theirs.vertices) and np.array_equal(ours.faces, theirs.faces)


@pytest.mark.parametrize("text, kind, says", [
    ("OFF\n3 1 0\n0 0 0\n", "truncated", "1 of 3 vertex lines"),
    ("OFF\n3 2 0\n" + TRIANGLE + "3 0 1 2\n", "truncated", "1 of 2 face lines"),
    ("OFF\n", "truncated", "no vertex and face counts"),
    ("OFF\n3 1 0\n" + TRIANGLE + "3 0 1 -1\n", "bad_index", "index -1"),  # numpy would wrap around
    ("OFF\n3 1 0\n" + TRIANGLE + "3 0 1 3\n", "bad_index", "index 3, 3 vertices"),
    ("OFF\n4 1 0\n" + TRIANGLE + "0 0 1\n4 0 1 2 7\n", "bad_index", "index 7"),  # in a polygon
    ("OFF\n3 1 0\n" + TRIANGLE + "3 0 1.5 2\n", "bad_index", "non-integer"),
    ("OFF\n3 1 0\nnan 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "non_finite", "NaN or inf in 1 of 3"),
    ("OFF\n3 1 0\n0 inf 0\n1 0 0\n0 1 0\n3 0 1 2\n", "non_finite", "NaN or inf"),
    ("OFF\n3 1 0\n" + TRIANGLE + "3 0 1 2\n3 0 1 2\n", "unreadable", "1 lines after the 1 faces"),
    ("OFF\n3 1 0\n0 0\n1 0 0\n0 1 0\n0 0 1\n", "unreadable", "vertex 0"),
    ("OFF\nx y z\n", "unreadable", "counts line"),
    ("PLY\n", "unreadable", "not an OFF file"),
    ("", "unreadable", "empty file"),
])  # fmt: skip
def test_refuses_broken_files_naming_the_problem(text, kind, says, tmp_path):
    path = tmp_path / "bad.off"
    path.write_text(text)
    with pytest.raises(MeshFileError) as info:
        read_off(path)
    assert info.value.kind == kind and says in str(info.value) and str(path) in str(info.value)


def test_every_cut_of_a_file_is_detected_but_inside_its_last_number(sphere, tmp_path):
    """Cut at every 97th byte: truncated (or a malformed partial line), never a smaller valid mesh. The one cut
    that no reader can see is inside the last index of the last face (a shorter, valid number)."""
    from aonet.generate import write_off

    write_off(sphere, tmp_path / "a.off")
    data = (tmp_path / "a.off").read_bytes()
    last_line_start = data.rstrip(b"\n").rfind(b"\n") + 1
    for cut in range(10, last_line_start, 97):
        with pytest.raises(MeshFileError) as info:
            parse_off(data[:cut].decode())
        assert info.value.kind in ("truncated", "unreadable"), (cut, info.value)
    assert len(parse_off(data[: len(data) - 1].decode())[1]) == len(sphere.faces)  # only the newline cut: same mesh


def test_other_formats_get_the_same_checks(sphere, tmp_path):
    sphere.export(tmp_path / "a.ply")
    assert np.array_equal(read_mesh(tmp_path / "a.ply").faces, sphere.faces)
    bad = trimesh.Trimesh(sphere.vertices.copy(), sphere.faces, process=False)
    bad.vertices[5] = np.nan
    bad.export(tmp_path / "nan.ply")
    with pytest.raises(MeshFileError) as info:
        read_mesh(tmp_path / "nan.ply")
    assert info.value.kind == "non_finite"
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(MeshFileError) as info:
        read_mesh(tmp_path / "junk.ply")
    assert info.value.kind == "unreadable"
    with pytest.raises(MeshFileError) as info:
        read_mesh(tmp_path / "missing.off")
    assert info.value.kind == "unreadable" and "missing.off" in str(info.value)
