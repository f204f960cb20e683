"""Sharing checkpoints: the Hugging Face Hub, a plain directory registry, and any git remote.

Pull is pinned and verified: a Hub snapshot is downloaded into the standard Hugging Face cache at a
revision and resolved to its commit sha, and every cached file is checked against the digest the Hub
named it by (sha256 for LFS/Xet files, the git blob id otherwise) before use. Only the checkpoint
files below are ever fetched, so a repository holding pickles cannot push them onto us.

Push writes a model card whose metadata is rebuilt from the checkpoint each time (so it never goes
stale), checks that the checkpoint loads, then uploads and tags it; the token comes from the usual
huggingface_hub places and is never printed. A directory registry (``DirRegistry``) offers the same
push / pull on a shared filesystem: blobs are content-addressed by sha256, a revision is the sha256
of its file list, and tags are immutable.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .checkpoint import (
    ADAPTER_NAME,
    CARD_NAME,
    CONFIG_NAME,
    METRICS_NAME,
    WEIGHTS_NAME,
    read_json_file,
    sha256_file,
)
from .errors import CheckpointError, ConfigError, HubError
from .io import atomic_dir, atomic_write_bytes, atomic_write_json, atomic_write_text

#: The only files a FICC checkpoint consists of; nothing else is uploaded or downloaded.
CHECKPOINT_FILES: tuple[str, ...] = (CONFIG_NAME, WEIGHTS_NAME, ADAPTER_NAME, METRICS_NAME, CARD_NAME)
REQUIRED_FILES: tuple[str, ...] = (CONFIG_NAME, WEIGHTS_NAME)

PAPER_TITLE = "Become a Proficient Player with Limited Data through Watching Pure Videos"
#: The paper text names only the authors' code; no arXiv id is given there, so none is invented here.
PAPER_CODE_URL = "https://github.com/YeWR/FICC"
LIBRARY_NAME = "ficc-zoo"
BASE_TAGS: tuple[str, ...] = ("reinforcement-learning", "world-model", "ficc")

_PART = r"[A-Za-z0-9](?:[A-Za-z0-9._-]{0,94}[A-Za-z0-9_])?"
_REPO_RE = re.compile(rf"^{_PART}/{_PART}$")
_REV_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._/-]{0,127}$")
_TAG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_SHA1_RE = re.compile(r"^[0-9a-f]{40}$")
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


# -- names ---------------------------------------------------------------------------------------
def is_commit_sha(text: str) -> bool:
    return bool(_SHA1_RE.match(text))


def validate_repo_id(repo_id: str) -> str:
    """``ORG/NAME`` as the Hub allows it; rejects traversal (``..``), empty parts and odd characters."""
    if not _REPO_RE.match(repo_id) or ".." in repo_id or "--" in repo_id or repo_id.endswith(".git"):
        raise ConfigError(
            f"{repo_id!r} is not a valid repo id; use ORG/NAME with letters, digits, '.', '_' or '-' "
            "(no '..', '--' or extra '/')"
        )
    return repo_id


def validate_revision(revision: str) -> str:
    if (
        not _REV_RE.match(revision)
        or ".." in revision
        or revision.endswith(("/", ".lock"))
        or "//" in revision
    ):
        raise ConfigError(
            f"revision {revision!r} is not a valid branch, tag or commit sha; e.g. v1 or a 40-hex sha"
        )
    return revision


def validate_tag(tag: str) -> str:
    if not _TAG_RE.match(tag) or ".." in tag or _SHA1_RE.match(tag) or _SHA256_RE.match(tag):
        raise ConfigError(f"tag {tag!r} is invalid; use letters, digits, '.', '_' or '-', e.g. v1")
    return tag


def parse_model_id(text: str) -> tuple[str, str | None]:
    """Split ``ORG/REPO[@REV]`` into a validated repo id and revision."""
    repo_id, _, revision = text.partition("@")
    validate_repo_id(repo_id)
    if "@" in text:
        validate_revision(revision)
        return repo_id, revision
    return repo_id, None


# -- environment ---------------------------------------------------------------------------------
def hf_cache_dir() -> Path:
    """The standard Hugging Face hub cache, read from the environment now (not at import time)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def ficc_cache_dir() -> Path:
    """Where directory-registry pulls are unpacked: ``$FICC_ZOO_CACHE`` or beside the HF cache."""
    if os.environ.get("FICC_ZOO_CACHE"):
        return Path(os.environ["FICC_ZOO_CACHE"]).expanduser()
    return hf_cache_dir().parent / "ficc-zoo"


