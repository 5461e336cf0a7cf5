"""build-data, generate and eval with a non-local executor (`aonet.shards`): the shapes go out as batched tasks and
the driver merges what they wrote. Equal to a local run: byte-identical shape folders and meshes, the same
per_shape.csv rows and summaries but for the timings. First with an in-process executor that runs the tasks last
first (so that a merge relying on completion order would fail), then on a local Ray cluster (`ray.init(num_cpus=2)`)
through the CLI, and without Ray: a one-line install hint."""

from __future__ import annotations

import csv
import json
import os
import pickle
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

import aonet.shards
from aonet.cli import main
from aonet.evaluate import evaluate
from aonet.extract import ExtractOptions
from aonet.generate import TIMING_FIELDS, generate

SPLIT = "train"  # conftest's tiny_data: 2 categories x 2 train shapes
OPTIONS = ExtractOptions(resolution0=16, upsampling_steps=1, bf16=False)
EXTRACT_FLAGS = ["--resolution0", "16", "--upsampling-steps", "1", "--no-bf16"]
BUILD = dict(n_views=1, img_size=32, n_points=2000, n_surface=1000)  # 2 categories x 3 shapes
BUILD_FLAGS = ["--views", "1", "--img-size", "32", "--points", "2000", "--surface-points", "1000"]
EVAL = dict(n_samples=5000, bootstrap=100)
TIMINGS = {"mean_seconds", "mean_seconds_per_mesh"}
"""generation.json entries that legitimately differ between runs."""
TIMING_COLUMNS = [name for name in TIMING_FIELDS if name.startswith("seconds_")]
"""generation.csv columns that legitimately differ between runs."""


class LastFirst:
    """An executor running each task here, in reverse order, on a pickled copy of its item (as a remote worker
    gets it); results in item order. Records (function name, items, resources, labels) of each `map`."""

    name = "last-first"

    def __init__(self, stop_after: int | None = None):
        self.calls: list[tuple[str, list, object, list]] = []
        self.stop_after = stop_after  # raise KeyboardInterrupt after this many tasks (a Ctrl-C in the driver)

    def map(self, fn, items, *, resources=None, labels=None, on_progress=None):
        from aonet.executors import Progress

        items = list(items)
        self.calls.append((fn.__name__, items, resources, list(labels or [])))
        results: list = [None] * len(items)
        for n, i in enumerate(reversed(range(len(items)))):
            if self.stop_after is not None and n == self.stop_after:
                raise KeyboardInterrupt
            results[i] = fn(pickle.loads(pickle.dumps(items[i])))
            if on_progress:
                on_progress(Progress(total=len(items), done=n + 1))
        return results


