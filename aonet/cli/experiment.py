"""`aonet experiment` (the paper's grid) and `aonet quickstart` (data -> two models -> report, on a CPU)."""

from __future__ import annotations

import argparse

from aonet.cli.args import add_executor, add_extract, extract_options, float_range, name_list, positive_int


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="the paper's per-category x variant grid: train, generate, evaluate; tables and ensemble manifest",
    )
    p.add_argument("--data", required=True, help="dataset root (train/val/test lists)")
    p.add_argument("--out", required=True, help="experiment folder (resumable)")
    p.add_argument(
        "--categories", type=name_list, help="comma-separated names or synsets (default: all in the dataset)"
    )
    p.add_argument(
        "--variants",
        type=name_list,
        default=["none", "attn12", "attn34"],
        help="variants the ensemble chooses from (default: none,attn12,attn34)",
    )
    p.add_argument(
        "--extra-variants", type=name_list, default=[], help="per-category ablations, e.g. attn1234,adain"
    )
    p.add_argument("--all-class", action="store_true", help="also one all-class model per variant")
    p.add_argument("--preset", default="onet", help="training preset: onet, paper, tiny, ...")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for every run")
    p.add_argument("--max-steps", type=positive_int, help="train.max_steps of every run")
    p.add_argument("--limit", type=positive_int, help="test shapes per category")
    p.add_argument("--router", help="trained router run to put in the ensemble manifest")
    p.add_argument(
        "--baselines",
        type=name_list,
        default=[],
        help="also score baselines on the same test shapes, as labelled rows of Tables II-III and paired "
        "differences in baselines.md: retrieval (nearest training image by the none model's encoder; with "
        "--router also by the router's features), oracle (training shape of best IoU against the GT)",
    )
    p.add_argument(
        "--retrieval-encoder",
        help="variant whose trained encoder the retrieval baseline uses (default: none)",
    )
    p.add_argument("--no-progress", action="store_true")
    g = add_executor(
        p,
        "the cells as Ray tasks, one GPU per training cell on a GPU cluster, else one CPU (cells, checkpoints "
        "and tables on a filesystem every worker sees)",
    )
    g.add_argument(
        "--gpus",
        type=gpu_slots,
        metavar="0,1,...",
        help="a process pool on this machine, one cell per listed GPU at a time (no Ray); 'cpu' entries are "
        "CPU slots (e.g. cpu,cpu). Not with --executor ray (Ray assigns GPUs itself)",
    )
    add_extract(p, bf16=False)
    p.set_defaults(func=run_experiment_cmd)

    p = subparsers.add_parser(
        "quickstart",
        help="build a small synthetic set, train two small models, reconstruct, evaluate, report",
    )
    p.add_argument("--out", default="quickstart", help="output folder (default: ./quickstart)")
    p.add_argument("--fast", action="store_true", help="a seconds-long smoke run (meaningless numbers)")
    p.add_argument(
        "--steps", type=positive_int, help="training steps per model (default: QuickstartSettings.max_steps)"
    )
    p.add_argument(
        "--train-seconds",
        type=float_range(0.0),
        help="safety time limit per model in seconds, 0 = none (default 1800); a model it stops trains "
        "fewer steps and the log and report say its result is degraded",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_quickstart_cmd)


def gpu_slots(text: str) -> list[str]:
    """argparse type of --gpus: CUDA device indices and/or 'cpu', comma-separated (`aonet.executors.parse_slots`)."""
    from aonet.errors import AonetError
    from aonet.executors import parse_slots

    try:
        return parse_slots(text)
    except AonetError:
        raise argparse.ArgumentTypeError(
            f"expected CUDA device indices or 'cpu', comma-separated (e.g. 0,1,2,3 or cpu,cpu), got {text!r}"
        ) from None


def run_experiment_cmd(args: argparse.Namespace) -> int:
    from pathlib import Path

    from aonet.executors import make_executor

    with make_executor(args.executor, address=args.address, gpus=args.gpus) as executor:
        result = _run(args, executor)
    print(f"selected variants: {result['selected']}")
    print(f"tables: {', '.join(t['md'] for t in result['tables'].values())}")
    if "baselines" in result["tables"]:
        print(Path(result["tables"]["baselines"]["md"]).read_text(), end="")
    print(f"ensemble manifest: {result['ensemble']}")
    return 0


def _run(args: argparse.Namespace, executor) -> dict:
    from aonet.experiment import run_experiment

    return run_experiment(
        args.data,
        args.out,
        categories=args.categories,
        variants=args.variants,
        extra_variants=args.extra_variants,
        all_class=args.all_class,
        preset=args.preset,
        overrides=args.set,
        max_steps=args.max_steps,
        limit=args.limit,
        baselines=args.baselines,
        retrieval_encoder=args.retrieval_encoder,
        router=args.router,
        generate_options=extract_options(args),
        progress=not args.no_progress,
        executor=executor,
    )


def run_quickstart_cmd(args: argparse.Namespace) -> int:
    import dataclasses

    from aonet.quickstart import FAST, QuickstartSettings, run_quickstart

    settings = FAST if args.fast else QuickstartSettings()
    if args.steps is not None:
        settings = dataclasses.replace(settings, max_steps=args.steps)
    if args.train_seconds is not None:
        settings = dataclasses.replace(settings, train_seconds=args.train_seconds)
    page = run_quickstart(args.out, settings, progress=not args.no_progress)
    print(f"report: {page}")
    return 0
