"""Batched EfficientZero MCTS written as numpy array operations over ``[nodes * roots, actions]``.

Every simulation expands exactly one new node per root, so node ``k`` of every tree is created by
simulation ``k`` (node 0 is the root) and all per-node data live in flat arrays indexed by the *row*
``k * B + b``. The same row addresses the hidden and LSTM states: simulation ``k``'s network outputs
are batch ``k`` of the state pool, root ``b`` is entry ``b`` of that batch. Selection walks down all
``B`` trees at once, one depth level per step (roots that reached a leaf drop out of the step);
backpropagation updates every node on every path with a handful of vectorised operations.

Semantics are those of the reference EfficientZero C++ tree (``core/ctree/cnode.cpp``), namely

* pUCT ``Q_norm + P * sqrt(N) / (1 + n_a) * (c_init + log((N + c_base + 1) / c_base))`` with ``N``
  the parent's visit count minus one (the sum of its children's visits);
* priors ``softmax(logits)``, mixed with root noise as ``(1 - frac) * P + frac * noise``;
* the edge value ``r + gamma * V(child)`` with ``r = vp(child) - vp(parent)``, or ``r = vp(child)``
  when the parent *is reset*: a node is reset when its depth is a positive multiple of
  ``lstm_horizon``, and then its LSTM state is zeroed before its children are expanded. The root is
  never reset (its value prefix and LSTM state come from the caller; the initial inference gives 0);
* unvisited children are valued at the parent's mean Q: ``(parent_q + sum_visited Q) / (n + 1)`` for
  inner nodes, ``sum_visited Q / n`` (0 with no visited child) at the root, where ``parent_q`` is the
  mean Q of the node's parent on the current path;
* tree-global soft min-max normalisation over the edge values of all expanded non-root nodes,
  recomputed after every simulation: ``(v - min) / max(max - min, min_max_delta)`` when
  ``max > min``, ``v`` unchanged otherwise (the reference's rule), then clipped to ``[0, 1]``;
* the root starts with one visit and value 0, so the returned root value is shrunk by ``S / (S + 1)``.

Differences from the reference, on purpose:

* the reference refreshes the min-max statistics with each node's reward taken against the node
  visited just before it in a depth-first walk, not against its parent (verified to change the visit
  counts at 99% of roots with non-zero value prefixes); here every reward is against the true parent;
* ties are broken deterministically by the lowest action index among exactly equal scores (the
  reference picks at random among scores within 1e-6). Every node's first selection is such a tie
  (the exploration term is 0 while ``N = 0``), so action 0 is always the first child explored below
  a freshly expanded node.

Statistics are float64; scores are computed with the reference's operation order so that a plain
per-node implementation reproduces the visit counts exactly (``tests/test_mcts.py``).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..errors import ConfigError, DataError

__all__ = [
    "MCTSConfig",
    "RecurrentFn",
    "RecurrentOutput",
    "SearchResult",
    "SearchWorkspace",
    "batched_search",
    "default_reset_lstm",
    "default_stack",
    "default_take",
    "dirichlet_noise",
    "select_action",
    "thread_workspace",
]


@dataclass(frozen=True)
class MCTSConfig:
    """Search constants; the defaults are EfficientZero's Atari settings."""

    num_simulations: int = 50
    #: Discount per agent step (0.997 per frame, frame skip 4).
    discount: float = 0.997**4
    pb_c_base: float = 19652.0
    pb_c_init: float = 1.25
    root_dirichlet_alpha: float = 0.3
    root_exploration_fraction: float = 0.25
    #: The value-prefix LSTM restarts from zeros at every depth that is a multiple of this.
    lstm_horizon: int = 5
    #: Floor of the min-max denominator.
    min_max_delta: float = 0.01

    def __post_init__(self) -> None:
        if self.num_simulations < 0:
            raise ConfigError(f"num_simulations={self.num_simulations} must be >= 0")
        if not 0.0 < self.discount <= 1.0:
            raise ConfigError(f"discount={self.discount} must lie in (0, 1]")
        if self.pb_c_base <= 0.0:
            raise ConfigError(f"pb_c_base={self.pb_c_base} must be > 0")
        if self.root_dirichlet_alpha <= 0.0:
            raise ConfigError(f"root_dirichlet_alpha={self.root_dirichlet_alpha} must be > 0")
        if not 0.0 <= self.root_exploration_fraction <= 1.0:
            raise ConfigError(
                f"root_exploration_fraction={self.root_exploration_fraction} must lie in [0, 1]"
            )
        if self.lstm_horizon < 1:
            raise ConfigError(f"lstm_horizon={self.lstm_horizon} must be >= 1")
        if self.min_max_delta <= 0.0:
            raise ConfigError(f"min_max_delta={self.min_max_delta} must be > 0")


