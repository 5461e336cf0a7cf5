"""Training speed path of the CBN decoder: conditional batch norm + ReLU as one autograd node.

`ConditionalNorm(fused=True)` computes relu(gamma(c) * BN(x) + beta(c)) in training mode through `_CBNReLU`
instead of op by op: the same function and gradients with fewer passes over the (B, T, F) activations. It is an
explicit flag, never inferred: whoever trains the model switches it on (`set_fused`; aonet's trainer does so
unless BatchNorm is made cross-rank under DDP, because the node takes batch statistics over its own input only).
"""

from __future__ import annotations

import torch
from torch import nn

from aonet.errors import AonetError


def cbn_relu_train(
    bn: nn.Module, x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, eps: float
) -> torch.Tensor:
    """Training-mode relu(gamma_b * BatchNorm1d(x) + beta_b) as one node; updates `bn`'s running statistics.

    Args:
        bn: the affine-free `torch.nn.BatchNorm1d` whose running mean/var (F,) are updated in place.
        x: features (B, T, F); statistics over all B*T points (biased variance, as BatchNorm in training).
        gamma, beta: per-sample scale and shift (B, F).
        eps: BatchNorm's epsilon.

    Returns:
        (B, T, F) in x's dtype.

    Numerics: float64 matches the op-by-op form to rounding (tests/test_models.py); in float32 / bf16 results
    differ from it by rounding only (one multiply-add instead of a multiply then an add, other summation orders
    in the backward), so a training run with the flag on and one with it off drift apart at rounding level.

    Raises:
        AonetError: `bn` is not a plain BatchNorm1d tracking running statistics (e.g. replaced by a cross-rank
            BatchNorm): turn the flag off first (`set_fused(model, False)`).
    """
    if type(bn) is not nn.BatchNorm1d or not bn.track_running_stats:
        raise AonetError(
            f"fused CBN+ReLU needs a plain BatchNorm1d with running statistics, found {type(bn).__name__}: "
            "call aonet.models.fused.set_fused(model, False) before replacing the decoder's BatchNorm"
        )
    bn.num_batches_tracked.add_(1)
    momentum = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
    return _CBNReLU.apply(x, gamma, beta, bn.running_mean, bn.running_var, momentum, eps)


class _CBNReLU(torch.autograd.Function):
    """y = relu(gamma_b * (x - mean) / sqrt(var + eps) + beta_b), statistics over all B*T points of x (B, T, F).

    The same function and gradients as BatchNorm1d(affine=False) -> per-sample affine -> ReLU, with fewer passes
    over the (B, T, F) activations, where the decoder's training time goes on the CPU: ATen's batch-norm kernels
    (float32 statistics for bf16 activations; they also update the running statistics in place), one
    multiply-add and an in-place ReLU forward; backward, the ReLU mask, the two per-sample sums (d beta_b,
    d gamma_b) and batch-norm's own backward applied to gamma_b * g. Activations keep x's dtype.
    """

    @staticmethod
    def forward(ctx, x, gamma, beta, running_mean, running_var, momentum: float, eps: float):
        f = x.shape[-1]
        xhat, mean, invstd = torch.native_batch_norm(
            x.reshape(-1, f), None, None, running_mean, running_var, True, momentum, eps
        )
        xhat = xhat.view_as(x)
        scale, shift = gamma.to(x.dtype)[:, None], beta.to(x.dtype)[:, None]  # (B, 1, F)
        y = torch.addcmul(shift, xhat, scale).relu_()
        ctx.save_for_backward(x, xhat, y, scale, mean, invstd)
        ctx.eps, ctx.dtypes = eps, (gamma.dtype, beta.dtype)
        return y

    @staticmethod
    def backward(ctx, dy):
        x, xhat, y, scale, mean, invstd = ctx.saved_tensors
        f = x.shape[-1]
        g = torch.ops.aten.threshold_backward(dy, y, 0)  # gradient at the ReLU's input
        dbeta = g.sum(dim=1)  # (B, F)
        dgamma = (g * xhat).sum(dim=1)
        dx = torch.ops.aten.native_batch_norm_backward(
            (g * scale).reshape(-1, f),
            x.reshape(-1, f),
            None,
            None,
            None,
            mean,
            invstd,
            True,
            ctx.eps,
            [True, False, False],
        )[0]
        return dx.view_as(x), dgamma.to(ctx.dtypes[0]), dbeta.to(ctx.dtypes[1]), None, None, None, None


def set_fused(module: nn.Module, enabled: bool = True) -> int:
    """Switch the fused CBN+ReLU training node on or off in every batch-norm `ConditionalNorm` of `module`.

    Args:
        module: a model or decoder (any module; AdaIN norms and other modules are left alone).
        enabled: the new value of each norm's `fused` flag.

    Returns:
        how many norms were set (0 for an AdaIN decoder or a decoder without ConditionalNorm).
    """
    from aonet.models.decoder import ConditionalNorm

    norms = [m for m in module.modules() if isinstance(m, ConditionalNorm) and m.norm == "cbn"]
    for norm in norms:
        norm.fused = enabled
    return len(norms)
