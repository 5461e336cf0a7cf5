"""Peak training memory and step time of `paper+xattn` against `paper`, at ONet's batch on the CPU.

One fresh process per variant (so that no allocation of one is counted in the other) runs --steps optimizer steps
(forward, BCE, backward, Adam) at batch 64 x 2,048 points x 224 px, float32, as `aonet train` runs them on the CPU
(the fused CBN + ReLU node on, glibc keeping freed memory). It reports its peak resident memory (VmHWM, the
high-water mark of the whole process: weights, Adam state, activations, allocator slack), the resident memory
before the first step, and the time of each step. The parent prints one table, with what a materialised
attention would need beside it:

  naive xattn    the (B, heads, T, N) fp32 attention weights of this decoder's cross-attention, N = 245 tokens
                 (14x14 layer-3 + 7x7 layer-4 at 224 px), kept for backward by a non-fused softmax attention
                 (twice: the weights and the softmax output its backward reads), per attention layer;
  paper 323 GB   Salvi et al. (IJCNN 2020, Conclusions) give "323 GB" for self-attention in the decoder without
                 its computation; the (B, T, T) fp32 matrix of self-attention over each sample's T = 2,048 points
                 is 64 * 2048^2 * 4 B = 1 GiB, so their figure implies a larger point set (e.g. all 100,000
                 points of a shape: 100,000^2 * 4 B = 40 GB per shape, 8 shapes = 320 GB). It is quoted as
                 stated.

Usage:
    python benchmarks/xattn_memory.py [--steps 3] [--threads 2] [--batch 64] [--points 2048] [--size 224]
Run it alone where possible (each step of `paper` at batch 64 takes tens of seconds on 2 cores); step times on a
shared machine are indicative only, peak memory is not affected by other processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = ("paper", "paper+xattn")


def _status_bytes(key: str) -> int:
    """A `VmXXX:` line of /proc/self/status in bytes."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key + ":"))


def child(args: argparse.Namespace) -> dict:
    """Build the variant, run the steps, return its measurements (in this fresh process)."""
    import torch
    import torch.nn.functional as F

    from aonet.device import keep_freed_memory
    from aonet.models import build_model
    from aonet.models.fused import set_fused

    torch.set_num_threads(args.threads)
    if not args.no_keep_freed:
        keep_freed_memory()
    torch.manual_seed(0)
    model = build_model(args.child).train()
    set_fused(model, True)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    images = torch.rand(args.batch, 3, args.size, args.size)
    points = torch.rand(args.batch, args.points, 3) * 1.1 - 0.55
    target = (points.norm(dim=-1) < 0.35).float()
    rss_before = _status_bytes("VmRSS")
    times, losses = [], []
    for _ in range(args.steps):
        start = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = (
            F.binary_cross_entropy_with_logits(model(points, images), target, reduction="none").sum(-1).mean()
        )
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - start)
        losses.append(float(loss))
    return {
        "variant": args.child,
        "params": sum(p.numel() for p in model.parameters()),
        "rss_before_gb": rss_before / 1e9,
        "peak_gb": _status_bytes("VmHWM") / 1e9,
        "step_s": times,
        "loss": losses,
        "threads": torch.get_num_threads(),
        "keep_freed": not args.no_keep_freed,
    }


def naive_sizes(batch: int, points: int, size: int, heads: int = 4) -> dict:
    """Bytes a materialised attention would need (module docstring)."""
    tokens = (size // 16) ** 2 + (size // 32) ** 2  # layer-3 and layer-4 maps of ResNet-18 (strides 16, 32)
    return {
        "tokens": tokens,
        "naive_xattn_gb": 2 * batch * heads * points * tokens * 4 / 1e9,
        "self_attention_per_layer_gb": batch * points * points * 4 / 1e9,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument(
        "--no-keep-freed", action="store_true", help="glibc's default allocator (not aonet train's)"
    )
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    rows = []
    for variant in args.variants.split(","):
        argv = [sys.executable, __file__, "--child", variant, "--steps", str(args.steps)]
        argv += ["--threads", str(args.threads), "--batch", str(args.batch), "--points", str(args.points)]
        argv += ["--size", str(args.size)] + (["--no-keep-freed"] if args.no_keep_freed else [])
        start = time.perf_counter()
        out = subprocess.run(argv, capture_output=True, text=True, check=False, env=dict(os.environ))
        if out.returncode != 0:
            sys.exit(f"{variant}: child failed\n{out.stderr[-3000:]}")
        row = json.loads(out.stdout.strip().splitlines()[-1])
        row["wall_s"] = time.perf_counter() - start
        rows.append(row)
        print(json.dumps(row), flush=True)
    sizes = naive_sizes(args.batch, args.points, args.size)
    allocator = "glibc default" if args.no_keep_freed else "keep-freed (as aonet train)"
    print(f"\nbatch {args.batch} x {args.points} points x {args.size} px, fp32, {args.threads} threads, "
          f"allocator {allocator}, load average {os.getloadavg()[0]:.1f}\n")  # fmt: skip
    print("| variant | parameters | peak RSS (GB) | RSS before step 1 (GB) | step time (s), each step |")
    print("|---|---:|---:|---:|---|")
    for r in rows:
        steps = ", ".join(f"{t:.1f}" for t in r["step_s"])
        print(
            f"| {r['variant']} | {r['params']:,} | {r['peak_gb']:.2f} | {r['rss_before_gb']:.2f} | {steps} |"
        )
    print(f"\nmaterialised (B, heads, T, N) softmax attention of xattn ({sizes['tokens']} tokens, 4 heads, weights + "
          f"softmax kept): {sizes['naive_xattn_gb']:.2f} GB per layer; (B, T, T) point self-attention: "
          f"{sizes['self_attention_per_layer_gb']:.2f} GB per layer; the paper's estimate: 323 GB")  # fmt: skip


if __name__ == "__main__":
    main()
