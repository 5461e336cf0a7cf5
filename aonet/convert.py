"""Convert between official ONet image-model checkpoints (`torch.save({'model': state_dict, ...})`) and aonet.

ONet's decoder uses Conv1d(k=1) (weights (out, in, 1)); ours uses Linear (weights (out, in)). Its CBN layers
are `block{i}.bn_{j}.conv_gamma|conv_beta` (or `fc_gamma|fc_beta`, Linear, in the legacy pretrained model);
ours are `blocks.{i}.norm_{j}.gamma|beta`. The encoder keys (`encoder.features.*`, `encoder.fc.*`) match as
they are. One key table (`KEY_MAP`) serves both directions: `convert_onet` imports (a .pt file is read with
`torch.load(weights_only=True)`: a pickle that would run code is refused) and `export_onet` writes a no-attention
CBN run back in ONet's format, so that `onet_to_aonet_state(aonet_to_onet_state(s))` is `s` bit for bit.
"""

from __future__ import annotations

import io
import os
import pickle
import pickletools
import re
import zipfile
from pathlib import Path

import torch

from aonet.errors import AonetError

KEY_MAP: tuple[tuple[str, str], ...] = (
    ("decoder.block{i}.", "decoder.blocks.{i}."),
    (".bn_{i}.", ".norm_{i}."),
    ("decoder.bn.", "decoder.norm."),
    (".conv_gamma.", ".gamma."),
    (".conv_beta.", ".beta."),
)
"""(ONet key fragment, aonet key fragment) of decoder keys, applied in order; `{i}` stands for a number and a
fragment starting with "decoder." only matches at the start of a key. Import runs it left to right, export
right to left."""

LEGACY_KEY_MAP: tuple[tuple[str, str], ...] = ((".fc_gamma.", ".gamma."), (".fc_beta.", ".beta."))
"""Import only: the Linear gamma/beta of ONet's legacy pretrained model (`CBatchNorm1d_legacy`)."""


def _pattern(fragment: str) -> str:
    """A KEY_MAP fragment as a regular expression ({i} -> a captured number)."""
    regex = re.escape(fragment).replace(r"\{i\}", r"(\d+)")
    return "^" + regex if fragment.startswith("decoder.") else regex


def _template(fragment: str) -> str:
    """A KEY_MAP fragment as a re.sub replacement ({i} -> the captured number)."""
    return fragment.replace("{i}", r"\g<1>")


def _rename(key: str, pairs: tuple[tuple[str, str], ...], *, to_aonet: bool) -> str:
    if not key.startswith("decoder."):
        return key
    for onet, ours in pairs if to_aonet else reversed(pairs):
        source, target = (onet, ours) if to_aonet else (ours, onet)
        key = re.sub(_pattern(source), _template(target), key)
    return key


def _map_key(key: str) -> str:
    """ONet state-dict key -> aonet key."""
    return _rename(_rename(key, LEGACY_KEY_MAP, to_aonet=True), KEY_MAP, to_aonet=True)


def _onet_key(key: str) -> str:
    """aonet state-dict key -> ONet key (`DecoderCBatchNorm` with Conv1d gamma/beta, as ONet trains today)."""
    return _rename(key, KEY_MAP, to_aonet=False)


