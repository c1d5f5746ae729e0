"""Step-level datasets on disk: one memory-mapped TensorDict plus a JSON metadata file.

Every dataset of awp_rl (collected demonstrations, converted Diffusion Policy zarr files,
converted LeRobot datasets) is stored the same way, so the window sampler, the normalisers and
the trainers see one layout::

    <path>/
      meta.json    {"format": "awp_rl.steps", "version": 1, "n_steps", "n_episodes",
                    "episode_lengths", "keys", ...source-specific fields}
      data/        a tensordict memmap directory (``TensorDict.memmap``), batch size [n_steps]

Steps of one episode are contiguous and ordered; ``episode`` (int64, scalar per step) holds the
trajectory id, observation keys follow TorchRL's ``("next", key)`` convention and pixels are
uint8 ``[3, H, W]`` (``docs/data_contract.md``). Writes go to ``<path>.tmp-<pid>-<host>`` and are
moved into place with one ``os.replace``, so a reader never sees a half-written dataset; the
temporaries left by a writer that was killed are removed by the next write of the same path. A
``<path>`` that is a symbolic link is written through (the link stays, its target gets the data).
Readers refuse a ``meta.json`` of another ``format`` or of a ``version`` they do not read.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage

from awp_rl._io import _remove, claimed, owner, sweep_temporaries

FORMAT = "awp_rl.steps"
VERSION = 1  # the layout version write_steps writes
READ_VERSIONS = (1,)  # the layout versions read_steps / read_metadata read
META_FILE = "meta.json"
DATA_DIR = "data"


def episode_lengths(episode: torch.Tensor) -> list[int]:
    """Lengths of the runs of equal ids in a step-level ``episode`` vector (storage order).

    >>> episode_lengths(torch.tensor([0, 0, 0, 4, 4, 7]))
    [3, 2, 1]
    """
    if episode.numel() == 0:
        return []
    _, counts = torch.unique_consecutive(episode.reshape(-1), return_counts=True)
    return counts.tolist()


def shift_within_episodes(value: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """``value`` of the next step of the same episode; an episode's last step repeats itself.

    Builds ``("next", key)`` entries for datasets that store observations only once per step.

    >>> shift_within_episodes(torch.arange(5), torch.tensor([0, 0, 0, 1, 1]))
    tensor([1, 2, 2, 4, 4])
    """
    n = value.shape[0]
    nxt = torch.arange(1, n + 1).clamp_max(n - 1)
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    nxt = torch.where(last, torch.arange(n), nxt)
    return value[nxt]


def write_steps(
    path: str | os.PathLike,
    chunks,
    n_steps: int,
    metadata: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> TensorStorage:
    """Write step-level TensorDict chunks into a dataset directory, atomically.

    Args:
        path: the dataset directory to create (a symbolic link to one is written through).
        chunks: an iterable of TensorDicts with batch size ``[n]`` that concatenate (in order) to
            ``n_steps`` steps; all share the keys, dtypes and shapes of the first (a chunk that
            does not raises ``ValueError`` naming the key and the chunk's index).
        n_steps: total number of steps.
        metadata: JSON-serialisable fields added to ``meta.json`` (``format`` and ``version``
            are write_steps' own: a different value raises ``ValueError``).
        overwrite: replace an existing dataset at ``path`` (otherwise ``FileExistsError``).

    Returns:
        a :class:`~torchrl.data.TensorStorage` over the memory-mapped data (see
        :func:`read_steps`).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"dataset directory {path} exists; pass overwrite=True to replace it")
    for field, value in (("format", FORMAT), ("version", VERSION)):
        if metadata and field in metadata and metadata[field] != value:  # the readers would refuse the dataset
            raise ValueError(f"metadata sets {field}={metadata[field]!r}; write_steps writes {field} {value!r}")
    real = Path(os.path.realpath(path))  # a symlinked dataset directory is written through: the link stays
    real.parent.mkdir(parents=True, exist_ok=True)
    _sweep(real)
    tmp = real.with_name(f"{real.name}.tmp-{owner()}")
    with claimed(tmp, _old_name(real)):  # kept by the sweep of another thread of this process
        _write_steps(real, tmp, chunks, n_steps, metadata)
    return read_steps(path)


def _write_steps(real: Path, tmp: Path, chunks, n_steps: int, metadata) -> None:
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    out = None
    cursor = 0
    try:
        layout = None
        for index, chunk in enumerate(chunks):
            if out is None:
                # allocate the full [n_steps] memmap from the first chunk's layout
                layout = _layout(chunk)
                out = chunk[:1].expand(n_steps).memmap_like(prefix=tmp / DATA_DIR)
            else:
                _check_layout(chunk, layout, index)
            n = chunk.shape[0]
            if cursor + n > n_steps:
                raise ValueError(f"chunks hold more than the announced n_steps={n_steps}")
            out[cursor : cursor + n] = chunk
            cursor += n
        if out is None or cursor != n_steps:
            raise ValueError(f"chunks hold {cursor} steps, expected n_steps={n_steps} (> 0)")
        lengths = episode_lengths(out.get("episode"))
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "n_steps": n_steps,
            "n_episodes": len(lengths),
            "episode_lengths": lengths,
            "keys": [_key_str(k) for k in out.keys(include_nested=True, leaves_only=True)],
            **(dict(metadata) if metadata else {}),
        }
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1))
        del out
        _replace_dir(tmp, real)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_steps(path: str | os.PathLike, in_memory: bool = False) -> TensorStorage:
    """Open a dataset written by :func:`write_steps` as a memory-mapped TensorStorage.

    Nothing is copied into memory: indexing the storage reads the memmap files. With
    ``in_memory=True`` the data is read into RAM once (faster random window reads).

    >>> import tempfile
    >>> td = TensorDict({"episode": torch.tensor([0, 0, 1]), "action": torch.zeros(3, 2)}, [3])
    >>> path = tempfile.mkdtemp() + "/ds"
    >>> storage = write_steps(path, [td], 3)
    >>> len(storage), read_metadata(path)["n_episodes"]
    (3, 2)
    """
    path = Path(path)
    meta_file, data_dir = path / META_FILE, path / DATA_DIR
    if not meta_file.is_file():
        raise FileNotFoundError(f"{path} is not an awp_rl dataset: missing {meta_file}")
    if not (data_dir / "meta.json").is_file():
        raise FileNotFoundError(f"{path} is not an awp_rl dataset: missing memmap data in {data_dir}")
    _check_meta(json.loads(meta_file.read_text()), meta_file)
    data = TensorDict.load_memmap(data_dir)
    if in_memory:
        data = data.clone()  # plain tensors
    return TensorStorage(data)


