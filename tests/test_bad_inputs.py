"""The bad-input corpus of the CLI: bad numbers and lists, out-of-range config fields, OS errors (disk full,
read-only, permissions, a file where a folder is needed, a busy port), bad images and meshes.

Every case runs `aonet ...` in this process (tests/badinput.py) and checks the exit code (`aonet --help` lists
them), that the error is one line naming the option or file, that there is no traceback, and that earlier good
outputs are unchanged. Disk full, read-only and permission errors are simulated by raising the OSError the
kernel would (the CI runs as root, where chmod does not stop writes). Training and evaluation cases of the same
corpus: tests/test_bad_inputs_train.py, tests/test_bad_inputs_eval.py.
"""

from __future__ import annotations

import errno
import os
import socket
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from badinput import assert_clean_failure, run_cli, tree_hash
from helpers import bomb_png
from PIL import Image

import aonet
from aonet.config import get_config
from aonet.errors import EXIT_OS, EXIT_PARTIAL, EXIT_USAGE

FAST = ["--resolution0", "8", "--upsampling-steps", "1", "--device", "cpu"]
"""Coarse extraction (17^3 lattice): milliseconds per mesh."""
SMALL_BUILD = [
    "--views",
    "1",
    "--img-size",
    "32",
    "--points",
    "1000",
    "--surface-points",
    "500",
    "--no-progress",
]


