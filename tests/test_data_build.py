"""The dataset builder: mesh collections, bad meshes, resuming, sharding, the synthetic set and the CLI."""

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from aonet.cli import main
from aonet.data import (
    BuildSettings,
    ShapeNetDataset,
    build_dataset,
    build_synthetic,
    collect_meshes,
    split_models,
)
from aonet.data.build import check_mesh, parse_shard
from aonet.data.synthetic import FAMILIES, generate_shape
from aonet.errors import AonetError
from aonet.meshio import load_mesh

SMALL_SETTINGS = BuildSettings(n_views=2, img_size=64, n_points=2000, n_surface=1000)
SMALL = dict(settings=SMALL_SETTINGS, progress=False)


def write_meshes(folder: Path) -> None:
    """chair/ with 3 good meshes, lamp/ with one good mesh in a ShapeNetCore-v2-like subfolder, plus bad ones."""
    (folder / "chair").mkdir(parents=True)
    trimesh.creation.box(extents=(1.0, 2.0, 0.5)).export(folder / "chair" / "box.obj")
    trimesh.creation.icosphere(subdivisions=2).export(folder / "chair" / "ball.ply")
    trimesh.creation.cylinder(radius=0.3, height=1.0).export(folder / "chair" / "can.stl")
    nested = folder / "lamp" / "abc123" / "models"
    nested.mkdir(parents=True)
    trimesh.creation.cone(radius=0.5, height=1.0).export(nested / "model_normalized.obj")
    (folder / "chair" / "broken.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n"
    )
    (folder / "chair" / "empty.off").write_text("OFF\n0 0 0\n")
    (folder / "chair" / "flat.off").write_text("OFF\n3 1 0\n0 0 0\n1 1 1\n2 2 2\n3 0 1 2\n")
    (folder / "chair" / "nan.off").write_text("OFF\n3 1 0\n0 0 0\nnan 1 0\n0 0 1\n3 0 1 2\n")


@pytest.fixture()
def meshes(tmp_path) -> Path:
    write_meshes(tmp_path / "meshes")
    return tmp_path / "meshes"


def test_collect_meshes_folder_and_list(meshes, tmp_path):
    entries = {(c, m): p for c, m, p in collect_meshes(meshes)}
    assert set(entries) == {
        ("03001627", m) for m in ("box", "ball", "can", "broken", "empty", "flat", "nan")
    } | {("03636649", "abc123")}
    assert entries["03636649", "abc123"].name == "model_normalized.obj"
    listing = tmp_path / "list.txt"
    listing.write_text(f"# a comment\nmeshes/chair/box.obj\nmugs\t{meshes / 'chair' / 'ball.ply'}\n\n")
    assert collect_meshes(listing, category="misc") == [
        ("misc", "box", tmp_path / "meshes" / "chair" / "box.obj"),
        ("mugs", "ball", meshes / "chair" / "ball.ply"),
    ]
    with pytest.raises(FileNotFoundError, match="nowhere"):
        collect_meshes(tmp_path / "nowhere")
    (tmp_path / "dup.txt").write_text("a/x.obj\nb/x.obj\n")
    with pytest.raises(AonetError, match="used twice"):
        collect_meshes(tmp_path / "dup.txt")


