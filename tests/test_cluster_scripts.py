"""The cluster examples as their schedulers would run them: docs/cluster/slurm_train.sbatch under stand-ins for
`srun` (runs its command) and `scontrol` (records what it was asked), preempted by SLURM's time-limit warning
(SIGUSR1 to the training), requeued, and rerun as the requeued job; every example script parses (`bash -n`) and
benchmarks/gpu_check.sh says "not run" without CUDA."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from aonet.checkpoint import load_checkpoint
from aonet.errors import EXIT_REQUEUE
from aonet.training import LATEST

REPO = Path(__file__).resolve().parents[1]
SBATCH = REPO / "docs" / "cluster" / "slurm_train.sbatch"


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


def _children(pid: int) -> list[int]:
    """Processes whose parent is `pid` (/proc/*/stat: the field after the parenthesised name is the state, then
    the parent id)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _slurm_env(tmp_path: Path, run: Path, data: Path) -> dict[str, str]:
    """The job's environment: stand-in `srun` / `scontrol` first on PATH, the script's settings, SLURM's ids."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "srun").write_text('#!/bin/sh\nexec "$@"\n')  # the step's command is the task
    (bin_dir / "scontrol").write_text('#!/bin/sh\necho "$@" >> "$SCONTROL_LOG"\n')
    for tool in ("srun", "scontrol"):
        (bin_dir / tool).chmod(0o755)
    return dict(
        os.environ,
        PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
        PYTHONPATH=str(REPO),
        OMP_NUM_THREADS="1",
        SCONTROL_LOG=str(tmp_path / "scontrol.log"),
        SLURM_JOB_ID="4242",
        RUN=str(run),
        PRESET="tiny",
        DATA=str(data),
        AONET=f"{sys.executable} -m aonet",
    )


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="finds the training process through /proc")
def test_slurm_train_example_requeues_on_the_time_limit_warning_and_the_requeued_job_continues(
    tiny_data, tmp_path
):
    """SIGUSR1 reaches the training at step >= 10: the script exits 75 after `scontrol requeue 4242`, latest holds
    the step reached; the same script again (the requeued job) resumes there, finishes and does not requeue."""
    run = tmp_path / "run"
    env = _slurm_env(tmp_path, run, tiny_data)
    args = ["--max-steps", "60", "--threads", "1"]
    job = subprocess.Popen(["bash", str(SBATCH), *args], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while _logged_step(run) < 10 and time.monotonic() < deadline:
            assert job.poll() is None, job.stdout.read()[-3000:]
            time.sleep(0.02)
        assert job.poll() is None, "training finished before it could be signalled"
        (training,) = _children(job.pid)  # srun exec'd the training: the batch shell's only child
        os.kill(training, signal.SIGUSR1)
        out = job.communicate(timeout=90)[0]
    finally:
        if job.poll() is None:
            os.killpg(job.pid, signal.SIGKILL)
        job.wait()
    assert job.returncode == EXIT_REQUEUE, out[-3000:]
    saved = load_checkpoint(run / LATEST).train_state["step"]
    assert 10 <= saved < 60
    assert f"stopped by SIGUSR1 at step {saved}" in out and "requeueing" in out
    assert (tmp_path / "scontrol.log").read_text().split("\n")[:-1] == ["requeue 4242"]

    env["SLURM_RESTART_COUNT"] = "1"
    again = subprocess.run(["bash", str(SBATCH), *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=180)  # fmt: skip
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert f"resuming at step {saved}" in again.stderr
    assert load_checkpoint(run / LATEST).train_state["step"] == 60
    assert (tmp_path / "scontrol.log").read_text().split("\n")[:-1] == ["requeue 4242"]  # not requeued again


@pytest.mark.parametrize(
    "script",
    ["docs/cluster/slurm_train.sbatch", "docs/cluster/slurm_ray.sbatch", "benchmarks/gpu_check.sh"],
)
def test_example_scripts_parse(script):
    result = subprocess.run(["bash", "-n", str(REPO / script)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA path")
def test_gpu_check_without_cuda_says_not_run_and_exits_0(tmp_path):
    result = subprocess.run(
        ["bash", str(REPO / "benchmarks" / "gpu_check.sh"), "--out", str(tmp_path)],
        env=dict(os.environ, PYTHON=sys.executable, CUDA_VISIBLE_DEVICES=""),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "not run" in result.stdout
    assert "not run" in (tmp_path / "gpu_check_results.md").read_text()
