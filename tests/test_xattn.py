"""Tests for the xattn decoder (aonet.models.xattn): identity at gate 0, attention against a naive reference,
folded / bf16 extraction against the eager field, bounded memory, training, config and checkpoints."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from aonet.config import get_config
from aonet.errors import AonetError
from aonet.geometry import inside, probability_to_logit
from aonet.metrics import iou
from aonet.models import build_model
from aonet.models.xattn import PointCrossAttention, XAttnDecoder, positional_encoding_2d

pytestmark = pytest.mark.usefixtures("one_thread")  # small models: one thread is faster on a shared machine

LEVEL = probability_to_logit(0.2)
XATTN_ONLY = ("decoder.tokens.", "decoder.cross.", "decoder.inject.", "decoder.gate")


def _perturb_(module: torch.nn.Module, scale: float = 0.1) -> None:
    """Add seeded noise to every parameter and BatchNorm running statistic (so nothing is at its init)."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn_like(p) * scale)
        for name, b in module.named_buffers():
            if name.endswith("running_var"):
                b.uniform_(0.5, 2.0)
            elif name.endswith("running_mean"):
                b.normal_(0, 0.1)


# ------------------------------------------------------------------------------------------- (a) gate 0


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_at_gate_zero_logits_equal_the_plain_decoder(mode):
    """Same seed -> the shared weights are the plain model's; with them (perturbed, loaded into xattn) and every
    xattn-only weight random but gate 0, the logits are the plain network's bit for bit (eval and train BN)."""
    torch.manual_seed(0)
    plain = build_model("tiny+attn34")
    torch.manual_seed(0)
    xattn = build_model("tiny+attn34+xattn")
    shared = plain.state_dict()
    assert all(torch.equal(shared[k], v) for k, v in xattn.state_dict().items() if k in shared)
    _perturb_(plain)
    missing, unexpected = xattn.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith(XATTN_ONLY) for k in missing)
    with torch.no_grad():
        for name, p in xattn.decoder.named_parameters():
            if name.startswith(("tokens.", "cross.", "inject.")):
                p.add_(torch.randn_like(p))
    assert torch.equal(xattn.decoder.gate, torch.zeros(2))
    plain.train(mode == "train")
    xattn.train(mode == "train")
    images, points = torch.rand(3, 3, 64, 64), torch.rand(3, 200, 3) * 1.1 - 0.55
    with torch.no_grad():
        expected, got = plain(points, images), xattn(points, images)
        assert torch.equal(got, expected)
        xattn.decoder.gate.fill_(0.5)  # and the gate really switches the attention on
        assert (xattn(points, images) - expected).abs().max() > 1e-3


# --------------------------------------------------------------------------------- (b) naive reference


def _naive_cross_attention(att: PointCrossAttention, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """softmax(Q K^T / sqrt(d)) V per head, with the (B, heads, T, N) weights written out."""
    b, t, _ = x.shape
    h, d = att.heads, att.token_dim // att.heads
    mu, var = x.mean(-1, keepdim=True), x.var(-1, unbiased=False, keepdim=True)
    xn = (x - mu) / torch.sqrt(var + att.query_norm.eps) * att.query_norm.weight + att.query_norm.bias
    q = xn @ att.query.weight.T + att.query.bias
    k = tokens @ att.key.weight.T + att.key.bias
    v = tokens @ att.value.weight.T + att.value.bias
    out = torch.empty(b, t, h * d, dtype=x.dtype)
    for head in range(h):
        sl = slice(head * d, (head + 1) * d)
        weights = torch.softmax(q[..., sl] @ k[..., sl].transpose(1, 2) / math.sqrt(d), dim=-1)  # (B, T, N)
        out[..., sl] = weights @ v[..., sl]
    return out


def test_cross_attention_matches_naive_softmax_reference():
    torch.manual_seed(0)
    att = PointCrossAttention(query_dim=6, token_dim=8, heads=2).double()
    _perturb_(att)
    x = torch.randn(2, 7, 6, dtype=torch.float64, requires_grad=True)
    tokens = torch.randn(2, 5, 8, dtype=torch.float64, requires_grad=True)
    got = att(x, tokens)
    ref = _naive_cross_attention(att, x, tokens)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)
    g = torch.randn_like(got)
    grads = torch.autograd.grad(got, (x, tokens, att.query.weight, att.key.weight), g)
    grads_ref = torch.autograd.grad(ref, (x, tokens, att.query.weight, att.key.weight), g)
    for a, b in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


