"""Every kind of footage a user can bring, read as a sequence of episodes of raw uint8 frames.

A source is detected from its path (:func:`detect_source`) and yields :class:`Episode` objects in
order; each episode's frames are consumed before the next episode is requested, which lets sources
such as the DQN Replay logs stream one big file instead of loading it whole.

Kinds: a video file, a folder of videos (one episode each), a folder of image frames (or a folder of
such folders), a ``.npy`` / ``.npz`` array (or a folder of them), a DQN Replay log folder, and a
``ficc collect`` folder (lossless videos plus optional labels).
"""

from __future__ import annotations

import gzip
import itertools
import json
import re
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DataError
from .video import VIDEO_SUFFIXES, read_video, video_info

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
ARRAY_SUFFIXES = (".npy", ".npz")
REPLAY_PATTERN = re.compile(r"^\$store\$_observation_ckpt\.(\d+)\.gz$")
COLLECT_FILE = "collect.json"
#: Keys tried, in order, for the frames of an ``.npz``.
NPZ_FRAME_KEYS = ("frames", "observations", "obs", "observation", "images")
LABEL_KEYS = ("actions", "rewards", "terminals")


@dataclass(frozen=True)
class SourceOptions:
    """How raw frames are selected before preprocessing (the ``ficc ingest`` flags)."""

    #: Keep one agent step out of every ``frame_skip`` source frames (60 fps Atari footage: 4).
    frame_skip: int = 1
    #: Alternative to ``frame_skip``: the agent step rate in frames per second (needs the video's fps).
    fps: float | None = None
    #: Max over the last two frames of each skipped group, as the Atari protocol does (removes flicker).
    max_pool: bool = True
    #: Source-frame indices where a new episode starts, per video file name (``{"run.mp4": [900, 1800]}``).
    cuts: dict[str, list[int]] | None = None
    #: DQN Replay checkpoints to read (``None``: all of them).
    replay_checkpoints: tuple[int, ...] | None = None
    #: Keep the frames of a truncated video instead of refusing it.
    allow_truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_skip": self.frame_skip,
            "fps": self.fps,
            "max_pool": self.max_pool,
            "cuts": self.cuts,
            "replay_checkpoints": list(self.replay_checkpoints) if self.replay_checkpoints else None,
            "allow_truncated": self.allow_truncated,
        }


@dataclass
class Episode:
    """One episode: a name for messages, a one-shot iterator of raw frames, and optional labels."""

    name: str
    frames: Iterator[np.ndarray]
    #: "actions", "rewards", "terminals" aligned to the frames (not yet with -1 on the last action).
    labels: dict[str, np.ndarray] | None = None


@dataclass
class Source:
    """A detected source: what it is, the files whose content defines it, and how to read it."""

    kind: str
    path: Path
    files: list[Path]
    read: Callable[[SourceOptions], Iterator[Episode]]
    #: Number of frames before skipping, where cheap to know (for the free-disk check); -1 unknown.
    frames_hint: int = -1
    extra: dict[str, Any] = field(default_factory=dict)


