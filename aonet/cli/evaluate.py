"""`aonet generate` (a split -> meshes in ONet's layout) and `aonet eval` (meshes -> per-category tables)."""

from __future__ import annotations

import argparse
import contextlib

from aonet.cli.args import (
    add_device,
    add_executor,
    add_extract,
    executor_from_args,
    extract_options,
    name_list,
    non_negative_int,
    positive_int,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "generate", help="reconstruct every shape of a split: GEN/meshes/<synset>/<model>.off"
    )
    p.add_argument("--run", required=True, help="trained run folder (model.safetensors + config.json)")
    p.add_argument("--data", required=True, help="dataset root in ONet's layout")
    p.add_argument("--split", default="test", help="split list to reconstruct (default: test)")
    p.add_argument("--out", required=True, help="output folder GEN")
    p.add_argument(
        "--categories", type=name_list, help="comma-separated names or synsets (default: all in the dataset)"
    )
    add_device(p)
    add_extract(p, bf16=False)
    p.add_argument("--limit", type=positive_int, help="only the first N shapes of each category")
    p.add_argument("--overwrite", action="store_true", help="regenerate meshes that already exist")
    p.add_argument("--no-inputs", action="store_true", help="do not write the input images")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor(p)
    p.set_defaults(func=run_generate)

    p = subparsers.add_parser(
        "eval", help="score meshes against a split: per_shape.csv, summary.json, table.md",
        description="Score meshes against a split. Each shape's row is appended to OUT/per_shape.csv as soon as it "
                    "is scored; rerunning the same command after an interruption scores only the remaining shapes "
                    "(and meshes that changed since), and the summary equals an uninterrupted run's. A rerun with "
                    "other --data/--split/--n-samples/--seed/--fscore-threshold is refused (--overwrite starts over). "
                    "A missing or bad prediction (unreadable, truncated, bad face index, non-finite or out-of-range "
                    "coordinates) is scored as an empty mesh and named; bad ground truth stops the run naming the "
                    "file, or is skipped and listed with --skip-bad-gt. Exit code 1 when some shape was missing, bad "
                    "or skipped (all named in summary.json).",
    )  # fmt: skip
    p.add_argument("--meshes", required=True, help="folder with meshes/<synset>/<model>.off (ours or ONet's)")
    p.add_argument("--data", required=True, help="dataset root in ONet's layout")
    p.add_argument("--split", default="test", help="split list to score (default: test)")
    p.add_argument("--out", required=True, help="output folder EVAL")
    p.add_argument(
        "--categories", type=name_list, help="comma-separated names or synsets (default: all in the dataset)"
    )
    p.add_argument(
        "--n-samples", type=int, default=100_000, help="points sampled per predicted mesh (ONet: 100k)"
    )
    p.add_argument(
        "--fscore-threshold",
        type=float,
        default=0.01,
        help="F-score distance (default 0.01 = 1%% of the unit cube side)",
    )
    p.add_argument(
        "--bootstrap", type=non_negative_int, default=1000, help="bootstrap resamples for the 95%% intervals"
    )
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--limit", type=positive_int, help="only the first N shapes of each category")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="score every shape again, discarding the rows already in OUT (default: resume)",
    )
    p.add_argument(
        "--skip-bad-gt",
        action="store_true",
        help="skip shapes whose ground truth is missing, corrupt or non-finite (listed in summary.json, in "
        "no mean) instead of stopping with an error",
    )
    add_executor(p)
    p.set_defaults(func=run_eval)


def run_generate(args: argparse.Namespace) -> int:
    from aonet.generate import generate

    options = extract_options(args)
    executor = executor_from_args(args)
    with executor or contextlib.nullcontext():
        summary = generate(
            args.run, args.data, args.split, args.out, categories=args.categories, options=options,
            device=args.device, limit=args.limit, overwrite=args.overwrite, save_inputs=not args.no_inputs,
            progress=not args.no_progress, executor=executor,
        )  # fmt: skip
    per_mesh = summary["mean_seconds_per_mesh"]
    timing = f", {per_mesh:.2f} s per mesh (encode + extract)" if per_mesh is not None else ""
    print(f"generated {summary['generated']} meshes ({summary['skipped_existing']} already there, "
          f"{summary['empty']} empty) on {summary['device']}{timing} -> {args.out}/meshes")  # fmt: skip
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from aonet.errors import EXIT_OK, EXIT_PARTIAL
    from aonet.evaluate import evaluate

    executor = executor_from_args(args)
    with executor or contextlib.nullcontext():
        summary = evaluate(
            args.meshes, args.data, args.split, args.out, categories=args.categories, n_samples=args.n_samples,
            seed=args.seed, fscore_threshold=args.fscore_threshold, bootstrap=args.bootstrap, limit=args.limit,
            overwrite=args.overwrite, skip_bad_gt=args.skip_bad_gt, progress=not args.no_progress,
            executor=executor,
        )  # fmt: skip
    print((Path(args.out) / "table.md").read_text(), end="")
    listed = (("missing meshes (scored as empty)", summary["missing"]),
              ("bad meshes (scored as empty)", [f"{k} ({v})" for k, v in summary["bad_predictions"].items()]),
              ("skipped for bad ground truth", list(summary["skipped_bad_gt"])))  # fmt: skip
    for label, names in listed:
        if names:
            print(f"{label}: {len(names)}: " + ", ".join(names[:5]) + (" ..." if len(names) > 5 else ""))
    return EXIT_PARTIAL if any(names for _, names in listed) else EXIT_OK
