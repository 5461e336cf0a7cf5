"""Training step time of the `onet` preset (batch 32, 2048 points, 224 px) on CPU, and data throughput.

Measures, for one optimizer step (forward, BCE loss, backward, Adam):
  onet-style-fp32   an ONet-style reference written here: ResNet-18 + Conv1d CBN decoder on (B, C, T)
  aonet-fp32        aonet's model (Linear decoder on (B, T, C), CBN + ReLU as one autograd node), float32
  aonet-bf16        bf16 autocast
  aonet-bf16-cl     bf16 autocast + channels-last encoder (what `aonet train --channels-last --set
                    train.amp=bf16` runs)
  aonet-bf16-cl-compile   the same under torch.compile (opt-in: --compile; compiling takes minutes on 2 cores)
first with glibc's default allocator, then with `aonet.device.keep_freed_memory()` (which `aonet.train`
calls on the CPU): "+keep-freed" rows, the ONet-style reference included so that its ratio can be read both
ways. The ratio the training issue asks for is aonet as `aonet train` runs it ("aonet-bf16-cl +keep-freed")
against the ONet-style fp32 step as ONet runs it ("onet-style-fp32", default allocator);
then the data pipeline (ShapeNetDataset at 224 px / 2048 points through a DataLoader with --workers) in
samples/s against the fastest model path's samples/s, and optionally (--curve N) the loss curves of the
bf16 + channels-last path and fp32 over N steps of the tiny preset on a tiny synthetic set.

Usage:
    python benchmarks/train_speed.py [--reps 3] [--threads 2] [--workers 2] [--compile] [--curve 300]
The machine may be shared: each case reports the minimum (used for ratios) and the median of few repetitions;
report the load average with them.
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

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


# ------------------------------------------------------------------------------------------ ONet-style reference


class _CBatchNorm1d(nn.Module):
    """ONet-style conditional BN on (B, C, T): BN over (B, T), gamma/beta from c by Conv1d(k=1)."""

    def __init__(self, c_dim: int, f_dim: int):
        super().__init__()
        self.gamma = nn.Conv1d(c_dim, f_dim, 1)
        self.beta = nn.Conv1d(c_dim, f_dim, 1)
        self.bn = nn.BatchNorm1d(f_dim, affine=False)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        c = c[:, :, None]  # (B, c_dim, 1)
        return self.gamma(c) * self.bn(x) + self.beta(c)


class _CResBlockConv1d(nn.Module):
    def __init__(self, c_dim: int, size: int):
        super().__init__()
        self.bn_0, self.bn_1 = _CBatchNorm1d(c_dim, size), _CBatchNorm1d(c_dim, size)
        self.fc_0, self.fc_1 = nn.Conv1d(size, size, 1), nn.Conv1d(size, size, 1)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        h = self.fc_0(F.relu(self.bn_0(x, c)))
        return x + self.fc_1(F.relu(self.bn_1(h, c)))


class OnetStyleNetwork(nn.Module):
    """ResNet-18 (torchvision) + ONet's `DecoderCBatchNorm` layout: points (B, T, 3) -> (B, 3, T) -> logits."""

    def __init__(self, c_dim: int = 256, hidden: int = 256, n_blocks: int = 5):
        super().__init__()
        from torchvision.models import resnet18

        self.encoder = resnet18(weights=None)
        self.encoder.fc = nn.Linear(512, c_dim)
        self.fc_p = nn.Conv1d(3, hidden, 1)
        self.blocks = nn.ModuleList(_CResBlockConv1d(c_dim, hidden) for _ in range(n_blocks))
        self.bn = _CBatchNorm1d(c_dim, hidden)
        self.fc_out = nn.Conv1d(hidden, 1, 1)

    def forward(self, points: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        c = self.encoder(images)
        net = self.fc_p(points.transpose(1, 2))  # (B, hidden, T)
        for block in self.blocks:
            net = block(net, c)
        return self.fc_out(F.relu(self.bn(net, c))).squeeze(1)


# ------------------------------------------------------------------------------------------ timing


def time_steps(
    model: nn.Module,
    *,
    batch: int,
    points: int,
    img: int,
    amp: str,
    channels_last: bool,
    reps: int,
    warmup: int = 1,
) -> list[float]:
    """Seconds per optimizer step (forward + loss + backward + Adam) for `reps` steps after `warmup`."""
    from aonet.training import occupancy_loss

    torch.manual_seed(0)
    images = torch.rand(batch, 3, img, img)
    pts = torch.rand(batch, points, 3) * 1.1 - 0.55
    occ = (pts.norm(dim=-1) < 0.3).float()
    if channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    ctx = (
        torch.autocast("cpu", dtype=torch.bfloat16) if amp == "bf16" else torch.autocast("cpu", enabled=False)
    )
    times = []
    for i in range(warmup + reps):
        t = time.perf_counter()
        with ctx:
            logits = model(pts, images)
        loss = occupancy_loss(logits, occ)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    return times


def bench_models(args) -> dict[str, float]:
    from aonet.device import keep_freed_memory
    from aonet.models import build_model

    shape = dict(batch=args.batch, points=args.points, img=args.img, reps=args.reps)
    results = {}
    # (name, model, amp, channels-last, compile, allocator). glibc's default allocator first; then
    # `keep_freed_memory()`, as `aonet.train` calls it, for the rest of the process (it cannot be undone).
    cases = [
        ("onet-style-fp32", "ref", "none", False, False, "default"),
        ("aonet-fp32", "aonet", "none", False, False, "default"),
        ("aonet-bf16-cl", "aonet", "bf16", True, False, "default"),
        ("onet-style-fp32 +keep-freed", "ref", "none", False, False, "keep-freed"),
        ("aonet-fp32 +keep-freed", "aonet", "none", False, False, "keep-freed"),
        ("aonet-bf16 +keep-freed", "aonet", "bf16", False, False, "keep-freed"),
        ("aonet-bf16-cl +keep-freed", "aonet", "bf16", True, False, "keep-freed"),
    ]
    if args.compile:
        cases.append(("aonet-bf16-cl-compile +keep-freed", "aonet", "bf16", True, True, "keep-freed"))
    for name, kind, amp, cl, comp, allocator in cases:
        if args.only and name not in args.only.split(","):
            continue
        if allocator == "keep-freed" and not keep_freed_memory():
            print("keep_freed_memory() is not available here (not glibc?): skipping the +keep-freed cases")
            break
        torch.manual_seed(0)
        model = OnetStyleNetwork() if kind == "ref" else build_model("onet")
        model.train()
        if cl:
            (model if kind == "ref" else model.encoder).to(memory_format=torch.channels_last)
        fwd = torch.compile(model) if comp else model
        t0 = time.perf_counter()
        times = time_steps(fwd, amp=amp, channels_last=cl, warmup=2 if comp else 1, **shape)
        results[name] = min(times)
        print(
            f"{name:34s} {results[name]:7.2f} s/step min, {statistics.median(times):7.2f} median  (runs: "
            f"{', '.join(f'{t:.2f}' for t in times)}; total incl. warm-up {time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    return results


def bench_data(args) -> float:
    """Samples/s of ShapeNetDataset (224 px, 2048 points, random view) through a DataLoader."""
    from torch.utils.data import DataLoader

    from aonet.data import BuildSettings, ShapeNetDataset, build_synthetic
    from aonet.training.sampling import StepBatchSampler, TrainItems

    root = Path(args.data_root) if args.data_root else Path(tempfile.gettempdir()) / "aonet_bench_data"
    if not (root / "metadata.yaml").is_file():
        print(
            f"building a synthetic set at {root} (137 px, 24 views, 100k points: ONet's sizes) ...",
            flush=True,
        )
        build_synthetic(
            root,
            ["chair", "table", "car", "airplane"],
            8,
            settings=BuildSettings(n_views=24, img_size=137, n_points=100_000, n_surface=10_000),
            workers=1,
            progress=False,
        )
    ds = ShapeNetDataset(root, "train", img_size=args.img, n_points=args.points, random_view=True)
    n_batches = max(2, args.data_batches)
    sampler = StepBatchSampler(len(ds), args.batch, 0, 0, n_batches + 1)
    kw = dict(num_workers=args.workers, batch_sampler=sampler)
    if args.workers:
        kw["prefetch_factor"] = 2
    loader = iter(DataLoader(TrainItems(ds), **kw))
    next(loader)  # worker start-up is not throughput
    t = time.perf_counter()
    for _ in range(n_batches):
        next(loader)
    rate = n_batches * args.batch / (time.perf_counter() - t)
    print(
        f"data pipeline: {rate:.1f} samples/s with {args.workers} worker(s) ({len(ds)} train shapes at {root})"
    )
    return rate


def loss_curves(steps: int) -> dict[str, list[float]]:
    """fp32 vs bf16 + channels-last loss curves of the tiny preset on a tiny synthetic set (same seed)."""
    from aonet.config import get_config
    from aonet.data import BuildSettings, build_synthetic
    from aonet.training import read_log, train

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        build_synthetic(
            root,
            ["chair", "table"],
            6,
            settings=BuildSettings(n_views=4, img_size=64, n_points=5000, n_surface=1000),
            progress=False,
        )
        curves = {}
        for name, amp, cl in (("fp32", "none", False), ("bf16-cl", "bf16", True)):
            cfg = get_config("tiny")
            cfg.data.root = str(root)
            cfg.train.amp, cfg.train.max_steps, cfg.train.log_every = amp, steps, 10
            cfg.train.validate_every, cfg.train.tensorboard, cfg.train.channels_last = steps, False, cl
            run = train(cfg, Path(tmp) / name, progress=False)
            curves[name] = [e["loss"] for e in read_log(run, "train")]
    return curves


def compare_curves(curves: dict[str, list[float]], tolerance: float = 0.1) -> tuple[float, bool]:
    """Max relative difference between the curves' 50-step moving means, and whether it is under tolerance."""
    a, b = curves["fp32"], curves["bf16-cl"]
    k = 5  # 5 log points = 50 steps
    worst = 0.0
    for i in range(k, len(a) + 1):
        ma, mb = sum(a[i - k : i]) / k, sum(b[i - k : i]) / k
        worst = max(worst, abs(ma - mb) / ma)
    return worst, worst < tolerance


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--img", type=int, default=224)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers for the data measurement")
    p.add_argument("--data-batches", type=int, default=4)
    p.add_argument("--data-root", help="dataset to read (default: build a small synthetic one in /tmp)")
    p.add_argument("--compile", action="store_true", help="also time the torch.compile'd bf16 path")
    p.add_argument("--only", help="comma-separated subset of the model cases")
    p.add_argument("--skip-data", action="store_true")
    p.add_argument("--curve", type=int, default=0, help="also compare loss curves over this many tiny steps")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    load = os.getloadavg()
    print(
        f"torch {torch.__version__}, {args.threads} threads, load average {load[0]:.1f} {load[1]:.1f} "
        f"{load[2]:.1f} (the machine may be shared)",
        flush=True,
    )
    out: dict = {"load_average": load, "threads": args.threads, "torch": torch.__version__}
    out["step_s"] = bench_models(args)
    steps = out["step_s"]
    if "onet-style-fp32" in steps:
        for name, t in steps.items():
            print(f"  {name:34s} speed-up vs onet-style-fp32: {steps['onet-style-fp32'] / t:5.2f}x")
    if not args.skip_data:
        out["data_samples_per_s"] = bench_data(args)
        fastest = min(steps.values())
        model_rate = args.batch / fastest
        out["model_samples_per_s"] = model_rate
        print(
            f"  data / model rate: {out['data_samples_per_s'] / model_rate:.1f}x "
            f"(model {model_rate:.1f} samples/s on its fastest path; target >= 2x)"
        )
    if args.curve:
        curves = loss_curves(args.curve)
        worst, ok = compare_curves(curves)
        out["curves"], out["curve_max_rel_diff"] = curves, worst
        print(
            f"loss curves over {args.curve} tiny steps: fp32 {curves['fp32'][0]:.1f} -> {curves['fp32'][-1]:.1f}, "
            f"bf16-cl {curves['bf16-cl'][0]:.1f} -> {curves['bf16-cl'][-1]:.1f}; max relative difference of "
            f"50-step means {worst:.3f} ({'OK' if ok else 'ABOVE'} 0.1)"
        )
    load = os.getloadavg()
    print(f"load average at the end: {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