def natural_key(path: Path) -> list[Any]:
    """Sort ``frame2.png`` before ``frame10.png``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _listing(directory: Path) -> list[Path]:
    # Hidden entries (our own .ficc_store cache, editor droppings) are never footage.
    return sorted((p for p in directory.iterdir() if not p.name.startswith(".")), key=natural_key)


def detect_source(path: str | Path) -> Source:
    """Work out what ``path`` holds; a path that holds no footage is a one-line DataError."""
    p = Path(path).expanduser()
    if not p.exists():
        raise DataError(
            f"{p} does not exist; give a video, a folder of videos or frames, an array or a store"
        )
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            return Source("video", p, [p], lambda o: _read_videos([p], o), _video_hint([p]))
        if suffix in ARRAY_SUFFIXES:
            return Source("array", p, [p], lambda o: _read_arrays([p], o))
        raise DataError(
            f"{p} is not a video ({', '.join(VIDEO_SUFFIXES)}) or an array (.npy, .npz); convert it or "
            "point at its folder"
        )
    if (p / COLLECT_FILE).is_file():
        return _collect_source(p)
    entries = _listing(p)
    replay = sorted((int(m.group(1)), e) for e in entries if (m := REPLAY_PATTERN.match(e.name)) is not None)
    if replay:
        return _replay_source(p, replay)
    videos = [e for e in entries if e.is_file() and e.suffix.lower() in VIDEO_SUFFIXES]
    if videos:
        return Source("videos", p, videos, lambda o: _read_videos(videos, o), _video_hint(videos))
    arrays = [e for e in entries if e.is_file() and e.suffix.lower() in ARRAY_SUFFIXES]
    if arrays:
        return Source("arrays", p, arrays, lambda o: _read_arrays(arrays, o))
    images = [e for e in entries if e.is_file() and e.suffix.lower() in IMAGE_SUFFIXES]
    if images:
        return Source("frames", p, images, lambda o: _read_frame_dirs([(p, images)], o), len(images))
    groups = []
    for sub in (e for e in entries if e.is_dir()):
        frames = [f for f in _listing(sub) if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES]
        if frames:
            groups.append((sub, frames))
    if groups:
        files = [f for _, fs in groups for f in fs]
        return Source("frame_dirs", p, files, lambda o: _read_frame_dirs(groups, o), len(files))
    raise DataError(
        f"folder {p} has no frames: no videos, images ({', '.join(IMAGE_SUFFIXES)}), arrays, DQN Replay "
        "logs or collect.json in it; point at the folder that holds them"
    )


# -- frame selection -------------------------------------------------------------------------------


def skip_frames(frames: Iterator[np.ndarray], skip: int, max_pool: bool) -> Iterator[np.ndarray]:
    """One frame per group of ``skip``: the last, or the max of the last two (the ALE's flicker fix).

    The first frame stands alone, as the reset observation does in the ALE; a partial last group is
    dropped because the agent never saw it.
    """
    if skip <= 1:
        yield from frames
        return
    it = iter(frames)
    first = next(it, None)
    if first is None:
        return
    yield first
    group: list[np.ndarray] = []
    for frame in it:
        group.append(frame)
        if len(group) == skip:
            yield (
                np.maximum(group[-2], group[-1])
                if max_pool and group[-2].shape == group[-1].shape
                else group[-1]
            )
            group = []


def _effective_skip(path: Path, opts: SourceOptions) -> int:
    if opts.fps is None:
        return opts.frame_skip
    _, fps = video_info(path)
    if fps <= 0:
        raise DataError(f"video {path} does not say its frame rate; use --frame-skip instead of --fps")
    ratio = fps / opts.fps
    skip = max(1, round(ratio))
    if abs(ratio - skip) > 0.05 * skip:
        warnings.warn(
            f"{path.name}: {fps:g} fps is not a multiple of --fps {opts.fps:g}; keeping 1 frame in {skip}",
            stacklevel=2,
        )
    return skip


def _video_hint(videos: list[Path]) -> int:
    total = 0
    for v in videos:
        count, _ = video_info(v)
        if count < 0:
            return -1
        total += count
    return total


# -- readers ---------------------------------------------------------------------------------------


def _read_videos(videos: list[Path], opts: SourceOptions) -> Iterator[Episode]:
    for video in videos:
        skip = _effective_skip(video, opts)
        cuts = sorted(set((opts.cuts or {}).get(video.name, [])))
        frames = read_video(video, allow_truncated=opts.allow_truncated)
        if not cuts:
            yield Episode(video.name, skip_frames(frames, skip, opts.max_pool))
            continue
        bounds = [0, *[c for c in cuts if c > 0]]
        for k, start in enumerate(bounds):
            stop = bounds[k + 1] if k + 1 < len(bounds) else None
            segment = _take(frames, None if stop is None else stop - start)
            yield Episode(
                f"{video.name}[{start}:{'' if stop is None else stop}]",
                skip_frames(segment, skip, opts.max_pool),
            )


def _take(frames: Iterator[np.ndarray], n: int | None) -> Iterator[np.ndarray]:
    if n is None:
        yield from frames
        return
    for _ in range(n):
        frame = next(frames, None)
        if frame is None:
            return
        yield frame


def _read_frame_dirs(groups: list[tuple[Path, list[Path]]], opts: SourceOptions) -> Iterator[Episode]:
    for directory, files in groups:
        yield Episode(
            directory.name or str(directory), skip_frames(_read_images(files), opts.frame_skip, opts.max_pool)
        )


def _read_images(files: list[Path]) -> Iterator[np.ndarray]:
    for f in files:
        # IMREAD_COLOR: 8-bit 3-channel whatever the file (gray, palette, 16-bit, alpha are all converted).
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"cannot read image {f}: damaged or not an image; delete or re-export it")
        yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_array(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The frames (T, H, W, C) of a ``.npy`` / ``.npz`` and any label arrays it holds, validated."""
    extra: dict[str, np.ndarray] = {}
    try:
        if path.suffix.lower() == ".npy":
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        else:
            with np.load(path, allow_pickle=False) as z:
                keys = list(z.keys())
                key = next((k for k in NPZ_FRAME_KEYS if k in keys), keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise DataError(
                        f"{path} has arrays {keys} but none named {', '.join(NPZ_FRAME_KEYS)}; "
                        "save the frames under 'frames'"
                    )
                arr = z[key]
                for k in (*LABEL_KEYS, "dones"):
                    if k in keys:
                        extra[k] = np.asarray(z[k])
    except DataError:
        raise
    except (ValueError, OSError, EOFError) as e:
        raise DataError(f"cannot read array {path}: {e}; re-save it with np.save / np.savez") from None
    return _validate_frames(arr, path), extra


def _validate_frames(arr: np.ndarray, path: Path) -> np.ndarray:
    if arr.ndim == 3:
        arr = arr[..., None]
    if arr.ndim != 4:
        raise DataError(f"{path} has shape {tuple(arr.shape)}; expected frames (T, H, W) or (T, H, W, C)")
    # Channel-first arrays (T, C, H, W), as torch users save them.
    if arr.shape[-1] not in (1, 3) and arr.shape[1] in (1, 3):
        arr = arr.transpose(0, 2, 3, 1)
    if arr.shape[-1] not in (1, 3):
        raise DataError(
            f"{path} has {arr.shape[-1]} channels (shape {tuple(arr.shape)}); expected 1 (gray) or 3 (RGB)"
        )
    if arr.shape[0] == 0:
        raise DataError(f"{path} has zero frames; nothing to ingest, give an array with at least one frame")
    if arr.dtype == np.uint8:
        return arr
    if np.issubdtype(arr.dtype, np.floating):
        lo, hi = np.inf, -np.inf
        # In blocks, so a memory-mapped array of many GB is checked without loading it whole.
        for k in range(0, len(arr), 1024):
            block = np.asarray(arr[k : k + 1024])
            if not np.isfinite(block).all():
                raise DataError(f"{path} contains NaN or infinite values; fix or drop those frames first")
            lo, hi = min(lo, float(block.min())), max(hi, float(block.max()))
        if lo < 0.0 or hi > 1.0:
            raise DataError(
                f"{path} holds floats in [{lo:g}, {hi:g}]; float frames must lie in [0, 1] "
                "(or save uint8 0..255)"
            )
        return arr
    raise DataError(
        f"{path} has dtype {arr.dtype}; expected uint8 0..255 or float in [0, 1] (use .astype(np.uint8))"
    )


def _as_uint8(frames: np.ndarray) -> Iterator[np.ndarray]:
    for frame in frames:
        if frame.dtype == np.uint8:
            yield np.asarray(frame)
        else:
            yield np.round(np.asarray(frame, dtype=np.float32) * 255.0).astype(np.uint8)


def _read_arrays(paths: list[Path], opts: SourceOptions) -> Iterator[Episode]:
    for path in paths:
        frames, extra = load_array(path)
        n = len(frames)
        ends = extra.get("terminals", extra.get("dones"))
        bounds = [0, n]
        if ends is not None:
            ends = np.asarray(ends).astype(bool).reshape(-1)
            if len(ends) != n:
                raise DataError(
                    f"{path}: 'terminals' has {len(ends)} entries for {n} frames; make them equal"
                )
            bounds = sorted({0, n, *(np.flatnonzero(ends[:-1]) + 1).tolist()})
        labels = _array_labels(path, extra, n)
        for s, e in itertools.pairwise(bounds):
            name = path.name if len(bounds) == 2 else f"{path.name}[{s}:{e}]"
            ep_labels = None if labels is None else {k: v[s:e] for k, v in labels.items()}
            yield Episode(
                name, skip_frames(_as_uint8(frames[s:e]), opts.frame_skip, opts.max_pool), ep_labels
            )


def _array_labels(path: Path, extra: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray] | None:
    if "actions" not in extra:
        return None
    out = {}
    for key, dtype in (("actions", np.int64), ("rewards", np.float32), ("terminals", bool)):
        value = extra.get(key, extra.get("dones") if key == "terminals" else None)
        if value is None:
            value = np.zeros(n, dtype=dtype)
        value = np.asarray(value).reshape(-1)
        if len(value) != n:
            raise DataError(f"{path}: '{key}' has {len(value)} entries for {n} frames; make them equal")
        out[key] = value.astype(dtype)
    return out


# -- DQN Replay ------------------------------------------------------------------------------------


def _replay_source(directory: Path, ckpts: list[tuple[int, Path]]) -> Source:
    files: list[Path] = []
    for n, obs in ckpts:
        files.append(obs)
        for part in ("action", "reward", "terminal"):
            f = directory / f"$store$_{part}_ckpt.{n}.gz"
            if not f.is_file():
                raise DataError(
                    f"DQN Replay log {directory} has {obs.name} but no {f.name}; copy the whole folder"
                )
            files.append(f)
    return Source(
        "dqn_replay",
        directory,
        files,
        lambda o: _read_replay(directory, ckpts, o),
        extra={"checkpoints": [n for n, _ in ckpts]},
    )


def _load_gz(path: Path) -> np.ndarray:
    try:
        with gzip.open(path, "rb") as f:
            return np.load(f, allow_pickle=False)
    except (OSError, EOFError, ValueError) as e:
        raise DataError(f"cannot read {path}: {e}; the file is damaged, download it again") from None


def _npy_stream(path: Path) -> tuple[gzip.GzipFile, tuple[int, ...], np.dtype[Any]]:
    """Open a gzipped ``.npy`` for sequential reading: one pass, constant memory, no pickle."""
    f = gzip.open(path, "rb")  # noqa: SIM115 - returned open to the caller, closed there
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    except (OSError, EOFError, ValueError) as e:
        f.close()
        raise DataError(f"cannot read {path}: {e}; the file is damaged, download it again") from None
    if fortran or dtype != np.uint8 or len(shape) != 3:
        f.close()
        raise DataError(f"{path} holds {dtype} {shape}; expected C-ordered uint8 (N, 84, 84) frames")
    return f, shape, dtype


def _read_replay(directory: Path, ckpts: list[tuple[int, Path]], opts: SourceOptions) -> Iterator[Episode]:
    wanted = set(opts.replay_checkpoints) if opts.replay_checkpoints else None
    for n, obs_path in ckpts:
        if wanted is not None and n not in wanted:
            continue
        actions = _load_gz(directory / f"$store$_action_ckpt.{n}.gz").reshape(-1)
        rewards = _load_gz(directory / f"$store$_reward_ckpt.{n}.gz").reshape(-1)
        terminals = _load_gz(directory / f"$store$_terminal_ckpt.{n}.gz").reshape(-1).astype(bool)
        f, shape, _ = _npy_stream(obs_path)
        with f:
            count = shape[0]
            if not len(actions) == len(rewards) == len(terminals) == count:
                raise DataError(
                    f"DQN Replay checkpoint {n} in {directory}: {count} frames but {len(actions)} actions, "
                    f"{len(rewards)} rewards, {len(terminals)} terminals; the files come from different runs"
                )
            # The log is a circular buffer: the cursor (add_count mod size) is where the oldest data starts,
            # so the frames on either side of it are not consecutive and must not share an episode.
            cuts = {0, count, *(np.flatnonzero(terminals[:-1]) + 1).tolist()}
            add_count = directory / f"add_count_ckpt.{n}.gz"
            if add_count.is_file():
                cursor = int(_load_gz(add_count)) % count
                cuts.add(cursor)
            bounds = sorted(cuts)
            frame_bytes = shape[1] * shape[2]
            for s, e in itertools.pairwise(bounds):
                labels: dict[str, np.ndarray] = {
                    "actions": actions[s:e].astype(np.int64),
                    "rewards": rewards[s:e].astype(np.float32),
                    "terminals": terminals[s:e].copy(),
                }
                frames = _stream_frames(f, obs_path, e - s, frame_bytes, shape[1:])
                yield Episode(
                    f"ckpt{n}[{s}:{e}]", skip_frames(frames, opts.frame_skip, opts.max_pool), labels
                )


def _stream_frames(
    f: gzip.GzipFile, path: Path, n: int, frame_bytes: int, hw: tuple[int, ...]
) -> Iterator[np.ndarray]:
    for _ in range(n):
        try:
            buf = f.read(frame_bytes)
        except (OSError, EOFError) as e:
            raise DataError(f"cannot read {path}: {e}; the file is damaged, download it again") from None
        if len(buf) != frame_bytes:
            raise DataError(f"{path} is truncated; download it again")
        yield np.frombuffer(buf, dtype=np.uint8).reshape(hw)


# -- ficc collect ----------------------------------------------------------------------------------


def _collect_source(directory: Path) -> Source:
    try:
        meta = json.loads((directory / COLLECT_FILE).read_text())
        episodes = meta["episodes"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(
            f"{directory / COLLECT_FILE} is not a ficc collect record ({e}); record it again"
        ) from None
    files = [directory / COLLECT_FILE]
    for ep in episodes:
        files.append(directory / ep["file"])
        if ep.get("labels"):
            files.append(directory / ep["labels"])
    for f in files:
        if not f.is_file():
            raise DataError(f"{f} listed in {directory / COLLECT_FILE} is missing; record the episodes again")
    return Source(
        "collect",
        directory,
        files,
        lambda o: _read_collect(directory, episodes, o),
        sum(int(ep.get("frames", 0)) for ep in episodes),
        extra={"collect": {k: v for k, v in meta.items() if k != "episodes"}},
    )


def _read_collect(directory: Path, episodes: list[dict[str, Any]], opts: SourceOptions) -> Iterator[Episode]:
    for ep in episodes:
        labels = None
        if ep.get("labels"):
            with np.load(directory / ep["labels"], allow_pickle=False) as z:
                labels = {k: np.asarray(z[k]) for k in LABEL_KEYS if k in z}
        frames = read_video(directory / ep["file"], allow_truncated=opts.allow_truncated)
        yield Episode(ep["file"], skip_frames(frames, opts.frame_skip, opts.max_pool), labels)
