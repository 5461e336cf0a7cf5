"""Training loop on a tiny synthetic set: learning, best-checkpoint selection, exact kill-and-resume, DDP
(2 gloo processes) against a single process, the NaN guard, and config errors. Tiny preset, CPU, ~1 minute."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from aonet.checkpoint import load_checkpoint, load_model
from aonet.config import get_config
from aonet.errors import EXIT_REQUEUE, EXIT_SIGTERM, AonetError
from aonet.training import (
    LATEST,
    StepBatchSampler,
    TrainingDiverged,
    occupancy_loss,
    read_log,
    step_indices,
    train,
    validate,
)
from aonet.training.sampling import ValItems

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_cfg(root: Path, **train):
    """The tiny preset on `root` with train fields set (TensorBoard off unless train sets it)."""
    cfg = get_config("tiny")
    cfg.data.root = str(root)
    cfg.train.tensorboard = False
    for key, value in train.items():
        setattr(cfg.train, key, value)
    return cfg


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return env


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model_state


# ------------------------------------------------------------------------------------------------ units


def test_loss_is_sum_over_points_mean_over_batch():
    logits = torch.tensor([[0.0, 2.0, -1.0], [1.0, 1.0, 1.0]])
    occ = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    naive = (
        sum(
            sum(
                -(o * torch.log(torch.sigmoid(x)) + (1 - o) * torch.log(1 - torch.sigmoid(x)))
                for x, o in zip(lr, orow, strict=True)
            )
            for lr, orow in zip(logits, occ, strict=True)
        )
        / 2
    )
    assert torch.allclose(occupancy_loss(logits, occ), naive, atol=1e-6)


def test_data_order_is_a_pure_function_of_seed_and_step():
    n, b = 5, 4
    stream = [i for s in range(5) for _, i in step_indices(n, b, seed=3, step=s)]
    for e in range(4):  # every epoch is a permutation of range(n)
        assert sorted(stream[e * n : (e + 1) * n]) == list(range(n))
    assert step_indices(n, b, 3, 7) == step_indices(n, b, 3, 7)
    assert step_indices(n, b, 3, 1) != step_indices(n, b, 4, 1)
    # resuming at step 2 yields what the full sampler yields from step 2; the ranks' shares make the global batch
    full = list(StepBatchSampler(n, b, 3, 0, 6))
    assert list(StepBatchSampler(n, b, 3, 2, 6)) == full[2:]
    shards = [list(StepBatchSampler(n, b, 3, 0, 6, rank=r, world=2)) for r in range(2)]
    assert [x + y for x, y in zip(*shards, strict=True)] == full
    with pytest.raises(AonetError, match="divisible"):
        StepBatchSampler(n, 3, 0, 0, 1, rank=0, world=2)


# ------------------------------------------------------------------------------------------------ learning


def test_loss_falls_val_iou_rises_and_best_checkpoint_is_best(tiny_data, tmp_path):
    # on 4 training shapes, generalisation is not the question: validate on the training shapes (view 0)
    cfg = tiny_cfg(tiny_data, max_steps=160, validate_every=40, log_every=20, tensorboard=True)
    cfg.data.val_split = "train"
    run = train(cfg, tmp_path / "run", progress=False)

    losses = [e["loss"] for e in read_log(run, "train")]
    assert len(losses) == 8
    assert sum(losses[-2:]) / 2 < 0.5 * losses[0]
    vals = read_log(run, "val")
    assert [v["step"] for v in vals] == [40, 80, 120, 160]

    # the untrained network (same seed) against the trained one, on the same validation items
    from aonet.data import ShapeNetDataset
    from aonet.models import build_model

    val_ds = ShapeNetDataset(
        tiny_data, "train", img_size=64, n_points=512, random_view=False, with_points_iou=True
    )
    items = torch.utils.data.DataLoader(ValItems(val_ds, cfg.train.val_points, 0), batch_size=8)
    torch.manual_seed(0)
    untrained = validate(build_model(cfg.model), items)
    best = max(vals, key=lambda v: v["val_iou"])
    assert best["val_iou"] > untrained["iou_sum"] / untrained["n"] + 0.1
    assert vals[-1]["val_iou"] > vals[0]["val_iou"]

    # model.safetensors is the best by val IoU: re-validating it reproduces the best logged IoU
    summary = json.loads((run / "summary.json").read_text())
    assert summary["best_step"] == best["step"] and summary["best"] == pytest.approx(best["val_iou"])
    again = validate(load_model(run), items)
    assert again["iou_sum"] / again["n"] == pytest.approx(best["val_iou"], abs=1e-6)
    assert json.loads((run / "config.json").read_text())["train"]["max_steps"] == 160
    assert any((run / "tb").iterdir())  # TensorBoard events


def test_select_on_loss_keeps_lowest_val_loss(tiny_data, tmp_path):
    cfg = tiny_cfg(tiny_data, max_steps=60, validate_every=20, select_metric="loss")
    run = train(cfg, tmp_path / "run", progress=False)
    vals = read_log(run, "val")
    best = min(vals, key=lambda v: v["val_loss"])
    assert json.loads((run / "summary.json").read_text())["best_step"] == best["step"]


# ------------------------------------------------------------------------------------------------ resume


KILL_STEPS = 150


@pytest.fixture(scope="module")
def straight_run(tiny_data, tmp_path_factory) -> Path:
    """The uninterrupted run that the killed / signalled and resumed runs must equal bit for bit."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the subprocesses (--threads 1): the same reduction order
    try:
        cfg = tiny_cfg(tiny_data, max_steps=KILL_STEPS, checkpoint_every=20, validate_every=40)
        return train(cfg, tmp_path_factory.mktemp("straight") / "run", progress=False)
    finally:
        torch.set_num_threads(threads)


