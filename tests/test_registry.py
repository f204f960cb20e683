"""The registry and ``ficc_zoo.load``: names, pinned sha256 files, local and directory-registry sources."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from ficc_zoo.cli.main import main

import ficc_zoo
from ficc_zoo import FICCConfig, FICCModel
from ficc_zoo.checkpoint import sha256_file
from ficc_zoo.errors import CheckpointError, ConfigError, HubError
from ficc_zoo.hub import DirRegistry, build_card
from ficc_zoo.registry import (
    ENV_EXTRA_REGISTRIES,
    bundled_registry_path,
    list_models,
    load_adapter,
    read_registry,
    resolve,
    resolve_source,
)

GAME = "ALE/Breakout-v5"
METRICS = {"ALE/Breakout-v5": {"recoverability": {"counting_acc": 0.52, "r": 0.77}, "perplexity": 7.5}}


def tiny_checkpoint(path: Path, seed: int = 0, **extras: object) -> Path:
    torch.manual_seed(seed)
    return FICCModel(FICCConfig.preset("tiny")).save_pretrained(path, **extras)


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def write_registry(root: Path, models: list[dict]) -> Path:
    path = root / "registry.json"
    path.write_text(json.dumps({"format": 1, "models": models}))
    return path


@pytest.fixture
def team_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A registry with one model bundled beside it, as the packaged registry is laid out."""
    root = tmp_path / "zoo"
    ckpt = tiny_checkpoint(root / "ficc-tiny-test", adapter={"mapping": [0, 3, 1, 2]}, metrics=METRICS)
    files = {f.name: sha256_file(f) for f in ckpt.iterdir()}
    entry = {
        "name": "ficc-tiny-test",
        "games": [GAME],
        "preset": "tiny",
        "description": "random weights for tests",
        "training": {"frames": 0, "steps": 0},
        "metrics": METRICS,
        "files": files,
        "bundled": "ficc-tiny-test",
    }
    reg = write_registry(root, [entry])
    monkeypatch.setenv(ENV_EXTRA_REGISTRIES, str(reg))
    return root


def test_packaged_registry_parses_and_every_bundled_model_loads() -> None:
    path = bundled_registry_path()
    assert path.is_file() and path.parent.name == "checkpoints"
    assert json.loads(path.read_text())["format"] == 1
    for entry in read_registry(path):
        model = ficc_zoo.load(entry.name, offline=True)
        assert model.source["kind"] == "bundled"
        assert set(entry.files) >= {"config.json", "model.safetensors"}


def test_load_by_name_verifies_and_reports_source(team_registry: Path) -> None:
    names = [e.name for e in ficc_zoo.list_models()]
    assert "ficc-tiny-test" in names
    assert "ficc-tiny-test" in [e.name for e in list_models(game=GAME)]
    pong = list_models(game="ALE/Pong-v5")
    assert "ficc-tiny-test" not in [e.name for e in pong] and all("ALE/Pong-v5" in e.games for e in pong)

    model = ficc_zoo.load("ficc-tiny-test", offline=True)
    reference = FICCModel.from_pretrained(team_registry / "ficc-tiny-test")
    assert same_weights(model, reference)
    assert model.source["kind"] == "bundled"
    assert model.source["files"]["model.safetensors"] == sha256_file(
        team_registry / "ficc-tiny-test/model.safetensors"
    )
    assert resolve("ficc-tiny-test") == team_registry / "ficc-tiny-test"
    assert load_adapter("ficc-tiny-test") == {"mapping": [0, 3, 1, 2]}


def test_tampered_or_missing_bundled_file_is_refused(team_registry: Path) -> None:
    weights = team_registry / "ficc-tiny-test" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256") as err:
        ficc_zoo.load("ficc-tiny-test")
    assert "\n" not in str(err.value)
    weights.unlink()
    with pytest.raises(CheckpointError, match="missing"):
        resolve("ficc-tiny-test")


