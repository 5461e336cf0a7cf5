"""Safe, atomic checkpoints: safetensors weights + JSON config, and resumable training state.

A run directory holds `config.json` (the resolved Config) and `model.safetensors` (weights, with the config
also embedded in the file's metadata, so a single file is self-describing). Training checkpoints
(`save_checkpoint`) put model weights, optimizer tensors and RNG states in one safetensors file and the
non-tensor state in its JSON metadata. Every file is written to a temporary name, fsynced and renamed, so a
crash never leaves a half-written checkpoint. Nothing here unpickles: loading cannot execute code.
"""

from __future__ import annotations

import json
import os
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from aonet.config import Config, ModelConfig, config_from_dict, config_to_dict
from aonet.errors import AonetError
from aonet.fileio import atomic_write_bytes, atomic_write_json

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
FORMAT = "aonet-checkpoint-v1"


def _read_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and metadata of a safetensors file; AonetError naming the file if it is not one."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    try:
        tensors = st_load(data)
        header_len = int.from_bytes(data[:8], "little")
        header = json.loads(data[8 : 8 + header_len])
    except (SafetensorError, ValueError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AonetError(f"{path}: not a valid safetensors checkpoint ({exc})") from None
    return tensors, header.get("__metadata__", {}) or {}


def _config_from_meta(meta: dict[str, str], path: Path) -> Config:
    try:
        return config_from_dict(json.loads(meta["config"]))
    except json.JSONDecodeError as exc:
        raise AonetError(f"{path}: corrupt config in the checkpoint metadata ({exc})") from None


def _model_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Model weights of a file: training checkpoints keep them under "model/", model files at the top level."""
    if any(k.startswith("model/") for k in tensors):
        return {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    return tensors


# ------------------------------------------------------------------------------------------- model files


def save_model(model: torch.nn.Module, run_dir: str | os.PathLike, config: Config | None = None) -> Path:
    """Write `run_dir/model.safetensors` and `run_dir/config.json`; returns the weights path.

    Args:
        model: an OccupancyNetwork (its `.config` ModelConfig is saved) or any module plus `config`.
        config: the full Config to save; defaults to a Config around `model.config`.
    """
    run_dir = Path(run_dir)
    if config is None:
        model_cfg = getattr(model, "config", None)
        if not isinstance(model_cfg, ModelConfig):
            raise AonetError("save_model: the model has no ModelConfig; pass config=")
        config = Config(model=model_cfg)
    cfg_dict = config_to_dict(config)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "config": json.dumps(cfg_dict)}
    atomic_write_bytes(run_dir / MODEL_FILE, st_save(state, metadata=meta))
    atomic_write_json(run_dir / CONFIG_FILE, cfg_dict)
    return run_dir / MODEL_FILE


def _resolve_weights(path: Path) -> Path:
    if path.is_dir():
        if (path / MODEL_FILE).is_file():
            return path / MODEL_FILE
        raise FileNotFoundError(f"{path}: no {MODEL_FILE} in this run directory")
    return path


def _read_metadata(path: Path) -> dict[str, str]:
    """The JSON metadata of a safetensors file, reading only its header."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        with path.open("rb") as f:
            header_len = int.from_bytes(f.read(8), "little")
            if not 0 < header_len <= path.stat().st_size - 8:
                raise ValueError(f"header length {header_len}")
            header = json.loads(f.read(header_len))
        return header.get("__metadata__", {}) or {}
    except (ValueError, UnicodeDecodeError, AttributeError) as exc:
        raise AonetError(f"{path}: not a valid safetensors checkpoint ({exc})") from None


def _check_config_file(weights: Path, embedded: Config) -> None:
    """Refuse a run whose config.json was edited: the config embedded in the weights is the one they were made
    with and the one aonet uses, so a config.json that says otherwise would be silently ignored.

    Raises:
        AonetError: naming config.json and every field that differs (both values).
    """
    cfg_file = weights.parent / CONFIG_FILE
    if weights.name != MODEL_FILE or not cfg_file.is_file():
        return
    try:
        edited = config_to_dict(config_from_dict(json.loads(cfg_file.read_text())))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AonetError(
            f"{cfg_file}: not valid JSON ({exc}); {weights.name} holds the run's config, so the "
            f"file can be deleted or restored"
        ) from None
    except AonetError as exc:
        raise AonetError(f"{cfg_file}: {exc}") from None

    def diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
        out = []
        for key in sorted(set(a) | set(b)):
            va, vb = a.get(key), b.get(key)
            if isinstance(va, dict) and isinstance(vb, dict):
                out += diff(va, vb, f"{prefix}{key}.")
            elif va != vb:
                out.append(f"{prefix}{key} (config.json {vb!r}, weights {va!r})")
        return out

    changed = diff(config_to_dict(embedded), edited)
    if changed:
        raise AonetError(
            f"{cfg_file} differs from the config embedded in {weights.name}: {'; '.join(changed)}. The weights "
            "were made with their embedded config and aonet always uses it, so edits to config.json have no "
            "effect: restore it (or delete it), and use command options (e.g. --threshold) for per-run choices"
        )


def _check_finite(weights: Path, state: dict[str, torch.Tensor]) -> None:
    """Refuse weights holding NaN or inf: every mesh from them would be empty, for no visible reason."""
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise AonetError(
            f"{weights}: {len(bad)} of {len(state)} weight tensors contain NaN or inf ({', '.join(bad[:3])}"
            f"{' ...' if len(bad) > 3 else ''}): the model is unusable (did its training diverge? use an earlier "
            "checkpoint)"
        )


def read_config(path: str | os.PathLike) -> Config:
    """The Config stored with a run directory or weights file: the file's embedded config, else the
    config.json beside it (the same lookup as `load_model`).

    Raises:
        AonetError: also when a config.json beside a model.safetensors differs from its embedded config.
    """
    weights = _resolve_weights(Path(path))
    meta = _read_metadata(weights)
    if "config" in meta:
        cfg = _config_from_meta(meta, weights)
        _check_config_file(weights, cfg)
        return cfg
    cfg_file = weights.parent / CONFIG_FILE
    if not cfg_file.is_file():
        raise AonetError(f"{weights}: no config in its metadata and no {CONFIG_FILE} beside it")
    try:
        return config_from_dict(json.loads(cfg_file.read_text()))
    except json.JSONDecodeError as exc:
        raise AonetError(f"{cfg_file}: not valid JSON ({exc})") from None


def load_model(path: str | os.PathLike, device: str | torch.device | None = None):
    """Load an OccupancyNetwork from a run directory (or a weights file), in eval mode.

    Raises:
        FileNotFoundError: no such run directory / file.
        AonetError: the file is not a valid checkpoint, does not match its config, holds NaN/inf weights, or
            the config.json beside it was edited (differs from the embedded config).
    """
    path = Path(path)
    weights = _resolve_weights(path)
    tensors, meta = _read_safetensors(weights)
    cfg = read_config(weights)  # the file's own config first (and config.json beside it must agree)
    cfg.model.pretrained = None  # weights come from the file
    _check_finite(weights, _model_tensors(tensors))
    model = build_loaded_model(cfg.model, _model_tensors(tensors), name=str(weights))
    model.eval()
    return model.to(device) if device is not None else model


def build_loaded_model(cfg: ModelConfig, state: dict[str, torch.Tensor], *, name: str = "weights"):
    """An OccupancyNetwork of `cfg` holding exactly `state`, without initialising weights that `state` replaces.

    The modules are built on the meta device (no memory, no random init of weights that loading replaces),
    the loaded tensors are assigned in place of the meta ones (`load_state_dict(assign=True)`, strict), and the
    non-persistent buffers (the encoder's ImageNet mean/std) are recreated. Same state dict and outputs as
    `build_model(cfg)` followed by `load_state_dict(state)` (tests/test_threads.py checks it).

    Raises:
        AonetError: `state` does not match `cfg` (missing / unexpected keys, wrong shapes), naming `name`.
    """
    from aonet.models import build_model

    with torch.device("meta"):
        model = build_model(cfg)
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as exc:
        raise AonetError(f"{name}: weights do not match the saved config: {exc}") from None
    model.encoder.reset_constants()
    left = [k for k, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:  # a tensor that is neither in the state dict nor recreated above
        raise AonetError(f"{name}: weights do not cover {', '.join(left)}")
    return model


# ------------------------------------------------------------------------------------------- training state


@dataclass
class TrainingCheckpoint:
    """Everything needed to resume training."""

    model_state: dict[str, torch.Tensor]
    config: Config
    optimizer_state: dict[str, Any] | None = None
    scaler_state: dict[str, Any] | None = None
    train_state: dict[str, Any] = field(default_factory=dict)
    rng_state: dict[str, Any] | None = None


def rng_state() -> dict[str, Any]:
    """Python, NumPy, torch CPU (and CUDA) RNG states."""
    py_version, py_state, py_gauss = random.getstate()
    np_state = np.random.get_state()
    state = {
        "python": [py_version, list(py_state), py_gauss],
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of `rng_state`."""
    version, py_state, gauss = state["python"]
    random.setstate((version, tuple(py_state), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _split_tensors(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """Replace every tensor in a nested dict/list by {"__tensor__": key}, collecting tensors by key."""
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().cpu().contiguous()
        return {"__tensor__": prefix}
    if isinstance(obj, dict):
        return {str(k): _split_tensors(v, f"{prefix}.{k}", tensors) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_split_tensors(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]
    return obj


def _join_tensors(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__tensor__"}:
            return tensors[obj["__tensor__"]]
        return {k: _join_tensors(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join_tensors(v, tensors) for v in obj]
    return obj


def _int_keys(state: dict[str, Any]) -> dict[Any, Any]:
    """Optimizer state dicts key per-parameter state by int; JSON made them strings."""
    return {int(k) if isinstance(k, str) and k.isdigit() else k: v for k, v in state.items()}


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: torch.nn.Module,
    config: Config,
    optimizer: torch.optim.Optimizer | None = None,
    scaler: Any | None = None,
    train_state: dict[str, Any] | None = None,
    include_rng: bool = True,
) -> Path:
    """Write a resumable training checkpoint to one safetensors file, atomically.

    Args:
        path: target file (e.g. run/checkpoints/latest.safetensors).
        model: its state dict is stored under "model/".
        config: the full Config (stored in the metadata).
        optimizer, scaler: their state dicts (tensors in the file, the rest in JSON metadata).
        train_state: JSON-serialisable scalars (step, best metric, ...); tensors are allowed too.
        include_rng: also store Python / NumPy / torch RNG states.
    """
    model = getattr(model, "module", model)  # unwrap DDP
    model = getattr(model, "_orig_mod", model)  # unwrap torch.compile
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    extra = {
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scaler": scaler.state_dict() if scaler is not None and scaler.is_enabled() else None,
        "train_state": train_state or {},
        "rng": rng_state() if include_rng else None,
    }
    skeleton = _split_tensors(extra, "state", tensors)
    meta = {"format": FORMAT, "config": json.dumps(config_to_dict(config)), "state": json.dumps(skeleton)}
    path = Path(path)
    atomic_write_bytes(path, st_save(tensors, metadata=meta))
    return path


def load_checkpoint(path: str | os.PathLike) -> TrainingCheckpoint:
    """Read a checkpoint written by `save_checkpoint` (or a model file from `save_model`)."""
    path = _resolve_weights(Path(path))
    tensors, meta = _read_safetensors(path)
    if meta.get("format") != FORMAT or "config" not in meta:
        raise AonetError(f"{path}: not an aonet checkpoint (missing format/config metadata)")
    config = _config_from_meta(meta, path)
    try:
        extra = _join_tensors(json.loads(meta.get("state", "{}")), tensors)
    except (json.JSONDecodeError, KeyError) as exc:
        raise AonetError(f"{path}: corrupt checkpoint metadata ({exc})") from None
    model_state = _model_tensors(tensors)
    optimizer_state = extra.get("optimizer")
    if optimizer_state is not None:
        optimizer_state["state"] = _int_keys(optimizer_state.get("state", {}))
    return TrainingCheckpoint(
        model_state=model_state,
        config=config,
        optimizer_state=optimizer_state,
        scaler_state=extra.get("scaler"),
        train_state=extra.get("train_state", {}),
        rng_state=extra.get("rng"),
    )