def test_positional_encoding_is_distinct_per_pixel_and_bounded():
    pe = positional_encoding_2d(7, 5, 16)
    assert pe.shape == (35, 16) and pe.abs().max() <= 1
    assert torch.cdist(pe, pe).add(torch.eye(35) * 9).min() > 0.1  # no two pixel centres share an encoding
    torch.testing.assert_close(pe[:, 0].reshape(7, 5)[0], pe[:, 0].reshape(7, 5)[6])  # sin(w u): u only


# ----------------------------------------------------------------------------------- (c) extraction


class _Eager:
    """The model's plain eager decode (no `decoder` attribute: ModelField cannot fold it)."""

    def __init__(self, model):
        self.model = model

    def decode(self, points, code):
        return self.model.decode(points, code)


def _xattn_field_model():
    """tiny+xattn, eval mode, every weight perturbed, gates 1, the level at the median logit of the box."""
    torch.manual_seed(0)
    model = build_model("tiny+xattn")
    _perturb_(model.decoder, 0.2)
    with torch.no_grad():
        model.decoder.fc_p.weight.mul_(8.0)  # structure at the scale of a few cells
        model.decoder.gate.fill_(1.0)
    model.eval()
    code = model.encode(torch.rand(1, 3, 64, 64))[0].detach()
    points = torch.rand(20000, 3) * 1.1 - 0.55
    with torch.no_grad():
        model.decoder.fc_out.bias += LEVEL - model.decode(points[None], code[None])[0].median()
    return model, code


def _mesh_iou(a, b, points: np.ndarray) -> float:
    return iou(inside(a.vertices, a.faces, points), inside(b.vertices, b.faces, points))


def test_folded_and_bf16_extraction_equal_the_eager_fp32_field():
    from aonet.extract import ModelField
    from aonet.mise import extract_mesh
    from aonet.models.folded import FoldedXAttnDecoder

    model, code = _xattn_field_model()
    points = torch.rand(30000, 3) * 1.1 - 0.55
    eager = ModelField(_Eager(model), code)
    folded = ModelField(model, code)
    assert isinstance(folded._folded[False], FoldedXAttnDecoder)
    with torch.no_grad():
        exact = eager.evaluate(points, chunk=4096)
        torch.testing.assert_close(folded.evaluate(points, chunk=4096), exact, atol=1e-4, rtol=1e-4)
    options = dict(resolution0=16, upsampling_steps=2, threshold=0.2)
    mesh_eager, _ = extract_mesh(eager, **options)
    mesh_folded, _ = extract_mesh(ModelField(model, code), **options)
    checked = ModelField(model, code, bf16=True)
    mesh_bf16, _ = extract_mesh(checked, **options)
    assert checked.bf16 and checked.points_rechecked > 0  # the bf16 path ran, with its fp32 re-check
    probe = np.random.default_rng(0).uniform(-0.55, 0.55, (20000, 3))
    assert 0.1 < np.mean(inside(mesh_eager.vertices, mesh_eager.faces, probe)) < 0.9  # a real shape
    assert _mesh_iou(mesh_folded, mesh_eager, probe) >= 0.99
    assert _mesh_iou(mesh_bf16, mesh_eager, probe) >= 0.99
    with torch.no_grad():  # the attention shapes the mesh: without it (gate 0) the mesh is another one
        model.decoder.gate.zero_()
    mesh_plain, _ = extract_mesh(ModelField(model, code), **options)
    assert _mesh_iou(mesh_plain, mesh_eager, probe) < 0.95


# --------------------------------------------------------------------------------------- (d) memory


def _decoder_and_code(tokens: int, seed: int = 0) -> tuple[XAttnDecoder, torch.Tensor]:
    """A small xattn decoder (gates 1) and a code with `tokens` image tokens of width 16."""
    torch.manual_seed(seed)
    decoder = XAttnDecoder(
        c_dim=8, hidden_size=16, n_blocks=2, feature_channels={4: 8}, token_dim=16, heads=2
    )
    with torch.no_grad():
        decoder.gate.fill_(1.0)
    return decoder, torch.randn(1, 8 + tokens * 16)