def test_bad_meshes_are_named_and_skipped(meshes, tmp_path):
    out = tmp_path / "out"
    summary = build_dataset(meshes, out, **SMALL)
    assert summary.built == 4 and summary.total == 8
    reasons = {Path(source).name: reason for source, reason in summary.failed}
    assert set(reasons) == {"broken.ply", "empty.off", "flat.off", "nan.off"}
    assert reasons["broken.ply"].startswith("unreadable")
    assert reasons["empty.off"].startswith("empty")
    assert reasons["flat.off"].startswith("zero surface area")
    assert reasons["nan.off"].startswith("non-finite")
    report = summary.report()
    for name in reasons:
        assert name in report
    listed = sum(((out / "03001627" / f"{s}.lst").read_text().split() for s in ("train", "val", "test")), [])
    assert sorted(listed) == ["ball", "box", "can"]
    assert not [p for p in (out / "03001627").iterdir() if p.name.startswith(".tmp")]
    assert len(ShapeNetDataset(out, "train", categories=["chair"], img_size=32)) >= 1
    # normalisation is stored and invertible: the box's loc/scale map model.off back onto the input
    pts = np.load(out / "03001627" / "box" / "points.npz")
    assert float(pts["scale"]) == pytest.approx(2.0)
    frac = np.unpackbits(pts["occupancies"])[:2000].mean()
    assert abs(frac - 0.5 * 1 * 0.25 / 1.331) < 0.03


def test_load_mesh_errors_and_up_axis(tmp_path):
    with pytest.raises(AonetError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    box.export(tmp_path / "b.obj")
    assert np.allclose(load_mesh(tmp_path / "b.obj", up="z").extents, [1.0, 3.0, 2.0])  # z-up -> y-up
    with pytest.raises(AonetError, match="empty"):
        check_mesh(trimesh.Trimesh())


def test_resume_skips_finished_shapes(tmp_path):
    out = tmp_path / "syn"
    first = build_synthetic(out, ["table"], 3, **SMALL)
    assert first.built == 3
    stamp = (out / "04379243" / "table_0001" / "points.npz").stat().st_mtime_ns
    os.makedirs(out / "04379243" / ".tmp-table_0002-99999")  # debris of a killed run
    second = build_synthetic(out, ["table"], 3, **SMALL)
    assert (second.built, second.skipped) == (0, 3)
    import shutil

    shutil.rmtree(out / "04379243" / "table_0002")
    third = build_synthetic(out, ["table"], 3, **SMALL)
    assert (third.built, third.skipped) == (1, 2)
    assert (out / "04379243" / "table_0001" / "points.npz").stat().st_mtime_ns == stamp
    assert (out / "04379243" / "table_0002" / "points.npz").is_file()
    assert not (out / "04379243" / ".tmp-table_0002-99999").exists()


def test_shards_cover_the_set_and_match_a_single_run(tmp_path):
    one = tmp_path / "one"
    build_synthetic(one, ["rifle", "car"], 3, **SMALL)
    sharded = tmp_path / "sharded"
    a = build_synthetic(sharded, ["rifle", "car"], 3, shard=(0, 2), **SMALL)
    b = build_synthetic(sharded, ["rifle", "car"], 3, shard=(1, 2), workers=2, **SMALL)
    assert (a.total, b.total) == (3, 3) and a.built + b.built == 6
    for cat in ("04090263", "02958343"):
        for split in ("train", "val", "test"):
            assert (one / cat / f"{split}.lst").read_text() == (sharded / cat / f"{split}.lst").read_text()
        for model in sorted(p.name for p in (one / cat).iterdir() if p.is_dir()):
            for name in ("points.npz", "pointcloud.npz", "img_choy2016/001.jpg", "img_choy2016/cameras.npz"):
                assert (one / cat / model / name).read_bytes() == (sharded / cat / model / name).read_bytes()
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(AonetError):
            parse_shard(bad)


def test_split_models_is_seeded_and_complete():
    ids = [f"m{i:03d}" for i in range(100)]
    split = split_models(ids, seed=3)
    assert [len(split[s]) for s in ("train", "val", "test")] == [70, 10, 20]
    assert sorted(sum(split.values(), [])) == ids
    assert split == split_models(list(reversed(ids)), seed=3)
    assert split != split_models(ids, seed=4)
    small = split_models(["a", "b", "c"], seed=0)
    assert all(len(v) == 1 for v in small.values())


def test_synthetic_shapes_are_deterministic_and_varied():
    for name in FAMILIES:
        a, b = generate_shape(name, 3, seed=7), generate_shape(name, 3, seed=7)
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.visual.face_colors, b.visual.face_colors)
        assert not np.array_equal(a.vertices, generate_shape(name, 3, seed=8).vertices)
        shapes = [generate_shape(name, i) for i in range(10)]
        for mesh in shapes:
            check_mesh(mesh)
        # structural variety: different part counts, not only different sizes
        assert len({len(m.faces) for m in shapes}) >= 3, name
        extents = np.array([m.extents / m.extents.max() for m in shapes])
        assert extents.std(axis=0).max() > 0.03, name
    assert generate_shape("03001627", 0).vertices.shape == generate_shape("chair", 0).vertices.shape


