"""The batched array MCTS against a plain per-node EfficientZero MCTS written here.

The reference below follows the C++ tree of the EfficientZero code node by node (``cnode.cpp``), with
the min-max refresh taken against the true parent and ties broken by the lowest action index, and
calls the model on one node at a time. The model is a small random recurrent network whose outputs
depend on the hidden state, the LSTM state and the action, so any mistake in which state the search
feeds to which leaf, or in the horizon resets, changes the visit counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import torch

from ficc_zoo.errors import ConfigError, DataError
from ficc_zoo.ez.mcts import (
    MCTSConfig,
    RecurrentOutput,
    SearchWorkspace,
    batched_search,
    default_reset_lstm,
    default_stack,
    default_take,
    dirichlet_noise,
    select_action,
)

# ----------------------------------------------------------------------------------------------
# A small random recurrent model, row-independent (sums are left to right) so that calling it on
# one node or on a batch gives the same numbers.


def _mm(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.cumsum(x[:, :, None] * w[None], axis=1)[:, -1]


class ToyModel:
    def __init__(
        self,
        seed: int,
        num_actions: int,
        dim: int = 6,
        lstm_dim: int = 4,
        logit_scale: float = 2.0,
        value_scale: float = 1.0,
    ):
        rng = np.random.default_rng(seed)
        self.A = num_actions
        self.w_h = rng.normal(size=(dim, dim)) * 0.8
        self.emb = rng.normal(size=(num_actions, dim))
        self.w_c = rng.normal(size=(dim, lstm_dim))
        self.w_v = rng.normal(size=(dim, 1))
        self.w_r = rng.normal(size=(lstm_dim, 1))
        self.w_p = rng.normal(size=(dim, num_actions)) * logit_scale
        self.dim, self.lstm_dim = dim, lstm_dim
        self.value_scale = value_scale

    def step(
        self, hidden: np.ndarray, h: np.ndarray, c: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        nh = np.tanh(_mm(hidden, self.w_h) + self.emb[actions])
        nc = 0.6 * c + np.tanh(_mm(nh, self.w_c))
        nhl = np.tanh(nc) + 0.3 * h
        value = 3.0 * self.value_scale * np.tanh(_mm(nh, self.w_v))[:, 0]
        vp = 2.0 * self.value_scale * _mm(nhl, self.w_r)[:, 0]
        logits = _mm(nh, self.w_p)
        return value, vp, logits, nh, nhl, nc

    def recurrent_fn(self, hidden: Any, lstm: Any, actions: np.ndarray) -> RecurrentOutput:
        """Numpy states: hidden (N, D), LSTM a tuple of (1, N, H)."""
        h, c = lstm
        value, vp, logits, nh, nhl, nc = self.step(hidden, h[0], c[0], actions)
        return RecurrentOutput(value, vp, logits, nh, (nhl[None], nc[None]))

    def torch_recurrent_fn(self, hidden: Any, lstm: Any, actions: np.ndarray) -> RecurrentOutput:
        """The same model with torch states and outputs, as the EfficientZero networks hand them over."""
        h, c = lstm
        value, vp, logits, nh, nhl, nc = self.step(hidden.numpy(), h[0].numpy(), c[0].numpy(), actions)
        t = torch.from_numpy
        return RecurrentOutput(t(value), t(vp), t(logits), t(nh), (t(nhl[None]), t(nc[None])))


# ----------------------------------------------------------------------------------------------
# Plain per-node reference.


@dataclass
class Node:
    prior: float
    children: list[Node] = field(default_factory=list)
    visits: int = 0
    value_sum: float = 0.0
    value_prefix: float = 0.0
    is_reset: bool = False
    hidden: Any = None
    lstm: Any = None

    def value(self) -> float:
        return self.value_sum / self.visits if self.visits else 0.0


def _softmax_row(logits: np.ndarray) -> list[float]:
    e = np.exp(logits - logits.max())
    total = 0.0
    for x in e:
        total += float(x)
    return [float(x) / total for x in e]


def _expand(node: Node, vp: float, logits: np.ndarray, hidden: Any, lstm: Any) -> None:
    node.value_prefix, node.hidden, node.lstm = vp, hidden, lstm
    node.children = [Node(p) for p in _softmax_row(logits)]


def _reward(child: Node, parent: Node) -> float:
    return child.value_prefix if parent.is_reset else child.value_prefix - parent.value_prefix


def _min_max(root: Node, gamma: float, defective: bool) -> tuple[float, float]:
    """Edge values of all expanded non-root nodes. ``defective`` reproduces the reference's bug of
    taking each reward against the node popped just before it in its depth-first walk."""
    lo, hi = math.inf, -math.inf
    if defective:
        stack, prev = [root], None
        while stack:
            node = stack.pop()
            if node is not root:
                assert prev is not None
                q = _reward(node, prev) + gamma * node.value()
                lo, hi = min(lo, q), max(hi, q)
            stack.extend(ch for ch in node.children if ch.children)
            prev = node
        return lo, hi
    todo = [root]
    while todo:
        node = todo.pop()
        for ch in node.children:
            if ch.children:
                q = _reward(ch, node) + gamma * ch.value()
                lo, hi = min(lo, q), max(hi, q)
                todo.append(ch)
    return lo, hi


def _mean_q(node: Node, is_root: bool, parent_q: float, gamma: float) -> float:
    total, n = 0.0, 0
    for ch in node.children:
        if ch.visits > 0:
            total += _reward(ch, node) + gamma * ch.value()
            n += 1
    if is_root:
        return total / n if n > 0 else 0.0
    return (parent_q + total) / (n + 1)


def _select(node: Node, lo: float, hi: float, mean_q: float, cfg: MCTSConfig) -> int:
    n_parent = node.visits - 1
    best, best_a = -math.inf, -1
    for a, ch in enumerate(node.children):
        pb_c = math.log((n_parent + cfg.pb_c_base + 1) / cfg.pb_c_base) + cfg.pb_c_init
        pb_c *= math.sqrt(n_parent) / (ch.visits + 1)
        prior_score = pb_c * ch.prior
        v = mean_q if ch.visits == 0 else _reward(ch, node) + cfg.discount * ch.value()
        delta = hi - lo
        if delta > 0:
            v = (v - lo) / max(delta, cfg.min_max_delta)
        v = min(max(v, 0.0), 1.0)
        score = prior_score + v
        if score > best:
            best, best_a = score, a
    return best_a


def reference_search(
    model: ToyModel,
    root_vp: np.ndarray,
    root_logits: np.ndarray,
    root_hidden: np.ndarray,
    root_lstm: tuple[np.ndarray, np.ndarray],
    cfg: MCTSConfig,
    noise: np.ndarray | None,
    defective_min_max: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    B, A = root_logits.shape
    counts, values, qs = np.zeros((B, A), dtype=np.int64), np.zeros(B), np.zeros((B, A))
    gamma = cfg.discount
    for b in range(B):
        root = Node(0.0)
        _expand(
            root,
            float(root_vp[b]),
            root_logits[b],
            root_hidden[b : b + 1],
            (root_lstm[0][:, b : b + 1], root_lstm[1][:, b : b + 1]),
        )
        if noise is not None:
            frac = cfg.root_exploration_fraction
            for ch, nz in zip(root.children, noise[b]):
                ch.prior = ch.prior * (1 - frac) + float(nz) * frac
        root.visits = 1
        for _ in range(cfg.num_simulations):
            lo, hi = _min_max(root, gamma, defective_min_max)
            node, path, parent_q, is_root, action = root, [root], 0.0, True, -1
            while node.children:
                parent_q = _mean_q(node, is_root, parent_q, gamma)
                is_root = False
                action = _select(node, lo, hi, parent_q, cfg)
                node = node.children[action]
                path.append(node)
            parent = path[-2]
            h, c = parent.lstm
            value, vp, logits, nh, nhl, nc = model.step(parent.hidden, h[0], c[0], np.array([action]))
            depth = len(path) - 1
            node.is_reset = depth % cfg.lstm_horizon == 0
            lstm = (nhl[None], nc[None])
            if node.is_reset:
                lstm = (np.zeros_like(lstm[0]), np.zeros_like(lstm[1]))
            _expand(node, float(vp[0]), logits[0], nh, lstm)
            bootstrap = float(value[0])
            for i in range(len(path) - 1, -1, -1):
                path[i].value_sum += bootstrap
                path[i].visits += 1
                if i > 0:
                    bootstrap = _reward(path[i], path[i - 1]) + gamma * bootstrap
        mean_root = _mean_q(root, True, 0.0, gamma)
        for a, ch in enumerate(root.children):
            counts[b, a] = ch.visits
            qs[b, a] = _reward(ch, root) + gamma * ch.value() if ch.visits else mean_root
        values[b] = root.value()
    return counts, values, qs


# ----------------------------------------------------------------------------------------------


def _roots(model: ToyModel, B: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
    rng = np.random.default_rng(seed + 1000)
    hidden = rng.normal(size=(B, model.dim))
    lstm = (rng.normal(size=(1, B, model.lstm_dim)), rng.normal(size=(1, B, model.lstm_dim)))
    vp = rng.normal(size=B) * model.value_scale
    logits = rng.normal(size=(B, model.A)) * 2.0
    return vp, logits, hidden, lstm


CASES = [
    # (seed, B, A, simulations, horizon, noise, logit scale, value scale)
    (0, 4, 18, 50, 5, True, 2.0, 1.0),
    (1, 6, 5, 40, 2, False, 2.0, 1.0),
    (2, 3, 3, 50, 3, True, 6.0, 1.0),
    (3, 8, 7, 30, 5, False, 8.0, 1.0),
    (4, 1, 2, 25, 1, True, 1.0, 1.0),
    # Values spread less than min_max_delta: the denominator floor decides.
    (5, 5, 6, 40, 5, False, 2.0, 0.001),
    (6, 16, 18, 50, 5, True, 3.0, 1.0),
    # Peaked priors and large values: deep trees that cross several horizons.
    (7, 4, 4, 60, 4, False, 10.0, 5.0),
]


@pytest.mark.parametrize(("seed", "B", "A", "sims", "horizon", "use_noise", "scale", "vscale"), CASES)
def test_visit_counts_match_per_node_reference(
    seed: int, B: int, A: int, sims: int, horizon: int, use_noise: bool, scale: float, vscale: float
) -> None:
    model = ToyModel(seed, A, logit_scale=scale, value_scale=vscale)
    cfg = MCTSConfig(num_simulations=sims, lstm_horizon=horizon)
    vp, logits, hidden, lstm = _roots(model, B, seed)
    rng = np.random.default_rng(seed)
    noise = dirichlet_noise(rng, B, A, cfg.root_dirichlet_alpha) if use_noise else None
    out = batched_search(np.zeros(B), vp, logits, hidden, lstm, model.recurrent_fn, cfg, noise=noise)
    ref_counts, ref_values, ref_q = reference_search(model, vp, logits, hidden, lstm, cfg, noise)
    np.testing.assert_array_equal(out.visit_counts, ref_counts)
    np.testing.assert_allclose(out.root_values, ref_values, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(out.q_values, ref_q, rtol=1e-10, atol=1e-10)
    assert out.visit_counts.dtype == np.int64
    assert (out.visit_counts.sum(1) == sims).all()


def test_torch_states_and_explicit_stack_match_numpy_states() -> None:
    """Torch tensors through the default (incremental) pool, and the plain default_stack given
    explicitly, search exactly as numpy states do."""
    model = ToyModel(7, 6, logit_scale=4.0)
    cfg = MCTSConfig(num_simulations=40, lstm_horizon=3)
    vp, logits, hidden, lstm = _roots(model, 5, 7)
    ref = batched_search(np.zeros(5), vp, logits, hidden, lstm, model.recurrent_fn, cfg)
    t_lstm = (torch.from_numpy(lstm[0]), torch.from_numpy(lstm[1]))
    got = batched_search(
        np.zeros(5), vp, logits, torch.from_numpy(hidden), t_lstm, model.torch_recurrent_fn, cfg
    )
    plain = batched_search(
        np.zeros(5), vp, logits, hidden, lstm, model.recurrent_fn, cfg, stack=default_stack, take=default_take
    )
    for res in (got, plain):
        np.testing.assert_array_equal(res.visit_counts, ref.visit_counts)
        np.testing.assert_array_equal(res.root_values, ref.root_values)


def test_torch_only_dtype_states_take_the_torch_path() -> None:
    """bfloat16 has no numpy twin, so its pools are torch tensors moved by torch ops, as on a GPU;
    they must search exactly as the generic stack/take path does with the same states."""
    model = ToyModel(3, 5, logit_scale=4.0)
    cfg = MCTSConfig(num_simulations=30, lstm_horizon=2)
    vp, logits, hidden, lstm = _roots(model, 4, 3)
    bf = torch.bfloat16

    def bf16_fn(hid: Any, lst: Any, actions: np.ndarray) -> RecurrentOutput:
        assert hid.dtype == bf and lst[0].dtype == bf
        value, vp_, pl, nh, nhl, nc = model.step(
            hid.double().numpy(), lst[0][0].double().numpy(), lst[1][0].double().numpy(), actions
        )
        t = torch.from_numpy
        return RecurrentOutput(value, vp_, pl, t(nh).to(bf), (t(nhl[None]).to(bf), t(nc[None]).to(bf)))

    h0 = torch.from_numpy(hidden).to(bf)
    l0 = (torch.from_numpy(lstm[0]).to(bf), torch.from_numpy(lstm[1]).to(bf))
    pooled = batched_search(np.zeros(4), vp, logits, h0, l0, bf16_fn, cfg, workspace=SearchWorkspace())
    generic = batched_search(
        np.zeros(4), vp, logits, h0, l0, bf16_fn, cfg, stack=default_stack, take=default_take
    )
    np.testing.assert_array_equal(pooled.visit_counts, generic.visit_counts)
    np.testing.assert_array_equal(pooled.root_values, generic.root_values)


def test_workspace_reuse_and_custom_reset_give_the_same_search() -> None:
    """One workspace reused by searches of different sizes and state types, and an explicit
    reset_lstm callable, change nothing: stale memory from an earlier search never leaks in."""
    cfg = MCTSConfig(num_simulations=30, lstm_horizon=2)
    ws = SearchWorkspace()
    runs = []
    for seed, B, A in ((0, 5, 6), (1, 3, 4), (0, 5, 6), (2, 7, 6)):
        model = ToyModel(seed, A, logit_scale=4.0)
        vp, logits, hidden, lstm = _roots(model, B, seed)
        fresh = batched_search(
            np.zeros(B), vp, logits, hidden, lstm, model.recurrent_fn, cfg, workspace=SearchWorkspace()
        )
        t_lstm = (torch.from_numpy(lstm[0]), torch.from_numpy(lstm[1]))
        reused = batched_search(
            np.zeros(B),
            vp,
            logits,
            torch.from_numpy(hidden),
            t_lstm,
            model.torch_recurrent_fn,
            cfg,
            workspace=ws,
        )
        again = batched_search(
            np.zeros(B),
            vp,
            logits,
            hidden,
            lstm,
            model.recurrent_fn,
            cfg,
            reset_lstm=default_reset_lstm,
            workspace=ws,
        )
        for res in (reused, again):
            np.testing.assert_array_equal(res.visit_counts, fresh.visit_counts)
            np.testing.assert_array_equal(res.root_values, fresh.root_values)
            np.testing.assert_array_equal(res.q_values, fresh.q_values)
        runs.append(fresh.visit_counts)
    np.testing.assert_array_equal(runs[0], runs[2])
    assert ws.nbytes() > 0
    ws.clear()
    assert ws.nbytes() == 0


def test_lstm_is_zeroed_below_every_horizon_and_root_state_is_kept() -> None:
    """The recurrent function sees a zero LSTM state exactly when the leaf's parent sits at a positive
    multiple of the horizon; the caller's root state reaches the depth-1 leaves untouched."""
    A, B, horizon = 3, 4, 2
    model = ToyModel(11, A, logit_scale=6.0)  # peaked priors: deep trees
    cfg = MCTSConfig(num_simulations=40, lstm_horizon=horizon)
    vp, logits, hidden, lstm = _roots(model, B, 11)
    seen: list[tuple[int, int, bool]] = []  # (root, parent depth, LSTM state is all zero)

    def depth_tracking_fn(hid: Any, lst: Any, actions: np.ndarray) -> RecurrentOutput:
        # The last column of the hidden state counts the depth, so each call knows its parents'.
        parent_depth = hid[:, -1].astype(int)
        for b in range(B):
            if parent_depth[b] == 0:
                np.testing.assert_array_equal(lst[0][0, b], lstm[0][0, b])
                np.testing.assert_array_equal(lst[1][0, b], lstm[1][0, b])
            seen.append((b, int(parent_depth[b]), not lst[0][0, b].any() and not lst[1][0, b].any()))
        out = model.recurrent_fn(hid[:, :-1], lst, actions)
        return out._replace(hidden=np.concatenate([out.hidden, (parent_depth + 1.0)[:, None]], axis=1))

    tagged = np.concatenate([hidden, np.zeros((B, 1))], axis=1)
    out = batched_search(np.zeros(B), vp, logits, tagged, lstm, depth_tracking_fn, cfg)
    for _, depth, zero in seen:
        assert zero == (depth > 0 and depth % horizon == 0)
    assert max(d for _, d, _ in seen) >= 2 * horizon, "the test tree is too shallow to cross two horizons"
    ref = reference_search(model, vp, logits, hidden, lstm, cfg, None)[0]
    np.testing.assert_array_equal(out.visit_counts, ref)


