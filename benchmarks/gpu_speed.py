"""Training and extraction speed on one device, as rows for `benchmarks/gpu_check.sh` (any device: cuda, cpu).

    python benchmarks/gpu_speed.py train --preset onet --batch 64 --data ROOT [--device cuda] [--amp none]
    python benchmarks/gpu_speed.py extract --preset onet [--device cuda] [--reps 5] [--data ROOT]
    python benchmarks/gpu_speed.py table DIR        # every DIR/*.json row as one markdown table

`train` measures optimizer steps per second two ways: "model" (forward + BCE + backward + Adam, with the GradScaler
for fp16, on random tensors already on the device: the GPU's ceiling) and "aonet train" (`aonet.training.train` on
the dataset at ROOT with its DataLoader workers, steps timed from the trainer's per-step callback after a warm-up:
what a user's run reaches, data loading included). `extract` measures one mesh (MISE 32 -> 128 + marching cubes,
the default checked-bf16 path where bf16 is fast, and fp32) from a code already on the device, and photo -> mesh
through `Reconstructor` (decode + frame + encode + extract), with a random full-size model whose output bias is
shifted so ~30% of the box is inside (a real surface for MISE to refine, as in `reconstruct_speed.py`).
Each timed region ends with the mesh on the CPU or `torch.cuda.synchronize`, so GPU times are real.
Every row is {"check", "value", "unit", "goal", "ok", "note"} in the --json file (appended to its list).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from aonet.device import select_device, synchronize  # noqa: E402


def _row(check: str, value: float, unit: str, goal: str = "", ok: bool | None = None, note: str = "") -> dict:
    return {"check": check, "value": value, "unit": unit, "goal": goal, "ok": ok, "note": note}


def _emit(rows: list[dict], json_path: str | None) -> None:
    for r in rows:
        flag = "" if r["ok"] is None else (" OK" if r["ok"] else " BELOW GOAL")
        print(f"{r['check']:55s} {r['value']:9.3f} {r['unit']:8s} {r['goal']}{flag}  {r['note']}", flush=True)
    if json_path:
        path = Path(json_path)
        old = json.loads(path.read_text()) if path.is_file() else []
        path.write_text(json.dumps(old + rows, indent=2))


# ------------------------------------------------------------------------------------------------ train


def model_steps_per_s(cfg: Any, device: torch.device, steps: int, warmup: int) -> float:
    """Optimizer steps per second of `cfg`'s model at cfg.train.batch_size x cfg.data.n_points points x
    cfg.data.img_size px on random tensors resident on `device` (train.amp autocast; GradScaler for fp16)."""
    from aonet.models import build_model
    from aonet.training import occupancy_loss
    from aonet.training.loss import autocast

    tc, b = cfg.train, cfg.train.batch_size
    torch.manual_seed(0)
    model = build_model(cfg.model).to(device).train()
    if tc.channels_last:
        model.encoder.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    scaler = torch.amp.GradScaler(device.type, enabled=tc.amp == "fp16")
    images = torch.rand(b, 3, cfg.data.img_size, cfg.data.img_size, device=device)
    if tc.channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    points = torch.rand(b, cfg.data.n_points, 3, device=device) * 1.1 - 0.55
    occupancies = (points.norm(dim=-1) < 0.3).float()
    for i in range(warmup + steps):
        if i == warmup:
            synchronize(device)
            t0 = time.perf_counter()
        with autocast(device, tc.amp):
            logits = model(points, images)
        loss = occupancy_loss(logits, occupancies)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
    synchronize(device)
    return steps / (time.perf_counter() - t0)


def trainer_steps_per_s(cfg: Any, steps: int, warmup: int) -> float:
    """Steps per second of `aonet.training.train` on cfg.data.root (its DataLoader, cfg.data.workers), between
    the trainer's callbacks after step `warmup` and after step `warmup + steps` (the trainer reads every step's
    loss back to the CPU, so consecutive callbacks are GPU-synchronised)."""
    from aonet.training import train

    cfg.train.max_steps = warmup + steps
    cfg.train.validate_every = cfg.train.checkpoint_every = 10**9  # nothing but steps inside the timed window
    cfg.train.tensorboard = False
    stamps: dict[int, float] = {}

    def on_step(step: int, loss: float) -> None:
        stamps[step] = time.perf_counter()

    with tempfile.TemporaryDirectory(prefix="aonet-gpu-speed-") as tmp:
        train(cfg, Path(tmp) / "run", progress=False, on_step=on_step)
    return steps / (stamps[warmup + steps] - stamps[warmup])


def cmd_train(args: argparse.Namespace) -> list[dict]:
    from aonet.config import get_config

    device = select_device(args.device)
    cfg = get_config(args.preset)
    cfg.train.batch_size, cfg.train.amp, cfg.train.device = args.batch, args.amp, str(device)
    cfg.train.channels_last = args.channels_last
    if args.points:
        cfg.data.n_points = args.points
    what = f"{args.preset} batch {args.batch} {args.amp}" + (" channels-last" if args.channels_last else "")
    goal = f">= {args.goal:g} it/s" if args.goal else ""
    rows = []
    rate = model_steps_per_s(cfg, device, args.steps, args.warmup)
    rows.append(_row(f"train model step, {what}", rate, "it/s", goal, rate >= args.goal if args.goal else None,
                     f"random tensors on {device}"))  # fmt: skip
    if args.data:
        cfg.data.root, cfg.data.workers = args.data, args.workers
        rate = trainer_steps_per_s(cfg, args.steps, args.warmup)
        rows.append(_row(f"aonet train, {what}", rate, "it/s", goal, rate >= args.goal if args.goal else None,
                         f"{args.workers} DataLoader workers, {device}"))  # fmt: skip
    return rows


# ------------------------------------------------------------------------------------------------ extract


def _surface_model(preset: str, device: torch.device) -> Any:
    """A random `preset` model in eval mode on `device`, its output bias shifted so ~30% of the box is inside."""
    import aonet
    from aonet.geometry import probability_to_logit

    torch.manual_seed(0)
    model = aonet.build_model(preset).eval().to(device)
    with torch.no_grad():
        grid = (torch.rand(1, 20000, 3, device=device) - 0.5) * 1.1
        logits = model.decode(grid, model.encode(torch.rand(1, 3, 224, 224, device=device)))[0]
        model.decoder.fc_out.bias -= torch.quantile(logits.float(), 0.7) - probability_to_logit(0.2)
    return model


def _photo(data: str | None) -> Any:
    """A test image of the dataset at `data` (its first test shape's view 0), else a drawn box (137 px)."""
    import numpy as np

    if data:
        views = sorted(Path(data).glob("*/*/img_choy2016/000.jpg"))
        if views:
            return str(views[0])
    image = np.full((137, 137, 3), 255, np.uint8)
    image[30:110, 45:95] = (150, 110, 80)
    return image


def cmd_extract(args: argparse.Namespace) -> list[dict]:
    from aonet.config import get_config
    from aonet.extract import ExtractOptions
    from aonet.reconstruct import Reconstructor

    device = select_device(args.device)
    model = _surface_model(args.preset, device)
    res = dict(resolution0=args.resolution0, upsampling_steps=args.upsampling_steps)
    with torch.inference_mode():
        code = model.encode(torch.rand(1, 3, 224, 224, device=device))[0]
    rows = []
    goal = f"<= {args.goal:g} s" if args.goal else ""
    for label, bf16 in (("default (checked bf16 where fast)", None), ("fp32", False)):
        options = ExtractOptions(bf16=bf16, **res)
        options.extract(model, code, device=device)  # warm-up: kernels, caches
        times, points = [], 0
        for _ in range(args.reps):
            synchronize(device)
            t0 = time.perf_counter()
            mesh, stats = options.extract(model, code, device=device)  # ends with the mesh on the CPU
            times.append(time.perf_counter() - t0)
            points = stats["points_evaluated"]
        t = statistics.median(times)
        rows.append(_row(f"extraction per mesh, {args.preset} {label}", t, "s", goal,
                         t <= args.goal if args.goal else None,
                         f"median of {args.reps}; {points:,} points, {len(mesh.faces):,} faces, {device}"))  # fmt: skip

    import aonet

    with tempfile.TemporaryDirectory(prefix="aonet-gpu-speed-") as tmp:
        aonet.save_model(model.cpu(), Path(tmp) / "run", config=get_config(args.preset))
        rec = Reconstructor.from_run(Path(tmp) / "run", device=device)
    rec.extract.resolution0, rec.extract.upsampling_steps = args.resolution0, args.upsampling_steps
    image = _photo(args.data)
    rec.run(image)  # warm-up
    results = [rec.run(image) for _ in range(args.reps)]
    total = statistics.median(r.timings["total"] for r in results)
    last = results[-1]
    rows.append(_row(f"photo -> mesh (Reconstructor.run), {args.preset}", total, "s",
                     note=f"median of {args.reps}; decode + frame + encode + extract; "
                     f"{last.stats.get('points_evaluated', 0):,} points, {len(last.mesh.faces):,} faces "
                     "(this photo's code, not the one above), " + str(device)))  # fmt: skip
    return rows


# ------------------------------------------------------------------------------------------------ table


def cmd_table(args: argparse.Namespace) -> list[dict]:
    """Print every row of DIR/*.json as one markdown table (and write it to --out)."""
    rows = [r for f in sorted(Path(args.dir).glob("*.json")) for r in json.loads(f.read_text())]
    lines = ["| check | value | goal | result | note |", "|---|---:|---|---|---|"]
    for r in rows:
        result = "" if r["ok"] is None else ("ok" if r["ok"] else "**below goal**")
        lines.append(
            f"| {r['check']} | {r['value']:.3f} {r['unit']} | {r['goal']} | {result} | {r['note']} |"
        )
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        Path(args.out).write_text(text)
    return []


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="training steps per second")
    t.add_argument("--preset", default="onet")
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--points", type=int, default=0, help="points per shape (default: the preset's, 2048)")
    t.add_argument("--amp", choices=("none", "bf16", "fp16"), default="none")
    t.add_argument("--channels-last", action="store_true")
    t.add_argument("--steps", type=int, default=50, help="timed steps (after --warmup)")
    t.add_argument("--warmup", type=int, default=10)
    t.add_argument("--data", help="dataset root: also time `aonet train` on it")
    t.add_argument("--workers", type=int, default=8, help="DataLoader workers of the `aonet train` row")
    t.add_argument("--goal", type=float, default=0.0, help="it/s the rows are checked against (0: none)")
    e = sub.add_parser("extract", help="seconds per mesh")
    e.add_argument("--preset", default="onet")
    e.add_argument("--reps", type=int, default=5)
    e.add_argument("--resolution0", type=int, default=32)
    e.add_argument("--upsampling-steps", type=int, default=2)
    e.add_argument("--data", help="dataset root: photo -> mesh on one of its test views")
    e.add_argument("--goal", type=float, default=0.0, help="seconds per mesh the rows are checked against")
    for s in (t, e):
        s.add_argument("--device", default="cuda")
        s.add_argument("--json", help="append the rows to this JSON list")
    tb = sub.add_parser("table", help="DIR/*.json rows as one markdown table")
    tb.add_argument("dir")
    tb.add_argument("--out", help="also write the table here")
    args = p.parse_args(argv)
    rows = {"train": cmd_train, "extract": cmd_extract, "table": cmd_table}[args.cmd](args)
    if rows:
        _emit(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
