"""Metrics on cases with known answers: a perfect inverse model, a constant one, a random one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ficc_zoo import metrics as M

A, K, N = 4, 8, 4000


@pytest.fixture
def actions() -> np.ndarray:
    return np.random.default_rng(0).integers(0, A, size=N)


def test_perfect_inverse_model(actions: np.ndarray) -> None:
    # Codes are a renaming of the actions: everything is recoverable.
    codes = np.array([5, 2, 7, 0])[actions]
    half = N // 2
    acc = M.counting_accuracy(codes[:half], actions[:half], codes[half:], actions[half:], K, A)
    assert acc == 1.0
    assert M.nmi(codes, actions) == pytest.approx(1.0)
    assert M.conditional_entropy(codes, actions) == pytest.approx(0.0, abs=1e-12)
    assert M.mutual_information(codes, actions) == pytest.approx(math.log(A), rel=0.01)
    assert M.perplexity(codes, K) == pytest.approx(A, rel=0.02)
    assert M.active_codes(codes, K) == A
    assert not M.is_collapsed(M.perplexity(codes, K))
    assert M.adapter_purity(codes, actions, {0: 5, 1: 2, 2: 7, 3: 0}) == 1.0
    assert M.adapter_purity(codes, actions, {0: 2, 1: 5, 2: 7, 3: 0}) == pytest.approx(0.5, abs=0.03)


def test_constant_model_is_a_collapse(actions: np.ndarray) -> None:
    codes = np.full(N, 3)
    half = N // 2
    acc = M.counting_accuracy(codes[:half], actions[:half], codes[half:], actions[half:], K, A)
    # Knowing nothing, the best is the majority action of the train split.
    train_major = np.bincount(actions[:half]).argmax()
    assert acc == pytest.approx(float((actions[half:] == train_major).mean()))
    assert M.nmi(codes, actions) == 0.0
    assert M.mutual_information(codes, actions) == pytest.approx(0.0, abs=1e-12)
    assert M.conditional_entropy(codes, actions) == pytest.approx(0.0, abs=1e-12)
    assert M.perplexity(codes, K) == pytest.approx(1.0)
    assert M.active_codes(codes, K) == 1
    assert M.is_collapsed(M.perplexity(codes, K))


def test_random_model_scores_chance(actions: np.ndarray) -> None:
    codes = np.random.default_rng(1).integers(0, K, size=N)
    half = N // 2
    acc = M.counting_accuracy(codes[:half], actions[:half], codes[half:], actions[half:], K, A)
    assert abs(acc - 1 / A) < 0.04
    assert M.nmi(codes, actions) < 0.01
    assert M.conditional_entropy(codes, actions) == pytest.approx(math.log(K), rel=0.02)
    assert M.perplexity(codes, K) == pytest.approx(K, rel=0.02)
    assert M.majority_rate(actions) == pytest.approx(1 / A, abs=0.03)


def test_counting_table_and_unseen_codes() -> None:
    codes = np.array([0, 0, 1, 1, 1, 2])
    actions = np.array([1, 1, 0, 2, 2, 1])
    table = M.counting_table(codes, actions, num_codes=4, num_actions=3)
    assert table.shape == (3, 4)
    assert table.tolist() == [[0, 1, 0, 0], [2, 0, 1, 0], [0, 2, 0, 0]]
    # Code 3 never appears in training: it predicts the overall majority action (1).
    assert M.code_to_action(codes, actions, 4, 3).tolist() == [1, 2, 1, 1]
    assert M.counting_accuracy(
        codes, actions, np.array([3, 0, 1]), np.array([1, 1, 0]), 4, 3
    ) == pytest.approx(2 / 3)


def test_linear_probe_separable_and_random() -> None:
    rng = np.random.default_rng(2)
    y = rng.integers(0, A, size=1200)
    centres = np.eye(A, 5) * 6.0
    x = centres[y] + rng.normal(size=(1200, 5))
    acc = M.linear_probe_accuracy(x[:600], y[:600], x[600:], y[600:], A)
    assert acc > 0.97
    noise = rng.normal(size=(1200, 5))
    acc_noise = M.linear_probe_accuracy(noise[:600], y[:600], noise[600:], y[600:], A)
    assert abs(acc_noise - 1 / A) < 0.07
    # Constant features: no information, and no division by a zero std either.
    flat = np.ones((1200, 3))
    assert (
        M.linear_probe_accuracy(flat[:600], y[:600], flat[600:], y[600:], A)
        <= M.majority_rate(y[600:]) + 1e-9
    )


def test_identifiability_ceiling_and_r() -> None:
    uniform = np.full(4, 0.25)
    # Spec example: actions 0 and 1 give the same next frame; 2 and 3 are distinguishable.
    assert M.identifiability_ceiling([[[0, 1], [2], [3]]], uniform) == pytest.approx(0.75)
    # Averaged over states; all-distinct groups reach 1.
    assert M.identifiability_ceiling([[[0, 1], [2], [3]], [[0], [1], [2], [3]]], uniform) == pytest.approx(
        0.875
    )
    # A skewed policy: the best guess in {0, 1} is the likelier action.
    skew = np.array([0.7, 0.1, 0.1, 0.1])
    assert M.identifiability_ceiling([[[0, 1], [2, 3]]], skew) == pytest.approx(0.8)
    assert math.isnan(M.identifiability_ceiling([], uniform))
    assert M.ceiling_normalised(0.75, 0.25, 0.75) == pytest.approx(1.0)
    assert M.ceiling_normalised(0.25, 0.25, 0.75) == pytest.approx(0.0)
    assert M.ceiling_normalised(0.5, 0.25, 0.75) == pytest.approx(0.5)
    assert math.isnan(M.ceiling_normalised(0.5, 0.25, None))
    assert math.isnan(M.ceiling_normalised(0.5, 0.25, 0.25))


def test_cosine_and_transfer() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 4, 3, 3))
    assert M.cosine_similarity(x, x) == pytest.approx(1.0)
    assert M.cosine_similarity(x, -x) == pytest.approx(-1.0)
    assert M.cosine_similarity(x, 2.5 * x) == pytest.approx(1.0)
    assert M.transfer_ratio(0.9, 0.9, 0.5) == pytest.approx(1.0)
    assert M.transfer_ratio(0.9, 0.5, 0.5) == pytest.approx(0.0)
    assert M.transfer_ratio(0.9, 0.7, 0.5) == pytest.approx(0.5)
    assert math.isnan(M.transfer_ratio(0.5, 0.6, 0.5))
    # Random codes beating inferred ones: no control to transfer.
    assert math.isnan(M.transfer_ratio(0.4, 0.6, 0.5))


def test_changed_pixel_f1() -> None:
    rng = np.random.default_rng(4)
    true = np.zeros((20, 1, 16, 16))
    true[:, :, 3, 4] = 0.8
    true[:, :, 9, 9] = -0.6
    assert M.changed_pixel_f1(true, true) == {"brightened": 1.0, "darkened": 1.0, "changed": 1.0}
    # Predicting "nothing changes" (copying the last frame) finds none of the changes.
    assert M.changed_pixel_f1(np.zeros_like(true), true)["changed"] == 0.0
    # Sign errors: brightening where the truth darkens.
    assert M.changed_pixel_f1(-true, true)["changed"] == 0.0
    # Half of the changed pixels found, none invented: F1 = 2 * 0.5 / 1.5.
    half = true.copy()
    half[:, :, 9, 9] = 0.0
    assert M.changed_pixel_f1(half, true)["changed"] == pytest.approx(2 / 3)
    # Sub-threshold noise is not a change.
    noisy = true + rng.uniform(-0.05, 0.05, size=true.shape)
    assert M.changed_pixel_f1(noisy, true)["changed"] == 1.0
    # Counts summed over batches give the F1 of the whole set.
    summed = M.change_counts(half[:7], true[:7]) + M.change_counts(half[7:], true[7:])
    assert M.f1_from_counts(summed) == M.changed_pixel_f1(half, true)
    # Nothing to find and nothing found is perfect.
    assert M.f1_score(np.zeros(5, bool), np.zeros(5, bool)) == 1.0


def test_psnr_and_gain() -> None:
    target = np.full((4, 1, 8, 8), 0.5)
    assert M.psnr(target + 0.1, target) == pytest.approx(20.0)
    assert M.psnr(target, target) == pytest.approx(120.0)
    last = target + 0.1
    better = target + 0.01
    assert M.psnr_gain(better, target, last) == pytest.approx(20.0)
    assert M.psnr_gain(last, target, last) == pytest.approx(0.0)


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="same length"):
        M.nmi(np.zeros(3, int), np.zeros(4, int))
    with pytest.raises(ValueError, match="negative"):
        M.counting_table(np.array([0, 1]), np.array([-1, 0]))
    with pytest.raises(ValueError, match="integers"):
        M.perplexity(np.array([0.5, 1.0]), 4)
