"""Generate meshes for a dataset split with a trained run, in ONet's output layout.

`generate(run, data_root, split, out)` writes ``out/meshes/<synset>/<model>.off`` (the layout of ONet's
`generate.py`, so `aonet eval` scores either), the input image the network saw as ``out/input/<synset>/<model>.png``,
per-mesh timings in ``out/generation.csv`` (a row appended as each mesh is written) and a summary in
``out/generation.json``. Meshes are in the normalised object frame of the data. Existing meshes are kept unless
`overwrite`, so an interrupted run resumes; a folder whose generation.json records other extraction options is
refused then (its meshes would mix with new ones made otherwise).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from aonet import threads
from aonet.errors import AonetError
from aonet.extract import ExtractOptions
from aonet.fileio import atomic_write_json
from aonet.meshio import write_off
from aonet.shards import batch_label, batches, part_dir, task_progress

if TYPE_CHECKING:
    from aonet.executors import Executor

TIMING_FIELDS = (
    "synset", "model", "vertices", "faces", "points_evaluated",
    "seconds_load", "seconds_encode", "seconds_field", "seconds_mise", "seconds_marching_cubes",
    "seconds_simplify", "seconds_refine", "seconds_extract", "seconds_total",
)  # fmt: skip


def mesh_path(out_dir: str | os.PathLike, synset: str, model: str) -> Path:
    """Where `generate` writes (and `evaluate` looks for) one shape's mesh: out/meshes/<synset>/<model>.off."""
    return Path(out_dir) / "meshes" / synset / f"{model}.off"


def _save_image(image: torch.Tensor, path: Path) -> None:
    """(3, H, W) float in [0, 1] -> PNG."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    array = (image.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    Image.fromarray(array).save(path)


def _dataset(cfg: Any, data_root: str | os.PathLike, split: str, categories: list[str] | str | None) -> Any:
    """The split as the run sees it: view 000 of each shape at the run's image size."""
    from aonet.data import ShapeNetDataset

    return ShapeNetDataset(
        data_root, split, categories, img_size=cfg.data.img_size, n_points=1, random_view=False
    )


def _load(
    run_dir: str | os.PathLike,
    data_root: str | os.PathLike,
    split: str,
    categories: list[str] | str | None,
    device: str | torch.device | None,
) -> tuple[Any, Any, Any, torch.device]:
    """(config, model on `device`, `_dataset`, device) of a run."""
    from aonet.checkpoint import load_model, read_config
    from aonet.device import select_device

    cfg = read_config(run_dir)
    device = select_device(device)
    model = load_model(run_dir, device=device)
    return cfg, model, _dataset(cfg, data_root, split, categories), device


def _options_record(options: ExtractOptions, threshold: float) -> dict[str, Any]:
    """The "options" entry of generation.json: the extraction options with the iso-level used."""
    return {**asdict(options), "threshold": threshold}


def options_mismatch(out_dir: str | os.PathLike, options: ExtractOptions, threshold: float) -> str | None:
    """Why the meshes in `out_dir` may not be what `options` (at iso-level `threshold`) would make, by the
    options its generation.json records; None when they are the same or nothing is recorded (no earlier run)."""
    path = Path(out_dir) / "generation.json"
    if not path.is_file():
        return None
    try:
        recorded = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        recorded = None
    recorded = recorded.get("options") if isinstance(recorded, dict) else None
    if not isinstance(recorded, dict):
        return f"{path} does not say which extraction options made them (unreadable or no 'options')"
    wanted = json.loads(json.dumps(_options_record(options, threshold)))  # as JSON gives it back
    if recorded == wanted:
        return None
    diff = [f"{k} {recorded.get(k, '(none)')} -> {v}" for k, v in wanted.items() if recorded.get(k) != v]
    diff += [f"{k} {recorded[k]} -> (none)" for k in recorded if k not in wanted]
    return f"{path} records other extraction options than asked ({', '.join(diff)})"


def _check_kept_meshes(out: Path, options: ExtractOptions, threshold: float, overwrite: bool) -> None:
    """Refuse to keep meshes that other extraction options made (a resumed run would mix the two silently)."""
    if overwrite or not any((out / "meshes").glob("*/*.off")):
        return
    why = options_mismatch(out, options, threshold)
    if why:
        raise AonetError(
            f"{out}: has meshes that a run would keep, but {why}; make them again with overwrite=True "
            "(`aonet generate --overwrite`) or write to another folder"
        )


