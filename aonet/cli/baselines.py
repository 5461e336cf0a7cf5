"""`aonet retrieve` and `aonet oracle` (the retrieval baselines -> meshes for `aonet eval`) and `aonet compare`
(the paired difference of two evaluations)."""

from __future__ import annotations

import argparse

from aonet.cli.args import add_device, name_list, non_negative_int, positive_int


def _views(text: str) -> str | int:
    if text == "all":
        return "all"
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected 'all' or a view index >= 0, got {text!r}")
    return value


def _add_pools(p: argparse.ArgumentParser) -> None:
    """The test shapes and the training pool, the same in both baselines."""
    p.add_argument("--data", required=True, help="dataset root of the test shapes (ONet's layout)")
    p.add_argument("--split", default="test", help="split list of the test shapes (default: test)")
    p.add_argument(
        "--categories", type=name_list, help="comma-separated names or synsets (default: all in the dataset)"
    )
    p.add_argument("--limit", type=positive_int, help="only the first N test shapes of each category")
    p.add_argument("--train-data", help="dataset root of the training pool (default: --data)")
    p.add_argument("--train-split", default="train", help="split list of the training pool (default: train)")
    p.add_argument(
        "--train-categories",
        type=name_list,
        help="categories of the pool (default: those of the test shapes; more makes an all-class lookup)",
    )
    p.add_argument("--out", required=True, help="output folder OUT: OUT/meshes/<synset>/<model>.off")
    p.add_argument(
        "--eval", action="store_true", help="then score OUT/meshes into OUT/eval (as `aonet eval` does)"
    )
    p.add_argument(
        "--n-samples", type=positive_int, default=100_000, help="with --eval: points sampled per mesh"
    )
    p.add_argument(
        "--bootstrap",
        type=non_negative_int,
        default=1000,
        help="with --eval: resamples for the 95%% intervals",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "retrieve",
        help="retrieval baseline: each test image gets the mesh of the training shape of its nearest image",
        description="Embed every training image and each test image (view 000) with a fixed encoder; each test "
        "shape's prediction is the mesh of the training shape whose image is nearest (cosine), written to "
        "OUT/meshes in `aonet generate`'s layout (score it with `aonet eval --meshes OUT`, or pass --eval); "
        "OUT/retrieval.csv names the training shape picked for every test shape. The mesh of a training shape "
        "is its model.off, or one made from its occupancy points where the data has none (ONet's release).",
    )
    p.add_argument(
        "--embedder",
        required=True,
        metavar="KIND:FOLDER",
        help="model:RUN (a trained run's encoder: its code c) or router:ROUTER (a `train-router` backbone, "
        "ImageNet-free when trained from scratch)",
    )
    p.add_argument(
        "--views",
        type=_views,
        default="all",
        help="training views embedded per shape: all (default; a shape counts by its nearest view) or one index",
    )
    add_device(p)
    _add_pools(p)
    p.set_defaults(func=run_retrieve)

    p = subparsers.add_parser(
        "oracle",
        help="oracle nearest neighbour: each test shape gets the training shape of best IoU against its GT",
        description="For every test shape, the training shape whose mesh scores the best IoU against the test "
        "shape's ground-truth occupancy points (the same IoU `aonet eval` computes): an upper bound for any "
        "retrieval. Candidates: the --shortlist training shapes of best IoU on a common grid, plus the pick of "
        "--include (then oracle >= that retrieval on every shape). Writes OUT/meshes and OUT/oracle.csv.",
    )
    p.add_argument(
        "--include",
        metavar="RETRIEVAL_OUT",
        help="an `aonet retrieve` output folder whose picks are always candidates",
    )
    p.add_argument(
        "--shortlist",
        type=positive_int,
        default=8,
        help="candidates scored exactly per test shape (default 8; >= the pool size: the exact oracle)",
    )
    p.add_argument(
        "--grid", type=positive_int, default=32, help="resolution of the shortlist's grid IoU (default 32)"
    )
    _add_pools(p)
    p.set_defaults(func=run_oracle)

    p = subparsers.add_parser(
        "compare",
        help="paired difference A - B of two evaluations over the same test shapes (95%% interval)",
        description="Read EVAL_A/per_shape.csv and EVAL_B/per_shape.csv (`aonet eval` outputs of the same "
        "shapes, scored with the same data, split, --n-samples and --fscore-threshold) and print, per metric, "
        "both means and the paired difference A - B: mean over categories of the category means of the "
        "per-shape differences, a 95%% bootstrap interval resampling shapes within each category and a "
        "sign-flip permutation p-value. Refused when the two cover different shapes. Several training runs "
        "of a variant (seeds): give their folders joined by commas (EVAL_A = a0/eval,a1/eval); the difference "
        "is then the mean over A's runs minus the mean over B's, with a 95%% t interval over shapes and runs "
        "(the between-run spread pooled over both sides).",
    )
    p.add_argument(
        "eval_a",
        metavar="EVAL_A",
        help="evaluation folder A (or its per_shape.csv); several runs: comma-joined",
    )
    p.add_argument(
        "eval_b",
        metavar="EVAL_B",
        help="evaluation folder B (or its per_shape.csv); several runs: comma-joined",
    )
    p.add_argument(
        "--resamples",
        type=positive_int,
        default=10_000,
        help="bootstrap and permutation draws (10000; one folder a side only: runs use a t interval)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    p.set_defaults(func=run_compare)


def _evaluate(args: argparse.Namespace) -> int:
    """--eval: score OUT/meshes into OUT/eval and print its table; the exit code of `aonet eval`."""
    from pathlib import Path

    from aonet.errors import EXIT_OK, EXIT_PARTIAL
    from aonet.evaluate import evaluate

    out = Path(args.out)
    summary = evaluate(
        out, args.data, args.split, out / "eval", categories=args.categories, n_samples=args.n_samples,
        bootstrap=args.bootstrap, limit=args.limit, progress=not args.no_progress,
    )  # fmt: skip
    print((out / "eval" / "table.md").read_text(), end="")
    return EXIT_PARTIAL if summary["missing"] or summary["bad_predictions"] else EXIT_OK


def run_retrieve(args: argparse.Namespace) -> int:
    from aonet.retrieval import embedder_from_spec, retrieve

    embedder = embedder_from_spec(args.embedder, args.device)
    result = retrieve(
        embedder, args.data, args.out, split=args.split, train_split=args.train_split, categories=args.categories,
        train_categories=args.train_categories, views=args.views, limit=args.limit, train_root=args.train_data,
    )  # fmt: skip
    print(f"retrieved {result['n_test']} test shapes from {result['n_train_shapes']} training shapes "
          f"({result['n_train_images']} images) with the {embedder.name} -> {args.out}/meshes "
          f"(picks: {args.out}/retrieval.csv)")  # fmt: skip
    return _evaluate(args) if args.eval else 0


def run_oracle(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from aonet.errors import AonetError
    from aonet.retrieval import oracle_nn

    include = None
    if args.include:
        picks = Path(args.include) / "retrieval.json"
        if not picks.is_file():
            raise AonetError(f"--include {args.include}: no retrieval.json (not an `aonet retrieve` output)")
        include = {tuple(t): tuple(r) for t, r in json.loads(picks.read_text())["pairs"]}
    result = oracle_nn(
        args.data, args.out, split=args.split, train_split=args.train_split, categories=args.categories,
        train_categories=args.train_categories, limit=args.limit, include=include, shortlist=args.shortlist,
        grid=args.grid, train_root=args.train_data,
    )  # fmt: skip
    print(f"oracle nearest neighbour of {result['n_test']} test shapes among {result['n_train_shapes']} training "
          f"shapes -> {args.out}/meshes (picks and IoUs: {args.out}/oracle.csv)")  # fmt: skip
    return _evaluate(args) if args.eval else 0


def run_compare(args: argparse.Namespace) -> int:
    from aonet.compare import compare_evaluation_runs, compare_evaluations, format_comparison

    runs_a, runs_b = ([path for path in side.split(",") if path] for side in (args.eval_a, args.eval_b))
    if len(runs_a) == len(runs_b) == 1:
        result = compare_evaluations(runs_a[0], runs_b[0], n_resamples=args.resamples, seed=args.seed)
    else:
        result = compare_evaluation_runs(runs_a, runs_b)
    print(format_comparison(result), end="")
    if args.json:
        from aonet.fileio import atomic_write_json

        atomic_write_json(args.json, result)
    return 0
