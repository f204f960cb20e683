"""Scalar transform of MuZero / EfficientZero and the categorical (two-hot) supports it is used with.

Values and value prefixes are predicted as distributions over the integers ``-S..S`` of the transformed
scalar ``h(x) = sign(x)(sqrt(|x| + 1) - 1) + eps x`` (eps = 0.001), which squashes large returns.
"""

from __future__ import annotations

import torch
from torch import Tensor

EPS = 0.001


def scalar_transform(x: Tensor, eps: float = EPS) -> Tensor:
    """h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x."""
    return torch.sign(x) * (torch.sqrt(torch.abs(x) + 1.0) - 1.0) + eps * x


def inverse_scalar_transform(y: Tensor, eps: float = EPS) -> Tensor:
    """h^-1(y) in closed form (Pohlen et al., 2018), exact up to float rounding."""
    a = torch.sqrt(1.0 + 4.0 * eps * (torch.abs(y) + 1.0 + eps)) - 1.0
    return torch.sign(y) * ((a / (2.0 * eps)) ** 2 - 1.0)


def scalar_to_support(x: Tensor, support: int) -> Tensor:
    """Two-hot projection of already transformed scalars onto ``2 * support + 1`` bins ``-S..S``.

    Values outside the support are clipped to its ends first; the expectation of the result equals
    the (clipped) input exactly.
    """
    x = x.clamp(-float(support), float(support))
    floor = x.floor()
    upper_w = x - floor
    lower_w = 1.0 - upper_w
    idx = (floor + support).long()
    out = x.new_zeros((*x.shape, 2 * support + 1))
    out.scatter_(-1, idx.unsqueeze(-1), lower_w.unsqueeze(-1))
    # At the top bin upper_w is 0, so clamping its index only adds zero mass.
    upper_idx = (idx + 1).clamp(max=2 * support)
    out.scatter_add_(-1, upper_idx.unsqueeze(-1), upper_w.unsqueeze(-1))
    return out


def support_to_scalar(logits: Tensor, support: int) -> Tensor:
    """Expected transformed value under softmax(logits), mapped back through h^-1."""
    probs = torch.softmax(logits, dim=-1)
    bins = torch.arange(-support, support + 1, device=logits.device, dtype=probs.dtype)
    return inverse_scalar_transform((probs * bins).sum(-1))


def value_to_target(x: Tensor, support: int) -> Tensor:
    """Raw scalar targets -> categorical targets: two-hot of h(x)."""
    return scalar_to_support(scalar_transform(x), support)


__all__ = [
    "EPS",
    "inverse_scalar_transform",
    "scalar_to_support",
    "scalar_transform",
    "support_to_scalar",
    "value_to_target",
]