def test_horizon_and_true_parent_change_the_search() -> None:
    """With non-zero value prefixes, the horizon reset and the min-max against the true parent both
    matter: a search without resets, or with the reference's min-max defect, visits differently."""
    A, B = 6, 8
    model = ToyModel(5, A, logit_scale=3.0)
    cfg = MCTSConfig(num_simulations=40, lstm_horizon=2)
    vp, logits, hidden, lstm = _roots(model, B, 5)
    ours = batched_search(np.zeros(B), vp, logits, hidden, lstm, model.recurrent_fn, cfg).visit_counts
    no_reset = MCTSConfig(num_simulations=40, lstm_horizon=1000)
    other = batched_search(np.zeros(B), vp, logits, hidden, lstm, model.recurrent_fn, no_reset).visit_counts
    assert (ours != other).any(axis=1).sum() >= 1
    defect = reference_search(model, vp, logits, hidden, lstm, cfg, None, defective_min_max=True)[0]
    assert (ours != defect).any(axis=1).sum() >= B // 2


def test_root_value_is_shrunk_by_s_over_s_plus_one() -> None:
    """Constant value c and zero rewards: every backup is c (gamma = 1), the root starts with one
    visit at value 0, so its value is c S / (S + 1)."""
    B, A, S, c = 3, 4, 10, 2.5

    def const_fn(hid: Any, lst: Any, actions: np.ndarray) -> RecurrentOutput:
        n = actions.shape[0]
        return RecurrentOutput(np.full(n, c), np.zeros(n), np.zeros((n, A)), hid, lst)

    cfg = MCTSConfig(num_simulations=S, discount=1.0)
    out = batched_search(np.zeros(B), np.zeros(B), np.zeros((B, A)), np.zeros((B, 2)), None, const_fn, cfg)
    np.testing.assert_allclose(out.root_values, c * S / (S + 1))
    assert (out.visit_counts.sum(1) == S).all()
    visited = out.visit_counts > 0
    np.testing.assert_allclose(out.q_values[visited], c)
    np.testing.assert_allclose(out.q_values[~visited], c)  # the root's mean Q


