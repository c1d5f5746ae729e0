"""DDP: the Trainer under ``torchrun --nproc_per_node=2`` (gloo on CPU) keeps the replicas identical.

The test launches this file as the torchrun worker (``__main__`` below): each rank builds the
same tiny policy from the builders, samples its own windows (different per rank), trains a few
steps with DDP, checkpoints, and writes its final weights; the test then compares the ranks.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

STEPS = 3


def _worker(out: Path) -> None:
    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).parent))
    from test_training import _cfg, _storage

    from awp_rl import builders as B
    from awp_rl.training import init_distributed

    info = init_distributed()
    assert info.world_size == 2, info
    cfg = _cfg(**{"train.steps": STEPS, "output_dir": str(out), "train.progress": "false"})
    storage = _storage()
    policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
    if info.rank == 1:  # a different init on rank 1: DDP must broadcast rank 0's weights
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(1.0)
    trainer = B.make_trainer(cfg, policy, storage, dist_info=info)
    first_batch = trainer.sampler.sample()["state"]
    torch.save(first_batch, out / f"batch{info.rank}.pt")
    trainer.train()
    torch.save(policy.state_dict(), out / f"rank{info.rank}.pt")
    torch.save(trainer.eval_policy.state_dict(), out / f"ema{info.rank}.pt")
    torch.distributed.destroy_process_group()


def test_two_gloo_replicas_stay_identical(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "--rdzv_backend=c10d", "--rdzv_endpoint=localhost:0", __file__, str(tmp_path)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # each rank sampled its own windows ...
    assert not torch.equal(torch.load(tmp_path / "batch0.pt"), torch.load(tmp_path / "batch1.pt"))
    # ... yet after DDP training both replicas hold the same weights (and EMA)
    for kind in ("rank", "ema"):
        a, b = torch.load(tmp_path / f"{kind}0.pt"), torch.load(tmp_path / f"{kind}1.pt")
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{kind} {k} differs between the replicas"
    # rank 0 wrote the checkpoint, with the training state of the final step
    from awp_rl.checkpoint import read_checkpoint

    payload = read_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert payload["extra"]["step"] == STEPS and payload["extra"]["trainer"]["world_size"] == 2
    assert len(payload["extra"]["trainer"]["rng"]) == 2  # every rank's RNG state, for resume
    trained = torch.load(tmp_path / "rank0.pt")
    key = next(k for k in trained if "action" in k and k.endswith("final_layer.linear.weight"))
    assert trained[key].abs().sum() > 0  # zero-initialised head: moved by training


def test_pusht_recipe_under_torchrun(tmp_path):
    """The recipe script itself under torchrun: rank 0 collects, both train with DDP, rank 0 evaluates."""
    import json

    root = Path(__file__).parents[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(root))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "--rdzv_backend=c10d", "--rdzv_endpoint=localhost:0", str(root / "recipes/pusht/main.py"), "preset=smoke",
           f"output_dir={tmp_path / 'out'}", f"results_dir={tmp_path / 'results'}",
           "baselines.diffusion_actor.enabled=false"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("| AWP |") == 1  # only rank 0 evaluates and prints
    meta = json.loads((tmp_path / "results" / "smoke.json").read_text())["meta"]
    assert meta["train"]["world_size"] == 2 and meta["train"]["steps"] == 3



def _record_draws(out: Path, info=None) -> list:
    """The flow times and modes the loss draws in 2 steps of the builders' trainer (``info``: DDP rank)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_training import _cfg, _storage

    from awp_rl import builders as B

    cfg = _cfg(**{"train.steps": 2, "output_dir": str(out), "train.progress": "false"})
    storage = _storage()
    policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
    trainer = B.make_trainer(cfg, policy, storage, dist_info=info)
    loss, draws = trainer.loss_module, []
    for name in ("sample_time", "sample_modes"):
        setattr(loss, name, lambda *args, _fn=getattr(loss, name): draws.append(_fn(*args)) or draws[-1])
    trainer.train()
    return draws


