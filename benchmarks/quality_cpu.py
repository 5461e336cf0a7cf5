"""Quality on the synthetic 13-category set on 2 CPU cores: differences between variants over test shapes and
training runs.

Variants: `retrieval` (the test image's nearest training image by the `none` model's encoder, its training mesh
as the prediction; `aonet.retrieval.retrieve`), `oracle` (the training shape of best IoU against each test
shape's GT, an upper bound for any retrieval; `aonet.retrieval.oracle_nn`), and trained all-class models `none`,
`attn12`, `attn34` (encoder attention) and `xattn` (decoder attention, `aonet.models.xattn`).

What it does (every stage resumes if --out is reused: finished cells are kept in --out/run<r>/cells/):
  1. builds the procedural set of all 13 Choy categories (`aonet.data.build_synthetic`): per category
     --train-shapes / --val-shapes / --test-shapes (default 100 / 10 / 20), 8 views at 64 px, 30k occupancy
     and 30k surface points;
  2. trains --runs all-class models (seeds 0, 1, ...; default 2) per trained variant at a reduced size (c_dim 128,
     hidden 128, 4 decoder blocks, ResNet width 16 with one block per layer, 64 px input, batch 32 x 1024
     points, Adam, lr 1e-3 decayed by a cosine to 5e-5 over the run, float32), each for --steps steps (default
     1,000: a number of steps, not a time, so that the result does not depend on what else runs;
     --train-minutes adds a safety limit), validated once at the end; reconstructs every test shape (MISE 32^3
     + 1 upsampling step) and scores it (`aonet.evaluate`). Run r lives in --out/run<r>/ (the layout of
     `aonet experiment`); runs go one after the other, so a stopped benchmark leaves whole runs;
  3. retrieval (with run 0's encoder) and oracle write their meshes into run0/ and are scored the same way;
  4. writes --out/quality.md and quality.json: the differences a - b (each trained variant against `none`,
     `none` against `retrieval`, `oracle` against `none`) with 95% intervals over test shapes and training runs
     together (`aonet.compare.difference_over_runs`: the shapes are shared, so shape difficulty cancels; the run
     spread is pooled over the trained variants), and per-variant tables (the mean over runs with a 95% interval
     of the same kind, each run's value).

Why several runs: with one run per variant an interval over test shapes says nothing about training-run
variance, and that is as large as the variant differences. Two trainings of `none` at the former setting
(constant lr 1e-3, 1,400 steps, same seed; bf16 autocast, not bit-reproducible here) scored 0.418 and 0.452 mean
IoU, +0.034 [+0.027, +0.042] over shapes alone; at this setting (cosine decay, 1,000 steps, fp32) seeds 0, 1
and 2 scored 0.428, 0.448 and 0.453 (BENCHMARKS.md "Quality"). The decay did not remove that spread (sd of a
run's mean IoU 0.013), so --runs K measures it and the interval widens by it. Why 20 test shapes per category
(260): the shape part of the standard error of a paired difference is 0.0057 at 260 shapes (0.0041 at 520), small
beside the run part, 0.013 sqrt(2 / K); the time goes to runs instead.

What it can separate: the default run (2 runs per variant) measured a run spread of sd 0.0048 over 4 degrees of
freedom, a 95% half-width of 0.013 for a variant difference: a true 0.02 would show about 9 times in 10 at that
spread. Three earlier seeds gave sd 0.013 (half-width ~0.036, a true 0.02 showing ~1 time in 8), so how likely a
0.02 shows is not settled; --runs 3 measures the spread better.

Budget (default, 2 idle cores, measured, BENCHMARKS.md "Quality"): 2.83 h in all; data 3.5 min; per run: none /
attn12 / attn34 16-22 min each (1,000 steps at ~0.76 s, a validation, 260 meshes and scores ~3 min), xattn
23-25 min (~1.12 s a step); retrieval 1.5 min, oracle 5.4 min. `--quick` (30 / 4 / 10 shapes per category,
none and attn34, 2 runs of 100 steps each, retrieval, oracle) checks the pipeline end to end; its models see 100
steps, so its numbers are not a result.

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
    "train.batch_size=32", "train.lr=1e-3", "train.lr_schedule=cosine", "train.lr_decay=0.05",
    "train.checkpoint_every=250", "train.log_every=50", "train.val_points=30000", "train.val_batch_size=16",
]  # fmt: skip
"""Every run's config (besides the preset): the reduced model and the cosine decay of lr 1e-3 to 5e-5 over the
run; `run_overrides` adds what depends on the options (steps, seed, amp)."""
BASELINES = ("retrieval", "oracle")
DEFAULT_VARIANTS = "retrieval,oracle,none,attn12,attn34,xattn"
QUICK = {"train_shapes": 30, "val_shapes": 4, "test_shapes": 10, "steps": 100, "runs": 2,
         "variants": "retrieval,oracle,none,attn34"}  # fmt: skip
DEFAULTS = {"train_shapes": 100, "val_shapes": 10, "test_shapes": 20, "steps": 1000, "runs": 2,
            "variants": DEFAULT_VARIANTS}  # fmt: skip
METRICS = (("iou", "IoU ↑", 3), ("chamfer_l1_x10", "Chamfer-L1 ×10 ↓", 3), ("normal_consistency", "NC ↑", 3),
           ("fscore", "F@1% ↑", 3))  # fmt: skip


def run_overrides(args: argparse.Namespace, run: int) -> list[str]:
    """OVERRIDES plus the steps-dependent schedule (decay over the run, one validation at its end), the run's
    seed and the autocast mode."""
    return [
        *OVERRIDES, f"train.lr_decay_steps={args.steps}", f"train.validate_every={args.steps}",
        f"train.seed={run}", f"train.amp={args.amp}", f"train.max_time={args.train_minutes * 60:.0f}",
    ]  # fmt: skip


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
    p.add_argument("--test-shapes", type=int, default=None, help="test shapes per category (default 20)")
    p.add_argument("--variants", default=None, help=f"comma list (default {DEFAULT_VARIANTS})")
    p.add_argument(
        "--retrieval-encoder", default="none", help="trained variant whose encoder embeds the images"
    )
    p.add_argument(
        "--train-minutes", type=float, default=0.0, help="safety time limit per variant (default 0 = none)"
    )
    p.add_argument("--steps", type=int, default=None, help="training steps per run (default 1000)")
    p.add_argument(
        "--runs", type=int, default=None, help="training runs (seeds 0..K-1) per trained variant (default 2)"
    )
    p.add_argument(
        "--amp", choices=("none", "bf16"), default="none",
        help="autocast of training (default none: float32, faster on CPUs without AMX, 1.6x on machine B)",
    )  # fmt: skip
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--workers", type=int, default=2, help="processes for building the data")
    args = p.parse_args(argv)
    for key, value in (QUICK if args.quick else DEFAULTS).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if args.runs < 1 or args.steps < 1:
        p.error(f"--runs and --steps must be >= 1, got {args.runs} and {args.steps}")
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


def check_settings(out: Path, args: argparse.Namespace) -> None:
    """Record in --out/settings.json what the cached cells depend on, and refuse an --out made with other settings
    (its cells would be reused as they are). --runs and --variants may change: a run is its seed, and the
    baselines recompute when their embedder changes."""
    settings = {
        "shapes": [args.train_shapes, args.val_shapes, args.test_shapes], "steps": args.steps, "amp": args.amp,
        "train_minutes": args.train_minutes, "overrides": OVERRIDES,
    }  # fmt: skip
    path = out / "settings.json"
    if path.is_file():
        recorded = json.loads(path.read_text())
        differ = [f"{k} {recorded.get(k)} -> {v}" for k, v in settings.items() if recorded.get(k) != v]
        if differ:
            sys.exit(
                f"{out} was made with other settings ({'; '.join(differ)}): its cells would be reused; "
                "use another --out"
            )
    else:
        from aonet.fileio import atomic_write_json

        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, settings)


def run_dir(out: Path, run: int) -> Path:
    """Run r's experiment folder (cells/, runs/, gen/, eval/ as `aonet experiment`); the baselines live in run 0's."""
    return out / f"run{run}"


def baseline_cell(
    kind: str, out: Path, data: Path, synsets: list[str], args: argparse.Namespace
) -> dict[str, Any]:
    """Write the retrieval or oracle meshes for the test split and score them (`aonet.baselines.run_baseline_cell`:
    the oracle includes the retrieval's picks); retrieval embeds with run 0's model; cached in run0/cells/."""
    from aonet.baselines import run_baseline_cell

    run = run_dir(out, 0) / "runs" / "all" / args.retrieval_encoder
    return run_baseline_cell(
        out_dir=run_dir(out, 0), data_root=str(data), category="all", kind=kind, train_categories=synsets,
        eval_categories=synsets, embedder=f"model:{run}" if kind == "retrieval" else None,
        embedder_variant=args.retrieval_encoder if kind == "retrieval" else None, limit=None, progress=True,
    )  # fmt: skip


def per_shape(out: Path, variant: str, runs: int) -> list[list[dict[str, Any]]]:
    """Each run's per-shape rows of `variant` (one list for a baseline, computed once)."""
    from aonet.evaluate import read_rows

    count = 1 if variant in BASELINES else runs
    return [read_rows(run_dir(out, r) / "eval" / f"all__{variant}" / "per_shape.csv") for r in range(count)]


def paired_table(
    out: Path, variants: list[str], runs: int, confidence: float = 0.95
) -> tuple[list[str], dict[str, Any]]:
    """Markdown lines and data of the differences a - b over the same test shapes and over training runs
    (`aonet.compare.difference_over_runs`, the run spread pooled over the trained variants); data["variants"]
    holds each variant's own mean with an interval of the same kind (its difference from 0; `interval_table`)."""

    import numpy as np

    from aonet.compare import difference_over_runs, pooled_run_sd, run_matrix, run_means

    pairs = [(v, "none") for v in variants if v not in (*BASELINES, "none")]
    pairs += [
        (a, b) for a, b in (("none", "retrieval"), ("oracle", "none")) if a in variants and b in variants
    ]
    rows = {v: per_shape(out, v, runs) for v in variants}
    reference = rows["none" if "none" in rows else variants[0]][0]
    values = {(v, m): run_matrix(reference, rows[v], m)[0] for v in variants for m, _, _ in METRICS}
    strata = run_matrix(reference, [reference], "iou")[1]
    trained = [v for v in variants if v not in BASELINES]
    spread = {m: pooled_run_sd([run_means(values[v, m], strata) for v in trained]) for m, _, _ in METRICS}
    header = [
        "a − b",
        *[f"Δ {label} [95%] (p)" for _, label, _ in METRICS],
        "runs",
        "shapes",
        "se shapes / runs",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    data: dict[str, Any] = {"run_sd": {m: {"sd": sd, "df": df} for m, (sd, df) in spread.items()}}

    def over_runs(a: str, b: str | None) -> dict[str, Any]:
        """Per metric, a - b (b None: a - 0, a's own mean) over shapes and runs; baselines have no run term."""
        return {
            m: difference_over_runs(
                values[a, m], np.zeros_like(values[a, m][:1]) if b is None else values[b, m], strata,
                run_sd=spread[m][0], run_df=spread[m][1], fixed=(a in BASELINES, b is None or b in BASELINES),
                confidence=confidence,
            )
            for m, _, _ in METRICS
        }  # fmt: skip

    for a, b in pairs:
        results = over_runs(a, b)
        data[f"{a} - {b}"] = {m: r.as_dict() for m, r in results.items()}
        cells_md = [
            f"{r.mean:+.3f} [{r.ci[0]:+.3f}, {r.ci[1]:+.3f}] ({r.p_value:.2g})" for r in results.values()
        ]
        iou = results["iou"]
        lines.append(
            f"| {a} − {b} | " + " | ".join(cells_md) + f" | {iou.runs_a} / {iou.runs_b} | {iou.n} | "
            f"{iou.se_shapes:.4f} / {iou.se_runs:.4f} |"
        )
    data["variants"] = {v: {m: r.as_dict() for m, r in over_runs(v, None).items()} for v in variants}
    sd, df = spread["iou"]
    lines += [
        "",
        "a − b: mean over a's runs of a run's mean of category means, minus the same for b (a baseline is one "
        "result, computed from run 0). [95% t interval] and (p-value) over both test shapes (paired: the shapes "
        "are shared) and training runs (run spread pooled over the trained variants: sd of a run's mean IoU "
        + (f"{sd:.4f}, {df} degrees of freedom" if df else "not estimated with one run per variant: the interval "
           "covers test shapes only")
        + "); `aonet.compare.difference_over_runs`. Chamfer: lower is better, so a negative Δ favours a. se: the "
        "standard errors of the IoU difference from shapes and from runs.",
    ]  # fmt: skip
    return lines, data


def interval_table(paired: dict[str, Any]) -> list[str]:
    """Markdown lines: every variant's mean (over its runs of a run's mean of category means) with a 95% interval
    over test shapes and training runs, from `paired_table`'s data."""
    lines = [
        "| variant | " + " | ".join(f"{label} [95%]" for _, label, _ in METRICS) + " | runs |",
        "|" + "|".join(["---"] + ["---:"] * (len(METRICS) + 1)) + "|",
    ]
    for v, results in paired["variants"].items():
        cells = [f"{r['mean']:.3f} [{r['ci'][0]:.3f}, {r['ci'][1]:.3f}]" for r in results.values()]
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {results['iou']['runs_a']} |")
    lines += [
        "",
        "Interval: t over test shapes and, for a trained variant, training runs (the pooled run spread / sqrt(runs), "
        "as in the differences); a baseline is one result, its interval covers test shapes only.",
    ]
    return lines


def variant_tables(cells: dict[str, list[dict[str, Any]]], synsets: list[str]) -> list[str]:
    """Per-category test IoU of every variant (mean over runs), and every metric's mean with each run's value."""
    import numpy as np

    def over_runs(values: list[float], digits: int = 3) -> str:
        if len(values) == 1:
            return f"{values[0]:.{digits}f}"
        return f"{np.mean(values):.{digits}f} ({', '.join(f'{v:.{digits}f}' for v in values)})"

    names = {s: next(iter(cells.values()))[0]["test"][s]["name"] for s in synsets}
    lines = [
        "| category | " + " | ".join(cells) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(cells)) + "|",
    ]
    for s in synsets:
        lines.append(
            f"| {names[s]} | "
            + " | ".join(
                f"{np.mean([c['test'][s]['iou']['mean'] for c in runs]):.3f}" for runs in cells.values()
            )
            + " |"
        )
    lines += [
        "",
        "Cells: test mesh IoU of the category, mean over the variant's runs.",
        "",
        "| variant | " + " | ".join(label for _, label, _ in METRICS) + " | val IoU |",
        "|" + "|".join(["---"] + ["---:"] * (len(METRICS) + 1)) + "|",
    ]
    for v, runs in cells.items():
        metrics = [over_runs([c["test_mean"][m]["mean"] for c in runs], d) for m, _, d in METRICS]
        val = [c["val_iou"] for c in runs if c["val_iou"] == c["val_iou"]]  # NaN for a baseline
        lines.append(f"| {v} | " + " | ".join(metrics) + f" | {over_runs(val) if val else '–'} |")
    lines += ["", "Cells: mean of category means over the runs (each run's value, seed 0, 1, ...)."]
    return lines


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    trained = check_variants(args)

    import torch

    from aonet.data import SYNSETS, BuildSettings, build_synthetic
    from aonet.experiment import run_cell
    from aonet.extract import ExtractOptions
    from aonet.log import setup_logging

    torch.set_num_threads(args.threads)
    setup_logging()
    out = Path(args.out)
    check_settings(out, args)
    data = out / "data"
    t0 = time.monotonic()
    counts = (args.train_shapes, args.val_shapes, args.test_shapes)
    settings = BuildSettings(n_views=8, img_size=64, n_points=30_000, n_surface=30_000)
    build_synthetic(data, list(SYNSETS), sum(counts), settings, workers=args.workers, splits=counts)
    seconds: dict[str, float] = {"data": time.monotonic() - t0}
    print(f"data ready in {seconds['data']:.0f} s", flush=True)
    synsets = sorted(SYNSETS.values())
    cells: dict[str, list[dict[str, Any]]] = {}
    runs = [[(v, r) for v in trained] for r in range(args.runs)]  # run by run: a stop leaves whole runs
    baselines = [(b, 0) for b in BASELINES if b in args.variants]  # after run 0: retrieval embeds with it
    jobs = [*runs[0], *baselines, *(job for run in runs[1:] for job in run)]
    for variant, r in jobs:
        t = time.monotonic()
        if variant in BASELINES:
            cell = baseline_cell(variant, out, data, synsets, args)
        else:
            cell = run_cell(
                out_dir=run_dir(out, r), data_root=str(data), category="all", train_categories=synsets,
                eval_categories=synsets, variant=variant, preset="tiny", overrides=run_overrides(args, r),
                max_steps=args.steps, generate_options=ExtractOptions(resolution0=32, upsampling_steps=1),
                limit=None, progress=True,
            )  # fmt: skip
        cells.setdefault(variant, []).append(cell)
        label = variant if variant in BASELINES else f"{variant} run {r}"
        seconds[label] = time.monotonic() - t
        print(
            f"{label}: {seconds[label]:.0f} s, mean test IoU {cell['test_mean']['iou']['mean']:.3f}",
            flush=True,
        )
    order = [v for v in (*BASELINES, *trained) if v in cells]
    cells = {v: cells[v] for v in order}
    paired_lines, paired = paired_table(out, order, args.runs)
    budget = f"{args.steps} training steps" + (
        f" or {args.train_minutes:g} min" if args.train_minutes else ""
    )
    lines = [
        "# Synthetic 13-category quality (CPU)",
        "",
        f"{args.train_shapes} / {args.val_shapes} / {args.test_shapes} train / val / test shapes per category, "
        f"all-class models, {args.runs} run(s) (seeds 0-{args.runs - 1}) per trained variant, {budget} each "
        f"(amp {args.amp}); total {time.monotonic() - t0:.0f} s "
        f"({', '.join(f'{k} {v:.0f} s' for k, v in seconds.items())}; a cell found finished is not timed again).",
        "",
        "## Differences",
        "",
        *paired_lines,
        "",
        "## Per variant",
        "",
        *interval_table(paired),
        "",
        *variant_tables(cells, synsets),
        "",
        "Per-category tables with intervals: `eval/all__<variant>/` of each run folder.",
        "",
    ]
    (out / "quality.md").write_text("\n".join(lines))
    summary = {
        k: [{"test": c["test"], "mean": c["test_mean"], "val_iou": c["val_iou"]} for c in v]
        for k, v in cells.items()
    }
    (out / "quality.json").write_text(
        json.dumps({"variants": summary, "paired": paired, "seconds": seconds}, indent=2)
    )
    print("\n".join(lines[: 8 + len(paired_lines)]))
    print(f"written: {out / 'quality.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
