"""Roll out an expert in a TorchRL env and store the demonstrations on disk, resumably.

Layout while collecting (``<path>.partial/``): one tensordict memmap directory per finished
episode (``episodes/ep_000007``, moved into place by a rename once fully written) and
``request.json`` (what is being collected). An interrupted run keeps the finished episodes; the
episode that was cut off is redone from its seed. When every episode is there they are
concatenated into ``<path>`` (see :mod:`awp_rl.data.storage`) in one atomic move, so an existing
dataset at ``<path>`` stays intact until the new one is complete. ``<path>.lock`` claims the path for
one collecting process. A ``<path>`` that is a symbolic link is collected through: ``.partial``,
``.lock`` and the dataset sit beside the link's target.
"""
from __future__ import annotations

import inspect
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import TensorStorage
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from awp_rl._io import _alive, atomic_write, sweep_temporaries
from awp_rl.data.storage import read_metadata, read_steps, write_steps

try:
    import fcntl
except ImportError:  # not POSIX (Windows): the lock falls back to a pid file, see _lock
    fcntl = None

__all__ = ["DatasetRequestError", "collect_demonstrations", "load_demonstrations"]

_REQUEST = "request.json"
_EPISODES = "episodes"
_NESTED = ("env_kwargs", "expert")  # request fields that are dicts, compared (and reported) key by key
# request fields stored only when given: a dataset collected without one matches a request without it
_OPTIONAL = ("expert",)


class DatasetRequestError(FileExistsError):
    """``path`` holds a dataset of another request; ``differences`` names what differs, e.g.
    ``"env_kwargs.block_angle: not set (the default) there, 'cos_sin' here"``."""

    def __init__(self, path: Path, differences: str, hint: str = "pass overwrite=True to replace it"):
        self.path, self.differences = path, differences
        super().__init__(f"{path} holds a dataset of another request ({differences}); {hint}")


def _differences(there: Mapping[str, Any], here: Mapping[str, Any]) -> str:
    """The fields of two requests that differ (``env_kwargs`` and ``expert`` field by field, seed
    lists as ranges)."""
    def flat(request):
        out = {k: v for k, v in request.items() if k not in _NESTED}
        for field in _NESTED:
            out.update({f"{field}.{k}": v for k, v in (request.get(field) or {}).items()})
        return out

    def show(value):
        if isinstance(value, list) and len(value) > 4:
            return f"[{value[0]}, ..., {value[-1]}] ({len(value)})"
        return repr(value)

    a, b = flat(there), flat(here)
    unset = "not set (the default)"  # a field left out of a request (e.g. an env option at its default)
    return "; ".join(f"{k}: {show(a[k]) if k in a else unset} there, {show(b[k]) if k in b else unset} here"
                     for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k))


