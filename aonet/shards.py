"""Work split into contiguous batches of shapes, one executor task each, and where the tasks leave their results.

`build-data`, `generate` and `eval` with a non-local executor (`aonet.executors`, e.g. Ray): the driver splits the
shapes still to do into batches (`batches`, contiguous in the local run's order), each task writes into the shared
output folder (what only it writes, under `part_dir(out, i)`), and the driver merges the parts into the files a
local run writes, in the local run's order, then deletes them. A driver killed mid-run leaves the parts; the next
run merges them first, so finished work is not done again.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

PARTS = ".parts"
"""Folder of the tasks' partial results inside an output folder (hidden: not a category or a mesh folder)."""
MAX_PER_TASK = 16
"""Most shapes per task: a lost worker loses at most this much work, and the last tasks do not run alone long."""
MIN_TASKS = 64
"""Tasks wanted at least (when there are that many shapes), so that a cluster's slots all get work."""


def batches(
    items: Sequence[T], *, max_per_task: int | None = None, min_tasks: int | None = None
) -> list[list[T]]:
    """`items` cut into contiguous batches of equal size (the last one shorter): ceil(n / min_tasks) items each,
    at least 1 and at most `max_per_task` (defaults: `MIN_TASKS`, `MAX_PER_TASK`, read at each call).
    Concatenated, the batches are `items` in order."""
    if not items:
        return []
    max_per_task = MAX_PER_TASK if max_per_task is None else max_per_task
    min_tasks = MIN_TASKS if min_tasks is None else min_tasks
    size = max(1, min(max_per_task, math.ceil(len(items) / min_tasks)))
    return [list(items[i : i + size]) for i in range(0, len(items), size)]


def batch_label(batch: Sequence[T], name: Callable[[T], str]) -> str:
    """A task's label in progress and error messages: "first" or "first .. last (n shapes)"."""
    if len(batch) == 1:
        return name(batch[0])
    return f"{name(batch[0])} .. {name(batch[-1])} ({len(batch)} shapes)"


def part_dir(out: str | os.PathLike, index: int | None = None) -> Path:
    """OUT/.parts (index None) or OUT/.parts/<index>: the folder task `index` writes its partial results into."""
    root = Path(out) / PARTS
    return root if index is None else root / f"{index:06d}"


def task_progress(bar: Any) -> Callable[[Any], None]:
    """An `on_progress` callback for an executor's `map` that shows tasks done / running / failed on a tqdm bar
    (whose total is the number of tasks)."""

    def update(progress: Any) -> None:
        bar.n = progress.done + progress.failed
        bar.set_postfix(running=progress.running, failed=progress.failed, refresh=False)
        bar.refresh()

    return update