class RecurrentOutput(NamedTuple):
    """What the dynamics + prediction networks return for a batch of ``N`` expanded leaves."""

    value: np.ndarray  # (N,) scalar values (already inverse-transformed)
    value_prefix: np.ndarray  # (N,) scalar value prefixes
    policy_logits: np.ndarray  # (N, A)
    hidden: Any  # opaque batch of N hidden states, e.g. a torch.Tensor (N, C, S, S)
    lstm: Any  # opaque batch of N LSTM states, e.g. a tuple of (1, N, H) tensors; may be None


#: ``(hidden batch, lstm batch, actions (N,) int64) -> RecurrentOutput`` for the leaves' parents' states.
RecurrentFn = Callable[[Any, Any, np.ndarray], RecurrentOutput]


class SearchResult(NamedTuple):
    visit_counts: np.ndarray  # (B, A) int64
    root_values: np.ndarray  # (B,) float64, value sum / (S + 1)
    q_values: np.ndarray  # (B, A) float64, r + gamma V(child); the root's mean Q for unvisited children


# --------------------------------------------------------------------------------------------------
# State pools. A "batch" of states is a torch.Tensor or np.ndarray with the batch in dim 0, or a
# tuple/list of them with the batch in dim 1 (LSTM (h, c) of shape (layers, N, H)); None means no
# state. A pool stacks per-simulation batches along a new simulation axis: dim 0 for arrays, dim 1
# for the members of a tuple, so that pool[sim, b] (or member[:, sim, b]) is one state.


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _rebuild(like: Any, items: list[Any]) -> Any:
    """A tuple/list of the same type as ``like`` (NamedTuples included) holding ``items``."""
    kind = type(like)
    return kind._make(items) if hasattr(kind, "_make") else kind(items)


def _torch_empty(shape: tuple[int, ...], like: Any) -> Any:
    """An uninitialised tensor like ``like``. On the CPU the memory comes from numpy, which asks the
    kernel for huge pages on large blocks: first-touch page faults of fresh 10-700 MB pools and
    gathers otherwise cost more than the search itself (measured 5x on the pool, 8x on a gather)."""
    import torch

    if like.device.type == "cpu" and like.dtype in _NUMPY_DTYPES:
        return torch.from_numpy(np.empty(shape, dtype=_NUMPY_DTYPES[like.dtype]))
    return torch.empty(shape, dtype=like.dtype, device=like.device)


def _numpy_dtypes() -> dict[Any, Any]:
    try:
        import torch
    except ImportError:  # numpy states only
        return {}
    return {torch.float32: np.float32, torch.float64: np.float64, torch.float16: np.float16}


_NUMPY_DTYPES = _numpy_dtypes()


def _stack_member(batches: Sequence[Any], dim: int) -> Any:
    if _is_torch(batches[0]):
        import torch

        return torch.stack(list(batches), dim=dim)
    return np.stack([np.asarray(b) for b in batches], axis=dim)


def default_stack(batches: Sequence[Any]) -> Any:
    """Stack per-simulation state batches along a new simulation axis (dim 0; dim 1 inside tuples)."""
    first = batches[0]
    if first is None:
        return None
    if isinstance(first, tuple | list):
        return _rebuild(first, [_stack_member([b[i] for b in batches], 1) for i in range(len(first))])
    return _stack_member(batches, 0)


