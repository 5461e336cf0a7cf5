"""Config tests: presets, composition, overrides, JSON round trip."""

import json

import pytest

from aonet.config import Config, apply_overrides, config_from_dict, config_to_dict, get_config
from aonet.errors import AonetError


def test_presets_hold_the_published_settings():
    onet = get_config("onet")
    assert (onet.train.lr, onet.train.weight_decay, onet.train.batch_size) == (1e-4, 0.0, 64)
    assert (onet.data.n_points, onet.data.img_size, onet.train.threshold, onet.train.select_metric) == (
        2048, 224, 0.2, "iou")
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
    cfg = apply_overrides(get_config("tiny"), ["train.lr=3e-4", "model.attention_layers=1,2",
                                               "train.compile=true", "data.categories=chair,lamp",
                                               "model.pretrained=none", "train.amp=bf16"])
    assert cfg.train.lr == 3e-4 and cfg.model.attention_layers == (1, 2) and cfg.train.compile is True
    assert cfg.data.categories == ("chair", "lamp") and cfg.model.pretrained is None and cfg.train.amp == "bf16"
    for bad, match in [("train.lr", "expected section.field=value"), ("train.nope=1", "no field 'nope'"),
                       ("train.batch_size=abc", "cannot read 'abc' as int"), ("train.amp=fp8", "not one of"),
                       ("wat.x=1", "unknown section")]:
        with pytest.raises(AonetError, match=match):
            apply_overrides(get_config(), [bad])


def test_json_round_trip():
    cfg = apply_overrides(get_config("paper+attn12"), ["data.categories=03001627"])
    text = json.dumps(config_to_dict(cfg))
    assert config_from_dict(json.loads(text)) == cfg
    assert config_from_dict({}) == Config()
    with pytest.raises(AonetError, match="unknown field"):
        config_from_dict({"model": {"c_dimm": 3}})
