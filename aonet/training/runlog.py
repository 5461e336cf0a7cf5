"""The files of a run directory besides the weights: names, the event log, the summary, the run's config.

config.json, model.safetensors   best model by `train.select_metric` (written by `aonet.checkpoint.save_model`)
checkpoints/latest.safetensors   resumable state every `train.checkpoint_every` steps and at the end
train_config.json                the config the run was started (or last resumed) with, before its first step
log.jsonl                        one JSON object per train log / validation event
summary.json                     final step, best step and metric, stop reason, timing
tb/                              TensorBoard scalars and rendered predictions
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from aonet.checkpoint import load_checkpoint
from aonet.config import Config, config_from_dict
from aonet.errors import AonetError
from aonet.fileio import atomic_write_text

LATEST = Path("checkpoints") / "latest.safetensors"
LOG_FILE = "log.jsonl"
SUMMARY_FILE = "summary.json"
TRAIN_CONFIG_FILE = "train_config.json"


def write_event(run_dir: Path, event: dict[str, Any]) -> None:
    """Append one event ({"event": "train" | "val", "step": int, ...}) to `run_dir/log.jsonl`."""
    with open(run_dir / LOG_FILE, "a") as f:
        f.write(json.dumps(event) + "\n")


def read_log(run_dir: str | os.PathLike, event: str | None = None) -> list[dict[str, Any]]:
    """The events of `run_dir/log.jsonl` (optionally only "train" or "val" ones), in order. An undefined
    validation IoU reads back as NaN."""
    path = Path(run_dir) / LOG_FILE
    if not path.is_file():
        return []
    events = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [e for e in events if event is None or e.get("event") == event]


def truncate_log(run_dir: Path, step: int) -> None:
    """Drop log events after `step` (they are redone by a resumed run), and any half-written line."""
    path = run_dir / LOG_FILE
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue
    atomic_write_text(path, "".join(k + "\n" for k in keep))


def latest_step(run_dir: Path) -> int | None:
    """The step of `run_dir/checkpoints/latest.safetensors`, or None if there is none (or it is unreadable)."""
    path = run_dir / LATEST
    if not path.is_file():
        return None
    try:
        return int(load_checkpoint(path).train_state.get("step", 0))
    except AonetError:
        return None


def read_train_config(run_dir: Path) -> Config | None:
    """The config a run was started with (`run_dir/train_config.json`, written before the first step), or None.

    Raises:
        AonetError: the file is not valid JSON or not a valid config (named).
    """
    path = run_dir / TRAIN_CONFIG_FILE
    if not path.is_file():
        return None
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AonetError(f"{path}: not valid JSON ({exc})") from None
    except AonetError as exc:
        raise AonetError(f"{path}: {exc}") from None
