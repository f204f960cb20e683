"""`ficc demo`: wrap the real ALE game, fit the adapter, print the mapping, write the figures."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from ficc_zoo.cli.main import main

from ficc_zoo import FICCConfig, FICCModel

pytest.importorskip("matplotlib")


def test_demo_plays_fits_the_adapter_and_draws(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch.manual_seed(0)
    ckpt = FICCModel(FICCConfig.preset("tiny")).save_pretrained(tmp_path / "model")
    out = tmp_path / "demo"
    code = main(
        ["demo", "--model", str(ckpt), "--env", "BreakoutNoFrameskip-v4", "--steps", "120", "--out", str(out)]
    )
    assert code == 0
    text = capsys.readouterr().out
    for action in ("NOOP", "FIRE", "RIGHT", "LEFT"):
        assert f"{action} -> latent code" in text
    assert "agreement over the last 120 transitions" in text and "over 120 transitions" in text
    for name in ("rollout", "latent_effects", "counting_table"):
        assert f"wrote {name}" in text
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) == 3 and all((out / p).stat().st_size > 5_000 for p in pngs)


def test_demo_without_a_game_says_how_to_pick_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = FICCModel(FICCConfig.preset("tiny")).save_pretrained(tmp_path / "model")
    assert main(["demo", "--model", str(ckpt), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--env" in err and "\n" not in err
