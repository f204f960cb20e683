"""Every source kind round-trips into the frame store; bad input fails with one line and leaves nothing."""

from __future__ import annotations

import errno
import gzip
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from ficc_zoo.config import ObsConfig
from ficc_zoo.data import FrameStore, detect_source, ingest, open_dataset
from ficc_zoo.data.video import read_video, write_video
from ficc_zoo.errors import DataError
from ficc_zoo.preprocess import parse_crop, preprocess_frame

GRAY32 = ObsConfig(height=32, width=32, grayscale=True, frame_stack=2)
RGB24 = ObsConfig(height=24, width=24, grayscale=False, frame_stack=2)


def _frames(n: int, h: int = 40, w: int = 48, seed: int = 0, levels: int = 256) -> np.ndarray:
    rng = np.random.default_rng(seed)
    step = 256 // levels
    return (rng.integers(0, levels, (n, h, w, 3)) * step).astype(np.uint8)


def _write_cv2_video(path: Path, frames: np.ndarray, fourcc: str, fps: float = 15.0) -> None:
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(np.ascontiguousarray(f[:, :, ::-1]))
    writer.release()


def _expected(frames: list[np.ndarray] | np.ndarray, obs: ObsConfig, crop=None) -> np.ndarray:
    return np.stack([preprocess_frame(f, obs, crop) for f in frames])


def _store_episode(store: FrameStore, k: int) -> np.ndarray:
    s, e = store.episodes[k]
    return store.frames(np.arange(s, e))


def _no_temp_left(parent: Path) -> None:
    assert not [p.name for p in parent.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]


# -- preprocessing ---------------------------------------------------------------------------------


def test_preprocess_frame_matches_opencv_and_handles_gray_crop_and_channels() -> None:
    frame = _frames(1, 60, 80)[0]
    gray = preprocess_frame(frame, GRAY32)
    want = cv2.resize(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), (32, 32), interpolation=cv2.INTER_AREA)
    assert gray.shape == (32, 32, 1) and gray.dtype == np.uint8
    np.testing.assert_array_equal(gray[:, :, 0], want)
    rgb = preprocess_frame(frame, RGB24, crop=(8, 4, 48, 48))
    np.testing.assert_array_equal(rgb, cv2.resize(frame[4:52, 8:56], (24, 24), interpolation=cv2.INTER_AREA))
    # A gray source feeds an RGB model with the channel replicated.
    g = preprocess_frame(frame[:, :, 0], RGB24)
    assert g.shape == (24, 24, 3) and (g[..., 0] == g[..., 2]).all()
    assert parse_crop("0, 34,160,160") == (0, 34, 160, 160)
    with pytest.raises(DataError, match=r"shape \(10, 10, 4\)"):
        preprocess_frame(np.zeros((10, 10, 4), np.uint8), GRAY32)
    with pytest.raises(DataError, match="dtype float64"):
        preprocess_frame(np.zeros((10, 10, 3)), GRAY32)
    with pytest.raises(DataError, match="does not fit"):
        preprocess_frame(frame, GRAY32, crop=(50, 0, 48, 48))
    with pytest.raises(DataError, match="X,Y,W,H"):
        parse_crop("1,2,3")


def test_lossless_video_round_trips_exactly(tmp_path: Path) -> None:
    frames = _frames(12, 210, 160)
    assert write_video(tmp_path / "ep.mkv", frames, fps=15) == 12
    back = np.stack(list(read_video(tmp_path / "ep.mkv")))
    np.testing.assert_array_equal(back, frames)


# -- sources ---------------------------------------------------------------------------------------


def test_video_files_round_trip(tmp_path: Path) -> None:
    videos = tmp_path / "videos"
    videos.mkdir()
    clips = {"run2.mp4": (_frames(9, seed=1), "mp4v"), "run10.avi": (_frames(7, seed=2), "MJPG")}
    for name, (frames, fourcc) in clips.items():
        _write_cv2_video(videos / name, frames, fourcc)
    lossless = _frames(5, seed=3)
    write_video(videos / "run1.mkv", lossless, fps=15)
    store = ingest(videos, tmp_path / "store", GRAY32)
    # Natural sort: run1, run2, run10; one episode per file.
    assert store.meta["episode_names"] == ["run1.mkv", "run2.mp4", "run10.avi"]
    assert [e - s for s, e in store.episodes] == [5, 9, 7]
    np.testing.assert_array_equal(_store_episode(store, 0), _expected(lossless, GRAY32))
    for k, name in ((1, "run2.mp4"), (2, "run10.avi")):
        # Lossy codecs: the store holds exactly what OpenCV decodes, preprocessed.
        np.testing.assert_array_equal(
            _store_episode(store, k), _expected(list(read_video(videos / name)), GRAY32)
        )
    single = ingest(videos / "run2.mp4", tmp_path / "single", RGB24)
    assert single.num_frames == 9 and single.frame_shape == (24, 24, 3) and single.labels is None


