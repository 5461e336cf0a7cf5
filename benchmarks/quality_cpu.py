"""Quality on the synthetic 13-category set within ~2 hours on 2 CPU cores: none vs attn12 vs attn34.

What it does (every stage resumes if --out is reused):
  1. builds the procedural set of all 13 Choy categories (`aonet.data.build_synthetic`): --shapes per category
     (default 100: 70 train / 10 val / 20 test; with 30 the models overfit: val loss rose after 1,000 steps),
     8 views at 64 px, 30k occupancy and 30k surface points;
  2. trains ONE all-class model per variant (none, attn12, attn34) — 13 x 3 per-category models do not fit
     2 hours on a CPU — at a reduced size (c_dim 128, hidden 128, 4 decoder blocks, ResNet width 16 with one
     block per layer, 64 px input, batch 32 x 1024 points, Adam 1e-3, bf16 autocast + channels-last), each
     capped at --train-minutes (default 25) or --steps, selecting the best val IoU;
  3. reconstructs every test shape (MISE 32^3 + 1 upsampling step) and scores it (`aonet.evaluate`);
  4. writes per-variant tables (IoU / Chamfer-L1 / NC / F@1% with 95% bootstrap intervals per category) and a
     comparison table to --out/quality.md and quality.json.
Budget on the 2-core box: build ~3 min, training 3 x 25 min, generation + evaluation ~3 x 3 min: about 1 h 30 min. Target (issue 5): the no-attention model reaches mean IoU >= 0.5 on the
synthetic test split; whatever attention does is reported as measured.

Usage:
    python benchmarks/quality_cpu.py --out /tmp/aonet_quality [--shapes 100] [--train-minutes 25] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

OVERRIDES = [
    "model.c_dim=128", "model.hidden_size=128", "model.n_blocks=4", "model.encoder_width=16",
    "model.encoder_blocks=1,1,1,1", "data.img_size=64", "data.n_points=1024", "data.workers=1",
    "train.batch_size=32", "train.lr=1e-3", "train.amp=bf16", "train.validate_every=500",
    "train.checkpoint_every=500", "train.log_every=50", "train.val_points=30000", "train.val_batch_size=16",
]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="/tmp/aonet_quality")
    p.add_argument("--shapes", type=int, default=100, help="shapes per category")
    p.add_argument("--variants", default="none,attn12,attn34")
    p.add_argument("--train-minutes", type=float, default=25.0, help="training time limit per variant")
    p.add_argument("--steps", type=int, default=20_000, help="training step limit per variant")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--workers", type=int, default=2, help="processes for building the data")
    args = p.parse_args(argv)

    import torch

    from aonet.data import SYNSETS, BuildSettings, build_synthetic
    from aonet.evaluate import format_table
    from aonet.experiment import run_cell
    from aonet.extract import ExtractOptions
    from aonet.log import setup_logging

    torch.set_num_threads(args.threads)
    setup_logging()
    out = Path(args.out)
    data = out / "data"
    t0 = time.monotonic()
    build_synthetic(data, list(SYNSETS), args.shapes, settings=BuildSettings(n_views=8, img_size=64, n_points=30_000, n_surface=30_000), workers=args.workers)
    print(f"data ready in {time.monotonic() - t0:.0f} s", flush=True)
    synsets = sorted(SYNSETS.values())
    cells = {}
    for variant in args.variants.split(","):
        t = time.monotonic()
        cells[variant] = run_cell(
            out_dir=out, data_root=str(data), category="all", train_categories=synsets, eval_categories=synsets,
            variant=variant, preset="tiny",
            overrides=[*OVERRIDES, f"train.max_time={args.train_minutes * 60:.0f}"], max_steps=args.steps,
            generate_options=ExtractOptions(resolution0=32, upsampling_steps=1), limit=None, progress=True,
        )
        print(f"{variant}: {time.monotonic() - t:.0f} s, mean test IoU "
              f"{cells[variant]['test_mean']['iou']['mean']:.3f}", flush=True)

    lines = ["# Synthetic 13-category quality (CPU)", "",
             f"{args.shapes} shapes per category, all-class models, {args.train_minutes:.0f} min training each; "
             f"total {time.monotonic() - t0:.0f} s.", ""]
    header = ["category", *cells]
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * len(cells)) + "|"]
    for s in synsets:
        row = [next(iter(cells.values()))["test"][s]["name"]]
        for c in cells.values():
            est = c["test"][s]["iou"]
            row.append(f"{est['mean']:.3f} [{est['ci'][0]:.3f}, {est['ci'][1]:.3f}]" if est.get("ci") else f"{est['mean']:.3f}")
        lines.append("| " + " | ".join(row) + " |")
    lines.append("| **mean** | " + " | ".join(f"{c['test_mean']['iou']['mean']:.3f}" for c in cells.values()) + " |")
    lines += ["", "Cells: test mesh IoU, mean [95% bootstrap interval over the category's test shapes].", ""]
    for variant in cells:
        summary = json.loads((out / "eval" / f"all__{variant}" / "summary.json").read_text())
        lines += [format_table(summary, title=f"{variant} (all-class model)"), ""]
    (out / "quality.md").write_text("\n".join(lines))
    (out / "quality.json").write_text(json.dumps({k: {"test": v["test"], "mean": v["test_mean"],
                                                      "val_iou": v["val_iou"]} for k, v in cells.items()}, indent=2))
    print("\n".join(lines[: 8 + len(synsets)]))
    print(f"written: {out / 'quality.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
