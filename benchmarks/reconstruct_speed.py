"""Photo-to-mesh speed: one 137-px image -> mesh with the full-size model (ONet ResNet-18 + CBN decoder).

Prints cold start (imports, model load, first reconstruction) and warm per-image time (median of --reps after
warm-up) with the per-stage split, for the default precision (bf16 with fp32 re-checks where bf16 is fast, see
`aonet.extract.ModelField`) and plain fp32 (`--no-bf16`). Without --run the model has
random weights with the decoder's output bias shifted so that about 30% of the box is occupied, so MISE refines
a real surface; at ONet's initialisation every block's fc_1 is zero, so that decoder's bf16 and fp32 logits
coincide and the re-check margin is its 1e-4 floor (pass --run with a trained model for the numbers a user sees).

    .venv/bin/python benchmarks/reconstruct_speed.py [--run RUN] [--preset onet] [--threads 2] [--reps 5] [--compile]
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402


def synthetic_photo(path: Path) -> Path:
    """A 137x137 Choy-style render of the synthetic chair (falls back to a drawn box)."""
    from aonet.demo import example_images

    try:
        return example_images(path.parent, categories=("chair",))[0]
    except Exception:
        import numpy as np
        from PIL import Image

        a = np.full((137, 137, 3), 255, np.uint8)
        a[30:110, 45:95] = (150, 110, 80)
        Image.fromarray(a).save(path)
        return path


def surface_model(preset: str = "onet"):
    """A random-weight model of `preset` (seed 0, eval mode) whose decoder output bias is shifted so that ~30% of
    the box is inside: MISE then refines a real surface through the volume (benchmarks/contention.py and
    cold_start.py use it too)."""
    import torch

    import aonet
    from aonet.geometry import probability_to_logit

    torch.manual_seed(0)
    model = aonet.build_model(preset).eval()
    with torch.no_grad():
        grid = (torch.rand(1, 20000, 3) - 0.5) * 1.1
        logits = model.decode(grid, model.encode(torch.rand(1, 3, 224, 224)))[0]
        model.decoder.fc_out.bias -= torch.quantile(logits, 0.7) - probability_to_logit(0.2)
    return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", help="trained run folder (default: random full-size model)")
    p.add_argument("--preset", default="onet", help="preset when no --run is given")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--device", default="auto")
    p.add_argument(
        "--compile", action="store_true", help="also time the default path with --compile (torch.compile)"
    )
    args = p.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    import aonet
    from aonet.config import get_config
    from aonet.reconstruct import Reconstructor

    work = Path(tempfile.mkdtemp(prefix="aonet-bench-"))
    run = args.run
    if run is None:
        run = work / "run"
        aonet.save_model(surface_model(args.preset), run, config=get_config(args.preset))
    image = synthetic_photo(work / "chair.png")
    t_imports = time.perf_counter() - T_START

    t0 = time.perf_counter()
    rec = Reconstructor.from_run(run, device=args.device)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    first = rec.run(image)
    t_first = time.perf_counter() - t0
    print(
        f"device {rec.device}, {torch.get_num_threads()} threads, model {args.run or args.preset + ' (random)'}"
    )
    print(
        f"cold start: imports {t_imports:.2f} s + load {t_load:.2f} s + first image {t_first:.2f} s "
        f"= {t_imports + t_load + t_first:.2f} s  (mesh {len(first.mesh.faces):,} faces, "
        f"{first.stats['points_evaluated']:,} points)"
    )
    variants = [("default", None, False), ("fp32 (--no-bf16)", False, False)]
    if args.compile:
        variants.append(("default + --compile", None, True))
    for label, bf16, compile in variants:
        rec.extract.bf16, rec.extract.compile = bf16, compile
        t0 = time.perf_counter()
        rec.run(image)  # warm-up (with --compile: compiles the decoder)
        warm_up = time.perf_counter() - t0
        results = [rec.run(image) for _ in range(args.reps)]
        med = {k: statistics.median(r.timings[k] for r in results) for k in results[0].timings}
        stages = ", ".join(
            f"{k} {med[k] * 1000:.0f} ms" for k in ("prepare", "encode", "field", "marching_cubes")
        )
        print(
            f"warm {label}: {med['total']:.3f} s per image (median of {args.reps}; "
            f"min {min(r.timings['total'] for r in results):.3f} s): {stages}, other extraction "
            f"{(med['extract'] - med['field'] - med['marching_cubes']) * 1000:.0f} ms"
            + (f"; first call {warm_up:.1f} s" if compile else "")
        )


if __name__ == "__main__":
    main()
