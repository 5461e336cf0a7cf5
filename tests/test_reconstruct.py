"""Reconstructor API, ensemble routing and the `aonet reconstruct` CLI on generated and broken images."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from helpers import bomb_png
from PIL import Image

import aonet
from aonet.cli import main
from aonet.config import get_config
from aonet.device import select_device
from aonet.ensemble import load_manifest, write_manifest
from aonet.errors import AonetError
from aonet.meshio import export_mesh
from aonet.reconstruct import Reconstructor, expand_inputs, reconstruct_files
from aonet.router import Router, RouterConfig, load_router, save_router

FAST = {"resolution0": 8, "upsampling_steps": 1}
"""Coarse extraction (17^3 lattice) so tests take milliseconds per mesh."""


def photo(colour=(200, 30, 30), box=(30, 40, 110, 160), size=(200, 180)) -> np.ndarray:
    a = np.full((size[1], size[0], 3), 255, np.uint8)
    a[box[1] : box[3], box[0] : box[2]] = colour
    return a


def make_run(path, seed: int = 0, preset: str = "tiny"):
    torch.manual_seed(seed)
    model = aonet.build_model(preset)
    # a field that depends on the image: occupied where the code-modulated features say so
    with torch.no_grad():
        model.decoder.fc_out.bias.fill_(-0.5)
    aonet.save_model(model, path, config=get_config(preset))
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("run") / "tiny")


@pytest.fixture(scope="module")
def rec(run_dir):
    return Reconstructor.from_run(run_dir, device="cpu", extract=FAST)


def test_device_selection():
    assert select_device(None).type in ("cpu", "cuda", "mps")
    assert select_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(AonetError, match="CUDA is not available"):
            select_device("cuda")
    with pytest.raises(AonetError, match="unknown device"):
        select_device("toaster")


def test_keep_freed_memory(monkeypatch):
    import os
    import subprocess
    import sys

    from aonet.device import fast_bf16, keep_freed_memory

    assert isinstance(fast_bf16("cpu"), bool) and fast_bf16("meta") is False
    monkeypatch.setenv("AONET_KEEP_FREED_MEMORY", "0")
    assert keep_freed_memory() is False  # opted out: nothing changed
    if not sys.platform.startswith("linux"):
        return
    # page faults of five allocations of one decoder activation (bf16, 32 x 2048 x 256 = 32 MiB) in the steady
    # state (after ten: the heap first grows), in fresh processes with and without the setting
    code = (
        "import resource, torch; from aonet.device import keep_freed_memory; keep_freed_memory(); "
        "shape = (32, 2048, 256); step = lambda: float(torch.ones(shape, dtype=torch.bfloat16).sum()); "
        "[step() for _ in range(10)]; f = resource.getrusage(resource.RUSAGE_SELF).ru_minflt; "
        "[step() for _ in range(5)]; print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f)"
    )
    faults = {}
    for setting in ("1", "0"):
        env = {**os.environ, "AONET_KEEP_FREED_MEMORY": setting}
        run = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
        )
        faults[setting] = int(run.stdout)
    assert faults["1"] < faults["0"] / 4, faults  # glibc default: ~8k faults per allocation; kept: ~none


def test_reconstruct_accepts_all_input_kinds(rec, tmp_path):
    a = photo()
    path = tmp_path / "p.png"
    Image.fromarray(a).save(path)
    inputs = [
        path,
        str(path),
        Image.fromarray(a),
        a,
        torch.from_numpy(a).permute(2, 0, 1).float() / 255,
        path.read_bytes(),
    ]
    meshes = [rec.reconstruct(x) for x in inputs]
    assert all(isinstance(m, trimesh.Trimesh) for m in meshes)
    assert len(meshes[0].faces) > 0
    for m in meshes[1:]:
        assert np.allclose(m.vertices, meshes[0].vertices, atol=1e-5)  # same framed input, same mesh


def test_run_reports_stages_and_framed_image(rec):
    result = rec.run(photo())
    assert result.route.reason == "single" and result.route.model == "default"
    assert set(result.timings) >= {"prepare", "encode", "extract", "field", "marching_cubes", "total"}
    assert result.timings["total"] >= result.timings["extract"] > 0
    assert (
        result.image.shape == (3, 64, 64) and 0 <= float(result.image.min()) <= float(result.image.max()) <= 1
    )
    assert result.stats["cells"] == 16
    assert result.mesh.is_watertight


def test_batch_encodes_once_and_matches_single(rec):
    images = [photo(), photo(colour=(20, 160, 20)), photo(box=(60, 20, 90, 170))]
    tensors = torch.stack([rec.prepare(x)[0] for x in images])
    batch_codes = rec.encode(tensors)
    single = torch.cat([rec.encode(t[None]) for t in tensors])
    assert torch.allclose(batch_codes, single, atol=1e-5)
    assert not torch.allclose(batch_codes[0], batch_codes[1])  # the code depends on the image
    meshes = rec.reconstruct_batch(images)
    for m, x in zip(meshes, images, strict=True):
        assert np.allclose(m.vertices, rec.reconstruct(x).vertices, atol=1e-4)


def test_batch_returns_errors_in_place(rec, tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"nope")
    results = rec.run_batch([photo(), bad, photo()], names=[None, str(bad), None], errors="return")
    assert isinstance(results[1], AonetError) and "bad.jpg" in str(results[1])
    assert all(hasattr(r, "mesh") for r in (results[0], results[2]))
    with pytest.raises(AonetError, match="bad.jpg"):
        rec.reconstruct_batch([photo(), bad])


def test_export_formats_and_empty_mesh(rec, tmp_path):
    mesh = rec.reconstruct(photo())
    for fmt in ("obj", "ply", "off", "glb", "stl"):
        path = export_mesh(mesh, tmp_path / f"m.{fmt}")
        back = trimesh.load(path, force="mesh")
        assert len(back.faces) == len(mesh.faces)
    with pytest.raises(AonetError, match="empty"):
        export_mesh(trimesh.Trimesh(), tmp_path / "e.obj")
    with pytest.raises(AonetError, match="format"):
        export_mesh(mesh, tmp_path / "m.xyz")


def test_reconstruct_files_goes_on_past_bad_files(rec, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    Image.fromarray(photo()).save(tmp_path / "a" / "x.png")
    Image.fromarray(photo(colour=(0, 90, 200))).save(tmp_path / "b" / "x.png")  # same stem
    (tmp_path / "bad.png").write_bytes(b"")
    seen = []
    outcomes = reconstruct_files(
        rec,
        [tmp_path / "a" / "x.png", tmp_path / "bad.png", tmp_path / "b" / "x.png"],
        tmp_path / "out",
        file_type="off",
        save_input=True,
        progress=False,
        on_result=seen.append,
    )
    assert seen == outcomes and [o.error is None for o in outcomes] == [True, False, True]
    assert "empty file" in outcomes[1].error and not outcomes[1].error.startswith(str(tmp_path))
    assert [o.output.name for o in (outcomes[0], outcomes[2])] == ["x.off", "x_1.off"]
    assert (tmp_path / "out" / "x_input.png").is_file()
    assert len(trimesh.load(outcomes[2].output).faces) == len(outcomes[2].result.mesh.faces) > 0


def test_expand_inputs(tmp_path):
    (tmp_path / "d").mkdir()
    for name in ("b.png", "a.jpg", "notes.txt"):
        (tmp_path / "d" / name).write_bytes(b"x")
    (tmp_path / "empty").mkdir()
    paths, problems = expand_inputs(
        [
            str(tmp_path / "d"),
            str(tmp_path / "d" / "*.png"),
            str(tmp_path / "empty"),
            str(tmp_path / "none*.png"),
            str(tmp_path / "missing.png"),
        ]
    )
    assert [p.name for p in paths] == ["a.jpg", "b.png", "missing.png"]
    assert [why for _, why in problems] == [
        "folder holds no image files (.png, .jpg, .jpeg, .bmp, .gif, .tif, .tiff, .webp, .ppm, .pgm, .pbm)",
        "pattern matches no files",
    ]


# ---------------------------------------------------------------------------------------------- ensemble


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory, run_dir):
    root = tmp_path_factory.mktemp("ens")
    make_run(root / "chair", seed=1)
    make_run(root / "lamp", seed=2)
    torch.manual_seed(0)
    router = Router(
        RouterConfig(
            categories=["03001627", "03636649"],
            category_names={"03001627": "chair", "03636649": "lamp"},
            img_size=32,
            width=8,
            blocks=(1, 1, 1, 1),
        )
    )
    save_router(router, root / "router")
    manifest = write_manifest(
        root / "ensemble.json",
        {"chair": "chair", "03636649": "lamp"},
        router="router",
        fallback=str(run_dir),
        threshold=0.0,
    )
    return root, manifest


def test_manifest_validation(ensemble, tmp_path):
    root, manifest = ensemble
    spec = load_manifest(manifest)
    assert set(spec.categories) == {"03001627", "03636649"} and spec.categories["03001627"] == root / "chair"
    with pytest.raises(AonetError, match="need a 'router'"):
        load_manifest({"categories": {"chair": str(root / "chair"), "lamp": str(root / "lamp")}})
    with pytest.raises(AonetError, match="unknown category"):
        load_manifest({"categories": {"sofaa": str(root / "chair")}})
    with pytest.raises(FileNotFoundError, match="no such folder"):
        load_manifest({"categories": {"chair": str(tmp_path / "nope")}})
    with pytest.raises(AonetError, match="unknown key"):
        load_manifest({"categories": {}, "fallback": str(root / "chair"), "treshold": 1})
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(AonetError, match="not valid JSON"):
        load_manifest(bad)


def test_ensemble_routes_by_router_override_and_fallback(ensemble):
    root, manifest = ensemble
    rec = Reconstructor.from_ensemble(manifest, device="cpu", extract=FAST)
    assert sorted(rec.categories) == ["03001627", "03636649"]
    router = load_router(root / "router")
    result = rec.run(photo())
    probs = router.predict(
        torch.nn.functional.interpolate(result.image[None], size=(32, 32), mode="bilinear", antialias=True)
    )[0]
    assert result.route.reason == "router"
    assert result.route.model == router.categories[int(probs.argmax())]
    assert [t[1] for t in result.route.top] == [
        ["chair", "lamp"][int(i)] for i in probs.argsort(descending=True)
    ]
    assert abs(sum(t[2] for t in result.route.top) - 1) < 1e-5
    # the routed model is the one that made the mesh
    code = rec.encode(result.image[None], result.route.model)[0]
    assert np.allclose(rec.extract_mesh(code, result.route.model)[0].vertices, result.mesh.vertices)

    assert rec.run(photo(), category="lamp").route.model == "03636649"
    assert rec.run(photo(), category="04379243").route.model == "fallback"  # table: no model of its own
    rec.threshold = 1.0  # nothing is that confident: everything goes to the all-class model
    assert rec.run(photo()).route.reason == "fallback"


def test_ensemble_without_fallback_rejects_unknown_override(ensemble):
    root, _ = ensemble
    manifest = write_manifest(root / "nofallback.json", {"chair": "chair", "lamp": "lamp"}, router="router")
    rec = Reconstructor.from_ensemble(manifest, device="cpu", extract=FAST)
    with pytest.raises(AonetError, match="no model in this ensemble"):
        rec.run(photo(), category="sofa")


# ---------------------------------------------------------------------------------------------- CLI


def write_inputs(folder):
    """Two good images, a folder with one more, and every kind of broken file."""
    folder.mkdir()
    Image.fromarray(photo()).save(folder / "good.png")
    rgba = np.zeros((120, 100, 4), np.uint8)
    rgba[30:90, 20:70] = (30, 30, 200, 255)
    Image.fromarray(rgba).save(folder / "alpha.png")
    (folder / "text.jpg").write_bytes(b"not an image at all")
    (folder / "zero.png").write_bytes(b"")
    data = (folder / "good.png").read_bytes()
    (folder / "truncated.png").write_bytes(data[: len(data) // 3])
    Image.new("RGB", (1, 1)).save(folder / "one.png")
    (folder / "bomb.png").write_bytes(bomb_png())
    frames = [Image.fromarray(photo(colour=c)).convert("P") for c in ((200, 0, 0), (0, 0, 200))]
    frames[0].save(folder / "anim.gif", save_all=True, append_images=frames[1:], duration=50)
    Image.fromarray(photo()).convert("CMYK").save(folder / "cmyk.jpg")
    Image.fromarray(np.full((64, 64), 30000, np.uint16)).save(folder / "gray16.png")
    sub = folder / "more"
    sub.mkdir()
    Image.fromarray(photo(colour=(10, 120, 10))).save(sub / "good.png")  # same stem as ../good.png
    return folder


def test_cli_batch_goes_on_past_bad_files(run_dir, tmp_path, capsys):
    inputs = write_inputs(tmp_path / "in")
    out = tmp_path / "out"
    code = main(
        [
            "reconstruct",
            str(inputs),
            str(inputs / "more" / "*.png"),
            str(tmp_path / "missing.png"),
            "-o",
            str(out),
            "--run",
            str(run_dir),
            "--format",
            "ply",
            "--resolution0",
            "8",
            "--upsampling-steps",
            "1",
            "--device",
            "cpu",
            "--save-input",
        ]
    )
    captured = capsys.readouterr()
    assert code == 1
    written = sorted(p.name for p in out.glob("*.ply"))
    assert written == ["alpha.ply", "cmyk.ply", "good.ply", "good_1.ply", "gray16.ply"]
    assert (out / "good_input.png").is_file()
    assert len(trimesh.load(out / "good.ply").faces) > 0
    assert "5 of 12 image(s) reconstructed" in captured.out
    failed = captured.err[captured.err.index("7 failed:") :]
    for name, reason in [
        ("text.jpg", "not an image"),
        ("zero.png", "empty file"),
        ("truncated.png", "truncated"),
        ("one.png", "too small"),
        ("bomb.png", "decompression bomb"),
        ("anim.gif", "animated"),
        ("missing.png", "no such file"),
    ]:
        line = next(line for line in failed.splitlines() if name in line)
        assert reason in line, line


def test_cli_all_good_and_options(run_dir, tmp_path, capsys):
    Image.fromarray(photo()).save(tmp_path / "a.png")
    frames = [Image.fromarray(photo(colour=c)).convert("P") for c in ((200, 0, 0), (0, 0, 200))]
    frames[0].save(tmp_path / "anim.gif", save_all=True, append_images=frames[1:], duration=50)
    code = main(
        [
            "reconstruct",
            str(tmp_path / "a.png"),
            str(tmp_path / "anim.gif"),
            "-o",
            str(tmp_path / "o"),
            "--run",
            str(run_dir),
            "--dense",
            "24",
            "--simplify",
            "200",
            "--first-frame",
            "--threshold",
            "0.3",
            "--foreground-ratio",
            "0.6",
            "--device",
            "cpu",
        ]
    )
    assert code == 0, capsys.readouterr().err
    mesh = trimesh.load(tmp_path / "o" / "a.obj", force="mesh")
    assert 0 < len(mesh.faces) < 2000  # 7496 faces without --simplify
    with pytest.raises(SystemExit) as refused:  # refused by argparse, before the model is loaded
        main(
            [
                "reconstruct",
                str(tmp_path / "a.png"),
                "-o",
                str(tmp_path / "o"),
                "--run",
                str(run_dir),
                "--threshold",
                "1.5",
            ]
        )
    assert refused.value.code == 2
    assert "threshold" in capsys.readouterr().err


def test_cli_ensemble_prints_route(ensemble, tmp_path, capsys):
    _, manifest = ensemble
    Image.fromarray(photo()).save(tmp_path / "a.png")
    code = main(
        [
            "reconstruct",
            str(tmp_path / "a.png"),
            "-o",
            str(tmp_path / "o"),
            "--ensemble",
            str(manifest),
            "--resolution0",
            "8",
            "--upsampling-steps",
            "1",
            "--device",
            "cpu",
        ]
    )
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "(router; " in out.err + out.out and "chair" in out.err + out.out
