"""Faults during training runs: kill -9 (even mid-checkpoint), Ctrl-C, a full disk, then --resume.

What must hold: at most one checkpoint interval of work is lost, no checkpoint on disk is ever
half-written, the leftovers of a killed write are cleaned up on resume, Ctrl-C on ``ficc pretrain``
saves where it is, and every failure is one line without a traceback. The kills are real processes
(``python -m ficc_zoo.cli.main``); the full disk is a monkeypatched write that fails half-way.
"""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.torch
import torch
from ficc_zoo.cli.main import main as cli_main
from safetensors.torch import load_file

from ficc_zoo.checkpoint import load_checkpoint, sha256_file
from ficc_zoo.config import FICCConfig
from ficc_zoo.data import open_dataset
from ficc_zoo.ez.finetune import finetune
from ficc_zoo.logging_utils import read_metrics
from ficc_zoo.pretrain import PretrainConfig, Trainer, apply_config_overrides

SMALL = [
    "obs.height=32",
    "obs.width=32",
    "channels=16",
    "stem_channels=8",
    "decoder_channels=16",
    "unroll_steps=3",
]
STEPS = 16
EVERY = 4
TRAIN = [f"train.checkpoint_every={EVERY}", "train.log_every=1", "train.val_batches=1", "train.batch_size=4",
         "train.threads=1", "train.progress=false"]  # fmt: skip

#: CartPole EfficientZero small enough for two shared cores; checkpoints every 100 env steps.
CARTPOLE = {"batch_size": 16, "num_simulations": 16, "num_envs": 2, "eval_episodes": 2, "eval_envs": 2,
            "eval_max_episode_steps": 60, "checkpoint_interval": 100, "eval_interval": 1000,
            "log_interval": 10, "block_size": 30}  # fmt: skip

FT_STEPS = 900
FT_EVERY = CARTPOLE["checkpoint_interval"]
FT_EPISODE_SLACK = 60


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> Iterator[None]:
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """.npy episodes of a square moved by hidden random actions, ingested once (processes reuse it)."""
    directory = tmp_path_factory.mktemp("rec") / "game"
    directory.mkdir()
    rng = np.random.default_rng(0)
    for e in range(2):
        frames = np.zeros((40, 32, 32), np.uint8)
        for t in range(40):
            y, x = rng.integers(0, 26, size=2)
            frames[t, y : y + 6, x : x + 6] = 255
        np.save(directory / f"episode{e}.npy", frames)
    model_cfg, _ = configs()
    open_dataset(directory, model_cfg.obs)
    return directory


def configs() -> tuple[FICCConfig, PretrainConfig]:
    return apply_config_overrides(
        FICCConfig.preset("tiny"), PretrainConfig.preset("tiny"), [*SMALL, *TRAIN, f"train.steps={STEPS}"]
    )


def env() -> dict[str, str]:
    out = dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1", PYTHONUNBUFFERED="1", HF_HUB_OFFLINE="1")
    out.pop("WORLD_SIZE", None)
    return out


def pretrain_cmd(rec: Path, run: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "ficc_zoo.cli.main", "pretrain", str(rec), "--preset", "tiny", "--out", str(run),
            "--steps", str(STEPS), "--no-progress", *extra, "--set", *SMALL, *TRAIN]  # fmt: skip


def finetune_cmd(run: Path, *extra: str) -> list[str]:
    sets = [a for k, v in CARTPOLE.items() for a in ("--set", f"{k}={v}")]
    return [sys.executable, "-m", "ficc_zoo.cli.main", "finetune", "CartPole-v1", "--model", "none", "--preset",
            "cartpole", "--out", str(run), "--env-steps", str(FT_STEPS), "--threads", "1", "--no-progress",
            *extra, *sets]  # fmt: skip


def start(cmd: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())


def wait_for(
    proc: subprocess.Popen[str],
    ready: Callable[[], bool],
    what: str,
    poll: float = 0.05,
    timeout: float = 120,
) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before {what}: {proc.stderr.read()}")  # type: ignore[union-attr]
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no {what} after {timeout} s")
        time.sleep(poll)


def ft_checkpoint_step(run: Path) -> int:
    """The env step of the finetune checkpoint on disk, -1 while there is none (or it is being swapped)."""
    try:
        return int(json.loads((run / "checkpoint" / "state.json").read_text())["run"]["env_steps"])
    except (OSError, ValueError, KeyError):
        return -1


def hidden_temps(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith(".")) if directory.is_dir() else []


def train_steps(run: Path) -> list[int]:
    return [int(r["step"]) for r in read_metrics(run) if "train/total" in r]


def saved_steps(run: Path) -> list[int]:
    return sorted(int(p.name.removeprefix("step-")) for p in (run / "checkpoints").glob("step-*"))


