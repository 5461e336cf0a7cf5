"""`aonet info` (architecture and parameter counts) and `aonet convert-onet` (import ONet checkpoints)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("info", help="print a preset's architecture with parameter counts")
    p.add_argument("--preset", default="onet", help="preset name(s) joined by '+', e.g. onet, attn12, tiny+attn34")
    p.add_argument("--run", help="describe a saved run directory instead of a preset")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. model.c_dim=128")
    p.add_argument("--modules", action="store_true", help="also print the full module tree")
    p.set_defaults(func=run_info)

    p = subparsers.add_parser("convert-onet", help="import an official ONet image checkpoint (.pt)")
    p.add_argument("checkpoint", help="ONet checkpoint, e.g. onet_img2mesh_3-f786b04a.pt")
    p.add_argument("out_dir", help="run directory to write (model.safetensors + config.json)")
    p.set_defaults(func=run_convert)


def run_info(args: argparse.Namespace) -> int:
    import json

    from aonet.checkpoint import load_model
    from aonet.config import apply_overrides, config_to_dict, get_config
    from aonet.models import build_model

    if args.run:
        model = load_model(args.run)
        title = args.run
    else:
        cfg = apply_overrides(get_config(args.preset), args.set)
        cfg.model.pretrained = None
        model = build_model(cfg.model)
        title = f"preset {cfg.name}"
    print(f"aonet OccupancyNetwork ({title})")
    print("model config:", json.dumps(config_to_dict(model.config)))
    if args.modules:
        print(model)
    rows = model.parameter_counts()
    width = max(len(n) for n, _ in rows)
    for name, count in rows:
        print(f"  {name:<{width}}  {count:>12,}")
    enc = sum(p.numel() for p in model.encoder.parameters())
    dec = sum(p.numel() for p in model.decoder.parameters())
    print(f"  {'encoder total':<{width}}  {enc:>12,}")
    print(f"  {'decoder total':<{width}}  {dec:>12,}")
    print(f"  {'total':<{width}}  {enc + dec:>12,}")
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from aonet.convert import convert_onet

    model = convert_onet(args.checkpoint, args.out_dir)
    n = sum(p.numel() for p in model.parameters())
    print(f"converted {args.checkpoint} -> {args.out_dir} ({n:,} parameters)")
    return 0
