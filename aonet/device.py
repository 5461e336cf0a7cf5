"""Device selection shared by training, generation and reconstruction: cuda > mps > cpu, logged, never a
silent fallback when a device was asked for explicitly."""

from __future__ import annotations

import ctypes
import logging
import os
import sys

import torch

from aonet.errors import AonetError

log = logging.getLogger("aonet")


def mps_available() -> bool:
    return getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()


def select_device(device: str | torch.device | None = None) -> torch.device:
    """The torch device to run on: None / "auto" picks cuda, then mps, then cpu, and logs the choice.

    Raises:
        AonetError: an explicitly requested device that is not available (no silent fallback to the CPU).
    """
    if device is None or str(device) == "auto":
        if torch.cuda.is_available():
            chosen, why = torch.device("cuda"), torch.cuda.get_device_name(0)
        elif mps_available():
            chosen, why = torch.device("mps"), "Apple GPU"
        else:
            chosen, why = torch.device("cpu"), f"no CUDA or MPS device; {torch.get_num_threads()} threads"
        log.info("aonet: using device %s (%s)", chosen, why)
        return chosen
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise AonetError(f"unknown device {device!r} ({exc})") from None
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise AonetError(
            f"device {device!r} requested but CUDA is not available (use --device cpu explicitly)"
        )
    if chosen.type == "cuda" and chosen.index is not None and chosen.index >= torch.cuda.device_count():
        raise AonetError(
            f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist"
        )
    if chosen.type == "mps" and not mps_available():
        raise AonetError(f"device {device!r} requested but MPS is not available")
    log.info("aonet: using device %s (requested)", chosen)
    return chosen


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work so timings are real (no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "mps":
        torch.mps.synchronize()


def fast_bf16(device: torch.device | str) -> bool:
    """Whether bfloat16 matrix products are markedly faster than float32 here: a CUDA GPU with bf16 support, or
    a CPU with AMX tiles (Intel Sapphire Rapids and later). MPS and older CPUs: False."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        amx = getattr(
            torch.cpu, "_is_amx_tile_supported", None
        )  # private in torch 2.x; absent -> assume no AMX
        return bool(amx is not None and amx())
    return False


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the OS at once.

    PyTorch's CPU allocator calls malloc/free for every tensor, and glibc serves each large block (from 32 MiB,
    e.g. one bf16 activation of the decoder at batch 32 x 2048 points x 256 channels) with fresh mmap pages: the
    first touch of every page is a page fault, a sizeable part of a decoder training step on a CPU
    (BENCHMARKS.md, train_speed). After this call (M_MMAP_MAX = 0, trim threshold 2 GiB, top pad 256 MiB)
    large blocks come from the heap and freed ones are reused. Process-wide and cheap to call again; it cannot
    be undone, and the process keeps its peak heap until it exits. Linux with glibc only: returns False,
    changing nothing, elsewhere or when the environment sets AONET_KEEP_FREED_MEMORY=0.

    Nothing in the library calls it implicitly except training on a CPU device, and only as its config asks:
    `train.keep_freed_memory` (default True, recorded in the run's train_config.json; summary.json says whether
    it took effect as "allocator_tuned").
    """
    if os.environ.get("AONET_KEEP_FREED_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return False
    m_trim_threshold, m_top_pad, m_mmap_max = -1, -2, -4  # <malloc.h>
    settings = ((m_mmap_max, 0), (m_trim_threshold, 2**31 - 1), (m_top_pad, 256 << 20))
    return all(mallopt(option, value) == 1 for option, value in settings)
