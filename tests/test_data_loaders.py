"""Loaders of public formats, tested on small files written in those layouts."""
from __future__ import annotations

import importlib.util
import io
import json
import re
import sys
import types
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch

from awp_rl.data.collect import load_demonstrations
from awp_rl.data.loaders import load_lerobot, load_pusht_zarr
from awp_rl.data.storage import read_metadata
from awp_rl.data.windows import WindowDataset

zarr = pytest.importorskip("zarr")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
Image = pytest.importorskip("PIL.Image")

ENDS = [4, 7, 12]  # three episodes of 4, 3, 5 steps


def _frames(n, h=6, w=5):
    """[n, h, w, 3] images whose pixel (0, 0) encodes the frame number."""
    img = np.zeros((n, h, w, 3), dtype=np.uint8)
    img[:, 0, 0, 0] = np.arange(n)
    img[:, :, :, 1] = 200
    return img


def _write_pusht(path, img_dtype="float32", drop=None):
    n = ENDS[-1]
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    if img_dtype == "unit_float":
        img = _frames(n).astype("float32") / 255.0
    else:
        img = _frames(n).astype(img_dtype)
    arrays = {
        "data/img": img,
        "data/state": np.stack([np.arange(n), -np.arange(n), np.ones(n), np.zeros(n), np.full(n, 0.5)], 1).astype("float32"),
        "data/action": np.stack([np.arange(n) + 0.5, np.zeros(n)], 1).astype("float32"),
        "data/keypoint": np.zeros((n, 9, 2), dtype="float32"),
        "meta/episode_ends": np.array(ENDS, dtype="int64"),
    }
    for name, value in arrays.items():
        if name != drop:
            root.create_array(name, shape=value.shape, dtype=value.dtype, chunks=(5,) + value.shape[1:])[:] = value
    return path