def collect_demonstrations(
    env_factory: Callable[..., EnvBase],
    expert_fn: Callable[[EnvBase, TensorDictBase], torch.Tensor] | TensorDictModuleBase,
    n_episodes: int,
    path: str | os.PathLike,
    seeds: int | Sequence[int],
    progress: bool = True,
    resume: bool = True,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    max_steps: int = 1000,
    overwrite: bool = False,
    expert_kwargs: Mapping[str, Any] | None = None,
) -> TensorStorage:
    """Collect ``n_episodes`` expert episodes into a step-level dataset at ``path``.

    Episode ``i`` is rolled out from ``env.set_seed(seeds[i])`` until the env reports done or
    ``max_steps`` steps. Every step is stored with its ``("next", ...)`` entries and an int64
    ``episode`` id (``i``); pixel keys must be uint8 (``docs/data_contract.md``).

    Args:
        env_factory: builds the env, called once as ``env_factory(**env_kwargs)``.
        expert_fn: either a callable ``(env, td) -> action`` (a tensor, written under
            ``env.action_key``), or a TorchRL policy (a ``TensorDictModuleBase``) that writes
            the action into the tensordict itself. Its ``reset()``, when its class defines one
            that takes no arguments, is called before every episode (a stateful expert such as
            ``ContactExpert`` starts afresh, also when an interrupted collection redoes the
            episode it was cut off in).
        n_episodes: number of episodes.
        path: dataset directory to create.
        seeds: one seed per episode, or a first seed (episode ``i`` uses ``seeds + i``).
            Keep demonstration seeds disjoint from evaluation seeds.
        progress: show a tqdm bar over episodes.
        resume: keep the finished episodes of an interrupted run with the same request, and
            return an existing complete dataset at ``path`` made with the same request
            without collecting again. ``resume=False`` starts from scratch.
        env_kwargs: JSON-serialisable keyword arguments of ``env_factory``, saved in the
            metadata.
        max_steps: step limit per episode; an episode cut there ends with ``("next", "done")``
            (and ``("next", "truncated")``, when the env has it) set on its last step.
        overwrite: replace a dataset at ``path`` made with a different request (it is only
            replaced once the new one is complete).
        expert_kwargs: JSON-serialisable settings of ``expert_fn`` that change the demonstrations
            (e.g. the options it was built with), saved in the metadata as ``"expert"`` and part
            of the request: a dataset collected by an expert with other settings is not reused.
            Left out of the request when empty, so datasets collected without it still match.

    Returns:
        a memory-mapped :class:`~torchrl.data.TensorStorage` (see :func:`load_demonstrations`).

    Example:
        >>> storage = collect_demonstrations(make_env, lambda env, td: expert(td), 10,
        ...                                  "demos/pusht", seeds=1000)  # doctest: +SKIP
        >>> rb = TensorDictReplayBuffer(storage=storage, batch_size=64)  # doctest: +SKIP
    """
    path = Path(path)
    env_kwargs = dict(env_kwargs or {})
    if isinstance(seeds, int):
        seeds = [seeds + i for i in range(n_episodes)]
    seeds = [int(s) for s in seeds]
    if n_episodes < 1 or len(seeds) != n_episodes:
        raise ValueError(f"need n_episodes >= 1 and one seed per episode, got n_episodes={n_episodes}, {len(seeds)} seeds")
    request = {"n_episodes": n_episodes, "seeds": seeds, "env_kwargs": env_kwargs, "max_steps": max_steps}
    if expert_kwargs:  # only when given: requests (and datasets) without expert settings stay as they were
        request["expert"] = dict(expert_kwargs)
    # as it reads back from the metadata (tuples become lists); fails early on non-serialisable env kwargs
    request = json.loads(json.dumps(request))

    if path.exists():
        meta = read_metadata(path)
        # an optional field is compared also when only the dataset has it (an expert with other settings)
        there = {k: meta.get(k) for k in dict.fromkeys([*request, *_OPTIONAL]) if k in request or k in meta}
        same = there == request
        if resume and same:
            return read_steps(path)
        if not overwrite:
            if same:
                raise FileExistsError(f"{path} holds a dataset of this same request and resume=False does not "
                                      "reuse it; pass overwrite=True to collect it again, or resume=True to return it")
            raise DatasetRequestError(path, _differences(there, request))

    # a symlinked path: the lock and the partial folder go beside the real dataset (one lock, whichever
    # link a collection goes through), and the dataset is written through the link
    real = Path(os.path.realpath(path))
    lock = _lock(real)  # two collections into one path would overwrite each other's episodes
    try:
        return _collect(real, env_factory, expert_fn, n_episodes, seeds, request, progress, resume, env_kwargs,
                        max_steps)
    finally:
        lock.release()


def _read_request(file: Path) -> Any:
    """The request stored in ``file``; ``None`` when there is none, or it does not read back (cut off
    by an older version that wrote it in place, damaged): that partial folder is then not resumed."""
    try:
        return json.loads(file.read_text())
    except (OSError, ValueError):  # missing, unreadable, not UTF-8 (UnicodeDecodeError), not JSON
        return None


