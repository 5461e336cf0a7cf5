"""Mesh extraction speed with the full-size model: encoder + MISE 32 -> 128 + marching cubes, per mesh.

An untrained decoder gives an almost constant field (MISE would stop after the 33^3 coarse points), so the
timed fields have a real surface and pay the full decoder cost for every point MISE asks for:
  sphere+aonet     aonet's path (ModelField -> `FoldedDecoder(decoder, c)`: CBN folded into per-code scale/shift and
                   fc_0, biases carried forward, residual add fused into the matmul) runs on every query point,
                   but the values returned are the analytic sphere's of the tests, so MISE evaluates exactly
                   ONet's 163,261 points;
  sphere+unfolded  the same with plain `model.decode` (bf16: under autocast), for comparison;
  shifted decoder  the random-weight decoder itself, its output bias moved so the level set cuts the box (a
                   real surface; the point count depends on the weights). bf16 is compared with fp32 (mesh IoU),
                   unchecked and checked (ModelField's fp32 recomputation near the level set).
Stages: "encode" (one 224 px image), "field" (decoder calls), "mise" (bookkeeping), "marching_cubes".
Also: the decoder alone on 100k points, fp32 and bf16, per chunk size.

    .venv/bin/python benchmarks/extract_speed.py [--threads 2] [--reps 3] [--chunks 4096,65536]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch

from aonet.extract import ModelField
from aonet.geometry import inside, probability_to_logit
from aonet.metrics import iou
from aonet.mise import extract_mesh
from aonet.models import build_model
from aonet.models.folded import FoldedDecoder

LEVEL = probability_to_logit(0.2)


def sphere_logits(points: torch.Tensor) -> torch.Tensor:
    return 50.0 * (0.4 - points.float().norm(dim=1)) + LEVEL


def timed(fn, reps: int):
    """Median and min seconds of `reps` calls, and the last result."""
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), out


def mesh_iou(a, b, points: np.ndarray) -> float:
    return iou(inside(a.vertices, a.faces, points), inside(b.vertices, b.faces, points))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--chunks", default="4096,65536", help="decoder chunk sizes to try (first: main one)")
    parser.add_argument("--preset", default="onet", help="model preset (full size: onet)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    chunks = [int(c) for c in args.chunks.split(",")]
    torch.manual_seed(0)
    model = build_model(args.preset).eval()
    image = torch.rand(1, 3, 224, 224)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, preset {args.preset}, reps {args.reps}"
    )

    with torch.inference_mode():
        model.encode(image)  # warm-up
        t_enc, t_enc_min, code = timed(lambda: model.encode(image)[0], args.reps)
    print(f"encode (1 image, 224 px): median {t_enc:.3f} s, min {t_enc_min:.3f} s")

    # decoder alone, 100k points
    points = torch.rand(100_000, 3) * 1.1 - 0.55
    print("\ndecoder on 100k points (s, median):")
    print("| chunk | model.decode fp32 | model.decode bf16 autocast | folded fp32 | folded bf16 |")
    print("|---:|---:|---:|---:|---:|")
    folded32, folded16 = (
        FoldedDecoder(model.decoder, code),
        FoldedDecoder(model.decoder, code, dtype=torch.bfloat16),
    )

    def unfolded(bf16: bool):
        def field(p):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return model.decode(p[None], code[None])[0].float()

        return field

    with torch.inference_mode():
        reference = model.decode(points[None, :4096], code[None])[0]
        assert torch.allclose(folded32(points[:4096]), reference, atol=1e-4, rtol=1e-4), "folded path differs"
    for chunk in chunks:
        row = []
        for fn in (unfolded(False), unfolded(True), folded32, folded16):

            def run(fn=fn, chunk=chunk):
                with torch.inference_mode():
                    for s in range(0, len(points), chunk):
                        fn(points[s : s + chunk])

            run()
            row.append(timed(run, args.reps)[0])
        print(f"| {chunk} | " + " | ".join(f"{t:.3f}" for t in row) + " |")

    # full extraction
    with torch.inference_mode():
        probe = model.decode((torch.rand(1, 35937, 3) * 1.1 - 0.55), code[None])[0]
    model.decoder.fc_out.bias.data -= float(probe.median()) - LEVEL  # level set through the box
    grid_points = np.random.default_rng(0).uniform(-0.55, 0.55, (100_000, 3))

    def with_sphere_values(decoder_field):
        def field(p):  # full decoder cost, the sphere's values: exactly ONet's 163,261 points
            decoder_field(p)
            return sphere_logits(p)

        return field

    cases = []  # (field name, precision, chunk, make_field)
    for chunk in chunks:
        for bf16 in (False, True):
            precision = "bf16" if bf16 else "fp32"
            cases.append(
                (
                    "sphere+aonet",
                    precision,
                    chunk,
                    lambda bf16=bf16: with_sphere_values(ModelField(model, code, bf16=bf16)),
                )
            )
            cases.append(
                ("sphere+unfolded", precision, chunk, lambda bf16=bf16: with_sphere_values(unfolded(bf16)))
            )
    chunk = chunks[0]
    cases.append(("shifted decoder", "fp32", chunk, lambda: ModelField(model, code)))
    cases.append(
        ("shifted decoder", "bf16", chunk, lambda: ModelField(model, code, bf16=True, check_bf16=False))
    )
    cases.append(("shifted decoder", "bf16 checked", chunk, lambda: ModelField(model, code, bf16=True)))

    print("\nper mesh (s, median over reps; 'per mesh' = encode + extract_mesh):")
    print(
        "| field | precision | chunk | points | rechecked fp32 | encode | field | mise | marching cubes "
        "| per mesh | IoU vs fp32 |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    reference = {}
    for name, precision, chunk, make_field in cases:
        field = make_field()
        extract_mesh(field, chunk=chunk)  # warm-up
        runs = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            with torch.inference_mode():
                model.encode(image)
            t_encode = time.perf_counter() - t0
            mesh, stats = extract_mesh(field, chunk=chunk)
            runs.append((t_encode, time.perf_counter() - t0, stats, mesh))
        med = {
            k: statistics.median(r[2]["seconds"][k] for r in runs)
            for k in ("field", "mise", "marching_cubes")
        }
        mesh = runs[-1][3]
        reference.setdefault((name, chunk), mesh)
        agreement = mesh_iou(mesh, reference[(name, chunk)], grid_points) if len(mesh.faces) else math.nan
        rechecked = getattr(field, "points_rechecked", 0) // (args.reps + 1)
        print(f"| {name} | {precision} | {chunk} | {runs[-1][2]['points_evaluated']} | {rechecked} | "
              f"{statistics.median(r[0] for r in runs):.3f} | {med['field']:.3f} | {med['mise']:.3f} | "
              f"{med['marching_cubes']:.3f} | {statistics.median(r[1] for r in runs):.3f} | "
              f"{agreement:.4f} |")  # fmt: skip

    # MISE bookkeeping alone (analytic sphere)
    t_med, t_min, (mesh, stats) = timed(lambda: extract_mesh(sphere_logits), args.reps)
    print(f"\nanalytic sphere, no network: {stats['points_evaluated']} points, total median {t_med:.3f} s "
          f"(mise {stats['seconds']['mise']:.3f}, marching cubes {stats['seconds']['marching_cubes']:.3f}, "
          f"field {stats['seconds']['field']:.3f})")  # fmt: skip


if __name__ == "__main__":
    main()
