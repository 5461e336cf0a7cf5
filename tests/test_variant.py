"""`aonet.variant.run_variant`: train -> generate -> evaluate of one variant, each stage skipped when its result is
there, redone when its settings changed (the quickstart re-run that evaluate's --overwrite refusal used to stop)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    from aonet.data import BuildSettings, build_synthetic

    root = tmp_path_factory.mktemp("variant_data")
    build_synthetic(
        root,
        ["chair"],
        5,
        BuildSettings(n_views=1, img_size=32, n_points=2000, n_surface=1000),
        progress=False,
    )
    return root


def _cfg(data: Path):
    from aonet.config import get_config

    cfg = get_config("tiny")
    cfg.data.root, cfg.data.img_size, cfg.data.n_points = str(data), 32, 256
    cfg.train.max_steps, cfg.train.batch_size, cfg.train.validate_every = 4, 2, 4
    cfg.train.checkpoint_every, cfg.train.val_points, cfg.train.device = 4, 500, "cpu"
    return cfg


def _mesh_stamps(gen: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in sorted((gen / "meshes").rglob("*.off"))}


def test_stages_are_skipped_when_done_and_redone_when_their_settings_change(tiny_data, tmp_path, monkeypatch):
    import aonet.training
    from aonet.errors import AonetError
    from aonet.evaluate import evaluate
    from aonet.extract import ExtractOptions
    from aonet.variant import VariantDirs, run_variant

    cfg = _cfg(tiny_data)
    dirs = VariantDirs(run=tmp_path / "run", gen=tmp_path / "gen", eval=tmp_path / "eval")
    coarse = ExtractOptions(resolution0=8, upsampling_steps=0, bf16=False)
    first = run_variant(cfg, dirs, extract=coarse, n_samples=500, progress=False)
    assert first.retrained and first.complete and first.trained["step"] == 4
    assert first.evaluation["n_samples"] == 500 and (dirs.eval / "per_shape.csv").is_file()
    meshes = _mesh_stamps(dirs.gen)
    assert meshes
    rows = (dirs.eval / "per_shape.csv").read_bytes()

    # the same again: nothing is trained, generated or scored again
    monkeypatch.setattr(aonet.training, "train", lambda *a, **k: pytest.fail("retrained a finished run"))
    again = run_variant(cfg, dirs, extract=coarse, n_samples=500, progress=False)
    assert not again.retrained and _mesh_stamps(dirs.gen) == meshes
    assert (dirs.eval / "per_shape.csv").read_bytes() == rows
    assert again.evaluation["mean"] == first.evaluation["mean"]

    # other evaluation settings: evaluate alone refuses the folder; run_variant scores every shape again
    with pytest.raises(AonetError, match="n_samples"):
        evaluate(dirs.gen, tiny_data, "test", dirs.eval, n_samples=700, progress=False)
    rescored = run_variant(cfg, dirs, extract=coarse, n_samples=700, progress=False)
    assert rescored.evaluation["n_samples"] == 700 and _mesh_stamps(dirs.gen) == meshes
    assert json.loads((dirs.eval / "eval_settings.json").read_text())["n_samples"] == 700

    # other extraction options: every mesh is made again, and generation.json says with which options
    finer = dataclasses.replace(coarse, resolution0=12)
    run_variant(cfg, dirs, extract=finer, n_samples=700, progress=False)
    remade = _mesh_stamps(dirs.gen)
    assert remade.keys() == meshes.keys() and all(remade[k] != meshes[k] for k in meshes)
    assert json.loads((dirs.gen / "generation.json").read_text())["options"]["resolution0"] == 12


def test_a_run_short_of_its_steps_is_trained_on_and_its_meshes_made_again(tiny_data, tmp_path):
    from aonet.extract import ExtractOptions
    from aonet.variant import VariantDirs, run_variant

    cfg = _cfg(tiny_data)
    dirs = VariantDirs(run=tmp_path / "run", gen=tmp_path / "gen", eval=tmp_path / "eval")
    coarse = ExtractOptions(resolution0=8, upsampling_steps=0, bf16=False)
    short = run_variant(cfg, dirs, extract=coarse, n_samples=500, progress=False)
    meshes = _mesh_stamps(dirs.gen)
    cfg.train.max_steps = 8  # a longer run of the same model (max_steps may change on resume)
    longer = run_variant(cfg, dirs, extract=coarse, n_samples=500, progress=False)
    assert (short.trained["step"], longer.trained["step"]) == (4, 8) and longer.retrained
    assert all(_mesh_stamps(dirs.gen)[k] != meshes[k] for k in meshes)  # from the new weights


def test_quickstart_refuses_a_folder_built_with_other_data_settings_before_any_work(tmp_path):
    from aonet.errors import AonetError
    from aonet.quickstart import FAST, run_quickstart

    out = tmp_path / "qs"
    out.mkdir()
    recorded = {**json.loads(json.dumps(dataclasses.asdict(FAST))), "shapes_per_category": 7}
    (out / "quickstart.json").write_text(json.dumps(recorded))
    with pytest.raises(AonetError, match="shapes_per_category=7") as info:
        run_quickstart(out, FAST, progress=False)
    assert "another --out" in str(info.value)
    assert sorted(p.name for p in out.iterdir()) == ["quickstart.json"]  # nothing built