def _index_like(idx: np.ndarray, x: Any) -> Any:
    if _is_torch(x):
        import torch

        t = torch.from_numpy(idx)
        return t if x.device.type == "cpu" else t.to(x.device, non_blocking=True)
    return idx


def default_take(pool: Any, sim_idx: np.ndarray, batch_idx: np.ndarray) -> Any:
    """Gather the states ``(sim_idx[i], batch_idx[i])`` from a pool as one batch."""
    if pool is None:
        return None
    if isinstance(pool, tuple | list):
        flat = sim_idx * pool[0].shape[2] + batch_idx
        idx = _index_like(flat, pool[0])
        return _rebuild(pool, [_take_flat(x, idx, 1) for x in pool])
    return _take_flat(pool, _index_like(sim_idx * pool.shape[1] + batch_idx, pool), 0)


def _take_flat(x: Any, flat: Any, dim: int) -> Any:
    # Merging the simulation and batch axes is a view for a stacked pool, so this is one gather.
    if _is_torch(x):
        import torch

        merged = x.flatten(dim, dim + 1)
        shape = list(merged.shape)
        shape[dim] = flat.shape[0]
        return torch.index_select(merged, dim, flat, out=_torch_empty(tuple(shape), x))
    merged = x.reshape((*x.shape[:dim], -1, *x.shape[dim + 2 :]))
    return np.take(merged, flat, axis=dim)


def default_reset_lstm(lstm: Any, mask: np.ndarray) -> Any:
    """Zero the states of the batch entries where ``mask`` is True (batch in dim 1 inside tuples)."""
    if lstm is None:
        return None
    if isinstance(lstm, tuple | list):
        return _rebuild(lstm, [_zero_rows(x, mask, 1) for x in lstm])
    return _zero_rows(lstm, mask, 0)


def _zero_rows(x: Any, mask: np.ndarray, dim: int) -> Any:
    shape = [1] * x.ndim
    shape[dim] = -1
    if _is_torch(x):
        return x.masked_fill(_index_like(mask, x).view(shape), 0)
    return np.where(mask.reshape(shape), np.zeros((), dtype=x.dtype), x)


