"""`ficc evaluate` / `ficc visualize` end to end on a synthetic labelled recording and a tiny model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from ficc_zoo.cli.main import main

from ficc_zoo import FICCConfig, FICCModel
from ficc_zoo.data import open_dataset
from ficc_zoo.evaluate import (
    CARD_BEGIN,
    METRICS_KEY,
    EvalConfig,
    evaluate,
    labelled_transitions,
    stacked_observations,
)
from ficc_zoo.model import LatentAction
from ficc_zoo.synthetic import MOVES, SpriteGame

EPISODES, LENGTH = 3, 90
GROUPS = [[[0], [1, 2], [3], [4]], [[0], [1], [2], [3], [4]]]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of labelled .npz episodes of the sprite game, with an identifiability record."""
    root = tmp_path_factory.mktemp("labelled")
    frames, actions = SpriteGame().dataset(EPISODES, LENGTH, seed=0)
    for e, (f, a) in enumerate(zip(frames, actions)):
        terminals = np.zeros(len(f), dtype=bool)
        terminals[-1] = True
        np.savez(root / f"episode_{e:04d}.npz", frames=f, actions=np.append(a, 0), terminals=terminals)
    samples = [{"episode": 0, "t": t, "groups": GROUPS[t % 2]} for t in range(10)]
    (root / "identifiability.json").write_text(
        json.dumps({"num_actions": 5, "ceiling": 0.9, "samples": samples})
    )
    return root


@pytest.fixture(scope="module")
def model() -> FICCModel:
    torch.manual_seed(0)
    return FICCModel(FICCConfig.preset("tiny")).eval()


@pytest.fixture(scope="module")
def results(model: FICCModel, recording: Path) -> dict:
    return evaluate(model, recording, EvalConfig(rollouts=40, batch_size=64))


def test_transitions_and_stacking_follow_episodes(model: FICCModel, recording: Path) -> None:
    store = open_dataset(recording, model.config.obs)
    trans = labelled_transitions(store)
    # Every episode loses its last frame (no next frame) and nothing else.
    assert len(trans) == EPISODES * (LENGTH - 1)
    start, end = store.episodes[1]
    assert trans.frame.min() == 0 and (trans.frame != end - 1).all()
    obs = stacked_observations(store, np.array([start, start + 2]), stack=4)
    assert obs.shape == (2, 4, 64, 64)
    first = store.frames(np.array([start]))[0, :, :, 0]
    # At an episode start the first frame is repeated; two steps in, the stack ends at the current frame.
    for c in range(4):
        assert np.array_equal(obs[0, c], first)
    assert np.array_equal(obs[1, 0], first) and np.array_equal(obs[1, 1], first)
    assert np.array_equal(obs[1, 3], store.frames(np.array([start + 2]))[0, :, :, 0])


def test_evaluate_reports_every_section(results: dict) -> None:
    rec, cb, ctl, pix = (
        results["recoverability"],
        results["codebook"],
        results["controllability"],
        results["pixels"],
    )
    assert results["transitions"] == EPISODES * (LENGTH - 1)
    assert results["train_transitions"] + results["test_transitions"] == results["transitions"]
    assert results["num_actions"] == 5
    for key in ("counting_accuracy", "linear_probe", "nmi", "chance"):
        assert 0.0 <= rec[key] <= 1.0
    # The ceiling is recomputed from the recorded groups under the recording's own action frequencies.
    assert rec["ceiling_states"] == 10
    assert rec["chance"] < rec["ceiling"] <= 1.0
    assert rec["r_counting"] == pytest.approx(
        (rec["counting_accuracy"] - rec["chance"]) / (rec["ceiling"] - rec["chance"])
    )
    assert 1.0 <= cb["perplexity"] <= cb["num_codes"]
    assert 1 <= cb["active_codes"] <= cb["num_codes"]
    assert cb["collapsed"] == (cb["perplexity"] <= 1.5)
    assert sorted(int(a) for a in cb["mapping"]) == list(range(5))
    assert len(set(cb["mapping"].values())) == 5
    assert ctl["rollouts"] == 40 and ctl["k"] == [1, 2, 3, 4, 5] and ctl["space"] == "state"
    for name in ("inferred", "adapter", "random"):
        assert len(ctl[name]) == 5 and all(-1.0 <= v <= 1.0 for v in ctl[name])
    assert ctl["gap"] == pytest.approx([a - c for a, c in zip(ctl["inferred"], ctl["random"])])
    assert len(pix["f1_changed"]) == 5 and all(0.0 <= v <= 1.0 for v in pix["f1_changed"])
    # The sprite moves every step: some pixels change, and copying the last frame is not perfect.
    assert all(v > 0 for v in pix["changed_fraction"])
    assert all(math.isfinite(v) for v in pix["psnr_copy"])
    json.dumps(results, allow_nan=False)  # strict JSON: NaN was turned into null