def read_metadata(path: str | os.PathLike) -> dict:
    """The ``meta.json`` of a dataset directory (``ValueError`` for another format or version)."""
    meta_file = Path(path) / META_FILE
    if not meta_file.is_file():
        raise FileNotFoundError(f"{path} is not an awp_rl dataset: missing {meta_file}")
    return _check_meta(json.loads(meta_file.read_text()), meta_file)


def _check_meta(meta, meta_file: Path) -> dict:
    """``meta`` if it is the metadata of a dataset of a format and version this code reads."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else meta
        raise ValueError(f"{meta_file} has format {found!r}, expected {FORMAT!r}")
    if meta.get("version") not in READ_VERSIONS:
        expected = " or ".join(map(str, READ_VERSIONS))
        raise ValueError(f"{meta_file} has version {meta.get('version')!r}; this awp_rl reads version {expected}")
    return meta


def storage_data(storage) -> TensorDictBase:
    """The filled part of a TensorStorage (or replay buffer) as a TensorDict of views.

    For memory-mapped storages this is cheap: entries stay memory-mapped until indexed.
    """
    storage = getattr(storage, "storage", storage)  # a replay buffer -> its storage
    if not isinstance(storage, TensorStorage):
        raise TypeError(f"expected a torchrl TensorStorage or a replay buffer over one, got {type(storage)}")
    if len(storage) == 0:
        raise ValueError("the storage is empty")
    data = storage[:]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"expected a storage of TensorDicts, got {type(data)}")
    return data


def _layout(chunk: TensorDictBase) -> dict:
    """``{key: (dtype, per-step shape)}`` of a chunk's leaves."""
    return {
        key: (value.dtype, tuple(value.shape[1:]))
        for key, value in chunk.items(include_nested=True, leaves_only=True)
    }


def _check_layout(chunk: TensorDictBase, layout: dict, index: int) -> None:
    """Raise if ``chunk`` does not have the keys, dtypes and shapes of the first chunk."""
    have = _layout(chunk)
    for key, (dtype, shape) in layout.items():
        if key not in have:
            raise ValueError(f"chunk {index} has no key {_key_str(key)!r}, which the first chunk has")
        if have[key][0] != dtype:
            raise ValueError(
                f"chunk {index} has {_key_str(key)!r} of dtype {have[key][0]}, expected {dtype} as in the first chunk"
            )
        if have[key][1] != shape:
            raise ValueError(
                f"chunk {index} has {_key_str(key)!r} of per-step shape {list(have[key][1])}, "
                f"expected {list(shape)} as in the first chunk"
            )
    extra = [_key_str(key) for key in have if key not in layout]
    if extra:
        raise ValueError(f"chunk {index} has keys {extra} that the first chunk has not")


def _old_name(dst: Path) -> Path:
    return dst.with_name(f"{dst.name}.old-{owner()}")


def _sweep(dst: Path) -> None:
    """Remove the ``<dst>.tmp-<pid>-<host>`` / ``<dst>.old-<pid>-<host>`` left by writers that are
    gone (killed mid-write); those of a live writer stay. Only names this code writes (with the host
    tag): a ``<dst>.old-2024`` backup of the user's, or an older awp_rl's untagged temporary, is kept."""
    pattern = re.escape(dst.name) + r"\.(?:tmp|old)-(?P<pid>\d+)-(?P<host>[0-9a-f]{8})"
    sweep_temporaries(dst.parent, pattern)


def _replace_dir(src: Path, dst: Path) -> None:
    # os.replace cannot replace a non-empty directory: move the old one aside first.
    if os.path.lexists(dst):
        old = _old_name(dst)
        os.replace(dst, old)
        try:
            os.replace(src, dst)
        except BaseException:
            os.replace(old, dst)  # put the old dataset back
            raise
        _remove(old)  # a link or file unlinked, a folder removed; what is left is swept by the next write
    else:
        os.replace(src, dst)


def _key_str(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else key