def _collect(path: Path, env_factory, expert_fn, n_episodes, seeds, request, progress, resume, env_kwargs,
             max_steps) -> TensorStorage:
    partial = path.with_name(f"{path.name}.partial")
    episodes_dir = partial / _EPISODES
    if partial.exists():
        if not resume or _read_request(partial / _REQUEST) != request:
            shutil.rmtree(partial)
    episodes_dir.mkdir(parents=True, exist_ok=True)
    # atomic: an interruption leaves the previous request.json or none, never a cut-off one
    text = json.dumps(request).encode("utf-8")
    atomic_write(partial / _REQUEST, lambda f: f.write(text))
    for leftover in episodes_dir.glob("*.writing"):  # the episode cut off last time
        shutil.rmtree(leftover)

    done = {i for i in range(n_episodes) if (episodes_dir / _episode_name(i)).is_dir()}
    env = env_factory(**env_kwargs)
    policy = _as_policy(env, expert_fn)
    reset = _resettable(expert_fn)
    try:
        bar = tqdm(total=n_episodes, initial=len(done), disable=not progress, desc="demonstrations", unit="ep")
        with bar:
            for i in range(n_episodes):
                if i in done:
                    continue
                if reset:  # a stateful expert forgets the last (or cut-off) episode: resumed == uninterrupted
                    expert_fn.reset()
                env.set_seed(seeds[i])
                with torch.no_grad():
                    rollout = env.rollout(max_steps, policy=policy, break_when_any_done=True, auto_reset=True)
                rollout = _check_steps(rollout, i)
                _mark_cut_end(rollout)
                writing = episodes_dir / (_episode_name(i) + ".writing")
                rollout.memmap(prefix=writing)
                os.replace(writing, episodes_dir / _episode_name(i))
                bar.update(1)
                bar.set_postfix(steps=rollout.shape[0])
    finally:
        env.close()

    episodes = [TensorDict.load_memmap(episodes_dir / _episode_name(i)) for i in range(n_episodes)]
    n_steps = sum(ep.shape[0] for ep in episodes)
    metadata = {"source": "collect_demonstrations", **request}
    storage = write_steps(path, episodes, n_steps, metadata, overwrite=True)
    del episodes
    shutil.rmtree(partial)
    return storage


def load_demonstrations(path: str | os.PathLike, in_memory: bool = False) -> TensorStorage:
    """Open a dataset made by :func:`collect_demonstrations` or a loader of :mod:`awp_rl.data.loaders`.

    Returns a memory-mapped :class:`~torchrl.data.TensorStorage`; its metadata (episode count,
    seeds, env kwargs, episode lengths) is in ``awp_rl.data.storage.read_metadata(path)``.
    ``in_memory=True`` reads it into RAM once (faster random window reads for datasets that fit).
    """
    return read_steps(path, in_memory=in_memory)


class _Lock:
    """A claim on a dataset path (:func:`_lock`); ``release()`` gives it up and removes the lock file."""

    def __init__(self, file: Path, fd: int | None = None):
        self.file, self._fd = file, fd

    def release(self) -> None:
        if self._fd is None:  # the pid-file fallback: remove the lock if it still is ours
            if _read_pid(self.file) == os.getpid():
                self.file.unlink(missing_ok=True)
            return
        try:
            # unlinked while still locked: a process that opened this file meanwhile finds, once it gets
            # the lock, that the path no longer names it, and starts over on a fresh one
            if _same_file(self.file, self._fd):
                self.file.unlink(missing_ok=True)
        finally:
            os.close(self._fd)  # releases the flock
            self._fd = None


def _busy(path: Path, lock: Path, pid: int | None) -> RuntimeError:
    who = f"process {pid}" if pid else "another process"
    return RuntimeError(f"{path} is being collected by {who} (lock {lock}); wait for it or collect into another path")