def _start_timing_file(path: Path, overwrite: bool) -> None:
    """Write the header of a generation.csv unless it has rows to keep (a rerun appends to them; a last line torn
    by a kill is dropped first, its mesh not being there)."""
    data = b"" if overwrite or not path.is_file() else path.read_bytes()
    complete = data[: data.rfind(b"\n") + 1]
    if not complete:
        with path.open("w", newline="") as f:
            csv.DictWriter(f, fieldnames=TIMING_FIELDS).writeheader()
    elif complete != data:
        with path.open("r+b") as f:
            f.truncate(len(complete))


def _generate_meshes(
    model: Any,
    dataset: Any,
    indices: Any,
    out: Path,
    options: ExtractOptions,
    threshold: float,
    device: torch.device,
    *,
    overwrite: bool,
    save_inputs: bool,
    timing_file: Path,
    bar: Any = None,
) -> tuple[list[dict[str, Any]], int]:
    """Mesh (and input image) of each dataset index in `indices` (iterated; a tqdm bar shows progress), each
    timing row appended to `timing_file` as its mesh is written. Returns (timing rows, meshes kept as they were)."""
    from aonet.device import synchronize

    rows: list[dict[str, Any]] = []
    skipped = 0
    for idx in indices:
        synset, model_id = dataset.models[idx]
        target = mesh_path(out, synset, model_id)
        if target.exists() and not overwrite:
            skipped += 1
            continue
        threads.adapt()  # per mesh: threads for the cores other processes leave free now (aonet.threads)
        t0 = time.perf_counter()
        item = dataset[idx]
        t1 = time.perf_counter()
        with torch.no_grad():  # not inference_mode: refinement needs the code in autograd-capable form
            code = model.encode(item["image"][None].to(device))[0]
        synchronize(device)
        t2 = time.perf_counter()
        mesh, stats = options.extract(model, code, tau=threshold, device=device)
        t3 = time.perf_counter()
        if (
            save_inputs
        ):  # before the mesh, whose file marks the shape done (a killed worker's shape is redone)
            _save_image(item["image"], out / "input" / synset / f"{model_id}.png")
        target.parent.mkdir(parents=True, exist_ok=True)
        write_off(mesh, target)
        seconds = stats["seconds"]
        row = {
            "synset": synset, "model": model_id, "vertices": len(mesh.vertices), "faces": len(mesh.faces),
            "points_evaluated": stats["points_evaluated"], "seconds_load": t1 - t0, "seconds_encode": t2 - t1,
            "seconds_field": seconds["field"], "seconds_mise": seconds["mise"],
            "seconds_marching_cubes": seconds["marching_cubes"], "seconds_simplify": seconds["simplify"],
            "seconds_refine": seconds["refine"], "seconds_extract": t3 - t2, "seconds_total": time.perf_counter() - t0,
        }  # fmt: skip
        rows.append(row)
        with timing_file.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=TIMING_FIELDS).writerow(
                {k: (f"{v:.6f}" if isinstance(v, float) else v) for k, v in row.items()}
            )
        if bar is not None:
            bar.set_postfix(
                mesh_s=f"{row['seconds_encode'] + row['seconds_extract']:.2f}", faces=len(mesh.faces)
            )
    return rows, skipped


@dataclass(frozen=True)
class _GenerateJob:
    """What a generate task needs besides its shapes (picklable: sent to executor tasks)."""

    run_dir: str
    data_root: str
    split: str
    categories: list[str] | str | None
    out: str
    options: ExtractOptions
    device: str  # as the task names it (Ray gives each GPU task its GPU as "cuda")
    threads: int  # torch threads per task: its CPUs
    overwrite: bool
    save_inputs: bool


def _generate_batch(task: tuple[_GenerateJob, int, list[int]]) -> dict[str, Any]:
    """Executor task: the meshes of a batch of dataset indices into OUT (as `generate`), timing rows appended to
    the task's own OUT/.parts/<index>/generation.csv. Returns {"rows": timing rows, "skipped": count}."""
    job, index, batch = task
    threads.set_threads(job.threads)
    cfg, model, dataset, device = _load(job.run_dir, job.data_root, job.split, job.categories, job.device)
    threshold = cfg.train.threshold if job.options.threshold is None else job.options.threshold
    timing_file = part_dir(job.out, index) / "generation.csv"
    timing_file.parent.mkdir(parents=True, exist_ok=True)
    _start_timing_file(timing_file, overwrite=False)  # a retried task appends to its first attempt's rows
    rows, skipped = _generate_meshes(
        model, dataset, batch, Path(job.out), job.options, threshold, device,
        overwrite=job.overwrite, save_inputs=job.save_inputs, timing_file=timing_file,
    )  # fmt: skip
    return {"rows": rows, "skipped": skipped}