def test_zero_simulations_and_bad_inputs() -> None:
    model = ToyModel(0, 4)
    vp, logits, hidden, lstm = _roots(model, 2, 0)
    out = batched_search(
        np.zeros(2), vp, logits, hidden, lstm, model.recurrent_fn, MCTSConfig(num_simulations=0)
    )
    assert out.visit_counts.shape == (2, 4) and not out.visit_counts.any()
    np.testing.assert_array_equal(out.root_values, 0.0)
    cfg = MCTSConfig(num_simulations=3)
    with pytest.raises(DataError, match="noise"):
        batched_search(np.zeros(2), vp, logits, hidden, lstm, model.recurrent_fn, cfg, noise=np.ones((2, 3)))
    with pytest.raises(DataError, match="root_value_prefix"):
        batched_search(np.zeros(2), np.zeros(3), logits, hidden, lstm, model.recurrent_fn, cfg)

    def short_fn(hid: Any, lst: Any, actions: np.ndarray) -> RecurrentOutput:
        out = model.recurrent_fn(hid, lst, actions)
        return out._replace(policy_logits=out.policy_logits[:, :2])

    with pytest.raises(DataError, match="policy_logits"):
        batched_search(np.zeros(2), vp, logits, hidden, lstm, short_fn, cfg)

    def nan_fn(hid: Any, lst: Any, actions: np.ndarray) -> RecurrentOutput:
        out = model.recurrent_fn(hid, lst, actions)
        return out._replace(value=np.full_like(out.value, np.nan))

    with pytest.raises(DataError, match="NaN"):
        batched_search(np.zeros(2), vp, logits, hidden, lstm, nan_fn, cfg)
    empty = batched_search(np.zeros(0), np.zeros(0), np.zeros((0, 4)), hidden[:0], None, nan_fn, cfg)
    assert empty.visit_counts.shape == (0, 4) and empty.root_values.shape == (0,)
    for bad in ({"lstm_horizon": 0}, {"discount": 0.0}, {"num_simulations": -1}, {"min_max_delta": 0.0}):
        with pytest.raises(ConfigError):
            MCTSConfig(**bad)  # type: ignore[arg-type]


