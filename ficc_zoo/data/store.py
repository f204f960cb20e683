"""The on-disk frame store every source is converted into once, and the ingest that builds it.

A store is a directory::

    meta.json              source, preprocessing, episode boundaries, shards, content key
    frames_00000.npy ...   uint8 (n, H, W, C) shards, memory-mapped for reading
    labels.npz             actions / rewards / terminals, only when the source had them

It is written through :func:`ficc_zoo.io.atomic_dir`, so a crash or a full disk leaves either the old
complete store or nothing. ``meta.json``'s ``key`` hashes the source's content together with the
preprocessing, so ingesting the same footage with the same settings again reuses the store.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ObsConfig
from ..errors import DataError
from ..io import atomic_dir, atomic_write_json
from ..preprocess import Crop, preprocess_frame
from .sources import Episode, Source, SourceOptions, detect_source

STORE_FORMAT = "ficc-frame-store"
STORE_FORMAT_VERSION = 1
META_FILE = "meta.json"
LABELS_FILE = "labels.npz"
#: Name of the cache folder that :func:`open_dataset` creates beside raw footage.
CACHE_DIRNAME = ".ficc_store"
_SHARD_BYTES = 64 * 2**20
_HASH_WHOLE_BYTES = 64 * 2**20
_HASH_BLOCK = 2**20


class FrameStore:
    """A read-only, memory-mapped store of preprocessed uint8 frames split into episodes."""

    def __init__(self, path: Path, meta: dict[str, Any]) -> None:
        self.path = path
        self.meta = meta
        self.obs = ObsConfig(**meta["obs"])
        self.num_frames: int = int(meta["num_frames"])
        self.episodes: list[tuple[int, int]] = [(int(s), int(e)) for s, e in meta["episodes"]]
        self.frame_shape: tuple[int, int, int] = tuple(meta["frame_shape"])  # type: ignore[assignment]
        self._starts = np.array([s["start"] for s in meta["shards"]], dtype=np.int64)
        self._shards: list[np.ndarray] = []
        self.labels: dict[str, np.ndarray] | None = None
        #: True when :func:`ingest` found this store already built from the same footage and settings.
        self.reused = False
        self._load()

    # -- opening ---------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> FrameStore:
        """Open a store directory; a missing, damaged or too new store is a one-line DataError."""
        path = Path(path).expanduser()
        meta = read_store_meta(path)
        if meta is None:
            raise DataError(
                f"{path} is not a frame store (no {META_FILE}); build one with `ficc ingest {path} --out DIR`"
            )
        return cls(path, meta)

    def _load(self) -> None:
        shards = []
        for shard in self.meta["shards"]:
            f = self.path / shard["file"]
            if not f.is_file() or f.stat().st_size != shard["bytes"]:
                raise DataError(
                    f"store {self.path} is damaged: {shard['file']} is missing or has the wrong size; "
                    "delete the store and ingest the source again"
                )
            arr = np.load(f, mmap_mode="r", allow_pickle=False)
            if arr.shape[1:] != self.frame_shape or len(arr) != shard["count"]:
                raise DataError(
                    f"store {self.path} is damaged: {shard['file']} has shape {arr.shape}; ingest again"
                )
            shards.append(arr)
        self._shards = shards
        if self.meta.get("labels"):
            with np.load(self.path / self.meta["labels"], allow_pickle=False) as z:
                self.labels = {k: np.asarray(z[k]) for k in z}

    # Memory maps do not pickle into DataLoader workers started with spawn; reopen them there instead.
    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "meta": self.meta}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"], state["meta"])  # type: ignore[misc]

    # -- reading ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        h, w, c = self.frame_shape
        n, e = self.num_frames, len(self.episodes)
        return f"FrameStore({str(self.path)!r}, frames={n}, episodes={e}, {h}x{w}x{c})"

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` (global index) as (H, W, C) uint8."""
        return self.frames(np.array([i]))[0]

    def frames(self, idx: np.ndarray | list[int]) -> np.ndarray:
        """Frames at global indices ``idx`` as (N, H, W, C) uint8 (a copy, in the order given)."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_frames):
            raise IndexError(f"frame index out of range 0..{self.num_frames - 1}")
        if len(self._shards) == 1:
            return np.asarray(self._shards[0][idx])
        shard = np.searchsorted(self._starts, idx, side="right") - 1
        out = np.empty((len(idx), *self.frame_shape), dtype=np.uint8)
        for s in np.unique(shard):
            mask = shard == s
            out[mask] = self._shards[s][idx[mask] - self._starts[s]]
        return out

    @property
    def source(self) -> str:
        return str(self.meta.get("source", ""))


def read_store_meta(path: Path) -> dict[str, Any] | None:
    """The store's metadata, or None when ``path`` is not a store."""
    f = path / META_FILE
    if not f.is_file():
        return None
    try:
        meta = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"{f} is unreadable ({e}); delete the store and ingest the source again") from None
    if not isinstance(meta, dict) or meta.get("format") != STORE_FORMAT:
        return None
    if int(meta.get("format_version", 0)) > STORE_FORMAT_VERSION:
        raise DataError(
            f"store {path} was written by a newer ficc-zoo; upgrade with `pip install -U ficc-zoo`"
        )
    return meta


