"""`aonet quickstart`: from nothing to a report in minutes on a CPU, offline (timings: BENCHMARKS.md).

Builds a small procedural set (`aonet.data.build_synthetic`), trains a no-attention and an attention (attn12)
model on it for a fixed number of steps (a small model, 64 px images), reconstructs the test images
(`aonet.generate`), scores them (`aonet.evaluate`) and writes report.md / report.html with the table and one PNG
grid per test shape: input | ground truth | each model's mesh. Training is measured in steps, so the result does
not depend on how busy the machine is; a per-model time cap is only a safety limit, and a model it stops is
reported as degraded (in the log and in the report). Every stage resumes if the folder is reused
(`aonet.variant.run_variant`); a model stopped short is trained on to its steps by the next run.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from aonet.config import Config

log = logging.getLogger("aonet.quickstart")

MODEL_OVERRIDES = (
    "model.c_dim=64", "model.hidden_size=64", "model.n_blocks=3", "model.encoder_width=16",
    "model.encoder_blocks=1,1,1,1", "data.img_size=64", "data.n_points=1024", "data.workers=0",
    "train.batch_size=16", "train.lr=1e-3", "train.lr_schedule=cosine", "train.lr_decay=0.05",
    "train.log_every=50", "train.val_points=20000", "train.val_batch_size=8", "data.cache_mb=512",
)  # fmt: skip
"""The quickstart model: ONet's architecture at a small size (trains in minutes on a CPU). lr 1e-3 decayed to 5e-5
by a cosine over the run's max_steps (`_train_config`): test mesh IoU
0.384 / 0.387 against 0.336 / 0.346 at a constant 1e-3 (seeds 0 / 1, 1,000 steps, BENCHMARKS.md "Demo"). The set
(~40 MB) stays in memory (`data.cache_mb`): after the first epoch no file is read, ~20% off each step."""


@dataclass
class QuickstartSettings:
    """Sizes of the quickstart run (the defaults' time on a CPU: BENCHMARKS.md)."""

    categories: tuple[str, ...] = ("airplane", "chair", "table")
    shapes_per_category: int = 80
    """Split 70/10/20 by the builder: 56 train, 8 val, 16 test shapes per category (far fewer overfit)."""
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
    categories=("chair", "table"),
    shapes_per_category=5,
    n_views=2,
    n_points=5000,
    n_surface=2000,
    max_steps=20,
    train_seconds=60,
    validate_every=10,
    resolution0=16,
    upsampling_steps=0,
    eval_samples=2000,
)
"""Settings for tests and smoke runs (seconds, meaningless numbers)."""


DATA_FIELDS = ("categories", "shapes_per_category", "n_views", "img_size", "n_points", "n_surface")
"""The settings the data set is built from: a folder built with other ones is refused (its finished shapes would
be kept as they are, mixing the two)."""


def run_quickstart(
    out_dir: str | os.PathLike, settings: QuickstartSettings | None = None, *, progress: bool = True
) -> Path:
    """Build data, train, reconstruct, evaluate, report. Returns the path of report.html.

    Layout: out_dir/{data, runs/<variant>, gen/<variant>, eval/<variant>, grids/*.png, report.md, report.html,
    quickstart.json (the settings)}. A rerun into the same folder resumes every stage (`aonet.variant`); other
    data settings (`DATA_FIELDS`) are refused, other evaluation or extraction settings redo those stages.

    Raises:
        AonetError: `out_dir` holds a quickstart built with other data settings.
    """
    from aonet.data import BuildSettings, build_synthetic
    from aonet.evaluate import format_table
    from aonet.extract import ExtractOptions
    from aonet.variant import VariantDirs, run_variant

    s = settings or QuickstartSettings()
    out = Path(out_dir)
    _check_folder(out, s)
    t0 = time.monotonic()

    def stage(msg: str) -> None:
        log.info(f"[quickstart {time.monotonic() - t0:5.0f} s] {msg}")

    data = out / "data"
    stage(f"building {s.shapes_per_category} synthetic shapes x {len(s.categories)} categories -> {data}")
    build_synthetic(
        data,
        list(s.categories),
        s.shapes_per_category,
        progress=progress,
        settings=BuildSettings(
            n_views=s.n_views, img_size=s.img_size, n_points=s.n_points, n_surface=s.n_surface
        ),
    )
    gens, tables, scores = {}, {}, {}
    warnings: list[str] = []
    extract = ExtractOptions(resolution0=s.resolution0, upsampling_steps=s.upsampling_steps, bf16=False)
    for variant in s.variants:
        label = "no attention" if variant == "none" else f"attention ({variant})"
        cfg = _train_config(s, variant, data)
        dirs = VariantDirs(run=out / "runs" / variant, gen=out / "gen" / variant, eval=out / "eval" / variant)
        stage(f"'{variant}': {s.max_steps} training steps, then the test images reconstructed and scored")
        done = run_variant(
            cfg, dirs, extract=extract, n_samples=s.eval_samples, progress=progress, label=variant
        )
        if not done.complete:
            warning = _degraded_warning(label, done.trained["step"], s)
            log.warning(f"aonet quickstart: WARNING: {warning}")
            warnings.append(warning)
        gens[label] = dirs.gen
        tables[f"{label} — test split"] = format_table(done.evaluation)
        scores[label] = (
            done.evaluation["mean"]["iou"]["mean"],
            done.trained["step"],
            done.trained.get("elapsed_s"),
        )

    from aonet.data import ShapeNetDataset
    from aonet.report import write_report, write_shape_grids

    shapes = ShapeNetDataset(data, "test", n_points=1).models
    stage(f"rendering {len(shapes)} comparison grids")
    grids = write_shape_grids(out / "grids", data, shapes, gens)
    md, page = write_report(
        out,
        title="aonet quickstart report",
        intro=_intro(s, out, cfg.train.batch_size, scores),
        tables=tables,
        grids=grids,
        extra=[f"Total time: {time.monotonic() - t0:.0f} s."],
        warnings=warnings,
    )
    stage(f"report: {page} (and {md})")
    for warning in warnings:  # repeated last, where a reader of the log looks
        log.warning(f"aonet quickstart: WARNING: {warning}")
    return page


