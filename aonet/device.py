"""Device selection shared by training, generation and reconstruction: cuda > mps > cpu, logged, never a
silent fallback when a device was asked for explicitly."""

from __future__ import annotations

import logging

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
        raise AonetError(f"device {device!r} requested but CUDA is not available (use --device cpu explicitly)")
    if chosen.type == "cuda" and chosen.index is not None and chosen.index >= torch.cuda.device_count():
        raise AonetError(f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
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
        amx = getattr(torch.cpu, "_is_amx_tile_supported", None)  # private in torch 2.x; absent -> assume no AMX
        return bool(amx is not None and amx())
    return False
