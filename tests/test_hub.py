"""Pull from a real Hub-compatible server (olah on 127.0.0.1) with the real huggingface_hub client.

olah serves plain git repositories that the tests build (``MIRRORS/models/ORG/NAME``); it cannot take
``HfApi`` uploads, so the push side is exercised through ``push_to_git`` into its mirror directory,
and ``push_to_hub`` only up to the server's refusal. Nothing leaves the machine: every call is given
the local endpoint explicitly.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import torch

import ficc_zoo
from ficc_zoo import FICCConfig, FICCModel
from ficc_zoo.checkpoint import sha256_file
from ficc_zoo.errors import CheckpointError, ConfigError, HubError
from ficc_zoo.hub import pull_from_hub, push_to_git, push_to_hub
from ficc_zoo.registry import ENV_EXTRA_REGISTRIES, resolve_source

pytest.importorskip("olah", reason="olah (a local Hub server) is in the `hubtest` extra")
if shutil.which("git") is None:
    pytest.skip("olah serves git repositories and needs the git CLI", allow_module_level=True)

GAME = "ALE/Pong-v5"
GIT_ENV = {
    **os.environ,
    "GIT_AUTHOR_NAME": "t",
    "GIT_AUTHOR_EMAIL": "t@t",
    "GIT_COMMITTER_NAME": "t",
    "GIT_COMMITTER_EMAIL": "t@t",
}


def git(cwd: Path, *args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, env=GIT_ENV, check=True, capture_output=True, text=True
    ).stdout.strip()


def tiny_checkpoint(path: Path, seed: int, **extras: object) -> Path:
    torch.manual_seed(seed)
    return FICCModel(FICCConfig.preset("tiny")).save_pretrained(path, **extras)


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    def __init__(self, root: Path, port: int):
        self.root = root
        self.mirrors = root / "mirrors"
        self.endpoint = f"http://127.0.0.1:{port}"
        self.commits: dict[str, str] = {}

    def repo(
        self, repo_id: str, checkpoints: list[tuple[Path, str | None]], drop: str | None = None
    ) -> list[str]:
        """Commit each checkpoint in turn to ``repo_id`` (tagging it), return the commit shas."""
        work = self.mirrors / "models" / repo_id
        work.mkdir(parents=True)
        git(work, "init", "-q", "-b", "main")
        shas = []
        for ckpt, tag in checkpoints:
            for f in ckpt.iterdir():
                if f.name != drop:
                    shutil.copyfile(f, work / f.name)
            git(work, "add", "-A")
            git(work, "commit", "-qm", f"add {ckpt.name}")
            if tag:
                git(work, "tag", tag)
            shas.append(git(work, "rev-parse", "HEAD"))
        return shas


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("olah")
    port = free_port()
    srv = Server(root, port)
    (srv.mirrors / "models").mkdir(parents=True)
    (root / "olah.toml").write_text(
        "[basic]\n"
        f'host = "127.0.0.1"\nport = {port}\n'
        f'mirror-netloc = "127.0.0.1:{port}"\nmirror-lfs-netloc = "127.0.0.1:{port}"\n'
        f'repos-path = "{root / "repos"}"\nmirrors-path = ["{srv.mirrors}"]\n'
        "[accessibility]\noffline = true\n"
    )
    olah = Path(sys.executable).with_name("olah-cli")
    cmd = [str(olah)] if olah.exists() else [sys.executable, "-m", "olah.server"]
    log = open(root / "olah.log", "wb")  # noqa: SIM115 -- closed after the server stops
    proc = subprocess.Popen(
        [*cmd, "-c", str(root / "olah.toml")], cwd=root, stdout=log, stderr=subprocess.STDOUT
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                httpx.get(f"{srv.endpoint}/api/models/none/none", timeout=1)
                break
            except httpx.TransportError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"olah did not start: {(root / 'olah.log').read_text()[-2000:]}")
                time.sleep(0.2)
        yield srv
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        log.close()


@pytest.fixture
def online(monkeypatch: pytest.MonkeyPatch) -> None:
    """conftest makes huggingface_hub offline at import; these tests talk to the local server only."""
    import huggingface_hub.constants as hf_constants

    monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory, server: Server) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("models")
    a = tiny_checkpoint(root / "a", seed=10, metrics={"ALE/Pong-v5": {"r": 0.5}})
    b = tiny_checkpoint(root / "b", seed=11)
    server.commits["v1"], server.commits["main"] = server.repo("org/ficc-tiny", [(a, "v1"), (b, None)])
    server.repo("org/no-weights", [(a, "v1")], drop="model.safetensors")
    return {"a": a, "b": b}


@pytest.mark.usefixtures("online")
def test_pull_by_tag_and_sha_then_offline_from_cache(
    server: Server, models: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    snap = pull_from_hub("org/ficc-tiny", "v1", endpoint=server.endpoint)
    assert snap.revision == server.commits["v1"]
    hf_cache = Path(os.environ["HF_HOME"]) / "hub"  # the standard cache (conftest isolates HF_HOME)
    assert snap.path == hf_cache / "models--org--ficc-tiny" / "snapshots" / server.commits["v1"]
    assert snap.files["model.safetensors"] == sha256_file(models["a"] / "model.safetensors")

    model = ficc_zoo.load("org/ficc-tiny@v1", endpoint=server.endpoint)
    assert same_weights(model, FICCModel.from_pretrained(models["a"]))
    assert model.source["kind"] == "hub" and model.source["revision"] == server.commits["v1"]
    latest = ficc_zoo.load("org/ficc-tiny", revision=server.commits["main"], endpoint=server.endpoint)
    assert same_weights(latest, FICCModel.from_pretrained(models["b"]))

    # Offline: the cache serves tag and sha; anything uncached is a plain one-line refusal.
    dead = "http://127.0.0.1:9"
    for rev in ("v1", server.commits["v1"], server.commits["main"]):
        assert ficc_zoo.load(f"org/ficc-tiny@{rev}", offline=True, endpoint=dead).source["kind"] == "hub"
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert ficc_zoo.load("org/ficc-tiny@v1", endpoint=dead).source["revision"] == server.commits["v1"]
    with pytest.raises(HubError, match=r"not in the Hugging Face cache .* offline mode is on") as err:
        ficc_zoo.load("org/ficc-tiny@v2", endpoint=dead)
    assert "\n" not in str(err.value)


@pytest.mark.usefixtures("online")
def test_pull_error_paths(server: Server, models: dict[str, Path]) -> None:
    with pytest.raises(HubError, match="org/unknown was not found"):
        pull_from_hub("org/unknown", endpoint=server.endpoint)
    with pytest.raises(HubError, match="revision 'v9'"):
        ficc_zoo.load("org/ficc-tiny@v9", endpoint=server.endpoint)
    with pytest.raises(CheckpointError, match=r"no model\.safetensors"):
        ficc_zoo.load("org/no-weights@v1", endpoint=server.endpoint)
    with pytest.raises(HubError, match="cannot reach"):
        ficc_zoo.load("org/ficc-tiny@v1", endpoint=f"http://127.0.0.1:{free_port()}")
    for bad in ("org/../x", "org//x", "org/x--y", "a/b/c"):
        with pytest.raises((ConfigError, CheckpointError)):
            pull_from_hub(bad, endpoint=server.endpoint)
    with pytest.raises(ConfigError, match="not a valid branch"):
        pull_from_hub("org/ficc-tiny", "../main", endpoint=server.endpoint)


@pytest.mark.usefixtures("online")
def test_tampered_cache_file_is_refused(server: Server, models: dict[str, Path]) -> None:
    snap = pull_from_hub("org/ficc-tiny", "v1", endpoint=server.endpoint)
    weights = snap.path / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[100] ^= 0x01
    Path(os.path.realpath(weights)).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match its Hub digest"):
        ficc_zoo.load("org/ficc-tiny@v1", offline=True)


@pytest.mark.usefixtures("online")
def test_git_push_then_pull_through_the_server_is_identical(
    tmp_path: Path, server: Server, models: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    remote = server.mirrors / "models" / "org" / "pushed"
    git(server.mirrors, "init", "-q", "--bare", "-b", "main", str(remote))
    run = tiny_checkpoint(tmp_path / "run", seed=12, metrics={"ALE/Pong-v5": {"r": 0.61}}, adapter={"m": [1]})
    pushed = push_to_git(run, str(remote), "org/pushed", tag="v1", games=[GAME])
    assert len(pushed.revision) == 40

    model = ficc_zoo.load("org/pushed@v1", endpoint=server.endpoint)
    assert same_weights(model, FICCModel.from_pretrained(run))
    assert model.source["revision"] == pushed.revision
    path = Path(model.source["path"])
    for name in ("config.json", "model.safetensors", "adapter.json", "metrics.json"):
        assert sha256_file(path / name) == sha256_file(run / name)
    card = (path / "README.md").read_text()
    assert "library_name: ficc-zoo" in card and "- ALE/Pong-v5" in card and "value: 0.61" in card

    with pytest.raises(HubError, match="already exists"):
        push_to_git(run, str(remote), "org/pushed", tag="v1")

    # The printed registry line pins the commit; the model then loads by name, every file checked.
    registry = tmp_path / "registry.json"
    registry.write_text('{"format": 1, "models": [' + pushed.registry_line("ficc-pushed") + "]}")
    monkeypatch.setenv(ENV_EXTRA_REGISTRIES, str(registry))
    res = resolve_source("ficc-pushed", endpoint=server.endpoint)
    assert res.kind == "registry-hub" and res.revision == pushed.revision
    assert res.files == pushed.files


@pytest.mark.usefixtures("online")
def test_push_to_hub_fails_in_one_line_without_leaking_the_token(
    tmp_path: Path, server: Server, monkeypatch: pytest.MonkeyPatch
) -> None:
    import huggingface_hub.constants as hf_constants

    run = tiny_checkpoint(tmp_path / "run", seed=13)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setattr(hf_constants, "HF_TOKEN_PATH", str(tmp_path / "no-token"))
    monkeypatch.setattr(hf_constants, "HF_STORED_TOKENS_PATH", str(tmp_path / "no-stored-tokens"))
    with pytest.raises(HubError, match="no Hugging Face token"):
        push_to_hub(run, "org/new", endpoint=server.endpoint)
    secret = "hf_" + "s3cr3t" * 6
    with pytest.raises(HubError, match=r"failed at create_repo \(HTTP 40\d\)") as err:
        push_to_hub(run, "org/new", tag="v1", token=secret, endpoint=server.endpoint)
    assert secret not in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="tag"):
        push_to_hub(run, "org/new", tag="bad tag", token=secret, endpoint=server.endpoint)