def _check_folder(out: Path, s: QuickstartSettings) -> None:
    """Create `out` and record the settings in out/quickstart.json; refuse a folder whose record names other data
    settings (a folder without a record, from an older aonet, is taken as it is)."""
    from aonet.errors import AonetError
    from aonet.fileio import atomic_write_json

    record = out / "quickstart.json"
    wanted = json.loads(json.dumps(asdict(s)))
    if record.is_file():
        try:
            recorded = json.loads(record.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise AonetError(f"{record}: corrupt ({exc}); delete it or choose another --out") from None
        differ = [k for k in DATA_FIELDS if recorded.get(k) != wanted[k]]
        if differ:
            was = ", ".join(f"{k}={recorded.get(k)!r}" for k in differ)
            raise AonetError(
                f"{out}: its data set was built with {was}; these settings ask "
                f"{', '.join(f'{k}={wanted[k]!r}' for k in differ)}: choose another --out (or delete "
                f"{out} to start over)"
            )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(record, wanted)


def _train_config(s: QuickstartSettings, variant: str, data: Path) -> Config:
    """The quickstart model's training config for `variant` (the tiny preset at `MODEL_OVERRIDES` sizes)."""
    from aonet.config import apply_overrides, get_config

    schedule = f"train.lr_decay_steps={s.max_steps}"  # the cosine spans the run
    cfg = apply_overrides(get_config(f"tiny+{variant}"), [*MODEL_OVERRIDES, schedule, *s.overrides])
    cfg.data.root = str(data)
    cfg.data.img_size = s.img_size
    cfg.train.max_steps, cfg.train.max_time = s.max_steps, s.train_seconds
    cfg.train.validate_every = cfg.train.checkpoint_every = s.validate_every
    return cfg


def _degraded_warning(label: str, steps: int, s: QuickstartSettings) -> str:
    return (
        f"'{label}' trained only {steps} of its {s.max_steps} steps: the {s.train_seconds:g} s "
        f"safety limit stopped it (a busy or slow machine), so its result is degraded and not the demo's. "
        f"Run the same command again to finish its training, or raise --train-seconds."
    )


def _intro(s: QuickstartSettings, out: Path, batch_size: int, scores: dict[str, tuple]) -> list[str]:
    return [
        "A first look at aonet on a procedural data set (`aonet quickstart`): a small ONet with and without "
        "self-attention in its encoder, each trained for a fixed number of steps (minutes on a CPU). "
        "The numbers say the pipeline works; "
        "they are not the paper's (which trains full-size models for days on real ShapeNet).",
        f"Data: {len(s.categories)} categories ({', '.join(s.categories)}), {s.shapes_per_category} shapes each, "
        f"{s.n_views} views at {s.img_size} px, split 70/10/20. Built in {out / 'data'}.",
        f"Models: {s.max_steps} training steps each (batch {batch_size}); "
        + "; ".join(
            f"{k}: {v[1]} steps"
            + (f" in {v[2]:.0f} s" if v[2] is not None else "")
            + f", test mesh IoU {v[0]:.3f}"
            for k, v in scores.items()
        )
        + ".",
    ]
