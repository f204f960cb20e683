"""Metrics that judge a pretrained FICC model without training an agent (``shared/spec/evaluation.md``).

Pure functions on numpy arrays: no model, no files. Codes are integers in [0, K), actions integers in
[0, A); entropies are in nats. ``ficc_zoo.evaluate`` gathers the arrays these functions consume.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: A code counts as active when it labels at least this fraction of transitions.
ACTIVE_CODE_FRACTION = 0.01
#: Perplexity at or below this means the codebook collapsed onto (about) one code.
COLLAPSE_PERPLEXITY = 1.5


def _labels(x: ArrayLike, name: str) -> NDArray[np.int64]:
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-d array of integer labels, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    if arr.size and arr.min() < 0:
        raise ValueError(f"{name} holds negative labels; drop invalid transitions first")
    return arr.astype(np.int64, copy=False)


def _pair(codes: ArrayLike, actions: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    c, a = _labels(codes, "codes"), _labels(actions, "actions")
    if c.shape != a.shape:
        raise ValueError(f"codes {c.shape} and actions {a.shape} must have the same length")
    return c, a


def _entropy(p: NDArray[np.float64]) -> float:
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def counting_table(
    codes: ArrayLike, actions: ArrayLike, num_codes: int | None = None, num_actions: int | None = None
) -> NDArray[np.int64]:
    """Counts C[a, k] of (true action, code) pairs: the adapter's statistic (Algorithm 1 of the paper)."""
    c, a = _pair(codes, actions)
    k = max(num_codes or 0, int(c.max()) + 1 if c.size else 0)
    n_a = max(num_actions or 0, int(a.max()) + 1 if a.size else 0)
    table = np.zeros((n_a, k), dtype=np.int64)
    np.add.at(table, (a, c), 1)
    return table


def code_usage(codes: ArrayLike, num_codes: int) -> NDArray[np.float64]:
    """Fraction of transitions labelled with each code."""
    c = _labels(codes, "codes")
    counts = np.bincount(c, minlength=num_codes).astype(np.float64)
    return counts / max(counts.sum(), 1.0)


def perplexity(codes: ArrayLike, num_codes: int) -> float:
    """exp(H(code)): 1 for a collapsed codebook, K when all K codes are used equally."""
    return math.exp(_entropy(code_usage(codes, num_codes)))


def active_codes(codes: ArrayLike, num_codes: int, min_fraction: float = ACTIVE_CODE_FRACTION) -> int:
    """Number of codes that label at least ``min_fraction`` of the transitions."""
    return int((code_usage(codes, num_codes) >= min_fraction).sum())


def is_collapsed(perplexity_value: float) -> bool:
    return perplexity_value <= COLLAPSE_PERPLEXITY


def mutual_information(codes: ArrayLike, actions: ArrayLike) -> float:
    """I(code; action) in nats, from the empirical joint distribution."""
    table = counting_table(codes, actions).astype(np.float64)
    n = table.sum()
    if n == 0:
        return 0.0
    joint = table / n
    pa, pc = joint.sum(1), joint.sum(0)
    return max(_entropy(pa) + _entropy(pc) - _entropy(joint.ravel()), 0.0)


def nmi(codes: ArrayLike, actions: ArrayLike) -> float:
    """Normalised mutual information I / ((H(code) + H(action)) / 2), in [0, 1].

    1 when codes and actions determine each other (up to renaming), 0 when independent. Two constant
    labellings agree perfectly (1); a constant one against a varying one carries no information (0).
    """
    table = counting_table(codes, actions).astype(np.float64)
    n = table.sum()
    if n == 0:
        return 0.0
    joint = table / n
    h_a, h_c = _entropy(joint.sum(1)), _entropy(joint.sum(0))
    if h_a == 0.0 and h_c == 0.0:
        return 1.0
    if h_a == 0.0 or h_c == 0.0:
        return 0.0
    mi = max(h_a + h_c - _entropy(joint.ravel()), 0.0)
    return min(mi / (0.5 * (h_a + h_c)), 1.0)


def conditional_entropy(codes: ArrayLike, actions: ArrayLike) -> float:
    """H(code | action) in nats: 0 when every action always yields the same code."""
    table = counting_table(codes, actions).astype(np.float64)
    n = table.sum()
    if n == 0:
        return 0.0
    joint = table / n
    return max(_entropy(joint.ravel()) - _entropy(joint.sum(1)), 0.0)


def code_to_action(
    train_codes: ArrayLike, train_actions: ArrayLike, num_codes: int, num_actions: int
) -> NDArray[np.int64]:
    """For each code the most frequent true action on the train split (lowest action on ties).

    Codes never seen in training predict the overall most frequent action, which is what a predictor
    with no information would say.
    """
    table = counting_table(train_codes, train_actions, num_codes, num_actions)
    fallback = int(np.argmax(table.sum(1))) if table.sum() else 0
    pred = np.argmax(table, axis=0)
    pred[table.sum(0) == 0] = fallback
    return pred.astype(np.int64)


