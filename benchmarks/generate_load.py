"""`aonet generate` on a busy machine: fresh `python -m aonet generate` processes alone, beside one and beside two
single-thread busy loops, for each --code checkout (alternated within each load level).

The fixture (built once): the full-size `onet` model with random weights and the output bias shifted so that MISE
refines a real surface (as benchmarks/reconstruct_speed.py), and a synthetic chair set of 137 px views whose test
split gives --meshes shapes. Generation uses the defaults (fp32, ONet's MISE). Reported per run: the wall time of
the process and generation.json's mean seconds per mesh (encode + extract; process start and torch's import left
out), the median over --reps processes. The busy loops are `contention.busy_loops` (started and killed here).

    .venv/bin/python benchmarks/generate_load.py                                # this checkout, ~6 min
    .venv/bin/python benchmarks/generate_load.py --code OLD_CHECKOUT --code .   # before / after, ~12 min
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from cold_start import timed  # noqa: E402
from contention import CLEAN, busy_loops, stop  # noqa: E402


def make_fixture(work: Path, meshes: int) -> tuple[Path, Path]:
    """(run folder, dataset root) in `work`: a test split of at least `meshes` chairs."""
    from reconstruct_speed import surface_model

    import aonet
    from aonet.config import get_config
    from aonet.data import BuildSettings, build_synthetic

    aonet.save_model(surface_model("onet"), work / "run", config=get_config("onet"))
    settings = BuildSettings(n_points=2000, n_surface=2000, n_views=1)
    build_synthetic(work / "data", ["chair"], 5 * meshes, settings, progress=False)
    return work / "run", work / "data"


def generate_once(
    code: str, run: Path, data: Path, out: Path, meshes: int, env: dict[str, str]
) -> tuple[float, float]:
    """(process wall seconds, mean seconds per mesh) of one fresh `aonet generate`."""
    cmd = [sys.executable, "-m", "aonet", "generate", "--run", str(run), "--data", str(data), "--out", str(out),
           "--limit", str(meshes), "--overwrite", "--no-inputs", "--no-progress"]  # fmt: skip
    # in the checkout: `python -m` puts the working folder first on sys.path
    wall = timed(cmd, {**env, "PYTHONPATH": code}, cwd=code, timeout=600)
    summary = json.loads((out / "generation.json").read_text())
    if summary["generated"] != meshes:
        sys.exit(f"{out}: generated {summary['generated']} meshes, expected {meshes}")
    return wall, summary["mean_seconds_per_mesh"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--code", action="append", help="aonet checkout to time (repeatable; default: this one)")
    p.add_argument("--reps", type=int, default=2, help="fresh processes per code and load (default 2)")
    p.add_argument("--meshes", type=int, default=4, help="meshes per process (default 4)")
    p.add_argument("--loads", default="0,1,2", help="busy loops beside aonet, per level")
    args = p.parse_args()
    codes = [str(Path(c).resolve()) for c in (args.code or [Path(__file__).parent.parent])]
    work = Path(tempfile.mkdtemp(prefix="aonet-generate-load-"))
    run, data = make_fixture(work, args.meshes)
    env = {k: v for k, v in os.environ.items() if k not in CLEAN and k != "PYTHONPATH"}
    results: dict[tuple[str, int], list[tuple[float, float]]] = {}
    loads = [int(x) for x in args.loads.split(",")]
    t_start = time.perf_counter()
    for k, load in enumerate(loads):
        loops = busy_loops(load, 900.0)
        try:
            time.sleep(0.5)
            for rep in range(args.reps):
                for code in codes if (k + rep) % 2 == 0 else codes[::-1]:
                    timing = generate_once(code, run, data, work / "gen", args.meshes, env)
                    results.setdefault((code, load), []).append(timing)
                    print(f"  load {load}, {code}: {timing[0]:.1f} s ({time.perf_counter() - t_start:.0f} s)",
                          file=sys.stderr)  # fmt: skip
        finally:
            stop(loops)

    print(f"cores {os.cpu_count()}, {args.meshes} meshes per process, median of {args.reps} processes; "
          f"seconds (x = / that code's idle time)")  # fmt: skip
    print(
        "| code | "
        + " | ".join(f"{'alone' if n == 0 else f'beside {n}'} wall / per mesh" for n in loads)
        + " |"
    )
    print("|---|" + "---:|" * len(loads))
    for code in codes:
        cells = []
        for n in loads:
            wall, per_mesh = (statistics.median(x) for x in zip(*results[(code, n)], strict=True))
            idle_wall, idle_mesh = (
                statistics.median(x) for x in zip(*results[(code, loads[0])], strict=True)
            )
            ratio = "" if n == loads[0] else f" ({wall / idle_wall:.1f}x / {per_mesh / idle_mesh:.1f}x)"
            cells.append(f"{wall:.1f} / {per_mesh:.2f}{ratio}")
        print(f"| {code} | " + " | ".join(cells) + " |")
    print(f"total {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
