"""Config tests: presets, composition, overrides, JSON round trip."""

import json

import pytest

from aonet.config import Config, apply_overrides, config_from_dict, config_to_dict, get_config
from aonet.errors import AonetError


def test_presets_hold_the_published_settings():
    onet = get_config("onet")
    assert (onet.train.lr, onet.train.weight_decay, onet.train.batch_size) == (1e-4, 0.0, 64)
    assert (onet.data.n_points, onet.data.img_size, onet.train.threshold, onet.train.select_metric) == (
        2048,
        224,
        0.2,
        "iou",
    )
    paper = get_config("paper")
    assert (paper.train.lr, paper.train.weight_decay, paper.train.max_steps) == (1e-3, 1e-5, 200_000)
    assert (paper.train.validate_every, paper.train.select_metric) == (2000, "loss")
    assert get_config("attn12").model.attention_layers == (1, 2)
    assert get_config("attn34").model.attention_layers == (3, 4)
    assert get_config("attn1234").model.attention_layers == (1, 2, 3, 4)
    assert get_config("adain").model.decoder_norm == "adain"


def test_composition_applies_left_to_right():
    cfg = get_config("paper+attn34")
    assert cfg.train.lr == 1e-3 and cfg.model.attention_layers == (3, 4) and cfg.name == "paper+attn34"
    with pytest.raises(AonetError, match="unknown preset 'attn99'"):
        get_config("paper+attn99")


def test_overrides_are_typed():
    cfg = apply_overrides(
        get_config("tiny"),
        [
            "train.lr=3e-4",
            "model.attention_layers=1,2",
            "train.compile=true",
            "data.categories=chair,lamp",
            "model.pretrained=none",
            "train.amp=bf16",
        ],
    )
    assert cfg.train.lr == 3e-4 and cfg.model.attention_layers == (1, 2) and cfg.train.compile is True
    assert (
        cfg.data.categories == ("chair", "lamp") and cfg.model.pretrained is None and cfg.train.amp == "bf16"
    )
    for bad, match in [
        ("train.lr", "expected section.field=value"),
        ("train.nope=1", "no field 'nope'"),
        ("train.batch_size=abc", "cannot read 'abc' as int"),
        ("train.amp=fp8", "not one of"),
        ("wat.x=1", "unknown section"),
    ]:
        with pytest.raises(AonetError, match=match):
            apply_overrides(get_config(), [bad])


def test_json_round_trip():
    cfg = apply_overrides(get_config("paper+attn12"), ["data.categories=03001627"])
    text = json.dumps(config_to_dict(cfg))
    assert config_from_dict(json.loads(text)) == cfg
    assert config_from_dict({}) == Config()
    with pytest.raises(AonetError, match="unknown field"):
        config_from_dict({"model": {"c_dimm": 3}})


def test_every_numeric_field_has_a_range():
    """One rule per numeric field in aonet.config.RANGES, so a new field cannot skip validation."""
    import dataclasses
    import typing

    from aonet.config import PRESETS, RANGES, DataConfig, ModelConfig, TrainConfig

    numeric = set()
    for section, cls in (("model", ModelConfig), ("data", DataConfig), ("train", TrainConfig)):
        for name, hint in typing.get_type_hints(cls).items():
            args = typing.get_args(hint) if typing.get_origin(hint) is tuple else (hint,)
            if any(a in (int, float) for a in args):
                numeric.add(f"{section}.{name}")
        assert {f.name for f in dataclasses.fields(cls)} >= {
            k.split(".")[1] for k in RANGES if k.startswith(section)
        }
    assert numeric == set(RANGES)
    for name in PRESETS:  # every preset satisfies them
        get_config(name)


def test_ranges_are_checked_on_build_override_and_json():
    import math

    from aonet.config import validate_config
    from aonet.models import build_model

    for override, match in [
        ("model.c_dim=0", r"model.c_dim = 0: must be >= 1"),
        ("model.attention_reduction=0", r"model.attention_reduction = 0: must be in \[1, 8\]"),
        ("train.lr=-1", r"train.lr = -1.0: must be > 0"),
        ("train.threshold=1.0", r"train.threshold = 1.0: must be in \(0, 1\)"),
        ("model.encoder_blocks=2,2,0,2", r"model.encoder_blocks = 2,2,0,2: must be >= 1"),
    ]:
        with pytest.raises(AonetError, match=match):
            apply_overrides(get_config("tiny+attn12"), [override])
    # C/k query channels after the first attended layer: encoder_width 8 -> layer 3 has 32 channels
    assert (
        apply_overrides(get_config("tiny+attn34"), ["model.attention_reduction=32"]).model.attention_reduction
        == 32
    )
    with pytest.raises(AonetError, match=r"attention_reduction = 33: must be in \[1, 32\]"):
        apply_overrides(get_config("tiny+attn34"), ["model.attention_reduction=33"])
    with pytest.raises(AonetError, match=r"config.model.n_blocks = 0"):
        config_from_dict({"model": {"n_blocks": 0}})
    with pytest.raises(AonetError, match=r"config.train.betas = 0.9,1.0: must be in \[0, 1\)"):
        config_from_dict({"train": {"betas": [0.9, 1.0]}})
    cfg = get_config("tiny")
    cfg.model.hidden_size = 0  # set in Python: caught when the model is built
    with pytest.raises(AonetError, match="model.hidden_size = 0"):
        build_model(cfg)
    cfg.model.hidden_size, cfg.train.lr = 32, math.nan
    with pytest.raises(AonetError, match="train.lr = nan"):
        validate_config(cfg)


def test_fields_set_in_python_are_checked_like_overrides():
    """validate_config is the one place for field rules: ranges whose bound depends on another field, integer
    fields, and choice fields set directly in Python (which skip apply_overrides' typing)."""
    from aonet.config import validate_config

    with pytest.raises(
        AonetError, match=r"train.lr_decay_steps = 0: must be >= 1 \(steps; lr_schedule cosine"
    ):
        apply_overrides(get_config("tiny"), ["train.lr_schedule=step"])
    cfg = apply_overrides(get_config("tiny"), ["train.lr_schedule=cosine", "train.lr_decay_steps=100"])
    assert (cfg.train.lr_schedule, cfg.train.lr_decay_steps) == ("cosine", 100)
    for field, value, match in [
        ("select_metric", "dice", r"train.select_metric = 'dice': must be one of 'iou', 'loss'"),
        ("val_points", 10.0, r"train.val_points = 10.0: must be an integer >= 1"),
        ("grad_clip", -1.0, r"train.grad_clip = -1.0: must be >= 0"),
        ("lr_decay", 1.5, r"train.lr_decay = 1.5: must be in \[0, 1\]"),
    ]:
        cfg = get_config("tiny")
        setattr(cfg.train, field, value)
        with pytest.raises(AonetError, match=match):
            validate_config(cfg)
    assert config_from_dict({"train": {"batch_size": 8.0}}).train.batch_size == 8  # JSON 8.0 reads as an int