def counting_accuracy(
    train_codes: ArrayLike,
    train_actions: ArrayLike,
    test_codes: ArrayLike,
    test_actions: ArrayLike,
    num_codes: int,
    num_actions: int,
) -> float:
    """Accuracy of predicting the true action as the most frequent action of its code (fitted on train)."""
    tc, ta = _pair(test_codes, test_actions)
    if tc.size == 0:
        return float("nan")
    table = code_to_action(train_codes, train_actions, max(num_codes, int(tc.max()) + 1), num_actions)
    return float((table[tc] == ta).mean())


def majority_rate(actions: ArrayLike) -> float:
    """Accuracy of always guessing the most frequent action: chance level for any inverse model."""
    a = _labels(actions, "actions")
    if a.size == 0:
        return float("nan")
    return float(np.bincount(a).max() / a.size)


def adapter_purity(codes: ArrayLike, actions: ArrayLike, mapping: Mapping[int, int]) -> float:
    """P(code = M(a) | a), averaged over transitions: how often the LAG agrees with the adapter."""
    c, a = _pair(codes, actions)
    if c.size == 0:
        return float("nan")
    lookup = np.full(int(a.max()) + 1, -1, dtype=np.int64)
    for action, code in mapping.items():
        if 0 <= int(action) < lookup.size:
            lookup[int(action)] = int(code)
    return float((lookup[a] == c).mean())


