"""The statistical action adapter of FICC (Algorithm 1): real actions -> latent action codes.

While the agent acts, the pretrained LAG labels each transition (s_t, a_t, s_{t+1}) with a code k; a
counting table C[a, k] accumulates (lines 3-7). :meth:`ActionAdapter.build` turns the table into a
one-to-one map M (lines 8-16): triples (C[a, k], a, k) are visited by decreasing count, ties broken by the
smaller action then the smaller code (line 9), and each action takes its most frequent code still free.

Beyond the paper, for a complete and reproducible map:

- actions never seen (or whose seen codes were all taken) get the free codes the LAG uses most, ties by
  code index, because an unused code's embedding was never trained to mean anything to D;
- more actions than codes is refused unless ``allow_sharing``: then the surplus actions take their own most
  frequent code (or the most used code if never seen) and several actions share one embedding;
- :attr:`inverse` maps every code back to an action, for agents that act in latent space.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import CheckpointError, ConfigError, DataError
from .io import atomic_write_json

if TYPE_CHECKING:
    import torch

    from .model import FICCModel

ADAPTER_FORMAT = "ficc-action-adapter"
ADAPTER_VERSION = 1
#: Transitions kept for :attr:`ActionAdapter.agreement`.
DEFAULT_WINDOW = 1000


class ActionAdapter:
    """A counting table over real actions x latent codes and the map M built from it (Algorithm 1)."""

    def __init__(
        self,
        num_actions: int,
        num_codes: int,
        allow_sharing: bool = False,
        window: int = DEFAULT_WINDOW,
    ) -> None:
        if num_actions < 1 or num_codes < 1:
            raise ConfigError(f"num_actions={num_actions} and num_codes={num_codes} must both be >= 1")
        if num_actions > num_codes and not allow_sharing:
            raise ConfigError(
                f"{num_actions} actions but only {num_codes} latent codes: Algorithm 1 needs one code per "
                "action; pass allow_sharing=True to let several actions share a code"
            )
        if window < 1:
            raise ConfigError(f"window={window} must be >= 1")
        self.num_actions = int(num_actions)
        self.num_codes = int(num_codes)
        self.allow_sharing = bool(allow_sharing)
        self.window = int(window)
        self._counts = np.zeros((num_actions, num_codes), dtype=np.int64)
        self._map = np.full(num_actions, -1, dtype=np.int64)
        self._inv = np.zeros(num_codes, dtype=np.int64)
        self._built = False
        # Ring buffer of the most recent (action, code) pairs, for `agreement`.
        self._recent_actions = np.zeros(window, dtype=np.int64)
        self._recent_codes = np.zeros(window, dtype=np.int64)
        self._recent_len = 0
        self._recent_pos = 0

    # -- counting (lines 3-7) -----------------------------------------------------------------
    def update(self, actions: Any, codes: Any) -> None:
        """Count a batch of transitions: ``actions[i]`` was taken and the LAG said ``codes[i]``."""
        a = self._as_indices(actions, self.num_actions, "actions")
        k = self._as_indices(codes, self.num_codes, "codes")
        if a.shape != k.shape:
            raise DataError(
                f"actions {a.shape} and codes {k.shape} must have the same shape; pass one per transition"
            )
        if a.size == 0:
            return
        np.add.at(self._counts, (a, k), 1)
        self._remember(a, k)

    def add_counts(self, counts: Any) -> None:
        """Add another counting table (e.g. from a parallel self-play worker), shape [A, K]."""
        table = np.asarray(counts)
        if (
            table.shape != self._counts.shape
            or not np.issubdtype(table.dtype, np.integer)
            or (table < 0).any()
        ):
            raise DataError(
                f"counts must be a non-negative integer table of shape {self._counts.shape}, got "
                f"{table.dtype} {table.shape}"
            )
        self._counts += table.astype(np.int64)

    @staticmethod
    def _as_indices(values: Any, bound: int, name: str) -> np.ndarray:
        arr = np.asarray(values)
        if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
            raise DataError(
                f"{name} must be integers, got dtype {arr.dtype}; pass discrete action/code indices"
            )
        arr = arr.astype(np.int64).reshape(-1)
        if arr.size and (arr.min() < 0 or arr.max() >= bound):
            raise DataError(f"{name} must lie in [0, {bound}), got values in [{arr.min()}, {arr.max()}]")
        return arr

    def _remember(self, a: np.ndarray, k: np.ndarray) -> None:
        if a.size >= self.window:
            a, k = a[-self.window :], k[-self.window :]
        n = a.size
        idx = (self._recent_pos + np.arange(n)) % self.window
        self._recent_actions[idx] = a
        self._recent_codes[idx] = k
        self._recent_pos = int((self._recent_pos + n) % self.window)
        self._recent_len = min(self.window, self._recent_len + n)

    # -- building M (lines 8-16) --------------------------------------------------------------
    def build(self) -> dict[int, int]:
        """Rebuild M from the current counts and return it as ``{action: code}``."""
        counts = self._counts
        n_a, n_k = counts.shape
        mapping = np.full(n_a, -1, dtype=np.int64)
        used = np.zeros(n_k, dtype=bool)
        # Line 8-9: decreasing count, then increasing action, then increasing code (lexsort: last key first).
        a_idx, k_idx = np.nonzero(counts)
        order = np.lexsort((k_idx, a_idx, -counts[a_idx, k_idx]))
        for a, k in zip(a_idx[order].tolist(), k_idx[order].tolist()):
            if mapping[a] >= 0 or used[k]:
                continue
            mapping[a] = k
            used[k] = True
        # Leftover actions take the free codes the LAG uses most (stable sort keeps index order on ties).
        code_use = counts.sum(axis=0)
        free = [k for k in np.argsort(-code_use, kind="stable").tolist() if not used[k]]
        for a in range(n_a):
            if mapping[a] >= 0:
                continue
            if free:
                mapping[a] = free.pop(0)
            else:  # only reachable with allow_sharing: A > K
                row = counts[a]
                mapping[a] = int(np.argmax(row)) if row.any() else int(np.argmax(code_use))
        self._map = mapping
        self._inv = self._compute_inverse()
        self._built = True
        return self.mapping

    @property
    def is_built(self) -> bool:
        """Whether :meth:`build` has run (or a saved map was loaded)."""
        return self._built

    def _mapping_array(self) -> np.ndarray:
        if not self._built:
            self.build()
        return self._map

    @property
    def mapping(self) -> dict[int, int]:
        """M as ``{action: code}`` as of the last :meth:`build` (built now if it never was)."""
        return {a: int(k) for a, k in enumerate(self._mapping_array().tolist())}

    @property
    def counts(self) -> np.ndarray:
        """The counting table C, int64 [num_actions, num_codes] (a copy)."""
        return self._counts.copy()

    @property
    def total(self) -> int:
        """Transitions counted so far."""
        return int(self._counts.sum())

    @property
    def inverse(self) -> dict[int, int]:
        """Every code -> a real action: its owner under M, else the action seen with it most (0 if none)."""
        self._mapping_array()
        return {k: int(a) for k, a in enumerate(self._inv.tolist())}

    def _compute_inverse(self) -> np.ndarray:
        m, counts = self._map, self._counts
        inv = np.zeros(self.num_codes, dtype=np.int64)
        for k in range(self.num_codes):
            owners = np.flatnonzero(m == k)
            if owners.size:
                # Sharing: the owner seen with this code most often, ties to the smaller action.
                inv[k] = int(owners[np.argmax(counts[owners, k])])
            else:
                inv[k] = int(np.argmax(counts[:, k]))
        return inv

    # -- lookup -------------------------------------------------------------------------------
    def code_for(self, action: int) -> int:
        """M(a) for one action."""
        a = int(action)
        if not 0 <= a < self.num_actions:
            raise DataError(
                f"action {a} is outside [0, {self.num_actions}); the adapter was built for that many"
            )
        return int(self._mapping_array()[a])

    def codes_for(self, actions: np.ndarray) -> np.ndarray:
        """M(a) for an integer array of actions, same shape, int64."""
        arr = np.asarray(actions)
        flat = self._as_indices(arr, self.num_actions, "actions")
        return self._mapping_array()[flat].reshape(arr.shape)

    def actions_for(self, codes: np.ndarray) -> np.ndarray:
        """The inverse map applied to an integer array of codes, same shape, int64."""
        arr = np.asarray(codes)
        flat = self._as_indices(arr, self.num_codes, "codes")
        self._mapping_array()
        return self._inv[flat].reshape(arr.shape)

    def embedding_for(self, action: int | np.ndarray, model: FICCModel) -> torch.Tensor:
        """e_{M(a)} from the model's (frozen) codebook: (D,) for one action, (B, D) for an array."""
        import torch

        if np.ndim(action) == 0:
            return model.embedding(self.code_for(int(action)))
        return model.embedding(torch.from_numpy(self.codes_for(np.asarray(action))))

    # -- statistics ---------------------------------------------------------------------------
    @property
    def agreement(self) -> float:
        """Fraction of the last ``window`` transitions whose LAG code equals M(a); NaN before any."""
        if self._recent_len == 0:
            return float("nan")
        n = self._recent_len
        a, k = self._recent_actions[:n], self._recent_codes[:n]
        return float(np.mean(self._mapping_array()[a] == k))

    @property
    def purity(self) -> np.ndarray:
        """P(code == M(a) | a) per action from the counts, float64 [num_actions]; NaN for unseen actions."""
        m = self._mapping_array()
        rows = self._counts.sum(axis=1)
        hits = self._counts[np.arange(self.num_actions), m].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rows > 0, hits / np.maximum(rows, 1), np.nan)

    def stats(self) -> dict[str, float]:
        """Scalars for logging: transitions counted, agreement, counts-weighted purity, codes in use."""
        total = self.total
        m = self._mapping_array()
        hits = int(self._counts[np.arange(self.num_actions), m].sum())
        return {
            "adapter/transitions": float(total),
            "adapter/agreement": self.agreement,
            "adapter/purity": hits / total if total else float("nan"),
            "adapter/codes_used": float(int((self._counts.sum(axis=0) > 0).sum())),
        }

    # -- persistence --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready content of ``adapter.json``."""
        return {
            "format": ADAPTER_FORMAT,
            "version": ADAPTER_VERSION,
            "num_actions": self.num_actions,
            "num_codes": self.num_codes,
            "allow_sharing": self.allow_sharing,
            "window": self.window,
            "counts": self._counts.tolist(),
            "mapping": self._map.tolist() if self._built else None,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionAdapter:
        """Rebuild an adapter from :meth:`to_dict` output; the saved map is kept as it was."""
        if not isinstance(data, dict) or data.get("format") != ADAPTER_FORMAT:
            raise CheckpointError(
                f"not an action adapter (format != {ADAPTER_FORMAT!r}); pass an adapter.json"
            )
        version = data.get("version")
        if not isinstance(version, int) or version > ADAPTER_VERSION:
            raise CheckpointError(
                f"adapter version {version} is newer than this ficc-zoo reads ({ADAPTER_VERSION}); "
                "upgrade ficc-zoo"
            )
        try:
            adapter = cls(
                int(data["num_actions"]),
                int(data["num_codes"]),
                allow_sharing=bool(data.get("allow_sharing", False)),
                window=int(data.get("window", DEFAULT_WINDOW)),
            )
            counts = np.asarray(data["counts"], dtype=np.int64)
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(
                f"adapter data is malformed ({e.__class__.__name__}: {e}); re-save it"
            ) from None
        if counts.shape != (adapter.num_actions, adapter.num_codes) or (counts < 0).any():
            raise CheckpointError(
                f"adapter counts have shape {counts.shape}, expected ({adapter.num_actions}, "
                f"{adapter.num_codes}) non-negative; the file is corrupted, re-save it"
            )
        adapter._counts = counts
        mapping = data.get("mapping")
        if mapping is not None:
            m = np.asarray(mapping, dtype=np.int64)
            if m.shape != (adapter.num_actions,) or (m < 0).any() or (m >= adapter.num_codes).any():
                raise CheckpointError(
                    f"adapter mapping must list one code in [0, {adapter.num_codes}) per action; re-save it"
                )
            if not adapter.allow_sharing and len(set(m.tolist())) != m.size:
                raise CheckpointError(
                    "adapter mapping gives one code to several actions without allow_sharing"
                )
            adapter._map = m
            adapter._inv = adapter._compute_inverse()
            adapter._built = True
        return adapter

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``adapter.json`` atomically; a directory ``path`` gets ``path/adapter.json``."""
        from .checkpoint import ADAPTER_NAME

        target = Path(path)
        if target.is_dir():
            target = target / ADAPTER_NAME
        atomic_write_json(target, self.to_dict())
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ActionAdapter:
        """Read an ``adapter.json`` file, or the one inside a checkpoint directory."""
        import json

        from .checkpoint import ADAPTER_NAME

        target = Path(path)
        if target.is_dir():
            target = target / ADAPTER_NAME
        if not target.is_file():
            raise CheckpointError(f"{target} does not exist; fit an adapter first or pass the right path")
        try:
            data = json.loads(target.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise CheckpointError(f"{target} is not valid JSON; delete it and refit the adapter") from None
        return cls.from_dict(data)

    def __repr__(self) -> str:
        return (
            f"ActionAdapter(num_actions={self.num_actions}, num_codes={self.num_codes}, "
            f"transitions={self.total}, built={self._built})"
        )


__all__ = ["ADAPTER_FORMAT", "DEFAULT_WINDOW", "ActionAdapter"]
