"""Scalar transform, its closed-form inverse, and the two-hot support projection."""

from __future__ import annotations

import math

import pytest
import torch

from ficc_zoo.ez.transforms import (
    inverse_scalar_transform,
    scalar_to_support,
    scalar_transform,
    support_to_scalar,
    value_to_target,
)


def test_scalar_transform_known_values() -> None:
    x = torch.tensor([0.0, 3.0, -3.0, 99.0], dtype=torch.float64)
    expected = [0.0, 1.0 + 0.003, -(1.0 + 0.003), 9.0 + 0.099]
    assert scalar_transform(x).tolist() == pytest.approx(expected, abs=1e-12)


def test_inverse_is_exact_over_many_magnitudes() -> None:
    x = torch.cat([torch.linspace(-1e4, 1e4, 2001), torch.linspace(-2, 2, 401)]).double()
    back = inverse_scalar_transform(scalar_transform(x))
    assert torch.allclose(back, x, rtol=1e-9, atol=1e-7)


def test_two_hot_mass_and_expectation() -> None:
    support = 10
    y = torch.tensor([-10.0, -3.25, 0.0, 0.5, 4.0, 9.99])
    dist = scalar_to_support(y, support)
    bins = torch.arange(-support, support + 1, dtype=torch.float32)
    assert dist.shape == (6, 21)
    assert torch.allclose(dist.sum(-1), torch.ones(6))
    assert torch.allclose((dist * bins).sum(-1), y, atol=1e-6)
    # Two adjacent bins at most; an integer lands on exactly one.
    assert ((dist > 0).sum(-1) <= 2).all()
    assert dist[4, 14].item() == 1.0
    lo, hi = dist[1, 6].item(), dist[1, 7].item()  # -3.25 lies between bins -4 and -3
    assert lo == pytest.approx(0.25) and hi == pytest.approx(0.75)


def test_out_of_support_values_clip_to_the_ends() -> None:
    dist = scalar_to_support(torch.tensor([50.0, -50.0]), 5)
    assert dist[0, -1].item() == 1.0 and dist[1, 0].item() == 1.0


def test_support_round_trip_through_logits() -> None:
    support = 300
    x = torch.tensor([0.0, 1.0, -7.5, 123.4, 2500.0])
    target = value_to_target(x, support)
    logits = torch.log(target.clamp_min(1e-30))
    assert torch.allclose(support_to_scalar(logits, support), x, rtol=1e-4, atol=1e-3)
    assert math.isclose(float(support_to_scalar(torch.zeros(1, 2 * support + 1), support)), 0.0, abs_tol=1e-4)
