"""End to end: `ficc finetune` on CartPole (scratch) and on Atari from a FICC tiny model, exact resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ficc_zoo.config import FICCConfig
from ficc_zoo.errors import ConfigError
from ficc_zoo.ez.finetune import finetune, learner_target, load_agent
from ficc_zoo.ez.hns import game_name, human_normalized_score
from ficc_zoo.model import FICCModel

CARTPOLE = dict(
    batch_size=16,
    num_simulations=4,
    num_envs=2,
    eval_episodes=2,
    eval_envs=2,
    eval_max_episode_steps=60,
    checkpoint_interval=100,
    eval_interval=100,
    log_interval=10,
    block_size=30,
)


@pytest.fixture(autouse=True)
def _one_thread() -> object:
    # Tiny networks: one thread avoids OpenMP spinning on a busy 2-core machine.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _weights(run: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(run / "agent" / "model.safetensors"))


def test_cartpole_end_to_end_and_exact_resume(tmp_path: Path) -> None:
    full = finetune(
        "CartPole-v1", tmp_path / "full", None, "cartpole", env_steps=240, overrides=CARTPOLE, progress=False
    )
    assert full is not None
    assert full["env_steps"] == 240 and full["learner_steps"] == round(2500 * 240 / 20000)
    assert full["final"]["episodes"] == 2 and len(full["final"]["returns"]) == 2
    assert full["final"]["hns"] is None  # CartPole is not an Atari 100k game
    tags = [e["tag"] for e in full["evaluations"]]
    assert tags == ["periodic", "periodic", "final"]
    on_disk = json.loads((tmp_path / "full" / "results.json").read_text())
    assert on_disk["final"]["mean_return"] == full["final"]["mean_return"]
    records = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert any("loss/total" in r for r in records) and any("selfplay/return" in r for r in records)
    assert (tmp_path / "full" / "tb").is_dir()

    # Interrupted after the checkpoint at 100 env steps, then resumed: the same agent, bit for bit.
    part = tmp_path / "part"
    assert (
        finetune(
            "CartPole-v1",
            part,
            None,
            "cartpole",
            env_steps=240,
            overrides=CARTPOLE,
            progress=False,
            stop_at_env_step=100,
        )
        is None
    )
    assert not (part / "results.json").exists() and (part / "checkpoint" / "replay.npz").is_file()
    resumed = finetune("CartPole-v1", part, None, "cartpole", resume=True, progress=False)
    assert resumed is not None
    assert resumed["final"]["returns"] == full["final"]["returns"]
    assert [e["mean_return"] for e in resumed["evaluations"]] == [
        e["mean_return"] for e in full["evaluations"]
    ]
    a, b = _weights(tmp_path / "full"), _weights(part)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    # The saved agent loads without pickle and acts.
    agent = load_agent(tmp_path / "full" / "agent")
    out = agent.initial(torch.zeros(1, 4))
    assert out.policy_logits.shape == (1, 2)


def test_atari_from_a_ficc_model_fills_the_adapter(tmp_path: Path) -> None:
    torch.manual_seed(0)
    fcfg = FICCConfig.preset("tiny")
    model_dir = FICCModel(fcfg).save_pretrained(tmp_path / "ficc")
    overrides = dict(
        batch_size=8,
        num_simulations=3,
        num_envs=2,
        eval_episodes=1,
        eval_envs=1,
        eval_max_episode_steps=40,
        adapter_interval=50,
        block_size=40,
        eval_interval=0,
        checkpoint_interval=0,
        log_interval=5,
        learner_steps=20,
    )
    run = tmp_path / "run"
    res = finetune(
        "BreakoutNoFrameskip-v4",
        run,
        str(model_dir),
        "tiny",
        env_steps=150,
        overrides=overrides,
        progress=False,
    )
    assert res is not None
    cfg_used = json.loads((run / "run.json").read_text())["config"]
    assert cfg_used["lr_schedule"] == "constant" and cfg_used["obs"]["height"] == 64
    adapter = res["adapter"]
    assert adapter["game"] == "Breakout" and adapter["adapter/transitions"] == 150
    mapping = adapter["mapping"]
    assert sorted(mapping.values()) == sorted(set(mapping.values()))  # one code per action
    agent = load_agent(run / "agent")
    assert agent.action_to_code.tolist() == [mapping[a] for a in range(4)]
    # R and D started from the FICC model; the codebook stayed frozen.
    ficc = FICCModel.from_pretrained(model_dir)
    assert torch.equal(agent.action_codebook, ficc.vq.codebook.weight)
    assert (run / "adapters" / "Breakout.json").is_file()
    assert res["final"]["hns"] == pytest.approx(
        human_normalized_score("Breakout", res["final"]["mean_return"])
    )


def test_pacing_spreads_learner_steps_over_env_steps() -> None:
    from ficc_zoo.ez.config import EZConfig

    cfg = EZConfig.preset("atari100k")
    assert learner_target(cfg, 2000) == 0
    assert learner_target(cfg, 51_000) == 60_000
    assert learner_target(cfg, 100_000) == 120_000


def test_hns_uses_table_9() -> None:
    assert human_normalized_score("BreakoutNoFrameskip-v4", 30.5) == pytest.approx(1.0)
    assert human_normalized_score("ALE/Pong-v5", -20.7) == pytest.approx(0.0)
    assert game_name("ChopperCommandNoFrameskip-v4") == "ChopperCommand"
    with pytest.raises(ConfigError):
        human_normalized_score("CartPole-v1", 100.0)


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ficc_zoo.cli.main import main

    assert main(["finetune", "CartPole-v1", "--preset", "cartpole", "--out", str(tmp_path / "r")]) == 2
    assert "--model is required" in capsys.readouterr().err
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "run.json").write_text("{}")
    assert (
        main(
            [
                "finetune",
                "CartPole-v1",
                "--model",
                "none",
                "--preset",
                "cartpole",
                "--out",
                str(tmp_path / "r"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume" in err[0]
    assert (
        main(["finetune", "CartPole-v1", "--model", "none", "--out", str(tmp_path / "x"), "--set", "bogus=1"])
        == 2
    )
    assert np.char.startswith(capsys.readouterr().err, "error:")


def test_resume_with_a_new_budget_extends_or_ends_the_run(tmp_path: Path) -> None:
    run = tmp_path / "run"
    first = finetune(
        "CartPole-v1",
        run,
        None,
        "cartpole",
        env_steps=240,
        overrides=CARTPOLE,
        progress=False,
        stop_at_env_step=100,
    )
    assert first is None
    # Longer: the learner steps grow with the budget (same replay ratio), and run.json says what changed.
    longer = finetune("CartPole-v1", run, None, "cartpole", resume=True, env_steps=300, progress=False)
    assert longer is not None and longer["env_steps"] == 300
    assert longer["learner_steps"] == round(round(2500 * 240 / 20000) * 300 / 240)
    info = json.loads((run / "run.json").read_text())
    assert info["config"]["env_steps"] == 300 and info["budget_changes"] == [{"env_steps": 300}]
    with pytest.raises(ConfigError, match="warm-up"):
        finetune("CartPole-v1", tmp_path / "run", None, "cartpole", resume=True, env_steps=10, progress=False)
    # A finished run given a larger budget goes on; its earlier final evaluation stays in the history.
    again = finetune("CartPole-v1", run, None, "cartpole", resume=True, env_steps=360, progress=False)
    assert again is not None and again["env_steps"] == 360 and again["final"]["env_step"] >= 360
    tags = [
        e["tag"] for e in json.loads((run / "checkpoint" / "state.json").read_text())["run"]["evaluations"]
    ]
    assert tags.count("final") == 1 and tags[-1] == "final" and "extended" in tags
