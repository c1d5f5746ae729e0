"""Convert public demonstration formats into awp_rl's step-level storage.

* :func:`load_pusht_zarr` — Diffusion Policy's PushT replay buffer (zarr): ``data/img``
  ``[N, 96, 96, 3]`` (uint8, or float in [0, 255] or [0, 1]), ``data/state`` ``[N, 5]`` (agent xy,
  block xy, block angle), ``data/action`` ``[N, 2]``, optional ``data/keypoint`` ``[N, 9, 2]``,
  ``meta/episode_ends`` (cumulative, exclusive).
* :func:`load_lerobot` — LeRobot datasets, codebase v2.x (``meta/info.json``,
  ``meta/episodes.jsonl``, ``data/chunk-XXX/episode_XXXXXX.parquet``) and v3.0
  (``meta/episodes/chunk-XXX/file-XXX.parquet``, ``data/chunk-XXX/file-XXX.parquet``).
  Image features stored in the parquet files (PNG/JPEG bytes) are decoded with Pillow; video
  features need PyAV (``pip install 'awp_rl[video]'``).

Both produce the keys of ``docs/data_contract.md``: ``pixels`` uint8 ``[3, H, W]``, ``state``,
``action``, ``episode``, plus ``("next", key)`` observations (the next step of the same episode;
an episode's last step repeats its own observation, since these datasets do not store o_T) and
``("next", "done" | "terminated" | "truncated")``. With ``out_dir`` the result is written to disk
(:mod:`awp_rl.data.storage`, reopen with :func:`~awp_rl.data.collect.load_demonstrations`);
without, it is kept in memory. ``next_obs=False`` skips the ``("next", obs)`` copies (halving the
pixel storage); :class:`~awp_rl.data.windows.WindowSampler` then reads futures from ``pixels``.
"""
from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np
import torch
from tensordict import NestedKey, TensorDict
from torchrl.data import TensorStorage
from tqdm.auto import tqdm

from awp_rl._extras import require
from awp_rl.data.storage import shift_within_episodes, write_steps

__all__ = ["load_pusht_zarr", "load_lerobot"]

PUSHT_LAYOUT = "data/img, data/state, data/action, meta/episode_ends (optional data/keypoint)"


# --------------------------------------------------------------------------------------------
# shared
# --------------------------------------------------------------------------------------------
def _finish_steps(td: TensorDict, obs_keys: Iterable[NestedKey], next_obs: bool) -> TensorDict:
    """Add ("next", obs) (shifted within episodes) and the done flags of each episode's last step."""
    episode = td.get("episode")
    n = episode.shape[0]
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    nxt = td.get("next", None)
    if nxt is None:
        nxt = TensorDict(batch_size=[n])
        td.set("next", nxt)
    if next_obs:
        for key in obs_keys:
            nxt.set(key, shift_within_episodes(td.get(key), episode))
    for flag in ("done", "truncated"):
        if flag not in nxt.keys():
            nxt.set(flag, last[:, None].clone())
    if "terminated" not in nxt.keys():
        nxt.set("terminated", torch.zeros(n, 1, dtype=torch.bool))
    return td


def _store(chunks: Iterator[TensorDict], n_steps: int, out_dir, metadata: dict, overwrite: bool) -> TensorStorage:
    if out_dir is not None:
        return write_steps(out_dir, chunks, n_steps, metadata, overwrite=overwrite)
    return TensorStorage(torch.cat(list(chunks)))


def _to_uint8_chw(img: np.ndarray, scale: float) -> torch.Tensor:
    # [N, H, W, C] -> [N, C, H, W] uint8
    x = torch.from_numpy(np.array(img))  # a writable, contiguous copy
    if x.dtype != torch.uint8:
        x = (x.float() * scale).round().clamp(0, 255).to(torch.uint8)
    return x.permute(0, 3, 1, 2).contiguous()


