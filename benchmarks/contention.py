"""Speed on a shared CPU: each aonet path alone, beside one and beside two single-thread busy loops, for today's
behaviour (AONET_THREADS=off: torch's defaults, libgomp's default spin) and aonet's thread policy
(`aonet.threads`: GOMP_SPINCOUNT pinned + thread count adapted at operation boundaries), and for reference one
fixed thread (AONET_THREADS=1, as `--threads 1`).

The wait policy must be in the environment before torch loads, so each policy runs in its own fresh worker process
(this script with --worker), set up once (models, fixtures) and then asked over stdin to time every row; both
workers run at each load level, alternating which goes first. Busy loops (`while True: pass`, each ending itself
after --loop-limit seconds) are started and killed by this script (in `finally`). Rows:
  photo -> mesh     warm `Reconstructor.run` of a 137 px render, full-size `onet` model (random weights, output bias
                    shifted so that MISE refines a real surface, as benchmarks/reconstruct_speed.py)
  decoder 100k      the folded decoder on 100k points in 4,096-point chunks (MISE's CPU chunk), fp32
  train step onet   forward + backward + Adam, `onet` model, batch 8 x 2048 points, 224 px, fp32
  train step tiny   the same for the `tiny` preset at its own batch (8 x 512 points, 64 px)
  eval_mesh         `aonet.metrics.eval_mesh` of a ~10k-face sphere against 100k + 100k points
  build shape       one synthetic chair through `write_shape` (labels, samples, 24 renders)
Every row: one untimed call, then the median of --reps timed calls (the policy adapts at each call's start).

    .venv/bin/python benchmarks/contention.py            # ~10 min on 2 cores (reps 3)
    .venv/bin/python benchmarks/contention.py --quick    # ~4 min (reps 1, lighter rows)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROWS = ("photo -> mesh", "decoder 100k", "train step onet", "train step tiny", "eval_mesh", "build shape")
POLICIES = {"today": {"AONET_THREADS": "off"}, "policy": {}, "1 thread": {"AONET_THREADS": "1"}}
"""Worker environments: torch's defaults; aonet's policy; and the reference `--threads 1` (the pinned spin and one
thread throughout), the best a thread count can do beside busy loops: what it loses there is the machine's (the
other core's load slows one thread too, BENCHMARKS.md "Contention")."""
CLEAN = (
    "OMP_NUM_THREADS",
    "OMP_WAIT_POLICY",
    "GOMP_SPINCOUNT",
    "KMP_BLOCKTIME",
    "AONET_THREADS",
    "MKL_NUM_THREADS",
)


# ------------------------------------------------------------------------------------------------ worker side


def _setup(quick: bool):
    """Fixtures and one closure per row (runs in the worker, after torch is imported)."""
    import numpy as np
    import torch

    import aonet
    from aonet import geometry as G
    from aonet import metrics as M
    from aonet import threads
    from aonet.config import get_config
    from aonet.data.build import BuildSettings, _shape_rngs, write_shape
    from aonet.data.synthetic import generate_shape
    from aonet.extract import ModelField
    from aonet.geometry import probability_to_logit
    from aonet.mise import extract_mesh
    from aonet.reconstruct import Reconstructor

    work = Path(tempfile.mkdtemp(prefix="aonet-contention-"))
    sys.path.insert(0, str(Path(__file__).parent))
    from reconstruct_speed import surface_model, synthetic_photo

    model = surface_model("onet")  # ~30% of the box inside: a real surface for MISE
    aonet.save_model(model, work / "run", config=get_config("onet"))
    rec = Reconstructor.from_run(work / "run")

    photo = synthetic_photo(work / "chair.png")

    with torch.inference_mode():
        code = model.encode(torch.rand(1, 3, 224, 224))[0]
    field = ModelField(model, code)
    points = torch.rand(100_000, 3) * 1.1 - 0.55

    def decoder():
        threads.adapt()
        with torch.inference_mode():
            field.evaluate(points, chunk=4096)

    def train_step(preset: str, batch: int, n_points: int):
        cfg = get_config(preset)
        net = aonet.build_model(cfg.model).train()
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)
        size = cfg.data.img_size
        images, pts = torch.rand(batch, 3, size, size), torch.rand(batch, n_points, 3) - 0.5
        occ = (pts.norm(dim=-1) < 0.35).float()

        def step():
            threads.adapt()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                net(pts, images), occ, reduction="none"
            )
            opt.zero_grad(set_to_none=True)
            loss.sum(-1).mean().backward()
            opt.step()

        return step

    level = probability_to_logit(0.2)
    sphere, _ = extract_mesh(lambda p: 50.0 * (0.4 - p.norm(dim=1)) + level, simplify=10_000)
    gt = sphere.copy()
    gt.vertices = gt.vertices * 1.05
    cloud, normals = G.sample_surface(gt, 100_000, seed=1)
    occ_points = np.random.default_rng(0).uniform(-0.55, 0.55, (100_000, 3)).astype(np.float32)
    occupancies = np.linalg.norm(occ_points, axis=1) < 0.42

    settings = BuildSettings(n_views=8 if quick else 24)
    counter = iter(range(10**6))

    def build_shape():
        i = next(counter)
        out = work / f"shape{i}"
        out.mkdir()
        write_shape(generate_shape("chair", 0), out, settings, _shape_rngs(settings, "chair", "0"))

    return {
        "photo -> mesh": lambda: rec.run(photo),
        "decoder 100k": decoder,
        "train step onet": train_step("onet", 4 if quick else 8, 2048),
        "train step tiny": train_step("tiny", 8, 512),
        "eval_mesh": lambda: M.eval_mesh(sphere, cloud, normals, occ_points, occupancies),
        "build shape": build_shape,
    }


