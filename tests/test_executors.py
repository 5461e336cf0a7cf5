"""aonet.executors and `aonet experiment --executor ray / --gpus`: results in item order, one failed task named
without losing the others, local == pool == Ray; the tiny 2 x 2 grid gives the same tables through Ray as in this
process, a worker SIGKILLed mid-cell is retried and resumes from its checkpoint, and two CPU slots run cells at
the same time with the same results.

Threads: every process that trains here runs one torch thread (this one by `set_threads(1)`, Ray and pool workers
by AONET_THREADS=1 in their environment), so the exact comparisons compare the same arithmetic.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
from badinput import assert_clean_failure, run_cli, run_cli_subprocess

from aonet.errors import AonetError
from aonet.executors import LocalExecutor, PoolExecutor, Progress, Resources, make_executor, parse_slots

TESTS = Path(__file__).resolve().parent

# ------------------------------------------------------------------------------------------------ trivial tasks


def square_unless_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is refused")
    return x * x


def record_then_square(item: tuple[str, int]) -> int:
    """Writes a marker per item (so a test sees which tasks ran), then squares (3 raises)."""
    folder, x = item
    Path(folder, f"ran_{x}").touch()
    return square_unless_three(x)


def count_then_square(item: tuple[str, int]) -> int:
    """Appends a line per attempt to attempts_<x>, then squares (3 raises; 2 raises Interrupted the first time, as
    a trainer stopped by SIGTERM does after saving its checkpoint)."""
    from aonet.errors import Interrupted

    folder, x = item
    with Path(folder, f"attempts_{x}").open("a") as f:
        f.write(f"{os.getpid()}\n")
    if x == 2 and len(Path(folder, "attempts_2").read_text().split()) == 1:
        raise Interrupted("stopped by SIGTERM", 143)
    return square_unless_three(x)


def _attempts(folder: Path) -> dict[int, int]:
    return {int(p.name.split("_")[1]): len(p.read_text().split()) for p in folder.glob("attempts_*")}


def die_once_then_square(item: tuple[str, int]) -> tuple[int, int]:
    """The first attempt at an item SIGKILLs its own worker process (a system failure); a retry returns x*x."""
    folder, x = item
    marker = Path(folder, f"died_{x}")
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x, os.getpid()


def test_local_map_keeps_order_and_names_the_failed_task(tmp_path):
    seen: list[Progress] = []
    assert LocalExecutor().map(square_unless_three, [5, 1, 4]) == [25, 1, 16]
    with pytest.raises(AonetError) as info:
        LocalExecutor().map(
            record_then_square,
            [(str(tmp_path), x) for x in range(5)],
            labels=[f"cell{x}" for x in range(5)],
            on_progress=seen.append,
        )
    message = str(info.value)
    assert "1 of 5 tasks failed: cell3" in message and "three is refused" in message and "\n" not in message
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f"ran_{x}" for x in range(5)
    ]  # 4 ran after 3 failed
    assert (seen[-1].done, seen[-1].running, seen[-1].failed, seen[-1].total) == (4, 0, 1, 5)


def test_executor_choices_are_checked(monkeypatch):
    assert parse_slots("0, 1,cpu") == ["0", "1", "cpu"]
    for bad in ("", "gpu0", "-1"):
        with pytest.raises(AonetError, match="--gpus"):
            parse_slots(bad)
    with pytest.raises(AonetError, match="--gpus with --executor ray"):
        make_executor("ray", gpus="0,1")
    with pytest.raises(AonetError, match="--address auto: only for --executor ray"):
        make_executor("local", address="auto")
    with pytest.raises(AonetError, match="needs --gpus"):
        make_executor("pool")
    with pytest.raises(AonetError, match="CUDA device 99 requested"):
        make_executor(gpus="99")
    assert isinstance(make_executor(), LocalExecutor)
    assert isinstance(make_executor(gpus="cpu,cpu"), PoolExecutor)  # no process starts before map


def test_without_ray_the_cli_says_how_to_install_it_in_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError, as without the extra
    with pytest.raises(AonetError, match=r"pip install 'aonet\[cluster\]'"):
        make_executor("ray")
    result = run_cli(
        ["experiment", "--data", tmp_path, "--out", tmp_path / "exp", "--executor", "ray"], capsys
    )
    line = assert_clean_failure(result, 2, "--executor ray")
    assert "pip install 'aonet[cluster]'" in line
    assert not (tmp_path / "exp").exists()


@pytest.mark.parametrize(
    "options, named",
    [
        (["--gpus", "gpu0"], "--gpus"),
        (["--gpus", "0,1", "--executor", "ray"], "--gpus with --executor ray"),
        (["--address", "auto"], "--address auto: only for --executor ray"),
    ],
)
def test_experiment_cli_refuses_bad_executor_options(options, named, tmp_path, capsys):
    result = run_cli(["experiment", "--data", tmp_path, "--out", tmp_path / "exp", *options], capsys)
    assert_clean_failure(result, 2, named)
    assert not (tmp_path / "exp").exists()


def test_pool_equals_local_and_retries_a_killed_worker(tmp_path):
    items = [(str(tmp_path), x) for x in range(4)]
    with PoolExecutor(["cpu", "cpu"], retries=1) as pool:
        assert pool.map(square_unless_three, [5, 1, 4, 2]) == LocalExecutor().map(
            square_unless_three, [5, 1, 4, 2]
        )
        with pytest.raises(AonetError, match=r"1 of 4 tasks failed: task 3 .*three is refused"):
            pool.map(count_then_square, items)
        assert _attempts(tmp_path) == {0: 1, 1: 1, 2: 2, 3: 1}  # Interrupted retried, an exception not
        results = pool.map(die_once_then_square, items)
    assert [r[0] for r in results] == [0, 1, 4, 9]
    for x in range(4):  # each item ran again in a fresh worker: not the pid that died
        assert results[x][1] != int((tmp_path / f"died_{x}").read_text())


# ------------------------------------------------------------------------------------------------ Ray


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray cluster (2 CPUs) for this module, shut down after it. Its workers inherit AONET_THREADS=1
    and this folder on PYTHONPATH (they import this module's task functions), also for other drivers' jobs."""
    ray = pytest.importorskip("ray")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AONET_THREADS", "1")
        mp.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p))
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def test_ray_equals_local_names_failures_and_retries_a_killed_worker(ray_cluster, tmp_path):
    from aonet.executors import RayExecutor

    ray_executor = RayExecutor()  # Ray is initialised: joins it, and close() leaves it running
    assert not ray_executor.started
    seen: list[Progress] = []
    assert ray_executor.map(square_unless_three, [5, 1, 4], on_progress=seen.append) == [25, 1, 16]
    assert seen[0].running == 2 and seen[-1].done == 3  # 2 CPUs, 1 CPU per task: 2 run at once
    with pytest.raises(
        AonetError, match=r"1 of 4 tasks failed: task 3 \(first error, task 3: ValueError: three"
    ):
        ray_executor.map(
            count_then_square, [(str(tmp_path), x) for x in range(4)], resources=Resources(cpus=0.5)
        )
    assert _attempts(tmp_path) == {0: 1, 1: 1, 2: 2, 3: 1}  # Interrupted retried, an exception not
    results = ray_executor.map(die_once_then_square, [(str(tmp_path), x) for x in range(2)])
    assert [r[0] for r in results] == [0, 1]
    assert all(results[x][1] != int((tmp_path / f"died_{x}").read_text()) for x in range(2))
    ray_executor.close()
    import ray

    assert ray.is_initialized()


