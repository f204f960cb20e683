"""The model registry: named, pinned FICC models, and the one resolver behind :func:`load`.

A registry is a JSON file (the bundled one is ``ficc_zoo/checkpoints/registry.json``)::

    {"format": 1, "models": [{"name": "ficc-tiny-breakout", "games": ["ALE/Breakout-v5"],
      "preset": "tiny", "description": "...", "training": {...}, "metrics": {...},
      "files": {"config.json": "<sha256>", "model.safetensors": "<sha256>", ...},
      "bundled": "ficc-tiny-breakout",
      "hub": {"repo_id": "org/ficc-tiny-breakout", "revision": "<40-hex commit>", "tag": "v1"},
      "registry_dir": {"path": "/shared/ficc", "repo_id": "org/x", "revision": "<64-hex>", "tag": "v1"}}]}

Every entry pins its files by sha256 and its remote copies by an immutable commit; a file that does
not match is refused before anything reads it. Extra registries (a team's own) are listed in
``$FICC_ZOO_REGISTRY`` (paths separated by ``os.pathsep``).

:func:`resolve` turns a name into a verified checkpoint directory, trying in order: a registered
name (bundled weights, else its pinned Hub or directory-registry copy), a local checkpoint
directory, then ``ORG/REPO[@REV]`` from a directory registry (when one is given) or from the Hugging
Face cache and, unless offline, the Hub.
"""

from __future__ import annotations

import difflib
import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .checkpoint import ADAPTER_NAME, CONFIG_NAME, WEIGHTS_NAME, read_config, read_json_file, verify_files
from .errors import CheckpointError, ConfigError
from .hub import (
    CHECKPOINT_FILES,
    DirRegistry,
    Snapshot,
    is_commit_sha,
    parse_model_id,
    pull_from_hub,
    validate_repo_id,
)

if TYPE_CHECKING:
    import torch

    from .model import FICCModel

log = logging.getLogger(__name__)

REGISTRY_FORMAT = 1
#: Extra registry files, searched after the bundled one.
ENV_EXTRA_REGISTRIES = "FICC_ZOO_REGISTRY"
#: A directory registry that ``ORG/REPO`` ids resolve against instead of the Hub.
ENV_REGISTRY_DIR = "FICC_ZOO_REGISTRY_DIR"

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


def _check_name(name: str, where: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name) or ".." in name:
        raise ConfigError(
            f"{where}: model name {name!r} is invalid; use letters, digits, '.', '_' and '-' (no '/' or '..')"
        )
    return name


def _check_files(files: Any, where: str) -> dict[str, str]:
    if not isinstance(files, dict) or not files:
        raise ConfigError(f"{where}: 'files' must map file names to sha256 digests")
    out: dict[str, str] = {}
    for fname, digest in files.items():
        if fname not in CHECKPOINT_FILES:
            raise ConfigError(
                f"{where}: file {fname!r} is not a checkpoint file; allowed: {', '.join(CHECKPOINT_FILES)}"
            )
        if not isinstance(digest, str) or not _SHA256_RE.match(digest):
            raise ConfigError(f"{where}: sha256 of {fname} must be 64 lowercase hex digits")
        out[fname] = digest
    for required in (CONFIG_NAME, WEIGHTS_NAME):
        if required not in out:
            raise ConfigError(f"{where}: 'files' must list {required} with its sha256")
    return out


@dataclass(frozen=True)
class HubLocation:
    """A copy on the Hugging Face Hub, pinned to a commit (the tag is for people, the sha for machines)."""

    repo_id: str
    revision: str
    tag: str | None = None

    @classmethod
    def from_dict(cls, raw: Any, where: str) -> HubLocation:
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: 'hub' must be an object with repo_id and revision")
        repo_id = validate_repo_id(str(raw.get("repo_id", "")))
        revision = str(raw.get("revision", ""))
        if not is_commit_sha(revision):
            raise ConfigError(
                f"{where}: hub revision must be a 40-hex commit sha (tags can move), got {revision!r}"
            )
        tag = raw.get("tag")
        return cls(repo_id, revision, str(tag) if tag else None)

    def to_dict(self) -> dict[str, Any]:
        return {"repo_id": self.repo_id, "revision": self.revision, "tag": self.tag}