def linear_probe_accuracy(
    train_x: ArrayLike,
    train_y: ArrayLike,
    test_x: ArrayLike,
    test_y: ArrayLike,
    num_classes: int,
    l2: float = 1e-3,
    max_iter: int = 200,
) -> float:
    """Test accuracy of a multinomial logistic regression fitted on standardised train features.

    Full-batch L-BFGS in float64 (the problem is convex, so the result does not depend on a seed).
    """
    import torch

    xtr = np.asarray(train_x, dtype=np.float64).reshape(len(train_x), -1)  # type: ignore[arg-type]
    xte = np.asarray(test_x, dtype=np.float64).reshape(len(test_x), -1)  # type: ignore[arg-type]
    ytr, yte = _labels(train_y, "train_y"), _labels(test_y, "test_y")
    if xtr.shape[0] != ytr.size or xte.shape[0] != yte.size:
        raise ValueError("features and labels must have the same number of rows")
    if yte.size == 0:
        return float("nan")
    if ytr.size == 0:
        return majority_rate(yte)
    mean, std = xtr.mean(0), xtr.std(0)
    std[std < 1e-12] = 1.0
    xtr_t = torch.from_numpy((xtr - mean) / std)
    xte_t = torch.from_numpy((xte - mean) / std)
    ytr_t = torch.from_numpy(ytr)
    n_cls = max(num_classes, int(ytr.max()) + 1, int(yte.max()) + 1)
    weight = torch.zeros(xtr_t.shape[1], n_cls, dtype=torch.float64, requires_grad=True)
    bias = torch.zeros(n_cls, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([weight, bias], max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = xtr_t @ weight + bias
        loss = torch.nn.functional.cross_entropy(logits, ytr_t) + l2 * weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        pred = (xte_t @ weight + bias).argmax(1).numpy()
    return float((pred == yte).mean())


def identifiability_ceiling(
    groups_per_state: Sequence[Sequence[Sequence[int]]], action_probs: ArrayLike
) -> float:
    """Best accuracy any inverse model of (o_t, o_{t+1}) can reach, averaged over recorded states.

    At a state whose actions fall into groups with identical next frames, the best guess inside a group
    is its most likely action, so the state's ceiling is sum over groups of max P(a in group). For a
    uniform policy this is E[1 / |group(a)|], the number in ``shared/spec/evaluation.md``.
    """
    p = np.asarray(action_probs, dtype=np.float64)
    if not groups_per_state:
        return float("nan")
    total = 0.0
    for groups in groups_per_state:
        total += sum(float(p[list(g)].max()) for g in groups if len(g))
    return total / len(groups_per_state)


def ceiling_normalised(accuracy: float, chance: float, ceiling: float | None) -> float:
    """r = (acc - chance) / (ceiling - chance): 0 at chance, 1 at the identifiability ceiling."""
    if ceiling is None or not math.isfinite(ceiling) or ceiling - chance <= 1e-9:
        return float("nan")
    return (accuracy - chance) / (ceiling - chance)


def cosine_similarity(a: ArrayLike, b: ArrayLike) -> float:
    """Mean row-wise cosine similarity of two (N, ...) arrays (rows flattened)."""
    x = np.asarray(a, dtype=np.float64).reshape(np.shape(a)[0], -1)
    y = np.asarray(b, dtype=np.float64).reshape(np.shape(b)[0], -1)
    num = (x * y).sum(1)
    den = np.linalg.norm(x, axis=1) * np.linalg.norm(y, axis=1)
    return float((num / np.maximum(den, 1e-12)).mean())


def transfer_ratio(inferred: float, adapter: float, random: float, min_gap: float = 1e-3) -> float:
    """(b - c) / (a - c): 1 when adapter codes of the true actions drive D as well as inferred codes.

    Undefined (NaN) unless inferred codes beat random ones by ``min_gap``: without a gap there is no
    control for the adapter to transfer.
    """
    gap = inferred - random
    if gap <= min_gap:
        return float("nan")
    return (adapter - random) / gap


def change_masks(diff: ArrayLike, threshold: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Brightened (diff > t) and darkened (diff < -t) pixel masks of a signed difference in [-1, 1]."""
    d = np.asarray(diff)
    return d > threshold, d < -threshold


def f1_score(pred: ArrayLike, target: ArrayLike) -> float:
    """F1 of a boolean prediction against a boolean target; 1 when both are empty (nothing to find)."""
    p, t = np.asarray(pred, dtype=bool), np.asarray(target, dtype=bool)
    tp = int((p & t).sum())
    denom = int(p.sum()) + int(t.sum())
    return 1.0 if denom == 0 else 2.0 * tp / denom


def change_counts(pred_diff: ArrayLike, true_diff: ArrayLike, threshold: float = 0.1) -> NDArray[np.int64]:
    """Counts [[tp, predicted, true] for brightened, same for darkened]: sums over batches stay exact."""
    pb, pd = change_masks(pred_diff, threshold)
    tb, td = change_masks(true_diff, threshold)
    return np.array(
        [
            [int((pb & tb).sum()), int(pb.sum()), int(tb.sum())],
            [int((pd & td).sum()), int(pd.sum()), int(td.sum())],
        ],
        dtype=np.int64,
    )


def _f1(tp: int, n_pred: int, n_true: int) -> float:
    return 1.0 if n_pred + n_true == 0 else 2.0 * tp / (n_pred + n_true)


def f1_from_counts(counts: ArrayLike) -> dict[str, float]:
    """Brightened, darkened and pooled ("changed") F1 from :func:`change_counts` output."""
    c = np.asarray(counts, dtype=np.int64).reshape(2, 3)
    both = c.sum(0)
    return {"brightened": _f1(*c[0]), "darkened": _f1(*c[1]), "changed": _f1(*both)}


def changed_pixel_f1(pred_diff: ArrayLike, true_diff: ArrayLike, threshold: float = 0.1) -> dict[str, float]:
    """F1 of predicted brightened / darkened pixel maps against the true ones (and both pooled).

    Plain PSNR rewards copying the last frame (only ~1% of Atari pixels change per step); this scores
    only the pixels that change. ``threshold`` is on the [-1, 1] difference scale.
    """
    return f1_from_counts(change_counts(pred_diff, true_diff, threshold))


def psnr_from_mse(mse: float, peak: float = 1.0) -> float:
    """PSNR in dB of a mean squared error (floored at 1e-12, i.e. 120 dB for a perfect match)."""
    return 10.0 * math.log10(peak * peak / max(mse, 1e-12))


def psnr(pred: ArrayLike, target: ArrayLike, peak: float = 1.0) -> float:
    """PSNR in dB from the MSE pooled over all images (so unchanged frames do not give infinities)."""
    x = np.asarray(pred, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    return psnr_from_mse(float(((x - y) ** 2).mean()), peak)


def psnr_gain(pred: ArrayLike, target: ArrayLike, last_frame: ArrayLike, peak: float = 1.0) -> float:
    """PSNR of the prediction minus PSNR of copying the last observed frame (dB; > 0 beats copying)."""
    return psnr(pred, target, peak) - psnr(last_frame, target, peak)


__all__ = [
    "ACTIVE_CODE_FRACTION",
    "COLLAPSE_PERPLEXITY",
    "active_codes",
    "adapter_purity",
    "ceiling_normalised",
    "change_counts",
    "change_masks",
    "changed_pixel_f1",
    "code_to_action",
    "code_usage",
    "conditional_entropy",
    "cosine_similarity",
    "counting_accuracy",
    "counting_table",
    "f1_from_counts",
    "f1_score",
    "identifiability_ceiling",
    "is_collapsed",
    "linear_probe_accuracy",
    "majority_rate",
    "mutual_information",
    "nmi",
    "perplexity",
    "psnr",
    "psnr_from_mse",
    "psnr_gain",
    "transfer_ratio",
]
