"""`aonet quickstart`: from nothing to a report in about 10 minutes on 2 idle CPU cores, offline.

Builds a small procedural set (`aonet.data.build_synthetic`), trains a no-attention and an attention (attn12)
model on it for a fixed number of steps (a small model, 64 px images), reconstructs the test images
(`aonet.generate`), scores them (`aonet.evaluate`) and writes report.md / report.html with the table and one PNG
grid per test shape: input | ground truth | each model's mesh. Training is measured in steps, so the result does
not depend on how busy the machine is; a per-model time cap is only a safety limit, and a model it stops is
reported as degraded (in the log and in the report). Every stage resumes if the folder is reused; a model stopped
short is trained on to its steps by the next run.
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
    """Sizes of the quickstart run (defaults: about 10 minutes on 2 idle cores, see BENCHMARKS.md)."""

    categories: tuple[str, ...] = ("airplane", "chair", "table")
    shapes_per_category: int = 80
    """Split 70/10/20 by the builder: 56 train, 8 val, 16 test shapes per category. Fewer shapes overfit: with 12
    (8 train) the test IoU stops rising after ~1,000 steps however long the model trains."""
    n_views: int = 8
    img_size: int = 64
    n_points: int = 20_000
    n_surface: int = 20_000
    variants: tuple[str, ...] = ("none", "attn12")
    max_steps: int = 1000
    """Training steps per model: the result is a function of this, not of the machine's speed."""
    train_seconds: float = 1800.0
    """Safety limit per model in seconds (0 = none), far above an idle machine's time so that a busy one still
    trains every step. A model it stops has fewer steps: the log and the report then say its result is degraded."""
    validate_every: int = 250
    """Validate (and keep the best checkpoint by val IoU, which generates the meshes) every this many steps."""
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
    from aonet.training import train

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
    warnings: list[str] = []
    for variant in s.variants:
        cfg = apply_overrides(get_config(f"tiny+{variant}"), [*MODEL_OVERRIDES, *s.overrides])
        cfg.data.root = str(data)
        cfg.data.img_size = s.img_size
        cfg.train.max_steps, cfg.train.max_time = s.max_steps, s.train_seconds
        cfg.train.validate_every = cfg.train.checkpoint_every = s.validate_every
        run = out / "runs" / variant
        trained = _read_summary(run)
        retrain = trained is None or trained["step"] < s.max_steps  # new, or stopped short by an earlier run
        if retrain:
            limit = f"safety limit {s.train_seconds:g} s" if s.train_seconds > 0 else "no time limit"
            stage(f"training '{variant}' for {s.max_steps} steps ({limit}) -> {run}")
            train(cfg, run, resume=True, progress=progress)
            trained = _read_summary(run)
            assert trained is not None, f"{run}: training wrote no summary"
        else:
            stage(f"'{variant}' already trained ({trained['step']} steps) in {run}")
        label = "no attention" if variant == "none" else f"attention ({variant})"
        if trained["step"] < s.max_steps:
            warning = (f"'{label}' trained only {trained['step']} of its {s.max_steps} steps: the {s.train_seconds:g} s "
                       f"safety limit stopped it (a busy or slow machine), so its result is degraded and not the demo's. "
                       f"Run the same command again to finish its training, or raise --train-seconds.")
            log.warning(f"aonet quickstart: WARNING: {warning}")
            warnings.append(warning)
        stage(f"reconstructing the test images with '{variant}'")
        gen = out / "gen" / variant
        options = ExtractOptions(resolution0=s.resolution0, upsampling_steps=s.upsampling_steps, bf16=False)
        generate(run, data, "test", gen, options=options, overwrite=retrain, progress=progress)
        summary = evaluate(gen, data, "test", out / "eval" / variant, n_samples=s.eval_samples, progress=progress)
        gens[label] = gen
        tables[f"{label} — test split"] = format_table(summary)
        scores[label] = (summary["mean"]["iou"]["mean"], trained["step"], trained.get("elapsed_s"))

    from aonet.data import ShapeNetDataset

    shapes = ShapeNetDataset(data, "test", n_points=1).models
    stage(f"rendering {len(shapes)} comparison grids")
    grids = write_shape_grids(out / "grids", data, shapes, gens)
    intro = [
        "A first look at aonet on a procedural data set (`aonet quickstart`): a small ONet with and without "
        "self-attention in its encoder, each trained for a fixed number of steps (minutes on a CPU). The numbers say the pipeline works; "
        "they are not the paper's (which trains full-size models for days on real ShapeNet).",
        f"Data: {len(s.categories)} categories ({', '.join(s.categories)}), {s.shapes_per_category} shapes each, "
        f"{s.n_views} views at {s.img_size} px, split 70/10/20. Built in {out / 'data'}.",
        f"Models: {s.max_steps} training steps each (batch {cfg.train.batch_size}); "
        + "; ".join(f"{k}: {v[1]} steps" + (f" in {v[2]:.0f} s" if v[2] is not None else "")
                    + f", test mesh IoU {v[0]:.3f}" for k, v in scores.items()) + ".",
    ]
    md, page = write_report(out, title="aonet quickstart report", intro=intro, tables=tables, grids=grids,
                            extra=[f"Total time: {time.monotonic() - t0:.0f} s."], warnings=warnings)
    stage(f"report: {page} (and {md})")
    for warning in warnings:  # repeated last, where a reader of the log looks
        log.warning(f"aonet quickstart: WARNING: {warning}")
    return page


def _read_summary(run: Path) -> dict | None:
    """The run's summary.json (final step, stop reason, seconds), or None before training has finished."""
    path = run / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None