class OracleModel(FICCModel):
    """A perfect inverse model of the sprite game: the code is the true action, read off the agent's move.

    The state carries the agent's position (from the 255-valued pixels of the last frame); the rest of
    the model (dynamics, decoders) is the random tiny one.
    """

    constant = False

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        state = super().encode(obs).clone()
        ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
        mask = (obs[:, -1] == 255).float()
        n = mask.sum((1, 2)).clamp_min(1)
        state[:, 0, 0, 0] = (mask * ys).sum((1, 2)) / n
        state[:, 0, 0, 1] = (mask * xs).sum((1, 2)) / n
        return state

    def infer_latent_action(self, state: torch.Tensor, next_state: torch.Tensor) -> LatentAction:
        move = ((next_state[:, 0, 0, :2] - state[:, 0, 0, :2]) / SpriteGame().step).round().long()
        table = torch.tensor(MOVES)
        code = (move[:, None, :] == table[None]).all(-1).float().argmax(1)
        if self.constant:
            code = torch.zeros_like(code)
        emb = self.embedding(code)
        return LatentAction(code=code, embedding=emb, pre_quant=emb)


def test_perfect_and_constant_inverse_models_score_known_values(recording: Path) -> None:
    torch.manual_seed(0)
    oracle = OracleModel(FICCConfig.preset("tiny")).eval()
    cfg = EvalConfig(rollouts=10)
    r = evaluate(oracle, recording, cfg)
    rec, cb = r["recoverability"], r["codebook"]
    # Codes line up with the labels transition by transition: everything is recovered.
    assert rec["counting_accuracy"] == 1.0 and rec["nmi"] == pytest.approx(1.0)
    assert rec["linear_probe"] == 1.0
    assert cb["h_code_given_action"] == pytest.approx(0.0, abs=1e-9) and cb["adapter_purity"] == 1.0
    assert cb["mapping"] == {str(a): a for a in range(5)} and cb["active_codes"] == 5
    assert rec["r_counting"] == pytest.approx((1.0 - rec["chance"]) / (rec["ceiling"] - rec["chance"]))
    # The adapter maps each action to its own code, so adapter and inferred unrolls coincide.
    assert r["controllability"]["adapter"] == pytest.approx(r["controllability"]["inferred"])

    oracle.constant = True
    r = evaluate(oracle, recording, cfg)
    rec, cb = r["recoverability"], r["codebook"]
    assert rec["nmi"] == 0.0 and cb["perplexity"] == pytest.approx(1.0) and cb["collapsed"]
    assert rec["counting_accuracy"] == pytest.approx(rec["chance"], abs=0.1)


def test_cli_evaluate_writes_json_metrics_and_card(
    model: FICCModel, recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = model.save_pretrained(
        tmp_path / "ckpt", metrics={"pretrain": {"steps": 10}}, card="# tiny model\n\nSome words.\n"
    )
    out = tmp_path / "eval.json"
    argv = [
        "evaluate",
        str(ckpt),
        "--data",
        str(recording),
        "--json",
        str(out),
        "--rollouts",
        "20",
        "--quiet",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "counting-table acc" in printed and "cos, adapter codes" in printed
    full = json.loads(out.read_text())
    game = full["results"][0]["game"]
    metrics = json.loads((ckpt / "metrics.json").read_text())
    assert metrics["pretrain"] == {"steps": 10}  # merged, not clobbered
    assert metrics[METRICS_KEY][game]["recoverability"] == full["results"][0]["recoverability"]
    card = (ckpt / "README.md").read_text()
    assert card.startswith("# tiny model") and card.count(CARD_BEGIN) == 1 and "| counting acc |" in card
    # A second run replaces the card section instead of appending another.
    assert main([*argv[:-1], "--quiet", "--max-transitions", "150"]) == 0
    assert (ckpt / "README.md").read_text().count(CARD_BEGIN) == 1


def test_cli_evaluate_errors_are_one_line(
    model: FICCModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = model.save_pretrained(tmp_path / "ckpt")
    frames, _ = SpriteGame().dataset(1, 30, seed=1)
    unlabelled = tmp_path / "unlabelled"
    unlabelled.mkdir()
    np.savez(unlabelled / "ep.npz", frames=frames[0])
    assert main(["evaluate", str(ckpt), "--data", str(unlabelled), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--labels" in err and "\n" not in err
    assert main(["evaluate", str(tmp_path / "nope"), "--data", str(unlabelled)]) == 2
    assert "error:" in capsys.readouterr().err


def _not_blank(path: Path) -> bool:
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    return img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50 and float(img[..., :3].std()) > 0.02


def test_cli_visualize_writes_every_figure(
    model: FICCModel, recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = model.save_pretrained(tmp_path / "ckpt")
    run = tmp_path / "run"
    run.mkdir()
    lines = [json.dumps({"step": 0, "event": "start", "parameters": 1000})]
    lines += [json.dumps({"step": s, "train/total": 5.0 / s, "lr": 0.02}) for s in range(5, 50, 5)]
    lines += [json.dumps({"step": s, "val/total": 6.0 / s}) for s in range(10, 50, 20)]
    (run / "metrics.jsonl").write_text("\n".join(lines) + '\n{"step": 5')  # a truncated last line
    out = tmp_path / "figs"
    assert main(["visualize", str(ckpt), "--data", str(recording), "--out", str(out), "--run", str(run)]) == 0
    names = {"rollout.png", "latent_effects.png", "counting_table.png", "training_curves.png"}
    assert {p.name for p in out.iterdir()} == names
    for name in names:
        assert _not_blank(out / name), name
    assert "rollout:" in capsys.readouterr().out
