"""Speed of the dataset builder: seconds per shape per core, and the 13 x 50 synthetic set on all cores.

    .venv/bin/python benchmarks/build_data.py                 # per-shape cost on one core (26 synthetic shapes)
    .venv/bin/python benchmarks/build_data.py --real          # + a dozen pybullet_data meshes (pip install pybullet)
    .venv/bin/python benchmarks/build_data.py --full-set      # + the 13 x 50 synthetic set with --workers 2

Full settings throughout: 100k occupancy points, 100k surface points, 24 views of 137 px (2x2 supersampled).
"One core" pins the process (and the threads embree and the winding number start) to a single CPU.
The machine's load average is printed: other processes on a shared box inflate every number.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def per_shape(out: Path, shapes_per_category: int) -> tuple[list[float], float]:
    """Wall seconds of each shape, and CPU seconds per shape (all threads of this process)."""
    from aonet.data import build_synthetic

    cpu = time.process_time()
    summary = build_synthetic(out, None, shapes_per_category, progress=False)
    cpu = time.process_time() - cpu
    assert not summary.failed, summary.report()
    return summary.shape_seconds, cpu / summary.built


def breakdown(n_per_category: int = 1) -> dict[str, float]:
    """Mean seconds per shape of each step of `write_shape`, on synthetic shapes."""
    from PIL import Image

    from aonet.data.render import Renderer, choy_cameras
    from aonet.data.synthetic import FAMILIES, generate_shape
    from aonet.geometry import inside, normalize_mesh, sample_surface

    totals = dict.fromkeys(
        ["generate", "occupancy 100k", "surface 100k", "render 24 views", "write files"], 0.0
    )
    n = 0
    tmp = Path(tempfile.mkdtemp())
    rng = np.random.default_rng(0)
    for name in FAMILIES:
        for i in range(n_per_category):
            t0 = time.perf_counter()
            mesh, _, _ = normalize_mesh(generate_shape(name, 100 + i))
            t1 = time.perf_counter()
            points = rng.uniform(-0.55, 0.55, (100_000, 3)).astype(np.float16)
            occ = inside(mesh.vertices, mesh.faces, points.astype(np.float64), dtype="float64", fast=False)
            t2 = time.perf_counter()
            surface, normals = sample_surface(mesh, 100_000, rng)
            t3 = time.perf_counter()
            ks, rts = choy_cameras(24, float(np.linalg.norm(mesh.vertices, axis=1).max()), rng)
            renderer = Renderer(mesh)
            images = [renderer.render(k, rt, 137) for k, rt in zip(ks, rts, strict=True)]
            t4 = time.perf_counter()
            mesh.export(tmp / "model.off")
            np.savez(tmp / "points.npz", points=points, occupancies=np.packbits(occ))
            np.savez(
                tmp / "pointcloud.npz", points=surface.astype(np.float16), normals=normals.astype(np.float16)
            )
            for j, image in enumerate(images):
                Image.fromarray(image).save(tmp / f"{j:03d}.jpg", quality=95)
            t5 = time.perf_counter()
            for key, dt in zip(totals, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                totals[key] += dt
            n += 1
    shutil.rmtree(tmp)
    return {k: v / n for k, v in totals.items()}


def real_meshes(out: Path) -> tuple[list[float], float, str]:
    import pybullet_data

    from aonet.data import BuildSettings, build_dataset

    root = Path(pybullet_data.getDataPath())
    names = [
        "duck.obj", "teddy2_VHACD_CHs.obj", "objects/mug.obj", "lego/lego.obj", "bunny.obj", "soccerball.obj",
        "tray/tray_textured.obj", "torus/torus_textured.obj", "random_urdfs/000/000.obj",
        "random_urdfs/001/001.obj", "random_urdfs/002/002.obj", "samurai_monastry.obj",
    ]  # fmt: skip
    listing = out / "list.txt"
    out.mkdir(parents=True, exist_ok=True)
    listing.write_text("".join(f"{root / n}\n" for n in names))
    cpu = time.process_time()
    summary = build_dataset(
        listing, out / "data", settings=BuildSettings(up="z"), category="pybullet", progress=False
    )
    cpu = time.process_time() - cpu
    return summary.shape_seconds, cpu / max(summary.built, 1), summary.report()


def report(seconds: list[float], cpu: float) -> None:
    print(f"  wall seconds per shape: mean {statistics.mean(seconds):.3f}  median {statistics.median(seconds):.3f}  "
          f"max {max(seconds):.3f};  CPU seconds per shape {cpu:.3f}   (load average {load()})")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--shapes-per-category", type=int, default=2, help="synthetic shapes per category, one core"
    )
    parser.add_argument("--real", action="store_true", help="also time pybullet_data meshes on one core")
    parser.add_argument(
        "--full-set", action="store_true", help="also build 13 x 50 synthetic shapes with --workers"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--out", default=None, help="scratch folder (default: a temporary one, removed after)"
    )
    args = parser.parse_args()

    scratch = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="aonet-bench-"))
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  cpus {os.cpu_count()}  load average {load()}")
    all_cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(all_cpus)})
    try:
        steps = breakdown()
        print("\none core, mean seconds per synthetic shape by step:")
        for key, value in steps.items():
            print(f"  {key:<18} {value:6.3f}")
        print(f"  {'total':<18} {sum(steps.values()):6.3f}")

        seconds, cpu = per_shape(scratch / "per_shape", args.shapes_per_category)
        print(f"\none core, full build of {len(seconds)} synthetic shapes (build_synthetic, workers=1):")
        report(seconds, cpu)
        if args.real:
            seconds, cpu, summary = real_meshes(scratch / "real")
            print(f"\none core, {len(seconds)} pybullet_data meshes (--up z):")
            report(seconds, cpu)
            print("  " + summary.replace("\n", "\n  "))
    finally:
        os.sched_setaffinity(0, all_cpus)

    if args.full_set:
        from aonet.data import build_synthetic

        start = time.perf_counter()
        summary = build_synthetic(scratch / "full", None, 50, workers=args.workers, progress=False)
        wall = time.perf_counter() - start
        print(f"\n13 x 50 synthetic set, workers={args.workers}: {wall:.0f} s ({wall / 60:.1f} min) wall, "
              f"{summary.built} built, {len(summary.failed)} failed, "
              f"{statistics.mean(summary.shape_seconds):.2f} s per shape in a worker "
              f"(load average {load()})")  # fmt: skip
    if not args.out:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
