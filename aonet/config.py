"""Typed configuration: dataclasses per component and named presets composed with "+".

`get_config("paper+attn12")` starts from ONet's defaults, applies the `paper` training preset, then the
`attn12` model variant. Any field can be overridden with dotted `section.field=value` strings
(`apply_overrides(cfg, ["train.lr=1e-3", "model.attention_layers=1,2"])`). The resolved config is saved as
JSON beside the weights and rebuilds the model exactly (`config_from_dict(json.load(...))`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

from aonet.errors import AonetError


@dataclass
class ModelConfig:
    """Architecture of an OccupancyNetwork (ONet image model with optional self-attention)."""

    c_dim: int = 256
    """Size of the image code c produced by the encoder."""
    decoder: str = "onet"
    """Name of the decoder builder in `aonet.models.DECODERS`; "onet" = ONet's conditional ResNet decoder
    (`DecoderCBatchNorm`), configured by hidden_size, n_blocks and decoder_norm; "xattn" = the same with
    cross-attention from the points to image tokens (`aonet.models.xattn`, the xattn_* fields)."""
    hidden_size: int = 256
    """Width of the decoder's ResNet blocks."""
    n_blocks: int = 5
    """Number of conditional ResNet blocks in the decoder."""
    decoder_norm: Literal["cbn", "adain"] = "cbn"
    """`cbn`: conditional batch norm (ONet); `adain`: per-sample instance statistics over the points."""
    attention_layers: tuple[int, ...] = ()
    """ResNet layers (subset of 1..4) followed by a SAGAN self-attention block; () = plain ONet."""
    attention_form: Literal["sagan", "paper"] = "sagan"
    """`sagan`: value C->C (SAGAN / the authors' code); `paper`: value C->C/k then W_v C/k->C (paper Eq. 3)."""
    attention_reduction: int = 8
    """k: query/key (and, for the `paper` form, value) use C/k channels."""
    encoder_width: int = 64
    """Channels of ResNet stem/layer1 (64 = torchvision ResNet-18); layers 2-4 double it."""
    encoder_blocks: tuple[int, int, int, int] = (2, 2, 2, 2)
    """BasicBlocks per ResNet layer ((2,2,2,2) = ResNet-18)."""
    xattn_layers: tuple[int, ...] = (3, 4)
    """`xattn` decoder: ResNet layers (subset of 1..4) whose feature maps are its image tokens."""
    xattn_dim: int = 128
    """`xattn` decoder: width of the image tokens and of the attended feature."""
    xattn_heads: int = 4
    """`xattn` decoder: attention heads (must divide xattn_dim)."""
    pretrained: str | None = None
    """Encoder initialisation: None (random), a local torchvision ResNet-18 state-dict file, or
    "imagenet" (torchvision's weights; downloads once if not cached — never used by tests)."""


@dataclass
class DataConfig:
    """Where the training data is and how samples are drawn from it."""

    root: str = "data/synthetic"
    """Dataset root in ONet's layout (metadata.yaml, <synset>/<model>/...)."""
    categories: tuple[str, ...] = ()
    """Category names or synset ids; () = all categories present."""
    img_size: int = 224
    """Input image side in pixels (ONet resizes the 137 px renders to 224)."""
    n_points: int = 2048
    """Occupancy points sampled (with replacement) per shape per step."""
    workers: int = 2
    """DataLoader worker processes."""
    cache_mb: float = 0.0
    """Keep the files read in memory up to this many MiB per process (`ShapeNetDataset` cache_mb; 0 = none):
    for a set that fits (the quickstart's), every epoch after the first reads nothing from disk."""
    train_split: str = "train"
    val_split: str = "val"