def test_gif_and_frame_folders_round_trip(tmp_path: Path) -> None:
    frames = _frames(6, levels=4)
    Image.fromarray(frames[0]).save(
        tmp_path / "clip.gif",
        save_all=True,
        append_images=[Image.fromarray(f) for f in frames[1:]],
        duration=66,
    )
    store = ingest(tmp_path / "clip.gif", tmp_path / "gif_store", RGB24)
    np.testing.assert_array_equal(store.frames(np.arange(6)), _expected(frames, RGB24))

    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"frame{i * 5}.png"), f[:, :, ::-1])  # frame0, frame5, frame10, ...
    store = ingest(folder, tmp_path / "png_store", GRAY32, crop=(4, 2, 40, 36))
    assert store.meta["source_kind"] == "frames" and store.episodes == [(0, 6)]
    np.testing.assert_array_equal(store.frames(np.arange(6)), _expected(frames, GRAY32, (4, 2, 40, 36)))

    nested = tmp_path / "episodes"
    for k in range(2):
        (nested / f"ep{k}").mkdir(parents=True)
        for i, f in enumerate(frames[k * 3 : k * 3 + 3]):
            cv2.imwrite(str(nested / f"ep{k}" / f"{i}.png"), f[:, :, ::-1])
    store = ingest(nested, tmp_path / "nested_store", GRAY32)
    assert store.episodes == [(0, 3), (3, 6)]
    np.testing.assert_array_equal(store.frames(np.arange(6)), _expected(frames, GRAY32))


def test_arrays_round_trip_with_episodes_labels_floats_and_channel_first(tmp_path: Path) -> None:
    gray = _frames(10)[..., 0]
    np.save(tmp_path / "gray.npy", gray)
    store = ingest(tmp_path / "gray.npy", tmp_path / "s1", GRAY32)
    np.testing.assert_array_equal(store.frames(np.arange(10)), _expected(gray, GRAY32))

    rgb = _frames(12, seed=4)
    terminals = np.zeros(12, bool)
    terminals[[4, 11]] = True
    actions = np.arange(12) % 3
    np.savez(tmp_path / "labelled.npz", frames=rgb, terminals=terminals, actions=actions, rewards=np.ones(12))
    store = ingest(tmp_path / "labelled.npz", tmp_path / "s2", RGB24)
    assert store.episodes == [(0, 5), (5, 12)]
    np.testing.assert_array_equal(store.frames(np.arange(12)), _expected(rgb, RGB24))
    assert store.labels is not None
    want = actions.copy()
    want[[4, 11]] = -1  # no next frame inside the episode
    np.testing.assert_array_equal(store.labels["actions"], want)
    assert store.labels["rewards"].dtype == np.float32 and store.labels["terminals"][[4, 11]].all()

    floats = rgb.astype(np.float32) / 255.0
    np.save(tmp_path / "chw.npy", floats.transpose(0, 3, 1, 2))  # (T, C, H, W) floats in [0, 1]
    store = ingest(tmp_path / "chw.npy", tmp_path / "s3", RGB24)
    np.testing.assert_array_equal(store.frames(np.arange(12)), _expected(rgb, RGB24))


def _gz_save(path: Path, arr: np.ndarray) -> None:
    # Exactly how Dopamine writes its replay logs: np.save into a gzip file object.
    with gzip.GzipFile(path, "wb") as f:
        np.save(f, arr, allow_pickle=False)


def test_dqn_replay_logs_round_trip(tmp_path: Path) -> None:
    logs = tmp_path / "replay_logs"
    logs.mkdir()
    n = 30
    rng = np.random.default_rng(7)
    obs = rng.integers(0, 256, (n, 84, 84), dtype=np.uint8)
    terminal = np.zeros(n, np.uint8)
    terminal[9] = 1
    actions = rng.integers(0, 6, n).astype(np.int32)
    _gz_save(logs / "$store$_observation_ckpt.0.gz", obs)
    _gz_save(logs / "$store$_action_ckpt.0.gz", actions)
    _gz_save(logs / "$store$_reward_ckpt.0.gz", rng.normal(size=n).astype(np.float32))
    _gz_save(logs / "$store$_terminal_ckpt.0.gz", terminal)
    # The circular buffer's cursor sits at 20: frames 19 and 20 are not consecutive.
    _gz_save(logs / "add_count_ckpt.0.gz", np.array(n + 20))
    assert detect_source(logs).kind == "dqn_replay"
    released = ObsConfig(height=84, width=84, grayscale=True, frame_stack=4)
    store = ingest(logs, tmp_path / "store", released)
    assert store.episodes == [(0, 10), (10, 20), (20, 30)]
    np.testing.assert_array_equal(store.frames(np.arange(n))[..., 0], obs)
    assert store.labels is not None
    np.testing.assert_array_equal(store.labels["actions"][:9], actions[:9])
    assert (store.labels["actions"][[9, 19, 29]] == -1).all()
    np.testing.assert_array_equal(store.labels["terminals"], terminal.astype(bool))
    # Gray 84x84 into an RGB model: replicated, with a warning.
    with pytest.warns(UserWarning, match="grayscale"):
        rgb = ingest(logs, tmp_path / "rgb", RGB24)
    assert rgb.frame_shape == (24, 24, 3)


