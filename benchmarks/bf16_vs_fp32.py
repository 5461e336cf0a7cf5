"""bf16 vs fp32 mesh extraction on a briefly trained full-size model (the extraction issue's precision check).

Builds a small synthetic set (3 categories x 8 shapes, 137 px), trains the full-size `onet` model for --steps
steps (bf16 autocast, channels-last; ~2.5 min for 150 steps on 2 cores), then extracts each test shape's mesh
(MISE 32 -> 128) with the fp32 folded decoder, with bf16 + the fp32 re-check near the surface (the bf16 path:
`aonet reconstruct`'s default on AMX CPUs, `aonet generate --bf16`) at margins 2x (shipped) and 4x, and with
unchecked bf16, and the bf16 path through torch.compile (`--compile`; its first call, which compiles, is the
untimed warm-up), and reports seconds per mesh (extract_mesh only; encoding adds ~0.03 s) and the
IoU of each mesh against the fp32 mesh on 100k uniform points.

    .venv/bin/python benchmarks/bf16_vs_fp32.py [--out /tmp/aonet_bf16] [--steps 150] [--shapes 4]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="/tmp/aonet_bf16")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--shapes", type=int, default=4, help="test shapes to extract")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    import aonet
    from aonet.config import apply_overrides, get_config
    from aonet.data import BuildSettings, ShapeNetDataset, build_synthetic
    from aonet.extract import ModelField
    from aonet.geometry import inside
    from aonet.metrics import iou
    from aonet.mise import extract_mesh
    from aonet.training import train

    root = Path(args.out)
    data, run = root / "data", root / "run"
    if not (data / "metadata.yaml").exists():
        build_synthetic(
            data,
            ["chair", "airplane", "table"],
            8,
            settings=BuildSettings(n_views=4, img_size=137, n_points=20000, n_surface=20000),
            progress=False,
        )
    cfg = apply_overrides(
        get_config("onet"),
        [
            "train.amp=bf16",
            "train.batch_size=16",
            f"train.max_steps={args.steps}",
            f"train.validate_every={args.steps}",
            f"train.checkpoint_every={args.steps}",
            "data.workers=2",
            "train.val_points=20000",
            "train.channels_last=true",
        ],
    )
    cfg.data.root = str(data)
    if not (run / "model.safetensors").exists():
        t0 = time.time()
        train(cfg, run, resume=True, progress=False)
        print(f"trained {args.steps} steps in {time.time() - t0:.0f} s")
    model = aonet.load_model(run)
    ds = ShapeNetDataset(data, "test", img_size=cfg.data.img_size)
    points = np.random.default_rng(0).uniform(-0.55, 0.55, (100_000, 3))
    variants = {
        "fp32": {},
        "bf16 checked (the bf16 path)": {"bf16": True},
        "bf16 checked, margin x4": {"bf16": True, "margin_factor": 4.0},
        "bf16 checked + torch.compile": {"bf16": True, "compile": True},
        "bf16 unchecked": {"bf16": True, "check_bf16": False},
    }
    print("| shape | path | s per mesh | points | re-checked in fp32 | IoU vs fp32 mesh |")
    print("|---|---|---:|---:|---:|---:|")
    for i in range(min(args.shapes, len(ds))):
        with torch.inference_mode():
            code = model.encode(ds[i]["image"][None])[0]
        reference = None
        for name, kwargs in variants.items():
            extract_mesh(ModelField(model, code, **kwargs))  # warm-up
            field = ModelField(model, code, **kwargs)
            t0 = time.perf_counter()
            mesh, stats = extract_mesh(field)
            seconds = time.perf_counter() - t0
            occ = (
                inside(mesh.vertices, mesh.faces, points) if len(mesh.faces) else np.zeros(len(points), bool)
            )
            reference = occ if reference is None else reference
            print(
                f"| {ds.models[i][1]} | {name} | {seconds:.3f} | {stats['points_evaluated']} | "
                f"{field.points_rechecked} | {iou(occ, reference):.4f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
