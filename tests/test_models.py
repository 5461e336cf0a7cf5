"""Model tests: parameter counts, attention vs a naive implementation, decoder invariants, presets, bad input."""

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from aonet.config import ModelConfig, get_config
from aonet.models import ConditionalNorm, OccupancyDecoder, ResNetEncoder, SelfAttention2d, build_model
from aonet.models.folded import FoldedDecoder


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_match_onet():
    model = build_model("onet")
    assert n_params(model.encoder) == 11_307_840
    assert n_params(model.decoder) == 2_106_625
    assert n_params(model) == 13_414_465


@pytest.mark.parametrize("layer, extra", [(1, 5_201), (2, 20_641), (3, 82_241), (4, 328_321)])
def test_attention_parameter_counts(layer, extra):
    base = ResNetEncoder()
    enc = ResNetEncoder(attention_layers=(layer,))
    assert n_params(enc) - n_params(base) == extra


def naive_attention(block: SelfAttention2d, z: torch.Tensor) -> torch.Tensor:
    """Literal O(N^2) SAGAN: energy = q^T k, softmax over keys, out = v attention^T, y = gamma*out + z."""
    b, c, h, w = z.shape
    n = h * w
    q = block.query(z).view(b, -1, n).permute(0, 2, 1)  # (B, N, C')
    k = block.key(z).view(b, -1, n)  # (B, C', N)
    energy = torch.bmm(q, k)  # (B, N, N)
    attention = torch.softmax(energy, dim=-1)
    v = block.value(z).view(b, -1, n)  # (B, Cv, N)
    out = torch.bmm(v, attention.permute(0, 2, 1)).view(b, -1, h, w)
    if block.out is not None:
        out = block.out(out)
    return block.gamma * out + z


def test_attention_identity_at_init():
    block = SelfAttention2d(32)
    z = torch.randn(2, 32, 7, 9)
    assert torch.equal(block(z), z)


@pytest.mark.parametrize("form", ["sagan", "paper"])
def test_attention_matches_naive(form):
    torch.manual_seed(0)
    block = SelfAttention2d(32, form=form)
    with torch.no_grad():
        block.gamma.fill_(0.7)
    z = torch.randn(3, 32, 6, 5)
    torch.testing.assert_close(block(z), naive_attention(block, z), atol=1e-5, rtol=1e-5)


def test_attention_memory_efficient_path_matches_naive_large_n():
    """N = 56*56 = 3136 as after layer1 at 224 px: the fused path equals the literal one (fwd and grad)."""
    torch.manual_seed(1)
    block = SelfAttention2d(64)
    with torch.no_grad():
        block.gamma.fill_(0.5)
    z = torch.randn(1, 64, 56, 56, requires_grad=True)
    y = block(z)
    (g_fast,) = torch.autograd.grad(y.square().sum(), z)
    y_ref = naive_attention(block, z)
    (g_ref,) = torch.autograd.grad(y_ref.square().sum(), z)
    torch.testing.assert_close(y, y_ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(g_fast, g_ref, atol=1e-4, rtol=1e-4)


def test_attention_map_rows_sum_to_one():
    block = SelfAttention2d(16)
    a = block.attention_map(torch.randn(2, 16, 4, 4))
    assert a.shape == (2, 16, 16)
    torch.testing.assert_close(a.sum(-1), torch.ones(2, 16))


def test_attention_encoder_at_init_equals_plain_encoder():
    torch.manual_seed(0)
    plain = ResNetEncoder(width=8, blocks=(1, 1, 1, 1), c_dim=16).eval()
    attn = ResNetEncoder(width=8, blocks=(1, 1, 1, 1), c_dim=16, attention_layers=(1, 2, 3, 4)).eval()
    missing, unexpected = attn.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("attention.") for k in missing)
    x = torch.rand(2, 3, 64, 64)
    assert torch.equal(attn(x), plain(x))


def test_full_size_attention_encoder_at_init_equals_plain():
    torch.manual_seed(0)
    plain = ResNetEncoder().eval()
    attn = ResNetEncoder(attention_layers=(1, 2)).eval()
    attn.load_state_dict(plain.state_dict(), strict=False)
    x = torch.rand(1, 3, 224, 224)
    with torch.no_grad():
        assert torch.equal(attn(x), plain(x))


