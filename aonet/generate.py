"""Generate meshes for a dataset split with a trained run, in ONet's output layout.

`generate(run, data_root, split, out)` writes ``out/meshes/<synset>/<model>.off`` (the layout of ONet's
`generate.py`, so `aonet eval` scores either), the input image the network saw as ``out/input/<synset>/<model>.png``,
per-mesh timings in ``out/generation.csv`` (a row appended as each mesh is written) and a summary in
``out/generation.json``. Meshes are in the normalised object frame of the data. Existing meshes are kept unless
`overwrite`, so an interrupted run resumes.
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aonet.errors import AonetError
from aonet.extract import ExtractOptions
from aonet.fileio import atomic_write_json
from aonet.meshio import write_off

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
        overwrite: regenerate meshes that already exist.
        save_inputs: also write the input image of each shape.
        progress: show a progress bar.

    Returns:
        summary dict (also written to out/generation.json): counts, mean seconds per mesh and per stage,
        options, run, device.
    """
    from tqdm import tqdm

    from aonet.checkpoint import load_model, read_config
    from aonet.data import ShapeNetDataset
    from aonet.device import select_device, synchronize

    options = options or ExtractOptions(bf16=False)
    cfg = read_config(run_dir)
    device = select_device(device)
    model = load_model(run_dir, device=device)
    threshold = cfg.train.threshold if options.threshold is None else options.threshold
    dataset = ShapeNetDataset(
        data_root, split, categories, img_size=cfg.data.img_size, n_points=1, random_view=False
    )
    indices = dataset.first_per_category(limit)
    if not indices:
        raise AonetError(f"{data_root}: split {split!r} has no shapes")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    rows: list[dict[str, Any]] = []
    skipped = 0
    timing_file = (
        out / "generation.csv"
    )  # one row appended per mesh as it is written: a rerun keeps earlier rows
    if overwrite or not timing_file.is_file() or timing_file.stat().st_size == 0:
        with timing_file.open("w", newline="") as f:
            csv.DictWriter(f, fieldnames=TIMING_FIELDS).writeheader()
    bar = tqdm(indices, desc="generate", unit="mesh", disable=not progress, dynamic_ncols=True)
    for idx in bar:
        synset, model_id = dataset.models[idx]
        target = mesh_path(out, synset, model_id)
        if target.exists() and not overwrite:
            skipped += 1
            continue
        t0 = time.perf_counter()
        item = dataset[idx]
        t1 = time.perf_counter()
        with torch.no_grad():  # not inference_mode: refinement needs the code in autograd-capable form
            code = model.encode(item["image"][None].to(device))[0]
        synchronize(device)
        t2 = time.perf_counter()
        mesh, stats = options.extract(model, code, tau=threshold, device=device)
        t3 = time.perf_counter()
        target.parent.mkdir(parents=True, exist_ok=True)
        write_off(mesh, target)
        if save_inputs:
            _save_image(item["image"], out / "input" / synset / f"{model_id}.png")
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
        bar.set_postfix(mesh_s=f"{row['seconds_encode'] + row['seconds_extract']:.2f}", faces=len(mesh.faces))

    def mean(key: str) -> float | None:
        return float(np.mean([r[key] for r in rows])) if rows else None

    summary = {
        "run": str(run_dir),
        "data": str(data_root),
        "split": split,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "options": {**asdict(options), "threshold": threshold},
        "generated": len(rows),
        "skipped_existing": skipped,
        "empty": sum(r["faces"] == 0 for r in rows),
        "mean_seconds": {k[len("seconds_"):]: mean(k) for k in TIMING_FIELDS if k.startswith("seconds_")},
        "mean_seconds_per_mesh": mean("seconds_encode") + mean("seconds_extract") if rows else None,
        "mean_points_evaluated": mean("points_evaluated"),
    }  # fmt: skip
    atomic_write_json(out / "generation.json", summary)
    return summary
