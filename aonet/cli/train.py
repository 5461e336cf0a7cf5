"""`aonet train`: one model; DDP under `torchrun` (`aonet experiment` and `aonet quickstart`: cli/experiment.py)."""

from __future__ import annotations

import argparse

from aonet.cli.args import add_device, non_negative_int, positive_float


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
    p.add_argument(
        "--preset",
        help="preset(s) joined by '+', e.g. onet, paper+attn12, tiny (default onet; "
        "with --resume, the run's own config: a preset that differs from it is refused)",
    )
    p.add_argument(
        "--data", help="dataset root (sets data.root; with --resume, where the run's dataset now lives)"
    )
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue OUT with its own config: from OUT/checkpoints/latest.safetensors, or from step 0 "
        "if it was stopped before its first checkpoint (OUT/train_config.json); --set may change only "
        "the fields in aonet.training.RUNTIME_FIELDS (step and time budget, device, data.root, "
        "data.workers, train.tensorboard, train.n_render, train.keep_freed_memory)",
    )
    p.add_argument("--max-steps", type=non_negative_int, help="stop after this many optimizer steps in total")
    p.add_argument("--max-time", type=positive_float, help="stop after this many seconds of this invocation")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides, e.g. train.lr=1e-3 train.amp=bf16 data.workers=2",
    )
    add_device(p, default=None, extra="sets train.device; default: the config's")
    p.add_argument(
        "--channels-last",
        action="store_true",
        help="channels-last encoder, faster with bf16 on CPU (sets train.channels_last=true)",
    )
    p.add_argument(
        "--no-sync-bn",
        action="store_true",
        help="under DDP, keep per-process BatchNorm statistics (sets train.sync_bn=false)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    from aonet.training import command_config, train

    overrides = list(args.set)
    if args.channels_last:
        overrides.append("train.channels_last=true")
    if args.no_sync_bn:
        overrides.append("train.sync_bn=false")
    cfg = command_config(
        args.out,
        resume=args.resume,
        preset=args.preset,
        data_root=args.data,
        device=args.device,
        overrides=overrides,
    )
    run_dir = train(
        cfg,
        args.out,
        resume=args.resume,
        max_steps=args.max_steps,
        max_time=args.max_time,
        progress=not args.no_progress,
    )
    print(f"run directory: {run_dir}")
    return 0
