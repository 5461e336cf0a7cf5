"""`aonet reconstruct` (images -> meshes), `aonet train-router` and `aonet demo` (the Gradio app)."""

from __future__ import annotations

import argparse
import sys

from aonet.cli.args import (
    add_device,
    add_extract,
    extract_options,
    foreground_ratio,
    int_list,
    name_list,
    non_negative_int,
    port,
    positive_float,
    positive_int,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("reconstruct", help="reconstruct meshes from images (files, folders or globs)")
    p.add_argument("images", nargs="+", help="image files, folders of images, or glob patterns")
    p.add_argument("-o", "--out", required=True, help="folder for the meshes")
    _add_model_args(p, required=True)
    p.add_argument(
        "--category", help="with --ensemble: use this category's model (name or synset), bypassing the router"
    )
    p.add_argument(
        "--format", default="obj", choices=("obj", "ply", "off", "glb", "stl"), help="mesh file format"
    )
    add_extract(p, bf16=None, refine=False)
    _add_image_args(p)
    p.add_argument(
        "--save-input", action="store_true", help="also write the framed input image as <name>_input.png"
    )
    p.set_defaults(func=run_reconstruct)

    p = subparsers.add_parser("train-router", help="train the ensemble's category router (image classifier)")
    p.add_argument("--data", required=True, help="dataset root in ONet's layout")
    p.add_argument("--out", required=True, help="router folder to write")
    p.add_argument(
        "--categories", type=name_list, help="comma-separated names or synsets (default: all in the dataset)"
    )
    p.add_argument(
        "--init-run", help="start from this reconstruction run's encoder (trains a linear head on it)"
    )
    p.add_argument(
        "--finetune", action="store_true", help="with --init-run: train the whole network, not just the head"
    )
    p.add_argument(
        "--width", type=positive_int, default=16, help="from scratch: ResNet layer1 channels (64 = ResNet-18)"
    )
    p.add_argument(
        "--blocks",
        type=int_list(4, lo=1),
        default=(1, 1, 1, 1),
        help="from scratch: blocks per ResNet layer (2,2,2,2 = ResNet-18)",
    )
    p.add_argument("--img-size", type=positive_int, default=64, help="from scratch: input size in pixels")
    p.add_argument("--steps", type=positive_int, default=500)
    p.add_argument("--batch-size", type=positive_int, default=32)
    p.add_argument("--lr", type=positive_float, default=1e-3)
    add_device(p)
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--workers", type=non_negative_int, default=0, help="DataLoader worker processes")
    p.set_defaults(func=run_train_router)

    p = subparsers.add_parser("demo", help="serve the Gradio demo (photo -> mesh, comparison, user study)")
    _add_model_args(p, required=True)
    p.add_argument(
        "--compare", help="a second run shown side by side (e.g. --run no-attention --compare attention)"
    )
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: local only)")
    p.add_argument("--port", type=port, default=7860)
    p.add_argument("--examples", help="folder of example images (default: generated ones)")
    p.add_argument("--votes", default="votes.csv", help="CSV file the user-study votes are appended to")
    p.add_argument("--concurrency", type=positive_int, default=1, help="reconstructions running at once")
    p.add_argument("--max-upload-mb", type=positive_float, default=20.0)
    p.add_argument(
        "--keep-results",
        type=positive_int,
        default=32,
        help="results kept downloadable (~1.3 MB each); older ones are deleted, all at shutdown",
    )
    p.add_argument("--share", action="store_true", help="ask Gradio for a public share link (needs internet)")
    add_extract(p, bf16=None, refine=False)
    _add_image_args(p)
    p.set_defaults(func=run_demo)


def _add_model_args(p: argparse.ArgumentParser, required: bool) -> None:
    g = p.add_mutually_exclusive_group(required=required)
    g.add_argument("--run", help="trained run folder (model.safetensors + config.json)")
    g.add_argument("--ensemble", help="ensemble manifest JSON (per-category runs + router)")
    add_device(p)


def _add_image_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input framing (aonet.images.prepare_image)")
    g.add_argument(
        "--foreground-ratio",
        type=foreground_ratio,
        default=None,
        help="object's longest side over the image side after recentring (default 0.8; 0 = keep framing)",
    )
    g.add_argument(
        "--background",
        default="auto",
        choices=("auto", "remove", "keep"),
        help="auto: alpha / plain-background detection; remove: rembg (optional, local model); "
        "keep: no recentring",
    )
    g.add_argument(
        "--first-frame", action="store_true", help="accept animated images by using their first frame"
    )