@dataclass(frozen=True)
class DirLocation:
    """A copy in a directory registry (a shared filesystem), pinned to its content-addressed revision."""

    path: str
    repo_id: str
    revision: str
    tag: str | None = None

    @classmethod
    def from_dict(cls, raw: Any, where: str) -> DirLocation:
        if not isinstance(raw, dict) or not raw.get("path"):
            raise ConfigError(f"{where}: 'registry_dir' must be an object with path, repo_id and revision")
        repo_id = validate_repo_id(str(raw.get("repo_id", "")))
        revision = str(raw.get("revision", ""))
        if not _SHA256_RE.match(revision):
            raise ConfigError(f"{where}: registry_dir revision must be 64 hex digits, got {revision!r}")
        tag = raw.get("tag")
        return cls(str(raw["path"]), repo_id, revision, str(tag) if tag else None)

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "repo_id": self.repo_id, "revision": self.revision, "tag": self.tag}


@dataclass(frozen=True)
class ModelEntry:
    """One registered model: what it is, how it was trained and scored, and where its pinned files live."""

    name: str
    games: tuple[str, ...]
    preset: str
    description: str
    files: dict[str, str]
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    bundled: str | None = None
    hub: HubLocation | None = None
    registry_dir: DirLocation | None = None
    #: The registry file the entry came from; ``bundled`` is relative to its folder.
    origin: Path | None = None

    @classmethod
    def from_dict(cls, raw: Any, origin: Path | None = None) -> ModelEntry:
        src = str(origin) if origin else "registry"
        if not isinstance(raw, dict):
            raise ConfigError(f"{src}: every entry of 'models' must be a JSON object")
        name = _check_name(raw.get("name", ""), src)
        where = f"{src} entry {name!r}"
        games = raw.get("games", [])
        if not isinstance(games, list) or not all(isinstance(g, str) and g for g in games):
            raise ConfigError(f"{where}: 'games' must be a list of environment ids")
        bundled = raw.get("bundled")
        if bundled is not None:
            _check_name(bundled, where)
        hub = HubLocation.from_dict(raw["hub"], where) if raw.get("hub") else None
        reg = DirLocation.from_dict(raw["registry_dir"], where) if raw.get("registry_dir") else None
        if bundled is None and hub is None and reg is None:
            raise ConfigError(f"{where}: give at least one of 'bundled', 'hub' or 'registry_dir'")
        for key in ("training", "metrics"):
            if not isinstance(raw.get(key, {}), dict):
                raise ConfigError(f"{where}: {key!r} must be a JSON object")
        return cls(
            name=name,
            games=tuple(games),
            preset=str(raw.get("preset", "")),
            description=str(raw.get("description", "")),
            files=_check_files(raw.get("files"), where),
            training=dict(raw.get("training", {})),
            metrics=dict(raw.get("metrics", {})),
            bundled=bundled,
            hub=hub,
            registry_dir=reg,
            origin=origin,
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "games": list(self.games),
            "preset": self.preset,
            "description": self.description,
            "training": self.training,
            "metrics": self.metrics,
            "files": dict(self.files),
        }
        if self.bundled:
            out["bundled"] = self.bundled
        if self.hub:
            out["hub"] = self.hub.to_dict()
        if self.registry_dir:
            out["registry_dir"] = self.registry_dir.to_dict()
        return out

    @property
    def bundled_path(self) -> Path | None:
        """Where the bundled weights would be (they may be absent from a slimmed install)."""
        if not self.bundled or self.origin is None:
            return None
        return self.origin.parent / self.bundled

    def locations(self) -> list[str]:
        """Where :func:`resolve` would look, in order, as readable lines."""
        out = []
        if self.bundled_path is not None:
            state = "present" if self.bundled_path.is_dir() else "absent"
            out.append(f"bundled: {self.bundled_path} ({state})")
        if self.hub:
            out.append(f"hub: {self.hub.repo_id}@{self.hub.revision} (tag {self.hub.tag or '-'})")
        if self.registry_dir:
            r = self.registry_dir
            out.append(f"registry dir: {r.path} {r.repo_id}@{r.revision[:12]} (tag {r.tag or '-'})")
        return out