def is_offline(offline: bool | None = None) -> bool:
    if offline is not None:
        return offline
    from huggingface_hub import constants

    env = os.environ.get("HF_HUB_OFFLINE")
    return constants.is_offline_mode() or (
        env is not None and env.strip().lower() in ("1", "on", "yes", "true")
    )


def hub_endpoint(endpoint: str | None = None) -> str:
    if endpoint:
        return endpoint.rstrip("/")
    from huggingface_hub import constants

    return (os.environ.get("HF_ENDPOINT") or constants.ENDPOINT).rstrip("/")


@contextlib.contextmanager
def _only_endpoint(url: str) -> Iterator[None]:
    """Keep huggingface_hub from contacting any host but ``url`` meanwhile.

    With telemetry on, huggingface_hub builds its user agent from an agent registry it fetches from its
    import-time ``constants.ENDPOINT`` (huggingface.co unless $HF_ENDPOINT says otherwise), whatever
    ``endpoint=`` a call was given. When the user chose another endpoint, that side request is dropped
    by turning telemetry off for the call (it only shortens the user agent).
    """
    from huggingface_hub import constants

    if url == constants.ENDPOINT.rstrip("/"):
        yield
        return
    saved = constants.HF_HUB_DISABLE_TELEMETRY
    constants.HF_HUB_DISABLE_TELEMETRY = True
    try:
        yield
    finally:
        constants.HF_HUB_DISABLE_TELEMETRY = saved


# -- snapshots -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Snapshot:
    """A verified local copy of one revision of a repository."""

    path: Path
    repo_id: str
    #: The immutable revision: a git commit sha (Hub) or a content sha256 (directory registry).
    revision: str
    files: dict[str, str] = field(default_factory=dict)


def _git_blob_id(path: Path) -> str:
    h = hashlib.sha1(usedforsecurity=False)
    h.update(f"blob {path.stat().st_size}\0".encode())
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_snapshot(directory: Path, name: str) -> dict[str, str]:
    """Check each file of a cached Hub snapshot against its content id; return their sha256 digests.

    The cache names blobs by the Hub's etag: the sha256 of LFS/Xet files and the git blob id of the
    others, so a file altered after download no longer matches its own name.
    """
    files: dict[str, str] = {}
    for fname in CHECKPOINT_FILES:
        path = directory / fname
        if not path.exists():
            continue
        digest = sha256_file(path)
        blob = Path(os.path.realpath(path)).name if path.is_symlink() else None
        if blob is not None and (
            (_SHA256_RE.match(blob) and blob != digest)
            or (_SHA1_RE.match(blob) and blob != _git_blob_id(path))
        ):
            raise CheckpointError(
                f"{path} does not match its Hub digest {blob[:12]}...: the cached file was modified or "
                f"corrupted; "
                f"delete {directory.parent.parent} and run `ficc pull {name}` again"
            )
        files[fname] = digest
    for required in REQUIRED_FILES:
        if required not in files:
            raise CheckpointError(
                f"{name} has no {required}; it is not a complete FICC checkpoint (push it with `ficc push`)"
            )
    return files


def cached_snapshot(repo_id: str, revision: str | None) -> Path | None:
    """The cached snapshot for a commit sha, tag or branch, without touching the network."""
    repo_dir = hf_cache_dir() / f"models--{repo_id.replace('/', '--')}"
    rev = revision or "main"
    if not is_commit_sha(rev):
        ref = repo_dir / "refs" / rev
        if not ref.is_file():
            return None
        rev = ref.read_text().strip()
    snap = repo_dir / "snapshots" / rev
    return snap if (snap / CONFIG_NAME).exists() and (snap / WEIGHTS_NAME).exists() else None