def _draws_worker(out: Path) -> None:
    torch.set_num_threads(1)
    from awp_rl.training import init_distributed

    info = init_distributed()
    torch.save(_record_draws(out, info), out / f"draws{info.rank}.pt")
    torch.save(_first_window(out, info), out / f"window{info.rank}.pt")
    torch.distributed.destroy_process_group()


def _first_window(out: Path, info=None) -> torch.Tensor:
    """A Trainer built directly with one seeded sampler on every rank (not the builders' per-rank
    seeds): the first window it samples after construction."""
    from test_training import _cfg, _storage

    from awp_rl import builders as B
    from awp_rl.training import Trainer

    cfg = _cfg(**{"train.steps": 2, "output_dir": str(out), "train.progress": "false"})
    storage = _storage()
    policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
    trainer = Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage, rank=0),
                      B.make_optimizer(cfg, policy.parameters()), steps=2, progress=False, dist_info=info)
    return trainer.sampler.sample()["state"]


def test_ranks_draw_their_own_modes_and_flow_times(tmp_path):
    """Under DDP each rank draws its own modes, flow times (and noise) and windows — the global RNG (and a
    user's sampler) were seeded alike on every rank — while rank 0 draws exactly what a single process draws."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "--rdzv_backend=c10d", "--rdzv_endpoint=localhost:0", __file__, str(tmp_path), "draws"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rank0, rank1 = torch.load(tmp_path / "draws0.pt"), torch.load(tmp_path / "draws1.pt")
    assert len(rank0) >= 4 and len(rank1) >= 4  # modes, then the times of each mode's half, per step
    assert not torch.equal(rank0[0], rank1[0])  # the first step's modes
    assert not all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(rank0, rank1))
    torch.set_num_threads(1)
    single = _record_draws(tmp_path / "single")
    assert len(single) == len(rank0) and all(torch.equal(a, b) for a, b in zip(single, rank0))
    # the sampler too, when the user's Trainer gets the same seeded sampler on every rank
    window0, window1 = torch.load(tmp_path / "window0.pt"), torch.load(tmp_path / "window1.pt")
    assert not torch.equal(window0, window1) and torch.equal(window0, _first_window(tmp_path / "single"))


def test_bare_cuda_device_takes_the_local_rank(monkeypatch):
    """init_distributed(device="cuda") under torchrun uses the GPU of LOCAL_RANK (set_device got a bare "cuda");
    a single process keeps "cuda" as given. Mocked: no GPU or process group needed."""
    import torch.distributed as dist

    from awp_rl import training as T

    calls = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls.append(torch.device(d)))
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda backend: calls.append(backend))
    monkeypatch.setattr(dist, "get_rank", lambda: 1)
    monkeypatch.setattr(dist, "get_world_size", lambda: 2)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    for device in ("cuda", "auto"):
        calls.clear()
        assert T.init_distributed(device=device).device == torch.device("cuda", 1), device
        assert calls == [torch.device("cuda", 1), "nccl"], device
    assert T.init_distributed(device="cuda:0").device == torch.device("cuda", 0)  # an explicit index is kept
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert T.init_distributed(device="cuda").device == torch.device("cuda")


def _nan_worker(out: Path) -> None:
    """Rank 1 sees a non-finite loss at step 2; every rank must stop there with FloatingPointError."""
    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).parent))
    from test_training import _cfg, _storage

    from awp_rl import builders as B
    from awp_rl.training import init_distributed

    info = init_distributed()
    cfg = _cfg(**{"train.steps": 5, "output_dir": str(out), "train.progress": "false"})
    storage = _storage()
    trainer = B.make_trainer(cfg, B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage)), storage,
                             dist_info=info)
    step = trainer._step

    def nan_on_rank_1(batch):
        loss, grad_norm, losses = step(batch)
        return (float("nan") if info.rank == 1 and trainer.step == 2 else loss), grad_norm, losses

    trainer._step = nan_on_rank_1
    try:
        trainer.train()
    except FloatingPointError as err:
        (out / f"raised{info.rank}").write_text(f"{trainer.step} {err}")
    torch.distributed.destroy_process_group()


def test_a_non_finite_loss_on_one_rank_stops_every_rank(tmp_path):
    """A NaN loss on rank 1 stops both ranks at that step with FloatingPointError (rank 0 used to go on
    and wait for rank 1 in the next step's gradient all-reduce)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "--rdzv_backend=c10d", "--rdzv_endpoint=localhost:0", __file__, str(tmp_path), "nan"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for rank in (0, 1):
        step, message = (tmp_path / f"raised{rank}").read_text().split(" ", 1)
        assert step == "2" and "on this rank or another" in message


def _recipe_worker(out: Path) -> None:
    """recipes/pusht/main.py (smoke) under torchrun, recording whether rank 0 evaluates inside the
    process group (the other ranks then wait in a barrier, bounded by the group's timeout)."""
    import runpy

    import torch.distributed as dist

    from awp_rl import builders as B

    run_evaluation = B.run_evaluation

    def recording(*args, **kwargs):
        (out / "eval_in_group").write_text(str(dist.is_initialized()))
        return run_evaluation(*args, **kwargs)

    B.run_evaluation = recording
    root = Path(__file__).parents[1]
    sys.argv = [str(root / "recipes/pusht/main.py"), "preset=smoke", f"output_dir={out / 'out'}",
                f"results_dir={out / 'results'}", "baselines.diffusion_actor.enabled=false", "dist_timeout_s=600"]
    runpy.run_path(sys.argv[0], run_name="__main__")
    (out / f"returned{os.environ['RANK']}").write_text("")


def _spawned(rank: int, init_file: str, out: str) -> None:
    import torch.distributed as dist

    from awp_rl.training import init_distributed

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    info = init_distributed()
    Path(out, f"spawned{rank}").write_text(f"{info.rank} {info.world_size} {info.is_main}")
    dist.destroy_process_group()


def _spawn_worker(out: Path) -> None:
    import torch.multiprocessing as mp

    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        os.environ.pop(name, None)
    mp.spawn(_spawned, args=(str(out / "init"), str(out)), nprocs=2)


def test_the_other_ranks_leave_before_rank_0_evaluates(tmp_path):
    """Rank 0 evaluated inside the process group while the other ranks waited in a barrier for it: an
    evaluation longer than the group's timeout (30 min on gloo; the small preset's takes ~60) killed
    the job. Now every rank leaves the group after training; rank 0 evaluates outside it."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parents[1]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "--rdzv_backend=c10d", "--rdzv_endpoint=localhost:0", __file__, str(tmp_path), "recipe"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (tmp_path / "eval_in_group").read_text() == "False"
    assert (tmp_path / "returned0").exists() and (tmp_path / "returned1").exists()
    assert (tmp_path / "results" / "smoke.json").is_file()


def test_init_distributed_reads_a_group_the_caller_initialised(tmp_path):
    """A group initialised by the caller (torch.multiprocessing.spawn, no WORLD_SIZE in the environment)
    was described as rank 0 of 1 in every process: each trained alone and wrote the checkpoint."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parents[1]))
    proc = subprocess.run([sys.executable, __file__, str(tmp_path), "spawn"], env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert [(tmp_path / f"spawned{r}").read_text() for r in (0, 1)] == ["0 2 True", "1 2 False"]


def test_init_distributed_passes_the_timeout(monkeypatch):
    import datetime

    import awp_rl.training as T

    seen = {}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setattr(T.dist, "is_initialized", lambda: bool(seen))
    monkeypatch.setattr(T.dist, "init_process_group", lambda backend, **kw: seen.update(backend=backend, **kw))
    monkeypatch.setattr(T.dist, "get_rank", lambda: 0)
    monkeypatch.setattr(T.dist, "get_world_size", lambda: 2)
    T.init_distributed(device="cpu", timeout_s=90)
    assert seen == {"backend": "gloo", "timeout": datetime.timedelta(seconds=90)}


if __name__ == "__main__":
    workers = {"draws": _draws_worker, "nan": _nan_worker, "recipe": _recipe_worker, "spawn": _spawn_worker}
    workers.get(sys.argv[2] if len(sys.argv) > 2 else "", _worker)(Path(sys.argv[1]))
