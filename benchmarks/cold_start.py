"""Cold start: wall time of one-image `aonet reconstruct photo.png --run RUN -o OUT`, process start to mesh written.

Fresh processes only (nothing warm): the full-size `onet` model with random weights and the output bias shifted so
that MISE refines a real surface (as benchmarks/reconstruct_speed.py), a 137 px synthetic chair render, the default
extraction. Beside it the floor `python -c "import torch"`. Each --code folder (a checkout of aonet, put first on
PYTHONPATH) and the floor run --reps times, alternated, so that two commits compare on the same machine state;
the run folder is written by the first --code (give the older checkout first: newer code reads older configs).

    .venv/bin/python benchmarks/cold_start.py                          # this checkout, 5 runs
    .venv/bin/python benchmarks/cold_start.py --code OLD_CHECKOUT --code .   # before / after
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_fixture(work: Path) -> tuple[Path, Path]:
    """(run folder, photo) in `work` (built once, in this process)."""
    import aonet
    from aonet.config import get_config

    sys.path.insert(0, str(Path(__file__).parent))
    from reconstruct_speed import surface_model, synthetic_photo

    aonet.save_model(surface_model("onet"), work / "run", config=get_config("onet"))
    return work / "run", synthetic_photo(work / "chair.png")


def timed(cmd: list[str], env: dict[str, str], cwd: str | None = None, timeout: float = 300) -> float:
    """Wall seconds of `cmd` run to completion (exits with its stderr if it fails)."""
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--code", action="append", help="aonet checkout to time (repeatable; default: this one)")
    p.add_argument("--reps", type=int, default=5, help="fresh processes per code (default 5)")
    args = p.parse_args()
    codes = [str(Path(c).resolve()) for c in (args.code or [Path(__file__).parent.parent])]
    work = Path(tempfile.mkdtemp(prefix="aonet-cold-"))
    sys.path.insert(0, codes[0])  # the fixture by the first (oldest) checkout: later code reads its config
    run, photo = make_fixture(work)
    base = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    jobs = {"python -c 'import torch'": ([sys.executable, "-c", "import torch"], base, None)}
    for i, code in enumerate(codes):
        cmd = [
            sys.executable,
            "-m",
            "aonet",
            "reconstruct",
            str(photo),
            "--run",
            str(run),
            "-o",
            str(work / f"o{i}"),
        ]
        # run in the checkout: `python -m` puts the working folder first on sys.path, ahead of PYTHONPATH
        jobs[f"aonet reconstruct ({code})"] = (cmd, {**base, "PYTHONPATH": code}, code)
    times: dict[str, list[float]] = {name: [] for name in jobs}
    for _ in range(args.reps):
        for name, (cmd, env, cwd) in jobs.items():
            times[name].append(timed(cmd, env, cwd))
    print("| | runs (s) | median |\n|---|---|---:|")
    for name, ts in times.items():
        print(f"| {name} | {', '.join(f'{t:.2f}' for t in ts)} | {statistics.median(ts):.2f} |")


if __name__ == "__main__":
    main()