def pull_from_hub(
    repo_id: str,
    revision: str | None = None,
    *,
    endpoint: str | None = None,
    offline: bool | None = None,
    token: str | bool | None = None,
    cache_first: bool = False,
) -> Snapshot:
    """Download (or find in the HF cache) ``repo_id`` at ``revision`` and verify it.

    ``cache_first`` serves a cached copy without asking the Hub (what :func:`ficc_zoo.load` does);
    ``ficc pull`` asks the Hub so that a branch or tag is brought up to date.
    """
    from huggingface_hub import errors as hf_errors
    from huggingface_hub import snapshot_download

    validate_repo_id(repo_id)
    if revision is not None:
        validate_revision(revision)
    name = f"{repo_id}@{revision}" if revision else repo_id
    offline = is_offline(offline)
    cached = cached_snapshot(repo_id, revision) if (cache_first or offline) else None
    if cached is not None:
        return Snapshot(cached, repo_id, cached.name, verify_snapshot(cached, name))
    if offline:
        raise HubError(
            f"{name} is not in the Hugging Face cache ({hf_cache_dir()}) and offline mode is on; run "
            f"`ficc pull {name}` with network access (unset HF_HUB_OFFLINE) first"
        )
    url = hub_endpoint(endpoint)
    try:
        with _only_endpoint(url):
            path = Path(
                snapshot_download(
                    repo_id,
                    revision=revision,
                    cache_dir=hf_cache_dir(),
                    endpoint=url,
                    token=token,
                    allow_patterns=list(CHECKPOINT_FILES),
                )
            )
    except hf_errors.RevisionNotFoundError:
        raise HubError(
            f"revision {revision!r} of {repo_id} does not exist on {url}; check the tag or commit"
        ) from None
    except hf_errors.RepositoryNotFoundError:
        what = f"{repo_id} (or its revision {revision!r})" if revision else repo_id
        raise HubError(
            f"{what} was not found on {url}; check the name, or log in (`hf auth login`) if it is private"
        ) from None
    except hf_errors.OfflineModeIsEnabled:
        raise HubError(f"{name} must be downloaded but offline mode is on; unset HF_HUB_OFFLINE") from None
    except hf_errors.LocalEntryNotFoundError:
        raise HubError(
            f"cannot reach {url} to download {name} and it is not cached; check the network or HF_ENDPOINT"
        ) from None
    except hf_errors.HfHubHTTPError as e:
        raise HubError(f"downloading {name} from {url} failed: {_first_line(e)}") from None
    return Snapshot(path, repo_id, path.name, verify_snapshot(path, name))


def _is_transport_error(err: BaseException) -> bool:
    """A connection failure of the HTTP client huggingface_hub uses (httpx, or httpx2 in 2.x)."""
    return any(
        cls.__name__ == "TransportError" and cls.__module__.split(".")[0] in ("httpx", "httpx2")
        for cls in type(err).__mro__
    )


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else err.__class__.__name__


# -- cards ---------------------------------------------------------------------------------------
def infer_preset(directory: Path) -> str:
    """The preset a checkpoint's config equals, or ``custom``."""
    from .checkpoint import read_config
    from .config import PRESETS, FICCConfig

    config = read_config(directory)
    for name in PRESETS:
        if FICCConfig.preset(name) == config:
            return name
    return "custom"


def _numeric_leaves(obj: Any, prefix: str = "") -> list[tuple[str, float]]:
    out: list[tuple[str, float]] = []
    if isinstance(obj, dict):
        for key in sorted(obj):
            out += _numeric_leaves(obj[key], f"{prefix}{key}.")
    elif isinstance(obj, bool):
        pass
    elif isinstance(obj, (int, float)) and obj == obj:  # NaN has no place in a model index
        out.append((prefix[:-1], float(obj)))
    return out


def _looks_like_env_id(key: str) -> bool:
    return bool(re.match(r"^[A-Za-z0-9/_.-]+-v\d+$", key))