def photo(colour=(200, 30, 30)) -> np.ndarray:
    a = np.full((120, 100, 3), 255, np.uint8)
    a[20:100, 30:70] = colour
    return a


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A tiny run, a 2-shape dataset, good images, a mesh folder and earlier good outputs of reconstruct."""
    root = tmp_path_factory.mktemp("corpus")
    torch.manual_seed(0)
    model = aonet.build_model("tiny")
    with torch.no_grad():
        model.decoder.fc_out.bias.fill_(-0.5)  # a non-empty mesh at FAST resolution
    aonet.save_model(model, root / "run", config=get_config("tiny"))
    from aonet.data import BuildSettings, build_synthetic

    build_synthetic(
        root / "data",
        ["chair"],
        2,
        settings=BuildSettings(n_views=1, img_size=32, n_points=1000, n_surface=500),
        progress=False,
    )
    images = root / "images"
    images.mkdir()
    for name, colour in (("a", (200, 30, 30)), ("b", (30, 30, 200)), ("c", (30, 160, 30))):
        Image.fromarray(photo(colour)).save(images / f"{name}.png")
    meshes = root / "meshes" / "chair"
    meshes.mkdir(parents=True)
    import trimesh

    trimesh.creation.box(extents=(1.0, 2.0, 0.5)).export(meshes / "box.obj")
    trimesh.creation.icosphere(subdivisions=1).export(meshes / "ball.ply")
    (root / "a_file").write_text("not a folder\n")
    code = run_cli_plain(
        ["reconstruct", images / "a.png", "-o", root / "earlier", "--run", root / "run", *FAST]
    )
    assert code == 0 and (root / "earlier" / "a.obj").is_file()
    return {
        "root": root,
        "run": root / "run",
        "data": root / "data",
        "images": images,
        "meshes": root / "meshes",
        "file": root / "a_file",
        "earlier": root / "earlier",
    }


def run_cli_plain(argv: list) -> int:
    from aonet.cli import main

    return main([str(a) for a in argv])


def fill(argv: list[str], world: dict[str, Path], tmp_path: Path) -> list[str]:
    """Replace {run}, {data}, {img}, {images}, {meshes}, {file}, {earlier}, {out} placeholders."""
    names = {k: str(v) for k, v in world.items()} | {
        "img": str(world["images"] / "a.png"),
        "out": str(tmp_path / "out"),
    }
    return [a.format(**names) for a in argv]


# ------------------------------------------------------------------------------------------- parse-time options
# (argv, the option the one-line error must name). Each of these ran, crashed or hung before.

RUN = ["--run", "{run}"]
GEN = ["generate", *RUN, "--data", "{data}", "--out", "{earlier}", "--no-progress"]
EVAL = ["eval", "--meshes", "{earlier}", "--data", "{data}", "--out", "{earlier}", "--no-progress"]
REC = ["reconstruct", "{img}", "-o", "{earlier}", *RUN]
DEMO = ["demo", *RUN, "--examples", "{images}"]
BUILD = ["build-data", "--synthetic", "--out", "{earlier}", *SMALL_BUILD]
ROUTER = ["train-router", "--data", "{data}", "--out", "{earlier}"]
TRAIN = ["train", "--preset", "tiny", "--data", "{data}", "--out", "{earlier}", "--no-progress"]
EXPERIMENT = ["experiment", "--data", "{data}", "--out", "{earlier}", "--preset", "tiny", "--no-progress"]

BAD_OPTIONS = [
    (GEN + ["--upsampling-steps", "-1"], "--upsampling-steps"),  # a negative shift
    (GEN + ["--upsampling-steps", "9"], "--upsampling-steps"),  # a 16385^3 lattice: ~26 TB
    (REC + ["--upsampling-steps", "9"], "--upsampling-steps"),
    (DEMO + ["--upsampling-steps", "9"], "--upsampling-steps"),
    (GEN + ["--resolution0", "0"], "--resolution0"),
    (GEN + ["--dense", "0"], "--dense"),
    (REC + ["--dense", "-4"], "--dense"),
    (GEN + ["--chunk", "0"], "--chunk"),
    (GEN + ["--simplify", "0"], "--simplify"),
    (GEN + ["--refine-steps", "-1"], "--refine-steps"),
    (GEN + ["--limit", "0"], "--limit"),
    (GEN + ["--threshold", "1.5"], "--threshold"),
    (GEN + ["--categories", ","], "--categories"),
    (REC + ["--simplify", "-1"], "--simplify"),
    (REC + ["--foreground-ratio", "2"], "--foreground-ratio"),
    (EVAL + ["--bootstrap", "-5"], "--bootstrap"),
    (EVAL + ["--seed", "-1"], "--seed"),
    (EVAL + ["--limit", "-2"], "--limit"),
    (EVAL + ["--categories", ","], "--categories"),
    (["info", "--preset", "tiny", "--threads", "-1"], "--threads"),
    (REC + ["--threads", "0"], "--threads"),
    (DEMO + ["--port", "0"], "--port"),
    (DEMO + ["--port", "99999"], "--port"),
    (DEMO + ["--concurrency", "0"], "--concurrency"),  # served requests that never finished
    (DEMO + ["--max-upload-mb", "0"], "--max-upload-mb"),
    (BUILD + ["--shapes-per-category", "-3"], "--shapes-per-category"),  # exited 0 with an empty dataset
    (BUILD + ["--categories", ","], "--categories"),  # built all 13
    (BUILD + ["--views", "-1"], "--views"),
    (BUILD + ["--points", "0"], "--points"),
    (BUILD + ["--surface-points", "0"], "--surface-points"),
    (BUILD + ["--img-size", "0"], "--img-size"),
    (BUILD + ["--supersample", "0"], "--supersample"),
    (BUILD + ["--workers", "0"], "--workers"),
    (BUILD + ["--seed", "-1"], "--seed"),
    (ROUTER + ["--steps", "0"], "--steps"),
    (ROUTER + ["--batch-size", "0"], "--batch-size"),
    (ROUTER + ["--lr", "-1e-3"], "--lr"),
    (ROUTER + ["--width", "0"], "--width"),
    (ROUTER + ["--img-size", "0"], "--img-size"),
    (ROUTER + ["--blocks", "1,1"], "--blocks"),
    (ROUTER + ["--workers", "-1"], "--workers"),
    (ROUTER + ["--categories", ","], "--categories"),
    (TRAIN + ["--max-steps", "-1"], "--max-steps"),
    (TRAIN + ["--max-time", "-5"], "--max-time"),
    (EXPERIMENT + ["--max-steps", "0"], "--max-steps"),
    (EXPERIMENT + ["--limit", "0"], "--limit"),
    (EXPERIMENT + ["--upsampling-steps", "9"], "--upsampling-steps"),
    (EXPERIMENT + ["--variants", ","], "--variants"),
    (["quickstart", "--out", "{earlier}", "--train-seconds", "-1"], "--train-seconds"),
]


@pytest.mark.parametrize("argv, option", BAD_OPTIONS, ids=[f"{a[0]} {a[-2]} {a[-1]}" for a, _ in BAD_OPTIONS])
def test_bad_option_is_refused_before_anything_runs(argv, option, world, tmp_path, capsys):
    before = tree_hash(world["earlier"])
    result = run_cli(fill(argv, world, tmp_path), capsys)
    line = assert_clean_failure(result, EXIT_USAGE, option)
    assert "must be" in line or "expected" in line, line
    assert tree_hash(world["earlier"]) == before


def test_lattice_bound_names_both_options(world, tmp_path, capsys):
    """Each option in range, together too fine: 512 * 2**2 = 2048 cells per axis."""
    for argv in (GEN, REC):
        result = run_cli(
            fill(argv + ["--resolution0", "512", "--upsampling-steps", "2"], world, tmp_path), capsys
        )
        assert_clean_failure(result, EXIT_USAGE, "--resolution0 512", "--upsampling-steps 2", "1024")


# ------------------------------------------------------------------------------------------- config fields

BAD_FIELDS = [
    "model.attention_reduction=0",
    "model.c_dim=0",
    "model.hidden_size=0",
    "model.n_blocks=0",
    "model.encoder_width=0",
    "model.encoder_blocks=1,0,1,1",
    "model.attention_layers=0",
    "train.lr=-1e-3",
    "train.lr=nan",
    "train.batch_size=0",
    "train.threshold=1",
    "train.betas=0.9,1.0",
    "data.n_points=0",
    "data.img_size=0",
]


@pytest.mark.parametrize("override", BAD_FIELDS)
def test_out_of_range_config_field_is_refused(override, world, tmp_path, capsys):
    """c_dim=0, hidden_size=0, n_blocks=0, encoder_width=0 trained a model that cannot see the image;
    attention_reduction=0 crashed. `--set` is checked before any file is written."""
    field = override.partition("=")[0]
    out = tmp_path / "run"
    result = run_cli(
        [
            "train",
            "--preset",
            "tiny+attn12",
            "--data",
            world["data"],
            "--out",
            out,
            "--max-steps",
            "1",
            "--no-progress",
            "--set",
            override,
        ],
        capsys,
    )
    line = assert_clean_failure(result, EXIT_USAGE, field)
    assert "must be" in line
    assert not out.exists()


def test_config_read_from_a_checkpoint_is_checked(world, tmp_path, capsys):
    """A weights file whose embedded config has c_dim = 0 (hand-edited, or written by an older version)."""
    import json

    from safetensors import safe_open
    from safetensors.torch import save_file

    src = world["run"] / "model.safetensors"
    with safe_open(str(src), "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
        meta = dict(f.metadata())
    cfg = json.loads(meta["config"])
    cfg["model"]["c_dim"] = 0
    meta["config"] = json.dumps(cfg)
    bad = tmp_path / "bad_run"
    bad.mkdir()
    save_file(tensors, str(bad / "model.safetensors"), metadata=meta)
    result = run_cli(["info", "--run", bad], capsys)
    assert_clean_failure(result, EXIT_USAGE, "model.c_dim", ">= 1")


# ------------------------------------------------------------------------------------------- OS errors


def test_output_path_that_is_a_file(world, tmp_path, capsys):
    """EEXIST from mkdir: every command that writes a folder names it and exits EXIT_OS, no traceback."""
    file = str(world["file"])
    before = tree_hash(world["file"])
    for argv in (
        ["reconstruct", world["images"] / "a.png", "-o", file, "--run", world["run"], *FAST[:-2]],
        [
            "generate",
            "--run",
            world["run"],
            "--data",
            world["data"],
            "--split",
            "train",
            "--out",
            file,
            "--no-progress",
            *FAST[:4],
        ],
        ["build-data", "--meshes", world["meshes"], "--out", file, *SMALL_BUILD],
        [
            "train",
            "--preset",
            "tiny",
            "--data",
            world["data"],
            "--out",
            file,
            "--max-steps",
            "1",
            "--no-progress",
        ],
    ):
        result = run_cli(argv, capsys)
        line = assert_clean_failure(result, EXIT_OS, file)
        assert "a folder is needed" in line, line
        assert tree_hash(world["file"]) == before


def test_output_path_below_a_file(world, tmp_path, capsys):
    """ENOTDIR: a part of the output path is a file."""
    out = world["file"] / "meshes"
    result = run_cli(
        ["reconstruct", world["images"] / "a.png", "-o", out, "--run", world["run"], *FAST], capsys
    )
    line = assert_clean_failure(result, EXIT_OS, str(out))
    assert "not a folder" in line


def _refuse_under(monkeypatch, folder: Path, code: int) -> None:
    """Make creating anything under `folder` fail with errno `code` (as on a read-only mount or without write
    permission), through os.mkdir and os.open, which every writer in aonet reaches."""
    real_mkdir, real_open = os.mkdir, os.open
    folder = str(folder)

    def refused(path) -> bool:
        return os.path.abspath(os.fspath(path)).startswith(folder)

    def mkdir(path, *args, **kwargs):
        if refused(path):
            raise OSError(code, os.strerror(code), os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    def open_(path, flags, *args, **kwargs):
        if refused(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            raise OSError(code, os.strerror(code), os.fspath(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", mkdir)
    monkeypatch.setattr(os, "open", open_)


@pytest.mark.parametrize(
    "code, words",
    [
        (errno.EROFS, "read-only file system"),
        (errno.EACCES, "permission denied"),
        (errno.EPERM, "operation not permitted"),
    ],
)
def test_unwritable_output(code, words, world, tmp_path, monkeypatch, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / "keep.txt").write_text("earlier output\n")
    before = tree_hash(locked)
    _refuse_under(monkeypatch, locked, code)
    for argv in (
        ["reconstruct", world["images"] / "a.png", "-o", locked / "new", "--run", world["run"], *FAST],
        [
            "reconstruct",
            world["images"] / "a.png",
            "-o",
            locked,
            "--run",
            world["run"],
            *FAST,
        ],  # folder exists, file not
        [
            "generate",
            "--run",
            world["run"],
            "--data",
            world["data"],
            "--split",
            "train",
            "--out",
            locked / "gen",
            "--no-progress",
            *FAST[:4],
        ],
        ["build-data", "--meshes", world["meshes"], "--out", locked / "ds", *SMALL_BUILD],
        [
            "train",
            "--preset",
            "tiny",
            "--data",
            world["data"],
            "--out",
            locked / "run",
            "--max-steps",
            "1",
            "--no-progress",
        ],
    ):
        result = run_cli(argv, capsys)
        line = assert_clean_failure(result, EXIT_OS, str(locked))
        assert words in line, line
    assert tree_hash(locked) == before


def test_verbose_shows_the_traceback(world, capsys):
    with pytest.raises(FileExistsError):
        run_cli(
            [
                "-v",
                "reconstruct",
                world["images"] / "a.png",
                "-o",
                world["file"],
                "--run",
                world["run"],
                *FAST,
            ],
            capsys,
        )


def _disk_full_for(monkeypatch, *names: str) -> None:
    """Make fsync of a file whose path contains one of `names` fail with ENOSPC, the way a full disk reports a
    write that did not fit (no file name attached: the writer must name it)."""
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd")
    real = os.fsync

    def fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}") if isinstance(fd, int) else ""
        if any(name in os.path.basename(target) for name in names):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_reconstruct_disk_full_for_one_file_goes_on(world, tmp_path, monkeypatch, capsys):
    """One mesh that does not fit must not abort the batch: the others are written, the failure is named, exit
    EXIT_PARTIAL; the earlier mesh in the folder is untouched."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "earlier.obj").write_text("v 0 0 0\n")
    before = tree_hash(out / "earlier.obj")
    _disk_full_for(monkeypatch, "b.obj")
    images = [world["images"] / f"{n}.png" for n in "abc"]
    result = run_cli(["reconstruct", *images, "-o", out, "--run", world["run"], *FAST], capsys)
    assert result.code == EXIT_PARTIAL and "Traceback" not in result.stderr, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a.obj", "c.obj", "earlier.obj"]  # no temp file left
    failed = [line for line in result.stderr.splitlines() if "b.png" in line and "FAILED" not in line]
    assert failed and str(out / "b.obj") in failed[0] and "no space left on device" in failed[0], (
        result.stderr
    )
    assert "2 of 3 image(s)" in result.stdout
    assert tree_hash(out / "earlier.obj") == before


