"""Bad input and faults around training runs (issue 11, items 1 and 7): resume never guesses a config, NaN weights
and NaN training data are named as the cause, an edited config.json is refused, output files follow the umask,
a truncated ONet .pt is called truncated, --category with one --run is refused, a resumed `generate` keeps its
timing rows, and non-mesh entries of a mesh folder are named. (SIGTERM / SIGUSR1 during training: test_train.py.)
Tiny preset on a 1-category synthetic set, CPU, ~25 s."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from aonet.checkpoint import load_checkpoint, load_model, read_config, save_model
from aonet.training import LATEST, TRAIN_CONFIG_FILE, train
from tests.badinput import assert_clean_failure, run_cli, tree_hash
from tests.test_train import tiny_cfg

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data(synthetic_data) -> Path:
    """1 category x 4 synthetic shapes, 2 views of 64 px, 2k points."""
    return synthetic_data(["chair"], 4, n_views=2, img_size=64, n_points=2000, n_surface=1000)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory) -> Path:
    """A finished 2-step tiny run (model.safetensors + config.json)."""
    return train(
        tiny_cfg(data, max_steps=2, validate_every=2),
        tmp_path_factory.mktemp("trained") / "run",
        progress=False,
    )


def _stopped_before_first_checkpoint(data: Path, run: Path) -> Path:
    """A tiny run killed at step 2 of 4, before its first checkpoint (as `kill -9` would leave it)."""

    def die(step: int, loss: float) -> None:
        if step == 2:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        train(
            tiny_cfg(data, max_steps=4, checkpoint_every=1000, validate_every=1000),
            run,
            progress=False,
            on_step=die,
        )
    assert (run / TRAIN_CONFIG_FILE).is_file() and not (run / LATEST).exists()
    return run


def _image(data: Path) -> Path:
    return sorted(data.glob("*/*/img_choy2016/000.*"))[0]


# ------------------------------------------------------------------------------------------------ 1: resume


def test_resume_before_the_first_checkpoint_restarts_the_runs_own_config(data, tmp_path, capsys, monkeypatch):
    run = _stopped_before_first_checkpoint(data, tmp_path / "kr")
    started = json.loads((run / TRAIN_CONFIG_FILE).read_text())
    monkeypatch.chdir(tmp_path)  # no data/synthetic here: a fallback to the onet preset's data would fail
    result = run_cli(["train", "--out", run, "--resume", "--max-steps", "5", "--no-progress"], capsys)
    assert result.code == 0, result.stderr
    assert "no checkpoint yet" in result.stderr and "from step 0" in result.stderr
    assert "from scratch" in result.stderr
    ckpt = load_checkpoint(run / LATEST)
    assert ckpt.train_state["step"] == 5
    assert ckpt.config.name == "tiny" and ckpt.config.model.c_dim == 32
    # train_config.json: the same config; only the step budget (a runtime field) was changed, and recorded
    now = json.loads((run / TRAIN_CONFIG_FILE).read_text())
    assert now["train"].pop("max_steps") == 5 and started["train"].pop("max_steps") == 4
    assert now == started


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--preset", "onet"], "model.c_dim"),
        (["--set", "train.lr=0.5"], "train.lr"),
        (["--preset", "tiny", "--set", "model.hidden_size=64"], "model.hidden_size"),
    ],
    ids=["other-preset", "other-lr", "preset-plus-set"],
)
def test_resume_refuses_settings_that_differ_from_the_run(data, tmp_path, capsys, argv, named):
    run = _stopped_before_first_checkpoint(data, tmp_path / "kr")
    before = tree_hash(run)
    result = run_cli(["train", "--out", run, "--resume", "--max-steps", "1", "--no-progress", *argv], capsys)
    line = assert_clean_failure(result, 2, str(run), named)
    assert "--resume continues the run's own config" in line
    assert tree_hash(run) == before


def test_resume_accepts_the_same_command_line_again(data, tmp_path, capsys):
    """Job scripts rerun the command that started the run, plus --resume: that is the run's config."""
    run = _stopped_before_first_checkpoint(data, tmp_path / "kr")
    result = run_cli(
        [
            "train",
            "--out",
            run,
            "--resume",
            "--preset",
            "tiny",
            "--data",
            data,
            "--no-progress",
            "--set",
            "train.checkpoint_every=1000",
            "train.validate_every=1000",
            "train.max_steps=4",
        ],
        capsys,
    )
    assert result.code == 0, result.stderr
    assert load_checkpoint(run / LATEST).train_state["step"] == 4


def test_resume_of_a_folder_with_no_run_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for run in (tmp_path / "nowhere", tmp_path):
        result = run_cli(["train", "--out", run, "--resume", "--no-progress"], capsys)
        assert_clean_failure(result, 2, str(run), "nothing to resume", TRAIN_CONFIG_FILE)