#: Bookkeeping in ``ficc evaluate`` results that is not a score (sizes, settings, timings).
_NOT_SCORES = frozenset(
    {"settings", "seconds", "transitions", "train_transitions", "test_transitions", "num_actions"}
    | {"mapping", "data", "num_codes", "training"}
)


def _per_game(metrics: dict[str, Any]) -> dict[str, Any]:
    """Results per game: ``evaluation.<game>`` (``ficc evaluate``), ``games.<env id>``, or env-id keys."""
    evaluation = metrics.get("evaluation")
    if isinstance(evaluation, dict) and evaluation:
        return {k: v for k, v in evaluation.items() if isinstance(v, dict)}
    nested = metrics.get("games")
    source: dict[str, Any] = nested if isinstance(nested, dict) else metrics
    # Training losses at the top level (what `ficc pretrain` writes) are not evaluation results.
    return {k: v for k, v in source.items() if _looks_like_env_id(k) and isinstance(v, dict)}


def eval_results(metrics: dict[str, Any], limit: int = 40) -> list[Any]:
    """``model-index`` entries from ``metrics.json``, one dataset per game, scalar scores only."""
    from huggingface_hub import EvalResult

    results = []
    for env_id, values in _per_game(metrics).items():
        scores = {k: v for k, v in values.items() if k not in _NOT_SCORES}
        for metric, value in _numeric_leaves(scores)[:limit]:
            results.append(
                EvalResult(
                    task_type="reinforcement-learning",
                    task_name="World model evaluation (ficc evaluate)",
                    dataset_type=env_id,
                    dataset_name=env_id,
                    metric_type=metric,
                    metric_name=metric,
                    metric_value=round(value, 6),
                )
            )
    return results


def _games_of(directory: Path, games: list[str] | None) -> list[str]:
    if games:
        return list(games)
    found: list[str] = []
    for fname in (METRICS_NAME, ADAPTER_NAME):
        data = read_json_file(directory, fname) or {}
        for key in ("env_id", "game"):
            if isinstance(data.get(key), str):
                found.append(data[key])
        if isinstance(data.get("games"), list):
            found += [g for g in data["games"] if isinstance(g, str)]
        for key in ("games", "evaluation"):
            if isinstance(data.get(key), dict):
                found += [g for g in data[key] if _looks_like_env_id(g)]
    return list(dict.fromkeys(found))


def _strip_front_matter(text: str) -> str:
    if text.startswith("---"):
        end = text.find("\n---", 3)
        if end != -1:
            return text[end + 4 :].lstrip("\n")
    return text


def build_card(directory: str | Path, repo_id: str, games: list[str] | None = None) -> Any:
    """The model card: fresh metadata from the checkpoint (config, metrics) over the run's own prose."""
    from huggingface_hub import ModelCard, ModelCardData

    directory = Path(directory)
    games = _games_of(directory, games)
    preset = infer_preset(directory)
    metrics = read_json_file(directory, METRICS_NAME) or {}
    tags = list(dict.fromkeys([*games, *BASE_TAGS, f"preset-{preset}"]))
    data = ModelCardData(
        library_name=LIBRARY_NAME,
        pipeline_tag="reinforcement-learning",
        tags=tags,
        license="mit",
        model_name=repo_id.split("/")[-1],
        eval_results=eval_results(metrics) or None,
    )
    card_path = directory / CARD_NAME
    if card_path.is_file():
        body = _strip_front_matter(card_path.read_text())
    else:
        body = _default_body(repo_id, games, preset, metrics, directory)
    return ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}")