def test_local_directory_and_name_errors(tmp_path: Path, team_registry: Path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "run", seed=3)
    model = ficc_zoo.load(str(ckpt))
    assert model.source["kind"] == "local" and same_weights(model, FICCModel.from_pretrained(ckpt))
    assert ficc_zoo.load(ckpt).source["kind"] == "local"
    with pytest.raises(ConfigError, match="no revisions"):
        resolve(str(ckpt), revision="v1")
    with pytest.raises(CheckpointError, match="not an existing checkpoint directory"):
        resolve(str(tmp_path / "nope"))
    with pytest.raises(CheckpointError, match="did you mean ficc-tiny-test"):
        resolve("ficc-tiny-tset")
    with pytest.raises(ConfigError, match="pinned"):
        resolve("ficc-tiny-test", revision="v9")
    for bad in ("../etc", "org/..", "org/a/b", "-org/x", "org/x@../../main"):
        with pytest.raises((ConfigError, CheckpointError)):
            resolve(bad)
    with pytest.raises(CheckpointError, match="not a FICC checkpoint"):
        resolve(str(tmp_path))  # a directory, but no config.json


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"name": "../escape"}, "invalid"),
        ({"bundled": "../../etc"}, "invalid"),
        ({"files": {"config.json": "0" * 64, "model.safetensors": "zz"}}, "64 lowercase hex"),
        (
            {"files": {"config.json": "0" * 64, "model.safetensors": "0" * 64, "evil.pkl": "0" * 64}},
            "not a checkp",
        ),
        ({"files": {"model.safetensors": "0" * 64}}, "config.json"),
        ({"hub": {"repo_id": "org/x", "revision": "main"}}, "40-hex commit"),
        ({"hub": {"repo_id": "org/../x", "revision": "0" * 40}}, "valid repo id"),
        ({"bundled": None}, "at least one"),
    ],
)
def test_malformed_registry_entries_are_rejected(tmp_path: Path, change: dict, message: str) -> None:
    entry = {
        "name": "ok",
        "games": [GAME],
        "preset": "tiny",
        "files": {"config.json": "0" * 64, "model.safetensors": "1" * 64},
        "bundled": "ok",
        **change,
    }
    with pytest.raises(ConfigError, match=message):
        read_registry(write_registry(tmp_path, [entry]))