def test_decoder_blocks_are_identity_at_init():
    dec = OccupancyDecoder(c_dim=16, hidden_size=32, n_blocks=3)
    x, c = torch.randn(2, 50, 32), torch.randn(2, 16)
    for block in dec.blocks:
        for mode in (True, False):
            block.train(mode)
            assert torch.equal(block(x, c), x)


def test_cbn_matches_formula_train_and_eval():
    torch.manual_seed(0)
    norm = ConditionalNorm(8, 16)
    nn.init.normal_(norm.gamma.weight)
    nn.init.normal_(norm.beta.weight)
    x, c = torch.randn(3, 40, 16) * 2 + 1, torch.randn(3, 8)
    gamma, beta = norm.gamma(c)[:, None], norm.beta(c)[:, None]
    flat = x.reshape(-1, 16)
    mean, var = flat.mean(0), flat.var(0, unbiased=False)
    expected = gamma * (x - mean) / torch.sqrt(var + 1e-5) + beta
    torch.testing.assert_close(norm.train()(x, c), expected, atol=1e-5, rtol=1e-5)
    # eval mode uses running statistics: folded scale/shift equals the textbook form
    norm.bn.running_mean.copy_(torch.randn(16))
    norm.bn.running_var.copy_(torch.rand(16) + 0.5)
    rm, rv = norm.bn.running_mean, norm.bn.running_var
    expected = gamma * (x - rm) / torch.sqrt(rv + 1e-5) + beta
    torch.testing.assert_close(norm.eval()(x, c), expected, atol=1e-5, rtol=1e-5)