def test_a_new_run_in_a_stopped_runs_folder_must_have_its_config(data, tmp_path, capsys):
    """Without --resume, a different config must not overwrite a stopped run's train_config.json."""
    run = _stopped_before_first_checkpoint(data, tmp_path / "kr")
    before = tree_hash(run)
    result = run_cli(
        [
            "train",
            "--out",
            run,
            "--preset",
            "tiny",
            "--data",
            data,
            "--set",
            "train.lr=0.01",
            "--no-progress",
        ],
        capsys,
    )
    assert_clean_failure(result, 2, str(run), "train.lr", "--resume")
    assert tree_hash(run) == before


# ------------------------------------------------------------------------------------------------ 7: NaN


def _nan_run(trained: Path, out: Path) -> Path:
    model = load_model(trained)
    with torch.no_grad():
        model.decoder.fc_p.weight[0, 0] = float("nan")
    save_model(model, out, config=read_config(trained))
    return out


def _quick_generate(run: Path, data: Path, out: Path) -> list:
    """`aonet generate` of one shape per category at the coarsest MISE lattice."""
    return ["generate", "--run", run, "--data", data, "--out", out, "--limit", "1"] + [
        "--resolution0", "8", "--upsampling-steps", "0", "--no-progress",
    ]  # fmt: skip


def test_nan_weights_are_named_by_generate(trained, data, tmp_path, capsys):
    run = _nan_run(trained, tmp_path / "nan")
    result = run_cli(
        _quick_generate(run, data, tmp_path / "gen"),
        capsys,
    )
    assert_clean_failure(result, 2, "model.safetensors", "NaN", "decoder.fc_p.weight")
    assert not (tmp_path / "gen" / "meshes").exists()


def test_nan_weights_are_named_by_reconstruct(trained, data, tmp_path, capsys):
    run = _nan_run(trained, tmp_path / "nan")
    result = run_cli(
        [
            "reconstruct",
            _image(data),
            "-o",
            tmp_path / "out",
            "--run",
            run,
            "--resolution0",
            "8",
            "--upsampling-steps",
            "0",
        ],
        capsys,
    )
    line = assert_clean_failure(result, 2, "model.safetensors", "NaN")
    assert "threshold" not in line


def test_nan_training_data_is_named_and_no_missing_checkpoint_is_pointed_to(data, tmp_path, capsys):
    root = tmp_path / "data"
    shutil.copytree(data, root)
    synset = next(p.name for p in root.iterdir() if p.is_dir())
    model_id = (root / synset / "train.lst").read_text().split()[0]
    npz = root / synset / model_id / "points.npz"
    arrays = dict(np.load(npz))
    arrays["points"] = np.full_like(arrays["points"], np.nan)
    np.savez(npz, **arrays)
    result = run_cli(
        [
            "train",
            "--preset",
            "tiny",
            "--data",
            root,
            "--out",
            tmp_path / "run",
            "--max-steps",
            "3",
            "--no-progress",
        ],
        capsys,
    )
    line = assert_clean_failure(result, 2, f"{synset}/{model_id}", "points", "not finite", "at step 1")
    assert "(step None)" not in line and "No checkpoint was saved" in line
    assert "learning rate is not the cause" in line


# ------------------------------------------------------------------------------------------------ 7: config.json