@dataclass
class TrainConfig:
    """Optimisation, validation and checkpointing."""

    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 64
    max_steps: int = 300_000
    """Stop after this many optimizer steps."""
    max_time: float = 0.0
    """Stop after this many seconds of training (0 = no limit)."""
    validate_every: int = 2000
    checkpoint_every: int = 1000
    """Write the resumable `latest` checkpoint every this many steps."""
    log_every: int = 50
    select_metric: Literal["iou", "loss"] = "iou"
    """Which validation metric picks the best checkpoint (`iou`: ONet, `loss`: the paper)."""
    threshold: float = 0.2
    """Occupancy probability threshold tau for validation IoU and mesh extraction."""
    val_batch_size: int = 16
    val_points: int = 100_000
    """Points per shape for validation IoU (all of points.npz in ONet)."""
    seed: int = 0
    amp: Literal["none", "bf16", "fp16"] = "none"
    """Autocast precision: bf16 on CPU/CUDA, fp16 (with a grad scaler) on CUDA only."""
    compile: bool = False
    """Wrap the model in torch.compile (opt-in)."""
    device: str = "auto"
    """"auto" (cuda > mps > cpu), or any torch device string."""
    lr_schedule: Literal["constant", "cosine", "step"] = "constant"
    """Learning rate after the warmup: `constant` (ONet and the paper), `cosine` (from `lr` down to
    `lr * lr_decay` over `lr_decay_steps` steps, then held) or `step` (times `lr_decay` every `lr_decay_steps`)."""
    lr_warmup_steps: int = 0
    """Linear warmup: step s < lr_warmup_steps uses lr * (s + 1) / lr_warmup_steps (0 = none)."""
    lr_decay_steps: int = 0
    """`cosine`: length of the decay after the warmup; `step`: steps between decays (needed by both)."""
    lr_decay: float = 0.1
    """`cosine`: final factor of lr; `step`: factor per decay; unused by `constant`."""
    grad_clip: float = 0.0
    """Clip the global L2 norm of the gradient to this value before each step (0 = off, as ONet)."""
    channels_last: bool = False
    """Run the image encoder in channels-last memory format (faster with bf16 on CPU; conv kernels differ)."""
    sync_bn: bool = True
    """Under DDP, take BatchNorm statistics over the global batch (`aonet.training.distributed`)."""
    tensorboard: bool = True
    """Write TensorBoard scalars and prediction images to `<run>/tb` (rank 0)."""
    n_render: int = 4
    """Validation shapes drawn into the TensorBoard prediction grid (0 = none)."""
    keep_freed_memory: bool = True
    """On a CPU device, set glibc's malloc to keep freed memory for reuse (`aonet.device.keep_freed_memory`):
    process-wide and not undone after training; no effect on results, on GPUs or off glibc."""


@dataclass
class Config:
    """A complete experiment: model + data + training."""

    name: str = "onet"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# --------------------------------------------------------------------------------------------- ranges


@dataclass(frozen=True)
class Range:
    """The allowed values of one numeric config field (each item of a tuple field): lo..hi, either end open or
    missing. `lo` and `hi` may be functions of the field's section (a bound that depends on another field)."""

    lo: float | Callable[[Any], float | None] | None = None
    hi: float | Callable[[Any], float | None] | None = None
    lo_open: bool = False
    hi_open: bool = False
    why: str = ""

    def lower(self, section: Any) -> float | None:
        return self.lo(section) if callable(self.lo) else self.lo

    def upper(self, section: Any) -> float | None:
        return self.hi(section) if callable(self.hi) else self.hi

    def depends_on_others(self) -> bool:
        return callable(self.lo) or callable(self.hi)

    def allows(self, value: float, section: Any) -> bool:
        lo, hi = self.lower(section), self.upper(section)
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if lo is not None and (value <= lo if self.lo_open else value < lo):
            return False
        return hi is None or (value < hi if self.hi_open else value <= hi)

    def describe(self, section: Any) -> str:
        lo, hi = self.lower(section), self.upper(section)
        if lo is not None and hi is not None:
            text = f"in {'(' if self.lo_open else '['}{lo:g}, {hi:g}{')' if self.hi_open else ']'}"
        elif lo is not None:
            text = f"{'>' if self.lo_open else '>='} {lo:g}"
        else:
            text = f"{'<' if self.hi_open else '<='} {hi:g}" if hi is not None else "finite"
        return text + (f" ({self.why})" if self.why else "")


def _query_channels(model: ModelConfig) -> float | None:
    """attention_reduction k may not exceed the channels C of the first attended layer (C/k query channels)."""
    if not model.attention_layers:
        return None
    return model.encoder_width << (min(model.attention_layers) - 1)


