"""Security: nothing in the installed package can run code from a loaded file, and Hub tokens stay secret.

1. A scanner walks the AST of every module of the installed package (``ficc_zoo`` and ``ficc_zoo.cli``)
   for pickle-family imports, ``torch.load`` without ``weights_only=True``, ``eval`` / ``exec``,
   ``np.load(allow_pickle=True)``, ``yaml.load``, ``torch.jit.load``, ``shell=True`` and the loading of
   Stable-Baselines3 zips (which hold cloudpickled objects). Justified exceptions are listed in
   :data:`ALLOWED` with their reason; an entry that no longer matches anything fails too.
2. ``ficc push`` with ``HF_TOKEN`` set to a sentinel, against a local fake Hub that refuses it (even
   one that echoes the token back in its error): the sentinel never appears on stdout / stderr, in the
   model card, or in any file written; it is sent only to the configured endpoint.
3. Downloads go only to the endpoint the user configured (``--endpoint``, else ``$HF_ENDPOINT``).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import ficc_zoo.cli
import pytest
import torch

import ficc_zoo
from ficc_zoo.config import FICCConfig
from ficc_zoo.hub import stage_checkpoint
from ficc_zoo.model import FICCModel

PICKLE_MODULES = {"pickle", "_pickle", "cPickle", "cloudpickle", "dill", "joblib", "shelve", "marshal"}

#: (path relative to the package, rule) -> why it is acceptable.
ALLOWED: dict[tuple[str, str], str] = {
    ("data/collect.py", "sb3-load"): (
        "`ficc collect --policy sb3:MODEL.zip` plays the user's own Stable-Baselines3 agent; SB3 has no "
        "pickle-free format (stable-baselines3#2281), so only the zip the user names on the command line is "
        "opened, never a downloaded one"
    ),
}


def package_files() -> Iterator[tuple[str, Path]]:
    """Every module of the installed package, with its path as the package sees it."""
    roots = {"": Path(ficc_zoo.__file__).parent, "cli/": Path(ficc_zoo.cli.__file__).parent}
    for prefix, root in roots.items():
        for path in sorted(root.rglob("*.py")):
            rel = prefix + path.relative_to(root).as_posix()
            if prefix == "" and rel.startswith("cli/"):
                continue  # an installed copy holds cli/ inside the package; it is scanned once
            yield rel, path


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _kw_is(call: ast.Call, name: str, value: object) -> bool:
    return any(
        k.arg == name and isinstance(k.value, ast.Constant) and k.value.value == value for k in call.keywords
    )


def scan(source: str) -> list[tuple[str, int]]:
    """(rule, line) of every risky construct in a module's source."""
    tree = ast.parse(source)
    found: list[tuple[str, int]] = []
    imports_sb3 = False
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PICKLE_MODULES:
                    found.append(("pickle-import", node.lineno))
                imports_sb3 |= alias.name.split(".")[0] == "stable_baselines3"
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module.split(".")[0] in PICKLE_MODULES:
                found.append(("pickle-import", node.lineno))
            imports_sb3 |= node.module.split(".")[0] == "stable_baselines3"
            if node.module == "torch" and any(a.name == "load" for a in node.names):
                found.append(("torch-load-import", node.lineno))
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        if name in ("eval", "exec", "builtins.eval", "builtins.exec"):
            found.append(("eval-exec", node.lineno))
        elif name in ("__import__", "importlib.import_module") and any(
            isinstance(a, ast.Constant) and str(a.value).split(".")[0] in PICKLE_MODULES for a in node.args
        ):
            found.append(("pickle-import", node.lineno))
        elif name == "torch.load" and not _kw_is(node, "weights_only", True):
            found.append(("torch-load", node.lineno))
        elif name == "torch.jit.load":
            found.append(("torch-jit-load", node.lineno))
        elif name in ("np.load", "numpy.load") and _kw_is(node, "allow_pickle", True):
            found.append(("allow-pickle", node.lineno))
        elif name in ("yaml.load", "yaml.unsafe_load", "yaml.full_load"):
            found.append(("yaml-load", node.lineno))
        elif _kw_is(node, "shell", True):
            found.append(("shell", node.lineno))
        elif imports_sb3 and isinstance(node.func, ast.Attribute) and node.func.attr == "load":
            found.append(("sb3-load", node.lineno))
    return found


def test_the_scanner_finds_each_pattern() -> None:
    risky = {
        "import pickle": "pickle-import",
        "from cloudpickle import loads": "pickle-import",
        "importlib.import_module('dill')": "pickle-import",
        "torch.load(f)": "torch-load",
        "torch.load(f, weights_only=False)": "torch-load",
        "from torch import load": "torch-load-import",
        "torch.jit.load(f)": "torch-jit-load",
        "eval(text)": "eval-exec",
        "exec(code)": "eval-exec",
        "np.load(f, allow_pickle=True)": "allow-pickle",
        "yaml.load(text)": "yaml-load",
        "subprocess.run(cmd, shell=True)": "shell",
        "import stable_baselines3 as sb3\nsb3.PPO.load(path)": "sb3-load",
    }
    for source, rule in risky.items():
        assert rule in [r for r, _ in scan(source)], source
    safe = "torch.load(f, weights_only=True)\nnp.load(f, allow_pickle=False)\nmodel.eval()\nyaml.safe_load(t)"
    assert scan(safe) == []


def test_the_package_never_unpickles_or_evaluates_loaded_content() -> None:
    files = list(package_files())
    assert {"checkpoint.py", "hub.py", "data/sources.py", "cli/main.py"} <= {rel for rel, _ in files}
    found = {(rel, rule): line for rel, path in files for rule, line in scan(path.read_text())}
    unexpected = {k: v for k, v in found.items() if k not in ALLOWED}
    assert not unexpected, (
        f"risky constructs (file, rule): line -> {unexpected}; fix them or justify in ALLOWED"
    )
    stale = set(ALLOWED) - set(found)
    assert not stale, f"ALLOWED lists {stale}, which no longer occur; remove them"