def _default_body(
    repo_id: str, games: list[str], preset: str, metrics: dict[str, Any], directory: Path
) -> str:
    has_adapter = (directory / ADAPTER_NAME).is_file()
    lines = [
        f"# {repo_id.split('/')[-1]}",
        "",
        f"A FICC world model (representation and dynamics of EfficientZero with a latent action generator) "
        f"pretrained from action-free videos of {', '.join(games) or 'unspecified games'}; "
        f"preset `{preset}`.",
        "",
        f"Method (FICC): *{PAPER_TITLE}*; authors' code: {PAPER_CODE_URL}.",
        "",
        "## Load it",
        "",
        "```python",
        "import ficc_zoo",
        f'model = ficc_zoo.load("{repo_id}@<commit sha>")  # pin the revision',
        "```",
        "",
        f"or `ficc pull {repo_id}@<tag or sha>`. Weights are safetensors; nothing is unpickled.",
        "",
        "## Files",
        "",
        "- `config.json`: model and observation config (resolution, colour, stack, frame skip)",
        "- `model.safetensors`: weights",
    ]
    if has_adapter:
        lines.append("- `adapter.json`: the fitted action adapter (real action -> latent action)")
    if metrics:
        lines.append("- `metrics.json`: evaluation results (`ficc evaluate`), also in the metadata above")
    return "\n".join(lines) + "\n"


def stage_checkpoint(
    run_dir: str | Path, dest: Path, repo_id: str, games: list[str] | None = None
) -> dict[str, str]:
    """Copy a checkpoint's files and its regenerated card into ``dest``; return their sha256 digests."""
    from .checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    # Refuse to publish something that does not load (config and weights must belong together).
    load_checkpoint(run_dir)
    card = build_card(run_dir, repo_id, games)
    dest.mkdir(parents=True, exist_ok=True)
    for fname in CHECKPOINT_FILES:
        if fname != CARD_NAME and (run_dir / fname).is_file():
            shutil.copyfile(run_dir / fname, dest / fname)
    (dest / CARD_NAME).write_text(str(card))
    return {f: sha256_file(dest / f) for f in CHECKPOINT_FILES if (dest / f).is_file()}


# -- push ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PushResult:
    """What a push published: enough to pin it in a registry."""

    target: str  # hub | dir | git
    location: str
    repo_id: str
    revision: str
    tag: str | None
    files: dict[str, str]
    games: list[str]
    preset: str
    metrics: dict[str, Any]

    def registry_entry(self, name: str | None = None, description: str = "") -> dict[str, Any]:
        """The exact entry to add to a ``registry.json`` ``models`` list."""
        entry: dict[str, Any] = {
            "name": name or self.repo_id.split("/")[-1],
            "games": self.games,
            "preset": self.preset,
            "description": description,
            "training": self.metrics.get("training", {})
            if isinstance(self.metrics.get("training"), dict)
            else {},
            "metrics": self.metrics,
            "files": self.files,
        }
        pin = {"repo_id": self.repo_id, "revision": self.revision, "tag": self.tag}
        if self.target == "dir":
            entry["registry_dir"] = {"path": self.location, **pin}
        else:
            # A git remote that serves the Hub API (the Hub itself, a mirror) is pinned the same way.
            entry["hub"] = pin
        return entry

    def registry_line(self, name: str | None = None) -> str:
        return json.dumps(self.registry_entry(name), sort_keys=True)


def _result(
    target: str,
    location: str,
    repo_id: str,
    revision: str,
    tag: str | None,
    files: dict[str, str],
    run_dir: Path,
    games: list[str] | None,
) -> PushResult:
    metrics = read_json_file(run_dir, METRICS_NAME) or {}
    return PushResult(
        target,
        location,
        repo_id,
        revision,
        tag,
        files,
        _games_of(run_dir, games),
        infer_preset(run_dir),
        metrics,
    )