def test_registry_file_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    entry = {"name": "a", "files": {"config.json": "0" * 64, "model.safetensors": "1" * 64}, "bundled": "a"}
    with pytest.raises(ConfigError, match="twice"):
        read_registry(write_registry(tmp_path, [entry, entry]))
    (tmp_path / "registry.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        read_registry(tmp_path / "registry.json")
    monkeypatch.setenv(ENV_EXTRA_REGISTRIES, str(tmp_path / "missing.json"))
    with pytest.raises(ConfigError, match="does not exist"):
        list_models()


def test_directory_registry_round_trip_and_integrity(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = tiny_checkpoint(tmp_path / "run", seed=1, metrics=METRICS)
    reg = DirRegistry(tmp_path / "shared")
    pushed = reg.push(run, "team/tiny", tag="v1", games=[GAME])
    assert reg.push(run, "team/tiny", tag="v1", games=[GAME]).revision == pushed.revision  # content-addressed
    assert reg.refs("team/tiny") == {"main": pushed.revision, "v1": pushed.revision}

    for rev in ("v1", None, pushed.revision, pushed.revision[:10]):
        model = ficc_zoo.load("team/tiny" + (f"@{rev}" if rev else ""), registry_dir=reg.root)
        assert same_weights(model, FICCModel.from_pretrained(run))
        assert model.source["kind"] == "dir" and model.source["revision"] == pushed.revision
    pulled = resolve("team/tiny@v1", registry_dir=reg.root)
    for name in ("config.json", "model.safetensors", "metrics.json"):
        assert sha256_file(pulled / name) == sha256_file(run / name)
    assert "library_name: ficc-zoo" in (pulled / "README.md").read_text()

    # The printed registry line is a working registry entry.
    write_registry(tmp_path, [pushed.registry_entry("team-tiny")])
    monkeypatch.setenv(ENV_EXTRA_REGISTRIES, str(tmp_path / "registry.json"))
    res = resolve_source("team-tiny")
    assert res.kind == "registry-dir" and res.revision == pushed.revision

    other = tiny_checkpoint(tmp_path / "other", seed=2)
    with pytest.raises(HubError, match="immutable"):
        reg.push(other, "team/tiny", tag="v1")
    with pytest.raises(HubError, match="not in the directory registry"):
        reg.pull("team/none")
    with pytest.raises(HubError, match="revision 'v7'"):
        reg.pull("team/tiny", "v7")
    with pytest.raises(HubError, match="not a ficc-zoo directory registry"):
        DirRegistry(tmp_path / "run").pull("team/tiny")

    blob = reg.root / "blobs" / pushed.files["model.safetensors"]
    blob.write_bytes(blob.read_bytes()[:-1] + b"\x00")
    monkeypatch.setenv("FICC_ZOO_CACHE", str(tmp_path / "fresh-cache"))
    with pytest.raises(CheckpointError, match="wrong sha256"):
        reg.pull("team/tiny", "v1")


def test_card_metadata_is_regenerated_over_the_run_prose(tmp_path: Path) -> None:
    stale = "---\nlibrary_name: stale\ntags: [old]\n---\n\n# My model\n\nTrained on my laptop.\n"
    run = tiny_checkpoint(tmp_path / "run", metrics=METRICS, card=stale)
    card = build_card(run, "org/ficc-tiny-breakout", games=[GAME])
    data = card.data.to_dict()
    assert data["library_name"] == "ficc-zoo"
    assert set(data["tags"]) >= {GAME, "reinforcement-learning", "world-model", "ficc"}
    results = data["model-index"][0]["results"]
    values = {m["type"]: m["value"] for r in results for m in r["metrics"]}
    assert values == {"perplexity": 7.5, "recoverability.counting_acc": 0.52, "recoverability.r": 0.77}
    assert results[0]["dataset"]["type"] == GAME
    assert "Trained on my laptop." in card.text and "stale" not in str(card)

    # The layout `ficc evaluate` writes: evaluation.<game> with bookkeeping beside the scores.
    evaluated = {
        "evaluation": {GAME: {"game": GAME, "seconds": 9.0, "settings": {"seed": 1}, **METRICS[GAME]}}
    }
    run2 = tiny_checkpoint(tmp_path / "run2", metrics=evaluated)
    data = build_card(run2, "org/x").data.to_dict()
    assert GAME in data["tags"]  # the game is found in metrics.json when not given
    (result,) = data["model-index"][0]["results"]
    assert {m["type"] for m in result["metrics"]} == set(values)


def test_cli_push_pull_info_list_through_a_directory_registry(
    tmp_path: Path, team_registry: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tiny_checkpoint(tmp_path / "my run", seed=4, metrics=METRICS)
    shared = tmp_path / "shared"
    assert (
        main(["push", str(run), "team/cli", "--registry-dir", str(shared), "--tag", "v1", "--game", GAME])
        == 0
    )
    out = capsys.readouterr().out
    line = json.loads(out.strip().splitlines()[-1])
    assert line["registry_dir"]["tag"] == "v1" and line["games"] == [GAME]
    assert f"commit   {line['registry_dir']['revision']}" in out

    assert main(["pull", "team/cli@v1", "--registry-dir", str(shared)]) == 0
    out = capsys.readouterr().out
    assert line["files"]["model.safetensors"] in out

    assert main(["push", str(run), str(shared), "--tag", "v1"]) == 0  # a path target: repo local/<run name>
    assert "local/my-run@v1" in capsys.readouterr().out

    assert main(["list"]) == 0
    assert "ficc-tiny-test" in capsys.readouterr().out
    assert main(["info", "ficc-tiny-test"]) == 0
    out = capsys.readouterr().out
    assert "bundled:" in out and "model.safetensors" in out and "counting_acc" in out

    assert main(["pull", "team/cli@v2", "--registry-dir", str(shared)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: revision 'v2'") and err.count("\n") == 1
    assert main(["info", "no-such-model"]) == 2
    assert "unknown model" in capsys.readouterr().err


def test_register_bundles_a_checkpoint_and_replaces_its_entry(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    registry = tmp_path / "zoo" / "registry.json"
    monkeypatch.setenv(ENV_EXTRA_REGISTRIES, str(registry))
    first = tiny_checkpoint(tmp_path / "first", seed=5, metrics=METRICS)
    cmd = ["register", str(first), "--name", "ficc-new", "--game", GAME, "--registry", str(registry)]
    assert main(cmd) == 0
    assert "bundled:" in capsys.readouterr().out
    assert same_weights(ficc_zoo.load("ficc-new"), FICCModel.from_pretrained(first))

    second = tiny_checkpoint(tmp_path / "second", seed=6)
    hub = f"org/ficc-new@{'a' * 40}"
    assert main([*cmd[:1], str(second), *cmd[2:], "--hub", hub, "--tag", "v2"]) == 0
    (entry,) = read_registry(registry)
    assert entry.hub is not None and entry.hub.tag == "v2" and entry.metrics == {}
    assert same_weights(ficc_zoo.load("ficc-new"), FICCModel.from_pretrained(second))
    assert main([*cmd, "--hub", "org/ficc-new@v2"]) == 2
    assert "40-hex" in capsys.readouterr().err