def _read_pid(file: Path) -> int | None:
    """The pid a lock file names (``None`` if none or unreadable)."""
    try:
        pid = int(file.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return pid if pid > 0 else None


def _same_file(file: Path, fd: int) -> bool:
    """Whether ``file`` (still) names the open file ``fd``."""
    try:
        a, b = os.stat(file), os.fstat(fd)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _lock(path: Path) -> _Lock:
    """Claim ``path`` for this process; refuse while another live process collects into it.

    ``<path>.lock`` holds the collector's pid (for the message). Where ``fcntl`` exists the claim
    is an exclusive ``flock`` on that file, held for the whole collection: the kernel releases it
    when the process ends, however it ends, so a lock left by a dead process is taken over, and two
    starters can never both hold it. A lock file that names another live process is respected too
    (a collector of an older awp_rl claims by the pid alone; a pid given to another process since
    makes the lock look held: remove the file). Elsewhere the pid file is the lock (see
    :func:`_lock_by_pid`).
    """
    lock = path.with_name(f"{path.name}.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        return _lock_by_pid(path, lock)
    for _ in range(100):  # a retry only when the file was removed or replaced while being locked
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except (BlockingIOError, PermissionError):  # EWOULDBLOCK (or EACCES): held by a live process
                raise _busy(path, lock, _read_pid(lock)) from None
            if not _same_file(lock, fd):  # its holder released (removed) it between our open and flock
                os.close(fd)
                continue
            # the file still names a live process: a collector of an older awp_rl, which claims by the
            # pid alone (it reads the file as a bare pid, so this one writes it so too), is respected
            pid = _read_pid(lock)
            if pid and pid != os.getpid() and _alive(pid):
                raise _busy(path, lock, pid)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return _Lock(lock, fd)
        except BaseException:
            try:
                os.close(fd)
            except OSError:  # closed above before a retry
                pass
            raise
    raise RuntimeError(f"could not claim {lock}")


def _lock_by_pid(path: Path, lock: Path) -> _Lock:
    """The claim without ``fcntl``: ``lock`` is created already holding this process's pid (written to
    a temporary file, then hard-linked into place, which fails if the lock exists), so a lock is never
    seen empty. A lock whose process is gone is moved aside to a name of this process, checked again
    there (another starter may have replaced it meanwhile) and removed; then the claim is retried."""
    me = os.getpid()
    # the temporaries of starters that were killed
    sweep_temporaries(lock.parent, re.escape(f".{lock.name}.") + r"(?P<pid>\d+)\.(?:[^.]+\.tmp|stale)")
    for _ in range(100):
        fd, tmp = tempfile.mkstemp(prefix=f".{lock.name}.{me}.", suffix=".tmp", dir=lock.parent)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(str(me))
            os.link(tmp, lock)
            return _Lock(lock)
        except FileExistsError:
            pass
        finally:
            os.unlink(tmp)
        pid = _read_pid(lock)
        if pid and pid != me and _alive(pid):
            raise _busy(path, lock, pid)
        aside = lock.with_name(f".{lock.name}.{me}.stale")
        try:
            os.replace(lock, aside)
        except FileNotFoundError:  # another starter moved it first
            continue
        pid = _read_pid(aside)
        if pid and pid != me and _alive(pid):  # a fresh lock of a live starter that replaced the stale one
            try:
                os.link(aside, lock)  # put it back
            except FileExistsError:
                pass
            os.unlink(aside)
            raise _busy(path, lock, pid)
        os.unlink(aside)
    raise RuntimeError(f"could not claim {lock}")


def _episode_name(i: int) -> str:
    return f"ep_{i:06d}"


def _as_policy(env: EnvBase, expert):
    if isinstance(expert, TensorDictModuleBase):
        return expert
    if not callable(expert):
        raise TypeError(f"expert_fn must be a callable (env, td) -> action or a TorchRL policy, got {type(expert)}")
    action_key = env.action_key

    def policy(td: TensorDictBase) -> TensorDictBase:
        action = expert(env, td)
        if isinstance(action, TensorDictBase):  # an expert that filled the td itself
            return action
        return td.set(action_key, torch.as_tensor(action, dtype=env.action_spec.dtype))

    return policy


def _resettable(expert) -> bool:
    """Whether ``expert``'s class defines a ``reset()`` that takes no arguments (a TensorDictModule
    forwards attribute lookups to the module it wraps: that ``reset`` is not the expert's)."""
    reset = getattr(type(expert), "reset", None)
    if not callable(reset):
        return False
    try:
        inspect.signature(expert.reset).bind()
    except TypeError:
        return False
    return True


def _mark_cut_end(rollout: TensorDictBase) -> None:
    """An episode cut at ``max_steps`` (its last step not done) ends with ``("next", "done")`` and, when
    the env has one, ``("next", "truncated")`` set, as the loaders mark every episode's end."""
    done = rollout.get(("next", "done"), None)
    if done is None or bool(done[-1].any()):
        return
    done[-1] = True
    truncated = rollout.get(("next", "truncated"), None)
    if truncated is not None:
        truncated[-1] = True


def _check_steps(rollout: TensorDictBase, episode: int) -> TensorDictBase:
    if rollout.ndim != 1:
        raise ValueError(f"expected a rollout of batch size [T] from an unbatched env, got {rollout.batch_size}")
    for key in rollout.keys(include_nested=True, leaves_only=True):
        name = key[-1] if isinstance(key, tuple) else key
        if name.startswith("pixels") and rollout.get(key).dtype != torch.uint8:
            raise TypeError(f"{key!r} must be stored as uint8 (data contract), got {rollout.get(key).dtype}")
    rollout = rollout.exclude("episode")
    rollout.set("episode", torch.full(rollout.shape, episode, dtype=torch.int64))
    return rollout
