"""Interoperability with ONet's own code: split lists its loader parses, `export-onet` checkpoints that load
strictly into an independent ONet model (tests/test_checkpoint.py's reference) and round-trip through
`convert-onet`, and generation folders in the layout ONet's eval_meshes.py reads."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch
import trimesh
from badinput import assert_clean_failure, run_cli
from test_checkpoint import OnetModel

import aonet
from aonet.convert import KEY_MAP, _map_key, _onet_key
from aonet.data import BuildSettings, ShapeNetDataset, build_dataset
from aonet.data.splits import format_split_list, read_split_list
from aonet.errors import AonetError

SPLITS = ("train", "val", "test")


def onet_split_models(root: Path, split: str) -> list[tuple[str, str]]:
    """(category, model) pairs as ONet's Shapes3dDataset(categories=None) lists them: every folder of the root,
    each split list read with `f.read().split('\\n')` and every piece kept (im2mesh/data/core.py)."""
    categories = [c for c in os.listdir(root) if os.path.isdir(os.path.join(root, c))]
    models = []
    for c in categories:
        with open(os.path.join(root, c, split + ".lst")) as f:
            models += [(c, m) for m in f.read().split("\n")]
    return models


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """`build-data --meshes` over 2 categories x 3 primitive meshes (2 views of 64 px)."""
    src = tmp_path_factory.mktemp("meshes")
    (src / "chair").mkdir()
    (src / "lamp").mkdir()
    trimesh.creation.box(extents=(1.0, 2.0, 0.5)).export(src / "chair" / "box.obj")
    trimesh.creation.icosphere(subdivisions=2).export(src / "chair" / "ball.ply")
    trimesh.creation.cylinder(radius=0.3, height=1.0).export(src / "chair" / "can.stl")
    trimesh.creation.cone(radius=0.5, height=1.0).export(src / "lamp" / "cone.obj")
    trimesh.creation.capsule(radius=0.2, height=0.6).export(src / "lamp" / "pill.obj")
    trimesh.creation.annulus(r_min=0.2, r_max=0.5, height=0.3).export(src / "lamp" / "ring.obj")
    out = tmp_path_factory.mktemp("built") / "data"
    summary = build_dataset(
        src,
        out,
        settings=BuildSettings(n_views=2, img_size=64, n_points=2000, n_surface=1000),
        progress=False,
    )
    assert summary.built == 6 and not summary.failed
    return out


# --------------------------------------------------------------------------------------------- split lists
def test_split_lists_parse_as_onet_does(built):
    """Every entry ONet's parsing finds is a complete model folder, every built model is listed once, and
    aonet's reader sees the same models."""
    listed = []
    for split in SPLITS:
        models = onet_split_models(built, split)
        assert models, split
        for c, m in models:
            folder = built / c / m
            assert m and (folder / "points.npz").is_file(), f"{split}.lst of {c}: ONet reads model {m!r}"
            assert (folder / "pointcloud.npz").is_file() and (
                folder / "img_choy2016" / "cameras.npz"
            ).is_file()
        assert sorted(models) == sorted(ShapeNetDataset(built, split, img_size=32).models)
        listed += models
    folders = [(c.name, m.name) for c in built.iterdir() if c.is_dir() for m in c.iterdir() if m.is_dir()]
    assert sorted(listed) == sorted(folders) and len(folders) == 6


@pytest.mark.parametrize("text", [
    "box\nball",  # ONet's released lists: no final newline
    "box\nball\n",  # hand-edited: a final newline
    "box\r\nball\r\n",  # CRLF
    "\nbox\n\n  ball \n\n",  # blank lines, spaces
    "\ufeffbox\nball",  # UTF-8 byte-order mark
])  # fmt: skip
def test_reader_tolerates_every_list_form(built, tmp_path, text):
    root = tmp_path / "data"
    (root / "03001627").mkdir(parents=True)
    for model in ("box", "ball"):
        os.symlink(built / "03001627" / model, root / "03001627" / model)
    (root / "03001627" / "test.lst").write_bytes(text.encode())
    assert read_split_list(root / "03001627" / "test.lst") == ["box", "ball"]
    assert ShapeNetDataset(root, "test", img_size=32).models == [("03001627", "box"), ("03001627", "ball")]


def test_format_split_list():
    assert format_split_list(["a", "b"]) == "a\nb" and format_split_list([]) == ""
    assert format_split_list(["a", "b"]).split("\n") == ["a", "b"]  # ONet's parsing
    for bad in ("", "a\nb", " a"):
        with pytest.raises(AonetError, match="model id"):
            format_split_list(["x", bad])


# --------------------------------------------------------------------------------------------- export-onet
def test_key_map_is_one_table_both_ways():
    onet_keys = list(OnetModel().state_dict())
    ours = [_map_key(k) for k in onet_keys]
    assert sorted(ours) == sorted(aonet.build_model("onet").state_dict())
    assert [_onet_key(k) for k in ours] == onet_keys
    assert _onet_key("decoder.blocks.3.norm_1.bn.running_var") == "decoder.block3.bn_1.bn.running_var"
    assert _onet_key("decoder.norm.gamma.weight") == "decoder.bn.conv_gamma.weight"
    assert len(KEY_MAP) == 5


def _random_run(tmp_path: Path, preset: str = "onet", overrides: tuple[str, ...] = ()) -> tuple[Path, object]:
    """A saved run whose every weight and BN statistic is non-trivial."""
    from aonet.config import apply_overrides, get_config

    torch.manual_seed(0)
    cfg = apply_overrides(get_config(preset), list(overrides))
    model = aonet.build_model(cfg)
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
        for m in norms:  # running statistics = those of one batch, so that eval-mode logits stay moderate
            m.momentum = None
        model.train()(torch.rand(2, 256, 3) * 1.1 - 0.55, torch.rand(2, 3, 64, 64))
        for m in norms:
            m.momentum = 0.1
    model.eval()
    run = tmp_path / "run"
    aonet.save_model(model, run, config=cfg)
    return run, model


