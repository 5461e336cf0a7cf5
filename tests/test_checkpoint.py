"""Checkpoint tests: save/load round trips, atomicity, refusing pickles, ONet import."""

import os
import pickle
import subprocess
import sys

import pytest
import torch
from torch import nn

import aonet
from aonet.checkpoint import load_checkpoint, read_config, save_checkpoint, set_rng_state
from aonet.config import get_config
from aonet.convert import convert_onet
from aonet.errors import AonetError


def test_save_load_bit_identical(tmp_path):
    torch.manual_seed(0)
    model = aonet.build_model("tiny+attn12")
    with torch.no_grad():  # make every parameter matter
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    model.train()(torch.rand(2, 512, 3) - 0.5, torch.rand(2, 3, 64, 64))  # update BN running stats
    model.eval()
    images, points = torch.rand(2, 3, 64, 64), torch.rand(2, 300, 3) - 0.5
    with torch.no_grad():
        ref = model(points, images)
    aonet.save_model(model, tmp_path / "run")
    assert sorted(os.listdir(tmp_path / "run")) == ["config.json", "model.safetensors"]
    loaded = aonet.load_model(tmp_path / "run")
    assert not loaded.training
    assert loaded.config == model.config
    with torch.no_grad():
        assert torch.equal(loaded(points, images), ref)
    # the weights file alone is self-describing
    os.remove(tmp_path / "run" / "config.json")
    assert read_config(tmp_path / "run").model == model.config


def test_training_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = aonet.build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-5)
    for _ in range(2):
        opt.zero_grad()
        model(torch.rand(2, 64, 3) - 0.5, torch.rand(2, 3, 64, 64)).square().mean().backward()
        opt.step()
    torch.manual_seed(123)
    path = save_checkpoint(
        tmp_path / "ck" / "latest.safetensors",
        model=model,
        config=cfg,
        optimizer=opt,
        train_state={"step": 2, "best": 0.5},
    )
    after_save = torch.rand(5)
    ck = load_checkpoint(path)
    assert ck.train_state == {"step": 2, "best": 0.5}
    assert ck.config == cfg
    model2 = aonet.build_model(ck.config)
    model2.load_state_dict(ck.model_state)
    opt2 = torch.optim.Adam(model2.parameters(), lr=1e-3, weight_decay=1e-5)
    opt2.load_state_dict(ck.optimizer_state)
    for a, b in zip(opt.state_dict()["state"].values(), opt2.state_dict()["state"].values(), strict=True):
        for key in a:
            assert torch.equal(a[key], b[key])
    set_rng_state(ck.rng_state)
    assert torch.equal(torch.rand(5), after_save)
    # a training checkpoint also loads as a model
    loaded = aonet.load_model(path)
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    model = aonet.build_model("tiny")
    aonet.save_model(model, tmp_path)
    before = (tmp_path / "model.safetensors").read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        aonet.save_model(aonet.build_model("tiny+attn12"), tmp_path)
    assert (tmp_path / "model.safetensors").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/aonet_pwned",))


def test_pickle_that_would_run_code_is_refused(tmp_path):
    bad = tmp_path / "evil.pt"
    with open(bad, "wb") as f:
        pickle.dump({"model": _RunsCode()}, f)
    if os.path.exists("/tmp/aonet_pwned"):
        os.remove("/tmp/aonet_pwned")
    with pytest.raises(AonetError, match="evil.pt: refused"):
        convert_onet(bad, tmp_path / "out")
    assert not os.path.exists("/tmp/aonet_pwned")
    # a pickle renamed to .safetensors is not a checkpoint either
    fake = tmp_path / "run" / "model.safetensors"
    fake.parent.mkdir()
    fake.write_bytes(bad.read_bytes())
    with pytest.raises(AonetError, match="model.safetensors: not a valid safetensors checkpoint"):
        aonet.load_model(fake.parent)
    assert not os.path.exists("/tmp/aonet_pwned")


@pytest.mark.parametrize("content", [b"", b"garbage" * 3, b"\x00" * 64])
def test_invalid_checkpoint_one_line_error(tmp_path, content):
    path = tmp_path / "model.safetensors"
    path.write_bytes(content)
    result = subprocess.run(
        [sys.executable, "-m", "aonet", "info", "--run", str(tmp_path)], capture_output=True, text=True
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "not a valid" in lines[0], result.stderr


def test_missing_run_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="no model.safetensors"):
        aonet.load_model(tmp_path)


# ------------------------------------------------------------------------------------------ ONet import