def test_reconstruct_disk_full_for_every_file(world, tmp_path, monkeypatch, capsys):
    """Nothing could be written: one error line naming the output folder and the cause, exit EXIT_OS."""
    out = tmp_path / "out"
    _disk_full_for(monkeypatch, ".obj")
    result = run_cli(
        [
            "reconstruct",
            world["images"] / "a.png",
            world["images"] / "b.png",
            "-o",
            out,
            "--run",
            world["run"],
            *FAST,
        ],
        capsys,
    )
    assert_clean_failure(result, EXIT_OS, str(out), "no space left on device (disk full)")
    assert [p.name for p in out.iterdir()] == []


def test_build_data_exits_partial_when_shapes_fail(world, tmp_path, monkeypatch, capsys):
    """2 of 3 shapes hit a full disk: exit EXIT_PARTIAL (was 0), the summary names both; the built one is kept."""
    real = np.savez
    out = tmp_path / "ds"

    def savez(file, *args, **kwargs):
        if "_0001" in str(file) or "_0002" in str(file):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(file, *args, **kwargs)

    monkeypatch.setattr(np, "savez", savez)
    result = run_cli(
        [
            "build-data",
            "--synthetic",
            "--categories",
            "chair",
            "--shapes-per-category",
            "3",
            "--out",
            out,
            *SMALL_BUILD,
        ],
        capsys,
    )
    assert result.code == EXIT_PARTIAL and "Traceback" not in result.stderr, result.stderr
    for name in ("chair_0001", "chair_0002"):
        assert any(name in line and "No space left" in line for line in result.stdout.splitlines()), (
            result.stdout
        )
    assert "built 1, already done 0, failed 2 of 3" in result.stdout
    assert (out / "03001627" / "chair_0000" / "points.npz").is_file()
    assert not (out / "03001627" / "chair_0001").exists()


