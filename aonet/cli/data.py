"""`aonet build-data`: meshes (or the procedural set) -> ONet's preprocessed ShapeNet layout."""

from __future__ import annotations

import argparse
import contextlib

from aonet.cli.args import (
    add_executor,
    comma_list,
    executor_from_args,
    float_range,
    name_list,
    non_negative_int,
    positive_int,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "build-data",
        help="build ONet's ShapeNet layout from a mesh folder, or the synthetic 13-category set",
        description=(
            "Build ONet's preprocessed layout (points.npz, pointcloud.npz, img_choy2016/, metadata.yaml, split "
            "lists) from --meshes DIR (one subfolder per category) or a list file, or from the procedural "
            "--synthetic set. Resumable: finished shapes are skipped on a rerun."
        ),
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--meshes", metavar="DIR_OR_LIST", help="mesh folder (subfolder per category) or list file"
    )
    src.add_argument("--synthetic", action="store_true", help="build the procedural 13-category set")
    p.add_argument("--out", required=True, metavar="ROOT", help="dataset root to write")
    p.add_argument(
        "--categories",
        type=name_list,
        default=None,
        help="synthetic: comma-separated names or synset ids (default: all 13)",
    )
    p.add_argument(
        "--shapes-per-category",
        type=positive_int,
        default=50,
        metavar="N",
        help="synthetic: shapes per category",
    )
    p.add_argument(
        "--category", default=None, help="meshes: category of loose mesh files / unlabelled list lines"
    )
    p.add_argument(
        "--up", choices=("y", "z"), default="y", help="meshes: up axis of the input (z is rotated to y)"
    )
    p.add_argument("--views", type=non_negative_int, default=24, help="rendered views per shape (default 24)")
    p.add_argument("--img-size", type=positive_int, default=137, help="image size in pixels (default 137)")
    p.add_argument(
        "--points", type=positive_int, default=100_000, help="occupancy points per shape (default 100000)"
    )
    p.add_argument(
        "--surface-points",
        type=positive_int,
        default=100_000,
        help="surface samples per shape (default 100000)",
    )
    p.add_argument(
        "--supersample", type=positive_int, default=2, help="rays per pixel along each axis (default 2)"
    )
    p.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="seed of sampling, cameras, splits and synthetic shapes",
    )
    p.add_argument(
        "--split",
        type=comma_list(float_range(0.0), count=3, what="fractions"),
        default=(0.7, 0.1, 0.2),
        help="train,val,test fractions (default 0.7,0.1,0.2)",
    )
    p.add_argument(
        "--workers", type=positive_int, default=1, help="worker processes (default 1; --executor local only)"
    )
    p.add_argument("--shard", default="0/1", metavar="I/N", help="build only shard I of N (e.g. 0/4)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor(p)
    p.set_defaults(func=run_build_data)


def run_build_data(args: argparse.Namespace) -> int:
    from aonet.data.build import BuildSettings, build_dataset, build_synthetic, parse_shard
    from aonet.errors import EXIT_OK, EXIT_PARTIAL

    executor = executor_from_args(args)
    shard = parse_shard(args.shard)
    settings = BuildSettings(
        n_points=args.points,
        n_surface=args.surface_points,
        n_views=args.views,
        img_size=args.img_size,
        supersample=args.supersample,
        seed=args.seed,
        up=args.up,
    )
    common = dict(
        workers=args.workers,
        shard=shard,
        splits=tuple(args.split),
        progress=not args.no_progress,
        executor=executor,
    )
    with executor or contextlib.nullcontext():
        if args.synthetic:
            summary = build_synthetic(args.out, args.categories, args.shapes_per_category, settings, **common)
        else:
            summary = build_dataset(args.meshes, args.out, settings, category=args.category, **common)
    print(summary.report())
    return EXIT_PARTIAL if summary.failed else EXIT_OK  # the summary above names every failed shape