# -- Hub tokens ------------------------------------------------------------------------------------

SENTINEL = "hf_SeNtInEl" + "0123456789" * 3


class FakeHub(ThreadingHTTPServer):
    """A local stand-in for the Hub API that refuses every request and records what it was sent."""

    def __init__(self, status: int, echo_token: bool = False) -> None:
        self.status = status
        self.echo_token = echo_token
        self.requests: list[tuple[str, str, dict[str, str]]] = []
        super().__init__(("127.0.0.1", 0), _Handler)
        self.thread = threading.Thread(target=self.serve_forever, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def stop(self) -> None:
        self.shutdown()
        self.server_close()


class _Handler(BaseHTTPRequestHandler):
    server: FakeHub

    def _refuse(self) -> None:
        length = int(self.headers.get("Content-Length") or 0)
        if length:
            self.rfile.read(length)
        self.server.requests.append(
            (self.command, self.path, {k.lower(): v for k, v in self.headers.items()})
        )
        # Side data huggingface_hub fetches for its user agent; answered as the Hub does.
        if self.path.startswith("/api/agent-harnesses"):
            self._send(200, {"standardEnvVars": [], "harnesses": {}})
            return
        auth = self.headers.get("Authorization", "")
        message = f"token {auth} is not accepted" if self.server.echo_token else "Invalid credentials"
        self._send(self.server.status, {"error": message})

    def _send(self, status: int, payload: dict[str, Any]) -> None:
        body = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        if status == 404:
            self.send_header("X-Error-Code", "RepoNotFound")
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_POST = do_PUT = do_HEAD = _refuse

    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    return FICCModel(FICCConfig.preset("tiny")).save_pretrained(tmp_path / "ckpt", metrics={"step": 1})


def ficc(args: list[str], home: Path, **env: str) -> subprocess.Popen[str]:
    # Telemetry on, as users have it: huggingface_hub then also fetches an agent registry, which must go
    # to the configured endpoint too. Debug verbosity makes it log everything it can.
    full = dict(os.environ, OMP_NUM_THREADS="1", HF_HOME=str(home), HF_HUB_OFFLINE="0")
    full.update(HF_HUB_VERBOSITY="debug", HF_HUB_DISABLE_TELEMETRY="0")
    full.pop("HF_TOKEN", None)
    full.pop("HF_ENDPOINT", None)
    full.update(env)
    return subprocess.Popen(
        [sys.executable, "-m", "ficc_zoo.cli.main", *args],
        env=full,
        cwd=home.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def files_containing(root: Path, needle: str) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and needle.encode() in p.read_bytes()]


def test_push_never_prints_logs_or_writes_the_token(checkpoint: Path, tmp_path: Path) -> None:
    refusing, echoing = FakeHub(401), FakeHub(400, echo_token=True)
    try:
        procs = [
            ficc(
                ["push", str(checkpoint), "org/model", "--endpoint", hub.url],
                tmp_path / f"home{i}",
                HF_TOKEN=SENTINEL,
            )
            for i, hub in enumerate((refusing, echoing))
        ]
        results = [p.communicate(timeout=120) for p in procs]
    finally:
        refusing.stop()
        echoing.stop()
    for proc, (out, err) in zip(procs, results):
        assert proc.returncode == 2 and "Traceback" not in err, err
        assert err.strip().splitlines()[-1].startswith("error: push to http://127.0.0.1:"), err
        assert SENTINEL not in out + err and SENTINEL[:12] not in out + err
    assert "(HTTP 401)" in results[0][1] and "hf auth login" in results[0][1]
    assert "(HTTP 400)" in results[1][1]
    # The token reached the configured endpoint, and only as the Authorization header.
    for hub in (refusing, echoing):
        api = [h for _, path, h in hub.requests if path.startswith("/api/repos")]
        assert api and all(h.get("authorization") == f"Bearer {SENTINEL}" for h in api)
        assert all(SENTINEL not in path for _, path, _ in hub.requests)
    # Nothing written anywhere (HF home, caches, the checkpoint, the working dir) holds it.
    assert files_containing(tmp_path, SENTINEL) == []


def test_the_model_card_never_carries_the_token(
    checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_TOKEN", SENTINEL)
    staged = tmp_path / "staged"
    staged.mkdir()
    files = stage_checkpoint(checkpoint, staged, "org/model", ["ALE/Pong-v5"])
    assert "README.md" in files and (staged / "README.md").read_text().startswith("---\n")
    assert files_containing(staged, SENTINEL) == []


def test_downloads_go_only_to_the_configured_endpoint(tmp_path: Path) -> None:
    chosen, other = FakeHub(404), FakeHub(404)
    try:
        flag = ficc(["pull", "org/model", "--endpoint", chosen.url], tmp_path / "a", HF_ENDPOINT=other.url)
        env_only = ficc(["pull", "org/other"], tmp_path / "b", HF_ENDPOINT=chosen.url)
        (_, flag_err), (_, env_err) = flag.communicate(timeout=120), env_only.communicate(timeout=120)
    finally:
        chosen.stop()
        other.stop()
    assert flag.returncode == env_only.returncode == 2, flag_err + env_err
    assert f"was not found on {chosen.url}" in flag_err and f"was not found on {chosen.url}" in env_err
    assert other.requests == [], "a download went to an endpoint the user did not choose"
    paths = [path for _, path, _ in chosen.requests]
    assert any("org/model" in p for p in paths) and any("org/other" in p for p in paths)
