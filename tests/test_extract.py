"""Tests for aonet.extract: a model's code as a field (folded decoder, checked bf16, refinement, compile)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aonet.extract import ModelField
from aonet.geometry import probability_to_logit
from aonet.mise import extract_mesh

LEVEL = probability_to_logit(0.2)


def test_model_field_decodes_one_code():
    class Toy(torch.nn.Module):
        def decode(self, points, code):  # (B, T, 3), (B, C) -> (B, T)
            return 50.0 * (code[:, :1] - points.norm(dim=-1)) + LEVEL

    field = ModelField(Toy(), torch.tensor([0.4, 0.0]))
    mesh, stats = extract_mesh(field)
    assert stats["points_evaluated"] == 163261
    assert abs(mesh.volume / (4 / 3 * math.pi * 0.4**3) - 1) < 0.005
    mesh_bf16, _ = extract_mesh(ModelField(Toy(), torch.tensor([0.4, 0.0]), bf16=True))
    assert abs(mesh_bf16.volume / mesh.volume - 1) < 0.01


class _DecoderOnly(torch.nn.Module):
    """An OccupancyNetwork stand-in: a randomised eval-mode CBN decoder whose field crosses the surface level."""

    def __init__(self, flat: bool = False):
        super().__init__()
        from aonet.models.decoder import OccupancyDecoder

        torch.manual_seed(0)
        self.decoder = OccupancyDecoder(c_dim=16, hidden_size=64, n_blocks=3)
        with torch.no_grad():
            for p in self.decoder.parameters():
                p.add_(torch.randn_like(p) * 0.1)
            # structure at the scale of a few cells; or, like random weights, a field that barely depends on the
            # point: every logit within bf16's error of the level
            self.decoder.fc_p.weight.mul_(1e-4 if flat else 20.0)
        self.decoder.eval()
        self.code = torch.randn(16)
        points = torch.rand(20000, 3) * 1.1 - 0.55
        with torch.no_grad():  # put the level at the median logit, so about half the box is inside
            self.decoder.fc_out.bias += LEVEL - self.decode(points[None], self.code[None])[0].median()

    def decode(self, points, code):
        return self.decoder(points, code)


def test_checked_bf16_keeps_every_fp32_decision():
    model = _DecoderOnly()
    points = torch.rand(50000, 3) * 1.1 - 0.55
    fp32 = ModelField(model, model.code).evaluate(points, chunk=4096)
    checked = ModelField(model, model.code, bf16=True)
    checked.level = LEVEL
    logits = checked.evaluate(points, chunk=4096)
    unchecked = ModelField(model, model.code, bf16=True, check_bf16=False).evaluate(points, chunk=4096)
    assert 0 < (unchecked - fp32).abs().max() < 1.0  # bf16 really differs from fp32 ...
    assert checked.bf16 and 0 < checked.points_rechecked < len(points) // 2
    assert torch.equal(logits > LEVEL, fp32 > LEVEL)  # ... but not in any inside/outside decision
    near = (fp32 - LEVEL).abs() < checked.margin / 2  # points this close were recomputed: fp32 values exactly
    assert near.any() and torch.equal(logits[near], fp32[near])


def test_checked_bf16_gives_up_on_a_flat_field():
    model = _DecoderOnly(flat=True)
    points = torch.rand(20000, 3) * 1.1 - 0.55
    field = ModelField(model, model.code, bf16=True)
    field.level = LEVEL
    field.evaluate(points, chunk=4096)
    assert not field.bf16  # more than half needed fp32: the rest of the extraction runs in fp32
    torch.testing.assert_close(field.evaluate(points, chunk=4096), ModelField(model, model.code)(points))


def test_refinement_through_a_model_field():
    """The folded decoder has no autograd; refinement must still get gradients (it used to raise)."""
    from aonet.extract import ExtractOptions

    model = _DecoderOnly()
    plain, _ = ExtractOptions(resolution0=16, upsampling_steps=1, bf16=False).extract(model, model.code)
    refined, stats = ExtractOptions(resolution0=16, upsampling_steps=1, refine_steps=3).extract(
        model, model.code
    )
    assert stats["seconds"]["refine"] > 0 and len(refined.faces) == len(plain.faces)
    assert not np.allclose(refined.vertices, plain.vertices)


@pytest.mark.parametrize("bf16", [False, True])
def test_compile_option_reaches_the_main_decoding_path(bf16, monkeypatch):
    """ExtractOptions(compile=True) compiles the path that decodes every point (bf16 when on), not the fp32
    re-check; with torch.compile unusable the mesh is the eager one."""
    from aonet.extract import ExtractOptions
    from aonet.models import folded as D

    monkeypatch.setattr(D, "_COMPILED", {"failed": "test: no compiler"})
    model = _DecoderOnly()
    field = ModelField(model, model.code, bf16=bf16, compile=True)
    assert field._folded[bf16].compile and (not bf16 or not field._folded[False].compile)
    options = dict(resolution0=16, upsampling_steps=1, bf16=bf16)
    compiled, _ = ExtractOptions(**options, compile=True).extract(model, model.code)
    eager, _ = ExtractOptions(**options).extract(model, model.code)
    assert np.array_equal(compiled.faces, eager.faces) and np.allclose(compiled.vertices, eager.vertices)