def bundled_registry_path() -> Path:
    from importlib import resources

    return Path(str(resources.files("ficc_zoo.checkpoints"))) / "registry.json"


def read_registry(path: str | Path) -> list[ModelEntry]:
    """Parse and validate one registry file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"registry file {path} does not exist; fix ${ENV_EXTRA_REGISTRIES} or the path given"
        )
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(
            f"registry file {path} is not valid JSON ({e.__class__.__name__}); fix it"
        ) from None
    if not isinstance(raw, dict) or not isinstance(raw.get("models"), list):
        raise ConfigError(f"registry file {path} must be an object with a 'models' list")
    if raw.get("format", REGISTRY_FORMAT) > REGISTRY_FORMAT:
        raise ConfigError(f"registry file {path} has format {raw['format']}; upgrade ficc-zoo to read it")
    entries = [ModelEntry.from_dict(item, origin=path.resolve()) for item in raw["models"]]
    seen: set[str] = set()
    for entry in entries:
        if entry.name in seen:
            raise ConfigError(f"registry file {path} lists {entry.name!r} twice; keep one entry per name")
        seen.add(entry.name)
    return entries


def registry_paths() -> list[Path]:
    paths = [bundled_registry_path()]
    extra = os.environ.get(ENV_EXTRA_REGISTRIES, "")
    paths += [Path(p).expanduser() for p in extra.split(os.pathsep) if p.strip()]
    return paths


def list_models(game: str | None = None) -> list[ModelEntry]:
    """All registered models (bundled first, then ``$FICC_ZOO_REGISTRY``), optionally those for ``game``."""
    entries: dict[str, ModelEntry] = {}
    for path in registry_paths():
        for e in read_registry(path):
            if e.name in entries:
                raise ConfigError(
                    f"model {e.name!r} is registered in both {entries[e.name].origin} and {path}; rename one"
                )
            entries[e.name] = e
    out = list(entries.values())
    if game is not None:
        out = [e for e in out if game in e.games]
    return out


def get_entry(name: str) -> ModelEntry | None:
    for e in list_models():
        if e.name == name:
            return e
    return None


def register_model(
    registry: str | Path,
    checkpoint_dir: str | Path,
    name: str,
    *,
    games: list[str],
    description: str = "",
    training: dict[str, Any] | None = None,
    hub: HubLocation | None = None,
    bundle: bool = True,
) -> ModelEntry:
    """Add (or replace) ``name`` in a registry file, pinning every file of ``checkpoint_dir`` by sha256.

    With ``bundle`` the checkpoint is copied beside the registry as ``<registry folder>/<name>/`` (a
    no-op when it already lives there), which is how models ship inside the wheel.
    """
    import shutil

    from .checkpoint import load_checkpoint, sha256_file
    from .hub import CHECKPOINT_FILES, infer_preset
    from .io import atomic_dir, atomic_write_json

    registry = Path(registry)
    src = Path(checkpoint_dir)
    _check_name(name, str(registry))
    load_checkpoint(src)  # only register what loads
    if bundle and src.resolve() != (registry.parent / name).resolve():
        with atomic_dir(registry.parent / name) as tmp:
            for fname in CHECKPOINT_FILES:
                if (src / fname).is_file():
                    shutil.copyfile(src / fname, tmp / fname)
        src = registry.parent / name
    metrics = read_json_file(src, "metrics.json") or {}
    raw: dict[str, Any] = {
        "name": name,
        "games": list(games),
        "preset": infer_preset(src),
        "description": description,
        "training": training if training is not None else dict(metrics.get("training", {}) or {}),
        "metrics": metrics,
        "files": {f: sha256_file(src / f) for f in CHECKPOINT_FILES if (src / f).is_file()},
    }
    if bundle:
        raw["bundled"] = name
    if hub is not None:
        raw["hub"] = hub.to_dict()
    entry = ModelEntry.from_dict(raw, origin=registry.resolve())
    models = [e.to_dict() for e in read_registry(registry)] if registry.is_file() else []
    models = [m for m in models if m["name"] != name] + [entry.to_dict()]
    atomic_write_json(registry, {"format": REGISTRY_FORMAT, "models": models})
    return entry


@dataclass(frozen=True)
class Resolved:
    """A verified checkpoint directory and where it came from."""

    path: Path
    #: bundled | registry-hub | registry-dir | local | dir | hub
    kind: str
    name: str
    files: dict[str, str] = field(default_factory=dict)
    repo_id: str | None = None
    revision: str | None = None
    entry: ModelEntry | None = None

    @property
    def source(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "name": self.name,
            "path": str(self.path),
            "repo_id": self.repo_id,
            "revision": self.revision,
            "files": dict(self.files),
        }


def _registry_dir(registry_dir: str | Path | None) -> Path | None:
    if registry_dir is not None:
        return Path(registry_dir).expanduser()
    env = os.environ.get(ENV_REGISTRY_DIR)
    return Path(env).expanduser() if env else None


def _resolve_entry(
    entry: ModelEntry, revision: str | None, offline: bool | None, endpoint: str | None
) -> Resolved:
    pins = {entry.hub.revision, entry.hub.tag} if entry.hub else set()
    if entry.registry_dir:
        pins |= {entry.registry_dir.revision, entry.registry_dir.tag}
    if revision is not None and revision not in pins:
        hint = f"load {entry.hub.repo_id}@{revision}" if entry.hub else "register the other revision"
        pinned = sorted(p for p in pins if p) or "its bundled files"
        raise ConfigError(
            f"{entry.name} is pinned to {pinned}, not {revision!r}; {hint} to get another version"
        )
    path = entry.bundled_path
    if path is not None and path.is_dir():
        verify_files(path, entry.files)
        return Resolved(path, "bundled", entry.name, dict(entry.files), entry=entry)
    if entry.hub is not None:
        snap = pull_from_hub(
            entry.hub.repo_id, entry.hub.revision, endpoint=endpoint, offline=offline, cache_first=True
        )
        verify_files(snap.path, entry.files)
        return Resolved(
            snap.path, "registry-hub", entry.name, dict(entry.files), entry.hub.repo_id, snap.revision, entry
        )
    if entry.registry_dir is not None:
        loc = entry.registry_dir
        snap = DirRegistry(loc.path).pull(loc.repo_id, loc.revision)
        verify_files(snap.path, entry.files)
        return Resolved(
            snap.path, "registry-dir", entry.name, dict(entry.files), loc.repo_id, snap.revision, entry
        )
    raise CheckpointError(
        f"{entry.name} is registered as bundled but {path} is missing; reinstall ficc-zoo (pip install "
        "--force-reinstall ficc-zoo) or give the entry a hub copy"
    )


def resolve_source(
    name_or_path: str | os.PathLike[str],
    revision: str | None = None,
    *,
    offline: bool | None = None,
    endpoint: str | None = None,
    registry_dir: str | Path | None = None,
) -> Resolved:
    """Find and verify a checkpoint: registered name, local directory, directory registry, HF cache, Hub.

    ``ORG/REPO@REV`` is accepted in place of ``revision``. ``offline`` defaults to ``$HF_HUB_OFFLINE``;
    ``endpoint`` to ``$HF_ENDPOINT``; ``registry_dir`` to ``$FICC_ZOO_REGISTRY_DIR``.
    """
    text = os.fspath(name_or_path)
    if not text:
        raise ConfigError(
            "an empty model name was given; pass a name from `ficc list`, a directory or ORG/REPO"
        )
    local = Path(text).expanduser()
    if isinstance(name_or_path, os.PathLike) or local.is_dir():
        if revision is not None:
            raise ConfigError(
                f"{text} is a local directory, which has no revisions; drop revision={revision!r}"
            )
        read_config(local)
        return Resolved(local.resolve(), "local", text)
    ident, at, rest = text.partition("@")
    rev_in_id = rest if at else None
    if rev_in_id is not None and revision is not None and rev_in_id != revision:
        raise ConfigError(
            f"{text!r} names revision {rev_in_id!r} but revision={revision!r} was also given; pick one"
        )
    revision = revision if revision is not None else rev_in_id
    entry = get_entry(ident) if ident and "/" not in ident else None
    if entry is not None:
        return _resolve_entry(entry, revision, offline, endpoint)
    if text.startswith((".", "/", "~")) or text.count("/") > 1 or (os.sep != "/" and os.sep in text):
        raise CheckpointError(f"{text} is not an existing checkpoint directory; check the path")
    if "/" not in ident:
        known = [e.name for e in list_models()]
        close = difflib.get_close_matches(ident, known, n=3)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise CheckpointError(
            f"unknown model {text!r}: not a registered name, an existing checkpoint directory or ORG/REPO; "
            f"{hint}see `ficc list`"
        )
    repo_id, rev = parse_model_id(ident if revision is None else f"{ident}@{revision}")
    reg = _registry_dir(registry_dir)
    snap: Snapshot
    if reg is not None:
        snap = DirRegistry(reg).pull(repo_id, rev)
        kind = "dir"
    else:
        snap = pull_from_hub(repo_id, rev, endpoint=endpoint, offline=offline, cache_first=True)
        kind = "hub"
    return Resolved(snap.path, kind, text, dict(snap.files), repo_id, snap.revision)


def resolve(
    name_or_path: str | os.PathLike[str],
    revision: str | None = None,
    *,
    offline: bool | None = None,
    endpoint: str | None = None,
    registry_dir: str | Path | None = None,
) -> Path:
    """The verified checkpoint directory of a model (see :func:`resolve_source` for the search order)."""
    return resolve_source(
        name_or_path, revision, offline=offline, endpoint=endpoint, registry_dir=registry_dir
    ).path


def load(
    name_or_path_or_hub_id: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    revision: str | None = None,
    *,
    offline: bool | None = None,
    endpoint: str | None = None,
    registry_dir: str | Path | None = None,
) -> FICCModel:
    """Load a FICC model by registered name, checkpoint directory or ``ORG/REPO[@REV]``.

    Files are checked against their pinned sha256 digests before use and nothing is unpickled. The
    model's ``source`` attribute says where it came from (kind, path, repo, commit, file digests).
    """
    from .checkpoint import load_checkpoint

    res = resolve_source(
        name_or_path_or_hub_id, revision, offline=offline, endpoint=endpoint, registry_dir=registry_dir
    )
    model = load_checkpoint(res.path, device=device, expected_sha256=res.files or None)
    # Provenance travels with the model so evaluation and fine-tuning logs can say what they started from.
    model.source = res.source  # type: ignore[attr-defined,assignment]
    log.info("loaded %s from %s (%s)", res.name, res.path, res.kind)
    return model


def load_adapter(
    name_or_path: str | os.PathLike[str], revision: str | None = None, **kwargs: Any
) -> dict | None:
    """The model's ``adapter.json`` (the fitted action adapter) or None when it has none."""
    return read_json_file(resolve(name_or_path, revision, **kwargs), ADAPTER_NAME)


__all__ = [
    "ENV_EXTRA_REGISTRIES",
    "ENV_REGISTRY_DIR",
    "DirLocation",
    "HubLocation",
    "ModelEntry",
    "Resolved",
    "bundled_registry_path",
    "get_entry",
    "list_models",
    "load",
    "load_adapter",
    "read_registry",
    "register_model",
    "registry_paths",
    "resolve",
    "resolve_source",
]
