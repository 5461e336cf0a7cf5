"""`aonet info` (architecture and parameter counts), `aonet convert-onet` / `aonet export-onet` (ONet checkpoints
in and out)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("info", help="print a preset's architecture with parameter counts")
    p.add_argument(
        "--preset", default="onet", help="preset name(s) joined by '+', e.g. onet, attn12, tiny+attn34"
    )
    p.add_argument("--run", help="describe a saved run directory instead of a preset")
    p.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. model.c_dim=128"
    )
    p.add_argument("--modules", action="store_true", help="also print the full module tree")
    p.set_defaults(func=run_info)

    p = subparsers.add_parser("convert-onet", help="import an official ONet image checkpoint (.pt)")
    p.add_argument("checkpoint", help="ONet checkpoint, e.g. onet_img2mesh_3-f786b04a.pt")
    p.add_argument("out_dir", help="run directory to write (model.safetensors + config.json)")
    p.set_defaults(func=run_convert)

    p = subparsers.add_parser("export-onet", help="write a no-attention CBN run as an ONet checkpoint (.pt)")
    p.add_argument("run", help="run folder (model.safetensors + config.json) or weights file")
    p.add_argument("out", help="ONet checkpoint to write, e.g. out/img/aonet/model_best.pt")
    p.set_defaults(func=run_export)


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


def run_export(args: argparse.Namespace) -> int:
    from aonet.convert import export_onet

    info = export_onet(args.run, args.out)
    hidden = (
        "" if info["hidden_size"] == 256 else f", model.decoder_kwargs.hidden_size: {info['hidden_size']}"
    )
    print(
        f"exported {args.run} -> {args.out} ({info['tensors']} tensors, {info['parameters']:,} parameters); "
        f"ONet config: method onet, model.encoder resnet18, model.decoder cbatchnorm, "
        f"model.c_dim {info['c_dim']}, model.z_dim 0{hidden}, data.img_size {info['img_size']}"
    )
    return 0