class SearchWorkspace:
    """Memory that :func:`batched_search` keeps between calls: the state pools, the gather buffers
    and the tree arrays, each grown to the largest search so far.

    Allocating afresh costs more than the search at large batches on the CPU (first-touch page
    faults of a pool of about 1 GB for 1,536 EfficientZero roots: 2.7x the CPU time of a search that
    reuses it), so by default every thread reuses its own workspace (:func:`thread_workspace`).
    Pass a new one to each call to opt out; never share one between concurrent searches.
    """

    def __init__(self) -> None:
        self._store: dict[tuple[Any, ...], Any] = {}

    def array(self, key: tuple[Any, ...], shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        """An uninitialised numpy array; its contents may be those of an earlier search."""
        n = math.prod(shape)
        full = (*key, np.dtype(dtype).str)
        buf = self._store.get(full)
        if buf is None or buf.size < n:
            buf = np.empty(n, dtype=dtype)
            self._store[full] = buf
        return buf[:n].reshape(shape)

    def like(self, key: tuple[Any, ...], shape: tuple[int, ...], like: Any) -> Any:
        """An uninitialised array or tensor with the dtype (and device) of ``like``."""
        if not _is_torch(like):
            return self.array(key, shape, np.asarray(like).dtype)
        n = math.prod(shape)
        full = (*key, str(like.dtype), str(like.device))
        buf = self._store.get(full)
        if buf is None or buf.numel() < n:
            buf = _torch_empty((n,), like)
            self._store[full] = buf
        return buf[:n].view(shape)

    def clear(self) -> None:
        """Release everything."""
        self._store.clear()

    def nbytes(self) -> int:
        """Bytes held (numpy and torch buffers, on any device)."""
        return sum(
            b.nbytes if isinstance(b, np.ndarray) else b.numel() * b.element_size()
            for b in self._store.values()
        )


_THREAD = threading.local()


def thread_workspace() -> SearchWorkspace:
    """The workspace :func:`batched_search` uses in this thread when it is given none."""
    ws = getattr(_THREAD, "workspace", None)
    if ws is None:
        ws = _THREAD.workspace = SearchWorkspace()
    return ws


def _numpy_view(x: Any) -> np.ndarray | None:
    """The numpy array behind a CPU tensor (or the array itself), None for other devices/dtypes."""
    if not _is_torch(x):
        return np.asarray(x)
    if x.device.type == "cpu" and x.dtype in _NUMPY_DTYPES:
        return np.asarray(x.detach().numpy())
    return None


class _StatePool:
    """The default state pool: every simulation's batch is copied into slot ``k`` of a buffer with
    room for all simulations (``[S + 1, B, ...]``; ``[L, S + 1, B, ...]`` inside tuples), so each
    simulation's parents are one gather by flat index ``k * B + b``, into a reused buffer.

    CPU tensors are moved through their numpy views: numpy copies on one thread, where torch's
    intra-op threads spin and, on a busy machine, made a search 30x slower."""

    def __init__(self, name: str, root: Any, capacity: int, ws: SearchWorkspace) -> None:
        self.is_tuple = isinstance(root, tuple | list)
        self.like = root
        members = list(root) if self.is_tuple else [root]
        self.dim = d = 1 if self.is_tuple else 0
        self.ws, self.name, self.capacity = ws, name, capacity
        self.pools: list[Any] = []  # as the caller's type; numpy views where possible below
        self.pools_np: list[np.ndarray | None] = []
        self.merged: list[Any] = []
        self.merged_np: list[np.ndarray | None] = []
        self.dst: list[Any] = []
        self.dst_np: list[np.ndarray | None] = []
        for i, m in enumerate(members):
            shape = (*m.shape[:d], capacity, *m.shape[d:])
            pool = ws.like((name, "pool", i, tuple(m.shape[:d]), tuple(m.shape[d + 1 :])), shape, m)
            self.pools.append(pool)
            self.pools_np.append(_numpy_view(pool))
            merged_shape = (*m.shape[:d], capacity * m.shape[d], *m.shape[d + 1 :])
            self.merged.append(pool.reshape(merged_shape))
            self.merged_np.append(_numpy_view(self.merged[-1]))
        self.put(0, root)

    def _slot(self, i: int, k: int) -> Any:
        pool_np = self.pools_np[i]
        pool: Any = pool_np if pool_np is not None else self.pools[i]
        return pool[:, k] if self.dim else pool[k]

    def put(self, k: int, batch: Any) -> None:
        members = list(batch) if self.is_tuple else [batch]
        if len(members) != len(self.pools):
            raise DataError(f"recurrent {self.name} has {len(members)} parts, the roots' {len(self.pools)}")
        for i, m in enumerate(members):
            slot = self._slot(i, k)
            if isinstance(slot, np.ndarray):
                src = _numpy_view(m)
                np.copyto(slot, src if src is not None else m.detach().cpu().numpy())
            else:
                slot.copy_(m.detach() if _is_torch(m) else _index_like(np.asarray(m), slot))

    def zero(self, k: int, mask: np.ndarray) -> None:
        """Zero the states of slot ``k`` where ``mask`` holds (the LSTM reset at a horizon)."""
        rows = np.flatnonzero(mask)
        for i in range(len(self.pools)):
            slot = self._slot(i, k)
            if isinstance(slot, np.ndarray):
                slot[(slice(None),) * self.dim + (rows,)] = 0
            else:
                slot.index_fill_(self.dim, _index_like(rows, slot), 0)

    def gather(self, flat: np.ndarray) -> Any:
        if not self.dst:
            # Allocated on first use, then reused by every simulation of this search.
            for i, merged in enumerate(self.merged):
                shape = list(merged.shape)
                shape[self.dim] = flat.shape[0]
                self.dst.append(self.ws.like((self.name, "gather", i), tuple(shape), merged))
                self.dst_np.append(_numpy_view(self.dst[-1]))
        idx: Any = None
        for merged, merged_np, dst, dst_np in zip(self.merged, self.merged_np, self.dst, self.dst_np):
            if merged_np is not None and dst_np is not None:
                # mode="clip" lets numpy write straight into dst; the indices are in range anyway.
                np.take(merged_np, flat, axis=self.dim, out=dst_np, mode="clip")
            else:
                import torch

                idx = _index_like(flat, merged) if idx is None else idx
                torch.index_select(merged, self.dim, idx, out=dst)
        return _rebuild(self.like, list(self.dst)) if self.is_tuple else self.dst[0]


# --------------------------------------------------------------------------------------------------
# Helpers for callers.


def dirichlet_noise(rng: np.random.Generator, batch: int, num_actions: int, alpha: float) -> np.ndarray:
    """(batch, num_actions) Dirichlet(alpha) samples for the root priors; drawn by the caller so
    that searches are reproducible from its generator."""
    return rng.dirichlet(np.full(num_actions, alpha, dtype=np.float64), size=batch)


def select_action(visit_counts: np.ndarray, temperature: float, rng: np.random.Generator) -> Any:
    """Sample actions with probabilities proportional to ``visit_counts ** (1 / temperature)``.

    ``temperature == 0`` takes the most visited action (lowest index among ties). Accepts (A,) counts
    (returns an int) or (B, A) counts (returns (B,) int64).
    """
    counts = np.asarray(visit_counts, dtype=np.float64)
    single = counts.ndim == 1
    if single:
        counts = counts[None]
    if counts.ndim != 2 or counts.shape[1] == 0:
        raise DataError(f"visit_counts has shape {np.shape(visit_counts)}; pass (A,) or (B, A) counts")
    if temperature < 0:
        raise ConfigError(f"temperature={temperature} must be >= 0")
    if (counts < 0).any() or not (counts.sum(1) > 0).all():
        raise DataError("visit_counts must be non-negative with a visit in every row; run a search first")
    if temperature == 0:
        actions = counts.argmax(1)
    else:
        # In log space so that small temperatures (large powers) cannot overflow.
        with np.errstate(divide="ignore"):
            logits = np.log(counts) / temperature
        p = np.exp(logits - logits.max(1, keepdims=True))
        cdf = np.cumsum(p, axis=1)
        u = rng.random(counts.shape[0]) * cdf[:, -1]
        # The first index whose cdf exceeds u: never one with zero probability.
        actions = np.minimum((cdf <= u[:, None]).sum(1), counts.shape[1] - 1)
    actions = actions.astype(np.int64)
    return int(actions[0]) if single else actions


# --------------------------------------------------------------------------------------------------
# The search.


def _row_sums(x: np.ndarray) -> np.ndarray:
    """Left-to-right sums of the rows, as the reference adds. Reducing axis 0 of the transposed copy
    is sequential in numpy and, for short rows, 5x faster than ``cumsum(x, 1)[:, -1]``."""
    return np.ascontiguousarray(x.T).sum(0)


def _softmax(logits: np.ndarray) -> np.ndarray:
    lt = np.ascontiguousarray(logits.T)  # (A, B): fast, sequential reductions over axis 0
    e = np.exp(lt - lt.max(0))
    return (e / e.sum(0)).T


def _float64(x: Any) -> np.ndarray:
    """Network outputs as float64 numpy, whether numpy or torch on any device."""
    if _is_torch(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _check_finite(what: str, *arrays: np.ndarray) -> None:
    # One scalar test per call: a sum is non-finite iff an entry is (short of float64 overflow).
    if not math.isfinite(sum(float(a.sum()) for a in arrays)):
        raise DataError(
            f"the {what} network outputs contain NaN or inf; the network has diverged (check the losses)"
        )


def _as_batch(x: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = _float64(x)
    if arr.shape != shape:
        if arr.size == math.prod(shape):
            return arr.reshape(shape)
        raise DataError(f"{name} has shape {arr.shape}, expected {shape}; return one entry per root")
    return arr


def batched_search(
    root_value: np.ndarray,
    root_value_prefix: np.ndarray,
    root_policy_logits: np.ndarray,
    root_hidden: Any,
    root_lstm: Any,
    recurrent_fn: RecurrentFn,
    config: MCTSConfig,
    noise: np.ndarray | None = None,
    stack: Callable[[Sequence[Any]], Any] | None = None,
    take: Callable[[Any, np.ndarray, np.ndarray], Any] | None = None,
    reset_lstm: Callable[[Any, np.ndarray], Any] | None = None,
    workspace: SearchWorkspace | None = None,
) -> SearchResult:
    """Run ``config.num_simulations`` simulations for ``B`` roots at once.

    ``root_value`` is only checked for shape: EfficientZero's search starts the root at value 0 with
    one visit and never uses the network's root value. ``noise`` is (B, A) Dirichlet samples, None in
    evaluation. ``stack(batches)`` turns the list of per-simulation state batches (simulation 0 = the
    roots) into a pool and ``take(pool, sim_idx, batch_idx)`` gathers the leaves' parents from it, once
    per simulation, for the hidden and for the LSTM states alike; ``reset_lstm(lstm, mask)`` zeroes the
    LSTM states of the new nodes that start a horizon. The defaults handle torch tensors, numpy arrays
    and tuples of them (batch in dim 1 inside tuples); with both defaults the pool is filled in place
    and the batches handed to ``recurrent_fn`` are reused buffers, valid until it returns.
    ``workspace`` holds the memory between calls; None uses this thread's (see :class:`SearchWorkspace`).
    """
    logits = _float64(root_policy_logits)
    if logits.ndim != 2 or logits.shape[1] == 0:
        raise DataError(f"root_policy_logits has shape {logits.shape}; pass (B, A) logits")
    B, A = logits.shape
    _as_batch(root_value, "root_value", (B,))
    root_vp = _as_batch(root_value_prefix, "root_value_prefix", (B,))
    _check_finite("root", root_vp, logits)
    if B == 0:
        return SearchResult(np.zeros((0, A), dtype=np.int64), np.zeros(0), np.zeros((0, A)))
    S = config.num_simulations
    gamma = float(config.discount)
    c_base, c_init = float(config.pb_c_base), float(config.pb_c_init)
    horizon = config.lstm_horizon

    M = S + 1  # nodes per tree
    R = M * B  # rows
    arangeB = np.arange(B)

    ws = workspace if workspace is not None else thread_workspace()
    f64 = np.float64
    prior = ws.array(("prior",), (R, A), f64)
    n_child = ws.array(("n_child",), (R, A), f64)  # visits of each child edge
    child = ws.array(("child",), (R, A), np.int64)  # row of each child, -1 while unexpanded
    n_node = ws.array(("n_node",), (R,), f64)
    w_node = ws.array(("w_node",), (R,), f64)
    vp_node = ws.array(("vp_node",), (R,), f64)
    reset_node = ws.array(("reset_node",), (R,), np.bool_)
    r_node = ws.array(("r_node",), (R,), f64)  # reward against the true parent
    q_node = ws.array(("q_node",), (R,), f64)  # the node's own edge value, for the min-max statistics
    n_vis = ws.array(("n_vis",), (R,), f64)  # number of visited children
    # What selection reads, one gather per depth step: exploration term U, visited Q (0 where
    # unvisited), unvisited mask, and the mean-Q numerator and denominator (mean Q = (pq + num) / den).
    width = 3 * A + 2
    blk = ws.array(("blk",), (R, width), f64)
    iu, iv, im, iq, idn = slice(0, A), slice(A, 2 * A), slice(2 * A, 3 * A), 3 * A, 3 * A + 1
    fresh = np.zeros(width)
    fresh[im] = 1.0
    fresh[idn] = 1.0

    p0 = _softmax(logits)
    if noise is not None:
        nz = _float64(noise)
        if nz.shape != (B, A):
            raise DataError(f"noise has shape {nz.shape}, expected {(B, A)}; draw it with dirichlet_noise")
        frac = float(config.root_exploration_fraction)
        p0 = p0 * (1 - frac) + nz * frac
    rows0 = slice(0, B)
    prior[rows0] = p0
    n_child[rows0] = 0.0
    child[rows0] = -1
    n_node[rows0] = 1.0
    w_node[rows0] = 0.0
    vp_node[rows0] = root_vp
    reset_node[rows0] = False
    r_node[rows0] = 0.0
    n_vis[rows0] = 0.0
    blk[rows0] = fresh

    # States: in place in preallocated pools with the defaults, else through the caller's stack/take
    # over the list of per-simulation batches.
    pooled = stack is None and take is None
    stack_fn = stack if stack is not None else default_stack
    take_fn = take if take is not None else default_take
    hpool = _StatePool("hidden", root_hidden, M, ws) if pooled and root_hidden is not None else None
    lpool = _StatePool("lstm", root_lstm, M, ws) if pooled and root_lstm is not None else None
    hidden_batches: list[Any] = [root_hidden]
    lstm_batches: list[Any] = [root_lstm]

    path_rows = np.zeros((M + 1, B), dtype=np.int64)  # row at each depth of the current paths
    path_acts = np.zeros((M + 1, B), dtype=np.int64)
    leaf_depth = np.zeros(B, dtype=np.int64)
    gpow = gamma ** np.arange(M + 2, dtype=np.float64)
    mn = np.zeros((B, 1))
    dn = np.ones((B, 1))

    for k in range(1, S + 1):
        # ---- selection: all roots step down one level at a time; finished roots drop out.
        cur = arangeB
        bidx = arangeB
        pq = np.zeros(B)
        mn_a, dn_a = mn, dn
        for j in range(k):
            g = blk[cur]
            # The node's mean Q: its unvisited children's value, and its children's parent_q.
            mq = (pq + g[:, iq]) / g[:, idn]
            v = g[:, iv] + g[:, im] * mq[:, None]
            v -= mn_a
            v /= dn_a
            np.maximum(v, 0.0, out=v)
            np.minimum(v, 1.0, out=v)
            v += g[:, iu]  # prior score + normalised value score, in the reference's order
            act = v.argmax(1)  # the first maximum: lowest action index on ties
            path_rows[j, bidx] = cur
            path_acts[j, bidx] = act
            nxt = child[cur, act]
            leaf = nxt < 0
            if leaf.any():
                leaf_depth[bidx[leaf]] = j + 1
                keep = ~leaf
                if not keep.any():
                    break
                cur, bidx, pq = nxt[keep], bidx[keep], mq[keep]
                mn_a, dn_a = mn_a[keep], dn_a[keep]
            else:
                cur, pq = nxt, mq

        depth = leaf_depth
        parent = path_rows[depth - 1, arangeB]
        action = path_acts[depth - 1, arangeB]

        # ---- expansion: one network call for all leaves.
        if pooled:
            hidden = hpool.gather(parent) if hpool is not None else None
            lstm = lpool.gather(parent) if lpool is not None else None
        else:
            sim_idx = parent // B
            hidden = take_fn(stack_fn(hidden_batches), sim_idx, arangeB)
            lstm = take_fn(stack_fn(lstm_batches), sim_idx, arangeB)
        out = recurrent_fn(hidden, lstm, action.copy())
        value = _as_batch(out.value, "recurrent value", (B,))
        vp = _as_batch(out.value_prefix, "recurrent value_prefix", (B,))
        pl = _float64(out.policy_logits)
        if pl.shape != (B, A):
            raise DataError(f"recurrent policy_logits has shape {pl.shape}, expected {(B, A)}")
        _check_finite("recurrent", value, vp, pl)
        is_reset = depth % horizon == 0
        any_reset = bool(is_reset.any())
        if pooled:
            if hpool is not None:
                hpool.put(k, out.hidden)
            if lpool is not None:
                if reset_lstm is None:
                    lpool.put(k, out.lstm)
                    if any_reset:
                        lpool.zero(k, is_reset)
                else:
                    lpool.put(k, reset_lstm(out.lstm, is_reset) if any_reset else out.lstm)
        else:
            new_lstm = out.lstm
            if new_lstm is not None and any_reset:
                new_lstm = (reset_lstm or default_reset_lstm)(new_lstm, is_reset)
            hidden_batches.append(out.hidden)
            lstm_batches.append(new_lstm)

        rows = slice(k * B, (k + 1) * B)
        leaf_rows = np.arange(k * B, (k + 1) * B)
        prior[rows] = _softmax(pl)
        n_child[rows] = 0.0
        child[rows] = -1
        n_node[rows] = 1.0
        w_node[rows] = value
        vp_node[rows] = vp
        reset_node[rows] = is_reset
        r_node[rows] = np.where(reset_node[parent], vp, vp - vp_node[parent])
        n_vis[rows] = 0.0
        blk[rows] = fresh
        child[parent, action] = leaf_rows
        n_vis[parent] += 1.0

        # ---- backpropagation along all paths at once. Node at depth i of root b: pm[i, b].
        D = int(depth.max())
        pm = path_rows[: D + 1].copy()
        pm[depth, arangeB] = leaf_rows
        ii = np.arange(D + 1)[:, None]
        on_path = ii <= depth  # (D + 1, B)
        pm = np.where(on_path, pm, 0)
        # Backed-up value at depth j: G_j = sum_{i=j+1..d} gamma^(i-j-1) r_i + gamma^(d-j) value,
        # as a reverse cumulative sum of t_i = gamma^(i-1) r_i (plus gamma^d value at i = d + 1).
        t = np.zeros((D + 2, B))
        t[1 : D + 1] = np.where(on_path[1:], r_node[pm[1:]], 0.0) * gpow[:D, None]
        t[depth + 1, arangeB] = gpow[depth] * value
        tail = np.cumsum(t[::-1], axis=0)[::-1]
        inner = ii < depth  # nodes above the leaf
        up_rows = pm[inner]
        n_node[up_rows] += 1.0
        w_node[up_rows] += (tail[1:] / gpow[: D + 1, None])[inner]

        # Edges into every node below the root on the paths (the leaf's included).
        edge = (ii[:-1] < depth)[:D]
        e_child = pm[1:][edge]
        e_parent = pm[:-1][edge]
        e_act = path_acts[:D][edge]
        qv = r_node[e_child] + gamma * (w_node[e_child] / n_node[e_child])
        q_node[e_child] = qv
        flat_e = e_parent * width + e_act
        blk_flat = blk.reshape(-1)
        blk_flat[flat_e + A] = qv  # the edge's Q (visited columns)
        blk_flat[flat_e + 2 * A] = 0.0  # no longer unvisited
        n_child[e_parent, e_act] += 1.0

        # Refresh the rest of what selection reads for the nodes above the leaves: every entry of
        # the exploration term (N changed) and the mean-Q terms.
        nc = n_child[up_rows]
        n_sel = n_node[up_rows] - 1.0
        pb_c = np.log((n_sel + c_base + 1.0) / c_base) + c_init
        blk[up_rows, iu] = pb_c[:, None] * (np.sqrt(n_sel)[:, None] / (nc + 1.0)) * prior[up_rows]
        qsum = _row_sums(blk[up_rows, iv])
        nvis = n_vis[up_rows]
        is_root = up_rows < B
        blk[up_rows, iq] = np.where(is_root, qsum / np.maximum(nvis, 1.0), qsum)
        blk[up_rows, idn] = np.where(is_root, 1.0, nvis + 1.0)

        # ---- tree-global min-max over the non-root nodes 1..k of each root.
        qs = q_node[B : (k + 1) * B].reshape(k, B)
        hi, lo = qs.max(0), qs.min(0)
        delta = hi - lo
        norm = delta > 0
        mn = np.where(norm, lo, 0.0)[:, None]
        dn = np.where(norm, np.maximum(delta, config.min_max_delta), 1.0)[:, None]

    nc0 = n_child[rows0]
    q_values = np.where(nc0 > 0, blk[rows0, iv], blk[rows0, iq][:, None])
    return SearchResult(
        visit_counts=nc0.astype(np.int64),
        root_values=w_node[rows0] / n_node[rows0],
        q_values=q_values,
    )