def _textbook_cbn_relu(norm: ConditionalNorm, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """relu(gamma(c) * BatchNorm1d(x) + beta(c)) through the module's own BatchNorm1d, op by op."""
    out = norm.gamma(c)[:, None] * norm.bn(x.reshape(-1, x.shape[-1])).view_as(x) + norm.beta(c)[:, None]
    return torch.relu(out)


def test_fused_train_cbn_relu_equals_textbook_in_float64():
    """The training path's one-node CBN + ReLU: same output, gradients and running statistics as the op-by-op
    form (float64, so any formula error shows above rounding)."""
    torch.manual_seed(0)
    fused = ConditionalNorm(8, 16, fused=True).double().train()
    nn.init.normal_(fused.gamma.weight)
    nn.init.normal_(fused.beta.weight)
    reference = copy.deepcopy(fused)
    x = (torch.randn(3, 40, 16, dtype=torch.float64) * 2 + 1).requires_grad_()
    x_ref = x.detach().clone().requires_grad_()
    c = torch.randn(3, 8, dtype=torch.float64)
    weight = torch.randn(3, 40, 16, dtype=torch.float64)  # a non-uniform upstream gradient
    for _ in range(2):  # twice: running statistics accumulate
        y, y_ref = fused(x, c, relu=True), _textbook_cbn_relu(reference, x_ref, c)
        assert type(y.grad_fn).__name__ == "_CBNReLUBackward"  # the fused node really ran
        assert (y == 0).any() and (y > 0).any()
        torch.testing.assert_close(y, y_ref, atol=1e-12, rtol=1e-12)
        (y * weight).sum().backward()
        (y_ref * weight).sum().backward()
    torch.testing.assert_close(x.grad, x_ref.grad, atol=1e-12, rtol=1e-12)
    for (name, a), b in zip(fused.named_parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, atol=1e-12, rtol=1e-12, msg=name)
    for a, b in zip(fused.buffers(), reference.buffers(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def test_fused_train_cbn_relu_under_bf16_autocast_is_as_accurate_as_textbook():
    """Under bf16 autocast the fused node is no less accurate than the op-by-op form, both against float32."""
    torch.manual_seed(0)
    norm = ConditionalNorm(8, 64, fused=True).train()
    nn.init.normal_(norm.gamma.weight, std=0.3)
    nn.init.normal_(norm.beta.weight, std=0.3)
    x = (torch.randn(4, 512, 64) * 3 + 2).bfloat16()  # the same bf16 input for all three
    c = torch.randn(4, 8)

    def run(module, bf16: bool, fused: bool):
        module = copy.deepcopy(module)
        xi = (x if bf16 else x.float()).clone().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = module(xi, c, relu=True) if fused else _textbook_cbn_relu(module, xi, c)
        (y.float() * torch.linspace(-1, 1, 64)).sum().backward()
        return [y.detach().float(), xi.grad.float(), module.gamma.weight.grad, module.beta.weight.grad]

    exact = run(norm, bf16=False, fused=False)
    fused, textbook = run(norm, bf16=True, fused=True), run(norm, bf16=True, fused=False)
    for name, e, f, t in zip(("y", "dx", "dgamma", "dbeta"), exact, fused, textbook, strict=True):
        err_fused, err_textbook = float((f - e).norm() / e.norm()), float((t - e).norm() / e.norm())
        assert err_fused < 0.05 and err_fused <= 1.5 * err_textbook + 1e-3, (name, err_fused, err_textbook)


def test_adain_normalises_per_sample():
    torch.manual_seed(0)
    norm = ConditionalNorm(8, 16, norm="adain")
    x = (
        torch.randn(3, 200, 16) * torch.tensor([1.0, 5.0, 0.1])[:, None, None]
        + torch.tensor([0.0, 3.0, -2.0])[:, None, None]
    )
    y = norm(x, torch.randn(3, 8))  # gamma = 1, beta = 0 at init
    torch.testing.assert_close(y.mean(1), torch.zeros(3, 16), atol=1e-5, rtol=0)
    var = x.var(1, unbiased=False)
    torch.testing.assert_close(y.var(1, unbiased=False), var / (var + 1e-5), atol=1e-5, rtol=1e-5)
    # per sample: scaling one sample changes nothing for the others, and nothing for itself
    x2 = x.clone()
    x2[1] *= 10
    torch.testing.assert_close(norm(x2, torch.zeros(3, 8)), norm(x, torch.zeros(3, 8)), atol=1e-4, rtol=1e-4)
    assert norm.bn is None and all("running" not in k for k in norm.state_dict())


@pytest.mark.parametrize("preset", ["onet", "attn12", "attn34", "attn1234", "adain", "tiny", "paper"])
def test_forward_backward_every_preset(preset):
    torch.manual_seed(0)
    cfg = get_config(preset)
    model = build_model(cfg).train()
    size = 64 if preset != "tiny" else cfg.data.img_size
    images = torch.rand(2, 3, size, size)
    points = torch.rand(2, 64, 3) * 1.1 - 0.55
    logits = model(points, images)
    assert logits.shape == (2, 64)
    loss = F.binary_cross_entropy_with_logits(logits, (points.norm(dim=-1) < 0.3).float())
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    # ONet's init zeroes gamma(c)/beta(c) weights, so the code gets gradient from the second step on
    torch.optim.SGD(model.parameters(), lr=0.1).step()
    model.zero_grad()
    F.binary_cross_entropy_with_logits(model(points, images), (points.norm(dim=-1) < 0.3).float()).backward()
    assert model.encoder.fc.weight.grad.abs().sum() > 0
    if cfg.model.attention_layers:  # gamma gets a gradient, so attention can switch on
        assert all(model.encoder.attention[k].gamma.grad.abs() > 0 for k in model.encoder.attention)


def test_tiny_attention_composes():
    model = build_model("tiny+attn34")
    assert model.encoder.attention_layers == (3, 4)
    assert model.config.c_dim == 32


@pytest.mark.parametrize(
    "images, points, match",
    [
        (
            torch.rand(2, 64, 64),
            torch.rand(2, 10, 3),
            r"images: expected a \(B, 3, H, W\).*got \(2, 64, 64\)",
        ),
        (torch.rand(2, 1, 64, 64), torch.rand(2, 10, 3), r"got \(2, 1, 64, 64\)"),
        (torch.randint(0, 255, (2, 3, 64, 64), dtype=torch.uint8), torch.rand(2, 10, 3), "floating-point"),
        (torch.rand(2, 3, 64, 64), torch.rand(2, 10), r"points: expected a \(B, T, 3\).*got \(2, 10\)"),
        (torch.rand(2, 3, 64, 64), torch.rand(2, 10, 2), r"got \(2, 10, 2\)"),
        (torch.rand(2, 3, 64, 64), torch.rand(3, 10, 3), r"code: expected \(B=3"),
        ("not a tensor", torch.rand(2, 10, 3), "got str"),
    ],
)
def test_bad_input_shapes(images, points, match):
    model = build_model("tiny")
    with pytest.raises(ValueError, match=match):
        model(points, images)


def test_attention_layers_validated():
    with pytest.raises(ValueError, match="subset of 1..4"):
        build_model(ModelConfig(attention_layers=(5,)))


def _randomised_eval_decoder(**kwargs) -> OccupancyDecoder:
    torch.manual_seed(0)
    dec = OccupancyDecoder(**kwargs)
    with torch.no_grad():
        for p in dec.parameters():
            p.add_(torch.randn_like(p) * 0.05)
        for m in dec.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2.0)
    return dec.eval()


def test_folded_decoder_matches_eval_decoder():
    dec = _randomised_eval_decoder(c_dim=16, hidden_size=32, n_blocks=3)
    c, points = torch.randn(1, 16), torch.rand(1000, 3) * 1.1 - 0.55
    with torch.no_grad():
        ref = dec(points[None], c)[0]
    torch.testing.assert_close(FoldedDecoder(dec, c)(points), ref, atol=1e-5, rtol=1e-5)
    bf16 = FoldedDecoder(dec, c, dtype=torch.bfloat16)(points)
    assert bf16.dtype == torch.float32 and (bf16 - ref).abs().max() < 0.05 * ref.abs().max()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_relu_bits_equals_relu(dtype):
    from aonet.models.folded import _relu_bits_

    special = torch.tensor([0.0, -0.0, 1e-40, -1e-40, float("inf"), -float("inf"), 3.5, -3.5], dtype=dtype)
    x = torch.cat([special, torch.randn(10_000).to(dtype)])
    out = _relu_bits_(x.clone())
    assert torch.equal(out, torch.relu(x)) and not torch.signbit(out).any()


def test_fold_refuses_train_mode_and_adain():
    with pytest.raises(ValueError, match="eval mode"):
        FoldedDecoder(OccupancyDecoder(c_dim=8, hidden_size=8).train(), torch.randn(8))
    with pytest.raises(ValueError, match="AdaIN"):
        FoldedDecoder(OccupancyDecoder(c_dim=8, hidden_size=8, norm="adain").eval(), torch.randn(8))


@pytest.mark.parametrize("preset", ["tiny", "tiny+attn34"])
def test_parameter_counts_cover_every_parameter(preset):
    model = build_model(preset)
    rows = model.parameter_counts()
    assert sum(n for _, n in rows) == sum(p.numel() for p in model.parameters())
    assert (
        len(rows)
        == len({name for name, _ in rows})
        == 5 + len(model.encoder.attention) + len(model.decoder.blocks)
    )


def test_folded_compile_falls_back_to_eager_with_a_warning(monkeypatch, caplog):
    from aonet.models import folded as D

    calls = []

    def broken_compile(fn, **kwargs):
        calls.append(kwargs)

        def run(*args):
            raise RuntimeError("no C++ compiler found")

        return run

    monkeypatch.setattr(D, "_COMPILED", {})
    monkeypatch.setattr(torch, "compile", broken_compile)
    dec = _randomised_eval_decoder(c_dim=16, hidden_size=32, n_blocks=2)
    c, points = torch.randn(1, 16), torch.rand(500, 3) - 0.5
    for dtype in (torch.float32, torch.bfloat16):
        with caplog.at_level("WARNING", logger="aonet.models.folded"):
            out = FoldedDecoder(dec, c, dtype, compile=True)(points)
        assert torch.equal(out, FoldedDecoder(dec, c, dtype)(points))
    assert len(calls) == 1 and calls[0] == {"dynamic": True}  # tried once per process, then eager for good
    assert sum("no C++ compiler" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.slow
def test_folded_compile_matches_eager():
    """Needs a working torch.compile (a C++ compiler on the CPU); ~10-20 s."""
    from aonet.models import folded as D

    D._COMPILED.clear()
    dec = _randomised_eval_decoder(c_dim=16, hidden_size=32, n_blocks=2)
    c, points = torch.randn(1, 16), torch.rand(3000, 3) - 0.5
    for dtype, tol in ((torch.bfloat16, 0.05), (torch.float32, 1e-4)):
        ref = FoldedDecoder(dec, c, dtype)(points)
        for n in (3000, 1234):  # dynamic shapes: one compilation serves every chunk size
            out = FoldedDecoder(dec, c, dtype, compile=True)(points[:n])
            assert "failed" not in D._COMPILED, D._COMPILED.get("failed")
            assert (out - ref[:n]).abs().max() <= tol * ref.abs().max()


# ------------------------------------------------------------------------------------- fused flag, registry


def _textbook_decoder(dec: OccupancyDecoder, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """ONet's decoder op by op (each CBN + ReLU through `_textbook_cbn_relu`), with `dec`'s modules."""
    net = dec.fc_p(points)
    for block in dec.blocks:
        h = block.fc_0(_textbook_cbn_relu(block.norm_0, net, c))
        net = net + block.fc_1(_textbook_cbn_relu(block.norm_1, h, c))
    return dec.fc_out(_textbook_cbn_relu(dec.norm, net, c)).squeeze(-1)


def _train_steps(
    dec: nn.Module, forward, steps: int = 2
) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
    """`steps` SGD steps of a BCE loss on a seeded batch -> (losses, state dict after the steps). (SGD, not Adam:
    biases that feed a BatchNorm have a zero gradient in exact arithmetic, and Adam would scale its rounding up
    to the learning rate.)"""
    generator = torch.Generator().manual_seed(1)
    points = torch.rand(3, 200, 3, generator=generator) * 1.1 - 0.55
    c = torch.randn(3, 16, generator=generator)
    target = (points.norm(dim=-1) < 0.35).float()
    optimizer = torch.optim.SGD(dec.parameters(), lr=0.1)
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        loss = F.binary_cross_entropy_with_logits(forward(dec, points, c), target)
        loss.backward()
        optimizer.step()
        losses.append(loss.detach())
    return losses, {k: v.clone() for k, v in dec.state_dict().items()}


def test_fused_flag_off_is_the_plain_autograd_path_and_on_agrees_within_rounding():
    """Flag off: the decoder's training steps are bit for bit the op-by-op autograd form. Flag on (the fused
    CBN+ReLU node): the same steps up to float32 rounding. The flag, not the BatchNorm's type, decides."""
    torch.manual_seed(0)
    base = OccupancyDecoder(c_dim=16, hidden_size=32, n_blocks=2).train()
    assert not any(m.fused for m in base.modules() if isinstance(m, ConditionalNorm))  # off unless asked for
    fused = copy.deepcopy(base)
    from aonet.models.fused import set_fused

    assert set_fused(fused, True) == 2 * 2 + 1 and all(
        m.fused for m in fused.modules() if isinstance(m, ConditionalNorm)
    )
    ref_losses, ref_state = _train_steps(copy.deepcopy(base), _textbook_decoder)
    plain_losses, plain_state = _train_steps(copy.deepcopy(base), lambda d, p, c: d(p, c))
    fused_losses, fused_state = _train_steps(fused, lambda d, p, c: d(p, c))
    assert all(torch.equal(a, b) for a, b in zip(plain_losses, ref_losses, strict=True))
    assert all(torch.equal(plain_state[k], ref_state[k]) for k in ref_state)
    for k in ref_state:  # parameters, running statistics and num_batches_tracked
        torch.testing.assert_close(fused_state[k], ref_state[k], atol=1e-5, rtol=1e-5, msg=k)
    torch.testing.assert_close(torch.stack(fused_losses), torch.stack(ref_losses), atol=1e-6, rtol=1e-6)
    # eval mode ignores the flag: identical logits
    points, c = torch.rand(2, 50, 3) - 0.5, torch.randn(2, 16)
    with torch.no_grad():
        on = fused.eval()(points, c)
        set_fused(fused, False)
        assert torch.equal(on, fused(points, c))


def test_fused_flag_refuses_a_replaced_batchnorm_and_adain():
    """A BatchNorm swapped in afterwards (as DDP's cross-rank one) is refused with the flag on, not silently
    computed per process; with the flag off the replacement runs."""

    class OtherBatchNorm(nn.BatchNorm1d):  # a subclass, as a cross-rank BatchNorm would be
        pass

    norm = ConditionalNorm(8, 16, fused=True).train()
    norm.bn = OtherBatchNorm(16, affine=False)
    x, c = torch.randn(2, 30, 16), torch.randn(2, 8)
    with pytest.raises(ValueError, match="set_fused"):
        norm(x, c, relu=True)
    norm.fused = False
    assert norm(x, c, relu=True).shape == (2, 30, 16)
    with pytest.raises(ValueError, match="needs norm='cbn'"):
        ConditionalNorm(8, 16, norm="adain", fused=True)
    from aonet.models.fused import set_fused

    assert set_fused(OccupancyDecoder(c_dim=8, hidden_size=8, norm="adain"), True) == 0


def test_reset_compile_cache_forgets_a_failed_compile(monkeypatch):
    """After a failure the folded decoder stays eager without trying again; `reset_compile_cache` makes the
    next compile=True call try torch.compile once more."""
    from aonet.models import folded as D

    calls = []

    def counting_compile(fn, **kwargs):  # stands in for torch.compile: counts, then runs the plain function
        calls.append(kwargs)
        return fn

    monkeypatch.setattr(D, "_COMPILED", {"failed": "test: no compiler"})
    monkeypatch.setattr(torch, "compile", counting_compile)
    dec = _randomised_eval_decoder(c_dim=16, hidden_size=32, n_blocks=2)
    c, points = torch.randn(1, 16), torch.rand(300, 3) - 0.5
    eager = FoldedDecoder(dec, c)(points)
    assert torch.equal(FoldedDecoder(dec, c, compile=True)(points), eager) and calls == []
    D.reset_compile_cache()
    assert D._COMPILED == {}
    out = FoldedDecoder(dec, c, compile=True)(points)
    out_again = FoldedDecoder(dec, c, compile=True)(points)
    assert len(calls) == 1 and "fn" in D._COMPILED  # compiled once, then cached
    torch.testing.assert_close(out, eager, atol=1e-5, rtol=1e-5)
    assert torch.equal(out, out_again)


class _ToyDecoder(nn.Module):
    """A registered decoder for the tests: logits = MLP([p, c]) (B, T, 3) x (B, c_dim) -> (B, T)."""

    def __init__(self, c_dim: int, hidden: int):
        super().__init__()
        self.fc_in = nn.Linear(3 + c_dim, hidden)
        self.fc_out = nn.Linear(hidden, 1)
        self.scale = nn.Parameter(torch.ones(1))  # a parameter outside any child module

    def forward(self, points: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        x = torch.cat([points, c[:, None].expand(-1, points.shape[1], -1)], dim=-1)  # (B, T, 3 + c_dim)
        return self.scale * self.fc_out(torch.relu(self.fc_in(x))).squeeze(-1)


def test_decoder_registry_builds_saves_and_loads_a_new_decoder(monkeypatch, tmp_path):
    from aonet.checkpoint import load_model, save_model
    from aonet.config import config_from_dict, config_to_dict
    from aonet.convert import onet_incompatibility
    from aonet.models import DECODERS

    assert get_config("onet").model.decoder == "onet" and set(DECODERS) >= {"onet"}
    monkeypatch.setitem(DECODERS, "toy", lambda cfg: _ToyDecoder(cfg.c_dim, cfg.hidden_size))
    cfg = get_config("tiny")
    cfg.model.decoder = "toy"
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    assert isinstance(model.decoder, _ToyDecoder)
    rows = model.parameter_counts()
    assert (
        sum(n for _, n in rows) == n_params(model)
        and ("decoder.fc_in", n_params(model.decoder.fc_in)) in rows
    )
    save_model(model, tmp_path / "run")
    loaded = load_model(tmp_path / "run")
    assert isinstance(loaded.decoder, _ToyDecoder) and loaded.config.decoder == "toy"
    images, points = torch.rand(2, 3, 64, 64), torch.rand(2, 40, 3) - 0.5
    with torch.no_grad():
        assert torch.equal(loaded(points, images), model(points, images))
    assert "'toy'" in onet_incompatibility(model.config)  # not exportable to ONet
    # a config saved before the field existed builds ONet's decoder; an unregistered name is refused
    old = config_to_dict(get_config("tiny").model)
    del old["decoder"]
    assert config_from_dict(old).model.decoder == "onet"
    assert isinstance(build_model(config_from_dict(old)).decoder, OccupancyDecoder)
    with pytest.raises(
        ValueError, match=r"model.decoder = 'nope': no such decoder; registered: onet, xattn, toy"
    ):
        build_model(ModelConfig(decoder="nope"))