class OnetCBN(nn.Module):
    """ONet's CBatchNorm1d (Conv1d) or CBatchNorm1d_legacy (Linear), written in ONet's layout."""

    def __init__(self, c_dim, f_dim, legacy):
        super().__init__()
        self.legacy = legacy
        if legacy:
            self.fc_gamma, self.fc_beta = nn.Linear(c_dim, f_dim), nn.Linear(c_dim, f_dim)
        else:
            self.conv_gamma, self.conv_beta = nn.Conv1d(c_dim, f_dim, 1), nn.Conv1d(c_dim, f_dim, 1)
        self.bn = nn.BatchNorm1d(f_dim, affine=False)

    def forward(self, x, c):  # x (B, F, T), c (B, C)
        if self.legacy:
            gamma, beta = self.fc_gamma(c)[..., None], self.fc_beta(c)[..., None]
        else:
            gamma, beta = self.conv_gamma(c[..., None]), self.conv_beta(c[..., None])
        return gamma * self.bn(x) + beta


class OnetBlock(nn.Module):
    def __init__(self, c_dim, size, legacy):
        super().__init__()
        self.bn_0, self.bn_1 = OnetCBN(c_dim, size, legacy), OnetCBN(c_dim, size, legacy)
        self.fc_0, self.fc_1 = nn.Conv1d(size, size, 1), nn.Conv1d(size, size, 1)

    def forward(self, x, c):
        net = self.fc_0(torch.relu(self.bn_0(x, c)))
        return x + self.fc_1(torch.relu(self.bn_1(net, c)))


class OnetDecoder(nn.Module):
    def __init__(self, c_dim=256, hidden=256, legacy=False):
        super().__init__()
        self.fc_p = nn.Conv1d(3, hidden, 1)
        for i in range(5):
            setattr(self, f"block{i}", OnetBlock(c_dim, hidden, legacy))
        self.bn = OnetCBN(c_dim, hidden, legacy)
        self.fc_out = nn.Conv1d(hidden, 1, 1)

    def forward(self, p, c):  # p (B, T, 3)
        net = self.fc_p(p.transpose(1, 2))
        for i in range(5):
            net = getattr(self, f"block{i}")(net, c)
        return self.fc_out(torch.relu(self.bn(net, c))).squeeze(1)


class OnetModel(nn.Module):
    def __init__(self, legacy=False):
        super().__init__()
        import torchvision

        self.encoder = nn.Module()
        self.encoder.features = torchvision.models.resnet18(weights=None)
        self.encoder.features.fc = nn.Sequential()
        self.encoder.fc = nn.Linear(512, 256)
        self.decoder = OnetDecoder(legacy=legacy)
        with torch.no_grad():  # random non-trivial weights everywhere
            for p in self.decoder.parameters():
                p.copy_(torch.randn_like(p) * 0.05)

    def forward(self, p, images):
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        c = self.encoder.fc(self.encoder.features((images - mean) / std))
        return self.decoder(p, c)


@pytest.mark.parametrize("legacy", [False, True])
def test_onet_checkpoint_import_reproduces_logits(tmp_path, legacy):
    torch.manual_seed(0)
    ref = OnetModel(legacy=legacy)
    images, points = torch.rand(2, 3, 96, 96), torch.rand(2, 500, 3) * 1.1 - 0.55
    ref.train()(points, images)  # populate running statistics
    ckpt = tmp_path / "onet.pt"
    torch.save({"model": ref.state_dict(), "epoch_it": 3, "it": 1000, "loss_val_best": 0.1}, ckpt)
    model = convert_onet(ckpt, tmp_path / "run")
    loaded = aonet.load_model(tmp_path / "run")
    with torch.no_grad():
        torch.testing.assert_close(loaded(points, images), ref.eval()(points, images), atol=2e-4, rtol=1e-4)
    for mode in ("eval", "train"):
        getattr(ref, mode)()
        getattr(model, mode)()
        with torch.no_grad():
            torch.testing.assert_close(model(points, images), ref(points, images), atol=2e-4, rtol=1e-4)


def test_onet_import_lists_bad_keys(tmp_path):
    state = OnetModel().state_dict()
    state["decoder.block9.extra.weight"] = torch.zeros(1)
    del state["decoder.fc_out.bias"]
    ckpt = tmp_path / "onet.pt"
    torch.save({"model": state}, ckpt)
    with pytest.raises(AonetError) as info:
        convert_onet(ckpt, tmp_path / "run")
    msg = str(info.value)
    assert "missing: decoder.fc_out.bias" in msg and "unexpected: decoder.blocks.9.extra.weight" in msg