# -- content key -----------------------------------------------------------------------------------


def _file_digest(path: Path) -> str:
    """sha256 of the whole file, or of its size and 18 spread 1 MiB blocks when it is large.

    Hashing all of a 10 GB replay log would cost minutes on every run; spread blocks still change
    whenever the content does in practice, and copying or touching a file does not invalidate it.
    """
    h = hashlib.sha256()
    size = path.stat().st_size
    h.update(str(size).encode())
    with open(path, "rb") as f:
        if size <= _HASH_WHOLE_BYTES:
            for block in iter(lambda: f.read(_HASH_BLOCK), b""):
                h.update(block)
        else:
            for k in range(18):
                f.seek((size - _HASH_BLOCK) * k // 17)
                h.update(f.read(_HASH_BLOCK))
    return h.hexdigest()


def source_fingerprint(source: Source) -> str:
    h = hashlib.sha256(source.kind.encode())
    root = source.path if source.path.is_dir() else source.path.parent
    for f in source.files:
        h.update(str(f.relative_to(root)).encode())
        h.update(_file_digest(f).encode())
    return h.hexdigest()


def store_key(
    fingerprint: str, obs: ObsConfig, crop: Crop | None, opts: SourceOptions, max_frames: int | None
) -> str:
    # frame_stack / frame_skip of ObsConfig do not change stored frames, so they do not split the cache.
    payload = {
        "fingerprint": fingerprint,
        "frame": [obs.height, obs.width, obs.grayscale],
        "crop": list(crop) if crop else None,
        "options": opts.to_dict(),
        "max_frames": max_frames,
        "version": STORE_FORMAT_VERSION,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


# -- writing ---------------------------------------------------------------------------------------


class _StoreWriter:
    """Streams preprocessed frames into fixed-size shards inside a temporary directory."""

    def __init__(self, directory: Path, obs: ObsConfig, crop: Crop | None, source_name: str) -> None:
        self.dir = directory
        self.obs = obs
        self.crop = crop
        self.source_name = source_name
        self.frame_shape = obs.frame_shape
        frame_bytes = int(np.prod(self.frame_shape))
        self.shard_frames = max(1, _SHARD_BYTES // frame_bytes)
        self.buffer = np.empty((self.shard_frames, *self.frame_shape), dtype=np.uint8)
        self.fill = 0
        self.total = 0
        self.shards: list[dict[str, Any]] = []
        self.episodes: list[tuple[int, int]] = []
        self.names: list[str] = []
        self.labels: list[dict[str, np.ndarray] | None] = []
        self._first_size: tuple[int, int] | None = None
        self._warned_size = False
        self._warned_gray = False

    def add_episode(self, episode: Episode, limit: int | None) -> int:
        start = self.total
        for raw in episode.frames:
            if limit is not None and self.total >= limit:
                break
            self._check(raw, episode.name)
            try:
                frame = preprocess_frame(raw, self.obs, self.crop)
            except DataError as e:
                raise DataError(f"{self.source_name} ({episode.name}): {e}") from None
            self.buffer[self.fill] = frame
            self.fill += 1
            self.total += 1
            if self.fill == self.shard_frames:
                self._flush()
        n = self.total - start
        if n:
            self.episodes.append((start, self.total))
            self.names.append(episode.name)
            self.labels.append(_episode_labels(episode, n, self.source_name))
        return n

    def _check(self, raw: np.ndarray, name: str) -> None:
        size = (int(raw.shape[0]), int(raw.shape[1]))
        if self._first_size is None:
            self._first_size = size
        elif size != self._first_size and not self._warned_size:
            self._warned_size = True
            warnings.warn(
                f"{self.source_name} mixes resolutions ({self._first_size[1]}x{self._first_size[0]} and "
                f"{size[1]}x{size[0]} in {name}); every frame is resized to "
                f"{self.obs.width}x{self.obs.height}",
                stacklevel=3,
            )
        gray = raw.ndim == 2 or raw.shape[2] == 1
        if gray and not self.obs.grayscale and not self._warned_gray:
            self._warned_gray = True
            warnings.warn(
                f"{self.source_name} is grayscale but the model expects RGB; the gray channel is replicated",
                stacklevel=3,
            )

    def _flush(self) -> None:
        if not self.fill:
            return
        name = f"frames_{len(self.shards):05d}.npy"
        np.save(self.dir / name, self.buffer[: self.fill])
        self.shards.append(
            {
                "file": name,
                "start": self.total - self.fill,
                "count": self.fill,
                "bytes": (self.dir / name).stat().st_size,
            }
        )
        self.fill = 0

    def finish(self) -> dict[str, Any]:
        self._flush()
        meta: dict[str, Any] = {
            "num_frames": self.total,
            "frame_shape": list(self.frame_shape),
            "episodes": [list(e) for e in self.episodes],
            "episode_names": self.names,
            "shards": self.shards,
            "labels": None,
        }
        if self.labels and all(lab is not None for lab in self.labels):
            joined = {
                k: np.concatenate([lab[k] for lab in self.labels if lab is not None])
                for k in self.labels[0] or {}
            }
            np.savez(self.dir / LABELS_FILE, **joined)  # type: ignore[arg-type]
            meta["labels"] = LABELS_FILE
        elif any(lab is not None for lab in self.labels):
            warnings.warn(
                f"{self.source_name}: only some episodes have labels; the store keeps none", stacklevel=2
            )
        return meta


def _episode_labels(episode: Episode, n: int, source_name: str) -> dict[str, np.ndarray] | None:
    if episode.labels is None:
        return None
    out: dict[str, np.ndarray] = {}
    for key, dtype in (("actions", np.int64), ("rewards", np.float32), ("terminals", np.bool_)):
        value = episode.labels.get(key)
        value = np.zeros(n, dtype=dtype) if value is None else np.asarray(value).reshape(-1).astype(dtype)
        if len(value) < n:
            raise DataError(
                f"{source_name} ({episode.name}): {len(value)} {key} for {n} frames; the labels do not "
                "belong to this video"
            )
        out[key] = value[:n].copy()
    # The last frame of an episode has no next frame in the store, so no action leads anywhere from it.
    out["actions"][-1] = -1
    return out


# -- ingest ----------------------------------------------------------------------------------------


def _source_options(
    frame_skip: int,
    fps: float | None,
    max_pool: bool,
    cuts: dict[str, list[int]] | str | os.PathLike[str] | None,
    replay_checkpoints: list[int] | tuple[int, ...] | None,
    allow_truncated: bool,
) -> SourceOptions:
    if frame_skip < 1:
        raise DataError(f"frame_skip={frame_skip} must be >= 1")
    if fps is not None and not fps > 0:
        raise DataError(f"fps={fps} must be > 0")
    if cuts is not None and not isinstance(cuts, dict):
        cuts_path = Path(cuts)
        try:
            cuts = json.loads(cuts_path.read_text())
        except (OSError, ValueError) as e:
            raise DataError(
                f'cannot read cut list {cuts_path}: {e}; write JSON like {{"run.mp4": [900]}}'
            ) from None
        if not isinstance(cuts, dict) or not all(
            isinstance(v, list) and all(isinstance(i, int) for i in v) for v in cuts.values()
        ):
            raise DataError(f"cut list {cuts_path} must map video file names to lists of frame indices")
    return SourceOptions(
        frame_skip=frame_skip,
        fps=fps,
        max_pool=max_pool,
        cuts=cuts,
        replay_checkpoints=tuple(replay_checkpoints) if replay_checkpoints else None,
        allow_truncated=allow_truncated,
    )


def ingest(
    source: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    obs: ObsConfig,
    *,
    crop: Crop | None = None,
    frame_skip: int = 1,
    fps: float | None = None,
    max_pool: bool = True,
    cuts: dict[str, list[int]] | str | os.PathLike[str] | None = None,
    max_frames: int | None = None,
    replay_checkpoints: list[int] | tuple[int, ...] | None = None,
    allow_truncated: bool = False,
    overwrite: bool = False,
) -> FrameStore:
    """Convert ``source`` into a frame store at ``out_dir`` (or reuse the one already there).

    ``source`` is a video, a folder of videos / frames / arrays, a ``.npy`` / ``.npz``, a DQN Replay
    log folder or a ``ficc collect`` folder. ``frame_skip`` / ``fps`` bring fast footage down to the
    agent's step rate, ``crop`` is (left, top, width, height) in source pixels, ``cuts`` maps video
    file names to frame indices where new episodes begin. A store at ``out_dir`` built from other
    footage or settings is replaced only with ``overwrite=True``.
    """
    out = Path(out_dir).expanduser()
    src_path = Path(source).expanduser()
    if read_store_meta(src_path) is not None:
        raise DataError(f"{src_path} is already a frame store; open it with FrameStore.open or open_dataset")
    if max_frames is not None and max_frames < 1:
        raise DataError(f"max_frames={max_frames} must be >= 1")
    opts = _source_options(frame_skip, fps, max_pool, cuts, replay_checkpoints, allow_truncated)
    src = detect_source(src_path)
    key = store_key(source_fingerprint(src), obs, crop, opts, max_frames)
    existing = read_store_meta(out) if out.is_dir() else None
    if existing is not None and existing.get("key") == key:
        store = FrameStore.open(out)
        store.reused = True
        # Same frames; the caller's stack / skip are how it wants to view them.
        store.obs = obs
        return store
    if out.exists() and not overwrite and (existing is not None or any(out.iterdir())):
        what = "a store of other footage or settings" if existing is not None else "other files"
        raise DataError(f"{out} holds {what}; choose another --out or pass --overwrite to replace it")
    _check_free_space(src, obs, opts, max_frames, out)
    # Labels are per agent step; once frames are skipped they no longer line up, so they are dropped.
    keep_labels = opts.frame_skip == 1 and opts.fps is None and not opts.cuts
    try:
        with atomic_dir(out) as tmp:
            writer = _StoreWriter(tmp, obs, crop, str(src_path))
            for episode in src.read(opts):
                if not keep_labels:
                    episode.labels = None
                writer.add_episode(episode, max_frames)
                if max_frames is not None and writer.total >= max_frames:
                    break
            if writer.total == 0:
                raise DataError(
                    f"{src_path} has zero frames; nothing to ingest, point at footage with at least one frame"
                )
            body = writer.finish()
            meta = {
                "format": STORE_FORMAT,
                "format_version": STORE_FORMAT_VERSION,
                "key": key,
                "source": str(src_path.resolve()),
                "source_kind": src.kind,
                "obs": asdict(obs),
                "crop": list(crop) if crop else None,
                "options": opts.to_dict(),
                "max_frames": max_frames,
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                **src.extra,
                **body,
            }
            atomic_write_json(tmp / META_FILE, meta)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DataError(
                f"disk full while writing the store {out}; nothing was kept: free space or choose --out on "
                "another disk"
            ) from None
        raise
    return FrameStore.open(out)


def _check_free_space(
    src: Source, obs: ObsConfig, opts: SourceOptions, max_frames: int | None, out: Path
) -> None:
    if src.frames_hint < 0:
        return
    frames = src.frames_hint // max(1, opts.frame_skip)
    if max_frames is not None:
        frames = min(frames, max_frames)
    need = frames * int(np.prod(obs.frame_shape))
    probe = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    free = shutil.disk_usage(probe).free
    if need > free:
        raise DataError(
            f"the store for {src.path} needs about {need / 2**30:.1f} GiB but {probe} has "
            f"{free / 2**30:.1f} GiB free; free space, choose --out elsewhere or limit --max-frames"
        )


def open_dataset(
    path: str | os.PathLike[str],
    obs: ObsConfig,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    **options: Any,
) -> FrameStore:
    """A store for ``path``: the store itself, or raw footage ingested once into a cache.

    The cache is ``<footage folder>/.ficc_store/<key>`` (``$FICC_CACHE`` or ``~/.cache/ficc-zoo`` when
    that folder is read-only, or ``cache_dir`` when given). ``options`` are those of :func:`ingest`.
    """
    p = Path(path).expanduser()
    meta = read_store_meta(p) if p.is_dir() else None
    if meta is not None:
        store = FrameStore.open(p)
        check_compatible(store, obs)
        store.obs = obs
        return store
    src = detect_source(p)
    opts = _source_options(
        options.get("frame_skip", 1),
        options.get("fps"),
        options.get("max_pool", True),
        options.get("cuts"),
        options.get("replay_checkpoints"),
        options.get("allow_truncated", False),
    )
    key = store_key(source_fingerprint(src), obs, options.get("crop"), opts, options.get("max_frames"))
    name = f"{src.kind}-{key[:16]}"
    made: Path | None = None
    if cache_dir is not None:
        target = Path(cache_dir).expanduser() / name
    else:
        beside = (p if p.is_dir() else p.parent) / CACHE_DIRNAME
        made = None if beside.exists() else beside
        target = beside / name if _writable(beside) else _user_cache() / name
    try:
        return ingest(p, target, obs, **options)
    except BaseException:
        # A failed first ingest leaves no empty cache folder beside the user's footage.
        if made is not None:
            with contextlib.suppress(OSError):
                made.rmdir()
        raise


def _writable(directory: Path) -> bool:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(directory, os.W_OK)


def _user_cache() -> Path:
    env = os.environ.get("FICC_CACHE")
    base = Path(env).expanduser() if env else Path.home() / ".cache" / "ficc-zoo"
    return base / "stores"


def check_compatible(store: FrameStore, obs: ObsConfig) -> None:
    """Refuse a store whose frames are not the size and colour ``obs`` expects."""
    if store.frame_shape != obs.frame_shape:
        h, w, c = store.frame_shape
        raise DataError(
            f"store {store.path} holds {h}x{w} {'gray' if c == 1 else 'RGB'} frames but the model expects "
            f"{obs.height}x{obs.width} {'gray' if obs.grayscale else 'RGB'}; ingest the source "
            f"({store.source or 'the original footage'}) again with the model's config"
        )


def iter_episodes(store: FrameStore) -> Iterator[np.ndarray]:
    """Each episode's frames (T, H, W, C), in order (reads a whole episode at a time)."""
    for s, e in store.episodes:
        yield store.frames(np.arange(s, e))