def _decay_steps_min(train: TrainConfig) -> float:
    """lr_decay_steps may be 0 only when no schedule uses it."""
    return 0 if train.lr_schedule == "constant" else 1


RANGES: dict[str, Range] = {
    "model.c_dim": Range(1, why="size of the image code; 0 would hide the image from the decoder"),
    "model.hidden_size": Range(1, why="decoder width"),
    "model.n_blocks": Range(1, why="conditional blocks, the decoder's only path to the image code"),
    "model.attention_layers": Range(1, 4, why="ResNet layers: a subset of 1..4"),
    "model.attention_reduction": Range(1, _query_channels, why="query/key channels C/k must be at least 1"),
    "model.encoder_width": Range(1, why="ResNet stem channels"),
    "model.encoder_blocks": Range(1, why="BasicBlocks per ResNet layer"),
    "model.xattn_layers": Range(1, 4, why="ResNet layers: a subset of 1..4"),
    "model.xattn_dim": Range(1, why="token width"),
    "model.xattn_heads": Range(1, lambda model: model.xattn_dim, why="attention heads, dividing xattn_dim"),
    "data.img_size": Range(1, why="pixels"),
    "data.n_points": Range(1, why="points per shape per step"),
    "data.workers": Range(0, why="0 = load in the main process"),
    "data.cache_mb": Range(0, why="MiB of files kept in memory per process; 0 = none"),
    "train.lr": Range(0, lo_open=True),
    "train.weight_decay": Range(0),
    "train.betas": Range(0, 1, hi_open=True, why="Adam's moment decay rates"),
    "train.batch_size": Range(1),
    "train.max_steps": Range(0),
    "train.max_time": Range(0, why="seconds, 0 = no limit"),
    "train.validate_every": Range(1, why="steps"),
    "train.checkpoint_every": Range(1, why="steps"),
    "train.log_every": Range(1, why="steps"),
    "train.threshold": Range(0, 1, lo_open=True, hi_open=True, why="an occupancy probability"),
    "train.val_batch_size": Range(1),
    "train.val_points": Range(1),
    "train.seed": Range(0),
    "train.lr_warmup_steps": Range(0, why="steps, 0 = no warmup"),
    "train.lr_decay_steps": Range(_decay_steps_min, why="steps; lr_schedule cosine and step need >= 1"),
    "train.lr_decay": Range(0, 1, why="a factor of lr"),
    "train.grad_clip": Range(0, why="maximum gradient norm, 0 = off"),
    "train.n_render": Range(0, why="shapes, 0 = none"),
}
"""One rule per numeric field ("section.field" -> Range), checked by `validate_config` whenever a config is built
from presets, overridden or read from JSON. Every int/float field (and tuple of them) has an entry."""


def validate_config(cfg: Config | ModelConfig | DataConfig | TrainConfig, where: str = "") -> None:
    """Check every field of a config (or of one section) that has a rule: numeric fields against RANGES (and
    integer fields for integers), choice fields (`Literal`) against their choices. Fields set in Python bypass
    `apply_overrides`' typing, so `train` checks again here.

    Raises:
        AonetError: the first bad field, named with its value and what it must be.
    """
    if isinstance(cfg, Config):
        for name in ("model", "data", "train"):
            validate_config(getattr(cfg, name), where)
        return
    section = {ModelConfig: "model", DataConfig: "data", TrainConfig: "train"}[type(cfg)]
    hints = typing.get_type_hints(type(cfg))
    rules = [(f.name, RANGES.get(f"{section}.{f.name}")) for f in dataclasses.fields(cfg)]
    rules.sort(
        key=lambda item: item[1] is not None and item[1].depends_on_others()
    )  # bounds on other fields last
    for name, rule in rules:
        value = getattr(cfg, name)
        problem = (
            _choice_problem(value, hints[name])
            if rule is None
            else _range_problem(value, hints[name], rule, cfg)
        )
        if problem:
            key = f"{where}.{section}.{name}" if where else f"{section}.{name}"
            raise AonetError(f"{key} = {_show(value)}: must be {problem}")