def assert_pretrain_checkpoints_whole(run: Path) -> None:
    """Every checkpoint a user (or --resume) can see loads completely: weights, trainer state, config."""
    for directory in [*(run / "checkpoints").glob("step-*"), run / "best", run / "final"]:
        if directory.exists():
            load_checkpoint(directory)
            if (directory / "trainer_state.json").exists():
                assert json.loads((directory / "trainer_state.json").read_text())["step"] > 0
                assert "rng/torch" in load_file(str(directory / "trainer_state.safetensors"))


def assert_finetune_checkpoint_whole(run: Path) -> int:
    """The finetune checkpoint loads completely; returns the env step it was taken at."""
    ckpt = run / "checkpoint"
    state = json.loads((ckpt / "state.json").read_text())
    assert load_file(str(ckpt / "learner.safetensors")) and load_file(str(ckpt / "torch_rng.safetensors"))
    with np.load(ckpt / "replay.npz", allow_pickle=False) as replay:
        assert len(replay.files) > 0
    return int(state["run"]["env_steps"])


# -- kill -9 and Ctrl-C, as real processes ---------------------------------------------------------


def test_pretrain_kill9_mid_checkpoint_then_ctrl_c_then_resume(recording: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    ckpts = run / "checkpoints"

    # kill -9 while the second checkpoint is being written (its hidden temp copy exists).
    first = start(pretrain_cmd(recording, run))
    wait_for(first, lambda: any(n.startswith(f".step-{2 * EVERY:08d}") for n in hidden_temps(ckpts))
             or (ckpts / f"step-{2 * EVERY:08d}").exists(), "the second checkpoint", poll=0.0005)  # fmt: skip
    first.send_signal(signal.SIGKILL)
    assert first.wait(60) == -signal.SIGKILL
    assert_pretrain_checkpoints_whole(run)
    leftovers = set(hidden_temps(ckpts))
    reached, kept = max(train_steps(run)), max(saved_steps(run))
    assert reached - kept <= EVERY, f"lost {reached - kept} steps, more than one interval"

    # --resume: starts at the last whole checkpoint, sweeps the killed write away; Ctrl-C then saves.
    # (The resumed run may itself be writing a checkpoint when we look: only the killed write's
    # leftovers must be gone.)
    second = start(pretrain_cmd(recording, run, "--resume"))
    wait_for(second, lambda: bool(train_steps(run)) and max(train_steps(run)) >= kept + EVERY + 2, "progress")
    assert not leftovers & set(hidden_temps(ckpts)), "the killed write was not swept away"
    second.send_signal(signal.SIGINT)
    _, err = second.communicate(timeout=60)
    assert second.returncode == 130, err
    assert "Traceback" not in err and f"steps {kept} -> {STEPS}" in err
    stopped = re.search(r"interrupted at step (\d+); checkpoint saved in .*--resume", err)
    assert stopped is not None, err
    step = int(stopped.group(1))
    assert step < STEPS and step == max(saved_steps(run)) == max(train_steps(run)), "Ctrl-C lost work"
    assert_pretrain_checkpoints_whole(run)

    third = start(pretrain_cmd(recording, run, "--resume"))
    _, err = third.communicate(timeout=120)
    assert third.returncode == 0 and f"done: {STEPS} steps" in err, err
    # One uninterrupted history: each step logged once, none torn, none missing.
    assert train_steps(run) == list(range(1, STEPS + 1))
    assert load_checkpoint(run / "final").config.obs.height == 32
    assert hidden_temps(ckpts) == [] and hidden_temps(run) == []


def test_finetune_kill9_mid_checkpoint_then_ctrl_c_then_resume(tmp_path: Path) -> None:
    run = tmp_path / "ft"
    first = start(finetune_cmd(run))
    wait_for(first, lambda: ft_checkpoint_step(run) > 0, "the first checkpoint")
    earlier = ft_checkpoint_step(run)
    # The next checkpoint replaces checkpoint/ through a hidden temp copy: kill while it is written.
    wait_for(first, lambda: any(n.startswith(".checkpoint.") for n in hidden_temps(run))
             or ft_checkpoint_step(run) > earlier, "the second checkpoint", poll=0.0005)  # fmt: skip
    first.send_signal(signal.SIGKILL)
    assert first.wait(60) == -signal.SIGKILL
    kept = assert_finetune_checkpoint_whole(run)
    reached = max(int(r["step"]) for r in read_metrics(run))
    # EfficientZero checkpoints only between episodes (exact resume), so one interval is
    # checkpoint_interval env steps plus the episodes still running when it fell due.
    assert kept >= FT_EVERY and reached - kept <= FT_EVERY + FT_EPISODE_SLACK, (reached, kept)

    # Ctrl-C saves a new checkpoint and exits cleanly in one line; it stays whole and resumable.
    second = start(finetune_cmd(run, "--resume"))
    wait_for(second, lambda: not hidden_temps(run) and max(int(r["step"]) for r in read_metrics(run)) > kept,
             "progress after the resume")  # fmt: skip
    second.send_signal(signal.SIGINT)
    _, err = second.communicate(timeout=60)
    if second.returncode == 0:
        # On a fast machine the resumed run can reach its end before the signal lands: then the kill -9
        # + --resume half is proven and the run must be complete; the Ctrl-C half is covered by pretrain.
        results = json.loads((run / "results.json").read_text())
        assert results["env_steps"] == FT_STEPS and "Traceback" not in err
        return
    assert second.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("interrupted; ") and "--resume" in err
    # Ctrl-C let the episodes in flight end, then saved: the run lost nothing past that point.
    assert assert_finetune_checkpoint_whole(run) > kept, err

    third = start(finetune_cmd(run, "--resume"))
    _, err = third.communicate(timeout=180)
    assert third.returncode == 0, err
    results = json.loads((run / "results.json").read_text())
    assert results["env_steps"] == FT_STEPS and results["final"]["episodes"] == 2
    assert (run / "agent" / "model.safetensors").is_file() and hidden_temps(run) == []


# -- a full disk, in-process -----------------------------------------------------------------------


def fail_writes_to(monkeypatch: pytest.MonkeyPatch, marker: str) -> list[str]:
    """safetensors writes whose path contains ``marker`` write half the file, then hit ENOSPC.

    Returns the list of paths that failed; appending ``"freed"`` to it (space was freed) stops the failures.
    """
    real = safetensors.torch.save_file
    failed: list[str] = []

    def save_file(tensors: dict[str, torch.Tensor], filename: Any, metadata: Any = None) -> None:
        if marker not in str(filename) or "freed" in failed:
            return real(tensors, filename, metadata=metadata)
        real(tensors, filename, metadata=metadata)
        data = Path(filename).read_bytes()
        Path(filename).write_bytes(data[: len(data) // 2])
        failed.append(str(filename))
        raise OSError(errno.ENOSPC, "No space left on device", str(filename))

    monkeypatch.setattr(safetensors.torch, "save_file", save_file)
    return failed


def digests(directory: Path) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in sorted(directory.iterdir())}


def test_full_disk_during_a_pretrain_checkpoint_keeps_the_previous_one(
    recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    model_cfg, train_cfg = configs()
    Trainer(model_cfg, train_cfg, [open_dataset(recording, model_cfg.obs)], run).fit(until=EVERY)
    previous = run / "checkpoints" / f"step-{EVERY:08d}"
    before = digests(previous)

    failed = fail_writes_to(monkeypatch, f"step-{2 * EVERY:08d}")
    argv = [str(a) for a in pretrain_cmd(recording, run, "--resume")[3:]]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert failed, "the simulated full disk was never hit"
    assert err[-1].startswith(f"error: disk full while writing the checkpoint at step {2 * EVERY}")
    assert f"the last complete checkpoint is {previous}" in err[-1] and "--resume" in err[-1]
    assert digests(previous) == before and saved_steps(run) == [EVERY]
    assert hidden_temps(run / "checkpoints") == [] and hidden_temps(run) == []
    assert_pretrain_checkpoints_whole(run)

    failed.append("freed")  # space freed: the same command continues
    assert cli_main(argv) == 0
    assert train_steps(run) == list(range(1, STEPS + 1))


def test_full_disk_during_a_finetune_checkpoint_keeps_the_previous_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "ft"
    torch.set_num_threads(1)
    stopped = finetune("CartPole-v1", run, None, "cartpole", env_steps=FT_STEPS, overrides=CARTPOLE,
                       progress=False, stop_at_env_step=FT_EVERY)  # fmt: skip
    assert stopped is None
    before, kept = digests(run / "checkpoint"), assert_finetune_checkpoint_whole(run)

    failed = fail_writes_to(monkeypatch, ".checkpoint.")
    assert cli_main([str(a) for a in finetune_cmd(run, "--resume")[3:]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert failed and err[-1].startswith("error: disk full while writing ") and "--resume" in err[-1]
    assert digests(run / "checkpoint") == before and hidden_temps(run) == []
    assert assert_finetune_checkpoint_whole(run) == kept >= FT_EVERY


def test_resume_restores_a_checkpoint_caught_mid_swap(recording: Path, tmp_path: Path) -> None:
    """A kill between atomic_dir's two renames leaves only ``.NAME.old-PID``: --resume puts it back."""
    run = tmp_path / "run"
    model_cfg, train_cfg = configs()
    store = open_dataset(recording, model_cfg.obs)
    Trainer(model_cfg, train_cfg, [store], run).fit(until=EVERY)
    ckpts = run / "checkpoints"
    (ckpts / f"step-{EVERY:08d}").rename(ckpts / f".step-{EVERY:08d}.old-4242")
    partial = ckpts / f".step-{2 * EVERY:08d}.x1y2.tmp"
    partial.mkdir()
    (partial / "model.safetensors").write_bytes(b"\x00" * 100)
    resumed = Trainer(model_cfg, train_cfg, [store], run, resume=True)
    assert resumed.start_step == EVERY
    assert saved_steps(run) == [EVERY] and hidden_temps(ckpts) == []