def test_no_point_by_token_matrix_is_kept_for_backward():
    """Everything autograd saves for backward is counted (saved-tensor hooks see every node's tensors, fused
    SDPA's included): at T = 4096 points x N = 4096 tokens x 2 heads the (B, heads, T, N) fp32 weights would be
    128 MiB; what xattn saves is < 1/4 of that in all, no tensor near it. The same hooks on a naive softmax
    attention do see the matrix (so the count would catch one)."""
    t, n = 4096, 4096
    matrix = 1 * 2 * t * n * 4
    decoder, code = _decoder_and_code(n)
    points = torch.rand(1, t, 3) - 0.5

    def saved(fn) -> tuple[int, int]:
        storages: dict[int, int] = {}

        def pack(x: torch.Tensor) -> torch.Tensor:
            s = x.untyped_storage()
            storages[s.data_ptr()] = s.nbytes()
            return x

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda x: x):
            out = fn()
        out.float().sum().backward()
        return sum(storages.values()), max(storages.values())

    total, largest = saved(lambda: decoder(points, code))
    assert total < matrix / 4 and largest < matrix / 32
    q = torch.randn(1, 2, t // 8, 8, requires_grad=True)
    k = torch.randn(1, 2, n, 8, requires_grad=True)
    _, naive_largest = saved(lambda: torch.softmax(q @ k.transpose(-1, -2), dim=-1) @ k)
    assert naive_largest >= 1 * 2 * (t // 8) * n * 4


_PEAK_SCRIPT = """
import json, torch
from aonet.models.xattn import XAttnDecoder

def decoder_and_code(tokens):  # as _decoder_and_code in tests/test_xattn.py (not imported: it is slow to import)
    torch.manual_seed(0)
    decoder = XAttnDecoder(c_dim=8, hidden_size=16, n_blocks=2, feature_channels={4: 8}, token_dim=16, heads=2)
    with torch.no_grad():
        decoder.gate.fill_(1.0)
    return decoder, torch.randn(1, 8 + tokens * 16)

def status(key):
    return next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith(key))

def peak_growth(fn):
    open("/proc/self/clear_refs", "w").write("5")  # VmHWM := VmRSS
    before = status("VmRSS")
    fn()
    return status("VmHWM") - before

torch.set_num_threads(1)
t, n = 4096, 4096
decoder, code = decoder_and_code(64)
decoder(torch.rand(1, 64, 3), code).sum().backward()  # warm up kernels and thread pools
decoder, code = decoder_and_code(n)
points = torch.rand(1, t, 3) - 0.5
xattn = peak_growth(lambda: decoder(points, code).sum().backward())
control = peak_growth(lambda: torch.ones(t * n))  # a touched half-matrix: the probe sees such memory
print(json.dumps({"xattn": xattn, "control": control, "matrix": 2 * t * n * 4}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="peak RSS through /proc (Linux)")
def test_peak_memory_of_forward_backward_stays_far_below_the_matrix(tmp_path):
    """Measured in a fresh process (peak RSS, reset before the step): forward + backward at T = 4096 points x
    N = 4096 tokens x 2 heads, whose (B, heads, T, N) fp32 matrix would be 128 MiB, grows the peak by < 1/4 of
    it; a control allocation of half the matrix shows the probe sees such memory."""
    out = subprocess.run(
        [sys.executable, "-c", _PEAK_SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["control"] >= 0.4 * result["matrix"]
    assert result["xattn"] < result["matrix"] / 4, result


# ------------------------------------------------------------------------------------- (e) training


def test_train_step_gives_the_gate_a_gradient_then_the_attention():
    from aonet.models.fused import set_fused

    torch.manual_seed(0)
    model = build_model("tiny+xattn").train()
    assert set_fused(model, True) == 2 * 2 + 1  # the trainer's fused CBN + ReLU node covers xattn's norms too
    images, points = torch.rand(4, 3, 64, 64), torch.rand(4, 256, 3) * 1.1 - 0.55
    target = (points.norm(dim=-1) < 0.3).float()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    F.binary_cross_entropy_with_logits(model(points, images), target).backward()
    dec = model.decoder
    assert dec.gate.grad is not None and (dec.gate.grad.abs() > 0).all()
    assert dec.cross.query.weight.grad.abs().sum() == 0  # gate 0: the attention itself learns from step 2
    opt.step()
    opt.zero_grad()
    F.binary_cross_entropy_with_logits(model(points, images), target).backward()
    assert (dec.gate != 0).all()
    for p in (
        dec.cross.query.weight,
        dec.cross.key.weight,
        dec.inject[0].weight,
        dec.tokens.proj["3"].weight,
    ):
        assert p.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_trainer_trains_saves_and_reloads_an_xattn_run(tiny_data, tmp_path):
    from aonet.checkpoint import load_model
    from aonet.training import train

    cfg = get_config("tiny+xattn")
    cfg.data.root = str(tiny_data)
    cfg.train.tensorboard = False
    cfg.train.max_steps, cfg.train.validate_every, cfg.train.val_points = 3, 3, 2000
    run = train(cfg, tmp_path / "run", progress=False)
    model = load_model(run)
    assert model.config.decoder == "xattn" and (model.decoder.gate != 0).all()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["best"] is not None


# ------------------------------------------------------------------------------ (f) config, checkpoints


def test_xattn_composes_with_presets_and_encoder_variants():
    cfg = get_config("paper+attn34+xattn")
    assert (cfg.model.decoder, cfg.model.attention_layers, cfg.train.lr) == ("xattn", (3, 4), 1e-3)
    assert cfg.name == "paper+attn34+xattn" and get_config("onet+xattn").train.lr == 1e-4
    tiny = build_model("tiny+xattn")
    assert isinstance(tiny.decoder, XAttnDecoder) and tiny.decoder.image_layers == (3, 4)
    assert "xattn" in __import__("aonet.config", fromlist=["VARIANTS"]).VARIANTS
    for preset in ("onet", "paper"):  # the plain presets keep ONet's decoder and their exact state dict
        assert get_config(preset).model.decoder == "onet"
    with torch.device("meta"):
        plain = {k: v.shape for k, v in build_model("paper").state_dict().items()}
        xattn = {k: v.shape for k, v in build_model("paper+xattn").state_dict().items()}
    assert {k: v for k, v in xattn.items() if not k.startswith(XATTN_ONLY)} == plain
    assert xattn["decoder.cross.key.weight"] == (128, 128) and xattn["decoder.gate"] == (5,)


def test_bad_xattn_settings_and_codes_are_refused():
    from aonet.config import apply_overrides
    from aonet.convert import onet_incompatibility

    cfg = apply_overrides(get_config("tiny+xattn"), ["model.xattn_heads=3"])
    with pytest.raises(AonetError, match=r"model.xattn_heads = 3: must divide model.xattn_dim = 128"):
        build_model(cfg)
    with pytest.raises(AonetError, match=r"model.xattn_layers = 3,5: must be in \[1, 4\]"):
        apply_overrides(get_config("tiny+xattn"), ["model.xattn_layers=3,5"])
    model = build_model("tiny+xattn")
    with pytest.raises(AonetError, match=r"xattn decoder expects \(B, c_dim \+ N \* 128\).*got \(1, 32\)"):
        model.decode(torch.rand(1, 10, 3), torch.rand(1, 32))  # a plain model's code
    assert "'xattn'" in onet_incompatibility(model.config)  # not exportable to ONet


def test_save_load_round_trip_keeps_the_logits(tmp_path):
    from aonet.checkpoint import load_model, save_model

    torch.manual_seed(0)
    model = build_model(get_config("tiny+attn34+xattn"))
    _perturb_(model.decoder)
    with torch.no_grad():
        model.decoder.gate.fill_(0.3)
    model.eval()
    save_model(model, tmp_path / "run")
    loaded = load_model(tmp_path / "run")
    assert loaded.config == model.config and isinstance(loaded.decoder, XAttnDecoder)
    images, points = torch.rand(2, 3, 64, 64), torch.rand(2, 50, 3) - 0.5
    with torch.no_grad():
        assert torch.equal(loaded(points, images), model(points, images))