def files(root: Path) -> dict[str, bytes]:
    """Every file under `root` by relative path -> its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def rows_without(path: Path, *columns: str) -> list[dict[str, str]]:
    """The rows of a CSV as strings, without `columns` (the timings)."""
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k not in columns} for row in csv.DictReader(f)]


def tiny_dataset_models(root: Path) -> list[tuple[str, str]]:
    """(synset, model) of the split in dataset order."""
    from aonet.data import ShapeNetDataset

    return list(ShapeNetDataset(root, SPLIT, n_points=1).models)


def without(summary: dict, keys: set[str]) -> dict:
    return {k: v for k, v in summary.items() if k not in keys}


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """An untrained tiny model (its meshes are blobs, which is all a comparison needs)."""
    from aonet.checkpoint import save_model
    from aonet.config import get_config
    from aonet.models import build_model

    torch.manual_seed(0)
    cfg = get_config("tiny")
    out = tmp_path_factory.mktemp("run")
    save_model(build_model(cfg.model), out, config=cfg)
    return out


@pytest.fixture(scope="module")
def local(tiny_data, run, tmp_path_factory) -> dict[str, Path]:
    """A local generate (1 torch thread, as the tasks run) and eval of the train split: the reference."""
    root = tmp_path_factory.mktemp("local")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        generate(run, tiny_data, SPLIT, root / "gen", options=OPTIONS, device="cpu", progress=False)
    finally:
        torch.set_num_threads(before)
    evaluate(root / "gen", tiny_data, SPLIT, root / "eval", progress=False, **EVAL)
    return {"gen": root / "gen", "eval": root / "eval"}


@pytest.fixture
def two_per_task(monkeypatch):
    """Batches of 2 shapes (4 shapes -> 2 tasks), so that merges see several shapes per task."""
    monkeypatch.setattr(aonet.shards, "MIN_TASKS", 2)


def assert_same_eval(out: Path, reference: Path) -> None:
    assert rows_without(out / "per_shape.csv", "seconds") == rows_without(
        reference / "per_shape.csv", "seconds"
    )
    got, want = (json.loads((d / "summary.json").read_text()) for d in (out, reference))
    assert without(got, {"seconds_per_shape"}) == without(want, {"seconds_per_shape"})
    assert (out / "table.md").read_text() == (reference / "table.md").read_text()
    assert not (out / aonet.shards.PARTS).exists()


def assert_same_generation(gen: Path, reference: Path, *, summary: bool = True) -> None:
    """Meshes and input images byte-identical, timing rows equal but for the timings, and (`summary`: a run from
    scratch) in the same order, generation.json equal but for the timings."""
    for sub in ("meshes", "input"):
        assert files(gen / sub) == files(reference / sub) and files(gen / sub)
    if summary:
        got, want = (json.loads((d / "generation.json").read_text()) for d in (gen, reference))
        assert without(got, TIMINGS) == without(want, TIMINGS)
    got_rows, want_rows = (rows_without(d / "generation.csv", *TIMING_COLUMNS) for d in (gen, reference))
    if summary:
        assert got_rows == want_rows
    else:  # a resumed run: rows in the order the meshes were made, as a resumed local run writes them
        assert sorted(got_rows, key=str) == sorted(want_rows, key=str)
    assert not (gen / aonet.shards.PARTS).exists()


# ------------------------------------------------------------------------------------------- without Ray (unit)


def test_batches_are_contiguous_and_bounded():
    from aonet.shards import batch_label, batches

    items = list(range(1000))
    groups = batches(items, max_per_task=16, min_tasks=64)
    assert [x for g in groups for x in g] == items and {len(g) for g in groups[:-1]} == {16}
    assert [len(g) for g in batches(list(range(10)), min_tasks=4)] == [3, 3, 3, 1]
    assert [len(g) for g in batches(list(range(5)), min_tasks=64)] == [1] * 5 and batches([]) == []
    assert batch_label(["a", "b", "c"], str) == "a .. c (3 shapes)" and batch_label(["a"], str) == "a"


def test_sharded_eval_equals_local(tiny_data, local, tmp_path, two_per_task):
    executor = LastFirst()
    evaluate(local["gen"], tiny_data, SPLIT, tmp_path / "eval", progress=False, executor=executor, **EVAL)
    assert_same_eval(tmp_path / "eval", local["eval"])
    ((name, items, resources, labels),) = executor.calls
    assert name == "_score_batch" and [len(item[2]) for item in items] == [2, 2] and resources.cpus == 1
    assert labels[0].endswith("(2 shapes)")


def test_sharded_eval_resumes_what_a_killed_or_interrupted_run_scored(
    tiny_data, local, tmp_path, two_per_task
):
    """Ctrl-C after one task: its rows are kept; a driver killed outright leaves its tasks' parts: merged first.
    Either way the rerun scores only the rest and ends equal to the local run."""
    from aonet.errors import Interrupted
    from aonet.evaluate import RowLog, _score_batch

    out = tmp_path / "eval"
    with pytest.raises(Interrupted):
        evaluate(
            local["gen"], tiny_data, SPLIT, out, progress=False, executor=LastFirst(stop_after=1), **EVAL
        )
    assert len(rows_without(out / "per_shape.csv")) == 2  # the last task's 2 shapes, run first
    executor = LastFirst()
    evaluate(local["gen"], tiny_data, SPLIT, out, progress=False, executor=executor, **EVAL)
    assert_same_eval(out, local["eval"])
    ((_, items, _, _),) = executor.calls
    assert sum(len(item[2]) for item in items) == 2  # only the 2 shapes left

    killed = (
        tmp_path / "killed"
    )  # its driver's log, and one task's part with one shape, as kill -9 leaves them
    job = replace(items[0][0], out=str(killed))
    with RowLog(killed, job.settings):
        pass
    first = rows_without(local["eval"] / "per_shape.csv")[0]
    _score_batch((job, 7, [(first["synset"], first["category"], first["model"])]))
    assert (killed / aonet.shards.PARTS / "000007" / "per_shape.csv").is_file()
    executor = LastFirst()
    evaluate(local["gen"], tiny_data, SPLIT, killed, progress=False, executor=executor, **EVAL)
    assert_same_eval(killed, local["eval"])
    assert sum(len(item[2]) for item in executor.calls[0][1]) == 3


def test_sharded_eval_bad_ground_truth_as_local(tiny_data, local, tmp_path, two_per_task):
    """The same error as a local run for a corrupt points.npz; with skip_bad_gt the same summary."""
    import shutil

    from aonet.errors import AonetError

    data = tmp_path / "data"
    shutil.copytree(tiny_data, data)
    synset, model = tiny_dataset_models(data)[2]
    (data / synset / model / "points.npz").write_bytes(b"not a zip")
    messages = []
    for name, executor in (("local", None), ("sharded", LastFirst())):
        with pytest.raises(AonetError) as error:
            evaluate(local["gen"], data, SPLIT, tmp_path / name, progress=False, executor=executor, **EVAL)
        messages.append(str(error.value))
        evaluate(local["gen"], data, SPLIT, tmp_path / name, progress=False, executor=executor, skip_bad_gt=True,
                 overwrite=True, **EVAL)  # fmt: skip
    assert messages[0] == messages[1] and "points.npz" in messages[0]
    assert_same_eval(tmp_path / "sharded", tmp_path / "local")
    assert list(json.loads((tmp_path / "local" / "summary.json").read_text())["skipped_bad_gt"]) == [
        f"{synset}/{model}"
    ]


def test_sharded_generate_equals_local_and_resumes(tiny_data, run, local, tmp_path, two_per_task):
    from aonet.generate import _generate_batch

    executor = LastFirst()
    generate(run, tiny_data, SPLIT, tmp_path / "gen", options=OPTIONS, device="cpu", progress=False,
             executor=executor)  # fmt: skip
    assert_same_generation(tmp_path / "gen", local["gen"])
    ((name, items, resources, _),) = executor.calls
    assert name == "_generate_batch" and [len(item[2]) for item in items] == [2, 2]
    assert (resources.cpus, resources.gpus) == (1, 0)

    # a driver killed after a task made the last mesh: the rerun makes the other 3, timing rows in the local order
    resumed = tmp_path / "resumed"
    _generate_batch((replace(items[0][0], out=str(resumed)), 3, [items[-1][2][-1]]))
    executor = LastFirst()
    summary = generate(run, tiny_data, SPLIT, resumed, options=OPTIONS, device="cpu", progress=False,
                       executor=executor)  # fmt: skip
    assert (summary["generated"], summary["skipped_existing"]) == (3, 1)
    assert sum(len(item[2]) for item in executor.calls[0][1]) == 3
    assert_same_generation(resumed, local["gen"], summary=False)
    made_first = rows_without(resumed / "generation.csv")[0]
    assert (made_first["synset"], made_first["model"]) == tiny_dataset_models(tiny_data)[-1]


def test_sharded_build_is_byte_identical_to_local(synthetic_data, tmp_path, two_per_task):
    from aonet.data import BuildSettings, build_synthetic

    reference = synthetic_data(["chair", "lamp"], 3, **BUILD)
    executor = LastFirst()
    summary = build_synthetic(tmp_path, ["chair", "lamp"], 3, BuildSettings(**BUILD), progress=False,
                              executor=executor)  # fmt: skip
    assert files(tmp_path) == files(reference) and len(files(tmp_path)) > 6 * 4
    assert (summary.total, summary.built, summary.skipped, summary.failed) == (6, 6, 0, [])
    assert [len(item[0]) for item in executor.calls[0][1]] == [3, 3]
    again = build_synthetic(tmp_path, ["chair", "lamp"], 3, BuildSettings(**BUILD), progress=False,
                            executor=LastFirst())  # fmt: skip
    assert (again.built, again.skipped) == (0, 6) and files(tmp_path) == files(reference)


def test_timing_file_drops_a_line_torn_by_a_kill(tmp_path):
    """A generate (or a task of one) killed while appending a row: the rerun cuts the torn line before appending."""
    from aonet.generate import _start_timing_file

    path = tmp_path / "generation.csv"
    _start_timing_file(path, overwrite=False)
    header = path.read_bytes()
    assert header.startswith(b"synset,model,") and header.endswith(b"\r\n")
    path.write_bytes(header + b"03001627,chair_0000,12\r\n" + b"03001627,chair_00")
    _start_timing_file(path, overwrite=False)
    assert path.read_bytes() == header + b"03001627,chair_0000,12\r\n"
    path.write_bytes(b"synset,mo")  # torn header
    _start_timing_file(path, overwrite=False)
    assert path.read_bytes() == header
    path.write_bytes(header + b"03001627,chair_0000,12\r\n")
    _start_timing_file(path, overwrite=True)
    assert path.read_bytes() == header


def test_generate_tasks_get_the_clusters_device():
    """auto follows the cluster's GPUs, one per task; CUDA on a cluster without GPUs is refused (it would wait
    forever), naming the option."""
    from aonet.errors import AonetError
    from aonet.generate import _task_device

    class Cluster(LastFirst):
        def __init__(self, gpus: float):
            super().__init__()
            self.gpus = gpus

        def cluster_gpus(self) -> float:
            return self.gpus

    assert _task_device("auto", Cluster(2)) == ("cuda", 1.0) and _task_device(None, Cluster(0)) == (
        "cpu",
        0.0,
    )
    assert _task_device("cuda:1", Cluster(4)) == ("cuda", 1.0) and _task_device("cpu", Cluster(4)) == (
        "cpu",
        0.0,
    )
    with pytest.raises(AonetError, match="--device cuda: the last-first cluster has no GPUs"):
        _task_device("cuda", Cluster(0))


@pytest.mark.parametrize(
    "argv",
    [
        ["build-data", "--synthetic", "--out", "{tmp}/data"],
        ["generate", "--run", "{tmp}/run", "--data", "{tmp}/data", "--out", "{tmp}/gen"],
        ["eval", "--meshes", "{tmp}/gen", "--data", "{tmp}/data", "--out", "{tmp}/eval"],
    ],
    ids=["build-data", "generate", "eval"],
)
def test_executor_ray_without_ray_says_how_to_install_it(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main([*argv, "--executor", "ray", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # refused before anything was written
    assert main([*argv, "--address", "auto", "--no-progress"]) == 2
    assert "--address auto: only for --executor ray" in capsys.readouterr().err


# ------------------------------------------------------------------------------------- a local Ray cluster (e2e)


@pytest.fixture(scope="module")
def ray_cluster():
    """A 2-CPU Ray instance in this machine for this module's Ray tests, shut down after them."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_build_data_is_byte_identical_to_local(ray_cluster, synthetic_data, tmp_path):
    reference = synthetic_data(["chair", "lamp"], 3, **BUILD)
    argv = [
        "build-data",
        "--synthetic",
        "--categories",
        "chair,lamp",
        "--shapes-per-category",
        "3",
        *BUILD_FLAGS,
    ]
    assert main([*argv, "--out", str(tmp_path), "--executor", "ray", "--no-progress"]) == 0
    assert files(tmp_path) == files(reference) and len(files(tmp_path)) > 6 * 4