def test_synthetic_build_is_deterministic(tmp_path):
    seeded = dataclasses.replace(SMALL_SETTINGS, seed=5)
    a = build_synthetic(tmp_path / "a", ["sofa"], 2, seeded, progress=False)
    b = build_synthetic(tmp_path / "b", ["sofa"], 2, seeded, progress=False)
    assert a.built == b.built == 2
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) > 10
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_cli_build_data(tmp_path, capsys, meshes):
    out = tmp_path / "cli"
    code = main(
        [
            "build-data",
            "--synthetic",
            "--categories",
            "chair,lamp",
            "--shapes-per-category",
            "3",
            "--out",
            str(out),
            "--views",
            "2",
            "--img-size",
            "48",
            "--points",
            "2000",
            "--surface-points",
            "1000",
            "--no-progress",
        ]
    )
    assert code == 0
    assert "built 6" in capsys.readouterr().out
    ds = ShapeNetDataset(out, "train", img_size=48)
    assert set(ds.categories) == {"03001627", "03636649"}
    assert (
        main(
            [
                "build-data",
                "--meshes",
                str(meshes),
                "--out",
                str(tmp_path / "m"),
                "--views",
                "1",
                "--points",
                "800",
                "--surface-points",
                "500",
                "--no-progress",
            ]
        )
        == 1  # EXIT_PARTIAL: some meshes failed
    )
    assert "FAILED" in capsys.readouterr().out
    assert main(["build-data", "--synthetic", "--out", str(out), "--shard", "2/2"]) == 2
    assert "--shard 2/2" in capsys.readouterr().err
    assert main(["build-data", "--synthetic", "--categories", "spoon", "--out", str(out)]) == 2
    assert main(["build-data", "--meshes", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "none: no such mesh folder" in capsys.readouterr().err


@pytest.mark.slow
def test_build_real_meshes_from_pybullet_data(tmp_path):
    """Meshes no one here wrote: a handful of pybullet_data objects (textured, open, self-intersecting)."""
    pybullet_data = pytest.importorskip("pybullet_data")
    root = Path(pybullet_data.getDataPath())
    names = [
        "duck.obj",
        "teddy2_VHACD_CHs.obj",
        "objects/mug.obj",
        "lego/lego.obj",
        "bunny.obj",
        "soccerball.obj",
        "tray/tray_textured.obj",
        "torus/torus_textured.obj",
        "random_urdfs/000/000.obj",
        "random_urdfs/001/001.obj",
        "random_urdfs/002/002.obj",
        "cube.obj",
    ]
    listing = tmp_path / "list.txt"
    listing.write_text("".join(f"{root / n}\n" for n in names if (root / n).is_file()))
    summary = build_dataset(
        listing, tmp_path / "out", BuildSettings(n_views=24, up="z"), category="pybullet", progress=False
    )
    print(summary.report())
    assert summary.built >= 0.9 * summary.total, summary.report()
    for model in (tmp_path / "out" / "pybullet").iterdir():
        if not model.is_dir():
            continue
        occ = np.unpackbits(np.load(model / "points.npz")["occupancies"]).mean()
        if model.name not in ("tray_textured",):  # the tray is a thin open shell
            assert 0.005 < occ < 0.9, (model.name, occ)
        assert len(list((model / "img_choy2016").glob("*.jpg"))) == 24