def _merge_timing_parts(out: Path, order: list[tuple[str, str]]) -> None:
    """Append the timing rows that tasks left in OUT/.parts/*/generation.csv to OUT/generation.csv, in `order`
    (a local run's; the last row of a shape written twice, none of shapes outside `order`), then delete the parts."""
    root = part_dir(out)
    if not root.is_dir():
        return
    found: dict[tuple[str, str], dict[str, str]] = {}
    for path in sorted(root.glob("*/generation.csv")):
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                if None not in row and None not in row.values():  # a line torn by a kill: its mesh is redone
                    found[(row["synset"], row["model"])] = row
    rank = {key: i for i, key in enumerate(order)}
    with (out / "generation.csv").open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=TIMING_FIELDS)
        for key in sorted((k for k in found if k in rank), key=rank.__getitem__):
            writer.writerow(found[key])
    shutil.rmtree(root, ignore_errors=True)


def _task_device(device: str | torch.device | None, executor: Executor) -> tuple[str, float]:
    """(device named in the tasks, GPUs per task) for `device` as the user gave it. "auto": CUDA when the
    executor's cluster has GPUs (`cluster_gpus`; else when this machine has one), else the CPU. A CUDA device
    becomes "cuda" with one GPU per task (Ray shows each task only its own GPU, as cuda:0).

    Raises:
        AonetError: a CUDA device asked for on a cluster without GPUs (its tasks would wait forever).
    """
    cluster_gpus = getattr(executor, "cluster_gpus", None)
    gpus = cluster_gpus() if cluster_gpus is not None else float(torch.cuda.device_count())
    if device is None or str(device) == "auto":
        return ("cuda", 1.0) if gpus > 0 else ("cpu", 0.0)
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise AonetError(f"unknown device {device!r} ({exc})") from None
    if chosen.type != "cuda":
        return str(chosen), 0.0
    if gpus <= 0:
        raise AonetError(f"--device {device}: the {executor.name} cluster has no GPUs (use --device cpu)")
    return "cuda", 1.0


def _generate_sharded(
    executor: Executor, job: _GenerateJob, dataset: Any, indices: list[int], gpus: float, progress: bool
) -> tuple[list[dict[str, Any]], int]:
    """The meshes of `indices` not there yet (unless `job.overwrite`), in batches as executor tasks
    (`_generate_batch`); their timing rows then appended to OUT/generation.csv in the order of a local run.
    Returns (timing rows in that order, meshes kept as they were)."""
    from tqdm import tqdm

    from aonet.executors import Resources

    out = Path(job.out)
    order = [dataset.models[i] for i in indices]
    if job.overwrite:
        shutil.rmtree(part_dir(out), ignore_errors=True)
    _merge_timing_parts(out, order)  # left by a killed sharded run: its meshes are there
    todo = [i for i in indices if job.overwrite or not mesh_path(out, *dataset.models[i]).exists()]
    groups = batches(todo)
    labels = [batch_label(group, lambda i: "/".join(dataset.models[i])) for group in groups]
    bar = tqdm(total=len(groups), desc=f"generate ({executor.name})", unit="task", disable=not progress,
               dynamic_ncols=True)  # fmt: skip
    try:
        results = executor.map(_generate_batch, [(job, i, group) for i, group in enumerate(groups)],
                               resources=Resources(cpus=job.threads, gpus=gpus), labels=labels,
                               on_progress=task_progress(bar)) if groups else []  # fmt: skip
    finally:
        bar.close()
        _merge_timing_parts(out, order)  # also when some task failed
    rows = [row for result in results for row in result["rows"]]
    return rows, len(indices) - len(todo) + sum(result["skipped"] for result in results)