def _assert_same_run(resumed: Path, straight: Path) -> None:
    a, b = _weights(resumed / LATEST), _weights(straight / LATEST)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    best_a, best_b = load_model(resumed).state_dict(), load_model(straight).state_dict()
    assert all(torch.equal(best_a[k], best_b[k]) for k in best_a)
    assert [e["step"] for e in read_log(resumed)] == [e["step"] for e in read_log(straight)]
    assert load_checkpoint(resumed / LATEST).optimizer_state["state"][0]["step"] == KILL_STEPS


def test_sigkill_and_resume_ends_bit_identical(tiny_data, tmp_path, straight_run):
    steps = KILL_STEPS
    args = [
        "--preset",
        "tiny",
        "--data",
        str(tiny_data),
        "--max-steps",
        str(steps),
        "--threads",
        "1",
        "--no-progress",
        "--set",
        "train.checkpoint_every=20",
        "train.validate_every=40",
    ]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "aonet", "train", "--out", str(killed), *args],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            if (killed / LATEST).is_file() and load_checkpoint(killed / LATEST).train_state["step"] >= 40:
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.05)
        assert proc.poll() is None, "training finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    at_kill = load_checkpoint(killed / LATEST).train_state["step"]
    assert 40 <= at_kill < steps

    resumed = subprocess.run(
        [
            sys.executable,
            "-m",
            "aonet",
            "train",
            "--out",
            str(killed),
            "--resume",
            "--max-steps",
            str(steps),
            "--threads",
            "1",
            "--no-progress",
        ],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming at step {at_kill}" in resumed.stderr
    _assert_same_run(killed, straight_run)


def _logged_step(run: Path) -> int:
    """The last step of a train event in run/log.jsonl (0 if none yet; a half-written line is skipped)."""
    last = 0
    if (run / "log.jsonl").is_file():
        for line in (run / "log.jsonl").read_text().splitlines():
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if event.get("event") == "train":
                last = event["step"]
    return last


def _signal_midway(argv: list[str], run: Path, after_step: int, sig: signal.Signals) -> tuple[int, str]:
    """Start `aonet train ARGV`, send `sig` once log.jsonl shows step `after_step`; (exit code, stderr)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "aonet", "train", *argv],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    try:
        while _logged_step(run) < after_step and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.02)
        assert proc.poll() is None, "training finished before it could be signalled"
        proc.send_signal(sig)
        stderr = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
        proc.wait()
    return proc.returncode, stderr


def test_sigterm_and_sigusr1_save_latest_exit_with_their_codes_and_resume_bit_identical(
    tiny_data, tmp_path, straight_run
):
    """Preemption (SIGTERM) at step >= 30, then SLURM's time-limit warning (SIGUSR1) in the resumed run: each time
    the step in progress is finished, latest is saved at that step (checkpoint_every is beyond the run, so only
    the signal can have written it) and the exit code is the documented one; the last --resume ends
    bit-identical to the uninterrupted run."""
    run = tmp_path / "signalled"
    resume = ["--out", str(run), "--resume", "--threads", "1", "--no-progress"]
    first = [
        "--out",
        str(run),
        "--preset",
        "tiny",
        "--data",
        str(tiny_data),
        "--max-steps",
        str(KILL_STEPS),
        "--threads",
        "1",
        "--no-progress",
        "--set",
        "train.checkpoint_every=1000",
        "train.validate_every=40",
    ]
    saved = 0
    for argv, sig, code in ((first, signal.SIGTERM, EXIT_SIGTERM), (resume, signal.SIGUSR1, EXIT_REQUEUE)):
        rc, stderr = _signal_midway(argv, run, saved + 30, sig)
        at_signal = load_checkpoint(run / LATEST).train_state["step"]
        assert rc == code, stderr
        assert saved + 30 <= at_signal < KILL_STEPS
        assert f"stopped by {sig.name} at step {at_signal}; saved {run / LATEST}" in stderr
        assert "Traceback" not in stderr and not (run / "summary.json").exists()
        if saved:
            assert f"resuming at step {saved}" in stderr
        saved = at_signal

    resumed = subprocess.run(
        [sys.executable, "-m", "aonet", "train", *resume],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming at step {saved}" in resumed.stderr
    _assert_same_run(run, straight_run)


def test_signal_handlers_are_restored_after_training(tiny_data, tmp_path):
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)}
    train(tiny_cfg(tiny_data, max_steps=2, validate_every=2), tmp_path / "run", progress=False)
    assert {s: signal.getsignal(s) for s in before} == before


def test_resume_extends_a_finished_run_and_checks_the_config(tiny_data, tmp_path):
    cfg = tiny_cfg(tiny_data, max_steps=20, validate_every=10, checkpoint_every=10)
    run = train(cfg, tmp_path / "run", progress=False)
    with pytest.raises(AonetError, match="already holds a training run"):
        train(cfg, run, progress=False)
    cfg.train.lr = 5e-4
    with pytest.raises(AonetError, match="train.lr"):
        train(cfg, run, resume=True, progress=False)
    cfg.train.lr = get_config("tiny").train.lr
    train(cfg, run, resume=True, max_steps=30, progress=False)
    assert load_checkpoint(run / LATEST).train_state["step"] == 30


# ------------------------------------------------------------------------------------------------ DDP


def test_ddp_two_gloo_processes_follow_the_single_process_curve(tiny_data, tmp_path):
    """Same global batch (8 = 2 x 4). With BatchNorm statistics synchronised over the ranks (the default), a
    DDP step computes the same function as a single-process step, so the curves agree up to float summation
    order. (With --no-sync-bn each rank normalises its own 4 shapes: a different, equally valid, objective.)"""
    steps = 12
    common = [
        "--preset",
        "tiny",
        "--data",
        str(tiny_data),
        "--max-steps",
        str(steps),
        "--threads",
        "1",
        "--no-progress",
        "--set",
        "train.log_every=1",
        "train.validate_every=6",
        "train.checkpoint_every=6",
    ]
    ddp = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "aonet",
            "train",
            "--out",
            str(tmp_path / "ddp"),
            *common,
        ],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert "2 process(es)" in ddp.stderr
    cfg = tiny_cfg(tiny_data, max_steps=steps, log_every=1, validate_every=6, checkpoint_every=6)
    single = train(cfg, tmp_path / "single", progress=False)

    ddp_loss = [e["loss"] for e in read_log(tmp_path / "ddp", "train")]
    one_loss = [e["loss"] for e in read_log(single, "train")]
    assert len(ddp_loss) == len(one_loss) == steps
    assert ddp_loss[0] == pytest.approx(one_loss[0], rel=1e-6)  # same weights: only summation order differs
    assert ddp_loss == pytest.approx(one_loss, rel=1e-3)
    ddp_val = [e["val_loss"] for e in read_log(tmp_path / "ddp", "val")]
    one_val = [e["val_loss"] for e in read_log(single, "val")]
    # The validation loss after 6 / 12 steps amplifies rounding more (the single process runs the decoder's fused
    # CBN node, the ranks GlobalBatchNorm; measured 0.16% apart at step 12)
    assert ddp_val == pytest.approx(one_val, rel=5e-3)
    # Weights are not compared one by one: biases feeding a BatchNorm have a zero gradient in exact arithmetic,
    # so their float-noise gradients, normalised by Adam, move them by ~lr per step in arbitrary directions
    # (with the BN running means following). The *functions* agree: compare the final networks' predictions.
    from aonet.data import ShapeNetDataset

    ds = ShapeNetDataset(tiny_data, "val", img_size=64, n_points=512, with_points_iou=True)
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    logits = []
    for run in (tmp_path / "ddp", single):
        model = load_model(run / LATEST)
        with torch.no_grad():
            logits.append(model(batch["points_iou"], batch["image"]))
    assert (logits[0] - logits[1]).abs().max() < 0.05
    assert ((logits[0] > 0) != (logits[1] > 0)).float().mean() < 1e-3


def _children(pid: int) -> list[int]:
    """Processes whose parent is `pid` (from /proc/*/stat: the field after the parenthesised name is the state,
    then the parent id)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _rank_of(pid: int) -> int | None:
    env = dict(kv.split("=", 1) for kv in Path(f"/proc/{pid}/environ").read_text().split("\0") if "=" in kv)
    return int(env["RANK"]) if "RANK" in env else None


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").is_file(), reason="finds torchrun's workers through /proc")
def test_ddp_sigterm_to_one_rank_stops_every_rank_at_the_same_step(tiny_data, tmp_path):
    """SIGTERM reaches only rank 1; rank 0 stops at the same step (the stop flag is all-reduced with the loss)
    and saves latest there, so the checkpoint matches the step that rank 1 reports."""
    run = tmp_path / "ddp"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "aonet",
            "train",
            "--out",
            str(run),
            "--preset",
            "tiny",
            "--data",
            str(tiny_data),
            "--max-steps",
            "400",
            "--threads",
            "1",
            "--no-progress",
            "--set",
            "train.log_every=1",
            "train.checkpoint_every=1000",
            "train.validate_every=1000",
        ],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    try:
        while _logged_step(run) < 5 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            time.sleep(0.02)
        workers = {_rank_of(pid): pid for pid in _children(proc.pid)}
        os.kill(workers[1], signal.SIGTERM)
        stderr = proc.communicate(timeout=90)[1]
    finally:
        with contextlib.suppress(ProcessLookupError):  # torchrun and its workers: never leave one behind
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    saved = load_checkpoint(run / LATEST).train_state["step"]
    assert 5 <= saved < 400
    assert f"stopped by SIGTERM at step {saved}" in stderr, stderr[-3000:]


# ------------------------------------------------------------------------------------------------ guards


class _PoisonedAfter(torch.utils.data.Dataset):
    """Wraps a dataset; items after the first `n` loads have NaN points (so the loss becomes NaN)."""

    def __init__(self, ds, n: int):
        self.ds, self.n, self.calls = ds, n, 0

    def __len__(self):
        return len(self.ds)

    def set_epoch(self, epoch):
        self.ds.set_epoch(epoch)

    def __getitem__(self, idx):
        item = dict(self.ds[idx])
        self.calls += 1
        if self.calls > self.n:
            item["points"] = torch.full_like(item["points"], float("nan"))
        return item


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_good_checkpoint(tiny_data, tmp_path):
    from aonet.data import ShapeNetDataset

    cfg = tiny_cfg(tiny_data, max_steps=100, checkpoint_every=10, validate_every=10)
    ds = _PoisonedAfter(ShapeNetDataset(tiny_data, "train", img_size=64, n_points=512), n=8 * 25)
    with pytest.raises(
        TrainingDiverged,
        match=r"loss became nan at step 26 because the training data is not finite: "
        r"NaN or inf in item \d+ \(points\).*latest.safetensors \(step 20\)",
    ):
        train(cfg, tmp_path / "run", train_dataset=ds, progress=False)
    ckpt = load_checkpoint(tmp_path / "run" / LATEST)
    assert ckpt.train_state["step"] == 20
    assert all(torch.isfinite(v).all() for v in ckpt.model_state.values() if v.is_floating_point())


@pytest.mark.parametrize(
    "override, message",
    [
        ({"batch_size": 0}, "train.batch_size = 0: must be >= 1"),
        ({"batch_size": 8.0}, r"train.batch_size = 8.0: must be an integer >= 1"),
        ({"lr": -1.0}, "train.lr = -1.0: must be > 0"),
        ({"threshold": 1.5}, r"train.threshold = 1.5: must be in \(0, 1\)"),
        ({"amp": "fp16"}, "fp16 needs CUDA"),
        ({"amp": "fp8"}, "train.amp = 'fp8': must be one of 'none', 'bf16', 'fp16'"),
        ({"max_steps": -1}, "train.max_steps = -1: must be >= 0"),
        ({"lr_schedule": "cosine"}, r"train.lr_decay_steps = 0: must be >= 1 \(steps; lr_schedule cosine"),
    ],
)
def test_bad_config_is_rejected(tiny_data, tmp_path, override, message):
    if override.get("amp") == "fp16" and torch.cuda.is_available():
        pytest.skip("fp16 is allowed on CUDA")
    cfg = tiny_cfg(tiny_data, device="cpu", **override)
    with pytest.raises(AonetError, match=message):
        train(cfg, tmp_path / "run", progress=False)


def test_cli_reports_errors_without_traceback(tiny_data, tmp_path):
    from aonet.cli import main

    assert (
        main(["train", "--preset", "tiny", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")])
        == 2
    )
    assert main(["train", "--preset", "nosuch", "--out", str(tmp_path / "r")]) == 2
    assert (
        main(
            [
                "train",
                "--preset",
                "tiny",
                "--data",
                str(tiny_data),
                "--out",
                str(tmp_path / "r"),
                "--set",
                "train.amp=fp8",
            ]
        )
        == 2
    )


def test_bf16_autocast_channels_last_trains(tiny_data, tmp_path):
    cfg = tiny_cfg(tiny_data, max_steps=30, validate_every=30, amp="bf16", log_every=10, channels_last=True)
    run = train(cfg, tmp_path / "run", progress=False)
    losses = [e["loss"] for e in read_log(run, "train")]
    assert all(torch.isfinite(torch.tensor(losses))) and losses[-1] < losses[0]


@pytest.mark.slow
def test_torch_compile_matches_eager(tiny_data, tmp_path):
    cfg = tiny_cfg(tiny_data, max_steps=5, validate_every=5, log_every=1)
    eager = [e["loss"] for e in read_log(train(cfg, tmp_path / "eager", progress=False), "train")]
    cfg.train.compile = True
    comp = [e["loss"] for e in read_log(train(cfg, tmp_path / "comp", progress=False), "train")]
    assert comp == pytest.approx(eager, rel=1e-3)


def test_rendered_predictions_grid(tiny_data):
    from aonet.data import ShapeNetDataset
    from aonet.models import build_model
    from aonet.training import render_predictions

    ds = ShapeNetDataset(tiny_data, "val", img_size=64, n_points=16, with_points_iou=True)
    grid = render_predictions(build_model(get_config("tiny").model), [ds[0], ds[1]], resolution=32)
    assert grid.shape == (3, 2 * 34 + 2, 3 * 34 + 2)
    assert 0 <= float(grid.min()) and float(grid.max()) <= 1


def test_result_does_not_depend_on_the_number_of_workers(tiny_data, tmp_path):
    runs = []
    for workers in (0, 2):
        cfg = tiny_cfg(tiny_data, max_steps=6, validate_every=6, checkpoint_every=6)
        cfg.data.workers = workers
        runs.append(_weights(train(cfg, tmp_path / f"w{workers}", progress=False) / LATEST))
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])


# ------------------------------------------------------------------------------------------------ schedule, clipping


def test_lr_schedule_at_given_steps():
    """lr_factor against values worked out by hand: warmup (s+1)/W; cosine 1 -> lr_decay over D steps, then held;
    step x lr_decay every D steps; the default (constant, no warmup) is 1 everywhere and leaves Adam alone."""
    import math

    from aonet.config import TrainConfig
    from aonet.training import lr_factor
    from aonet.training.schedule import is_scheduled

    const = TrainConfig()
    assert not is_scheduled(const) and {lr_factor(const, s) for s in (0, 1, 10**6)} == {1.0}
    warm = TrainConfig(lr_warmup_steps=4)
    assert [lr_factor(warm, s) for s in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0] and is_scheduled(warm)
    cos = TrainConfig(lr_schedule="cosine", lr_warmup_steps=2, lr_decay_steps=10, lr_decay=0.1)
    assert lr_factor(cos, 0) == 0.5 and lr_factor(cos, 2) == 1.0
    assert lr_factor(cos, 7) == pytest.approx(0.55)  # half way: 0.1 + 0.9 * (1 + cos(pi/2)) / 2
    assert lr_factor(cos, 2 + 10 / 3) == pytest.approx(0.1 + 0.9 * (1 + math.cos(math.pi / 3)) / 2)
    assert lr_factor(cos, 12) == pytest.approx(0.1) and lr_factor(cos, 500) == pytest.approx(0.1)
    step = TrainConfig(lr_schedule="step", lr_decay_steps=3, lr_decay=0.5)
    assert [lr_factor(step, s) for s in range(8)] == [1, 1, 1, 0.5, 0.5, 0.5, 0.25, 0.25]


def test_schedule_and_clipping_are_recorded_resume_bit_exactly_and_clipping_changes_the_run(
    tiny_data, tmp_path
):
    """Cosine warmup + gradient clipping: 3 steps then --resume to 6 equals 6 steps straight (the LR is a function
    of the step); the logged LR follows lr_factor; clipping keeps the run finite and changes it; the run options
    are recorded in train_config.json, and a resume may change TensorBoard but not the memory format."""
    from aonet.training import lr_factor

    opts = dict(
        max_steps=6,
        log_every=1,
        validate_every=6,
        checkpoint_every=3,
        lr_schedule="cosine",
        lr_warmup_steps=2,
        lr_decay_steps=4,
        grad_clip=0.05,
        keep_freed_memory=False,
    )
    cfg = tiny_cfg(tiny_data, **opts)
    straight = train(cfg, tmp_path / "straight", progress=False)
    resumed = train(cfg, tmp_path / "resumed", max_steps=3, progress=False)
    train(cfg, resumed, resume=True, progress=False)
    a, b = _weights(straight / LATEST), _weights(resumed / LATEST)
    assert all(torch.equal(a[k], b[k]) for k in a)
    lrs = [e["lr"] for e in read_log(straight, "train")]
    assert lrs == pytest.approx([cfg.train.lr * lr_factor(cfg.train, s) for s in range(6)], rel=1e-12)
    assert lrs[0] == pytest.approx(cfg.train.lr / 2) and lrs[-1] < lrs[2]

    unclipped = _weights(
        train(tiny_cfg(tiny_data, **{**opts, "grad_clip": 0.0}), tmp_path / "free", progress=False) / LATEST
    )
    assert all(torch.isfinite(v).all() for v in a.values() if v.is_floating_point())
    assert any(not torch.equal(a[k], unclipped[k]) for k in a if a[k].is_floating_point())
    assert all(math.isfinite(e["loss"]) for e in read_log(straight, "train"))

    recorded = json.loads((straight / "train_config.json").read_text())["train"]
    assert {
        k: recorded[k]
        for k in (
            "lr_schedule",
            "grad_clip",
            "channels_last",
            "sync_bn",
            "tensorboard",
            "n_render",
            "keep_freed_memory",
        )
    } == {
        "lr_schedule": "cosine",
        "grad_clip": 0.05,
        "channels_last": False,
        "sync_bn": True,
        "tensorboard": False,
        "n_render": 4,
        "keep_freed_memory": False,
    }
    assert json.loads((straight / "summary.json").read_text())["allocator_tuned"] is False
    with pytest.raises(AonetError, match="train.channels_last: run has False, requested True"):
        train(tiny_cfg(tiny_data, **{**opts, "channels_last": True}), straight, resume=True, progress=False)
    with pytest.raises(AonetError, match="train.grad_clip: run has 0.05, requested 0.1"):
        train(tiny_cfg(tiny_data, **{**opts, "grad_clip": 0.1}), straight, resume=True, progress=False)
    train(
        tiny_cfg(tiny_data, **{**opts, "tensorboard": True, "max_steps": 7}),
        straight,
        resume=True,
        progress=False,
    )
    assert load_checkpoint(straight / LATEST).train_state["step"] == 7


# ------------------------------------------------------------------------------------------------ validation IoU


class _FixedField(torch.nn.Module):
    """A stand-in network with given logits (B, N): encode returns the shape's index in the batch as its code,
    decode the logits of the points asked for (each point's x coordinate is its index 0..N-1)."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.logits = logits

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        return torch.arange(images.shape[0])

    def decode(self, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.logits[c][:, points[0, :, 0].long()]


def test_validation_iou_follows_metrics_iou_on_both_empty_and_normal_shapes():
    """Shape 0: prediction and ground truth both empty (IoU undefined: NaN, dropped); shape 1: 2 of 3 inside
    points found plus 1 false positive (IoU 2/4); shape 2: all right (IoU 1). validate -- in chunks of 2 points
    -- must give metrics.iou's per-shape values and their nanmean; all shapes undefined gives NaN, never 1."""
    import numpy as np

    from aonet.metrics import iou
    from aonet.training.validation import mean_metrics

    tau = 0.2
    gt = torch.tensor([[0, 0, 0, 0, 0], [1, 1, 1, 0, 0], [0, 1, 1, 0, 1]], dtype=torch.float32)
    prob = torch.tensor([[0.1, 0.0, 0.19, 0.1, 0.0], [0.9, 0.25, 0.1, 0.5, 0.0], [0.0, 0.3, 1.0, 0.1, 0.8]])
    logits = torch.logit(prob.clamp(1e-6, 1 - 1e-6))
    n = gt.shape[1]
    points = torch.zeros(3, n, 3)
    points[:, :, 0] = torch.arange(n)
    batch = {
        "image": torch.zeros(3, 3, 4, 4),
        "points": points,
        "occupancies": torch.zeros(3, n),
        "points_iou": points,
        "occupancies_iou": gt,
    }
    sums = validate(_FixedField(logits), [batch], threshold=tau, chunk_points=6)  # 6 // 3 = 2 points per call
    reference = [iou((p >= tau).numpy(), g.numpy()) for p, g in zip(prob, gt, strict=True)]
    assert np.isnan(reference[0]) and reference[1:] == [0.5, 1.0]
    assert sums["n"] == 3 and sums["iou_n"] == 2 and sums["iou_sum"] == pytest.approx(1.5)
    assert mean_metrics(sums)["iou"] == pytest.approx(float(np.nanmean(reference)))
    empty = validate(_FixedField(logits[:1]), [{k: v[:1] for k, v in batch.items()}], threshold=tau)
    assert empty["iou_n"] == 0 and math.isnan(mean_metrics(empty)["iou"])


class _EmptyGroundTruth(torch.utils.data.Dataset):
    """Wraps a validation dataset; every shape's points_iou are outside (an empty ground truth)."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, idx):
        item = dict(self.ds[idx])
        item["occupancies_iou"] = torch.zeros_like(item["occupancies_iou"])
        return item


def test_a_run_whose_validation_iou_is_always_undefined_keeps_its_final_weights(tiny_data, tmp_path):
    """Empty ground truth and a threshold no tiny network reaches in 2 steps: every shape's IoU is undefined, so
    every val IoU is NaN. No validation is taken as the best (summary best None), and model.safetensors holds the
    final weights instead of being missing."""
    from aonet.data import ShapeNetDataset

    val = _EmptyGroundTruth(
        ShapeNetDataset(tiny_data, "val", img_size=64, n_points=512, with_points_iou=True)
    )
    cfg = tiny_cfg(tiny_data, max_steps=2, validate_every=1, threshold=0.999999)
    run = train(cfg, tmp_path / "run", val_dataset=val, progress=False)
    vals = read_log(run, "val")
    assert [v["step"] for v in vals] == [1, 2] and all(math.isnan(v["val_iou"]) for v in vals)
    assert all(v["best"] is None for v in vals)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["best"] is None and summary["best_step"] is None
    final, best = _weights(run / LATEST), load_model(run).state_dict()
    assert all(torch.equal(final[k], best[k]) for k in best)
