"""One model variant from config to scores: train -> generate -> evaluate into its three folders, stage by stage.

`run_variant` is what a cell of the experiment grid (`aonet.experiment`) and each model of the quickstart
(`aonet.quickstart`) run. Every stage resumes, and a stage whose result is already there is not redone:

- train: skipped when the run's summary.json says it reached `cfg.train.max_steps`; otherwise resumed from its
  latest checkpoint (a run a time limit stopped short is trained on to its steps);
- generate: meshes already written are kept, unless training ran in this call (they came from older weights) or
  the extraction options differ from the ones recorded in GEN/generation.json (then every mesh is made again);
- evaluate: rows already scored are kept, unless the evaluation settings differ from those recorded in
  EVAL/eval_settings.json (then every shape is scored again instead of being refused).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aonet.config import Config
from aonet.extract import ExtractOptions

log = logging.getLogger("aonet.variant")


@dataclass(frozen=True)
class VariantDirs:
    """Where one variant's stages write: the training run, the generated meshes, the evaluation."""

    run: Path
    gen: Path
    eval: Path


@dataclass
class VariantResult:
    """What `run_variant` produced."""

    dirs: VariantDirs
    trained: dict[str, Any]
    """The run's summary.json (step, max_steps, stopped, best, best_step, elapsed_s, ...)."""
    evaluation: dict[str, Any]
    """The `aonet.evaluate.evaluate` summary (per-category "categories", "mean", ...)."""
    retrained: bool
    """Training ran in this call (so the meshes were generated again)."""

    @property
    def complete(self) -> bool:
        """Training reached its max_steps (False: a time limit stopped it short; the result is degraded)."""
        return self.trained["step"] >= self.trained.get("max_steps", 0)


def read_training_summary(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's summary.json (final step, stop reason, seconds), or None before training has finished."""
    path = Path(run_dir) / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def run_variant(
    cfg: Config,
    dirs: VariantDirs,
    *,
    split: str = "test",
    categories: list[str] | None = None,
    extract: ExtractOptions | None = None,
    limit: int | None = None,
    n_samples: int = 100_000,
    progress: bool = True,
    label: str = "",
) -> VariantResult:
    """Train (or resume) `cfg` into `dirs.run`, reconstruct `split` of `cfg.data.root` into `dirs.gen` and score
    it into `dirs.eval`; each stage skipped or resumed as the module docstring says.

    Args:
        cfg: the training config (data.root is the dataset every stage uses; train.device the device).
        dirs: the three output folders.
        split: the split to reconstruct and score. categories: names or synsets (default: those of the dataset).
        extract: extraction options (default: ONet's, in fp32). limit: shapes per category (None = all).
        n_samples: points sampled per predicted mesh by the evaluation (ONet: 100,000).
        progress: progress bars. label: how log lines name this variant.

    Raises:
        AonetError: what a stage refuses (e.g. resuming a run with a different config, rows in `dirs.eval` of
            shapes outside this selection).
    """
    from aonet.evaluate import evaluate
    from aonet.generate import generate

    extract = extract or ExtractOptions(bf16=False)
    tag = f"[{label}] " if label else ""
    trained, retrained = _train(cfg, dirs.run, progress, tag)
    log.info(f"{tag}reconstructing the {split} split -> {dirs.gen}")
    overwrite = retrained or _options_changed(dirs.gen, extract, cfg.train.threshold, tag)
    generate(
        dirs.run,
        cfg.data.root,
        split,
        dirs.gen,
        categories=categories,
        options=extract,
        device=cfg.train.device,
        limit=limit,
        overwrite=overwrite,
        progress=progress,
    )
    log.info(f"{tag}evaluating -> {dirs.eval}")
    rescore = _settings_changed(dirs.eval, cfg.data.root, split, n_samples, tag)
    evaluation = evaluate(
        dirs.gen,
        cfg.data.root,
        split,
        dirs.eval,
        categories=categories,
        n_samples=n_samples,
        limit=limit,
        overwrite=rescore,
        progress=progress,
    )
    return VariantResult(dirs=dirs, trained=trained, evaluation=evaluation, retrained=retrained)


def _train(cfg: Config, run_dir: Path, progress: bool, tag: str) -> tuple[dict[str, Any], bool]:
    """(the run's summary, whether training ran now): trains unless the run already reached max_steps."""
    from aonet.training import train

    trained = read_training_summary(run_dir)
    if trained is not None and trained["step"] >= cfg.train.max_steps:
        log.info(f"{tag}already trained ({trained['step']} steps) in {run_dir}")
        return trained, False
    limit = f"time limit {cfg.train.max_time:g} s" if cfg.train.max_time > 0 else "no time limit"
    log.info(f"{tag}training {cfg.name} for {cfg.train.max_steps} steps ({limit}) -> {run_dir}")
    train(cfg, run_dir, resume=True, progress=progress)
    trained = read_training_summary(run_dir)
    assert trained is not None, f"{run_dir}: training wrote no summary"
    return trained, True


def _options_changed(gen_dir: Path, extract: ExtractOptions, run_threshold: float, tag: str) -> bool:
    """Whether GEN/generation.json records other extraction options than `extract` (meshes to make again)."""
    from aonet.generate import options_mismatch

    threshold = run_threshold if extract.threshold is None else extract.threshold
    why = options_mismatch(gen_dir, extract, threshold)
    if why:
        log.info(f"{tag}{gen_dir}: {why}: making its meshes again")
    return why is not None


def _settings_changed(eval_dir: Path, data_root: str, split: str, n_samples: int, tag: str) -> bool:
    """Whether EVAL holds rows scored with other evaluation settings (or unrecorded ones): score them again."""
    from aonet.evalrows import CSV_NAME, SETTINGS_NAME
    from aonet.evaluate import FSCORE_THRESHOLD, evaluation_settings

    rows = eval_dir / CSV_NAME
    if not rows.is_file() or rows.stat().st_size == 0:
        return False
    wanted = evaluation_settings(
        data_root, split, n_samples=n_samples, seed=0, fscore_threshold=FSCORE_THRESHOLD
    )
    try:
        recorded = json.loads((eval_dir / SETTINGS_NAME).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        recorded = None
    if recorded == wanted:
        return False
    was = (
        "unrecorded settings"
        if not isinstance(recorded, dict)
        else ", ".join(f"{k}={recorded.get(k)!r}" for k in sorted(wanted) if recorded.get(k) != wanted[k])
    )
    log.info(f"{tag}{eval_dir} was scored with {was}: scoring every shape again")
    return True
