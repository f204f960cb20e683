"""The bad-input catalogue: every entry is one thing a user can get wrong, through the CLI or the API.

Each case must fail with ONE line that names the offending thing (a file, a flag, a name) and says how
to fix it; the CLI must exit non-zero without a Python traceback; nothing may be left behind (no half
stores, run dirs, temp files or caches). The CLI cases run in-process (``main(argv)``: an exception
escaping it would be the traceback) and a sample of them as real ``python -m ficc_zoo.cli.main``
processes.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from ficc_zoo.cli.main import main as cli_main
from gymnasium import spaces
from safetensors.torch import load_file, save_file

import ficc_zoo
from ficc_zoo.checkpoint import load_checkpoint, sha256_file
from ficc_zoo.config import FICCConfig, ObsConfig
from ficc_zoo.data import open_dataset
from ficc_zoo.data.video import write_video
from ficc_zoo.errors import CheckpointError, ConfigError, DataError, EnvError, FICCError, HubError
from ficc_zoo.ez.finetune import finetune, load_agent
from ficc_zoo.hub import DirRegistry, push_to_hub
from ficc_zoo.model import FICCModel
from ficc_zoo.pretrain import PretrainConfig, Trainer, apply_config_overrides
from ficc_zoo.registry import ENV_EXTRA_REGISTRIES
from ficc_zoo.wrappers import FICCWrapper

#: A 32x32 model small enough for the shared cores (the same shape every pretrain case uses).
SMALL = [
    "obs.height=32",
    "obs.width=32",
    "channels=16",
    "stem_channels=8",
    "decoder_channels=16",
    "unroll_steps=3",
]
SMALL_TRAIN = ["train.steps=4", "train.batch_size=4", "train.threads=1", "train.progress=false"]


# -- the world the cases break ---------------------------------------------------------------------


def write_recording(directory: Path, seed: int, episodes: int = 2, length: int = 30) -> Path:
    """.npy episodes (T, 32, 32) of a square moved by hidden random actions."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        frames = np.zeros((length, 32, 32), np.uint8)
        for t in range(length):
            y, x = rng.integers(0, 26, size=2)
            frames[t, y : y + 6, x : x + 6] = 255
        np.save(directory / f"episode{e}.npy", frames)
    return directory


@dataclass
class World:
    root: Path
    ckpt: Path  # a valid tiny checkpoint (64x64 gray x4)
    rec: Path  # a 32x32 recording, already ingested for SMALL
    rec_other: Path  # another recording, already ingested for SMALL
    run: Path  # a pretraining run (run.json) on `rec`
    video: Path  # a valid lossless video
    registry: Path  # a team registry.json pinning `bundled` by sha256
    bundled: Path
    ft: Path  # a CartPole EfficientZero run stopped after its first checkpoint


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    threads = torch.get_num_threads()
    root = tmp_path_factory.mktemp("world")
    torch.manual_seed(0)
    ckpt = FICCModel(FICCConfig.preset("tiny")).save_pretrained(root / "ckpt")
    model_cfg, train_cfg = apply_config_overrides(
        FICCConfig.preset("tiny"), PretrainConfig.preset("tiny"), [*SMALL, *SMALL_TRAIN]
    )
    rec = write_recording(root / "rec", seed=0)
    rec_other = write_recording(root / "rec-other", seed=1)
    stores = [open_dataset(r, model_cfg.obs) for r in (rec, rec_other)]
    Trainer(model_cfg, train_cfg, stores[:1], root / "run")  # claims the run dir: writes run.json
    video = root / "clip.mkv"
    write_video(video, np.random.default_rng(0).integers(0, 256, (40, 32, 32, 3), dtype=np.uint8), fps=15)
    bundled = FICCModel(FICCConfig.preset("tiny")).save_pretrained(root / "zoo" / "ficc-tiny-pinned")
    entry = {
        "name": "ficc-tiny-pinned",
        "games": ["ALE/Pong-v5"],
        "preset": "tiny",
        "description": "pinned test model",
        "files": {f.name: sha256_file(f) for f in bundled.iterdir()},
        "bundled": "ficc-tiny-pinned",
    }
    registry = root / "zoo" / "registry.json"
    registry.write_text(json.dumps({"format": 1, "models": [entry]}))
    torch.set_num_threads(1)
    small_ez = {"batch_size": 8, "num_simulations": 2, "num_envs": 1, "eval_episodes": 1, "eval_envs": 1,
                "checkpoint_interval": 40, "eval_interval": 0, "block_size": 20}  # fmt: skip
    finetune("CartPole-v1", root / "ft", None, "cartpole", env_steps=200, overrides=small_ez, progress=False,
             stop_at_env_step=40)  # fmt: skip
    torch.set_num_threads(threads)
    yield World(root, ckpt, rec, rec_other, root / "run", video, registry, bundled, root / "ft")


