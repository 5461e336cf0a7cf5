"""Encoder speed and attention memory (issue: foundation).

Times forward + backward of the no-attention and attn12 ResNet-18 encoders at 224 px, batch 32, in fp32 and
with bf16 autocast (channels_last), and measures the peak memory of the self-attention block after layer1
(64 channels, 56x56 = 3136 positions) at batch 64, fused vs a literal (B, N, N) implementation.

    .venv/bin/python benchmarks/encoder_speed.py [--batch 32] [--reps 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import torch


def time_encoder(attention: tuple[int, ...], batch: int, reps: int, bf16: bool) -> float:
    from aonet.models import ResNetEncoder

    torch.manual_seed(0)
    enc = ResNetEncoder(attention_layers=attention).train()
    for block in enc.attention.values():
        block.gamma.data.fill_(0.1)  # gamma = 0 would still compute attention; make it count anyway
    images = torch.rand(batch, 3, 224, 224)
    if bf16:
        enc = enc.to(memory_format=torch.channels_last)
        images = images.contiguous(memory_format=torch.channels_last)
    times = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = enc(images)
        out.float().square().mean().backward()
        enc.zero_grad(set_to_none=True)
        if i:  # first iteration is warm-up
            times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def _status_kib(field: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak_rss() -> int:
    """Reset the kernel's peak-RSS mark (Linux) and return the current RSS in KiB."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    return _status_kib("VmRSS")


def _attention_peak(mode: str, batch: int) -> None:
    """Child process: print peak RSS (MiB) of forward + backward through one layer1 attention block."""
    from aonet.models import SelfAttention2d

    torch.manual_seed(0)
    block = SelfAttention2d(64)
    block.gamma.data.fill_(0.1)
    z = torch.randn(batch, 64, 56, 56, requires_grad=True)
    base = _reset_peak_rss()
    if mode == "fused":
        y = block(z)
    elif mode == "naive":
        b, c, h, w = z.shape
        q = block.query(z).flatten(2).transpose(1, 2)
        k = block.key(z).flatten(2)
        att = torch.softmax(q @ k, dim=-1)  # (B, N, N)
        v = block.value(z).flatten(2)
        y = block.gamma * (v @ att.transpose(1, 2)).view(b, c, h, w) + z
    else:
        y = z * 1.0
    y.square().mean().backward()
    print(json.dumps({"mode": mode, "peak_mib": (_status_kib("VmHWM") - base) / 1024}))


def attention_memory(batch: int) -> dict[str, float]:
    out = {}
    for mode in ("none", "fused", "naive"):
        res = subprocess.run(
            [sys.executable, __file__, "--child", mode, "--batch", str(batch)],
            capture_output=True,
            text=True,
            check=True,
        )
        out[mode] = json.loads(res.stdout.strip().splitlines()[-1])["peak_mib"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--memory-batch", type=int, default=64)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        _attention_peak(args.child, args.batch)
        return
    print(
        f"torch {torch.__version__}, {args.threads} threads, CPU capability {torch.backends.cpu.get_cpu_capability()}"
    )
    print(f"encoder forward+backward, 224 px, batch {args.batch}, median of {args.reps}")
    print("| encoder | fp32 s/step | bf16 autocast + channels_last s/step |")
    print("|---|---|---|")
    for name, attn in (("no attention", ()), ("attn12", (1, 2))):
        fp32 = time_encoder(attn, args.batch, args.reps, bf16=False)
        bf16 = time_encoder(attn, args.batch, args.reps, bf16=True)
        print(f"| {name} | {fp32:.2f} | {bf16:.2f} |")
    mem = attention_memory(args.memory_batch)
    print(
        f"\npeak memory above the input, forward+backward of the layer1 attention block, batch {args.memory_batch}:"
    )
    print(
        f"  no attention (z*1): {mem['none']:.0f} MiB; fused SDPA: {mem['fused']:.0f} MiB; "
        f"literal (B,N,N) softmax: {mem['naive']:.0f} MiB"
    )


if __name__ == "__main__":
    main()
