"""`aonet quickstart`: from nothing to a report in about 10 minutes on 2 CPU cores, offline.

Builds a small procedural set (`aonet.data.build_synthetic`), trains a no-attention and an attention (attn12)
model briefly on it (a small model, 64 px images), reconstructs the test images (`aonet.generate`), scores
them (`aonet.evaluate`) and writes report.md / report.html with the table and one PNG grid per test shape:
input | ground truth | each model's mesh. Every stage resumes if the folder is reused.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("aonet.quickstart")

#: the quickstart model: ONet's architecture at a small size (trains in minutes on a CPU)
MODEL_OVERRIDES = (
    "model.c_dim=64", "model.hidden_size=64", "model.n_blocks=3", "model.encoder_width=16",
    "model.encoder_blocks=1,1,1,1", "data.img_size=64", "data.n_points=1024", "data.workers=0",
    "train.batch_size=16", "train.lr=1e-3", "train.log_every=50", "train.val_points=20000",
    "train.val_batch_size=8",
)  # fmt: skip


@dataclass
class QuickstartSettings:
    """Sizes of the quickstart run (defaults: ≈10 minutes on 2 shared cores)."""

    categories: tuple[str, ...] = ("airplane", "chair", "table")
    shapes_per_category: int = 12
    """Split 70/10/20 by the builder: about 8 train, 1 val, 3 test shapes per category."""
    n_views: int = 8
    img_size: int = 64
    n_points: int = 20_000
    n_surface: int = 20_000
    variants: tuple[str, ...] = ("none", "attn12")
    max_steps: int = 1500
    train_seconds: float = 240.0
    """Time limit per model (the run stops at max_steps or this, whichever first)."""
    validate_every: int = 250
    resolution0: int = 32
    upsampling_steps: int = 1
    eval_samples: int = 20_000
    overrides: tuple[str, ...] = field(default_factory=tuple)
    """Extra `section.field=value` overrides for training."""


FAST = QuickstartSettings(
    categories=("chair", "table"), shapes_per_category=5, n_views=2, n_points=5000, n_surface=2000,
    max_steps=20, train_seconds=60, validate_every=10, resolution0=16, upsampling_steps=0, eval_samples=2000,
)
"""Settings for tests and smoke runs (seconds, meaningless numbers)."""


def run_quickstart(out_dir: str | os.PathLike, settings: QuickstartSettings | None = None, *,
                   progress: bool = True) -> Path:
    """Build data, train, reconstruct, evaluate, report. Returns the path of report.html.

    Layout: out_dir/{data, runs/<variant>, gen/<variant>, eval/<variant>, grids/*.png, report.md, report.html}.
    """
    from aonet.config import apply_overrides, get_config
    from aonet.data import build_synthetic
    from aonet.evaluate import evaluate, format_table
    from aonet.extract import ExtractOptions
    from aonet.generate import generate
    from aonet.report import write_report, write_shape_grids
    from aonet.training import read_log, train

    s = settings or QuickstartSettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()

    def stage(msg: str) -> None:
        log.info(f"[quickstart {time.monotonic() - t0:5.0f} s] {msg}")

    data = out / "data"
    stage(f"building {s.shapes_per_category} synthetic shapes x {len(s.categories)} categories -> {data}")
    build_synthetic(data, list(s.categories), s.shapes_per_category, n_views=s.n_views, img_size=s.img_size,
                    n_points=s.n_points, n_surface=s.n_surface, progress=progress)
    gens, tables, scores = {}, {}, {}
    for variant in s.variants:
        cfg = apply_overrides(get_config(f"tiny+{variant}"), [*MODEL_OVERRIDES, *s.overrides])
        cfg.data.root = str(data)
        cfg.data.img_size = s.img_size
        cfg.train.max_steps, cfg.train.max_time = s.max_steps, s.train_seconds
        cfg.train.validate_every = cfg.train.checkpoint_every = s.validate_every
        run = out / "runs" / variant
        done = (run / "summary.json").is_file()
        stage(f"training '{variant}' (up to {s.max_steps} steps / {s.train_seconds:.0f} s) -> {run}")
        if not done:
            train(cfg, run, resume=True, progress=progress)
        stage(f"reconstructing the test images with '{variant}'")
        gen = out / "gen" / variant
        options = ExtractOptions(resolution0=s.resolution0, upsampling_steps=s.upsampling_steps, bf16=False)
        generate(run, data, "test", gen, options=options, progress=progress)
        summary = evaluate(gen, data, "test", out / "eval" / variant, n_samples=s.eval_samples, progress=progress)
        label = "no attention" if variant == "none" else f"attention ({variant})"
        gens[label] = gen
        tables[f"{label} — test split"] = format_table(summary)
        vals = read_log(run, "val")
        trained = json.loads((run / "summary.json").read_text())
        scores[label] = (summary["mean"]["iou"]["mean"], trained["step"], vals[-1]["val_iou"] if vals else None)

    from aonet.data import ShapeNetDataset

    shapes = ShapeNetDataset(data, "test", n_points=1).models
    stage(f"rendering {len(shapes)} comparison grids")
    grids = write_shape_grids(out / "grids", data, shapes, gens)
    intro = [
        "A first look at aonet on a procedural data set (`aonet quickstart`): a small ONet with and without "
        "self-attention in its encoder, trained for a few minutes on a CPU. The numbers say the pipeline works; "
        "they are not the paper's (which trains full-size models for days on real ShapeNet).",
        f"Data: {len(s.categories)} categories ({', '.join(s.categories)}), {s.shapes_per_category} shapes each, "
        f"{s.n_views} views at {s.img_size} px, split 70/10/20. Built in {out / 'data'}.",
        "Models: " + "; ".join(f"{k}: {v[1]} steps, test mesh IoU {v[0]:.3f}" for k, v in scores.items()) + ".",
    ]
    md, page = write_report(out, title="aonet quickstart report", intro=intro, tables=tables, grids=grids,
                            extra=[f"Total time: {time.monotonic() - t0:.0f} s."])
    stage(f"report: {page} (and {md})")
    return page