# --------------------------------------------------------------------------------------------
# Diffusion Policy PushT zarr
# --------------------------------------------------------------------------------------------
def load_pusht_zarr(
    path: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    *,
    image_key: str | None = "img",
    keep_keypoints: bool = True,
    next_obs: bool = True,
    chunk_steps: int = 2048,
    progress: bool = True,
    overwrite: bool = False,
) -> TensorStorage:
    """Load Diffusion Policy's PushT zarr replay buffer (e.g. ``pusht_cchi_v7_replay.zarr``).

    Keys: ``pixels`` uint8 ``[3, H, W]`` (from ``data/<image_key>``; float images in [0, 1] are
    scaled by 255, floats above 1 are taken as [0, 255]), ``state`` = agent xy (``data/state[:, :2]``),
    ``pusht_state`` = the full ``[5]`` state, ``action`` ``[2]``, ``keypoint`` ``[9, 2]`` (if
    present and ``keep_keypoints``), ``episode`` (0, 1, … from ``meta/episode_ends``).

    Args:
        path: the zarr directory (v2 or v3 format).
        out_dir: write the dataset there (memory-mapped); ``None`` keeps it in memory.
        image_key: name of the image array under ``data/``; ``None`` for low-dimensional data.
        keep_keypoints: also store ``data/keypoint``.
        next_obs: store ``("next", obs)`` copies.
        chunk_steps: steps converted at a time (whole episodes).
        progress: show a tqdm bar.
        overwrite: replace an existing ``out_dir``.
    """
    zarr = require("zarr", "the Diffusion Policy zarr loader")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no zarr store at {path}")
    root = zarr.open_group(str(path), mode="r")
    needed = ["data/state", "data/action", "meta/episode_ends"] + ([f"data/{image_key}"] if image_key else [])
    arrays = {}
    for name in needed + (["data/keypoint"] if keep_keypoints else []):
        try:
            arrays[name] = root[name]
        except KeyError:
            if name in needed:
                raise KeyError(f"{path}: missing '{name}' (Diffusion Policy PushT zarr layout: {PUSHT_LAYOUT})") from None
    ends = np.asarray(arrays["meta/episode_ends"][:], dtype=np.int64)
    n = arrays["data/action"].shape[0]
    if ends.ndim != 1 or len(ends) == 0 or (np.diff(ends) <= 0).any() or ends[0] <= 0 or ends[-1] != n:
        raise ValueError(
            f"{path}: meta/episode_ends must be increasing, cumulative and end at the number of steps ({n}); "
            f"got {ends[:5].tolist()}…{ends[-1:].tolist()}"
        )
    for name, arr in arrays.items():
        if name.startswith("data/") and arr.shape[0] != n:
            raise ValueError(f"{path}: '{name}' has {arr.shape[0]} steps, 'data/action' has {n}")
    if arrays["data/state"].shape[1:] != (5,):
        raise ValueError(f"{path}: 'data/state' must be [N, 5] (agent xy, block xy, angle), got {arrays['data/state'].shape}")

    scale = 1.0
    if image_key:
        img = arrays[f"data/{image_key}"]
        if img.ndim != 4 or img.shape[-1] != 3:
            raise ValueError(f"{path}: 'data/{image_key}' must be [N, H, W, 3], got {img.shape}")
        if np.dtype(img.dtype) != np.uint8:
            probe = np.asarray(img[: int(ends[0])])
            scale = 255.0 if float(probe.max(initial=0.0)) <= 1.0 else 1.0

    starts = np.concatenate([[0], ends[:-1]])
    episode = np.repeat(np.arange(len(ends)), ends - starts)
    obs_keys = ["state", "pusht_state"] + (["pixels"] if image_key else []) + (["keypoint"] if "data/keypoint" in arrays else [])

    def chunks() -> Iterator[TensorDict]:
        bar = tqdm(total=n, disable=not progress, desc=f"zarr {path.name}", unit="step")
        with bar:
            first_ep = 0
            while first_ep < len(ends):
                last_ep = int(np.searchsorted(ends, starts[first_ep] + chunk_steps, side="left"))
                last_ep = min(max(last_ep, first_ep), len(ends) - 1)  # whole episodes, at least one
                lo, hi = int(starts[first_ep]), int(ends[last_ep])
                state = torch.from_numpy(np.asarray(arrays["data/state"][lo:hi], dtype=np.float32))
                td = TensorDict(
                    episode=torch.from_numpy(episode[lo:hi]),
                    state=state[:, :2].contiguous(),
                    pusht_state=state,
                    action=torch.from_numpy(np.asarray(arrays["data/action"][lo:hi], dtype=np.float32)),
                    batch_size=[hi - lo],
                )
                if image_key:
                    td.set("pixels", _to_uint8_chw(np.asarray(arrays[f"data/{image_key}"][lo:hi]), scale))
                if "data/keypoint" in arrays:
                    td.set("keypoint", torch.from_numpy(np.asarray(arrays["data/keypoint"][lo:hi], dtype=np.float32)))
                yield _finish_steps(td, obs_keys, next_obs)
                bar.update(hi - lo)
                first_ep = last_ep + 1

    metadata = {"source": "diffusion_policy_zarr", "origin": str(path), "image_key": image_key, "image_scale": scale}
    return _store(chunks(), n, out_dir, metadata, overwrite)