def test_frame_skip_max_pool_fps_and_cuts(tmp_path: Path) -> None:
    frames = _frames(17, 32, 32)
    write_video(tmp_path / "fast.mkv", frames, fps=60)
    store = ingest(tmp_path / "fast.mkv", tmp_path / "skip", GRAY32, frame_skip=4)
    # First frame alone (the reset), then the max of the last two of each group of four.
    want = [frames[0]] + [np.maximum(frames[k + 3], frames[k + 4]) for k in range(0, 16, 4)]
    np.testing.assert_array_equal(store.frames(np.arange(5)), _expected(want, GRAY32))
    by_fps = ingest(tmp_path / "fast.mkv", tmp_path / "fps", GRAY32, fps=15, max_pool=False)
    np.testing.assert_array_equal(by_fps.frames(np.arange(5)), _expected(frames[[0, 4, 8, 12, 16]], GRAY32))
    (tmp_path / "cuts.json").write_text(json.dumps({"fast.mkv": [6, 12]}))
    cut = ingest(tmp_path / "fast.mkv", tmp_path / "cut", GRAY32, cuts=tmp_path / "cuts.json")
    assert cut.episodes == [(0, 6), (6, 12), (12, 17)]
    np.testing.assert_array_equal(cut.frames(np.arange(17)), _expected(frames, GRAY32))


# -- reuse and atomicity ---------------------------------------------------------------------------


def test_same_source_reuses_store_and_changed_source_does_not(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", _frames(8))
    first = ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32)
    mtime = (tmp_path / "store" / "meta.json").stat().st_mtime_ns
    again = ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32)
    assert again.reused and not first.reused and again.meta["key"] == first.meta["key"]
    assert (tmp_path / "store" / "meta.json").stat().st_mtime_ns == mtime
    # Another frame stack views the same frames: still reused, and reported as asked.
    stacked = ingest(tmp_path / "a.npy", tmp_path / "store", ObsConfig(32, 32, True, frame_stack=4))
    assert stacked.reused and stacked.obs.frame_stack == 4
    np.save(tmp_path / "a.npy", _frames(8, seed=9))
    with pytest.raises(DataError, match="--overwrite"):
        ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32)
    replaced = ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32, overwrite=True)
    assert replaced.meta["key"] != first.meta["key"] and not replaced.reused


def test_open_dataset_caches_beside_the_source_and_checks_the_model(tmp_path: Path) -> None:
    folder = tmp_path / "clips"
    folder.mkdir()
    write_video(folder / "a.mkv", _frames(6), fps=15)
    store = open_dataset(folder, GRAY32)
    assert store.path.parent == folder / ".ficc_store" and store.num_frames == 6
    assert open_dataset(folder, GRAY32).reused
    # The hidden cache is not mistaken for footage, and a store dir opens directly.
    assert detect_source(folder).files == [folder / "a.mkv"]
    assert open_dataset(store.path, GRAY32).path == store.path
    with pytest.raises(DataError, match="expects 24x24 RGB"):
        open_dataset(store.path, RGB24)
    other = open_dataset(folder, RGB24, cache_dir=tmp_path / "cache")
    assert other.path.parent == tmp_path / "cache" and other.frame_shape == (24, 24, 3)


def test_failed_ingest_leaves_nothing_and_keeps_the_old_store(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(_frames(4)):
        cv2.imwrite(str(folder / f"{i}.png"), f)
    (folder / "9.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"9\.png"):
        ingest(folder, tmp_path / "store", GRAY32)
    assert not (tmp_path / "store").exists()
    _no_temp_left(tmp_path)
    (folder / "9.png").unlink()
    old = ingest(folder, tmp_path / "store", GRAY32)
    (folder / "10.png").write_bytes(b"broken")
    with pytest.raises(DataError):
        ingest(folder, tmp_path / "store", GRAY32, overwrite=True)
    assert FrameStore.open(tmp_path / "store").meta["key"] == old.meta["key"]
    _no_temp_left(tmp_path)


def test_disk_full_is_one_line_and_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ficc_zoo.data.store as store_module

    np.save(tmp_path / "a.npy", _frames(8))

    def full(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store_module.np, "save", full)
    with pytest.raises(DataError, match="disk full") as err:
        ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "store").exists()
    _no_temp_left(tmp_path)


def test_damaged_store_is_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", _frames(5))
    store = ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32)
    shard = store.path / store.meta["shards"][0]["file"]
    shard.write_bytes(shard.read_bytes()[:-10])
    with pytest.raises(DataError, match="damaged"):
        FrameStore.open(store.path)
    with pytest.raises(DataError, match="not a frame store"):
        FrameStore.open(tmp_path)


