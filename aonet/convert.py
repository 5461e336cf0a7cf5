"""Import official ONet image-model checkpoints (`torch.save({'model': state_dict, ...})`) into aonet.

ONet's decoder uses Conv1d(k=1) (weights (out, in, 1)); ours uses Linear (weights (out, in)). Its CBN layers
are `block{i}.bn_{j}.conv_gamma|conv_beta` (or `fc_gamma|fc_beta`, Linear, in the legacy pretrained model);
ours are `blocks.{i}.norm_{j}.gamma|beta`. The encoder keys (`encoder.features.*`, `encoder.fc.*`) match as
they are. The .pt file is read with `torch.load(weights_only=True)`: a pickle that would run code is refused.
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import torch

from aonet.errors import AonetError

_BLOCK = re.compile(r"^decoder\.block(\d+)\.")
_NORM = re.compile(r"\.bn_(\d)\.")


def _map_key(key: str) -> str:
    """ONet state-dict key -> aonet key."""
    if not key.startswith("decoder."):
        return key
    key = _BLOCK.sub(lambda m: f"decoder.blocks.{m.group(1)}.", key)
    key = _NORM.sub(lambda m: f".norm_{m.group(1)}.", key)
    key = re.sub(r"^decoder\.bn\.", "decoder.norm.", key)
    key = re.sub(r"\.(conv|fc)_gamma\.", ".gamma.", key)
    key = re.sub(r"\.(conv|fc)_beta\.", ".beta.", key)
    return key


def onet_to_aonet_state(onet_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename ONet keys and drop the trailing kernel dimension of Conv1d(k=1) weights."""
    out = {}
    for key, value in onet_state.items():
        if isinstance(value, torch.Tensor) and key.startswith("decoder.") and value.ndim == 3 and value.shape[-1] == 1:
            value = value[..., 0]
        out[_map_key(key)] = value
    return out


def read_onet_checkpoint(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The model state dict of an ONet .pt checkpoint, loaded without executing pickled code."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unsupported pickle content"
        raise AonetError(f"{path}: refused: the file contains pickled objects other than tensors ({first})") from None
    except Exception as exc:
        raise AonetError(f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__}: {exc})") from None
    state = obj.get("model", obj) if isinstance(obj, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise AonetError(f"{path}: expected {{'model': state_dict}} of tensors (an ONet checkpoint)")
    return state


def convert_onet(path: str | os.PathLike, out_dir: str | os.PathLike):
    """Convert an ONet image checkpoint into an aonet run directory holding the no-attention model.

    Returns:
        The loaded OccupancyNetwork (eval mode); `out_dir` gets model.safetensors + config.json.

    Raises:
        AonetError: missing or unexpected keys (listed), or shape mismatches.
    """
    from aonet.checkpoint import save_model
    from aonet.config import ModelConfig
    from aonet.models import build_model

    state = onet_to_aonet_state(read_onet_checkpoint(path))
    if "encoder.fc.weight" not in state:
        raise AonetError(f"{path}: no encoder.fc.weight: not an ONet image (ResNet-18) model")
    c_dim = state["encoder.fc.weight"].shape[0]
    hidden = state["decoder.fc_p.weight"].shape[0] if "decoder.fc_p.weight" in state else 256
    cfg = ModelConfig(c_dim=c_dim, hidden_size=hidden, n_blocks=5)  # ONet's image model: always 5 blocks
    model = build_model(cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        lines = [f"{path}: does not match the ONet image model ({len(missing)} missing, {len(unexpected)} unexpected keys)"]
        lines += [f"  missing: {k}" for k in missing[:20]] + (["  ..."] if len(missing) > 20 else [])
        lines += [f"  unexpected: {k}" for k in unexpected[:20]] + (["  ..."] if len(unexpected) > 20 else [])
        raise AonetError("\n".join(lines))
    bad = [f"  {k}: {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in expected.items() if state[k].shape != v.shape]
    if bad:
        raise AonetError(f"{path}: shape mismatch:\n" + "\n".join(bad))
    model.load_state_dict(state, strict=True)
    model.eval()
    save_model(model, out_dir)
    return model