def _options(args: argparse.Namespace) -> dict:
    from aonet.reconstruct import ImageOptions

    image = {"background": args.background, "first_frame": args.first_frame}
    if args.foreground_ratio is not None:  # else ImageOptions' default
        image["foreground_ratio"] = args.foreground_ratio
    return {"extract": extract_options(args), "image": ImageOptions(**image)}


def load_reconstructor(args: argparse.Namespace):
    """The Reconstructor named by --run / --ensemble with the extraction and image flags."""
    from aonet.reconstruct import Reconstructor

    if args.run:
        return Reconstructor.from_run(args.run, device=args.device, **_options(args))
    return Reconstructor.from_ensemble(args.ensemble, device=args.device, **_options(args))


def run_reconstruct(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from aonet.errors import EXIT_OK, EXIT_PARTIAL, AonetError
    from aonet.reconstruct import FileResult, expand_inputs, reconstruct_files

    if args.category is not None and args.run:
        raise AonetError(
            f"--category {args.category!r} picks a model of an --ensemble; --run {args.run} is one "
            "model that reconstructs every image: drop --category"
        )
    paths, failures = expand_inputs(args.images)
    rec = load_reconstructor(args)

    def report(o: FileResult) -> None:
        if o.error is not None:
            tqdm.write(f"FAILED {o.source}: {o.error}", file=sys.stderr)
            return
        r, t = o.result, o.result.timings
        route = f"  model {r.route.describe()}" if r.route.reason != "single" else ""
        tqdm.write(
            f"{o.source} -> {o.output}  {len(r.mesh.faces)} faces  {t['total']:.2f} s (prepare "
            f"{t['prepare']:.2f}, encode {t['encode']:.2f}, extract {t['extract']:.2f}){route}"
        )
        for note in r.info.notes:
            tqdm.write(f"  note: {note}")

    outcomes = reconstruct_files(
        rec,
        paths,
        args.out,
        file_type=args.format,
        category=args.category,
        save_input=args.save_input,
        on_result=report,
    )
    failures += [(o.source, o.error) for o in outcomes if o.error is not None]
    done = sum(o.error is None for o in outcomes)
    print(f"{done} of {done + len(failures)} image(s) reconstructed into {args.out}")
    if failures:
        print(f"{len(failures)} failed:", file=sys.stderr)
        for name, reason in failures:
            print(f"  {name}: {reason}", file=sys.stderr)
        errnos = {o.os_errno for o in outcomes}
        if (
            outcomes and len(errnos) == 1 and None not in errnos
        ):  # every output failed to write, alike: say so
            import os

            errno = errnos.pop()
            raise OSError(errno, os.strerror(errno), args.out)
        return EXIT_PARTIAL
    return EXIT_OK


def run_train_router(args: argparse.Namespace) -> int:
    from aonet.router import train_router

    report = train_router(
        args.data,
        args.out,
        categories=args.categories,
        init_run=args.init_run,
        freeze=False if args.finetune else None,
        width=args.width,
        blocks=tuple(args.blocks),
        img_size=args.img_size,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        device=args.device,
        seed=args.seed,
        workers=args.workers,
    )
    print(f"router trained ({report.steps} steps, {report.seconds:.1f} s) -> {args.out}")
    print("test split, view 000, top-1 accuracy:")
    print(report.table())
    return 0


def run_demo(args: argparse.Namespace) -> int:
    from aonet.demo import build_demo, launch
    from aonet.reconstruct import Reconstructor

    main = load_reconstructor(args)
    compare = (
        Reconstructor.from_run(args.compare, device=args.device, **_options(args)) if args.compare else None
    )
    demo = build_demo(
        main,
        compare=compare,
        examples=args.examples,
        votes_path=args.votes,
        concurrency=args.concurrency,
        max_upload_mb=args.max_upload_mb,
        keep_results=args.keep_results,
        labels=(args.run or args.ensemble, args.compare),
    )
    launch(demo, host=args.host, port=args.port, share=args.share, max_upload_mb=args.max_upload_mb)
    return 0
