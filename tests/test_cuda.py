"""CUDA checks (marked `gpu`: collected everywhere, skipped without CUDA; `benchmarks/gpu_check.sh` runs them):
fp16 training with its gradient scaler (the scaler's state saved, restored on resume, and the run loadable on the
CPU), checked-bf16 mesh extraction on the GPU against fp32 (every inside/outside decision kept, mesh IoU >= 0.99,
and the CUDA fp32 mesh against the CPU one), and SyncBatchNorm under 2-process NCCL DDP against a single process
(needs 2 GPUs; skipped with a message on one)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from aonet.checkpoint import load_checkpoint, load_model
from aonet.config import get_config
from aonet.extract import ModelField
from aonet.geometry import inside, probability_to_logit
from aonet.metrics import iou
from aonet.mise import extract_mesh
from aonet.training import LATEST, read_log, train

REPO = Path(__file__).resolve().parents[1]
LEVEL = probability_to_logit(0.2)

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(
        not torch.cuda.is_available(), reason="needs CUDA (torch.cuda.is_available() is False)"
    ),
]


def _cuda_cfg(root: Path, **train_fields):
    """The tiny preset on `root`, on the GPU, TensorBoard off, with train fields set."""
    cfg = get_config("tiny")
    cfg.data.root = str(root)
    cfg.train.device, cfg.train.tensorboard = "cuda", False
    for key, value in train_fields.items():
        setattr(cfg.train, key, value)
    return cfg


# ------------------------------------------------------------------------------------------------ fp16 + scaler


def test_fp16_training_runs_the_grad_scaler_and_resume_restores_it(tiny_data, tmp_path):
    """train.amp=fp16 on CUDA: the GradScaler is enabled (its state is in the checkpoint), the loss stays finite
    and falls, and a run stopped at step 10 and resumed ends with the straight run's scaler state (scale and
    growth tracker: a scaler restarted from its initial scale would have to back off again) and losses."""
    cfg = _cuda_cfg(tiny_data, amp="fp16", max_steps=20, validate_every=10, checkpoint_every=10, log_every=1)
    straight = train(cfg, tmp_path / "straight", progress=False)
    split = train(cfg, tmp_path / "split", max_steps=10, progress=False)
    train(cfg, split, resume=True, progress=False)

    losses = [e["loss"] for e in read_log(straight, "train")]
    assert len(losses) == 20 and all(np.isfinite(losses))
    assert (
        sum(losses[-5:]) / 5 < losses[0]
    )  # steps were taken (a scaler skipping every step would not move it)
    state = load_checkpoint(straight / LATEST).scaler_state
    assert state is not None, "fp16 run saved no GradScaler state: the scaler is not enabled"
    assert 0 < state["scale"] <= 2.0**16 and np.isfinite(state["scale"])
    resumed = load_checkpoint(split / LATEST)
    assert resumed.train_state["step"] == 20
    assert resumed.scaler_state["scale"] == state["scale"]
    assert resumed.scaler_state["_growth_tracker"] == state["_growth_tracker"]
    split_losses = [e["loss"] for e in read_log(split, "train")]
    assert split_losses == pytest.approx(losses, rel=1e-2)  # CUDA kernels are not bit-deterministic

    # a GPU-trained run loads on the CPU and computes the same function
    from aonet.data import ShapeNetDataset

    ds = ShapeNetDataset(tiny_data, "val", img_size=64, n_points=512)
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    on_cpu, on_gpu = load_model(straight / LATEST, device="cpu"), load_model(straight / LATEST, device="cuda")
    assert next(on_cpu.parameters()).device.type == "cpu"
    tf32 = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False  # fp32 convolutions, so that only summation order differs
    try:
        with torch.no_grad():
            cpu_logits = on_cpu(batch["points"], batch["image"])
            gpu_logits = on_gpu(batch["points"].cuda(), batch["image"].cuda()).cpu()
    finally:
        torch.backends.cudnn.allow_tf32 = tf32
    assert (cpu_logits - gpu_logits).abs().max() < 1e-2 * max(1.0, float(cpu_logits.abs().max()))


# ------------------------------------------------------------------------------------------------ bf16 extraction


class _FullSizeDecoder(torch.nn.Module):
    """An OccupancyNetwork stand-in at the full model's widths (c_dim 256, hidden 256, 5 blocks): a randomised
    eval-mode CBN decoder with structure at the scale of a few MISE cells, its level set at the median logit
    (about half the box inside), so that bf16 really differs from fp32 and MISE refines a real surface."""

    def __init__(self, device: str):
        super().__init__()
        from aonet.models.decoder import OccupancyDecoder

        torch.manual_seed(0)
        self.decoder = OccupancyDecoder(c_dim=256, hidden_size=256, n_blocks=5)
        with torch.no_grad():
            for p in self.decoder.parameters():
                p.add_(torch.randn_like(p) * 0.02)
            self.decoder.fc_p.weight.mul_(5.0)
        self.decoder.eval().to(device)
        self.code = torch.randn(256, device=device)
        points = torch.rand(20000, 3, device=device) * 1.1 - 0.55
        with torch.no_grad():
            self.decoder.fc_out.bias += LEVEL - self.decode(points[None], self.code[None])[0].median()

    def decode(self, points, code):
        return self.decoder(points, code)


def _mesh_iou(a, b, n: int = 100_000) -> float:
    points = np.random.default_rng(0).uniform(-0.55, 0.55, (n, 3))
    return iou(inside(a.vertices, a.faces, points), inside(b.vertices, b.faces, points))


def check_bf16_extraction(device: str) -> None:
    """The checked-bf16 extraction on `device` keeps every fp32 inside/outside decision (same MISE points, same
    number of faces), moves vertices by under half a 128^3 cell (0.13 measured with the CPU's bf16) and gives
    mesh IoU >= 0.99 against fp32."""
    model = _FullSizeDecoder(device)
    fp32_mesh, fp32_stats = extract_mesh(ModelField(model, model.code), device=device)
    field = ModelField(model, model.code, bf16=True)
    mesh, stats = extract_mesh(field, device=device)
    unchecked, _ = extract_mesh(ModelField(model, model.code, bf16=True, check_bf16=False), device=device)
    assert field.bf16, "the re-check gave up (more than half the points needed fp32): not a bf16 extraction"
    assert 0 < field.points_rechecked < stats["points_evaluated"] // 2
    assert stats["points_evaluated"] == fp32_stats["points_evaluated"]
    assert len(mesh.faces) == len(fp32_mesh.faces) > 1000
    assert np.abs(mesh.vertices - fp32_mesh.vertices).max() < 0.5 * 1.1 / 128
    assert _mesh_iou(mesh, fp32_mesh) >= 0.99
    assert len(unchecked.faces) > 0  # the unchecked bf16 path runs on this device too


def test_checked_bf16_extraction_on_cuda_keeps_the_fp32_mesh():
    from aonet.device import fast_bf16

    if not torch.cuda.is_bf16_supported():
        pytest.skip(f"{torch.cuda.get_device_name()} has no bf16")
    assert fast_bf16("cuda")  # so ExtractOptions' default (bf16=None) takes the checked-bf16 path on this GPU
    check_bf16_extraction("cuda")


def test_cuda_fp32_extraction_matches_the_cpu():
    model = _FullSizeDecoder("cpu")
    cpu_mesh, cpu_stats = extract_mesh(ModelField(model, model.code), device="cpu")
    model.to("cuda")
    model.code = model.code.cuda()
    gpu_mesh, gpu_stats = extract_mesh(ModelField(model, model.code), device="cuda")
    assert (
        abs(gpu_stats["points_evaluated"] - cpu_stats["points_evaluated"])
        <= 0.001 * cpu_stats["points_evaluated"]
    )
    assert _mesh_iou(gpu_mesh, cpu_mesh) >= 0.999


# ------------------------------------------------------------------------------------------------ SyncBatchNorm


def _torchrun(run: Path, tiny_data: Path, steps: int, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "aonet",
         "train", "--out", str(run), "--preset", "tiny", "--data", str(tiny_data), "--device", "cuda",
         "--max-steps", str(steps), "--threads", "1", "--no-progress", *extra,
         "--set", "train.log_every=1", "train.validate_every=1000", "train.checkpoint_every=1000",
         "train.tensorboard=false"],
        cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1"),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@pytest.mark.skipif(
    torch.cuda.device_count() < 2,
    reason=f"SyncBatchNorm under NCCL needs 2 GPUs; this machine has {torch.cuda.device_count()}",
)
def test_syncbn_two_nccl_processes_follow_the_single_gpu_curve(tiny_data, tmp_path):
    """Global batch 8 = 2 GPUs x 4. With SyncBatchNorm (train.sync_bn, the default) the DDP step computes the
    single-GPU step's function, so the loss curves agree up to summation order; with --no-sync-bn each rank
    normalises its own 4 shapes and the first loss already differs clearly more."""
    steps = 8
    synced = _torchrun(tmp_path / "sync", tiny_data, steps)
    assert synced.returncode == 0, synced.stderr[-3000:]
    assert "2 process(es)" in synced.stderr
    unsynced = _torchrun(tmp_path / "nosync", tiny_data, steps, "--no-sync-bn")
    assert unsynced.returncode == 0, unsynced.stderr[-3000:]
    single = train(
        _cuda_cfg(tiny_data, max_steps=steps, log_every=1, validate_every=1000, checkpoint_every=1000),
        tmp_path / "single",
        progress=False,
    )
    one = [e["loss"] for e in read_log(single, "train")]
    sync = [e["loss"] for e in read_log(tmp_path / "sync", "train")]
    nosync = [e["loss"] for e in read_log(tmp_path / "nosync", "train")]
    assert len(sync) == len(one) == len(nosync) == steps
    assert sync == pytest.approx(one, rel=1e-2)
    assert abs(nosync[0] - one[0]) > 10 * abs(sync[0] - one[0])