def test_ray_generate_equals_local(ray_cluster, tiny_data, run, local, tmp_path):
    gen = tmp_path / "gen"
    argv = ["generate", "--run", str(run), "--data", str(tiny_data), "--split", SPLIT, "--out", str(gen)]
    assert main([*argv, *EXTRACT_FLAGS, "--device", "cpu", "--executor", "ray", "--no-progress"]) == 0
    assert_same_generation(gen, local["gen"])


def test_ray_eval_equals_local(ray_cluster, tiny_data, local, tmp_path):
    out = tmp_path / "eval"
    argv = [
        "eval",
        "--meshes",
        str(local["gen"]),
        "--data",
        str(tiny_data),
        "--split",
        SPLIT,
        "--out",
        str(out),
    ]
    flags = ["--n-samples", str(EVAL["n_samples"]), "--bootstrap", str(EVAL["bootstrap"])]
    assert main([*argv, *flags, "--executor", "ray", "--no-progress"]) == 0
    assert_same_eval(out, local["eval"])
    assert os.environ.get("AONET_THREADS")  # conftest's, untouched


def _holder(path: Path) -> int | None:
    """The id of a process that has `path` open (Linux /proc), or None."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == str(path) for fd in fds):
                return int(pid)
        except OSError:  # gone, or not ours
            continue
    return None


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the worker through /proc")
def test_ray_eval_worker_killed_mid_task_is_retried_and_equal(
    ray_cluster, tiny_data, local, tmp_path, monkeypatch
):
    """SIGKILL to the worker process of a task after it scored its first shape: Ray runs the task again, which
    resumes its part, and the merged result still equals the local run's."""
    from aonet.executors import make_executor

    monkeypatch.setattr(aonet.shards, "MIN_TASKS", 1)  # one task of the 4 shapes
    out = tmp_path / "eval"
    part = aonet.shards.part_dir(out, 0) / "per_shape.csv"
    killed: list[int] = []
    stop = threading.Event()

    def kill_after_one_row() -> None:
        while not stop.is_set() and not killed:
            if (
                part.is_file() and part.read_text().count("\n") >= 2 and (pid := _holder(part))
            ):  # header + a row
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.005)

    killer = threading.Thread(target=kill_after_one_row, daemon=True)
    killer.start()
    try:
        evaluate(local["gen"], tiny_data, SPLIT, out, progress=False, executor=make_executor("ray"), **EVAL)
    finally:
        stop.set()
        killer.join()
    assert killed, "the task ended before its worker could be killed"
    assert_same_eval(out, local["eval"])