# --------------------------------------------------------------------------------------------
# LeRobot v2 / v3
# --------------------------------------------------------------------------------------------
_BOOKKEEPING = {"episode_index": "episode", "frame_index": "frame_index", "index": "index",
                "timestamp": "timestamp", "task_index": "task_index"}


def _default_key(column: str, cameras: list[str]) -> NestedKey:
    """LeRobot column name -> awp_rl key (see :func:`load_lerobot`)."""
    if column in _BOOKKEEPING:
        return _BOOKKEEPING[column]
    if column == "observation.state":
        return "state"
    if column in cameras:
        cam = column.split(".")[-1]
        wrist = "wrist" in cam
        alike = [c for c in cameras if ("wrist" in c.split(".")[-1]) == wrist]
        if column == alike[0]:  # the first wrist camera, the first other camera
            return "pixels_wrist" if wrist else "pixels"
        return f"pixels_{cam}"
    if column.startswith("next."):
        return ("next", column[len("next."):])
    if column.startswith("observation."):
        return column[len("observation."):].replace(".", "_")
    return column.replace(".", "_")


def _plain_key_map(key_map: Mapping[str, NestedKey | None] | None) -> dict:
    """``key_map`` as it reads back from ``meta.json`` (nested keys as lists)."""
    return {str(c): (list(k) if isinstance(k, tuple) else k) for c, k in (key_map or {}).items()}


def _check_unique_keys(mapping: Mapping[str, NestedKey | None]) -> None:
    """Raise if two columns map to one key (the second would overwrite the first)."""
    columns: dict[NestedKey, str] = {}
    for column, key in mapping.items():
        if key is None:
            continue
        norm = (key,) if isinstance(key, str) else tuple(key)
        if norm in columns:
            raise ValueError(f"LeRobot columns {columns[norm]!r} and {column!r} both map to the key {key!r}; "
                             "expected one column per key (give one of them another key with key_map)")
        columns[norm] = column


def _read_episodes_meta(root: Path, version: str) -> list[dict]:
    meta = root / "meta"
    if version.startswith("v2"):
        path = meta / "episodes.jsonl"
        if not path.is_file():
            raise FileNotFoundError(f"{root}: missing {path.relative_to(root)} (LeRobot {version} layout)")
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: missing meta/episodes/chunk-*/file-*.parquet (LeRobot {version} layout)")
    pq = require("pyarrow.parquet", "the LeRobot loader")
    rows = []
    for f in files:
        rows += pq.read_table(f).to_pylist()
    return rows