def test_default_pool_layout_for_tensors_tuples_and_arrays() -> None:
    rng = np.random.default_rng(0)
    batches = [rng.normal(size=(3, 2)) for _ in range(4)]
    lstms = [(torch.randn(1, 3, 5), torch.randn(1, 3, 5)) for _ in range(4)]
    sim, b = np.array([3, 0, 2]), np.array([0, 1, 2])
    got = default_take(default_stack(batches), sim, b)
    np.testing.assert_array_equal(got, np.stack([batches[s][i] for s, i in zip(sim, b)]))
    h, c = default_take(default_stack(lstms), sim, b)
    assert h.shape == (1, 3, 5) and h.is_contiguous()
    for j, (s, i) in enumerate(zip(sim, b)):
        assert torch.equal(h[0, j], lstms[s][0][0, i]) and torch.equal(c[0, j], lstms[s][1][0, i])
    mask = np.array([True, False, True])
    zh, zc = default_reset_lstm(lstms[0], mask)
    assert not zh[:, mask].any() and torch.equal(zh[:, 1], lstms[0][0][:, 1])
    assert not zc[:, mask].any() and torch.equal(zc[:, 1], lstms[0][1][:, 1])
    za = default_reset_lstm(batches[0], mask)
    assert not za[mask].any() and np.array_equal(za[1], batches[0][1])