def test_cells_ask_a_gpu_cluster_for_one_gpu_each():
    from aonet.experiment import cell_resources

    class GpuCluster:
        name = "ray"

        def cluster_gpus(self) -> float:
            return 8.0

    assert cell_resources(GpuCluster(), "auto") == Resources(cpus=1.0, gpus=1.0)
    assert cell_resources(GpuCluster(), "cuda:0") == Resources(cpus=1.0, gpus=1.0)
    assert cell_resources(GpuCluster(), "cpu") == Resources(cpus=1.0, gpus=0.0)
    assert cell_resources(LocalExecutor(), "auto") == Resources(cpus=1.0, gpus=0.0)


# ------------------------------------------------------------------------------------------------ the grid

GRID = [
    "--categories",
    "chair,table",
    "--variants",
    "none,attn12",
    "--preset",
    "tiny",
    "--max-steps",
    "6",
    "--limit",
    "1",
    "--no-progress",
    "--resolution0",
    "16",
    "--upsampling-steps",
    "0",
    "--set",
    "train.validate_every=3",
    "train.checkpoint_every=2",
]
"""test_experiment's tiny grid, shorter: 6 steps, a checkpoint every 2 (the kill test resumes from one)."""
PAUSE_AT = 5
"""The kill test's worker stops at this step (its latest checkpoint is step 4) until it is killed."""