def test_export_loads_strictly_into_onet_and_converts_back(tmp_path, capsys):
    run, model = _random_run(tmp_path)
    saved = {k: v.clone() for k, v in model.state_dict().items()}
    out = tmp_path / "onet" / "model_best.pt"
    result = run_cli(["export-onet", run, out], capsys)
    assert result.code == 0, result.stderr
    assert (
        "z_dim 0" in result.stdout
        and "img_size 224" in result.stdout
        and "decoder_kwargs" not in result.stdout
    )
    ckpt = torch.load(out, map_location="cpu", weights_only=True)
    assert list(ckpt) == ["model"]
    assert ckpt["model"]["decoder.block0.fc_0.weight"].shape == (256, 256, 1)
    assert ckpt["model"]["decoder.fc_p.weight"].shape == (256, 3, 1)
    ref = OnetModel()
    ref.load_state_dict(ckpt["model"], strict=True)
    points, images = torch.rand(2, 700, 3) * 1.1 - 0.55, torch.rand(2, 3, 64, 64)
    for mode in ("eval", "train"):  # running statistics, then batch statistics
        getattr(ref, mode)()
        getattr(model, mode)()
        with torch.no_grad():
            expected, got = ref(points, images), model(points, images)
        scale = expected.abs().max().item()
        relative = (got - expected).abs().max().item() / scale
        print(
            f"{mode}: max |logit| {scale:.3g}, max difference / max |logit| {relative:.2e}",
            file=sys.__stderr__,
        )
        assert 1.0 < scale < 1e3 and relative <= 1e-5, mode
    # convert-onet of the export restores the weights bit for bit
    assert run_cli(["convert-onet", out, tmp_path / "back"], capsys).code == 0
    back = aonet.load_model(tmp_path / "back").state_dict()
    assert sorted(back) == sorted(saved)
    for key, value in saved.items():
        assert back[key].dtype == value.dtype and torch.equal(back[key], value), key


def test_export_then_convert_is_identity_for_other_widths(tmp_path):
    from aonet.convert import convert_onet, export_onet

    run, model = _random_run(tmp_path, "onet", ("model.c_dim=64", "model.hidden_size=32"))
    info = export_onet(run, tmp_path / "m.pt")
    assert (info["c_dim"], info["hidden_size"]) == (64, 32)
    back = convert_onet(tmp_path / "m.pt", tmp_path / "back")
    assert back.config.c_dim == 64 and back.config.hidden_size == 32
    for key, value in model.state_dict().items():
        assert torch.equal(back.state_dict()[key], value), key


@pytest.mark.parametrize("preset, reason", [
    ("tiny+attn12", "self-attention after ResNet layer(s) 1, 2"),
    ("tiny+attn34", "self-attention after ResNet layer(s) 3, 4"),
    ("tiny+adain", "'adain' normalisation"),
    ("tiny", "not ResNet-18"),
])  # fmt: skip
def test_export_refuses_what_onet_cannot_hold(tmp_path, capsys, preset, reason):
    from aonet.config import get_config

    cfg = get_config(preset)
    run = tmp_path / "run"
    aonet.save_model(aonet.build_model(cfg), run, config=cfg)
    out = tmp_path / "model.pt"
    line = assert_clean_failure(run_cli(["export-onet", run, out], capsys), 2, run, "cannot export to ONet")
    assert reason in line
    assert not out.exists()


def test_export_bad_paths(tmp_path, capsys):
    assert_clean_failure(run_cli(["export-onet", tmp_path / "nope", tmp_path / "m.pt"], capsys), 2, "nope")
    run, _ = _random_run(tmp_path, "onet", ("model.c_dim=8", "model.hidden_size=8"))
    assert_clean_failure(run_cli(["export-onet", run, tmp_path], capsys), 2, str(tmp_path), "is a folder")


# --------------------------------------------------------------------------------------------- generation
def test_generation_folder_is_what_onet_eval_meshes_reads(built, tmp_path):
    """ONet's eval_meshes.py looks for <generation_dir>/meshes/<category>/<model>.off per entry of its
    test-split parsing and loads it with trimesh.load(process=False); aonet eval reads the same folder."""
    from aonet.config import get_config
    from aonet.evaluate import evaluate
    from aonet.extract import ExtractOptions
    from aonet.generate import generate

    torch.manual_seed(0)
    cfg = get_config("tiny")
    run = tmp_path / "run"
    aonet.save_model(aonet.build_model(cfg), run, config=cfg)
    gen = tmp_path / "out" / "generation"  # ONet: training.out_dir / generation.generation_dir
    summary = generate(run, built, "test", gen, options=ExtractOptions(dense=16, bf16=False), progress=False)
    models = onet_split_models(built, "test")
    assert summary["generated"] == len(models) >= 2
    for c, m in models:
        mesh_file = os.path.join(gen, "meshes", c, "%s.off" % m)  # noqa: UP031 (ONet's own expression)
        assert os.path.exists(mesh_file), mesh_file
        mesh = trimesh.load(mesh_file, process=False)
        assert isinstance(mesh, trimesh.Trimesh)
    assert (gen / "generation.csv").is_file() and (gen / "generation.json").is_file()
    scored = evaluate(gen, built, "test", tmp_path / "eval", n_samples=2000, bootstrap=0, progress=False)
    assert scored["n_shapes"] == len(models) and not scored["missing"]