def push_to_hub(
    run_dir: str | Path,
    repo_id: str,
    *,
    tag: str | None = None,
    private: bool = False,
    token: str | None = None,
    endpoint: str | None = None,
    games: list[str] | None = None,
    commit_message: str | None = None,
) -> PushResult:
    """Publish a checkpoint to the Hub: card, ``create_repo(exist_ok=True)``, ``upload_folder``, tag."""
    from huggingface_hub import HfApi, get_token
    from huggingface_hub import errors as hf_errors

    run_dir = Path(run_dir)
    validate_repo_id(repo_id)
    if tag is not None:
        validate_tag(tag)
    if is_offline():
        raise HubError("cannot push while offline mode is on; unset HF_HUB_OFFLINE or push to --registry-dir")
    token = token or get_token()
    if not token:
        raise HubError(
            "no Hugging Face token found; run `hf auth login` or set HF_TOKEN (or push to --registry-dir)"
        )
    url = hub_endpoint(endpoint)
    api = HfApi(endpoint=url, token=token)
    step = "create_repo"
    try:
        with _only_endpoint(url), tempfile.TemporaryDirectory(prefix="ficc-push-") as tmp:
            files = stage_checkpoint(run_dir, Path(tmp), repo_id, games)
            api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
            step = "upload_folder"
            commit = api.upload_folder(
                repo_id=repo_id,
                folder_path=tmp,
                commit_message=commit_message or f"Upload FICC checkpoint {run_dir.name}",
                allow_patterns=list(CHECKPOINT_FILES),
            )
            revision = str(commit.oid)
            if tag is not None:
                step = "create_tag"
                api.create_tag(repo_id, tag=tag, revision=revision, tag_message=f"ficc-zoo {tag}")
    except hf_errors.HfHubHTTPError as e:
        status = getattr(getattr(e, "response", None), "status_code", None)
        hint = {
            401: "the token is invalid or expired; run `hf auth login` again",
            403: f"the token may not write to {repo_id}; use a write token or an org you belong to",
            409: f"tag {tag!r} already exists; tags are immutable, choose a new one",
        }.get(status or 0, _first_line(e))
        # A server may echo what it was sent; the token must not reach the terminal or a CI log.
        hint = hint.replace(token, "<token>")
        raise HubError(f"push to {url}/{repo_id} failed at {step} (HTTP {status}): {hint}") from None
    except Exception as e:
        if not _is_transport_error(e):
            raise
        raise HubError(
            f"cannot reach {url} to push {repo_id} ({_first_line(e).replace(token, '<token>')}); check the "
            "network, --endpoint or HF_ENDPOINT"
        ) from None
    return _result("hub", url, repo_id, revision, tag, files, run_dir, games)