def generate(
    run_dir: str | os.PathLike,
    data_root: str | os.PathLike,
    split: str = "test",
    out_dir: str | os.PathLike = "generation",
    *,
    categories: list[str] | str | None = None,
    options: ExtractOptions | None = None,
    device: str | torch.device | None = None,
    limit: int | None = None,
    overwrite: bool = False,
    save_inputs: bool = True,
    progress: bool = True,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """Reconstruct every shape of a split from its first view (view 000, as ONet's test protocol).

    Args:
        run_dir: run directory (or weights file) of a trained model (`aonet.load_model`).
        data_root: dataset in ONet's layout; split: which `<split>.lst`.
        out_dir: output folder (created).
        categories: names or synsets to restrict to (default: all of the dataset).
        options: extraction settings (default: ONet's, in fp32, so that scores do not depend on the hardware).
        device: torch device (default: cuda > mps > cpu).
        limit: only the first `limit` shapes of each category (for quick looks).
        overwrite: regenerate meshes that already exist. Without it, meshes already in out_dir are kept (an
            interrupted run resumes), and a folder whose generation.json records other extraction options (or
            none) is refused with AonetError: kept and new meshes would come from different settings.
        save_inputs: also write the input image of each shape.
        progress: show a progress bar.
        executor: where the meshes are made (`aonet.executors`): None or a "local" one: here, one by one;
            another (Ray): batches of shapes as tasks (`aonet.shards`) writing into OUT on a shared filesystem,
            one CPU thread each (and one GPU each on CUDA), their timing rows merged into generation.csv in the
            order of a local run. Meshes and input images are the same bytes as a local run's with the same
            thread count; generation.json is equal but for the timings ("mean_seconds",
            "mean_seconds_per_mesh"), and "threads" is the tasks' count. A local run's "threads" is the count
            at its start: it follows the free cores from mesh to mesh (`aonet.threads`).

    Returns:
        summary dict (also written to out/generation.json, "complete": true; at the start the same file gets
        run, options, device and "complete": false, so that an interrupted run's options are on record):
        counts, mean seconds per mesh and per stage, options, run, device.
    """
    from tqdm import tqdm

    options = options or ExtractOptions(bf16=False)
    sharded = executor is not None and executor.name != "local"
    if sharded:
        from aonet.checkpoint import load_model, read_config

        task_device, gpus = _task_device(device, executor)
        cfg = read_config(run_dir)
        load_model(run_dir, device="cpu")  # a bad run fails here, once, not in every task
        dataset, device, n_threads = _dataset(cfg, data_root, split, categories), torch.device(task_device), 1
    else:
        n_threads = threads.adapt()  # the count at the start (and a first load reading: it adapts per mesh)
        cfg, model, dataset, device = _load(run_dir, data_root, split, categories, device)
    threshold = cfg.train.threshold if options.threshold is None else options.threshold
    indices = dataset.first_per_category(limit)
    if not indices:
        raise AonetError(f"{data_root}: split {split!r} has no shapes")
    out = Path(out_dir)
    _check_kept_meshes(out, options, threshold, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    record = {"run": str(run_dir), "data": str(data_root), "split": split, "device": str(device),
              "threads": n_threads, "options": _options_record(options, threshold)}  # fmt: skip
    atomic_write_json(out / "generation.json", {**record, "complete": False})  # what an interrupted run made

    timing_file = (
        out / "generation.csv"
    )  # one row appended per mesh as it is written: a rerun keeps earlier rows
    _start_timing_file(timing_file, overwrite)
    if sharded:
        paths = [str(Path(p).absolute()) for p in (run_dir, data_root, out)]  # the same in tasks of any cwd
        job = _GenerateJob(paths[0], paths[1], split, categories, paths[2], options, task_device, n_threads,
                           overwrite, save_inputs)  # fmt: skip
        rows, skipped = _generate_sharded(executor, job, dataset, indices, gpus, progress)
    else:
        bar = tqdm(indices, desc="generate", unit="mesh", disable=not progress, dynamic_ncols=True)
        rows, skipped = _generate_meshes(model, dataset, bar, out, options, threshold, device, overwrite=overwrite,
                                         save_inputs=save_inputs, timing_file=timing_file, bar=bar)  # fmt: skip

    def mean(key: str) -> float | None:
        return float(np.mean([r[key] for r in rows])) if rows else None

    summary = {
        **record,
        "complete": True,
        "generated": len(rows),
        "skipped_existing": skipped,
        "empty": sum(r["faces"] == 0 for r in rows),
        "mean_seconds": {k[len("seconds_"):]: mean(k) for k in TIMING_FIELDS if k.startswith("seconds_")},
        "mean_seconds_per_mesh": mean("seconds_encode") + mean("seconds_extract") if rows else None,
        "mean_points_evaluated": mean("points_evaluated"),
    }  # fmt: skip
    atomic_write_json(out / "generation.json", summary)
    return summary
