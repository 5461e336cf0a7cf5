"""Quality on the synthetic 13-category set on 2 CPU cores, with paired differences between variants.

Variants: `retrieval` (the test image's nearest training image by the `none` model's encoder, its training mesh
as the prediction; `aonet.retrieval.retrieve`), `oracle` (the training shape of best IoU against each test
shape's GT, an upper bound for any retrieval; `aonet.retrieval.oracle_nn`), and trained all-class models `none`,
`attn12`, `attn34` (encoder attention) and `xattn` (decoder attention, `aonet.models.xattn`).

What it does (every stage resumes if --out is reused: finished cells are kept in --out/cells/):
  1. builds the procedural set of all 13 Choy categories (`aonet.data.build_synthetic`): per category
     --train-shapes / --val-shapes / --test-shapes (default 100 / 10 / 40), 8 views at 64 px, 30k occupancy
     and 30k surface points;
  2. trains ONE all-class model per trained variant at a reduced size (c_dim 128, hidden 128, 4 decoder blocks,
     ResNet width 16 with one block per layer, 64 px input, batch 32 x 1024 points, Adam 1e-3, bf16 autocast),
     each for --steps steps (default 1,400: a number of steps, not a time, so that the result does not
     depend on what else runs; --train-minutes adds a safety limit), selecting the best val IoU;
     reconstructs every test shape (MISE 32^3 + 1 upsampling step) and scores it (`aonet.evaluate`);
  3. retrieval and oracle write their meshes into the same layout and are scored the same way;
  4. writes --out/quality.md and quality.json: per-variant marginal tables (mean [95% bootstrap interval]) and
     the paired differences over the same test shapes (`aonet.compare.paired_difference`: mean of category
     means of per-shape differences, stratified bootstrap interval, sign-flip p-value), each trained variant
     against `none`, `none` against `retrieval`, `oracle` against `none`.

Why 40 test shapes per category (520 in all): per-shape IoU has a spread of about 0.14 (the 95% interval of a
20-shape category mean is +-0.04-0.06), almost all of it shared between variants (shape difficulty). A paired
mean difference over n shapes has a half-width of about 1.96 * 0.14 * sqrt(2 (1 - rho) / n), rho the per-shape
correlation of the two variants: with n = 520 that is 0.012 at rho = 0.5 (0.017 with the former 260), so a true
0.02 difference shows with its interval above 0 in about 9 of 10 runs at rho = 0.5. The interval covers
test-shape sampling only, not the spread between training runs, and that spread is as large as the variant
differences: two trainings of `none` in this setting (same seed and steps; training is not bit-reproducible)
scored 0.418 and 0.452 mean IoU, +0.034 [+0.027, +0.042] paired (BENCHMARKS.md "Quality"). One run per variant
therefore cannot tell attention variants apart; that needs several runs per variant and an interval over runs
(not built).

Budget (default, 2 cores; the per-variant figures are the plan the defaults were sized by, the run prints what it
took): build ~3 min; per encoder variant (none, attn12, attn34) ~30 min of training (1,400 steps at ~1.3 s) + ~6
min to reconstruct and score 520 shapes; xattn ~47 min of training (~2 s a step) + ~6 min; retrieval ~4 min
(embedding 1,300 x 8 training images, scoring); oracle ~13 min (grid labels of 1,820 shapes, the exact inside test
of 9 candidates per test shape, scoring). Measured on idle cores (a second run, BENCHMARKS.md "Quality"): data
190 s, `none` 2,428 s (40 min: training at ~1.3-1.45 s a step, validation, 520 meshes and scores), xattn ~2.2-2.4
s a step; the default run (all six) is over the 3 h budget. `--quick` (30 / 4 / 10
shapes per category, none and attn34 with 200 steps (~4 min) each, retrieval, oracle): about 16 min on idle cores.
It checks the pipeline end to end; its models see a few hundred steps at most, so its numbers are not a result.

Usage:
    python benchmarks/quality_cpu.py --out /tmp/aonet_quality [--quick] [--variants retrieval,oracle,none,...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

OVERRIDES = [
    "model.c_dim=128", "model.hidden_size=128", "model.n_blocks=4", "model.encoder_width=16",
    "model.encoder_blocks=1,1,1,1", "data.img_size=64", "data.n_points=1024", "data.workers=1",
    "train.batch_size=32", "train.lr=1e-3", "train.amp=bf16", "train.validate_every=500",
    "train.checkpoint_every=500", "train.log_every=50", "train.val_points=30000", "train.val_batch_size=16",
]  # fmt: skip
BASELINES = ("retrieval", "oracle")
DEFAULT_VARIANTS = "retrieval,oracle,none,attn12,attn34,xattn"
QUICK = {"train_shapes": 30, "val_shapes": 4, "test_shapes": 10, "steps": 200,
         "variants": "retrieval,oracle,none,attn34"}  # fmt: skip
METRICS = (("iou", "IoU ↑", 3), ("chamfer_l1_x10", "Chamfer-L1 ×10 ↓", 3), ("normal_consistency", "NC ↑", 3),
           ("fscore", "F@1% ↑", 3))  # fmt: skip


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="/tmp/aonet_quality")
    p.add_argument(
        "--quick", action="store_true", help="the short setting of the docstring (explicit options still win)"
    )
    p.add_argument(
        "--train-shapes", type=int, default=None, help="training shapes per category (default 100)"
    )
    p.add_argument("--val-shapes", type=int, default=None, help="validation shapes per category (default 10)")
    p.add_argument("--test-shapes", type=int, default=None, help="test shapes per category (default 40)")
    p.add_argument("--variants", default=None, help=f"comma list (default {DEFAULT_VARIANTS})")
    p.add_argument(
        "--retrieval-encoder", default="none", help="trained variant whose encoder embeds the images"
    )
    p.add_argument(
        "--train-minutes", type=float, default=0.0, help="safety time limit per variant (default 0 = none)"
    )
    p.add_argument("--steps", type=int, default=None, help="training steps per variant (default 1400)")
    p.add_argument("--bootstrap", type=int, default=10_000, help="resamples of the paired intervals")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--workers", type=int, default=2, help="processes for building the data")
    args = p.parse_args(argv)
    defaults = {"train_shapes": 100, "val_shapes": 10, "test_shapes": 40, "steps": 1400,
                "variants": DEFAULT_VARIANTS}  # fmt: skip
    for key, value in (QUICK if args.quick else defaults).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    return args


def check_variants(args: argparse.Namespace) -> list[str]:
    """The trained variants, in order (retrieval needs its encoder's variant trained first)."""
    from aonet.config import VARIANTS

    unknown = [v for v in args.variants if v not in VARIANTS and v not in BASELINES]
    if unknown:
        sys.exit(
            f"--variants: unknown {', '.join(unknown)} (choose from {', '.join((*BASELINES, *VARIANTS))})"
        )
    trained = [v for v in args.variants if v not in BASELINES]
    if "retrieval" in args.variants and args.retrieval_encoder not in trained:
        trained.insert(0, args.retrieval_encoder)  # its run is needed; it is trained and scored too
    return trained


def baseline_cell(
    kind: str, out: Path, data: Path, synsets: list[str], args: argparse.Namespace
) -> dict[str, Any]:
    """Write the retrieval or oracle meshes for the test split and score them (`aonet.baselines.run_baseline_cell`:
    the oracle includes the retrieval's picks); cached in cells/all__<kind>.json."""
    from aonet.baselines import run_baseline_cell

    run = out / "runs" / "all" / args.retrieval_encoder
    return run_baseline_cell(
        out_dir=out, data_root=str(data), category="all", kind=kind, train_categories=synsets,
        eval_categories=synsets, embedder=f"model:{run}" if kind == "retrieval" else None,
        embedder_variant=args.retrieval_encoder if kind == "retrieval" else None, limit=None, progress=True,
    )  # fmt: skip


def paired_table(out: Path, cells: dict[str, Any], bootstrap: int) -> tuple[list[str], dict[str, Any]]:
    """Markdown lines and data of the paired differences (a - b) over the same test shapes."""
    from aonet.compare import paired_difference, paired_rows
    from aonet.evaluate import read_rows

    pairs = [(v, "none") for v in cells if v not in (*BASELINES, "none")]
    pairs += [(a, b) for a, b in (("none", "retrieval"), ("oracle", "none")) if a in cells and b in cells]
    rows = {v: read_rows(out / "eval" / f"all__{v}" / "per_shape.csv") for v in cells}
    header = ["a − b", *[f"Δ {label} [95%] (p)" for _, label, _ in METRICS], "shapes", "sd Δ IoU", "ρ IoU"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    data: dict[str, Any] = {}
    for a, b in pairs:
        results = {}
        for metric, _, _ in METRICS:
            va, vb, strata = paired_rows(rows[a], rows[b], metric)
            results[metric] = paired_difference(va, vb, strata, n_resamples=bootstrap)
        data[f"{a} - {b}"] = {m: r.as_dict() for m, r in results.items()}
        cells_md = [
            f"{r.mean:+.3f} [{r.ci[0]:+.3f}, {r.ci[1]:+.3f}] ({r.p_value:.3g})" for r in results.values()
        ]
        iou = results["iou"]
        lines.append(
            f"| {a} − {b} | " + " | ".join(cells_md) + f" | {iou.n} | {iou.sd:.3f} | {iou.correlation:.2f} |"
        )
    lines += [
        "",
        "Paired over the same test shapes: mean of the category means of per-shape differences a − b, "
        f"[95% bootstrap interval resampling shapes within each category, {bootstrap} resamples], (two-sided "
        "sign-flip permutation p-value). Chamfer: lower is better, so a negative Δ favours a. sd Δ IoU: "
        "spread of the per-shape IoU differences; ρ IoU: correlation of the two variants' per-shape IoU. "
        "The intervals cover test-shape sampling only, not the spread between training seeds.",
    ]
    return lines, data


def marginal_tables(cells: dict[str, Any], synsets: list[str]) -> list[str]:
    """Per-category test IoU of every variant, and the mean row of every metric."""

    def cell(est: dict[str, Any], digits: int = 3) -> str:
        ci = est.get("ci")
        return (
            f"{est['mean']:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
            if ci
            else f"{est['mean']:.{digits}f}"
        )

    lines = [
        "| category | " + " | ".join(cells) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(cells)) + "|",
    ]
    for s in synsets:
        name = next(iter(cells.values()))["test"][s]["name"]
        lines.append(f"| {name} | " + " | ".join(cell(c["test"][s]["iou"]) for c in cells.values()) + " |")
    lines.append("| **mean** | " + " | ".join(cell(c["test_mean"]["iou"]) for c in cells.values()) + " |")
    lines += [
        "",
        "Cells: test mesh IoU, mean [95% bootstrap interval over the category's test shapes]; the mean row "
        "is the mean of category means (its interval resamples within each category).",
        "",
    ]
    lines += [
        "| variant | " + " | ".join(label for _, label, _ in METRICS) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(METRICS)) + "|",
    ]
    for v, c in cells.items():
        lines.append(f"| {v} | " + " | ".join(cell(c["test_mean"][m], d) for m, _, d in METRICS) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    trained = check_variants(args)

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
    counts = (args.train_shapes, args.val_shapes, args.test_shapes)
    settings = BuildSettings(n_views=8, img_size=64, n_points=30_000, n_surface=30_000)
    build_synthetic(data, list(SYNSETS), sum(counts), settings, workers=args.workers, splits=counts)
    print(f"data ready in {time.monotonic() - t0:.0f} s", flush=True)
    synsets = sorted(SYNSETS.values())
    cells: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    for variant in [*trained, *(b for b in BASELINES if b in args.variants)]:
        t = time.monotonic()
        if variant in BASELINES:
            cells[variant] = baseline_cell(variant, out, data, synsets, args)
        else:
            cells[variant] = run_cell(
                out_dir=out, data_root=str(data), category="all", train_categories=synsets,
                eval_categories=synsets, variant=variant, preset="tiny",
                overrides=[*OVERRIDES, f"train.max_time={args.train_minutes * 60:.0f}"], max_steps=args.steps,
                generate_options=ExtractOptions(resolution0=32, upsampling_steps=1), limit=None, progress=True,
            )  # fmt: skip
        seconds[variant] = time.monotonic() - t
        print(
            f"{variant}: {seconds[variant]:.0f} s, mean test IoU {cells[variant]['test_mean']['iou']['mean']:.3f}",
            flush=True,
        )
    order = [v for v in (*BASELINES, *trained) if v in cells]
    cells = {v: cells[v] for v in order}
    paired_lines, paired = paired_table(out, cells, args.bootstrap)
    budget = f"{args.steps} training steps" + (
        f" or {args.train_minutes:g} min" if args.train_minutes else ""
    )
    lines = [
        "# Synthetic 13-category quality (CPU)",
        "",
        f"{args.train_shapes} / {args.val_shapes} / {args.test_shapes} train / val / test shapes per category, "
        f"all-class models, {budget} each; total {time.monotonic() - t0:.0f} s "
        f"({', '.join(f'{v} {s:.0f} s' for v, s in seconds.items())}).",
        "",
        "## Paired differences",
        "",
        *paired_lines,
        "",
        "## Per variant",
        "",
        *marginal_tables(cells, synsets),
        "",
    ]
    for variant in cells:
        summary = json.loads((out / "eval" / f"all__{variant}" / "summary.json").read_text())
        lines += [format_table(summary, title=f"{variant}"), ""]
    (out / "quality.md").write_text("\n".join(lines))
    (out / "quality.json").write_text(
        json.dumps(
            {
                "variants": {
                    k: {"test": v["test"], "mean": v["test_mean"], "val_iou": v["val_iou"]}
                    for k, v in cells.items()
                },
                "paired": paired,
                "seconds": seconds,
            },
            indent=2,
        )
    )
    print("\n".join(lines[: 8 + len(paired_lines)]))
    print(f"written: {out / 'quality.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