def test_shards_are_read_across_boundaries(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ficc_zoo.data.store as store_module

    monkeypatch.setattr(store_module, "_SHARD_BYTES", 3 * 32 * 32)  # three frames a shard
    frames = _frames(10)
    np.save(tmp_path / "a.npy", frames)
    store = ingest(tmp_path / "a.npy", tmp_path / "store", GRAY32)
    assert len(store.meta["shards"]) == 4
    idx = np.array([9, 0, 3, 2, 5, 8, 1])
    np.testing.assert_array_equal(store.frames(idx), _expected(frames[idx], GRAY32))
    np.testing.assert_array_equal(store.frame(4), _expected(frames[4:5], GRAY32)[0])


# -- bad input -------------------------------------------------------------------------------------


def _bad(tmp_path: Path, name: str, data: bytes | np.ndarray) -> Path:
    path = tmp_path / name
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        buf = io.BytesIO()
        np.save(buf, data)
        path.write_bytes(buf.getvalue())
    return path


@pytest.mark.parametrize(
    ("name", "data", "message"),
    [
        ("junk.mp4", b"\x00\x01garbage" * 50, "cannot open video"),
        ("empty.mkv", b"", "cannot open video"),
        ("zero.npy", np.zeros((0, 8, 8), np.uint8), "zero frames"),
        ("rgba.npy", np.zeros((3, 8, 8, 4), np.uint8), "4 channels"),
        ("nan.npy", np.full((3, 8, 8), np.nan, np.float32), "NaN"),
        ("big.npy", np.full((3, 8, 8), 200.0, np.float32), r"\[0, 1\]"),
        ("ints.npy", np.zeros((3, 8, 8), np.int32), "dtype int32"),
        ("flat.npy", np.zeros((5, 8), np.uint8), "expected frames"),
        ("notes.txt", b"hello", "not a video"),
    ],
)
def test_bad_sources_fail_with_one_line_naming_the_file(
    tmp_path: Path, name: str, data: bytes | np.ndarray, message: str
) -> None:
    path = _bad(tmp_path, name, data)
    with pytest.raises(DataError, match=message) as err:
        ingest(path, tmp_path / "store", GRAY32)
    assert name in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "store").exists()


def test_truncated_video_and_empty_folder(tmp_path: Path) -> None:
    write_video(tmp_path / "full.mkv", _frames(40), fps=15)
    data = (tmp_path / "full.mkv").read_bytes()
    (tmp_path / "cut.mkv").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"cut\.mkv is truncated"):
        ingest(tmp_path / "cut.mkv", tmp_path / "store", GRAY32)
    kept = ingest(tmp_path / "cut.mkv", tmp_path / "store", GRAY32, allow_truncated=True)
    assert 0 < kept.num_frames < 40
    (tmp_path / "nothing").mkdir()
    (tmp_path / "nothing" / "readme.md").write_text("no frames here")
    with pytest.raises(DataError, match="has no frames"):
        ingest(tmp_path / "nothing", tmp_path / "store2", GRAY32)


def test_mixed_resolutions_are_resized_with_a_warning(tmp_path: Path) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    small, large = _frames(2, 40, 48), _frames(2, 80, 96, seed=1)
    for i, f in enumerate([*small, *large]):
        cv2.imwrite(str(folder / f"{i}.png"), f[:, :, ::-1])
    with pytest.warns(UserWarning, match="mixes resolutions"):
        store = ingest(folder, tmp_path / "store", GRAY32)
    np.testing.assert_array_equal(store.frames(np.arange(4)), _expected([*small, *large], GRAY32))


def test_ingest_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ficc_zoo.cli.main import main

    write_video(tmp_path / "a.mkv", _frames(20, 60, 60), fps=60)
    args = ["ingest", str(tmp_path / "a.mkv"), "--out", str(tmp_path / "store"), "--preset", "tiny"]
    assert (
        main([*args, "--frame-skip", "4", "--crop", "2,2,56,56", "--set", "obs.height=48", "obs.width=48"])
        == 0
    )
    store = FrameStore.open(tmp_path / "store")
    assert store.num_frames == 5 and store.frame_shape == (48, 48, 1) and store.meta["crop"] == [2, 2, 56, 56]
    assert "wrote store" in capsys.readouterr().err
    assert main([*args, "--crop", "1,2"]) == 2
    assert capsys.readouterr().err.strip().startswith("error: crop '1,2' is not X,Y,W,H")
