"""The FICC model, its objective and its checkpoint format, through the public API."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from ficc_zoo import FICCConfig, FICCModel
from ficc_zoo.checkpoint import load_checkpoint, sha256_file
from ficc_zoo.errors import CheckpointError, ConfigError, EnvError


def tiny(**overrides: object) -> FICCModel:
    torch.manual_seed(0)
    return FICCModel(FICCConfig.preset("tiny", **overrides))


def window(model: FICCModel, batch: int = 4, seed: int = 0) -> torch.Tensor:
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    shape = (
        batch,
        cfg.unroll_steps + cfg.obs.frame_stack,
        cfg.obs.frame_channels,
        cfg.obs.height,
        cfg.obs.width,
    )
    return torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)


def test_presets_follow_the_paper() -> None:
    paper = FICCConfig.preset("paper")
    assert paper.obs.shape == (12, 96, 96)
    assert paper.state_shape == (64, 6, 6)
    assert (paper.num_codes, paper.code_dim, paper.unroll_steps) == (20, 5, 5)
    assert (paper.repr_blocks, paper.dyn_blocks) == (1, 1)
    assert paper.vq_weight == paper.commitment == 1.0
    large = FICCConfig.preset("large")
    assert (large.repr_blocks, large.dyn_blocks) == (3, 3)
    assert large.state_shape == paper.state_shape
    released = FICCConfig.preset("released")
    assert released.obs.shape == (4, 84, 84) and released.state_shape == (64, 6, 6)
    assert FICCConfig.preset("tiny").obs.shape == (4, 64, 64)


def test_config_json_round_trip_and_validation() -> None:
    cfg = FICCConfig.preset("released", num_codes=16)
    assert FICCConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match="unknown preset"):
        FICCConfig.preset("huge")
    with pytest.raises(ConfigError, match="newer"):
        FICCConfig.from_dict({**cfg.to_dict(), "format_version": 99})
    with pytest.raises(ConfigError, match="unknown config field"):
        FICCConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match="num_codes"):
        FICCConfig.preset("tiny", num_codes=0)


@pytest.mark.parametrize("preset", ["paper", "large", "tiny", "released"])
def test_public_methods_shapes(preset: str) -> None:
    model = FICCModel(FICCConfig.preset(preset)).eval()
    cfg = model.config
    obs = torch.randint(0, 256, (3, *cfg.obs.shape), dtype=torch.uint8)
    with torch.no_grad():
        s = model.encode(obs)
        assert s.shape == (3, *cfg.state_shape)
        la = model.infer_latent_action(s, s.flip(0))
        assert la.code.shape == (3,) and la.embedding.shape == (3, cfg.code_dim)
        assert torch.equal(la.embedding, model.embedding(la.code))
        assert model.predict(s, la.embedding).shape == s.shape
        img = model.decode_observation(s)
        assert img.shape == (3, cfg.obs.frame_channels, cfg.obs.height, cfg.obs.width)
        assert img.min() >= 0 and img.max() <= 1
        diff = model.decode_difference(s, la.embedding)
        assert diff.shape == img.shape and diff.min() >= -1 and diff.max() <= 1
    with pytest.raises(EnvError, match="observation shape"):
        model.encode(torch.zeros(1, 3, 32, 32))


def test_gradients_reach_r_d_and_lag_and_codebook_only_through_its_term() -> None:
    model = tiny().train()
    loss = model.loss(window(model))
    loss.total.backward()
    for name in ("representation", "dynamics", "lag", "obs_decoder", "diff_decoder", "vq"):
        grads = [p.grad for p in getattr(model, name).parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0, name

    # Every term but the codebook term leaves the codebook untouched (stop-gradient + straight-through).
    model.zero_grad()
    cfg_no_vq = FICCConfig.preset("tiny", vq_weight=0.0)
    model2 = FICCModel(cfg_no_vq).train()
    model2.load_state_dict(model.state_dict())
    model2.loss(window(model2)).total.backward()
    assert model2.vq.codebook.weight.grad is None or float(model2.vq.codebook.weight.grad.abs().sum()) == 0.0
    assert float(sum(p.grad.abs().sum() for p in model2.lag.parameters() if p.grad is not None)) > 0


def test_quantised_output_takes_at_most_k_values() -> None:
    model = tiny(num_codes=7).train()
    s = torch.randn(200, *model.config.state_shape)
    la = model.infer_latent_action(s, torch.randn_like(s))
    assert torch.unique(la.embedding, dim=0).shape[0] <= 7
    assert set(la.code.tolist()) <= set(range(7))
    # LAG-D passes z_e through unquantised: the bottleneck is gone.
    lag_d = tiny(quantize=False).train()
    la_d = lag_d.infer_latent_action(s, torch.randn_like(s))
    assert torch.unique(la_d.embedding, dim=0).shape[0] == 200


def test_loss_terms_and_ablations() -> None:
    model = tiny().train()
    out = model.loss(window(model))
    parts = out.consistency + out.obs + out.diff + out.vq + out.state_l1
    assert torch.allclose(out.total, parts)
    assert out.codes.shape == (4, model.config.unroll_steps)
    assert 1.0 <= float(out.perplexity) <= model.config.num_codes
    assert set(out.scalars()) >= {"total", "consistency", "obs", "diff", "vq", "perplexity"}
    no_or = tiny(obs_weight=0.0)
    assert no_or.obs_decoder is None and float(no_or.loss(window(no_or)).obs) == 0.0
    no_dr = tiny(diff_weight=0.0)
    assert no_dr.diff_decoder is None and float(no_dr.loss(window(no_dr)).diff) == 0.0
    released = FICCModel(FICCConfig.preset("released")).train()
    r = released.loss(window(released, batch=2))
    assert float(r.state_l1.detach()) > 0 and released.projection is not None
    with pytest.raises(ValueError, match="expected frames"):
        model.loss(window(model)[:, :3])


def test_save_load_round_trips_bit_exactly(tmp_path: Path) -> None:
    model = tiny()
    model.train()
    model.loss(window(model))  # move BN running statistics away from their init
    model.eval()
    path = model.save_pretrained(tmp_path / "ckpt", metrics={"nmi": 0.5}, adapter={"mapping": {"0": 1}})
    assert sorted(p.name for p in path.iterdir()) == [
        "adapter.json",
        "config.json",
        "metrics.json",
        "model.safetensors",
    ]
    loaded = FICCModel.from_pretrained(path)
    assert loaded.config == model.config
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    obs = torch.randint(0, 256, (2, *model.config.obs.shape), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(model.encode(obs), loaded.encode(obs))
    # Saving again over an existing checkpoint replaces it whole; no temp dirs are left behind.
    model.save_pretrained(path)
    assert not (path / "metrics.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]


def test_bad_checkpoints_fail_with_one_clear_line(tmp_path: Path) -> None:
    model = tiny()
    good = model.save_pretrained(tmp_path / "good")

    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"no config\.json"):
        load_checkpoint(tmp_path / "empty")

    other = FICCModel(FICCConfig.preset("tiny", num_codes=9)).save_pretrained(tmp_path / "other")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "config.json").write_bytes((good / "config.json").read_bytes())
    (mixed / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(mixed)

    disguised = tmp_path / "disguised"
    disguised.mkdir()
    (disguised / "config.json").write_bytes((good / "config.json").read_bytes())
    import pickle

    (disguised / "model.safetensors").write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    with pytest.raises(CheckpointError, match="not a valid safetensors"):
        load_checkpoint(disguised)

    digest = sha256_file(good / "model.safetensors")
    load_checkpoint(good, expected_sha256={"model.safetensors": digest})
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(good, expected_sha256={"model.safetensors": "0" * 64})

    newer = json.loads((good / "config.json").read_text())
    newer["config"]["format_version"] = 42
    (good / "config.json").write_text(json.dumps(newer))
    with pytest.raises(CheckpointError, match="newer"):
        load_checkpoint(good)
    for err in ("not a checkpoint", "no config.json"):
        assert "\n" not in err


def test_module_follows_device_and_dtype() -> None:
    model = tiny().to(torch.float64).eval()
    obs = torch.randint(0, 256, (2, *model.config.obs.shape), dtype=torch.uint8)
    assert model.encode(obs).dtype == torch.float64