def _choice_problem(value: Any, hint: Any) -> str | None:
    """What is wrong with the value of a `Literal` field (None if it is one of the choices or not a choice field)."""
    if typing.get_origin(hint) is Literal and value not in typing.get_args(hint):
        return "one of " + ", ".join(map(repr, typing.get_args(hint)))
    return None


def _range_problem(value: Any, hint: Any, rule: Range, section: Any) -> str | None:
    """What is wrong with a numeric field's value (each item of a tuple) under `rule`, or None."""
    integer = hint is int or (typing.get_origin(hint) is tuple and int in typing.get_args(hint))
    for item in value if isinstance(value, tuple) else (value,):
        if isinstance(item, bool) or not isinstance(item, (int, float)) or not rule.allows(item, section):
            return rule.describe(section)
        if integer and not isinstance(item, int):
            return "an integer " + rule.describe(section)
    return None


def _show(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else repr(value)


# --------------------------------------------------------------------------------------------- presets


def _onet(cfg: Config) -> None:
    """ONet's defaults (Mescheder et al. 2019): Adam 1e-4, batch 64, select on val IoU."""
    cfg.train.lr, cfg.train.weight_decay, cfg.train.select_metric = 1e-4, 0.0, "iou"


def _paper(cfg: Config) -> None:
    """Salvi et al. 2020: Adam 1e-3, weight decay 1e-5, 200k steps, validate every 2k, select on val loss."""
    cfg.train.lr, cfg.train.weight_decay = 1e-3, 1e-5
    cfg.train.max_steps, cfg.train.validate_every, cfg.train.select_metric = 200_000, 2000, "loss"


def _attention(*layers: int) -> Callable[[Config], None]:
    def apply(cfg: Config) -> None:
        cfg.model.attention_layers = tuple(layers)

    apply.__doc__ = f"Self-attention after ResNet layers {', '.join(map(str, layers))}."
    return apply


def _no_attention(cfg: Config) -> None:
    """No attention (plain ONet encoder)."""
    cfg.model.attention_layers = ()


def _adain(cfg: Config) -> None:
    """AdaIN instead of CBN in the decoder (the paper's normalisation ablation)."""
    cfg.model.decoder_norm = "adain"


def _xattn(cfg: Config) -> None:
    """Cross-attention from the decoder's points to the encoder's layer-3/4 tokens (`aonet.models.xattn`)."""
    cfg.model.decoder = "xattn"


def _tiny(cfg: Config) -> None:
    """Small images and widths so tests and smoke runs take seconds on a CPU."""
    cfg.model.c_dim, cfg.model.hidden_size, cfg.model.n_blocks = 32, 32, 2
    cfg.model.encoder_width, cfg.model.encoder_blocks = 8, (1, 1, 1, 1)
    cfg.data.img_size, cfg.data.n_points, cfg.data.workers = 64, 512, 0
    cfg.train.lr, cfg.train.batch_size, cfg.train.max_steps = 1e-3, 8, 200
    cfg.train.validate_every, cfg.train.checkpoint_every, cfg.train.log_every = 50, 50, 10
    cfg.train.val_batch_size, cfg.train.val_points = 8, 20_000


PRESETS: dict[str, Callable[[Config], None]] = {
    "onet": _onet,
    "paper": _paper,
    "none": _no_attention,
    "attn12": _attention(1, 2),
    "attn34": _attention(3, 4),
    "attn1234": _attention(1, 2, 3, 4),
    "adain": _adain,
    "xattn": _xattn,
    "tiny": _tiny,
}
"""Named presets. Training presets: onet, paper, tiny. Model variants: none, attn12, attn34, attn1234, adain,
xattn (composes with the encoder variants: "paper+attn34+xattn")."""

VARIANTS = ("none", "attn12", "attn34", "attn1234", "adain", "xattn")


def get_config(name: str = "onet") -> Config:
    """Resolve a preset name, or several joined by "+" and applied left to right (e.g. "paper+attn34").

    Raises:
        AonetError: an unknown preset name (the message lists the known ones).
    """
    cfg = Config()
    parts = [p.strip() for p in name.split("+") if p.strip()] or ["onet"]
    for part in parts:
        if part not in PRESETS:
            raise AonetError(f"unknown preset {part!r}; known presets: {', '.join(PRESETS)}")
        PRESETS[part](cfg)
    cfg.name = "+".join(parts)
    validate_config(cfg)
    return cfg


# --------------------------------------------------------------------------------------------- (de)serialise


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a dataclass config (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Convert a JSON or command-line value to the field's declared type, or raise AonetError."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return _coerce_optional(value, typing.get_args(hint), where)
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise AonetError(
                f"{where}: {value!r} is not one of {', '.join(map(repr, typing.get_args(hint)))}"
            )
        return value
    if origin is tuple:
        return _coerce_tuple(value, typing.get_args(hint), where)
    if hint in (bool, int, float, str):
        try:
            return _coerce_bool(value) if hint is bool else _coerce_scalar(value, hint)
        except (TypeError, ValueError):
            raise AonetError(f"{where}: cannot read {value!r} as {hint.__name__}") from None
    return value


def _coerce_optional(value: Any, args: tuple[Any, ...], where: str) -> Any:
    """`X | None`: None, "none", "null" or "" give None; anything else is read as the first other type."""
    if type(None) in args and (
        value is None or (isinstance(value, str) and value.lower() in ("none", "null", ""))
    ):
        return None
    return _coerce(value, next(a for a in args if a is not type(None)), where)


def _coerce_tuple(value: Any, args: tuple[Any, ...], where: str) -> tuple[Any, ...]:
    """A list, or a comma-separated string ("1,2" or "(1, 2)"), as a tuple of the declared item type."""
    if isinstance(value, str):
        value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
    if not isinstance(value, (list, tuple)):
        raise AonetError(f"{where}: expected a list, got {value!r}")
    out = tuple(_coerce(v, args[0] if args else str, where) for v in value)
    if args and args[-1] is not Ellipsis and len(out) != len(args):
        raise AonetError(f"{where}: expected {len(args)} values, got {len(out)}")
    return out


def _coerce_bool(value: Any) -> bool:
    """True / False from a bool, a number, or 1/0, true/false, yes/no, on/off (any case); ValueError otherwise."""
    if not isinstance(value, str):
        return bool(value)
    if value.lower() in ("1", "true", "yes", "on"):
        return True
    if value.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(value)


def _coerce_scalar(value: Any, hint: type) -> Any:
    """int, float or str of `value`; a float with a fractional part is not an int (ValueError)."""
    if hint is int and isinstance(value, float) and not value.is_integer():
        raise ValueError(value)
    return hint(value)


def _fill(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise AonetError(
            f"{where}: unknown field(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(known))}"
        )
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise AonetError(f"{where}.{name}: expected an object")
            kwargs[name] = _fill(hint, value, f"{where}.{name}")
        else:
            kwargs[name] = _coerce(value, hint, f"{where}.{name}")
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Rebuild a Config from `config_to_dict` output; missing fields take their defaults.

    A dict holding only model fields (or {"model": {...}}) is accepted too.
    """
    if not isinstance(data, dict):
        raise AonetError("config: expected a JSON object")
    if "model" not in data and set(data) <= {f.name for f in dataclasses.fields(ModelConfig)}:
        data = {"model": data}
    cfg = _fill(Config, data, "config")
    validate_config(cfg, "config")
    return cfg


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """Apply `section.field=value` strings in place (e.g. "train.lr=1e-3", "model.attention_layers=1,2").

    Raises:
        AonetError: a malformed override, an unknown field, a value of the wrong type or out of its range
            (`RANGES`).
    """
    hints_cache: dict[type, dict[str, Any]] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise AonetError(f"override {item!r}: expected section.field=value, e.g. train.lr=1e-3")
        section_name, _, field_name = key.strip().partition(".")
        section = getattr(cfg, section_name, None)
        if not dataclasses.is_dataclass(section):
            raise AonetError(f"override {item!r}: unknown section {section_name!r} (model, data, train)")
        cls = type(section)
        hints = hints_cache.setdefault(cls, typing.get_type_hints(cls))
        if field_name not in hints:
            raise AonetError(
                f"override {item!r}: {section_name} has no field {field_name!r}; known: {', '.join(hints)}"
            )
        setattr(section, field_name, _coerce(raw.strip(), hints[field_name], key))
    validate_config(cfg)
    return cfg
