"""Bad inputs and faults for `aonet eval` (issue 11, items 3 and 4): bad predictions are named and scored as
empty, bad ground truth is an error naming the file (or skipped and listed), bad options are refused, the output
folder is checked before the first shape, and a killed or failed evaluation resumes to the summary of an
uninterrupted run. Every case here failed (traceback, silent number or lost work) before the fix."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from aonet.errors import EXIT_OK, EXIT_PARTIAL, EXIT_USAGE
from tests.badinput import REPO, assert_clean_failure, run_cli, tree_hash

N_SAMPLES = "3000"
SPLIT = "train"  # the split with the most shapes in the small fixture


@pytest.fixture(scope="module")
def data(synthetic_data) -> Path:
    """2 categories x 5 synthetic shapes (one 32 px view, 4k occupancy / 4k surface points)."""
    return synthetic_data(["chair", "lamp"], 5, n_views=1, img_size=32, n_points=4000, n_surface=4000)


def shapes_of(data: Path) -> list[tuple[str, str]]:
    return [(s, m) for s in ("03001627", "03636649") for m in (data / s / f"{SPLIT}.lst").read_text().split()]


@pytest.fixture
def meshes(data, tmp_path) -> Path:
    """Predictions: each GT mesh shrunk by 5% (IoU 0.3-0.9: the shapes have thin parts), written by `write_off`."""
    from aonet.meshio import write_off

    root = tmp_path / "gen"
    for synset, model in shapes_of(data):
        mesh = trimesh.load(data / synset / model / "model.off", force="mesh", process=False)
        write_off(
            trimesh.Trimesh(mesh.vertices * 0.95, mesh.faces, process=False),
            root / "meshes" / synset / f"{model}.off",
        )
    return root


def eval_args(meshes: Path, data: Path, out: Path, *extra: str) -> list[str]:
    return ["eval", "--meshes", meshes, "--data", data, "--split", SPLIT, "--out", out, "--n-samples", N_SAMPLES,
            "--bootstrap", "50", "--no-progress", *extra]  # fmt: skip


def rows_by_shape(out: Path) -> dict[str, dict]:
    from aonet.evaluate import read_rows

    return {f"{r['synset']}/{r['model']}": r for r in read_rows(out / "per_shape.csv")}


def summary_of(out: Path) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    summary.pop("seconds_per_shape")  # timing: the only entry that may differ between runs
    return summary


def off_path(meshes: Path, key: tuple[str, str]) -> Path:
    return meshes / "meshes" / key[0] / f"{key[1]}.off"


# ---------------------------------------------------------------------------------------- bad predictions
def _cut_to_60_percent(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(0.6 * len(data))])


def _negative_index(path: Path) -> None:
    lines = path.read_text().splitlines()
    lines[-1] = "3 0 1 -1"
    path.write_text("\n".join(lines) + "\n")


def _index_out_of_range(path: Path) -> None:
    lines = path.read_text().splitlines()
    n_vertices = int(lines[1].split()[0])
    lines[-1] = f"3 0 1 {n_vertices}"
    path.write_text("\n".join(lines) + "\n")


def _times_1e30(path: Path) -> None:
    from aonet.meshio import write_off

    mesh = trimesh.load(path, force="mesh", process=False)
    write_off(trimesh.Trimesh(mesh.vertices * 1e30, mesh.faces, process=False), path)


def _nan_vertex(path: Path) -> None:
    lines = path.read_text().splitlines()
    lines[2] = "nan 0 0"
    path.write_text("\n".join(lines) + "\n")


def _garbage(path: Path) -> None:
    path.write_bytes(b"\x00\xffnot a mesh")


@pytest.mark.parametrize("damage, kind", [
    (_cut_to_60_percent, "truncated"),  # was scored as a valid smaller mesh (issue: IoU 0.080 instead of 0.190)
    (_negative_index, "bad_index"),  # numpy wrap-around: was accepted
    (_index_out_of_range, "bad_index"),  # was an IndexError that aborted the whole evaluation
    (_times_1e30, "out_of_range"),  # was IndexError: index 4294967295 from the KD-tree
    (_nan_vertex, "non_finite"),
    (_garbage, "unreadable"),
])  # fmt: skip
def test_bad_prediction_is_named_and_scored_empty(data, meshes, tmp_path, capsys, damage, kind):
    shapes = shapes_of(data)
    bad = shapes[1]
    damage(off_path(meshes, bad))
    out = tmp_path / "eval"
    result = run_cli(eval_args(meshes, data, out), capsys)
    assert "Traceback" not in result.stderr
    assert result.code == EXIT_PARTIAL, result.stderr  # finished; a bad input is named in the summary
    key = f"{bad[0]}/{bad[1]}"
    rows = rows_by_shape(out)
    assert len(rows) == len(shapes)
    assert rows[key]["unreadable"] and rows[key]["empty"] and rows[key]["problem"].startswith(f"{kind}:")
    assert rows[key]["iou"] == 0.0 and rows[key]["chamfer_l1"] == pytest.approx(
        math.sqrt(3)
    )  # ONet's empty values
    assert rows[key]["normal_consistency"] == -1.0 and rows[key]["fscore"] == 0.0
    assert all(r["iou"] > 0.2 and not r["unreadable"] for k, r in rows.items() if k != key)
    summary = summary_of(out)
    assert summary["unreadable"] == [key] and summary["bad_predictions"][key].startswith(kind)
    assert summary["bad_prediction_kinds"] == {kind: 1} and summary["n_empty"] == 1
    assert key in result.stdout and "bad meshes (scored as empty): 1" in result.stdout


def test_missing_mesh_counts_as_empty_and_partial(data, meshes, tmp_path, capsys):
    shapes = shapes_of(data)
    off_path(meshes, shapes[0]).unlink()
    result = run_cli(eval_args(meshes, data, tmp_path / "eval"), capsys)
    assert result.code == EXIT_PARTIAL and "missing meshes (scored as empty): 1" in result.stdout
    assert summary_of(tmp_path / "eval")["missing"] == [f"{shapes[0][0]}/{shapes[0][1]}"]


# ------------------------------------------------------------------------------------------ bad ground truth
def _with_nan(path: Path, key: str) -> None:
    with np.load(path) as npz:
        arrays = dict(npz)
    values = arrays[key].astype(np.float32)
    values[3] = np.nan
    arrays[key] = values.astype(arrays[key].dtype)
    np.savez(path, **arrays)


def _with_inf(path: Path, key: str) -> None:
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays[key] = arrays[key].astype(np.float32)
    arrays[key][0, 1] = np.inf
    np.savez(path, **arrays)


def _without_key(path: Path, key: str) -> None:
    with np.load(path) as npz:
        arrays = {k: v for k, v in npz.items() if k != key}
    np.savez(path, **arrays)


def _wrong_shape(path: Path, key: str) -> None:
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays[key] = arrays[key][:, :2]
    np.savez(path, **arrays)


@pytest.mark.parametrize("file, key, damage, says", [
    ("pointcloud.npz", "points", _with_nan, "non-finite"),  # was IndexError: index 4294967295 (KD-tree)
    ("points.npz", "points", _with_nan, "non-finite"),  # silently changed IoU from 0.190 to 0.143
    ("pointcloud.npz", "normals", _with_inf, "non-finite"),  # silently NaN normal consistency
    ("pointcloud.npz", "normals", _without_key, "no normals"),
    ("points.npz", "points", _wrong_shape, "shape"),
])  # fmt: skip
def test_bad_ground_truth_names_the_file_or_is_skipped(
    data, meshes, tmp_path, capsys, file, key, damage, says
):
    shapes = shapes_of(data)
    bad = shapes[2]
    gt_copy = tmp_path / "data"
    shutil.copytree(data, gt_copy)
    damage(gt_copy / bad[0] / bad[1] / file, key)
    out = tmp_path / "eval"
    line = assert_clean_failure(
        run_cli(eval_args(meshes, gt_copy, out), capsys), EXIT_USAGE, file, bad[1], says
    )
    assert "--skip-bad-gt" in line
    scored_before = rows_by_shape(out)
    assert len(scored_before) == 2  # the shapes before the bad one are kept, for a rerun to resume

    result = run_cli(eval_args(meshes, gt_copy, out, "--skip-bad-gt"), capsys)
    assert "Traceback" not in result.stderr and result.code == EXIT_PARTIAL, result.stderr
    key_name = f"{bad[0]}/{bad[1]}"
    summary = summary_of(out)
    assert list(summary["skipped_bad_gt"]) == [key_name] and file in summary["skipped_bad_gt"][key_name]
    assert summary["n_shapes"] == len(shapes) - 1 and key_name not in rows_by_shape(out)
    assert "skipped for bad ground truth: 1" in result.stdout
    rows = rows_by_shape(out)
    assert all(
        rows[k]["seconds"] == r["seconds"] for k, r in scored_before.items()
    )  # resumed, not scored again


# ----------------------------------------------------------------------------------------------- options
@pytest.mark.parametrize("option, value", [
    ("--n-samples", "0"),  # was: worst-case scores for every non-empty mesh
    ("--n-samples", "-5"),
    ("--fscore-threshold", "-1"),  # was accepted
    ("--fscore-threshold", "0"),
    ("--fscore-threshold", "nan"),
])  # fmt: skip
def test_bad_options_are_refused_before_anything_is_written(data, meshes, tmp_path, capsys, option, value):
    out = tmp_path / "eval"
    args = [a for a in eval_args(meshes, data, out) if a != N_SAMPLES and a != "--n-samples"]
    result = run_cli([*args, option, value], capsys)
    assert_clean_failure(result, EXIT_USAGE, option)
    assert not out.exists()


def test_python_api_refuses_bad_options(data, meshes, tmp_path):
    from aonet.errors import AonetError
    from aonet.evaluate import evaluate
    from aonet.metrics import eval_mesh, fscore

    with pytest.raises(AonetError, match="--n-samples"):
        evaluate(meshes, data, SPLIT, tmp_path / "e", n_samples=0, progress=False)
    with pytest.raises(AonetError, match="--fscore-threshold"):
        evaluate(meshes, data, SPLIT, tmp_path / "e", fscore_threshold=-1.0, progress=False)
    box = trimesh.creation.box()
    cloud = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match="n_samples"):
        eval_mesh(box, cloud, cloud, cloud, np.zeros(10, bool), n_samples=0)
    with pytest.raises(ValueError, match="threshold"):
        fscore(np.zeros(3), np.zeros(3), threshold=-1.0)
    huge = trimesh.Trimesh(box.vertices * 1e30, box.faces, process=False)
    with pytest.raises(ValueError, match="mesh vertices"):
        eval_mesh(huge, cloud, cloud, cloud, np.zeros(10, bool), n_samples=100)


# -------------------------------------------------------------------------------------------- output folder
@pytest.fixture
def no_scoring(monkeypatch):
    """Fail the test if any shape gets scored (the output check must come before the first shape)."""
    import aonet.metrics

    def refuse(*args, **kwargs):
        raise AssertionError("a shape was scored before the output folder was checked")

    monkeypatch.setattr(aonet.metrics, "eval_mesh", refuse)


@pytest.mark.parametrize("where", ["file", "under_file"])
def test_unusable_out_fails_before_the_first_shape(data, meshes, tmp_path, no_scoring, where):
    """Was discovered only after scoring every shape (~30 min for ONet's test split), losing them all."""
    from aonet.evaluate import evaluate

    blocker = tmp_path / "taken"
    blocker.write_text("a file\n")
    out = blocker if where == "file" else blocker / "eval"
    with pytest.raises(OSError) as info:
        evaluate(meshes, data, SPLIT, out, n_samples=int(N_SAMPLES), progress=False)
    assert str(blocker) in str(info.value.filename)
    assert blocker.read_text() == "a file\n"


def test_unusable_out_is_one_line_with_exit_os(data, meshes, tmp_path, capsys, no_scoring):
    from aonet.errors import EXIT_OS

    blocker = tmp_path / "taken"
    blocker.write_text("a file\n")
    assert_clean_failure(run_cli(eval_args(meshes, data, blocker), capsys), EXIT_OS, str(blocker))


# ------------------------------------------------------------------------------------------------- resume
def test_interrupted_eval_resumes_to_the_uninterrupted_summary(data, meshes, tmp_path, capsys, monkeypatch):
    """A run that dies after 3 shapes (and a last row torn by the kill), then the same command again: only the
    remaining shapes are scored and summary.json, table.md and the rows equal an uninterrupted run's."""
    import aonet.metrics

    shapes = shapes_of(data)
    full, part = tmp_path / "full", tmp_path / "part"
    assert run_cli(eval_args(meshes, data, full), capsys).code == EXIT_OK

    real = aonet.metrics.eval_mesh
    calls = []

    def dies_after_three(*args, **kwargs):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(aonet.metrics, "eval_mesh", dies_after_three)
    result = run_cli(eval_args(meshes, data, part), capsys)
    assert result.code == 130 and "rerun the same command" in result.stderr
    text = (part / "per_shape.csv").read_text()
    assert text.count("\n") == 1 + 3
    (part / "per_shape.csv").write_text(
        text[: len(text) - 40]
    )  # the kill tore the last row: 2 rows left whole

    calls.clear()
    monkeypatch.setattr(aonet.metrics, "eval_mesh", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    assert run_cli(eval_args(meshes, data, part), capsys).code == EXIT_OK
    assert len(calls) == len(shapes) - 2  # the torn row's shape again, and the rest
    assert summary_of(part) == summary_of(full)
    assert (part / "table.md").read_text() == (full / "table.md").read_text()
    strip = lambda rows: {k: {f: v for f, v in r.items() if f != "seconds"} for k, r in rows.items()}  # noqa: E731
    assert strip(rows_by_shape(part)) == strip(rows_by_shape(full))
    assert list(rows_by_shape(part)) == [f"{s}/{m}" for s, m in shapes]  # rewritten in the split's order

    calls.clear()  # complete: a rerun scores nothing and writes the same summary
    assert run_cli(eval_args(meshes, data, part), capsys).code == EXIT_OK
    assert calls == [] and summary_of(part) == summary_of(full)


@pytest.mark.slow
def test_killed_subprocess_eval_resumes(data, meshes, tmp_path, capsys):
    """`kill -9` of a real `python -m aonet eval` once some rows are on disk; the rerun finishes the rest."""
    full, part = tmp_path / "full", tmp_path / "part"
    slow = ["--n-samples", "100000"]  # ~0.1 s per shape, so that the kill lands mid-way
    assert run_cli([*eval_args(meshes, data, full), *slow], capsys).code == EXIT_OK
    args = [str(a) for a in eval_args(meshes, data, part)] + slow
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen([sys.executable, "-m", "aonet", *args, "--threads", "1"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    csv_file = part / "per_shape.csv"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_file.is_file() and csv_file.read_text().count("\n") >= 3:
                break
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    rows_left = csv_file.read_text().count("\n") - 1
    assert 2 <= rows_left < len(shapes_of(data)) and not (part / "summary.json").exists()  # killed mid-way
    assert run_cli([*eval_args(meshes, data, part), *slow], capsys).code == EXIT_OK
    assert summary_of(part) == summary_of(full)


def test_rerun_with_other_settings_is_refused(data, meshes, tmp_path, capsys):
    out = tmp_path / "eval"
    assert run_cli(eval_args(meshes, data, out), capsys).code == EXIT_OK
    before = tree_hash(out)
    for option, value, name in (
        ("--n-samples", "2000", "n_samples"),
        ("--fscore-threshold", "0.02", "fscore_threshold"),
        ("--seed", "1", "seed"),
    ):
        args = eval_args(meshes, data, out)
        args[args.index("--n-samples") + 1] = "2000" if option == "--n-samples" else N_SAMPLES
        if option != "--n-samples":
            args += [option, value]
        line = assert_clean_failure(run_cli(args, capsys), EXIT_USAGE, str(out), name, "--overwrite")
        assert value in line
    other_split = [*eval_args(meshes, data, out)]
    other_split[other_split.index("--split") + 1] = "val"
    assert_clean_failure(run_cli(other_split, capsys), EXIT_USAGE, "split")
    assert tree_hash(out) == before  # nothing mixed, nothing lost
    assert (
        run_cli([*eval_args(meshes, data, out), "--overwrite", "--fscore-threshold", "0.02"], capsys).code
        == EXIT_OK
    )
    assert summary_of(out)["units"]["fscore"].startswith("F-score at d = 0.02")


def test_rows_of_a_changed_mesh_are_scored_again(data, meshes, tmp_path, capsys):
    out = tmp_path / "eval"
    assert run_cli(eval_args(meshes, data, out), capsys).code == EXIT_OK
    shapes = shapes_of(data)
    key = f"{shapes[0][0]}/{shapes[0][1]}"
    before = rows_by_shape(out)
    _cut_to_60_percent(off_path(meshes, shapes[0]))  # regenerated (here: broken) after the first evaluation
    assert run_cli(eval_args(meshes, data, out), capsys).code == EXIT_PARTIAL
    after = rows_by_shape(out)
    assert after[key]["problem"].startswith("truncated") and not before[key]["problem"]
    assert all(after[k]["seconds"] == before[k]["seconds"] for k in before if k != key)  # the others kept


def test_old_or_foreign_per_shape_csv_is_not_mixed(data, meshes, tmp_path, capsys):
    out = tmp_path / "eval"
    out.mkdir()
    (out / "per_shape.csv").write_text("synset,model,iou\n03001627,x,0.5\n")
    before = tree_hash(out)
    assert_clean_failure(
        run_cli(eval_args(meshes, data, out), capsys), EXIT_USAGE, "per_shape.csv", "--overwrite"
    )
    assert tree_hash(out) == before
    assert run_cli([*eval_args(meshes, data, out), "--overwrite"], capsys).code == EXIT_OK