def push_to_git(
    run_dir: str | Path,
    remote: str,
    repo_id: str,
    *,
    tag: str | None = None,
    games: list[str] | None = None,
    commit_message: str | None = None,
) -> PushResult:
    """Commit a checkpoint to a git remote (a Hub repo over git, a bare repo, a mirror) and tag it."""
    run_dir = Path(run_dir)
    validate_repo_id(repo_id)
    if tag is not None:
        validate_tag(tag)
    if shutil.which("git") is None:
        raise HubError("pushing to a git remote needs the git CLI; install git")
    env = {
        **os.environ,
        "GIT_TERMINAL_PROMPT": "0",
        "GIT_AUTHOR_NAME": os.environ.get("GIT_AUTHOR_NAME", "ficc-zoo"),
        "GIT_AUTHOR_EMAIL": os.environ.get("GIT_AUTHOR_EMAIL", "ficc-zoo@localhost"),
        "GIT_COMMITTER_NAME": os.environ.get("GIT_COMMITTER_NAME", "ficc-zoo"),
        "GIT_COMMITTER_EMAIL": os.environ.get("GIT_COMMITTER_EMAIL", "ficc-zoo@localhost"),
    }

    def git(*args: str, cwd: Path) -> str:
        proc = subprocess.run(["git", *args], cwd=cwd, env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            msg = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            raise HubError(f"git {args[0]} to {remote} failed: {msg}")
        return proc.stdout.strip()

    with tempfile.TemporaryDirectory(prefix="ficc-git-") as tmp:
        work = Path(tmp) / "repo"
        git("clone", "--quiet", "--depth", "1", remote, str(work), cwd=Path(tmp))
        if tag is not None and git("ls-remote", "--tags", "origin", f"refs/tags/{tag}", cwd=work):
            raise HubError(f"tag {tag!r} already exists on {remote}; tags are immutable, choose a new one")
        for fname in CHECKPOINT_FILES:
            (work / fname).unlink(missing_ok=True)
        files = stage_checkpoint(run_dir, work, repo_id, games)
        git("add", "--", *files, cwd=work)
        git("add", "-u", cwd=work)
        git(
            "commit",
            "--quiet",
            "--allow-empty",
            "-m",
            commit_message or f"FICC checkpoint {run_dir.name}",
            cwd=work,
        )
        revision = git("rev-parse", "HEAD", cwd=work)
        refs = ["HEAD:refs/heads/main"] + ([f"refs/tags/{tag}:refs/tags/{tag}"] if tag else [])
        if tag is not None:
            git("tag", tag, cwd=work)
        git("push", "--quiet", "origin", *refs, cwd=work)
    return _result("git", remote, repo_id, revision, tag, files, run_dir, games)


# -- directory registry --------------------------------------------------------------------------
REGISTRY_MARKER = "ficc-registry.json"


class DirRegistry:
    """A model registry on a plain (shared) directory, with the push / pull semantics of the Hub.

    Layout::

        ROOT/ficc-registry.json                        marker and format version
        ROOT/blobs/<sha256>                            file contents, content-addressed
        ROOT/repos/ORG/NAME/revisions/<rev>.json       {"repo_id", "files": {name: sha256}, ...}
        ROOT/repos/ORG/NAME/refs/tags/<tag>            a revision; never moved once written
        ROOT/repos/ORG/NAME/refs/heads/main            the latest revision

    A revision is the sha256 of its canonical file list, so pushing the same files twice is a no-op.
    """

    FORMAT = 1

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser().resolve()

    def _repo(self, repo_id: str) -> Path:
        org, name = validate_repo_id(repo_id).split("/")
        return self.root / "repos" / org / name

    def _check_root(self) -> None:
        marker = self.root / REGISTRY_MARKER
        if not marker.is_file():
            raise HubError(
                f"{self.root} is not a ficc-zoo directory registry (no {REGISTRY_MARKER}); push to it first"
            )
        try:
            fmt = json.loads(marker.read_text()).get("format", 0)
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            raise HubError(f"{marker} is corrupt; restore it from a backup") from None
        if fmt > self.FORMAT:
            raise HubError(f"{self.root} has registry format {fmt}; upgrade ficc-zoo to read it")

    @staticmethod
    def revision_of(repo_id: str, files: dict[str, str]) -> str:
        canon = json.dumps({"files": files, "repo_id": repo_id}, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()

    def push(
        self, run_dir: str | Path, repo_id: str, *, tag: str | None = None, games: list[str] | None = None
    ) -> PushResult:
        run_dir = Path(run_dir)
        repo = self._repo(repo_id)
        if tag is not None:
            validate_tag(tag)
        if self.root.exists() and any(self.root.iterdir()) and not (self.root / REGISTRY_MARKER).exists():
            raise HubError(
                f"{self.root} is a non-empty folder that is not a directory registry; pick another path"
            )
        if not (self.root / REGISTRY_MARKER).exists():
            atomic_write_json(self.root / REGISTRY_MARKER, {"format": self.FORMAT, "kind": "ficc-zoo"})
        self._check_root()
        with tempfile.TemporaryDirectory(prefix="ficc-push-") as tmp:
            files = stage_checkpoint(run_dir, Path(tmp), repo_id, games)
            revision = self.revision_of(repo_id, files)
            tag_ref = repo / "refs" / "tags" / tag if tag else None
            if tag_ref is not None and tag_ref.is_file() and tag_ref.read_text().strip() != revision:
                raise HubError(f"tag {tag!r} of {repo_id} already points to other files; tags are immutable")
            for fname, digest in files.items():
                blob = self.root / "blobs" / digest
                if not blob.is_file() or sha256_file(blob) != digest:
                    atomic_write_bytes(blob, (Path(tmp) / fname).read_bytes())
        manifest = {
            "repo_id": repo_id,
            "files": files,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        rev_file = repo / "revisions" / f"{revision}.json"
        if not rev_file.is_file():
            atomic_write_json(rev_file, manifest)
        atomic_write_text(repo / "refs" / "heads" / "main", revision + "\n")
        if tag_ref is not None:
            atomic_write_text(tag_ref, revision + "\n")
        return _result("dir", str(self.root), repo_id, revision, tag, files, run_dir, games)

    def refs(self, repo_id: str) -> dict[str, str]:
        """Tags and branches of a repository: ``{"main": rev, "v1": rev}``."""
        repo = self._repo(repo_id)
        out = {}
        for kind in ("heads", "tags"):
            d = repo / "refs" / kind
            if d.is_dir():
                out.update({p.name: p.read_text().strip() for p in sorted(d.iterdir()) if p.is_file()})
        return out

    def _revision(self, repo_id: str, revision: str | None) -> str:
        self._check_root()
        repo = self._repo(repo_id)
        if not repo.is_dir():
            raise HubError(
                f"{repo_id} is not in the directory registry {self.root}; push it first or check the name"
            )
        rev = revision or "main"
        validate_revision(rev)
        if _SHA256_RE.match(rev):
            return rev
        for kind in ("tags", "heads"):
            ref = repo / "refs" / kind / rev
            if "/" not in rev and ref.is_file():
                return ref.read_text().strip()
        matches = [
            p.stem for p in (repo / "revisions").glob("*.json") if len(rev) >= 7 and p.stem.startswith(rev)
        ]
        if len(matches) == 1:
            return matches[0]
        known = ", ".join(self.refs(repo_id)) or "none"
        raise HubError(
            f"revision {rev!r} of {repo_id} is not in {self.root} (refs: {known}); check the tag or sha"
        )

    def pull(self, repo_id: str, revision: str | None = None) -> Snapshot:
        """Unpack a revision into the local cache (verifying every blob's sha256) and return it."""
        rev = self._revision(repo_id, revision)
        name = f"{repo_id}@{revision or 'main'}"
        rev_file = self._repo(repo_id) / "revisions" / f"{rev}.json"
        if not rev_file.is_file():
            raise HubError(f"revision {rev[:12]}... of {repo_id} is not in {self.root}; check the sha")
        try:
            manifest = json.loads(rev_file.read_text())
            files = {str(k): str(v) for k, v in manifest["files"].items()}
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, AttributeError, TypeError):
            raise HubError(f"{rev_file} is corrupt; push {repo_id} again") from None
        if self.revision_of(repo_id, files) != rev:
            raise CheckpointError(
                f"{rev_file} does not match its revision id; the registry was tampered with"
            )
        bad = [f for f in files if f not in CHECKPOINT_FILES or not _SHA256_RE.match(files[f])]
        if bad:
            raise HubError(f"{rev_file} lists unexpected files {bad}; the registry was tampered with")
        root_key = hashlib.sha256(str(self.root).encode()).hexdigest()[:16]
        dest = ficc_cache_dir() / "registries" / root_key / repo_id.replace("/", "--") / rev
        if dest.is_dir() and all(
            (dest / f).is_file() and sha256_file(dest / f) == d for f, d in files.items()
        ):
            return Snapshot(dest, repo_id, rev, files)
        with atomic_dir(dest) as tmp:
            for fname, digest in files.items():
                blob = self.root / "blobs" / digest
                if not blob.is_file():
                    raise CheckpointError(
                        f"{name}: blob of {fname} ({digest[:12]}...) is missing from {self.root}"
                    )
                shutil.copyfile(blob, tmp / fname)
                if sha256_file(tmp / fname) != digest:
                    raise CheckpointError(
                        f"{name}: {fname} in {self.root} has the wrong sha256 (blob {digest[:12]}... was "
                        "modified); "
                        "push the model again"
                    )
        for required in REQUIRED_FILES:
            if required not in files:
                raise CheckpointError(f"{name} has no {required}; it is not a complete FICC checkpoint")
        return Snapshot(dest, repo_id, rev, files)


__all__ = [
    "CHECKPOINT_FILES",
    "DirRegistry",
    "PushResult",
    "Snapshot",
    "build_card",
    "cached_snapshot",
    "eval_results",
    "hf_cache_dir",
    "is_commit_sha",
    "parse_model_id",
    "pull_from_hub",
    "push_to_git",
    "push_to_hub",
    "stage_checkpoint",
    "validate_repo_id",
    "validate_revision",
    "validate_tag",
    "verify_snapshot",
]
