"""The pretraining trainer: schedules, augmentation, checkpoints, exact resume, multi-game, CLI, and as real
processes: kill -9 and Ctrl-C followed by --resume, and 2-process DDP over gloo."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from ficc_zoo.cli.main import main as cli_main
from safetensors.torch import load_file
from torch.nn import functional as F

from ficc_zoo.augment import AugmentConfig, Augmenter, shift
from ficc_zoo.config import FICCConfig
from ficc_zoo.data import open_dataset
from ficc_zoo.errors import ConfigError
from ficc_zoo.logging_utils import read_metrics
from ficc_zoo.model import FICCModel
from ficc_zoo.pretrain import (
    PretrainConfig,
    Trainer,
    apply_config_overrides,
    learning_rate,
    unused_parameters,
)

#: Small enough for 2 shared cores: 32x32 gray, 16 channels, unroll 3.
MODEL_SETS = [
    "obs.height=32",
    "obs.width=32",
    "channels=16",
    "stem_channels=8",
    "decoder_channels=16",
    "unroll_steps=3",
]
TRAIN_SETS = [
    "train.steps=8",
    "train.batch_size=4",
    "train.checkpoint_every=4",
    "train.log_every=1",
    "train.val_batches=1",
    # One thread: on shared cores an OpenMP team of two stalls at every barrier (60x slower measured).
    "train.threads=1",
    "train.progress=false",
]


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> Iterator[None]:
    """The trainer sets torch's (process-wide) thread count; give other tests theirs back."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def write_recording(
    directory: Path, episodes: int = 3, length: int = 50, size: int = 32, seed: int = 0
) -> Path:
    """A folder of .npy episodes (T, H, W): a square moved by hidden random actions."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    moves = [(0, 0), (0, 3), (0, -3), (3, 0), (-3, 0)]
    side = 6 + seed
    for e in range(episodes):
        frames = np.zeros((length, size, size), np.uint8)
        y, x = rng.integers(0, size - side, size=2)
        for t in range(length):
            dy, dx = moves[rng.integers(len(moves))]
            y, x = int(np.clip(y + dy, 0, size - side)), int(np.clip(x + dx, 0, size - side))
            frames[t, y : y + side, x : x + side] = 255
        np.save(directory / f"episode{e}.npy", frames)
    return directory


def configs(*extra: str) -> tuple[FICCConfig, PretrainConfig]:
    return apply_config_overrides(
        FICCConfig.preset("tiny"), PretrainConfig.preset("tiny"), [*MODEL_SETS, *TRAIN_SETS, *extra]
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rec = write_recording(tmp_path_factory.mktemp("rec") / "game")
    model_cfg, _ = configs()
    open_dataset(rec, model_cfg.obs)  # ingest once; every test and subprocess reuses the cached store
    return rec


def train_records(run_dir: Path) -> list[dict]:
    return [r for r in read_metrics(run_dir) if "train/total" in r]


def losses(run_dir: Path) -> list[dict]:
    """Per-step training records without the measured speed."""
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in train_records(run_dir)]


def test_cosine_schedule_follows_table8() -> None:
    cfg = PretrainConfig.preset("paper")
    lrs = [learning_rate(cfg, s) for s in range(0, cfg.steps, 997)]
    assert learning_rate(cfg, 0) == pytest.approx(0.02)
    assert learning_rate(cfg, cfg.steps - 1) == pytest.approx(2e-4)
    assert learning_rate(cfg, cfg.steps // 2) == pytest.approx((0.02 + 2e-4) / 2, rel=1e-3)
    assert all(a >= b for a, b in itertools.pairwise(lrs))
    assert (cfg.momentum, cfg.weight_decay, cfg.grad_clip, cfg.batch_size) == (0.9, 1e-4, 10.0, 256)


def test_released_schedule_stages() -> None:
    cfg = PretrainConfig.preset("released")
    assert (cfg.weight_decay, cfg.batch_size, cfg.clip_per_module) == (0.01, 128, True)
    # Geometric warm-up 1e-5 -> 0.02 over 4 stages, constant within a stage.
    assert learning_rate(cfg, 0) == pytest.approx(1e-5)
    assert learning_rate(cfg, 999) == pytest.approx(1e-5)
    assert learning_rate(cfg, 1000) == pytest.approx(1e-5 * 2000**0.25)
    assert learning_rate(cfg, 3999) == pytest.approx(1e-5 * 2000**0.75)
    # Geometric decay from 0.02 at stage 4 towards 2e-4 over 46 stages.
    assert learning_rate(cfg, 4000) == pytest.approx(0.02)
    assert learning_rate(cfg, 5000) == pytest.approx(0.02 * 0.01 ** (1 / 46))
    assert learning_rate(cfg, 49_999) == pytest.approx(0.02 * 0.01 ** (45 / 46))


def test_shift_equals_replicate_pad_and_crop() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(6, 4, 20, 20, generator=gen)
    dy = torch.tensor([-4, -1, 0, 2, 4, 3])
    dx = torch.tensor([4, 0, -3, 1, -4, 2])
    padded = F.pad(x, (4, 4, 4, 4), mode="replicate")
    expected = torch.stack(
        [padded[n, :, 4 + dy[n] : 24 + dy[n], 4 + dx[n] : 24 + dx[n]] for n in range(len(x))]
    )
    assert torch.equal(shift(x, dy, dx), expected)


def test_augmenter_is_per_observation_and_seeded() -> None:
    x = torch.full((64, 4, 16, 16), 0.5)
    aug = Augmenter(AugmentConfig(pad=0, intensity=0.05), seed=3)
    out = aug(x)
    factors = out[:, 0, 0, 0] / 0.5
    assert factors.min() >= 0.9 - 1e-6 and factors.max() <= 1.1 + 1e-6
    assert len(torch.unique(factors)) > 50  # one draw per observation
    assert torch.equal((out / 0.5)[:, :, :, :], factors[:, None, None, None].expand_as(out))
    aug.reseed(3)
    assert torch.equal(aug(x), out)
    aug.reseed(4)
    assert not torch.equal(aug(x), out)


def test_unused_parameters_are_found_and_frozen(recording: Path, tmp_path: Path) -> None:
    model_cfg, _ = configs()
    assert unused_parameters(FICCModel(model_cfg)) == []
    # LAG-D (no VQ bottleneck) never reads the codebook: DDP would stall on it, so it is frozen.
    lag_d, train_cfg = configs("quantize=false", "train.steps=1")
    assert unused_parameters(FICCModel(lag_d)) == ["vq.codebook.weight"]
    trainer = Trainer(lag_d, train_cfg, [open_dataset(recording, lag_d.obs)], tmp_path / "run")
    assert trainer.learner.frozen == ["vq.codebook.weight"]
    assert not trainer.model.vq.codebook.weight.requires_grad


def test_training_writes_checkpoints_best_final_and_logs(recording: Path, tmp_path: Path) -> None:
    model_cfg, train_cfg = configs("train.checkpoint_every=2", "train.keep_last=2")
    store = open_dataset(recording, model_cfg.obs)
    run = tmp_path / "run"
    result = Trainer(model_cfg, train_cfg, [store], run).fit()

    assert result.step == 8 and not result.interrupted and result.final == run / "final"
    model = FICCModel.from_pretrained(run / "final")
    assert model.config == model_cfg
    assert (run / "final" / "README.md").is_file()
    assert FICCModel.from_pretrained(run / "best").config == model_cfg
    kept = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert kept == ["step-00000006", "step-00000008"]  # keep_last=2 of 2, 4, 6, 8
    state = load_file(str(run / "checkpoints" / "step-00000008" / "trainer_state.safetensors"))
    # The tiny recipe uses Adam: its moments are saved per parameter (SGD would save momentum_buffer).
    assert any(k.startswith("optim/exp_avg/representation.") for k in state) and "rng/torch" in state
    meta = json.loads((run / "checkpoints" / "step-00000008" / "trainer_state.json").read_text())
    assert meta["step"] == 8 and meta["best_val"] == result.best_val

    records = read_metrics(run)
    assert records[0]["event"] == "start" and records[0]["parameters"] > 0
    train = train_records(run)
    assert [r["step"] for r in train] == list(range(1, 9))
    assert all(math.isfinite(r["train/total"]) and 1 <= r["train/perplexity"] <= 20 for r in train)
    assert train[0]["lr"] == pytest.approx(train_cfg.lr) and train[-1]["lr"] == pytest.approx(
        train_cfg.final_lr
    )
    val = [r for r in records if "val/total" in r]
    assert [r["step"] for r in val] == [2, 4, 6, 8]
    assert result.best_val == min(r["val/total"] for r in val)
    assert list((run / "tb").glob("events.out.tfevents.*"))


def test_resume_continues_exactly(recording: Path, tmp_path: Path) -> None:
    model_cfg, train_cfg = configs()
    store = open_dataset(recording, model_cfg.obs)
    Trainer(model_cfg, train_cfg, [store], tmp_path / "straight").fit()

    first = Trainer(model_cfg, train_cfg, [store], tmp_path / "resumed").fit(until=4)
    assert first.step == 4 and first.final is None
    again = Trainer(model_cfg, train_cfg, [store], tmp_path / "resumed", resume=True)
    assert again.start_step == 4
    again.fit()

    # Same losses at every step as the uninterrupted run (only the measured speed differs).
    assert losses(tmp_path / "resumed") == losses(tmp_path / "straight")
    assert len(losses(tmp_path / "resumed")) == 8
    a = load_file(str(tmp_path / "straight" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_changed_config_and_foreign_dirs(recording: Path, tmp_path: Path) -> None:
    model_cfg, train_cfg = configs("train.steps=2", "train.checkpoint_every=2")
    store = open_dataset(recording, model_cfg.obs)
    Trainer(model_cfg, train_cfg, [store], tmp_path / "run").fit()

    with pytest.raises(ConfigError, match="already holds a pretraining run"):
        Trainer(model_cfg, train_cfg, [store], tmp_path / "run")
    other = PretrainConfig.from_dict({**train_cfg.to_dict(), "lr": 0.05})
    with pytest.raises(
        ConfigError, match=rf"training recipe differs .*lr: saved {train_cfg.lr!r}, now 0\.05"
    ):
        Trainer(model_cfg, other, [store], tmp_path / "run", resume=True)
    with pytest.raises(ConfigError, match="model config differs"):
        Trainer(model_cfg.with_overrides(num_codes=8), train_cfg, [store], tmp_path / "run", resume=True)
    (tmp_path / "foreign").mkdir()
    with pytest.raises(ConfigError, match="is not a ficc pretrain run"):
        Trainer(model_cfg, train_cfg, [store], tmp_path / "foreign", resume=True)
    # Speed and bookkeeping settings may change on resume.
    faster = PretrainConfig.from_dict({**train_cfg.to_dict(), "log_every": 5, "keep_last": 1})
    assert Trainer(model_cfg, faster, [store], tmp_path / "run", resume=True).start_step == 2


def test_two_games_give_one_model_with_fair_sampling(recording: Path, tmp_path: Path) -> None:
    other = write_recording(tmp_path / "other_game", episodes=2, length=120, seed=1)
    model_cfg, train_cfg = configs("train.steps=2", "train.batch_size=8")
    stores = [open_dataset(recording, model_cfg.obs), open_dataset(other, model_cfg.obs)]
    trainer = Trainer(model_cfg, train_cfg, stores, tmp_path / "run")
    which = np.concatenate([trainer.sampler.sample_indices(s)[0] for s in range(50)])
    # Equal weight per game although the second holds 240 frames and the first 150.
    assert abs(np.mean(which == 0) - 0.5) < 0.1
    result = trainer.fit()
    assert result.final is not None and FICCModel.from_pretrained(result.final).config.num_codes == 20
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [d["num_frames"] for d in run["data"]] == [150, 240]


def test_cli_pretrain_and_one_line_errors(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    sets = [*MODEL_SETS, "train.threads=1", "train.val_batches=1"]
    args = [
        "pretrain",
        str(recording),
        "--preset",
        "tiny",
        "--out",
        str(run),
        "--steps",
        "3",
        "--batch-size",
        "4",
    ]
    assert cli_main([*args, "--checkpoint-every", "2", "--no-progress", "--set", *sets]) == 0
    assert FICCModel.from_pretrained(run / "final").config.obs.height == 32
    assert "done: 3 steps" in capsys.readouterr().err

    assert cli_main([*args, "--no-progress", "--set", *sets]) == 2
    assert "already holds a pretraining run; pass --resume" in capsys.readouterr().err
    assert cli_main([*args, "--out", str(tmp_path / "x"), "--set", "train.bogus=1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown train field 'train.bogus'") and err.count("\n") == 1
    assert cli_main([*args, "--out", str(tmp_path / "y"), "--set", "train.lr=fast"]) == 2
    assert "train.lr='fast' has the wrong type" in capsys.readouterr().err


# -- real processes ------------------------------------------------------------------------------

STEPS = 24


def _env() -> dict[str, str]:
    env = dict(os.environ, TQDM_DISABLE="1", PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    return env


def _pretrain(
    rec: Path, run: Path, *extra: str, sets: tuple[str, ...] = (), launcher: list[str] | None = None
) -> subprocess.Popen[str]:
    cmd = [
        *(launcher or [sys.executable]),
        "-m",
        "ficc_zoo.cli.main",
        "pretrain",
        str(rec),
        "--preset",
        "tiny",
        "--out",
        str(run),
        "--no-progress",
        *extra,
        "--set",
        *MODEL_SETS,
        *TRAIN_SETS,
        *sets,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())


def _wait_for_checkpoint(proc: subprocess.Popen[str], run: Path, step: int, timeout: float = 120) -> None:
    marker = run / "checkpoints" / f"step-{step:08d}" / "trainer_state.json"
    deadline = time.monotonic() + timeout
    while not marker.exists():
        if proc.poll() is not None:
            raise AssertionError(f"pretrain exited early ({proc.returncode}): {proc.stderr.read()}")  # type: ignore[union-attr]
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no checkpoint at step {step} after {timeout} s")
        time.sleep(0.01)


def test_kill9_and_ctrl_c_then_resume_match_an_uninterrupted_run(recording: Path, tmp_path: Path) -> None:
    model_cfg, train_cfg = configs(f"train.steps={STEPS}")
    store = open_dataset(recording, model_cfg.obs)
    Trainer(model_cfg, train_cfg, [store], tmp_path / "straight").fit()

    run = tmp_path / "run"
    steps = f"--steps={STEPS}"
    killed = _pretrain(recording, run, steps)
    _wait_for_checkpoint(killed, run, 4)
    killed.send_signal(signal.SIGKILL)
    assert killed.wait(60) == -signal.SIGKILL

    # Resume, then Ctrl-C: the run saves where it is and says how to continue.
    interrupted = _pretrain(recording, run, steps, "--resume")
    _wait_for_checkpoint(interrupted, run, 8)
    interrupted.send_signal(signal.SIGINT)
    _, err = interrupted.communicate(timeout=60)
    assert interrupted.returncode == 130, err
    assert "interrupted at step" in err and "--resume" in err
    saved = max(int(p.name.removeprefix("step-")) for p in (run / "checkpoints").iterdir())
    assert 8 <= saved < STEPS

    finished = _pretrain(recording, run, steps, "--resume")
    _, err = finished.communicate(timeout=120)
    assert finished.returncode == 0, err

    assert losses(run) == losses(tmp_path / "straight")
    assert [r["step"] for r in losses(run)] == list(range(1, STEPS + 1))
    a = load_file(str(run / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "straight" / "final" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_ddp_two_cpu_processes_gloo_train_one_model(recording: Path, tmp_path: Path) -> None:
    run = tmp_path / "ddp"
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    proc = _pretrain(
        recording,
        run,
        "--steps=4",
        "--batch-size=8",
        "--checkpoint-every=2",
        sets=("train.threads=1",),
        launcher=launcher,
    )
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    assert "2 processes" in err

    records = read_metrics(run)
    start = records[0]
    assert start["event"] == "start" and start["world_size"] == 2 and start["threads"] == 1
    # Only rank 0 logs and saves: one record per step, one model.
    assert [r["step"] for r in records if "train/total" in r] == [1, 2, 3, 4]
    model = FICCModel.from_pretrained(run / "final")
    fresh = FICCModel(model.config)
    trained = model.state_dict()["representation.downsample.conv1.weight"]
    assert not torch.equal(trained, fresh.state_dict()["representation.downsample.conv1.weight"])
    # The run's sampling depends on the number of processes, so a 1-process resume is refused.
    model_cfg, train_cfg = configs("train.steps=4", "train.batch_size=8", "train.checkpoint_every=2")
    store = open_dataset(recording, model_cfg.obs)
    with pytest.raises(ConfigError, match="number of DDP processes differs"):
        Trainer(model_cfg, train_cfg, [store], run, resume=True)