def _argv(data: Path, out: Path, *extra: str) -> list[str]:
    return ["experiment", "--data", str(data), "--out", str(out), *GRID, *extra]


def _numbers(out: Path) -> dict:
    """What must not depend on the executor: each cell's scores, the selection, the tables, the manifest."""
    result = json.loads((out / "experiment.json").read_text())
    cells = {c["cell"]: {k: c[k] for k in ("val_iou", "test", "test_mean")} for c in result["cells"]}
    tables = {p.name: p.read_text() for p in sorted(out.glob("table*.*"))}
    return {
        "cells": cells,
        "selected": result["selected"],
        "tables": tables,
        "ensemble": (out / "ensemble.json").read_text(),
    }


@pytest.fixture(scope="module")
def local_grid(tiny_data, tmp_path_factory) -> Path:
    """The grid run by the local executor (one thread, in this process): the reference."""
    import torch

    from aonet import threads
    from aonet.cli import main

    out = tmp_path_factory.mktemp("local") / "exp"
    before = torch.get_num_threads()
    threads.set_threads(1)
    try:
        assert main(_argv(tiny_data, out)) == 0
    finally:
        torch.set_num_threads(before)
    return out


def test_ray_grid_gives_the_local_tables(ray_cluster, local_grid, tiny_data, tmp_path):
    """`aonet experiment --executor ray --address ADDR` from another process, on the module's cluster."""
    out = tmp_path / "exp"
    result = run_cli_subprocess(
        _argv(tiny_data, out, "--executor", "ray", "--address", ray_cluster),
        timeout=400,
        env={"AONET_THREADS": "1"},
    )
    assert result.code == 0, result.stderr[-3000:]
    assert "cells 4/4 done (0 cached), 0 running, 0 failed" in result.stderr
    assert _numbers(out) == _numbers(local_grid)
    progress = json.loads((out / "experiment.json").read_text())["progress"]
    assert progress == {"executor": "ray", "total": 4, "done": 4, "running": 0, "failed": 0, "cached": 0}


class _PauseOnce:
    """A Ray executor whose tasks run `pause_then_run_cell`: the test's hook into the worker process."""

    def __init__(self, executor, folder: Path):
        self.executor, self.folder, self.name = executor, folder, "ray"

    def map(self, fn, items, **kw):
        return self.executor.map(pause_then_run_cell, [(str(self.folder), item) for item in items], **kw)

    def cluster_gpus(self) -> float:
        return 0.0


def pause_then_run_cell(item: tuple[str, dict]):
    """In a Ray worker: the first attempt writes its pid and sleeps at step PAUSE_AT (killed there by the test);
    a later attempt records the first step it trains (PAUSE_AT after a resume from step 4, 1 after a restart)."""
    import aonet.training
    from aonet.experiment import run_cell_task

    folder, spec = item
    first = not Path(folder, "pid").exists()
    real_train = aonet.training.train

    def train(*args, **kwargs):
        def on_step(step: int, loss: float) -> None:
            if first and step == PAUSE_AT:
                Path(folder, "pid.tmp").write_text(str(os.getpid()))
                os.replace(Path(folder, "pid.tmp"), Path(folder, "pid"))
                time.sleep(300)
            if not first and not Path(folder, "resumed_at").exists():
                Path(folder, "resumed_at").write_text(str(step))

        return real_train(*args, on_step=on_step, **kwargs)

    aonet.training.train = train
    try:
        return run_cell_task(spec)
    finally:
        aonet.training.train = real_train