@pytest.mark.parametrize("img_dtype", ["float32", "uint8", "unit_float"])
def test_pusht_zarr(tmp_path, img_dtype):
    storage = load_pusht_zarr(_write_pusht(tmp_path / "pusht.zarr", img_dtype), progress=False, chunk_steps=5)
    data = storage[:]
    assert len(storage) == 12
    assert data["pixels"].dtype == torch.uint8 and data["pixels"].shape == (12, 3, 6, 5)
    assert data["pixels"][:, 0, 0, 0].tolist() == list(range(12)) and (data["pixels"][:, 1] == 200).all()
    assert data["state"].shape == (12, 2) and torch.equal(data["state"][:, 0], torch.arange(12.0))
    assert data["pusht_state"].shape == (12, 5) and data["keypoint"].shape == (12, 9, 2)
    assert torch.equal(data["action"][:, 0], torch.arange(12.0) + 0.5)
    assert data["episode"].tolist() == [0] * 4 + [1] * 3 + [2] * 5
    # ("next", ...): next step of the same episode, the last step repeats itself
    nxt = data["next", "pixels"][:, 0, 0, 0].tolist()
    assert nxt == [1, 2, 3, 3, 5, 6, 6, 8, 9, 10, 11, 11]
    assert data["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist() == [3, 6, 11]


def test_pusht_zarr_on_disk_feeds_windows(tmp_path):
    load_pusht_zarr(_write_pusht(tmp_path / "pusht.zarr"), tmp_path / "ds", progress=False, next_obs=False)
    storage = load_demonstrations(tmp_path / "ds")
    assert read_metadata(tmp_path / "ds")["n_episodes"] == 3
    assert ("next", "pixels") not in storage[:].keys(include_nested=True)
    window = WindowDataset(storage, history=2, horizon=3, future_frames=3)[3]  # last step of episode 0
    assert window["pixels"][:, 0, 0, 0].tolist() == [2, 3]
    assert window["next", "pixels"][:, 0, 0, 0].tolist() == [3, 3, 3]  # padded with the last frame
    assert window["action_is_pad"].tolist() == [False, True, True]


@pytest.mark.parametrize("missing", ["data/state", "meta/episode_ends", "data/img"])
def test_pusht_zarr_missing_key(tmp_path, missing):
    with pytest.raises(KeyError, match=missing):
        load_pusht_zarr(_write_pusht(tmp_path / "p.zarr", drop=missing), progress=False)


def test_pusht_zarr_inconsistent_episode_ends(tmp_path):
    path = _write_pusht(tmp_path / "p.zarr")
    zarr.open_group(str(path), mode="r+")["meta/episode_ends"][:] = [4, 7, 11]
    with pytest.raises(ValueError, match="episode_ends"):
        load_pusht_zarr(path, progress=False)


# ---------------------------------------------------------------------------------------------
LENGTHS = [3, 4, 2]


def _png(frame):
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def _episode_table(ep, start, length, with_images=True):
    img = _frames(start + length)[start:]
    cols = {
        "observation.state": pa.array([[float(start + i), 1.0] for i in range(length)], pa.list_(pa.float32())),
        "action": pa.array([[float(start + i) + 0.5, 0.0] for i in range(length)], pa.list_(pa.float32())),
        "episode_index": pa.array([ep] * length, pa.int64()),
        "frame_index": pa.array(range(length), pa.int64()),
        "index": pa.array(range(start, start + length), pa.int64()),
        "timestamp": pa.array([i / 10 for i in range(length)], pa.float32()),
        "task_index": pa.array([0] * length, pa.int64()),
        "next.reward": pa.array([0.1] * length, pa.float32()),
        "next.done": pa.array([i == length - 1 for i in range(length)], pa.bool_()),
    }
    if with_images:
        cols["observation.image"] = pa.array([{"bytes": _png(f), "path": None} for f in img],
                                             pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    return pa.table(cols)


def _info(version, video=False):
    features = {
        "observation.state": {"dtype": "float32", "shape": [2]},
        "action": {"dtype": "float32", "shape": [2]},
        "observation.image": {"dtype": "video" if video else "image", "shape": [6, 5, 3], "names": ["height", "width", "channel"]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "timestamp": {"dtype": "float32", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
        "next.reward": {"dtype": "float32", "shape": [1]},
        "next.done": {"dtype": "bool", "shape": [1]},
    }
    info = {"codebase_version": version, "fps": 10, "chunks_size": 1000, "features": features,
            "total_episodes": len(LENGTHS), "total_frames": sum(LENGTHS)}
    if version.startswith("v2"):
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    else:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    return info


def _write_lerobot(root, version, video=False):
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(_info(version, video)))
    starts = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]]).tolist()
    tables = [_episode_table(e, s, n, with_images=not video) for e, (s, n) in enumerate(zip(starts, LENGTHS))]
    if version.startswith("v2"):
        (root / "meta" / "episodes.jsonl").write_text(
            "\n".join(json.dumps({"episode_index": e, "tasks": ["push"], "length": n}) for e, n in enumerate(LENGTHS)))
        (root / "data" / "chunk-000").mkdir(parents=True)
        for e, table in enumerate(tables):
            pq.write_table(table, root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
    else:
        (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.table({"episode_index": list(range(len(LENGTHS))), "length": LENGTHS,
                                 "data/chunk_index": [0] * 3, "data/file_index": [0, 0, 1]}),
                       root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
        (root / "data" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.concat_tables(tables[:2]).take([6, 0, 1, 2, 3, 4, 5]),  # rows out of order
                       root / "data" / "chunk-000" / "file-000.parquet")
        pq.write_table(tables[2], root / "data" / "chunk-000" / "file-001.parquet")
    return root


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_image_dataset(tmp_path, version):
    storage = load_lerobot(_write_lerobot(tmp_path / "ds", version), tmp_path / "out", progress=False)
    data = storage[:]
    n = sum(LENGTHS)
    assert len(storage) == n and read_metadata(tmp_path / "out")["codebase_version"] == version
    assert data["pixels"].dtype == torch.uint8 and data["pixels"].shape == (n, 3, 6, 5)
    assert data["pixels"][:, 0, 0, 0].tolist() == list(range(n))
    assert torch.equal(data["state"][:, 0], torch.arange(float(n))) and data["state"].shape == (n, 2)
    assert torch.equal(data["action"][:, 0], torch.arange(float(n)) + 0.5)
    assert data["episode"].tolist() == [0] * 3 + [1] * 4 + [2] * 2 and data["episode"].dtype == torch.int64
    assert data["next", "reward"].shape == (n, 1) and data["next", "done"].dtype == torch.bool
    assert data["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist() == [2, 6, 8]
    assert data["next", "pixels"][:, 0, 0, 0].tolist() == [1, 2, 2, 4, 5, 6, 6, 8, 8]
    assert data["frame_index"].tolist() == [0, 1, 2, 0, 1, 2, 3, 0, 1]


def test_lerobot_key_map(tmp_path):
    storage = load_lerobot(_write_lerobot(tmp_path / "ds", "v2.0"), progress=False, next_obs=False,
                           key_map={"observation.state": "agent_pos", "next.reward": None})
    keys = set(storage[:].keys(include_nested=True, leaves_only=True))
    assert "agent_pos" in keys and "state" not in keys and ("next", "reward") not in keys


def test_lerobot_video_needs_av(tmp_path):
    root = _write_lerobot(tmp_path / "ds", "v2.1", video=True)
    if importlib.util.find_spec("av") is None:
        with pytest.raises(ImportError, match=r"awp_rl\[video\]"):
            load_lerobot(root, progress=False)
    else:  # with PyAV but without the mp4 files, the missing file is named
        with pytest.raises(FileNotFoundError, match="episode_000000.mp4"):
            load_lerobot(root, progress=False)


def test_lerobot_bad_layouts(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta/info.json"):
        load_lerobot(tmp_path, progress=False)
    root = _write_lerobot(tmp_path / "a", "v2.1")
    (root / "data" / "chunk-000" / "episode_000001.parquet").unlink()
    with pytest.raises(FileNotFoundError, match="episode_000001.parquet"):
        load_lerobot(root, progress=False)
    root = _write_lerobot(tmp_path / "b", "v2.1")
    (root / "meta" / "episodes.jsonl").unlink()
    with pytest.raises(FileNotFoundError, match="episodes.jsonl"):
        load_lerobot(root, progress=False)
    root = _write_lerobot(tmp_path / "c", "v3.0")
    f = root / "data" / "chunk-000" / "file-001.parquet"
    pq.write_table(pq.read_table(f).drop_columns(["episode_index"]), f)
    with pytest.raises(KeyError, match="episode_index"):
        load_lerobot(root, progress=False)
    root = _write_lerobot(tmp_path / "d", "v1.6")
    with pytest.raises(ValueError, match="codebase_version"):
        load_lerobot(root, progress=False)


def test_lerobot_second_wrist_camera_gets_its_own_key(tmp_path):
    """Only the first wrist camera maps to pixels_wrist, a second one to pixels_<name> (not over the
    first); two columns mapped to one key (e.g. through key_map) are refused."""
    root = _write_lerobot(tmp_path / "ds", "v2.1")
    cams = {"observation.images.cam_left_wrist": 20, "observation.images.cam_right_wrist": 30}
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"].update({c: {"dtype": "image", "shape": [6, 5, 3]} for c in cams})
    (root / "meta" / "info.json").write_text(json.dumps(info))
    for f in sorted((root / "data" / "chunk-000").glob("*.parquet")):
        table = pq.read_table(f)
        for cam, value in cams.items():
            png = _png(np.full((6, 5, 3), value, np.uint8))
            table = table.append_column(cam, pa.array([{"bytes": png, "path": None}] * table.num_rows,
                                                      pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
        pq.write_table(table, f)
    data = load_lerobot(root, progress=False)[:]
    assert data["pixels"][:, 0, 0, 0].tolist() == list(range(sum(LENGTHS)))
    assert (data["pixels_wrist"] == 20).all() and (data["pixels_cam_right_wrist"] == 30).all()
    assert (data["next", "pixels_cam_right_wrist"] == 30).all()
    with pytest.raises(ValueError, match=r"'observation.image' and 'observation.images.cam_left_wrist' both map to "
                                         r"the key 'pixels'"):
        load_lerobot(root, progress=False, key_map={"observation.images.cam_left_wrist": "pixels"})


# ---------------------------------------------------------------------------------------------
class _FakeVideo:
    """A stand-in for PyAV (``av.open(path)``): each file holds ``frames[path name]`` frames at 10 fps,
    with a keyframe every 4 frames; a frame's pixel (0, 0, 0) is its number in the file. Counts the
    files opened, the frames decoded and the frames converted to arrays."""

    def __init__(self, frames: dict, seek_overshoots: bool = False, shift: float = 0.0):
        self.frames, self.seek_overshoots, self.shift = frames, seek_overshoots, shift
        self.opens = self.decoded = self.converted = 0
        self.module = types.SimpleNamespace(open=self.open)

    def open(self, path):
        fake, n = self, self.frames[Path(path).name]

        class Frame:
            def __init__(self, i):
                self.i, self.pts, self.time_base = i, i * 1000 + round(fake.shift * 10000), Fraction(1, 10000)

            def to_ndarray(self, format):
                assert format == "rgb24"
                fake.converted += 1
                img = np.zeros((6, 5, 3), np.uint8)
                img[0, 0, 0] = self.i
                return img

        class Container:
            start = 0

            def __enter__(self):
                fake.opens += 1
                return self

            def __exit__(self, *exc):
                return False

            def seek(self, offset):  # microseconds; lands on the keyframe at or before (or past it)
                frame = int(offset / 1e6 * 10 + 1e-9)
                self.start = min(n, frame - frame % 4 + (4 if fake.seek_overshoots else 0))

            def decode(self, video):
                for i in range(self.start, n):
                    fake.decoded += 1
                    yield Frame(i)

        return Container()


def _write_lerobot_v3_video(root):
    """The v3.0 dataset of _write_lerobot with one mp4 holding the three episodes (data file 0: episodes
    0 and 1, file 1: episode 2)."""
    root = _write_lerobot(root, "v3.0", video=True)
    starts = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])
    k = "observation.image"
    pq.write_table(pa.table({"episode_index": [0, 1, 2], "length": LENGTHS, "data/chunk_index": [0] * 3,
                             "data/file_index": [0, 0, 1], f"videos/{k}/chunk_index": [0] * 3,
                             f"videos/{k}/file_index": [0] * 3, f"videos/{k}/from_timestamp": (starts / 10).tolist()}),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    (root / "videos" / k / "chunk-000").mkdir(parents=True)
    (root / "videos" / k / "chunk-000" / "file-000.mp4").write_bytes(b"")
    return root


@pytest.mark.parametrize("seek_overshoots", [False, True])
def test_lerobot_v3_video_decodes_each_file_once_per_data_file(tmp_path, monkeypatch, seek_overshoots):
    """A v3.0 mp4 holds many episodes: it is decoded once for all the episodes of a data file (not once
    per episode), from the keyframe before the first wanted frame to the last one, and only the picked
    frames are converted. A seek that lands past its target decodes from the start instead."""
    fake = _FakeVideo({"file-000.mp4": 20}, seek_overshoots=seek_overshoots)  # 11 frames past the data
    monkeypatch.setitem(sys.modules, "av", fake.module)
    data = load_lerobot(_write_lerobot_v3_video(tmp_path / "ds"), progress=False)[:]
    assert data["pixels"].shape == (9, 3, 6, 5) and data["pixels"][:, 0, 0, 0].tolist() == list(range(9))
    assert fake.opens == (3 if seek_overshoots else 2) and fake.converted == 9
    # data file 0 (episodes 0, 1: 0.0 … 0.6 s) decodes frames 0 … 7 (7 is past the end), data file 1
    # (episode 2: 0.7, 0.8 s) seeks to the keyframe 4 and decodes 4 … 9
    assert fake.decoded == 8 + (1 + 10 if seek_overshoots else 6)


def test_lerobot_v2_video_picks_the_nearest_frame_within_half_a_frame(tmp_path, monkeypatch):
    fake = _FakeVideo({f"episode_{e:06d}.mp4": n for e, n in enumerate(LENGTHS)}, shift=0.04)  # pts 40 ms late
    monkeypatch.setitem(sys.modules, "av", fake.module)
    root = _write_lerobot(tmp_path / "ds", "v2.1", video=True)
    for e in range(len(LENGTHS)):
        f = root / "videos" / "chunk-000" / "observation.image" / f"episode_{e:06d}.mp4"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"")
    data = load_lerobot(root, progress=False)[:]
    assert data["pixels"][:, 0, 0, 0].tolist() == data["frame_index"].tolist() == [0, 1, 2, 0, 1, 2, 3, 0, 1]
    assert fake.opens == 3


@pytest.mark.parametrize("n_frames, shift, episode, timestamp", [(6, 0.0, 1, "0.3000"), (20, 0.06, 0, "0.0000")])
def test_lerobot_video_frame_beyond_half_a_frame_is_refused(tmp_path, monkeypatch, n_frames, shift, episode, timestamp):
    """A video shorter than its timestamps (the last frame used to repeat), or frames 60 ms off at
    10 fps, raise naming the episode and the timestamp instead of taking a frame of another time."""
    fake = _FakeVideo({"file-000.mp4": n_frames}, shift=shift)
    monkeypatch.setitem(sys.modules, "av", fake.module)
    root = _write_lerobot_v3_video(tmp_path / "ds")
    with pytest.raises(ValueError, match=rf"no frame within 0.05 s .* of timestamp {timestamp} s of episode {episode}"):
        load_lerobot(root, progress=False)


def test_lerobot_key_map_nested_key_as_list(tmp_path):
    """A nested key written as a list (as YAML / JSON can only write it) is the tuple key."""
    storage = load_lerobot(_write_lerobot(tmp_path / "ds", "v2.1"), tmp_path / "out", progress=False,
                           key_map={"next.reward": ["next", "r"]})
    data = storage[:]
    assert data["next", "r"].shape == (sum(LENGTHS), 1) and ("next", "reward") not in data.keys(include_nested=True)
    assert read_metadata(tmp_path / "out")["key_map"] == {"next.reward": ["next", "r"]}


def test_lerobot_string_column_names_the_column(tmp_path):
    root = _write_lerobot(tmp_path / "ds", "v2.1")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["language_instruction"] = {"dtype": "string", "shape": [1]}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    for f in sorted((root / "data" / "chunk-000").glob("*.parquet")):
        table = pq.read_table(f)
        pq.write_table(table.append_column("language_instruction", pa.array(["push"] * table.num_rows)), f)
    with pytest.raises(ValueError, match=r"'language_instruction' holds string values.*"
                                         r"key_map=\{'language_instruction': None\}"):
        load_lerobot(root, progress=False)
    assert len(load_lerobot(root, key_map={"language_instruction": None}, progress=False)) == sum(LENGTHS)


def _write_v2_video(root):
    """The v2.1 video dataset of _write_lerobot with its (empty) mp4 files, read through _FakeVideo."""
    root = _write_lerobot(root, "v2.1", video=True)
    for e in range(len(LENGTHS)):
        f = root / "videos" / "chunk-000" / "observation.image" / f"episode_{e:06d}.mp4"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"")
    return root


@pytest.mark.parametrize("fps", ["absent", None, 0, -10, "n/a"])
def test_lerobot_video_without_a_positive_fps_is_refused(tmp_path, monkeypatch, fps):
    """Without a positive ``fps`` in info.json the half-frame check has no period: such a video
    dataset used to load with every timestamp matched to whatever frame was nearest, however far
    (the timestamps here lie 3 s past the videos); it is refused, naming info.json and fps. A dataset
    whose video features are all dropped, or with image features only, needs no fps."""
    fake = _FakeVideo({f"episode_{e:06d}.mp4": n for e, n in enumerate(LENGTHS)}, shift=-3.0)
    monkeypatch.setitem(sys.modules, "av", fake.module)
    root = _write_v2_video(tmp_path / "ds")
    info = json.loads((root / "meta" / "info.json").read_text())
    if fps == "absent":
        info.pop("fps")
    else:
        info["fps"] = fps
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"meta/info\.json: no positive 'fps' .*'observation\.image'"):
        load_lerobot(root, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists() and fake.opens == 0  # refused before anything is converted
    assert len(load_lerobot(root, progress=False, key_map={"observation.image": None})) == sum(LENGTHS)
    images = _write_lerobot(tmp_path / "images", "v2.1")
    (images / "meta" / "info.json").write_text(json.dumps({**_info("v2.1"), "fps": info.get("fps")}))
    assert len(load_lerobot(images, progress=False)) == sum(LENGTHS)


@pytest.mark.parametrize("case", ["shape", "video_field", "episode"])
def test_lerobot_malformed_data_errors_name_the_column_the_file_and_the_field(tmp_path, monkeypatch, case):
    """Three malformed layouts used to raise numpy's / Python's bare errors ("cannot reshape array of
    size 6 into shape (3,3)", KeyError: 'videos/…/from_timestamp', KeyError: 2): each names the
    culprit now."""
    monkeypatch.setitem(sys.modules, "av", _FakeVideo({"file-000.mp4": 9}).module)
    if case == "shape":  # info.json declares a shape the rows do not hold: the column, the data file, both shapes
        root = _write_lerobot(tmp_path / "ds", "v2.1")
        info = json.loads((root / "meta" / "info.json").read_text())
        info["features"]["observation.state"]["shape"] = [3]
        (root / "meta" / "info.json").write_text(json.dumps(info))
        error, match = ValueError, (r"data/chunk-000/episode_000000\.parquet: LeRobot column 'observation\.state' "
                                    r"does not hold the shape meta/info\.json declares for it: \[3\] per row, "
                                    r"but its 3 row\(s\) hold 2 value\(s\) each")
    else:
        root = _write_lerobot_v3_video(tmp_path / "ds")
        f = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        table = pq.read_table(f)
        if case == "video_field":  # v3 episode metadata without a video field: the metadata file, field, episode
            pq.write_table(table.drop_columns(["videos/observation.image/from_timestamp"]), f)
            error, match = KeyError, (r"meta/episodes/\*\.parquet has no 'videos/observation\.image/from_timestamp' "
                                      r"for episode 0 .*data/chunk-000/file-000\.parquet")
        else:  # data rows of an episode the metadata does not list: the episode, the data file, the listed ones
            pq.write_table(table.set_column(0, "episode_index", pa.array([0, 1, 7], pa.int64())), f)
            error, match = KeyError, (r"data/chunk-000/file-001\.parquet holds rows of episode 2, which "
                                      r"meta/episodes/\*\.parquet does not list \(it lists episodes 0, 1, 7\)")
    with pytest.raises(error, match=match):
        load_lerobot(root, progress=False)


@pytest.mark.parametrize("rows, held", [([[1.0, 2.0, 3.0], [4.0], [5.0, 6.0]], "1 to 3 values"),
                                        ([[1.0, 2.0, 3.0, 4.0], None], "4 value(s) each, and 1 null row(s)")])
def test_lerobot_list_rows_of_unequal_length_are_refused_even_when_their_total_fits(rows, held):
    """Three rows of 3, 1 and 2 values hold 6 = 3 x 2 values: the reshape to the declared [2] per row cut
    row 0's third value into row 1 without a word (a null row, which flatten() drops, likewise)."""
    from awp_rl.data.loaders import _column_tensor

    column = pa.chunked_array([pa.array(rows, pa.list_(pa.float32()))])
    with pytest.raises(ValueError, match=rf"column 'observation\.state' does not hold the shape .*\[2\] per row, "
                                         rf"but its {len(rows)} row\(s\) hold {re.escape(held)}"):
        _column_tensor(column, {"shape": [2]}, "observation.state")
    even = pa.chunked_array([pa.array([[1.0, 2.0], [3.0, 4.0]], pa.list_(pa.float32()))])
    assert _column_tensor(even, {"shape": [2]}, "observation.state").tolist() == [[1.0, 2.0], [3.0, 4.0]]
