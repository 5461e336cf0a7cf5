"""Speed of `aonet.metrics.eval_mesh` for one mesh (about 10k faces) against 100k GT surface and 100k occupancy
points, with the time of each stage and, for reference, the point-by-point winding-number inside test.

Fixture: prediction = a marching-cubes sphere (R = 0.4) decimated to ~10k faces; GT = the same sphere scaled
by --scale (100k surface samples with normals, 100k uniform occupancy points in [-0.55, 0.55]^3). The default
1.05 puts the surfaces 0.02 apart, a Chamfer-L1 of 0.02 (0.2 x10, ONet's typical error); nearest-neighbour
queries get slower the farther the clouds are (--scale 1.0: the noise floor, the fastest case).

    .venv/bin/python benchmarks/eval_speed.py [--reps 7] [--threads 2] [--scale 1.05]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from aonet import geometry as G
from aonet import metrics as M
from aonet.geometry import probability_to_logit
from aonet.mise import extract_mesh


def timed(fn, reps: int) -> tuple[float, float]:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reps", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (pykdtree / pcu use OpenMP)")
    parser.add_argument("--faces", type=int, default=10_000)
    parser.add_argument("--scale", type=float, default=1.05, help="GT = prediction scaled by this")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    level = probability_to_logit(0.2)
    sphere, _ = extract_mesh(lambda p: 50.0 * (0.4 - p.norm(dim=1)) + level, simplify=args.faces)
    gt_mesh = sphere.copy()
    gt_mesh.vertices = gt_mesh.vertices * args.scale
    pointcloud, normals = G.sample_surface(gt_mesh, 100_000, seed=1)
    points = np.random.default_rng(0).uniform(-0.55, 0.55, (100_000, 3)).astype(np.float32)
    occupancies = np.linalg.norm(points, axis=1) < 0.4 * args.scale
    samples, sample_normals = G.sample_surface(sphere, 100_000, seed=0)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    print(f"prediction: {len(faces)} faces; GT: {len(pointcloud)} surface points, {len(points)} occupancy points; "
          f"GT scale {args.scale}; {args.threads} threads, {args.reps} reps (median / min seconds)")  # fmt: skip

    stages = {
        "eval_mesh (total)": lambda: M.eval_mesh(sphere, pointcloud, normals, points, occupancies),
        "  sample 100k on prediction": lambda: G.sample_surface(sphere, 100_000, seed=0),
        "  nearest neighbours pred -> GT": lambda: G.nearest_neighbours(samples, pointcloud),
        "  nearest neighbours GT -> pred": lambda: G.nearest_neighbours(pointcloud, samples),
        "  inside test (grid + winding number)": lambda: G.inside(vertices, faces, points),
        "inside test, point by point (reference)": lambda: G.inside(vertices, faces, points, fast=False),
        "surface metrics only (eval_pointcloud)": lambda: M.eval_pointcloud(
            samples, sample_normals, pointcloud, normals
        ),
    }
    print("| stage | median s | min s |")
    print("|---|---:|---:|")
    for name, fn in stages.items():
        fn()  # warm-up
        median, best = timed(fn, args.reps)
        print(f"| {name} | {median:.4f} | {best:.4f} |")
    out = M.eval_mesh(sphere, pointcloud, normals, points, occupancies)
    print("result:", {k: round(v, 5) if isinstance(v, float) else v for k, v in out.items()})


if __name__ == "__main__":
    main()