def onet_to_aonet_state(onet_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename ONet keys and drop the trailing kernel dimension of Conv1d(k=1) weights."""
    out = {}
    for key, value in onet_state.items():
        if (
            isinstance(value, torch.Tensor)
            and key.startswith("decoder.")
            and value.ndim == 3
            and value.shape[-1] == 1
        ):
            value = value[..., 0]
        out[_map_key(key)] = value
    return out


def aonet_to_onet_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The inverse of `onet_to_aonet_state` for a non-legacy model: ONet keys, Linear weights (out, in) of the
    decoder as Conv1d(k=1) weights (out, in, 1). Tensors are detached contiguous CPU copies."""
    out = {}
    for key, value in state.items():
        value = value.detach().to("cpu", copy=True).contiguous()
        if key.startswith("decoder.") and value.ndim == 2:
            value = value[..., None].contiguous()
        out[_onet_key(key)] = value
    return out


_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # first pickle of torch.save's legacy format


def _damage(path: Path) -> str | None:
    """Why a .pt file is incomplete, judged from its structure without unpickling anything; None if it looks whole.

    The zip format (torch >= 1.6) must have its central directory and matching CRCs. The legacy format (ONet's
    release) starts with five pickles (magic number, protocol, system info, the object, storage keys), each of
    which must run to its STOP opcode; any other file must be one complete pickle (`pickletools` only parses,
    it executes nothing).
    """
    with path.open("rb") as f:
        head = f.read(4)
    if head == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as archive:
                bad = archive.testzip()
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            return f"incomplete zip archive: {exc}"
        return f"CRC mismatch in {bad}" if bad is not None else None
    with path.open("rb") as f:
        try:
            first = [arg for _op, arg, _pos in pickletools.genops(f)]
            if _LEGACY_MAGIC in first:  # torch's legacy format: four more pickles follow
                for _ in range(4):
                    for _op in pickletools.genops(f):
                        pass
        except (
            Exception
        ) as exc:  # ValueError("pickle exhausted before seeing STOP"), truncated arguments, ...
            return f"its pickled header ends early at byte {f.tell()} of {path.stat().st_size} ({exc})"
    return None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def read_onet_checkpoint(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The model state dict of an ONet .pt checkpoint, loaded without executing pickled code.

    Raises:
        FileNotFoundError: no such file. AonetError: a truncated or corrupt file (said so), or one holding
        pickled objects other than tensors (refused).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        damage = _damage(path)
        if damage is not None:  # a cut-off global name reads like a disallowed one: say what really happened
            raise AonetError(f"{path}: truncated or corrupt file ({damage})") from None
        raise AonetError(
            f"{path}: refused: the file contains pickled objects other than tensors ({_first_line(exc)})"
        ) from None
    except Exception as exc:
        damage = _damage(path)
        reason = damage if damage is not None else f"{type(exc).__name__}: {_first_line(exc)}"
        raise AonetError(
            f"{path}: truncated or corrupt file, not a readable PyTorch checkpoint ({reason})"
        ) from None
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
        lines = [
            f"{path}: does not match the ONet image model ({len(missing)} missing, {len(unexpected)} unexpected keys)"
        ]
        lines += [f"  missing: {k}" for k in missing[:20]] + (["  ..."] if len(missing) > 20 else [])
        lines += [f"  unexpected: {k}" for k in unexpected[:20]] + (["  ..."] if len(unexpected) > 20 else [])
        raise AonetError("\n".join(lines))
    bad = [
        f"  {k}: {tuple(state[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if state[k].shape != v.shape
    ]
    if bad:
        raise AonetError(f"{path}: shape mismatch:\n" + "\n".join(bad))
    model.load_state_dict(state, strict=True)
    model.eval()
    save_model(model, out_dir)
    return model


def onet_incompatibility(config) -> str | None:
    """Why a model with this ModelConfig cannot be an ONet image checkpoint, or None if it can.

    ONet's image OccupancyNetwork is a plain ResNet-18 (`Resnet18`, use_linear=True) and `DecoderCBatchNorm`
    (5 blocks, batch-norm CBN, z_dim 0); c_dim and the decoder width are ONet config settings.
    """
    if config.decoder != "onet":
        return f"its decoder is {config.decoder!r}; ONet's image model has DecoderCBatchNorm ('onet')"
    if config.attention_layers:
        layers = ", ".join(str(i) for i in config.attention_layers)
        return f"it has self-attention after ResNet layer(s) {layers}, which ONet's ResNet-18 encoder cannot hold"
    if config.decoder_norm != "cbn":
        return f"its decoder uses {config.decoder_norm!r} normalisation; ONet's DecoderCBatchNorm uses batch norm (cbn)"
    if config.encoder_width != 64 or tuple(config.encoder_blocks) != (2, 2, 2, 2):
        return (
            f"its encoder is not ResNet-18 (width {config.encoder_width}, blocks "
            f"{tuple(config.encoder_blocks)}; ONet's is width 64, blocks (2, 2, 2, 2))"
        )
    if config.n_blocks != 5:
        return f"its decoder has {config.n_blocks} blocks; ONet's DecoderCBatchNorm has 5"
    return None


def export_onet(run: str | os.PathLike, out_path: str | os.PathLike) -> dict[str, int]:
    """Write a no-attention CBN run as an ONet checkpoint: `{'model': state_dict}` with ONet's key names and
    Conv1d(k=1) decoder weights, loadable with `strict=True` into ONet's image OccupancyNetwork (`Resnet18`
    encoder with use_linear=True, `DecoderCBatchNorm`, z_dim 0) with the run's c_dim and hidden size.

    Args:
        run: run directory or weights file (`aonet.load_model`).
        out_path: the .pt file to write (atomically; its folder is created).

    Returns:
        {"tensors", "parameters", "c_dim", "hidden_size", "img_size"} of the exported model (img_size: the input
        side the run was trained at, ONet's `data.img_size`).

    Raises:
        AonetError: a run ONet cannot hold (attention, AdaIN, another backbone or depth; one line saying why),
            or `out_path` is a folder.
        FileNotFoundError: no such run.
    """
    from aonet.checkpoint import load_model, read_config
    from aonet.fileio import atomic_write_bytes

    model = load_model(run, device="cpu")
    img_size = read_config(run).data.img_size
    reason = onet_incompatibility(model.config)
    if reason:
        raise AonetError(f"{run}: cannot export to ONet: {reason}")
    out_path = Path(out_path)
    if out_path.is_dir():
        raise AonetError(
            f"{out_path}: is a folder; give the .pt file to write (e.g. {out_path}/model_best.pt)"
        )
    state = aonet_to_onet_state(model.state_dict())
    buffer = io.BytesIO()
    torch.save({"model": state}, buffer)
    atomic_write_bytes(out_path, buffer.getvalue())
    return {
        "tensors": len(state),
        "parameters": sum(p.numel() for p in model.parameters()),
        "c_dim": model.config.c_dim,
        "hidden_size": model.config.hidden_size,
        "img_size": img_size,
    }
