"""`aonet train` (one model; DDP under `torchrun`) `aonet experiment` (the paper's grid) and
`aonet quickstart` (data -> two models -> report, on a CPU)."""

from __future__ import annotations

import argparse

from aonet.cli.args import (
    check_lattice,
    comma_list,
    float_range,
    non_negative_int,
    positive_float,
    positive_int,
    resolution0,
    upsampling_steps,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train an occupancy network on a dataset in ONet's layout",
        description="Train an occupancy network. Under torchrun (e.g. `torchrun --nproc_per_node 4 -m aonet train "
        "...`) every process trains a shard of the global batch (train.batch_size) with DDP.",
        epilog="signals: SIGINT (Ctrl-C) saves OUT/checkpoints/latest.safetensors and exits 130; SIGTERM "
        "(preemption, `timeout`, Kubernetes) finishes the current step, saves it and exits 143; SIGUSR1 (e.g. "
        "SLURM's `--signal=USR1@120` before a time limit) does the same and exits 75: requeue the job and rerun "
        "the same command with --resume. Under torchrun every rank stops at the same step; torchrun forwards "
        "SIGTERM to its workers (SIGUSR1 too with TORCHELASTIC_SIGNALS_TO_HANDLE=SIGTERM,SIGINT,SIGUSR1), waits 30 s "
        "before killing them, and exits with its own code.",
    )
    p.add_argument("--preset", help="preset(s) joined by '+', e.g. onet, paper+attn12, tiny (default onet; "
                   "with --resume, the run's own config: a preset that differs from it is refused)")
    p.add_argument("--data", help="dataset root (sets data.root; with --resume, where the run's dataset now lives)")
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--resume", action="store_true",
                   help="continue OUT with its own config: from OUT/checkpoints/latest.safetensors, or from step 0 "
                   "if it was stopped before its first checkpoint (OUT/train_config.json); --set may change only "
                   "the fields in aonet.training.RUNTIME_FIELDS (step and time budget, device, data.root, "
                   "data.workers, train.tensorboard, train.n_render, train.keep_freed_memory)")
    p.add_argument("--max-steps", type=non_negative_int, help="stop after this many optimizer steps in total")
    p.add_argument("--max-time", type=positive_float, help="stop after this many seconds of this invocation")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. train.lr=1e-3 train.amp=bf16 data.workers=2")
    p.add_argument("--device", help="auto (cuda > mps > cpu), cpu, cuda, cuda:1, mps (sets train.device)")
    p.add_argument("--channels-last", action="store_true",
                   help="channels-last encoder, faster with bf16 on CPU (sets train.channels_last=true)")
    p.add_argument("--no-sync-bn", action="store_true",
                   help="under DDP, keep per-process BatchNorm statistics (sets train.sync_bn=false)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)
    register_experiment(subparsers)
    register_quickstart(subparsers)


def run_train(args: argparse.Namespace) -> int:
    from aonet.training import command_config, train

    overrides = list(args.set)
    if args.channels_last:
        overrides.append("train.channels_last=true")
    if args.no_sync_bn:
        overrides.append("train.sync_bn=false")
    cfg = command_config(args.out, resume=args.resume, preset=args.preset, data_root=args.data, device=args.device,
                         overrides=overrides)
    run_dir = train(cfg, args.out, resume=args.resume, max_steps=args.max_steps, max_time=args.max_time,
                    progress=not args.no_progress)
    print(f"run directory: {run_dir}")
    return 0


def register_experiment(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="the paper's per-category x variant grid: train, generate, evaluate; tables and ensemble manifest",
    )
    p.add_argument("--data", required=True, help="dataset root (train/val/test lists)")
    p.add_argument("--out", required=True, help="experiment folder (resumable)")
    p.add_argument("--categories", type=comma_list, help="comma-separated names or synsets (default: all in the dataset)")
    p.add_argument("--variants", type=comma_list, default="none,attn12,attn34", help="variants the ensemble chooses from")
    p.add_argument("--extra-variants", default="", help="per-category ablations, e.g. attn1234,adain")
    p.add_argument("--all-class", action="store_true", help="also one all-class model per variant")
    p.add_argument("--preset", default="onet", help="training preset: onet, paper, tiny, ...")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for every run")
    p.add_argument("--max-steps", type=positive_int, help="train.max_steps of every run")
    p.add_argument("--limit", type=positive_int, help="test shapes per category")
    p.add_argument("--resolution0", type=resolution0, default=32, help="mesh extraction base resolution")
    p.add_argument("--upsampling-steps", type=upsampling_steps, default=2, help="MISE upsampling steps")
    p.add_argument("--router", help="trained router run to put in the ensemble manifest")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_experiment_cmd)


def run_experiment_cmd(args: argparse.Namespace) -> int:
    from aonet.experiment import run_experiment
    from aonet.extract import ExtractOptions

    check_lattice(args.resolution0, args.upsampling_steps)
    split = lambda s: [x.strip() for x in (s or "").split(",") if x.strip()]  # noqa: E731
    result = run_experiment(
        args.data, args.out, categories=split(args.categories) or None, variants=split(args.variants),
        extra_variants=split(args.extra_variants), all_class=args.all_class, preset=args.preset,
        overrides=args.set, max_steps=args.max_steps, limit=args.limit, router=args.router,
        generate_options=ExtractOptions(resolution0=args.resolution0, upsampling_steps=args.upsampling_steps,
                                        bf16=False),  # scores in fp32: independent of the hardware
        progress=not args.no_progress,
    )
    print(f"selected variants: {result['selected']}")
    print(f"tables: {', '.join(t['md'] for t in result['tables'].values())}")
    print(f"ensemble manifest: {result['ensemble']}")
    return 0


def register_quickstart(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "quickstart", help="build a small synthetic set, train two small models, reconstruct, evaluate, report"
    )
    p.add_argument("--out", default="quickstart", help="output folder (default: ./quickstart)")
    p.add_argument("--fast", action="store_true", help="a seconds-long smoke run (meaningless numbers)")
    p.add_argument("--steps", type=positive_int,
                   help="training steps per model (default: QuickstartSettings.max_steps)")
    p.add_argument("--train-seconds", type=float_range(0.0),
                   help="safety time limit per model in seconds, 0 = none (default 1800); a model it stops trains "
                        "fewer steps and the log and report say its result is degraded")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_quickstart_cmd)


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