def _data_files(root: Path, info: dict, version: str, episodes: list[dict]) -> list[Path]:
    if version.startswith("v2"):
        template = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
        chunk = int(info.get("chunks_size", 1000))
        files = []
        for ep in episodes:
            i = int(ep["episode_index"])
            f = root / template.format(episode_chunk=i // chunk, episode_index=i)
            if not f.is_file():
                raise FileNotFoundError(f"{root}: missing data file {f.relative_to(root)} of episode {i}")
            files.append(f)
        return files
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: missing data/chunk-*/file-*.parquet (LeRobot {version} layout)")
    return files


def _column_tensor(column, feature: dict | None, name: str = "?", source: str | None = None) -> torch.Tensor:
    pa = require("pyarrow", "the LeRobot loader")
    column = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    n = len(column)
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        import pyarrow.compute as pc

        values = column.flatten().to_numpy(zero_copy_only=False)
        shape = tuple(feature["shape"]) if feature and "shape" in feature else (-1,)
        sizes = pc.list_value_length(column)
        # rows of unequal length (or null rows, which flatten() drops) can still add up to n x shape: the
        # reshape would then cut values of one row into the next
        uneven = sizes.null_count > 0 or (n > 0 and pc.min_max(sizes)["min"] != pc.min_max(sizes)["max"])
        try:
            if uneven:
                raise ValueError
            array = values.reshape(n, *shape)
        except ValueError:
            raise ValueError(f"{source + ': ' if source else ''}LeRobot column {name!r} does not hold the shape "
                             f"meta/info.json declares for it: {list(shape)} per row, but its {n} row(s) hold "
                             f"{_row_sizes(column)} ({values.size} values in all)") from None
    else:
        array = column.to_numpy(zero_copy_only=False)
    if array.dtype.kind in "OUSV":  # strings, bytes, structs: no tensor of these
        raise ValueError(f"LeRobot column {name!r} holds {column.type} values, not numbers; drop it with "
                         f"key_map={{{name!r}: None}}")
    tensor = torch.from_numpy(np.array(array))  # a writable copy (arrow buffers are read-only)
    if tensor.dtype == torch.float64:
        tensor = tensor.float()
    return tensor


def _row_sizes(column) -> str:
    """How many values the rows of a list column hold, in words (``"2 values each"``, ``"1 to 3 values"``)."""
    import pyarrow.compute as pc

    lengths = pc.list_value_length(column)
    nulls = f", and {lengths.null_count} null row(s)" if lengths.null_count else ""
    sizes = lengths.drop_null().to_numpy(zero_copy_only=False)
    if len(sizes) == 0:
        return "no values" + nulls
    lo, hi = int(np.min(sizes)), int(np.max(sizes))
    return (f"{lo} value(s) each" if lo == hi else f"{lo} to {hi} values") + nulls


def _positive_fps(info: dict):
    """``info.json``'s ``fps`` as a positive finite float, or ``None`` when it has none."""
    try:
        fps = float(info.get("fps"))
    except (TypeError, ValueError):
        return None
    return fps if math.isfinite(fps) and fps > 0 else None


def _decode_images(column, name: str) -> torch.Tensor:
    Image = require("PIL.Image", f"decoding the LeRobot image feature '{name}'")
    frames = []
    for item in column.to_pylist():
        raw = item.get("bytes") if isinstance(item, dict) else item
        if raw is None:
            raise ValueError(f"LeRobot image feature '{name}' has a frame without embedded bytes ({item!r}); "
                             "only images stored inside the parquet files are supported")
        frames.append(np.asarray(Image.open(io.BytesIO(raw)).convert("RGB")))
    return _to_uint8_chw(np.stack(frames), 1.0)


def _decode_videos(root: Path, info: dict, version: str, key: str, table, episodes: dict[int, dict],
                   source: str = "the data file") -> torch.Tensor:
    """The frames of the video feature ``key`` at the rows of ``table`` (``[N, 3, H, W]`` uint8).

    Each video file is decoded once for all the rows it holds (a v3.0 file holds many episodes),
    from the keyframe before its first wanted time to its last; a row gets the frame nearest to its
    timestamp, which must lie within half a frame period (``1 / (2·fps)``, ``fps`` of ``info.json``,
    which must be positive). ``source`` names the data file of ``table`` in error messages.
    """
    fps = info.get("fps")
    if _positive_fps(info) is None:
        raise ValueError(f"{root}: meta/info.json has no positive 'fps' ({fps!r}), needed to match the frames of "
                         f"the video feature '{key}' to the timestamps")
    av = require("av", f"decoding the LeRobot video feature '{key}' (or convert the dataset to image features)")
    template = info.get("video_path")
    if template is None:
        raise KeyError(f"{root}: meta/info.json has no 'video_path' for the video feature '{key}'")
    ep_col = table.column("episode_index").to_numpy()
    ts_col = table.column("timestamp").to_numpy()
    tol = 0.5 / float(fps)
    episodes_file = "meta/episodes.jsonl" if version.startswith("v2") else "meta/episodes/*.parquet"
    fields = [f"videos/{key}/{field}" for field in ("chunk_index", "file_index", "from_timestamp")]
    wanted = np.zeros(len(ep_col), dtype=np.float64)  # the time of each row in its video file
    rows_of_file: dict[Path, list[np.ndarray]] = {}
    for i in np.unique(ep_col):
        if int(i) not in episodes:
            raise KeyError(f"{root}: {source} holds rows of episode {int(i)}, which {episodes_file} does not list "
                           f"(it lists episodes {_index_list(episodes)})")
        meta = episodes[int(i)]
        if version.startswith("v2"):
            chunk = int(i) // int(info.get("chunks_size", 1000))
            f = root / template.format(episode_chunk=chunk, video_key=key, episode_index=int(i))
            offset = 0.0
        else:
            missing = [field for field in fields if meta.get(field) is None]
            if missing:
                raise KeyError(f"{root}: {episodes_file} has no {', '.join(repr(m) for m in missing)} for episode "
                               f"{int(i)} (needed to find its frames of the video feature '{key}'; its rows are in "
                               f"{source})")
            f = root / template.format(video_key=key, chunk_index=int(meta[fields[0]]),
                                       file_index=int(meta[fields[1]]))
            offset = float(meta[fields[2]])
        if not f.is_file():
            raise FileNotFoundError(f"{root}: missing video file {f.relative_to(root)} of episode {int(i)}")
        rows = np.flatnonzero(ep_col == i)
        wanted[rows] = ts_col[rows] + offset
        rows_of_file.setdefault(f, []).append(rows)
    frames: list = [None] * len(ep_col)
    for f, groups in rows_of_file.items():
        rows = np.concatenate(groups)
        picked, distance = _frames_near(av, f, wanted[rows], tol)
        far = np.flatnonzero(~(distance <= tol))
        if len(far):
            r = rows[far[0]]
            nearest = (f"the nearest is {distance[far[0]]:.4g} s away" if np.isfinite(distance[far[0]])
                       else "none was decoded near it")
            raise ValueError(
                f"{root}: video {f.relative_to(root)} ('{key}') has no frame within {tol:.4g} s (half a frame at "
                f"{fps} fps) of timestamp {float(ts_col[r]):.4f} s of episode {int(ep_col[r])} ({nearest}; "
                f"{len(far)} timestamp(s) of this file in all)")
        for r, frame in zip(rows.tolist(), picked):
            frames[r] = frame
    return _to_uint8_chw(np.stack(frames), 1.0)


def _index_list(episodes: Mapping[int, dict], most: int = 8) -> str:
    """The first ``most`` episode indices of ``episodes``, in words (``"0, 1, 7"``, ``"0, 1, … (20 in all)"``)."""
    ids = sorted(episodes)
    shown = ", ".join(map(str, ids[:most]))
    return shown + (f", … ({len(ids)} in all)" if len(ids) > most else "") if ids else "none"


def _frames_near(av, path: Path, times: np.ndarray, tol: float) -> tuple[list, np.ndarray]:
    """Decode ``path`` once: the frame nearest to each of ``times`` (seconds) among those within
    ``tol`` of it (the first of equally near ones), and its distance (``inf``: none within ``tol``).

    Only those frames are converted and kept. Decoding starts at the keyframe before
    ``min(times) - tol`` (from the beginning if the seek lands past it) and stops after
    ``max(times) + tol``.
    """
    order = np.argsort(times, kind="stable")
    sorted_t = times[order]
    best = np.full(len(times), np.inf)
    which = np.full(len(times), -1)
    kept: list = []
    first, stop = float(sorted_t[0]) - tol, float(sorted_t[-1]) + tol

    def scan(seek_to: float | None) -> bool:
        with av.open(str(path)) as container:
            if seek_to is not None:
                container.seek(int(seek_to * 1_000_000))  # AV_TIME_BASE units; the keyframe at or before
            for n, frame in enumerate(container.decode(video=0)):
                t = float(frame.pts * frame.time_base)
                if n == 0 and seek_to is not None and t > seek_to:
                    return False  # landed past the start: frames before it could be missing
                if t > stop:
                    break
                lo = int(np.searchsorted(sorted_t, t - tol, side="left"))
                hi = int(np.searchsorted(sorted_t, t + tol, side="right"))
                if lo == hi:
                    continue
                d = np.abs(sorted_t[lo:hi] - t)
                better = d < best[lo:hi]
                if better.any():
                    kept.append(frame.to_ndarray(format="rgb24"))
                    idx = np.arange(lo, hi)[better]
                    best[idx], which[idx] = d[better], len(kept) - 1
        return True

    if not (first > 0 and scan(first)):
        scan(None)
    picked: list = [None] * len(times)
    distance = np.full(len(times), np.inf)
    for j, i in enumerate(order.tolist()):
        distance[i] = best[j]
        if which[j] >= 0:
            picked[i] = kept[which[j]]
    return picked, distance


def load_lerobot(
    root: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    *,
    key_map: Mapping[str, NestedKey | None] | None = None,
    next_obs: bool = True,
    progress: bool = True,
    overwrite: bool = False,
) -> TensorStorage:
    """Load a LeRobot dataset directory (codebase v2.0/v2.1/v3.0) into step-level storage.

    Column → key (override any with ``key_map``; map a column to ``None`` to drop it):
    ``observation.state`` → ``state``; ``action`` → ``action``; ``episode_index`` → ``episode``;
    camera features (``dtype`` image/video, e.g. ``observation.image``,
    ``observation.images.top``) → ``pixels`` (first camera), ``pixels_wrist`` (the first camera
    named ``*wrist*``), ``pixels_<name>`` (others), as uint8 ``[3, H, W]``; ``next.reward`` /
    ``next.done`` / ``next.success`` → ``("next", ...)``; other ``observation.x`` → ``x``;
    ``frame_index``, ``index``, ``timestamp``, ``task_index`` are kept. A video feature's step takes
    the frame nearest to its timestamp; none within half a frame period (``1 / (2·fps)``) raises
    ``ValueError``. Nested keys may be given as lists (``["next", "reward"]``, as YAML writes them).

    Args:
        root: the dataset directory (holding ``meta/info.json``).
        out_dir: write the dataset there (memory-mapped); ``None`` keeps it in memory.
        key_map: column → key overrides.
        next_obs: store ``("next", obs)`` copies of the observation keys.
        progress: show a tqdm bar over data files.
        overwrite: replace an existing ``out_dir``.
    """
    pq = require("pyarrow.parquet", "the LeRobot loader")
    root = Path(root)
    info_file = root / "meta" / "info.json"
    if not info_file.is_file():
        raise FileNotFoundError(f"{root}: missing meta/info.json (not a LeRobot dataset directory)")
    info = json.loads(info_file.read_text())
    version = str(info.get("codebase_version", ""))
    if not (version.startswith("v2") or version.startswith("v3")):
        raise ValueError(f"{info_file}: unsupported codebase_version {version!r} (expected v2.x or v3.0)")
    features = info.get("features")
    if not isinstance(features, dict):
        raise KeyError(f"{info_file}: missing 'features'")
    cameras = [name for name, f in features.items() if f.get("dtype") in ("image", "video")]
    episodes = _read_episodes_meta(root, version)
    files = _data_files(root, info, version, episodes)
    by_index = {int(ep["episode_index"]): ep for ep in episodes}
    n_steps = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    expected = sum(int(ep["length"]) for ep in episodes if "length" in ep)
    if expected and expected != n_steps:
        raise ValueError(f"{root}: episode metadata lists {expected} frames, the data files hold {n_steps}")

    # a nested key written as a list (the only way in YAML / JSON) is a tuple key
    key_map = {c: (tuple(k) if isinstance(k, list) else k) for c, k in (key_map or {}).items()}
    mapping = {c: _default_key(c, cameras) for c in features}
    mapping.update(key_map)
    _check_unique_keys(mapping)
    videos = [c for c in cameras if features[c].get("dtype") == "video" and mapping.get(c) is not None]
    if videos and _positive_fps(info) is None:  # refused before anything is converted
        raise ValueError(f"{info_file}: no positive 'fps' ({info.get('fps')!r}), needed to match the frames of "
                         f"the video feature(s) {videos} to the timestamps (a frame must lie within half a frame "
                         "period of its step's timestamp)")
    required = ["episode_index", "frame_index", "index", "timestamp", "action"]
    obs_keys = [k for c, k in mapping.items() if k is not None and (c.startswith("observation.") or c in cameras)]
    seen: set[int] = set()

    def chunks() -> Iterator[TensorDict]:
        for f in tqdm(files, disable=not progress, desc=f"lerobot {root.name}", unit="file"):
            table = pq.read_table(f)
            missing = [c for c in required if c not in table.column_names]
            if missing:
                raise KeyError(f"{f.relative_to(root)}: missing column(s) {missing} (LeRobot layout needs {required})")
            table = table.sort_by("index")
            ep = table.column("episode_index").to_numpy()
            here = set(np.unique(ep).tolist())
            if here & seen:
                raise ValueError(f"{f.relative_to(root)}: episodes {sorted(here & seen)} continue across data files")
            seen.update(here)
            if (np.diff(ep) < 0).any():
                raise ValueError(f"{f.relative_to(root)}: frames of an episode are not contiguous in 'index' order")
            td = TensorDict(batch_size=[table.num_rows])
            for column in table.column_names:
                key = mapping.get(column, _default_key(column, cameras))
                if key is None:
                    continue
                feature = features.get(column, {})
                if feature.get("dtype") == "image":
                    value = _decode_images(table.column(column), column)
                else:
                    value = _column_tensor(table.column(column), feature, column, str(f.relative_to(root)))
                    if isinstance(key, tuple) and key[0] == "next" and value.ndim == 1:
                        value = value[:, None]  # per-step reward / done / success as [1]
                td.set(key, value)
            for column in cameras:
                if features[column].get("dtype") == "video" and mapping.get(column) is not None:
                    td.set(mapping[column], _decode_videos(root, info, version, column, table, by_index,
                                                           str(f.relative_to(root))))
            for key in ("episode", "frame_index", "index"):
                if key in td.keys():
                    td.set(key, td.get(key).to(torch.int64))
            yield _finish_steps(td, [k for k in obs_keys if k in td.keys(include_nested=True)], next_obs)

    metadata = {"source": "lerobot", "origin": str(root), "codebase_version": version, "fps": info.get("fps"),
                "key_map": _plain_key_map(key_map), "next_obs": bool(next_obs)}
    return _store(chunks(), n_steps, out_dir, metadata, overwrite)
