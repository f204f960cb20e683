"""ActionAdapter: Algorithm 1 on hand-made counting tables, statistics, persistence."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ficc_zoo import ActionAdapter, FICCConfig, FICCModel
from ficc_zoo.errors import CheckpointError, ConfigError, DataError


def adapter_from(counts: list[list[int]], **kwargs: object) -> ActionAdapter:
    table = np.asarray(counts, dtype=np.int64)
    adapter = ActionAdapter(table.shape[0], table.shape[1], **kwargs)  # type: ignore[arg-type]
    adapter.add_counts(table)
    return adapter


def literal_algorithm_1(counts: np.ndarray) -> dict[int, int]:
    """Lines 8-16 as printed in the paper: every triple, sorted by count then action then code."""
    triples = sorted(
        ((int(counts[a, k]), a, k) for a in range(counts.shape[0]) for k in range(counts.shape[1])),
        key=lambda t: (-t[0], t[1], t[2]),
    )
    mapping: dict[int, int] = {}
    for _, a, k in triples:
        if a in mapping or k in mapping.values():
            continue
        mapping[a] = k
    return mapping


def test_greedy_takes_most_frequent_free_code() -> None:
    assert adapter_from([[5, 1, 0], [4, 3, 0]]).build() == {0: 0, 1: 1}
    # The larger count wins the contested code even though it belongs to the later action.
    assert adapter_from([[2, 9, 0], [1, 10, 0]]).build() == {0: 0, 1: 1}
    assert adapter_from([[2, 9, 0], [1, 10, 0]]).code_for(1) == 1


def test_ties_break_to_smaller_action_then_smaller_code() -> None:
    assert adapter_from([[3, 3], [3, 3]]).build() == {0: 0, 1: 1}
    assert adapter_from([[0, 4, 4], [4, 0, 0]]).build() == {0: 1, 1: 0}
    # Both actions want code 1 equally: action 0 gets it, action 1 falls back to the free code.
    assert adapter_from([[0, 5], [0, 5]]).build() == {0: 1, 1: 0}


def test_unseen_actions_get_most_used_free_codes() -> None:
    adapter = adapter_from([[0, 0, 10, 2, 0], [0, 0, 0, 0, 0], [0, 0, 0, 0, 3], [0, 0, 0, 0, 0]])
    # Free codes ranked by use: 3 (2 transitions), then 0 and 1 (unused) in index order.
    assert adapter.build() == {0: 2, 1: 3, 2: 4, 3: 0}
    empty = ActionAdapter(3, 6)
    assert empty.build() == {0: 0, 1: 1, 2: 2}


@pytest.mark.parametrize("seed", range(5))
def test_matches_literal_algorithm_when_every_pair_was_seen(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Small counts force many ties.
    counts = rng.integers(1, 4, size=(6, 8))
    adapter = adapter_from(counts.tolist())
    mapping = adapter.build()
    assert mapping == literal_algorithm_1(counts)
    assert len(set(mapping.values())) == 6
    # Deterministic: rebuilding gives the same map.
    assert adapter.build() == mapping


def test_more_actions_than_codes_needs_sharing() -> None:
    with pytest.raises(ConfigError, match="allow_sharing"):
        ActionAdapter(3, 2)
    shared = adapter_from([[5, 0], [0, 5], [4, 1]], allow_sharing=True)
    assert shared.build() == {0: 0, 1: 1, 2: 0}
    # The shared code maps back to the owner seen with it most often.
    assert shared.inverse == {0: 0, 1: 1}


def test_inverse_covers_every_code() -> None:
    adapter = adapter_from([[5, 0, 2, 0], [0, 6, 0, 0]])
    assert adapter.build() == {0: 0, 1: 1}
    assert adapter.inverse == {0: 0, 1: 1, 2: 0, 3: 0}
    np.testing.assert_array_equal(adapter.actions_for(np.array([[1, 2], [3, 0]])), [[1, 0], [0, 0]])
    np.testing.assert_array_equal(adapter.codes_for(np.array([1, 0, 1])), [1, 0, 1])


def test_update_counts_batches_and_validates() -> None:
    adapter = ActionAdapter(2, 3)
    adapter.update(np.array([0, 0, 1, 1, 1]), np.array([2, 2, 0, 1, 0]))
    adapter.update([1], [0])
    np.testing.assert_array_equal(adapter.counts, [[0, 0, 2], [3, 1, 0]])
    assert adapter.total == 6
    assert adapter.counts.dtype == np.int64
    with pytest.raises(DataError, match="same shape"):
        adapter.update([0, 1], [0])
    with pytest.raises(DataError, match=r"\[0, 3\)"):
        adapter.update([0], [3])
    with pytest.raises(DataError, match="integers"):
        adapter.update([0.5], [1])
    with pytest.raises(DataError, match="outside"):
        adapter.code_for(2)


def test_agreement_uses_a_bounded_window_and_purity_uses_counts() -> None:
    adapter = ActionAdapter(2, 3, window=4)
    assert np.isnan(adapter.agreement)
    adapter.update([0, 0, 0, 1, 1, 1], [0, 0, 0, 1, 1, 1])
    adapter.build()
    assert adapter.agreement == 1.0
    adapter.update([0, 1], [2, 2])
    # The window holds the last 4 transitions: (1,1), (1,1), (0,2), (1,2).
    assert adapter.agreement == 0.5
    np.testing.assert_allclose(adapter.purity, [3 / 4, 3 / 4])
    stats = adapter.stats()
    assert stats["adapter/transitions"] == 8.0
    assert stats["adapter/purity"] == 6 / 8
    assert stats["adapter/codes_used"] == 3.0
    assert np.isnan(ActionAdapter(2, 2).purity).all()


def test_mapping_is_a_snapshot_until_rebuilt() -> None:
    adapter = ActionAdapter(2, 2)
    adapter.update([0, 1], [1, 0])
    assert adapter.build() == {0: 1, 1: 0}
    adapter.update([0] * 5 + [1] * 5, [0] * 5 + [1] * 5)
    assert adapter.mapping == {0: 1, 1: 0}
    assert adapter.build() == {0: 0, 1: 1}


def test_save_load_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    adapter = adapter_from([[1, 7, 0], [4, 0, 2]])
    adapter.build()
    path = adapter.save(tmp_path / "adapter.json")
    loaded = ActionAdapter.load(path)
    assert loaded.mapping == adapter.mapping
    np.testing.assert_array_equal(loaded.counts, adapter.counts)
    assert loaded.inverse == adapter.inverse
    # An unbuilt adapter stays unbuilt.
    fresh = ActionAdapter.from_dict(ActionAdapter(2, 3).to_dict())
    assert not fresh.is_built
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_adapter_in_checkpoint_and_embedding_through_codebook(tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = FICCModel(FICCConfig.preset("tiny")).eval()
    adapter = adapter_from([[0, 3] + [0] * 18, [9] + [0] * 19])
    adapter.build()
    model.save_pretrained(tmp_path / "ckpt", adapter=adapter.to_dict())
    loaded = ActionAdapter.load(tmp_path / "ckpt")
    assert loaded.mapping == {0: 1, 1: 0}
    with torch.no_grad():
        codebook = model.vq.codebook.weight
        assert torch.equal(loaded.embedding_for(0, model), codebook[1])
        assert torch.equal(loaded.embedding_for(np.array([1, 0]), model), codebook[[0, 1]])


def test_bad_files_are_one_line_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(CheckpointError, match="does not exist"):
        ActionAdapter.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        ActionAdapter.load(tmp_path / "bad.json")
    data = ActionAdapter(2, 3).to_dict()
    data["counts"] = [[1, 2]]
    (tmp_path / "shape.json").write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="shape"):
        ActionAdapter.load(tmp_path / "shape.json")
    data = ActionAdapter(2, 3).to_dict()
    data["mapping"] = [1, 1]
    with pytest.raises(CheckpointError, match="several actions"):
        ActionAdapter.from_dict(data)
    with pytest.raises(CheckpointError, match="format"):
        ActionAdapter.from_dict({"counts": []})