def test_worker_killed_mid_cell_is_retried_resumes_and_gives_the_local_result(
    ray_cluster, local_grid, tiny_data, tmp_path
):
    from aonet.cli import build_parser
    from aonet.cli.args import extract_options
    from aonet.executors import RayExecutor
    from aonet.experiment import run_experiment

    hooks = tmp_path / "hooks"
    hooks.mkdir()
    pid_file = hooks / "pid"
    during: dict = {}  # experiment.json while the cell is paused

    def kill_when_paused() -> None:
        deadline = time.monotonic() + 300
        while not pid_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        if pid_file.exists():
            during.update(json.loads((tmp_path / "exp" / "experiment.json").read_text()))
            os.kill(int(pid_file.read_text()), signal.SIGKILL)

    killer = threading.Thread(target=kill_when_paused, daemon=True)
    killer.start()
    args = build_parser().parse_args(
        _argv(tiny_data, tmp_path / "exp", "--categories", "chair", "--variants", "none")
    )
    result = run_experiment(
        tiny_data,
        tmp_path / "exp",
        categories=args.categories,
        variants=args.variants,
        preset=args.preset,
        overrides=args.set,
        max_steps=args.max_steps,
        limit=args.limit,
        generate_options=extract_options(args),
        progress=False,
        executor=_PauseOnce(RayExecutor(), hooks),
    )
    killer.join(timeout=10)
    assert pid_file.exists(), "the worker never reached the pause"
    assert during["progress"] == {
        "executor": "ray",
        "total": 1,
        "done": 0,
        "running": 1,
        "failed": 0,
        "cached": 0,
    }
    assert (hooks / "resumed_at").read_text() == str(PAUSE_AT)  # resumed from its step-4 checkpoint
    (cell,) = result["cells"]
    reference = _numbers(local_grid)["cells"]["chair__none"]
    assert {k: cell[k] for k in ("val_iou", "test", "test_mean")} == reference
    assert result["progress"]["done"] == 1 and result["progress"]["failed"] == 0


class _Barrier:
    """A pool whose tasks run `barrier_then_run_cell` (the test's hook into the worker processes)."""

    def __init__(self, executor, folder: Path, parties: int):
        self.executor, self.folder, self.parties, self.name = executor, folder, parties, executor.name

    def map(self, fn, items, **kw):
        return self.executor.map(
            barrier_then_run_cell, [(str(self.folder), self.parties, item) for item in items], **kw
        )


def barrier_then_run_cell(item: tuple[str, int, dict]):
    """In a pool worker: wait (at most 120 s) until `parties` cells have started, then run the cell; the start and
    end times are written to <cell>.span. Cells run one after another would never pass the barrier."""
    from aonet.experiment import run_cell_task

    folder, parties, spec = item
    name = f"{spec['category']}__{spec['variant']}"
    Path(folder, f"{name}.started").touch()
    deadline = time.monotonic() + 120
    while len(list(Path(folder).glob("*.started"))) < parties and time.monotonic() < deadline:
        time.sleep(0.05)
    start = time.time()
    result = run_cell_task(spec)
    Path(folder, f"{name}.span").write_text(json.dumps([start, time.time()]))
    return result


def test_gpus_pool_runs_cells_at_once_with_the_sequential_results(
    local_grid, tiny_data, tmp_path, monkeypatch
):
    """`--gpus cpu,cpu` (`make_executor(gpus=...)`): two CPU slots stand for two GPUs; the two cells of a category
    train at the same time (a barrier both must reach) and score exactly as in the sequential run."""
    from aonet.cli import build_parser
    from aonet.cli.args import extract_options
    from aonet.experiment import run_experiment

    monkeypatch.setenv("AONET_THREADS", "1")  # inherited by the pool's workers
    hooks = tmp_path / "hooks"
    hooks.mkdir()
    args = build_parser().parse_args(
        _argv(tiny_data, tmp_path / "exp", "--categories", "chair", "--gpus", "cpu,cpu")
    )
    assert args.gpus == ["cpu", "cpu"]
    with make_executor(gpus=args.gpus) as pool:
        result = run_experiment(
            tiny_data,
            tmp_path / "exp",
            categories=args.categories,
            variants=args.variants,
            preset=args.preset,
            overrides=args.set,
            max_steps=args.max_steps,
            limit=args.limit,
            generate_options=extract_options(args),
            progress=False,
            executor=_Barrier(pool, hooks, parties=2),
        )
    (start_a, end_a), (start_b, end_b) = (json.loads(p.read_text()) for p in sorted(hooks.glob("*.span")))
    assert start_a < end_b and start_b < end_a  # the two cells' intervals overlap
    ours = {c["cell"]: {k: c[k] for k in ("val_iou", "test", "test_mean")} for c in result["cells"]}
    reference = _numbers(local_grid)["cells"]
    assert ours == {name: reference[name] for name in ("chair__none", "chair__attn12")}
    assert result["progress"]["executor"] == "pool" and result["progress"]["done"] == 2