def test_build_data_bad_meshes_exit_partial(world, tmp_path, capsys):
    """Bad meshes were always named and skipped (test_data_build.py); the exit code now says some failed."""
    meshes = tmp_path / "meshes"
    (meshes / "chair").mkdir(parents=True)
    (meshes / "chair" / "box.obj").write_bytes((world["meshes"] / "chair" / "box.obj").read_bytes())
    (meshes / "chair" / "empty.off").write_text("OFF\n0 0 0\n")
    (meshes / "chair" / "nan.off").write_text("OFF\n3 1 0\n0 0 0\nnan 1 0\n0 0 1\n3 0 1 2\n")
    result = run_cli(["build-data", "--meshes", meshes, "--out", tmp_path / "ds", *SMALL_BUILD], capsys)
    assert result.code == EXIT_PARTIAL and "Traceback" not in result.stderr, result.stderr
    assert "empty.off" in result.stdout and "nan.off" in result.stdout and "built 1" in result.stdout


# ------------------------------------------------------------------------------------------- bad inputs that
# already failed cleanly: in the corpus so that none regresses (their reasons are checked in the module tests)


def _broken_images(folder: Path, good: Path) -> list[Path]:
    folder.mkdir()
    data = good.read_bytes()
    files = {
        "text.jpg": b"not an image at all",
        "zero.png": b"",
        "truncated.png": data[: len(data) // 3],
        "bomb.png": bomb_png(),
    }
    for name, content in files.items():
        (folder / name).write_bytes(content)
    Image.new("RGB", (1, 1)).save(folder / "one.png")
    frames = [Image.fromarray(photo(colour=c)).convert("P") for c in ((200, 0, 0), (0, 0, 200))]
    frames[0].save(folder / "anim.gif", save_all=True, append_images=frames[1:], duration=50)
    return sorted(folder.iterdir())


def test_broken_images_fail_alone_and_keep_earlier_outputs(world, tmp_path, capsys):
    images = _broken_images(tmp_path / "broken", world["images"] / "a.png")
    before = tree_hash(world["earlier"])
    for image in images + [tmp_path / "missing.png"]:
        result = run_cli(["reconstruct", image, "-o", world["earlier"], "--run", world["run"], *FAST], capsys)
        assert result.code == EXIT_PARTIAL and "Traceback" not in result.stderr, result.stderr
        assert sum(image.name in line for line in result.stderr.splitlines()) >= 1, result.stderr
    assert tree_hash(world["earlier"]) == before


USAGE_ERRORS = [
    (["info", "--preset", "nosuch"], "nosuch"),
    (["info", "--preset", "tiny", "--set", "model.nosuch=1"], "nosuch"),
    (["info", "--preset", "tiny", "--set", "model.c_dim=abc"], "model.c_dim"),
    (["info", "--run", "{root}/nowhere"], "nowhere"),
    (["reconstruct", "{img}", "-o", "{earlier}", "--run", "{root}/nowhere"], "nowhere"),
    (["reconstruct", "{img}", "-o", "{earlier}", "--run", "{data}"], "data"),  # a folder that is not a run
    (["generate", *RUN, "--data", "{root}/nowhere", "--out", "{earlier}"], "nowhere"),
    (["eval", "--meshes", "{root}/nowhere", "--data", "{data}", "--out", "{earlier}"], "nowhere"),
    (["build-data", "--meshes", "{root}/nowhere", "--out", "{earlier}"], "nowhere"),
    (["build-data", "--synthetic", "--categories", "spoon", "--out", "{earlier}"], "spoon"),
    (["build-data", "--synthetic", "--shard", "2/2", "--out", "{earlier}"], "--shard"),
    (["build-data", "--synthetic", "--split", "a,b", "--out", "{earlier}"], "--split"),
    (["convert-onet", "{img}", "{root}/converted"], "a.png"),
    (["demo", *RUN, "--examples", "{root}/nowhere"], "nowhere"),
]


@pytest.mark.parametrize("argv, name", USAGE_ERRORS, ids=[" ".join(a[:3]) for a, _ in USAGE_ERRORS])
def test_usage_errors_name_the_input(argv, name, world, tmp_path, capsys):
    before = tree_hash(world["earlier"])
    result = run_cli(fill(argv, world, tmp_path), capsys)
    assert_clean_failure(result, EXIT_USAGE, name)
    assert tree_hash(world["earlier"]) == before


# ------------------------------------------------------------------------------------------- the demo's start


def _demo_folders(tmp: Path) -> set[str]:
    return {p.name for p in tmp.glob("aonet-demo-*")}


def test_demo_busy_port_and_failed_starts_leave_nothing(world, tmp_path, capsys, monkeypatch):
    """A busy port is named (EXIT_OS); neither it nor a bad --examples folder or --run leaves a folder behind."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # where the demo makes its folder, watched here alone
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = run_cli(
            [
                "demo",
                "--run",
                world["run"],
                "--examples",
                world["images"],
                "--port",
                port,
                "--votes",
                tmp_path / "votes.csv",
                *FAST,
            ],
            capsys,
        )
        line = assert_clean_failure(result, EXIT_OS, f"127.0.0.1:{port}")
        assert "address already in use" in line
    for argv in (
        ["--run", world["run"], "--examples", tmp_path / "nowhere"],
        ["--run", tmp_path / "nowhere"],
    ):
        result = run_cli(["demo", *argv, "--port", port, *FAST], capsys)
        assert_clean_failure(result, EXIT_USAGE, "nowhere")
    assert _demo_folders(tmp) == set()
    assert not (tmp_path / "votes.csv").exists()


@pytest.mark.slow
def test_demo_removes_its_folder_on_sigterm(world, tmp_path):
    """`aonet demo` as a user runs it: its temporary folder exists while it serves and is gone after SIGTERM."""
    import signal
    import subprocess
    import time
    import urllib.request

    from badinput import REPO

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "TMPDIR": str(tmp),
    }
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aonet",
            "demo",
            "--run",
            str(world["run"]),
            "--port",
            str(port),
            "--votes",
            str(tmp_path / "votes.csv"),
            *FAST,
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(240):
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1)
                break
            except OSError:
                time.sleep(0.5)
        assert len(_demo_folders(tmp)) == 1
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert _demo_folders(tmp) == set()