def worker(quick: bool, reps: int) -> None:
    """Set up, say "ready", then for every "run" line on stdin print one JSON line {row: median seconds}."""
    import logging

    import aonet  # noqa: F401  (sets the wait policy when torch is not loaded yet; AONET_THREADS=off: nothing)
    from aonet import threads

    logging.getLogger("aonet").setLevel(logging.WARNING)
    rows = _setup(quick)
    print(json.dumps({"ready": True, "spin": threads.policy().spin}), flush=True)
    for line in sys.stdin:
        if line.strip() != "run":
            break
        out = {}
        for name, fn in rows.items():
            fn()
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
            out[name] = statistics.median(times)
        import torch

        out["threads"] = torch.get_num_threads()
        print(json.dumps(out), flush=True)


# ------------------------------------------------------------------------------------------------ driver side


def busy_loops(n: int, limit: float) -> list[subprocess.Popen]:
    code = f"import time\nend = time.monotonic() + {limit}\nwhile time.monotonic() < end: pass"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="reps 1, smaller onet batch and 8 views (~3 min)"
    )
    parser.add_argument("--reps", type=int, default=None, help="timed calls per row (default 3; --quick: 1)")
    parser.add_argument("--loads", default="0,1,2", help="busy loops beside aonet, per level")
    parser.add_argument(
        "--loop-limit", type=float, default=300.0, help="seconds after which a busy loop ends itself"
    )
    parser.add_argument("--worker", choices=tuple(POLICIES), help=argparse.SUPPRESS)

    args = parser.parse_args()
    reps = args.reps or (1 if args.quick else 3)
    if args.worker:
        worker(args.quick, reps)
        return

    base = {k: v for k, v in os.environ.items() if k not in CLEAN}
    cmd = [sys.executable, __file__, "--reps", str(reps)] + (["--quick"] if args.quick else [])
    workers, spins, results = {}, {}, {}
    loops: list[subprocess.Popen] = []
    t_start = time.perf_counter()
    try:
        for name, env in POLICIES.items():
            workers[name] = subprocess.Popen(
                cmd + ["--worker", name],
                env={**base, **env},
                text=True,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
            )
        for name, w in workers.items():
            spins[name] = json.loads(w.stdout.readline())["spin"]
        for k, load in enumerate(int(x) for x in args.loads.split(",")):
            loops = busy_loops(load, args.loop_limit)
            time.sleep(0.5)
            order = list(workers) if k % 2 == 0 else list(workers)[::-1]
            for name in order:
                workers[name].stdin.write("run\n")
                workers[name].stdin.flush()
                results[(name, load)] = json.loads(workers[name].stdout.readline())
                print(f"  load {load}, {name}: done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr)
            stop(loops)
            loops = []
    finally:
        stop(loops)
        for w in workers.values():
            if w.poll() is None:
                w.stdin.close()
                w.kill()
            w.wait()

    loads = sorted({load for _, load in results})
    print(
        f"cores {os.cpu_count()}, reps {reps}{' (quick)' if args.quick else ''}; today = {spins['today']}; "
        f"policy = {spins['policy']}; seconds (x = / that policy's idle time)"
    )
    head = "| row | " + " | ".join(
        f"{p} {'alone' if n == 0 else f'beside {n}'}" for n in loads for p in POLICIES
    )
    print(head + " |")
    print("|---|" + "---:|" * (len(loads) * len(POLICIES)))
    for row in ROWS:
        cells = []
        for n in loads:
            for p in POLICIES:
                t = results[(p, n)][row]
                idle = results[(p, loads[0])][row]
                cells.append(f"{t:.3f}" if n == loads[0] else f"{t:.3f} ({t / idle:.1f}x)")
        print(f"| {row} | " + " | ".join(cells) + " |")
    print(
        "| threads after the run | "
        + " | ".join(str(results[(p, n)]["threads"]) for n in loads for p in POLICIES)
        + " |"
    )
    if loads[0] == 0:
        worst = max(results[("policy", 0)][r] / results[("today", 0)][r] for r in ROWS)
        print(f"idle: policy / today, worst row {worst:.2f}x")
    print(f"total {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
