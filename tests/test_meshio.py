"""Strict mesh reading and writing (aonet.meshio): what it accepts equals what the previous reader and trimesh
read; what it refuses (cut files, bad indices, non-finite coordinates) is refused with the problem named."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from aonet.meshio import MeshFileError, load_mesh, parse_off, read_off, write_off

TRIANGLE = "0 0 0\n1 0 0\n0 1 0\n"


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=0.4)  # 642 vertices, 1280 faces


def test_reads_what_write_off_and_trimesh_write(sphere, tmp_path):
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
    write_off(sphere, tmp_path / "a.off")
    data = (tmp_path / "a.off").read_bytes()
    last_line_start = data.rstrip(b"\n").rfind(b"\n") + 1
    for cut in range(10, last_line_start, 97):
        with pytest.raises(MeshFileError) as info:
            parse_off(data[:cut].decode())
        assert info.value.kind in ("truncated", "unreadable"), (cut, info.value)
    assert len(parse_off(data[: len(data) - 1].decode())[1]) == len(
        sphere.faces
    )  # only the newline cut: same mesh


def test_other_formats_get_the_same_checks(sphere, tmp_path):
    sphere.export(tmp_path / "a.ply")
    assert np.array_equal(load_mesh(tmp_path / "a.ply").faces, sphere.faces)
    bad = trimesh.Trimesh(sphere.vertices.copy(), sphere.faces, process=False)
    bad.vertices[5] = np.nan
    bad.export(tmp_path / "nan.ply")
    with pytest.raises(MeshFileError) as info:
        load_mesh(tmp_path / "nan.ply")
    assert info.value.kind == "non_finite"
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(MeshFileError) as info:
        load_mesh(tmp_path / "junk.ply")
    assert info.value.kind == "unreadable"
    with pytest.raises(MeshFileError) as info:
        load_mesh(tmp_path / "missing.off")
    assert info.value.kind == "unreadable" and "missing.off" in str(info.value)


def test_off_round_trip(tmp_path):
    box = trimesh.creation.box(extents=(0.3, 0.2, 0.1))
    write_off(box, tmp_path / "a.off")
    back = read_off(tmp_path / "a.off")
    assert np.allclose(back.vertices, box.vertices, atol=1e-7) and np.array_equal(back.faces, box.faces)
    box.export(tmp_path / "b.off")  # trimesh's own writer
    assert np.array_equal(read_off(tmp_path / "b.off").faces, box.faces)
    (tmp_path / "quad.off").write_text("OFF\n# a comment\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    assert len(read_off(tmp_path / "quad.off").faces) == 2  # polygons go through trimesh
    write_off(trimesh.Trimesh(), tmp_path / "empty.off")
    assert len(read_off(tmp_path / "empty.off").faces) == 0


def test_export_off_is_write_off_and_formats_round_trip(sphere, tmp_path):
    """One OFF writer: export_mesh(..., "off") writes the bytes of write_off; every format it writes reads back."""
    from aonet.errors import AonetError
    from aonet.meshio import MESH_EXTENSIONS, MESH_FORMATS, export_mesh

    write_off(sphere, tmp_path / "a.off")
    assert export_mesh(sphere, tmp_path / "b.off").read_bytes() == (tmp_path / "a.off").read_bytes()
    assert set(f".{f}" for f in MESH_FORMATS) < set(MESH_EXTENSIONS)
    for fmt in MESH_FORMATS:
        back = load_mesh(export_mesh(sphere, tmp_path / f"m.{fmt}"))
        assert len(back.faces) == len(sphere.faces), fmt
        np.testing.assert_allclose(
            back.vertices[back.faces], sphere.vertices[sphere.faces], atol=1e-6
        )  # same triangles
    with pytest.raises(AonetError, match="empty"):
        export_mesh(trimesh.Trimesh(), tmp_path / "e.off")


def test_write_obj_reads_back_as_trimesh_writes_it(sphere, tmp_path):
    """aonet's OBJ writer and trimesh's: the same vertices (to 8 decimals) and faces, in the same order, read by
    trimesh's loader; the file holds only v/f lines after its comment."""
    from aonet.meshio import write_obj

    write_obj(sphere, tmp_path / "a.obj")
    (tmp_path / "b.obj").write_text(sphere.export(file_type="obj"))
    ours, theirs = (trimesh.load(tmp_path / n, process=False, force="mesh") for n in ("a.obj", "b.obj"))
    np.testing.assert_allclose(ours.vertices, theirs.vertices, atol=1e-8)
    np.testing.assert_allclose(ours.vertices, sphere.vertices, atol=5e-9)
    assert np.array_equal(ours.faces, theirs.faces) and np.array_equal(ours.faces, sphere.faces)
    lines = (tmp_path / "a.obj").read_text().splitlines()
    assert lines[0].startswith("#") and {ln[:2] for ln in lines[1:]} == {"v ", "f "}
    assert sum(ln.startswith("f ") for ln in lines) == len(sphere.faces)


def test_load_mesh_reads_every_listed_extension_and_the_up_axis(tmp_path):
    """Each suffix of MESH_EXTENSIONS is read (.gltf with its buffer files beside it), as trimesh reads the file."""
    from aonet.meshio import MESH_EXTENSIONS

    box = trimesh.creation.box(extents=(0.2, 0.4, 0.6))
    for ext in MESH_EXTENSIONS:
        box.export(tmp_path / f"b{ext}")
        ours = load_mesh(tmp_path / f"b{ext}")
        theirs = trimesh.load(tmp_path / f"b{ext}", force="mesh", process=False)
        assert np.array_equal(ours.vertices, theirs.vertices) and np.array_equal(ours.faces, theirs.faces), (
            ext
        )
    np.testing.assert_allclose(load_mesh(tmp_path / "b.off", up="z").extents, [0.2, 0.6, 0.4])  # z-up -> y-up


def test_load_mesh_errors_name_the_file(sphere, tmp_path):
    write_off(sphere, tmp_path / "ok.off")
    far = trimesh.Trimesh(sphere.vertices * 1e5, sphere.faces, process=False)
    write_off(far, tmp_path / "far.off")
    (tmp_path / "cut.off").write_bytes((tmp_path / "ok.off").read_bytes()[:500])
    (tmp_path / "folder.ply").mkdir()
    cases = {"missing.off": ("unreadable", "no such file"), "cut.off": ("truncated", "vertex lines"),
             "folder.ply": ("unreadable", ""), "far.off": ("out_of_range", "more than 10000")}  # fmt: skip
    for name, (kind, says) in cases.items():
        with pytest.raises(MeshFileError) as info:
            load_mesh(tmp_path / name, max_abs_coordinate=1e4)
        assert info.value.kind == kind and says in str(info.value), name
        assert (
            str(tmp_path / name) in str(info.value) and info.value.reason == str(info.value).split(": ", 1)[1]
        )
    assert len(load_mesh(tmp_path / "far.off").faces) == len(sphere.faces)  # no bound unless asked
    assert (
        len(load_mesh(tmp_path / "x.off", b"OFF\n0 0 0\n").faces) == 0
    )  # bytes already read; no faces is a mesh