def test_an_edited_config_json_is_refused_naming_the_fields(trained, data, tmp_path, capsys):
    run = tmp_path / "edited"
    shutil.copytree(trained, run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"]["threshold"] = 0.5
    cfg["model"]["attention_form"] = "paper" if cfg["model"]["attention_form"] != "paper" else "sagan"
    (run / "config.json").write_text(json.dumps(cfg))
    before = tree_hash(tmp_path)
    result = run_cli(
        _quick_generate(run, data, tmp_path / "gen"),
        capsys,
    )
    assert_clean_failure(result, 2, "config.json", "train.threshold", "model.attention_form", "embedded")
    assert tree_hash(tmp_path) == before
    # a config.json that only differs in formatting is the same config
    (run / "config.json").write_text(json.dumps(json.loads((trained / "config.json").read_text()), indent=4))
    assert read_config(run).train.threshold == read_config(trained).train.threshold


# ------------------------------------------------------------------------------------------------ 7: umask


@pytest.mark.parametrize(
    "umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)], ids=["022", "027", "077"]
)
def test_output_files_follow_the_umask(trained, tmp_path, umask, mode):
    from aonet.fileio import atomic_write_bytes

    old = os.umask(umask)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        save_model(load_model(trained), tmp_path / "run")
    finally:
        os.umask(old)
    for path in (
        tmp_path / "a.bin",
        tmp_path / "run" / "model.safetensors",
        tmp_path / "run" / "config.json",
    ):
        assert os.stat(path).st_mode & 0o777 == mode, path
    assert sorted(os.listdir(tmp_path / "run")) == ["config.json", "model.safetensors"]  # no temporary left


# ------------------------------------------------------------------------------------------------ 7: convert-onet


@pytest.mark.parametrize("legacy", [True, False], ids=["legacy-format", "zip-format"])
def test_a_truncated_onet_checkpoint_is_called_truncated(trained, tmp_path, capsys, legacy):
    full = tmp_path / "full.pt"
    torch.save({"model": load_model(trained).state_dict()}, full, _use_new_zipfile_serialization=not legacy)
    data = full.read_bytes()
    # legacy: cut inside a pickled class name, which torch reports as a disallowed global
    cut = data.index(b"collections") + 5 if legacy else int(len(data) * 0.6)
    (tmp_path / "cut.pt").write_bytes(data[:cut])
    result = run_cli(["convert-onet", tmp_path / "cut.pt", tmp_path / "out"], capsys)
    line = assert_clean_failure(result, 2, "cut.pt", "truncated or corrupt")
    assert "pickled objects other than tensors" not in line
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------ 7: --category


def test_category_with_a_single_run_is_refused(trained, data, tmp_path, capsys):
    result = run_cli(
        ["reconstruct", _image(data), "-o", tmp_path / "out", "--run", trained, "--category", "chair"], capsys
    )
    assert_clean_failure(result, 2, "--category", "--ensemble")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------ 7: generate


def _interrupt_the_second_mesh(monkeypatch):
    """Make mesh extraction raise KeyboardInterrupt (Ctrl-C, or a kill) at the second mesh; returns the undo."""
    from aonet.extract import ExtractOptions

    real, calls = ExtractOptions.extract, []

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(ExtractOptions, "extract", interrupted)
    return lambda: monkeypatch.setattr(ExtractOptions, "extract", real)


def test_a_resumed_generate_keeps_the_timing_rows_of_the_interrupted_one(
    trained, data, tmp_path, monkeypatch
):
    import csv

    from aonet.extract import ExtractOptions
    from aonet.generate import generate

    options = ExtractOptions(resolution0=8, upsampling_steps=0, bf16=False)
    restore = _interrupt_the_second_mesh(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        generate(trained, data, "train", tmp_path / "gen", options=options, progress=False)
    restore()
    summary = generate(trained, data, "train", tmp_path / "gen", options=options, progress=False)
    assert summary["skipped_existing"] == 1
    meshes = sorted(p.stem for p in (tmp_path / "gen" / "meshes").rglob("*.off"))
    with (tmp_path / "gen" / "generation.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(meshes) >= 2 and sorted(r["model"] for r in rows) == meshes


def test_a_resumed_generate_with_other_options_is_refused_not_mixed(
    trained, data, tmp_path, capsys, monkeypatch
):
    """An interrupted `aonet generate` resumed with another MISE lattice would keep meshes of the first setting
    beside new ones: refused, naming the folder and the option (also before the run finished and wrote its
    summary); --overwrite makes every mesh again with the new options; the same options resume."""
    gen = tmp_path / "gen"
    restore = _interrupt_the_second_mesh(monkeypatch)
    argv = ["generate", "--run", trained, "--data", data, "--split", "train", "--out", gen, "--upsampling-steps",
            "0", "--no-progress", "--resolution0"]  # fmt: skip
    stopped = run_cli([*argv, "8"], capsys)  # Ctrl-C during the second mesh
    assert stopped.code != 0 and "interrupted" in stopped.stderr
    restore()
    assert len(list((gen / "meshes").glob("*/*.off"))) == 1
    assert json.loads((gen / "generation.json").read_text())["complete"] is False
    before = tree_hash(gen / "meshes")

    other = [*argv, "16"]
    result = run_cli(other, capsys)
    assert_clean_failure(result, 2, str(gen), "resolution0 8 -> 16", "--overwrite")
    assert tree_hash(gen / "meshes") == before  # nothing touched

    assert run_cli([*other, "--overwrite"], capsys).code == 0
    summary = json.loads((gen / "generation.json").read_text())
    assert summary["complete"] is True and summary["options"]["resolution0"] == 16
    assert summary["generated"] == len(list((gen / "meshes").glob("*/*.off"))) >= 2
    assert tree_hash(gen / "meshes") != before
    assert run_cli(other, capsys).code == 0  # the same options: kept, not refused

    (gen / "generation.json").write_text("{}")  # a record without options vouches for nothing
    assert_clean_failure(run_cli(other, capsys), 2, "generation.json", "extraction options")


# ------------------------------------------------------------------------------------------------ 7: build-data


def test_a_folder_named_like_a_mesh_is_named_as_ignored(tmp_path, capsys):
    import trimesh

    chair = tmp_path / "meshes" / "chair"
    chair.mkdir(parents=True)
    trimesh.creation.box(extents=(0.5, 0.8, 0.3)).export(chair / "box.obj")
    (chair / "x.obj").mkdir()
    (chair / ".hidden").mkdir()
    result = run_cli(
        [
            "build-data",
            "--meshes",
            tmp_path / "meshes",
            "--out",
            tmp_path / "ds",
            "--views",
            "1",
            "--img-size",
            "32",
            "--points",
            "500",
            "--surface-points",
            "500",
            "--no-progress",
        ],
        capsys,
    )
    assert result.code == 0, result.stderr
    ignored = [line for line in result.stdout.splitlines() if "IGNORED" in line]
    assert len(ignored) == 1 and str(chair / "x.obj") in ignored[0] and "named like a mesh file" in ignored[0]
    assert "built 1" in result.stdout