def copy_ckpt(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def tree(*roots: Path) -> set[str]:
    """Every path under the roots, to check that a failure leaves nothing behind."""
    return {str(p) for r in roots for p in r.rglob("*")}


# -- breaking things -------------------------------------------------------------------------------
# Each builder gets (world, tmp) and returns the CLI argv (a list) or the API call (a callable).


def junk_video(w: World, t: Path) -> list[str]:
    (t / "junk.mp4").write_bytes(b"\x00\x01garbage" * 64)
    return ["ingest", str(t / "junk.mp4"), "--out", str(t / "store"), "--preset", "tiny"]


def truncated_video(w: World, t: Path) -> list[str]:
    data = w.video.read_bytes()
    (t / "cut.mkv").write_bytes(data[: len(data) // 2])
    return ["ingest", str(t / "cut.mkv"), "--out", str(t / "store"), "--preset", "tiny"]


def empty_video(w: World, t: Path) -> list[str]:
    (t / "empty.mp4").write_bytes(b"")
    return ["ingest", str(t / "empty.mp4"), "--out", str(t / "store"), "--preset", "tiny"]


def empty_data_dir(w: World, t: Path) -> list[str]:
    (t / "nothing").mkdir()
    return pretrain_args(t / "nothing", t / "run")


def unreadable_frames_dir(w: World, t: Path) -> list[str]:
    (t / "frames").mkdir()
    for i in range(3):
        (t / "frames" / f"{i:03d}.png").write_bytes(b"\x89PNG but not really" * 8)
    return pretrain_args(t / "frames", t / "run")


def missing_data(w: World, t: Path) -> list[str]:
    return pretrain_args(t / "no-such-recording", t / "run")


def array(name: str, arr: np.ndarray) -> Callable[[World, Path], list[str]]:
    def build(w: World, t: Path) -> list[str]:
        np.save(t / name, arr)
        return ["ingest", str(t / name), "--out", str(t / "store"), "--preset", "tiny"]

    return build


def pretrain_args(data: Path, out: Path, *extra: str) -> list[str]:
    return ["pretrain", str(data), "--preset", "tiny", "--out", str(out), "--no-progress", *extra,
            "--set", *SMALL, *SMALL_TRAIN]  # fmt: skip


def store_for_other_model(w: World, t: Path) -> list[str]:
    # The 32x32 store, given to the default 64x64 tiny model.
    store = next((w.rec / ".ficc_store").iterdir())
    return ["pretrain", str(store), "--preset", "tiny", "--out", str(t / "run"), "--no-progress"]


def resume_foreign_data(w: World, t: Path) -> list[str]:
    return pretrain_args(w.rec_other, w.run, "--resume")


def resume_not_a_run(w: World, t: Path) -> list[str]:
    return pretrain_args(w.rec, w.ckpt, "--resume")


def resume_other_model(w: World, t: Path) -> list[str]:
    return [*pretrain_args(w.rec, w.run, "--resume"), "num_codes=12"]


def evaluate_ckpt(mutate: Callable[[Path], None]) -> Callable[[World, Path], list[str]]:
    def build(w: World, t: Path) -> list[str]:
        ckpt = copy_ckpt(w.ckpt, t / "model")
        mutate(ckpt)
        return ["evaluate", str(ckpt), "--data", str(w.rec), "--no-write", "--quiet"]

    return build


def drop_weights(ckpt: Path) -> None:
    (ckpt / "model.safetensors").unlink()


def read_state(ckpt: Path) -> dict[str, torch.Tensor]:
    # Copies: load_file maps the file, which is about to be overwritten.
    return {k: v.clone() for k, v in load_file(str(ckpt / "model.safetensors")).items()}


def wrong_shape_tensor(ckpt: Path) -> None:
    state = read_state(ckpt)
    state["vq.codebook.weight"] = torch.zeros(3, 3)
    save_file(state, str(ckpt / "model.safetensors"))


def newer_format(ckpt: Path) -> None:
    raw = json.loads((ckpt / "config.json").read_text())
    raw["config"]["format_version"] = 99
    (ckpt / "config.json").write_text(json.dumps(raw))


def pickle_disguised(ckpt: Path) -> None:
    state = read_state(ckpt)
    torch.save(state, ckpt / "model.safetensors")  # a pickle zip under the safetensors name


def truncated_weights(ckpt: Path) -> None:
    data = (ckpt / "model.safetensors").read_bytes()
    (ckpt / "model.safetensors").write_bytes(data[: len(data) // 3])


def broken_config(ckpt: Path) -> None:
    (ckpt / "config.json").write_text('{"model_type": "ficc", "config": {')


def tampered_registered(w: World, t: Path) -> list[str]:
    zoo = t / "zoo"
    copy_ckpt(w.bundled, zoo / "ficc-tiny-pinned")
    (zoo / "registry.json").write_text(w.registry.read_text())
    weights = zoo / "ficc-tiny-pinned" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    return ["evaluate", "ficc-tiny-pinned", "--data", str(w.rec), "--no-write", "--quiet"]


def damaged_finetune_checkpoint(w: World, t: Path) -> list[str]:
    run = shutil.copytree(w.ft, t / "ft")
    replay = run / "checkpoint" / "replay.npz"
    replay.write_bytes(replay.read_bytes()[:200])
    return ["finetune", "CartPole-v1", "--resume", "--out", str(run), "--no-progress"]


def plain(*argv: str) -> Callable[[World, Path], list[str]]:
    return lambda w, t: [a.format(t=t, ckpt=w.ckpt, rec=w.rec, run=w.run, ft=w.ft) for a in argv]


# -- gymnasium envs the model cannot serve ---------------------------------------------------------


class PixelEnv(gym.Env[np.ndarray, Any]):
    """A minimal image env with a chosen action space."""

    def __init__(self, action_space: gym.Space[Any], shape: tuple[int, ...] = (48, 48, 3)) -> None:
        self.observation_space = spaces.Box(0, 255, shape, np.uint8)
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> Any:
        return self.observation_space.sample(), 0.0, False, False, {}


def env_case(
    action_space: gym.Space[Any], shape: tuple[int, ...] = (48, 48, 3)
) -> Callable[[World, Path], Any]:
    return lambda w, t: lambda: ficc_zoo.make_env(PixelEnv(action_space, shape), model=w.ckpt)


def wrapper_wrong_obs(w: World, t: Path) -> Callable[[], Any]:
    # Already preprocessed, but for a 32x32 model: (4, 32, 32) instead of (4, 64, 64).
    env = PixelEnv(spaces.Discrete(4), (4, 32, 32))
    return lambda: FICCWrapper(env, FICCModel.from_pretrained(w.ckpt))


def bad_adapter(w: World, t: Path) -> Callable[[], Any]:
    ckpt = copy_ckpt(w.ckpt, t / "model")
    adapter = ficc_zoo.ActionAdapter(4, 20).to_dict()
    adapter["mapping"] = [0, 1, 99, 2]  # edited by hand: there is no code 99
    (ckpt / "adapter.json").write_text(json.dumps(adapter))
    return lambda: ficc_zoo.make_env(PixelEnv(spaces.Discrete(4)), model=ckpt)


def encode_wrong_shape(w: World, t: Path) -> Callable[[], Any]:
    model = FICCModel.from_pretrained(w.ckpt)
    return lambda: model.encode(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def api_ckpt(mutate: Callable[[Path], None]) -> Callable[[World, Path], Callable[[], Any]]:
    def build(w: World, t: Path) -> Callable[[], Any]:
        ckpt = copy_ckpt(w.ckpt, t / "model")
        mutate(ckpt)
        return lambda: load_checkpoint(ckpt)

    return build


def drop_config(ckpt: Path) -> None:
    (ckpt / "config.json").unlink()


def dir_registry_traversal(w: World, t: Path) -> Callable[[], Any]:
    return lambda: DirRegistry(t / "registry").push(w.ckpt, "org/../../escape")


def push_api_no_token(w: World, t: Path) -> Callable[[], Any]:
    return lambda: push_to_hub(w.ckpt, "org/model", token=None, endpoint="http://127.0.0.1:9")


def open_dataset_nan(w: World, t: Path) -> Callable[[], Any]:
    np.save(t / "nan.npy", np.full((4, 32, 32), np.nan, np.float32))
    return lambda: open_dataset(t / "nan.npy", ObsConfig(height=32, width=32, grayscale=True))


# -- the catalogue ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[World, Path], Any]
    #: Regexes the message must contain: the first names the thing, the others the fix.
    expect: tuple[str, ...]
    error: type[FICCError] = FICCError
    #: Environment of the case (None unsets; ``{t}`` is the case's work dir).
    env: dict[str, str | None] = field(default_factory=dict)

    def environ(self, work: Path) -> dict[str, str | None]:
        return {k: v.format(t=work) if v is not None else None for k, v in self.env.items()}


ONLINE = {"HF_HUB_OFFLINE": "0", "HF_TOKEN": None}

CLI_CASES = [
    Case("ingest-corrupt-video", junk_video, (r"junk\.mp4", r"cannot open video")),
    Case("ingest-truncated-video", truncated_video, (r"cut\.mkv is truncated", r"--allow-truncated")),
    Case("ingest-empty-video", empty_video, (r"empty\.mp4", r"cannot open video")),
    Case("pretrain-empty-data-dir", empty_data_dir, (r"nothing has no frames", r"point at the folder")),
    Case("pretrain-unreadable-frames", unreadable_frames_dir, (r"000\.png", r"re-?save|convert|delete|fix")),
    Case("pretrain-missing-data", missing_data, (r"no-such-recording does not exist", r"give a video")),
    Case("ingest-frames-wrong-shape", array("flat.npy", np.zeros((5, 8), np.uint8)), (r"flat\.npy", r"expected frames")),
    Case("ingest-frames-5-channels", array("five.npy", np.zeros((3, 8, 8, 5), np.uint8)), (r"five\.npy", r"expected 1 \(gray\) or 3")),
    Case("ingest-frames-wrong-dtype", array("ints.npy", np.zeros((3, 8, 8), np.int64)), (r"ints\.npy has dtype int64", r"astype\(np\.uint8\)")),
    Case("ingest-frames-nan", array("nan.npy", np.full((3, 8, 8), np.nan, np.float32)), (r"nan\.npy contains NaN", r"fix or drop")),
    Case("ingest-frames-zero", array("zero.npy", np.zeros((0, 8, 8), np.uint8)), (r"zero\.npy has zero frames", r"at least one frame")),
    Case("pretrain-store-for-other-model", store_for_other_model, (r"holds 32x32 gray frames but the model expects 64x64", r"ingest .* again")),
    Case("pretrain-resume-foreign-data", resume_foreign_data, (r"cannot resume .*run: the training data differs", r"another --out")),
    Case("pretrain-resume-other-model", resume_other_model, (r"model config differs .*num_codes", r"another --out")),
    Case("pretrain-resume-not-a-run", resume_not_a_run, (r"ckpt is not a ficc pretrain run", r"drop --resume")),
    Case("pretrain-steps-zero", plain("pretrain", "{rec}", "--out", "{t}/run", "--steps", "0"), (r"--steps", r"must be >= 1")),
    Case("pretrain-batch-not-int", plain("pretrain", "{rec}", "--out", "{t}/run", "--batch-size", "lots"), (r"--batch-size", r"is not an integer")),
    Case("pretrain-bad-set-value", plain("pretrain", "{rec}", "--out", "{t}/run", "--set", "num_codes=0"), (r"num_codes=0", r"must be >= 1")),
    Case("pretrain-unknown-set-field", plain("pretrain", "{rec}", "--out", "{t}/run", "--set", "train.bogus=1"), (r"train\.bogus", r"see `ficc pretrain --help`")),
    Case("evaluate-missing-weights", evaluate_ckpt(drop_weights), (r"model has no model\.safetensors", r"re-download")),
    Case("evaluate-wrong-shape-tensor", evaluate_ckpt(wrong_shape_tensor), (r"vq\.codebook\.weight has shape \(3, 3\)", r"do not belong together")),
    Case("evaluate-newer-format", evaluate_ckpt(newer_format), (r"config\.json: config format_version 99 is newer", r"pip install -U ficc-zoo")),
    Case("evaluate-pickle-disguised", evaluate_ckpt(pickle_disguised), (r"model\.safetensors is not a valid safetensors", r"pickle in disguise")),
    Case("evaluate-broken-config", evaluate_ckpt(broken_config), (r"config\.json is not valid JSON", r"re-download")),
    Case("evaluate-tampered-registered", tampered_registered, (r"model\.safetensors has sha256 .* expected", r"pull the model again"), env={ENV_EXTRA_REGISTRIES: "{t}/zoo/registry.json"}),
    Case("evaluate-train-fraction", plain("evaluate", "{ckpt}", "--data", "{rec}", "--train-fraction", "1.5"), (r"--train-fraction 1\.5", r"below 1")),
    Case("info-unknown-model", plain("info", "ficc-no-such-model"), (r"ficc-no-such-model", r"see `ficc list`")),
    Case("pull-malformed-repo-id", plain("pull", "org/a/b"), (r"'org/a/b' is not a valid repo id", r"use ORG/NAME")),
    Case("pull-path-traversal", plain("pull", "org/..@main"), (r"'org/\.\.' is not a valid repo id", r"no '\.\.'")),
    Case("register-path-traversal", plain("register", "{ckpt}", "--name", "../evil", "--game", "ALE/Pong-v5", "--registry", "{t}/reg.json"), (r"\.\./evil", r"letters|use")),
    Case("pull-offline-uncached", plain("pull", "org/never-downloaded"), (r"org/never-downloaded is not in the Hugging Face cache", r"unset HF_HUB_OFFLINE"), env={"HF_HUB_OFFLINE": "1"}),
    Case("push-without-token", plain("push", "{ckpt}", "org/model", "--endpoint", "http://127.0.0.1:9"), (r"no Hugging Face token", r"hf auth login"), env=ONLINE),
    Case("push-unreachable-endpoint", plain("push", "{ckpt}", "org/model", "--endpoint", "http://127.0.0.1:9"), (r"cannot reach http://127\.0\.0\.1:9 to push org/model", r"check the network, --endpoint"), env={**ONLINE, "HF_TOKEN": "hf_" + "x" * 30}),
    Case("finetune-env-steps-too-small", plain("finetune", "CartPole-v1", "--model", "none", "--preset", "cartpole", "--out", "{t}/ft", "--env-steps", "1"), (r"--env-steps 1 is too small", r"at least 2")),
    Case("finetune-unknown-env", plain("finetune", "NoSuchGame-v9", "--model", "none", "--preset", "cartpole", "--out", "{t}/ft"), (r"NoSuchGame-v9", r"check the env id")),
    Case("finetune-resume-pretrain-run", plain("finetune", "CartPole-v1", "--resume", "--out", "{run}"), (r"run/run\.json was not written by ficc finetune", r"drop --resume")),
    Case("pretrain-resume-finetune-run", lambda w, t: pretrain_args(w.rec, w.ft, "--resume"), (r"ft/run\.json was not written by ficc pretrain", r"point --out at a pretraining run")),
    Case("finetune-resume-damaged-checkpoint", damaged_finetune_checkpoint, (r"ft/checkpoint is damaged", r"restore it from a backup")),
    Case("finetune-resume-nothing", plain("finetune", "CartPole-v1", "--resume", "--out", "{t}/ft"), (r"ft has no run\.json", r"without --resume")),
]  # fmt: skip

API_CASES = [
    Case("make-env-more-actions-than-codes", env_case(spaces.Discrete(21)), (r"21 actions but the model only 20 latent codes", r"allow_sharing=True"), EnvError),
    Case("make-env-continuous-actions", env_case(spaces.Box(-1, 1, (2,))), (r"action space Box.* is not Discrete", r"discretise")),
    Case("make-env-vector-observations", env_case(spaces.Discrete(2), (4,)), (r"observation space Box.* is not an image", r"AddRenderObservation"), EnvError),
    Case("wrapper-obs-for-another-model", wrapper_wrong_obs, (r"observation space Box.*\(4, 32, 32\).* does not fit the model", r"ficc_zoo\.make_env"), EnvError),
    Case("make-env-tampered-adapter", bad_adapter, (r"adapter\.json of .*model: adapter mapping must list one code in \[0, 20\)", r"delete that file"), CheckpointError),
    Case("encode-wrong-shape", encode_wrong_shape, (r"observation shape \(3, 64, 64\) does not match the model's \(4, 64, 64\)", r"preprocess with ficc_zoo\.make_env"), EnvError),
    Case("load-missing-config", api_ckpt(drop_config), (r"model has no config\.json", r"not a FICC checkpoint"), CheckpointError),
    Case("load-truncated-weights", api_ckpt(truncated_weights), (r"model\.safetensors is not a valid safetensors", r"re-download"), CheckpointError),
    Case("load-unknown-name", lambda w, t: lambda: ficc_zoo.load("ficc-nope"), (r"unknown model 'ficc-nope'", r"see `ficc list`"), CheckpointError),
    Case("load-path-traversal", lambda w, t: lambda: ficc_zoo.load("org/../x"), (r"org/\.\./x", r"check the path|valid repo id")),
    Case("dir-registry-traversal", dir_registry_traversal, (r"org/\.\./\.\./escape", r"no '\.\.'"), ConfigError),
    Case("push-api-without-token", push_api_no_token, (r"no Hugging Face token", r"HF_TOKEN"), HubError, env=ONLINE),
    Case("load-agent-ficc-checkpoint", lambda w, t: lambda: load_agent(w.ckpt), (r"ckpt/config\.json is not an EfficientZero agent", r"pass RUN_DIR/agent"), CheckpointError),
    Case("open-dataset-nan", open_dataset_nan, (r"nan\.npy contains NaN", r"fix or drop"), DataError),
]  # fmt: skip


# -- running a case --------------------------------------------------------------------------------


@pytest.fixture
def case_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Callable[[Case, Path], None]:
    """Apply a case's environment, also to huggingface_hub's import-time constants, for in-process runs."""
    import huggingface_hub.constants as hf_constants

    # No token from the developer's machine may help (or leak into) a case.
    monkeypatch.setattr(hf_constants, "HF_TOKEN_PATH", str(tmp_path / "no-token"))
    monkeypatch.setattr(hf_constants, "HF_STORED_TOKENS_PATH", str(tmp_path / "no-stored-tokens"))
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv(ENV_EXTRA_REGISTRIES, "")

    def apply(case: Case, work: Path) -> None:
        for key, value in case.environ(work).items():
            if value is None:
                monkeypatch.delenv(key, raising=False)
            else:
                monkeypatch.setenv(key, value)
        if "HF_HUB_OFFLINE" in case.env:
            monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", case.env["HF_HUB_OFFLINE"] == "1")

    return apply


def check_message(message: str, case: Case) -> None:
    assert message and "\n" not in message.strip(), f"not one line: {message!r}"
    assert "Traceback" not in message
    for pattern in case.expect:
        assert re.search(pattern, message), f"{pattern!r} not in {message!r}"


def test_the_catalogue_holds_at_least_25_distinct_cases() -> None:
    ids = [c.id for c in CLI_CASES + API_CASES]
    assert len(ids) == len(set(ids)) >= 25
    assert all(len(c.expect) >= 2 for c in CLI_CASES + API_CASES), "each case checks the thing and the fix"


@pytest.mark.parametrize("case", CLI_CASES, ids=lambda c: c.id)
def test_cli_bad_input(
    case: Case,
    world: World,
    tmp_path: Path,
    case_env: Callable[[Case, Path], None],
    capsys: pytest.CaptureFixture[str],
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    case_env(case, work)
    argv = case.build(world, work)
    before = tree(work, world.root)
    capsys.readouterr()
    try:
        code = cli_main(argv)
    except SystemExit as exit_:  # argparse rejects a flag
        code = int(exit_.code or 0)
    out, err = capsys.readouterr()
    assert code != 0 and out == "", out + err
    lines = [line for line in err.splitlines() if line.strip()]
    # argparse prints its usage first; the message itself is the last line, and the only error line.
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and errors[0] == lines[-1], err
    check_message(errors[0], case)
    assert tree(work, world.root) == before, "the failure left files behind"


@pytest.mark.parametrize("case", API_CASES, ids=lambda c: c.id)
def test_api_bad_input(
    case: Case, world: World, tmp_path: Path, case_env: Callable[[Case, Path], None]
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    case_env(case, work)
    call = case.build(world, work)
    before = tree(work, world.root)
    with pytest.raises(case.error) as err:
        call()
    check_message(str(err.value), case)
    assert tree(work, world.root) == before, "the failure left files behind"


#: A sample of the CLI catalogue run as real processes: exit status 2, one line, no traceback.
PROCESS_CASES = [
    "ingest-corrupt-video",
    "ingest-truncated-video",
    "pretrain-resume-foreign-data",
    "evaluate-pickle-disguised",
    "pull-offline-uncached",
    "push-without-token",
    "pretrain-steps-zero",
]


def test_cli_bad_input_as_real_processes(world: World, tmp_path: Path) -> None:
    cases = {c.id: c for c in CLI_CASES}
    procs = []
    for i, name in enumerate(PROCESS_CASES):
        case = cases[name]
        work = tmp_path / f"work{i}"
        work.mkdir()
        argv = case.build(world, work)
        env: dict[str, str] = dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1", HF_HUB_OFFLINE="1")
        env.update(HF_HOME=str(tmp_path / f"hf{i}"), **{ENV_EXTRA_REGISTRIES: ""})
        env.pop("HF_TOKEN", None)
        for key, value in case.environ(work).items():
            if value is None:
                env.pop(key, None)
            else:
                env[key] = value
        cmd = [sys.executable, "-m", "ficc_zoo.cli.main", *argv]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append((case, work, tree(work), proc))
    for case, work, before, proc in procs:
        _, err = proc.communicate(timeout=120)
        assert tree(work) == before, f"{case.id} left files behind"
        assert proc.returncode == 2, f"{case.id}: {proc.returncode}\n{err}"
        assert "Traceback" not in err, f"{case.id}: {err}"
        # Nothing else on stderr (no library noise), except argparse's usage block before the error.
        *before_error, message = err.strip().splitlines()
        assert all(line.startswith(("usage:", " ")) for line in before_error), f"{case.id}: {err}"
        check_message(message, case)