def test_dirichlet_noise_is_reproducible_distributions() -> None:
    a = dirichlet_noise(np.random.default_rng(3), 5, 18, 0.3)
    b = dirichlet_noise(np.random.default_rng(3), 5, 18, 0.3)
    assert a.shape == (5, 18)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a.sum(1), 1.0)
    assert (a >= 0).all()


def test_select_action_argmax_and_temperature_sampling() -> None:
    rng = np.random.default_rng(0)
    counts = np.array([[1, 5, 5, 0], [0, 0, 3, 1]])
    np.testing.assert_array_equal(select_action(counts, 0.0, rng), [1, 2])
    assert select_action(np.array([2, 7, 7]), 0.0, rng) == 1
    n = 40_000
    row = np.array([1, 3, 0, 6])
    draws = select_action(np.tile(row, (n, 1)), 1.0, rng)
    freq = np.bincount(draws, minlength=4) / n
    np.testing.assert_allclose(freq, row / row.sum(), atol=0.01)
    assert freq[2] == 0.0
    draws = select_action(np.tile(row, (n, 1)), 0.5, rng)
    freq = np.bincount(draws, minlength=4) / n
    np.testing.assert_allclose(freq, row**2 / (row**2).sum(), atol=0.01)
    # Tiny temperatures approach the argmax without overflowing.
    assert (select_action(np.tile(row, (100, 1)), 0.01, rng) == 3).all()
    with pytest.raises(DataError):
        select_action(np.zeros((2, 3)), 1.0, rng)
    with pytest.raises(ConfigError):
        select_action(row, -1.0, rng)
