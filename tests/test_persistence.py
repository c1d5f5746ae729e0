"""Persistence under interruption, concurrency and odd paths: collection requests, the collection
lock, temporaries of killed writers, symlinked targets, dataset versions."""
from __future__ import annotations

import json
import multiprocessing
import os
import pathlib

import pytest
import torch
from tensordict import TensorDict

from awp_rl._io import atomic_write
from awp_rl.data import collect as collect_mod
from awp_rl.data.collect import collect_demonstrations
from awp_rl.data.storage import read_metadata, read_steps, write_steps

from test_data_collect import CountingPixelEnv, expert

if os.name != "posix":  # forked writers and lock holders; flock
    pytest.skip("POSIX only", allow_module_level=True)

_fork = multiprocessing.get_context("fork")
# the forked children only touch files (and exit with os._exit): the fork of a threaded process is safe here
pytestmark = pytest.mark.filterwarnings("ignore:.*use of fork\\(\\) may lead to deadlocks:DeprecationWarning")


def _steps(value: float) -> TensorDict:
    return TensorDict(episode=torch.tensor([0, 0, 1]), action=torch.full((3, 2), float(value)), batch_size=[3])


def _names(folder) -> list[str]:
    return sorted(os.listdir(folder))


# ---------------------------------------------------------------------------------------------
# 1. request.json of a partial collection
# ---------------------------------------------------------------------------------------------
def test_an_interrupted_write_of_request_json_leaves_no_cut_off_file(tmp_path, monkeypatch):
    """Ctrl-C while request.json is being written (whichever way it is written: in place, or to a
    temporary renamed into place) leaves no cut-off request.json; the rerun collects the dataset."""
    path = tmp_path / "demos"
    real_write_text, real_replace = pathlib.Path.write_text, os.replace

    def write_text_cut_off(self, data, *args, **kwargs):
        if self.name == "request.json":  # an in-place write, interrupted half-way
            with open(self, "w") as f:
                f.write(data[: len(data) // 2])
            raise KeyboardInterrupt
        return real_write_text(self, data, *args, **kwargs)

    def replace_interrupted(src, dst, *args, **kwargs):
        if os.path.basename(dst) == "request.json":  # a temporary fully written, interrupted before its rename
            raise KeyboardInterrupt
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "write_text", write_text_cut_off)
    monkeypatch.setattr(os, "replace", replace_interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect_demonstrations(CountingPixelEnv, expert, 2, path, seeds=0, progress=False)
    monkeypatch.undo()
    request = tmp_path / "demos.partial" / "request.json"
    if request.exists():
        json.loads(request.read_text())  # whole, or not there at all
    assert _names(tmp_path / "demos.partial") == ["episodes"] + (["request.json"] if request.exists() else [])
    storage = collect_demonstrations(CountingPixelEnv, expert, 2, path, seeds=0, progress=False)
    assert len(storage) == 3 + 4 and _names(tmp_path) == ["demos"]


@pytest.mark.parametrize("resume", [True, False])
def test_a_request_json_that_does_not_parse_is_another_request(tmp_path, resume):
    """A request.json that does not read back (cut off by an older version, damaged) makes its partial
    folder one of another request: discarded and collected afresh, with resume=True or False alike,
    instead of a JSONDecodeError on every later run."""
    path = tmp_path / "demos"
    episodes = tmp_path / "demos.partial" / "episodes"
    (episodes / "ep_000000").mkdir(parents=True)  # not a finished episode: must not be reused
    full = json.dumps({"n_episodes": 2, "seeds": [0, 1], "env_kwargs": {}, "max_steps": 1000})
    (tmp_path / "demos.partial" / "request.json").write_text(full[: len(full) // 2])
    storage = collect_demonstrations(CountingPixelEnv, expert, 2, path, seeds=0, progress=False, resume=resume)
    assert len(storage) == 3 + 4
    assert storage[:]["episode"].tolist() == [0] * 3 + [1] * 4
    assert _names(tmp_path) == ["demos"]


# ---------------------------------------------------------------------------------------------
# 3. the collection lock
# ---------------------------------------------------------------------------------------------
def _claim_paused(path, hooked: str, ready, go, done, conn):
    """Child process: claim ``path`` with ``os.<hooked>`` paused on the lock file (after ``os.open``
    returns, or before ``os.link`` runs) until the parent says go; report the outcome; then hold."""
    real = getattr(os, hooked)

    def paused(*args, **kwargs):
        if hooked == "open":
            out = real(*args, **kwargs)
            if str(args[0]).endswith(".lock"):
                ready.set()
                go.wait(10)
            return out
        if str(args[1]).endswith(".lock"):
            ready.set()
            go.wait(10)
        return real(*args, **kwargs)

    setattr(os, hooked, paused)
    try:
        collect_mod._lock(pathlib.Path(path))
        conn.send("held")
    except RuntimeError as err:
        conn.send(f"refused: {err}")
    done.wait(10)
    os._exit(0)


def _race(tmp_path, hooked: str) -> tuple[str, str]:
    """Process A (a child) is paused inside its claim at the hooked call; process B (this one) claims
    the same path in that gap; then A goes on. Returns the outcomes of A and B."""
    path = tmp_path / "demos"
    ready, go, done = _fork.Event(), _fork.Event(), _fork.Event()
    ours, theirs = _fork.Pipe()
    child = _fork.Process(target=_claim_paused, args=(str(path), hooked, ready, go, done, theirs))
    child.start()
    try:
        assert ready.wait(10), "the child never reached the lock file"
        try:
            collect_mod._lock(path)
            b = "held"
        except RuntimeError as err:
            b = f"refused: {err}"
        go.set()
        assert ours.poll(10), "the child did not report"
        a = ours.recv()
    finally:
        go.set()
        done.set()
        child.join(10)
    return a, b


def test_a_lock_claim_racing_another_has_one_winner(tmp_path):
    """B claims while A has just created (opened) the lock file and not yet claimed it: exactly one of
    the two holds the lock, the other is refused naming the holder's pid (before the fix, B read the
    still empty file as a stale lock, removed it, and both held the path)."""
    a, b = _race(tmp_path, "open")
    assert sorted([a, b])[0] == "held" and sorted([a, b])[1].startswith("refused"), (a, b)
    refused = a if b == "held" else b
    holder = os.getpid() if b == "held" else None
    assert "being collected by process" in refused
    if holder is not None:
        assert f"process {holder} " in refused


def test_the_lock_without_fcntl_is_never_seen_empty_and_has_one_winner(tmp_path, monkeypatch):
    """Where there is no fcntl, the lock file appears (by a hard link) already holding its pid: B
    claiming while A is about to publish its lock wins, and A, which finds B's lock, is refused."""
    monkeypatch.setattr(collect_mod, "fcntl", None)
    a, b = _race(tmp_path, "link")
    assert b == "held" and a.startswith("refused") and f"process {os.getpid()} " in a, (a, b)
    lock = tmp_path / "demos.lock"
    assert lock.read_text() == str(os.getpid())
    monkeypatch.setattr(collect_mod, "_alive", lambda pid: False)  # as if this process were gone
    held = collect_mod._lock(tmp_path / "demos")  # a stale lock is taken over (own pid: a restart)
    held.release()
    assert _names(tmp_path) == []


def _hold(path, conn, done):
    lock = collect_mod._lock(pathlib.Path(path))
    conn.send(pathlib.Path(path + ".lock").read_text())
    done.wait(10)
    os._exit(0)  # killed: no release, the lock file stays


def test_a_held_lock_refuses_and_a_dead_holders_lock_is_taken_over(tmp_path):
    """While a live process holds the lock another is refused; once it died without releasing (the
    file is left), the lock is taken over."""
    path = tmp_path / "demos"
    ours, theirs = _fork.Pipe()
    done = _fork.Event()
    child = _fork.Process(target=_hold, args=(str(path), theirs, done))
    child.start()
    try:
        assert ours.poll(10)
        assert ours.recv().split()[0] == str(child.pid)
        with pytest.raises(RuntimeError, match=rf"being collected by process {child.pid} "):
            collect_demonstrations(CountingPixelEnv, expert, 1, path, seeds=0, progress=False)
    finally:
        done.set()
        child.join(10)
    lock = tmp_path / "demos.lock"
    assert lock.exists() and lock.read_text().split() == [str(child.pid)]  # a bare pid: what older code reads
    storage = collect_demonstrations(CountingPixelEnv, expert, 1, path, seeds=0, progress=False)
    assert len(storage) == 3 and not lock.exists()


def test_a_lock_naming_a_live_process_is_respected(tmp_path):
    """A collector of the code before the flock claims by its pid alone (and reads the lock file as a
    bare pid: the "<pid> flock" content written for a while made it take a live lock). Its lock, not
    flocked, still names a live process: refused."""
    path = tmp_path / "demos"
    (tmp_path / "demos.lock").write_text(str(os.getppid()))  # a live process that holds no flock
    with pytest.raises(RuntimeError, match=rf"being collected by process {os.getppid()} "):
        collect_demonstrations(CountingPixelEnv, expert, 1, path, seeds=0, progress=False)


# ---------------------------------------------------------------------------------------------
# 4. temporaries of writers that were killed
# ---------------------------------------------------------------------------------------------
def _killed_mid_write(what: str, folder: str) -> None:
    """Child process: start writing ``what`` and die mid-write as SIGKILL would (no except/finally)."""
    if what == "file":
        def write(f):
            f.write(b"half")
            os._exit(9)

        atomic_write(os.path.join(folder, "last.pt"), write)
    else:
        def chunks():
            yield _steps(1)[:2]
            os._exit(9)

        write_steps(os.path.join(folder, "demos"), chunks(), 3, overwrite=True)


def test_the_temporaries_of_killed_writers_are_removed_by_the_next_write(tmp_path):
    for what in ("file", "dataset"):
        child = _fork.Process(target=_killed_mid_write, args=(what, str(tmp_path)))
        child.start()
        child.join(30)
        assert child.exitcode == 9
    assert len(_names(tmp_path)) == 2  # the temporary of each writer
    atomic_write(tmp_path / "last.pt", lambda f: f.write(b"saved"))
    write_steps(tmp_path / "demos", [_steps(2)], 3)
    assert _names(tmp_path) == ["demos", "last.pt"]
    assert (tmp_path / "last.pt").read_bytes() == b"saved"
    assert read_steps(tmp_path / "demos")[:]["action"].unique().tolist() == [2.0]


def test_a_leftover_of_this_pid_that_this_process_is_not_writing_is_removed(tmp_path):
    """A killed run whose pid this one got (pid 1 in a container restarted after the OOM killer) left a
    temporary with this process's pid: it is not one this process is writing, so it is removed."""
    child = _fork.Process(target=_killed_mid_write, args=("file", str(tmp_path)))
    child.start()
    child.join(30)
    [leftover] = _names(tmp_path)
    assert str(child.pid) in leftover
    mine = leftover.replace(str(child.pid), str(os.getpid()), 1)
    os.rename(tmp_path / leftover, tmp_path / mine)
    atomic_write(tmp_path / "last.pt", lambda f: f.write(b"saved"))
    assert _names(tmp_path) == ["last.pt"]


def _slow_writer(what: str, folder: str, ready, go) -> None:
    if what == "file":
        def write(f):
            f.write(b"from the child")
            ready.set()
            go.wait(10)

        atomic_write(os.path.join(folder, "last.pt"), write)
    else:
        def chunks():
            yield _steps(5)[:2]
            ready.set()
            go.wait(10)
            yield _steps(5)[2:]

        write_steps(os.path.join(folder, "demos"), chunks(), 3, overwrite=True)
    os._exit(0)


@pytest.mark.parametrize("what", ["file", "dataset"])
def test_a_live_writers_temporary_is_never_removed(tmp_path, what):
    ready, go = _fork.Event(), _fork.Event()
    child = _fork.Process(target=_slow_writer, args=(what, str(tmp_path), ready, go))
    child.start()
    try:
        assert ready.wait(10)
        [temporary] = _names(tmp_path)
        if what == "file":
            atomic_write(tmp_path / "last.pt", lambda f: f.write(b"from the parent"))
        else:
            write_steps(tmp_path / "demos", [_steps(2)], 3, overwrite=True)
        assert temporary in _names(tmp_path)
    finally:
        go.set()
        child.join(30)
    assert child.exitcode == 0  # its rename found its temporary
    if what == "file":
        assert (tmp_path / "last.pt").read_bytes() == b"from the child"
    else:
        assert read_steps(tmp_path / "demos")[:]["action"].unique().tolist() == [5.0]
    assert _names(tmp_path) == ["demos" if what == "dataset" else "last.pt"]


# ---------------------------------------------------------------------------------------------
# 5. symlinked targets
# ---------------------------------------------------------------------------------------------
def test_atomic_write_writes_through_a_symlink(tmp_path):
    scratch, out = tmp_path / "scratch", tmp_path / "outputs"
    scratch.mkdir()
    out.mkdir()
    (scratch / "last.pt").write_bytes(b"old")
    os.symlink(scratch / "last.pt", out / "last.pt")
    assert atomic_write(out / "last.pt", lambda f: f.write(b"new")) == out / "last.pt"
    assert (out / "last.pt").is_symlink() and (scratch / "last.pt").read_bytes() == b"new"
    os.symlink(scratch / "best.pt", out / "best.pt")  # a dangling link: its target is created, as open() would
    atomic_write(out / "best.pt", lambda f: f.write(b"best"))
    assert (out / "best.pt").is_symlink() and (scratch / "best.pt").read_bytes() == b"best"
    assert _names(out) == ["best.pt", "last.pt"] and _names(scratch) == ["best.pt", "last.pt"]


def test_write_steps_writes_through_a_symlink_and_leaves_no_old_entry(tmp_path):
    scratch, out = tmp_path / "scratch", tmp_path / "outputs"
    scratch.mkdir()
    out.mkdir()
    write_steps(scratch / "demos", [_steps(1)], 3)
    os.symlink(scratch / "demos", out / "demos")
    storage = write_steps(out / "demos", [_steps(2)], 3, overwrite=True)
    assert storage[:]["action"].unique().tolist() == [2.0]
    assert (out / "demos").is_symlink() and _names(out) == ["demos"] and _names(scratch) == ["demos"]
    assert read_steps(scratch / "demos")[:]["action"].unique().tolist() == [2.0]
    write_steps(scratch / "plain", [_steps(1)], 3)  # no link: the old dataset is gone after an overwrite
    write_steps(scratch / "plain", [_steps(3)], 3, overwrite=True)
    assert _names(scratch) == ["demos", "plain"]


def test_collecting_into_a_symlink_collects_beside_its_target(tmp_path):
    scratch, out = tmp_path / "scratch", tmp_path / "outputs"
    scratch.mkdir()
    out.mkdir()
    collect_demonstrations(CountingPixelEnv, expert, 1, scratch / "demos", seeds=0, progress=False)
    os.symlink(scratch / "demos", out / "demos")
    storage = collect_demonstrations(CountingPixelEnv, expert, 2, out / "demos", seeds=0, progress=False,
                                     overwrite=True)
    assert len(storage) == 3 + 4 and read_metadata(scratch / "demos")["n_episodes"] == 2
    assert (out / "demos").is_symlink() and _names(out) == ["demos"] and _names(scratch) == ["demos"]


# ---------------------------------------------------------------------------------------------
# 6. dataset versions
# ---------------------------------------------------------------------------------------------
def test_a_dataset_of_another_version_is_refused(tmp_path):
    path = tmp_path / "ds"
    write_steps(path, [_steps(1)], 3)
    meta = json.loads((path / "meta.json").read_text())
    assert meta["version"] == 1 and len(read_steps(path)) == 3 and read_metadata(path)["version"] == 1
    for version in (99, None):
        if version is None:
            del meta["version"]
        else:
            meta["version"] = version
        (path / "meta.json").write_text(json.dumps(meta))
        with pytest.raises(ValueError, match=rf"has version {version}; this awp_rl reads version 1"):
            read_steps(path)
        with pytest.raises(ValueError, match=rf"has version {version}; this awp_rl reads version 1"):
            read_metadata(path)
    with pytest.raises(ValueError, match="version"):  # not reused (nor replaced) by a collection
        collect_demonstrations(CountingPixelEnv, expert, 1, path, seeds=0, progress=False)


def test_write_steps_refuses_metadata_that_would_make_an_unreadable_dataset(tmp_path):
    with pytest.raises(ValueError, match="version"):
        write_steps(tmp_path / "ds", [_steps(1)], 3, {"version": 2})
    assert _names(tmp_path) == []
    write_steps(tmp_path / "ds", [_steps(1)], 3, {"version": 1, "format": "awp_rl.steps", "source": "copy"})
    assert read_metadata(tmp_path / "ds")["source"] == "copy"


def test_a_sibling_that_only_looks_like_a_temporary_is_kept(tmp_path):
    """The sweep took ``demos.old-2024`` (a user's backup: no host tag, 2024 no live pid) for an old
    temporary and deleted it when ``demos`` was written."""
    backup = tmp_path / "demos.old-2024"
    backup.mkdir()
    (backup / "keep.txt").write_text("mine")
    (tmp_path / "demos.tmp-999999").mkdir()  # an older awp_rl's untagged temporary: kept, as that code did
    write_steps(tmp_path / "demos", [_steps(1)], 3, overwrite=True)
    assert (backup / "keep.txt").read_text() == "mine" and (tmp_path / "demos.tmp-999999").is_dir()
