"""Offline training of AWP: an explicit loop over window batches (and the tokenizer's own training).

One step of :class:`Trainer` (paper §Implementation, "offline training")::

    batch = sampler.sample()                       # [B] windows: history, action chunk, futures
    with autocast(bf16, optional):  loss = Σ AWPLoss(batch)["loss_*"]   # p_a L1 + (1 - p_a) L2
    loss.backward();  clip_grad_norm_(grad_clip);  AdamW.step();  schedule.step()
    ema.update_parameters(policy)                  # the EMA copy is the policy that is evaluated

The schedule is the paper's: constant lr, then a linear decay to 1 % of it
(:class:`~awp_rl.builders.ConstantThenLinear`). Checkpoints (:mod:`awp_rl.checkpoint`, written
atomically) hold the EMA weights as the policy and, under ``extra["trainer"]``, everything a resumed
run needs to continue exactly where it stopped: raw weights, optimiser, schedule, EMA, the step and
the RNG states of every process. Under ``torchrun --nproc_per_node=N`` the loss module runs inside
:class:`~torch.nn.parallel.DistributedDataParallel` (gloo on CPU, nccl on GPU): gradients are
averaged, every replica keeps identical weights, and each process samples its own windows
(``train.batch_size`` is per process) and its own modes, flow times and noise (ranks > 0 reseed
the global RNG, and a loss generator, from their rank; rank 0 keeps the stream of a single-process
run). Only rank 0 logs and writes checkpoints.
"""
from __future__ import annotations

import csv
import math
import os
import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch
import torch.distributed as dist
from torch import nn
from torch.optim.swa_utils import AveragedModel
from tqdm.auto import tqdm

from awp_rl._checks import refuse_other_state_layout
from awp_rl.checkpoint import atomic_torch_save, load_checkpoint, read_checkpoint, save_checkpoint, tree_crc32

__all__ = ["DistInfo", "init_distributed", "Trainer", "TrainSummary", "ema_with_warmup", "train_tokenizer",
           "fit_tokenizer", "require_training_steps", "make_logger", "truncate_csv_logs", "LAST_CHECKPOINT"]

LAST_CHECKPOINT = "last.pt"


# ------------------------------------------------------------------------------------ distributed
@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size`` (1 without torchrun), its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(backend: str | None = None, device: str | None = None,
                     timeout_s: float | None = None) -> DistInfo:
    """Join the process group that ``torchrun`` describes in the environment (``WORLD_SIZE`` > 1),
    or describe the one the caller already initialised (``torch.multiprocessing.spawn`` +
    ``init_process_group(rank=..., world_size=...)``, no ``WORLD_SIZE`` needed).

    Without torchrun (or with one process) nothing is initialised. The backend defaults to
    ``nccl`` when CUDA is available and ``gloo`` otherwise; each process takes the GPU of its
    ``LOCAL_RANK`` (also for ``device="cuda"`` without an index; an explicit ``cuda:<i>`` is kept).
    ``timeout_s``: how long a collective (a barrier) waits for the other ranks (torch's default:
    30 min for gloo, 10 for nccl) — the recipes' other ranks wait there while rank 0 collects the
    demonstrations or trains the tokenizer.

    >>> init_distributed().world_size  # a plain python process
    1
    """
    if dist.is_available() and dist.is_initialized():
        world = dist.get_world_size()
    else:
        world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() and device != "cpu"
    dev = torch.device(device) if device not in (None, "auto") else (
        torch.device("cuda", local_rank) if use_cuda else torch.device("cpu"))
    if world > 1 and dev.type == "cuda" and dev.index is None:  # a bare "cuda": this process' GPU
        dev = torch.device("cuda", local_rank)
    if world <= 1:
        return DistInfo(device=dev)
    if not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        import datetime

        kwargs = {} if timeout_s is None else {"timeout": datetime.timedelta(seconds=float(timeout_s))}
        dist.init_process_group(backend or ("nccl" if dev.type == "cuda" else "gloo"), **kwargs)
    return DistInfo(dist.get_rank(), dist.get_world_size(), local_rank, dev)


# -------------------------------------------------------------------------------------------- EMA
def ema_with_warmup(decay: float):
    """A ``multi_avg_fn`` for :class:`~torch.optim.swa_utils.AveragedModel`: EMA whose decay ramps
    up as ``min(decay, (1 + n) / (10 + n))`` (n = updates so far), so early weights fade quickly.

    >>> import torch
    >>> avg, cur = [torch.zeros(1)], [torch.ones(1)]
    >>> ema_with_warmup(0.99)(avg, cur, torch.tensor(0)); round(avg[0].item(), 3)
    0.9
    """
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"EMA decay must be in [0, 1), got {decay}")

    def update(averaged: Sequence[torch.Tensor], current: Sequence[torch.Tensor], num_averaged) -> None:
        n = float(num_averaged)
        d = min(decay, (1.0 + n) / (10.0 + n))
        torch._foreach_lerp_(list(averaged), list(current), 1.0 - d)

    return update


class _TotalLoss(nn.Module):
    """The loss module's ``loss_*`` entries summed: what DDP wraps (its forward is the loss)."""

    def __init__(self, loss_module: nn.Module):
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch):
        losses = self.loss_module(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        return total, losses.detach()


def _bf16_context(enabled: bool, device: torch.device):
    if not enabled:
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


# ---------------------------------------------------------------------------------------- trainer
@dataclass
class TrainSummary:
    """What :meth:`Trainer.train` returns: ``history`` holds ``(step, mean loss)`` per log interval."""

    steps: int
    start_step: int
    seconds: float
    samples_per_second: float
    final_loss: float
    history: list[tuple[int, float]] = field(default_factory=list)


class Trainer:
    """Offline trainer of an :class:`~awp_rl.modules.AdaWorldPolicy` with :class:`~awp_rl.objectives.AWPLoss`.

    Args:
        policy: the policy (its trainable parameters are those of ``optimizer``).
        loss_module: the loss (e.g. from :func:`awp_rl.builders.make_loss`).
        sampler: anything with ``sample() -> TensorDict`` of windows (:class:`~awp_rl.data.WindowSampler`).
        optimizer: e.g. :func:`awp_rl.builders.make_optimizer`.

    Keyword Args:
        steps: total optimisation steps (a resumed run continues up to this).
        scheduler: an lr scheduler stepped once per step (e.g. :func:`awp_rl.builders.make_scheduler`).
        grad_clip: max global gradient norm (``None`` or 0: no clipping; negative is refused).
        ema_decay: EMA decay (with warm-up, :func:`ema_with_warmup`); ``None`` disables the EMA.
        bf16: run the forward pass under ``torch.autocast(dtype=bfloat16)`` (on CPUs with AMX,
            faster for the larger presets; slower for ``tiny``, whose matmuls are too small).
        compile: run the policy's blocks through :func:`torch.compile`
            (:meth:`~awp_rl.modules.AdaWorldPolicy.compile_blocks`, static shapes; the EMA copy
            stays eager). The loss must keep the batch layout fixed: an ``AWPLoss`` that mixes
            the modes needs ``mode_split="exact"``.
        log_every: log the mean loss, lr, grad norm and samples/s every this many steps.
        checkpoint_every: write ``checkpoint_dir/last.pt`` every this many steps (0: only at the end).
        checkpoint_dir: where checkpoints go (``None``: never written).
        logger: a ``torchrl.record.loggers`` logger (or ``None``).
        progress: show a tqdm bar (rank 0).
        dist_info: from :func:`init_distributed`; DDP is used when ``world_size > 1``.
        checkpoint_extra: saved in every checkpoint under ``extra`` (e.g. the recipe config).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
        >>> from awp_rl.objectives.awp_loss import AWPLoss
        >>> policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8))
        >>> batch = TensorDict({"pixels": torch.randint(0, 255, (4, 2, 3, 32, 32), dtype=torch.uint8),
        ...                     ("next", "pixels"): torch.randint(0, 255, (4, 2, 3, 32, 32), dtype=torch.uint8),
        ...                     "state": torch.randn(4, 2, 2), "action": torch.randn(4, 8, 2)}, batch_size=[4])
        >>> class Fixed:
        ...     def sample(self): return batch
        >>> trainer = Trainer(policy, AWPLoss(policy), Fixed(),
        ...                   torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-3),
        ...                   steps=3, progress=False)
        >>> trainer.train().steps
        3
    """

    def __init__(self, policy, loss_module, sampler, optimizer, *, steps: int, scheduler=None,
                 grad_clip: float | None = 1.0, ema_decay: float | None = 0.999, bf16: bool = False,
                 log_every: int = 10, checkpoint_every: int = 0, checkpoint_dir: str | os.PathLike | None = None,
                 logger=None, progress: bool = True, dist_info: DistInfo | None = None,
                 checkpoint_extra: dict | None = None, compile: bool = False) -> None:
        if int(steps) < 0:
            raise ValueError(f"Trainer: steps must be >= 0, got {steps}")
        if int(log_every) < 1:
            raise ValueError(f"Trainer: log_every must be >= 1, got {log_every}")
        if int(checkpoint_every) < 0:
            raise ValueError(f"Trainer: checkpoint_every must be >= 0, got {checkpoint_every}")
        if grad_clip is not None and not float(grad_clip) >= 0:  # also NaN; a negative norm flips the gradients
            raise ValueError(f"Trainer: grad_clip must be >= 0 (None or 0: no clipping), got {grad_clip}")
        if compile:
            split = getattr(loss_module, "mode_split", "exact")
            p_action = getattr(loss_module, "p_action", 1.0)
            if split != "exact" and 0.0 < p_action < 1.0:
                raise ValueError(f"Trainer(compile=True): the loss splits the batch with mode_split={split!r}, so "
                                 "the mode-I/II halves change size every step and each size recompiles; use "
                                 "AWPLoss(mode_split='exact') (recipes: loss.mode_split=exact)")
            if not hasattr(policy, "compile_blocks"):
                raise TypeError(f"Trainer(compile=True) needs an AdaWorldPolicy, got {type(policy).__name__}")
        self.policy = policy
        self.loss_module = loss_module
        self.sampler = sampler
        self.optimizer = optimizer
        self.scheduler = scheduler
        self.steps = int(steps)
        self.grad_clip = float(grad_clip) if grad_clip else None
        self.bf16 = bool(bf16)
        self.log_every = int(log_every)
        self.checkpoint_every = int(checkpoint_every)
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.logger = logger
        self.progress = progress
        # without dist_info: the policy's device (bf16 autocast follows it; a CUDA policy is not a CPU run)
        self.dist = dist_info or DistInfo(device=next((p.device for p in policy.parameters()), torch.device("cpu")))
        if self.bf16 and self.dist.device.type == "cpu":
            from awp_rl._checks import warn_slow_bf16

            warn_slow_bf16("Trainer(bf16=True) (train.bf16)")
        self.checkpoint_extra = dict(checkpoint_extra or {})
        self.step = 0
        self._step_lr = float("nan")
        self._log_window: dict[str, Any] = {"losses": [], "parts": {}}
        self.params = [p for g in optimizer.param_groups for p in g["params"]]
        total = _TotalLoss(loss_module)
        if self.dist.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.dist.device.index] if self.dist.device.type == "cuda" else None
            # find_unused_parameters: a batch that samples only one mode leaves some heads without
            # gradient (always so for p_action = 1 with a world model)
            self._total = DistributedDataParallel(total, device_ids=ids, find_unused_parameters=True)
        else:
            self._total = total
        self.ema = None
        if ema_decay is not None:
            self.ema = AveragedModel(policy, multi_avg_fn=ema_with_warmup(float(ema_decay)))
            self.ema.requires_grad_(False)
        if compile:  # after the EMA's deep copy, which keeps eager blocks
            policy.compile_blocks()
        if self.dist.world_size > 1 and self.dist.rank > 0:
            self._reseed_rank()

    def _reseed_rank(self) -> None:
        """Ranks > 0: own streams of modes, flow times, noise and windows (the global RNG, the loss'
        generator and the sampler's, if they have one, may have been seeded alike in every process —
        the builders' make_sampler seeds per rank, a user's sampler need not). The model is built by
        now, so the replicas still start identical; rank 0 (and a single process) keeps its stream,
        and :meth:`resume` restores every rank's saved state over this."""
        rank = self.dist.rank
        torch.manual_seed(hash((torch.initial_seed(), rank)) % 2**63)
        _reseed_generator(self.loss_module, lambda gen: hash((gen.initial_seed(), rank)) % 2**63)
        _reseed_generator(self.sampler, lambda gen: hash((gen.initial_seed(), rank, 1)) % 2**63)

    # -- the policy to evaluate ----------------------------------------------------------------
    @property
    def eval_policy(self):
        """The EMA policy when there is one (what checkpoints hold as the policy), else the policy."""
        return self.ema.module if self.ema is not None else self.policy

    # -- one step ------------------------------------------------------------------------------
    def _step(self, batch) -> tuple[float, float, Any]:
        self.optimizer.zero_grad(set_to_none=True)
        with _bf16_context(self.bf16, self.dist.device):
            total, losses = self._total(batch)
        total.backward()
        grad_norm = float("nan")
        if self.grad_clip is not None:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip))
        self.optimizer.step()
        self._step_lr = float(self.optimizer.param_groups[0]["lr"])  # a copy: a tensor lr is updated in place
        if self.scheduler is not None:
            self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.policy)
        self.step += 1
        return float(total.detach()), grad_norm, losses

    def _all_finite(self, loss: float) -> bool:
        """Whether the loss is finite on every rank: under DDP all ranks stop at the same step (one
        rank raising alone would leave the others waiting in the next step's all-reduce)."""
        finite = math.isfinite(loss)
        if self.dist.world_size > 1:
            flag = torch.tensor([0.0 if finite else 1.0], device=self.dist.device)
            torch.distributed.all_reduce(flag)
            finite = bool(flag.item() == 0)
        return finite

    def train(self) -> TrainSummary:
        """Run from the current step (0, or where :meth:`resume` left it) to ``steps``; then write
        ``checkpoint_dir/last.pt`` if steps were trained here or there is no checkpoint yet."""
        start, t0 = self.step, time.perf_counter()
        self.policy.train()
        bar = tqdm(total=self.steps, initial=start, disable=not (self.progress and self.dist.is_main),
                   desc="train", unit="step", dynamic_ncols=True)
        history: list[tuple[int, float]] = []
        # the open logging window (the steps averaged into the next row) is part of the trainer's
        # state: a checkpoint between two rows resumes it, so the resumed loss curve is the same
        window, parts = self._log_window["losses"], self._log_window["parts"]
        t_window, n_timed = time.perf_counter(), 0  # samples/s: the steps timed in this call only
        last_loss = float("nan")
        samples_per_step = self._batch_size() * self.dist.world_size
        with bar:
            while self.step < self.steps:
                batch = self.sampler.sample()
                loss, grad_norm, losses = self._step(batch)
                if not self._all_finite(loss):
                    raise FloatingPointError(f"Trainer: the loss is {loss} at step {self.step} (on this rank or "
                                             "another); lower optim.lr or enable gradient clipping")
                window.append(loss)
                for k, v in losses.items():
                    parts[k] = parts.get(k, 0.0) + float(v)
                n_timed += 1
                last_loss = loss
                bar.update(1)
                if self.step % self.log_every == 0 or self.step == self.steps:
                    dt = max(time.perf_counter() - t_window, 1e-9)
                    mean = sum(window) / len(window)
                    sps = n_timed * samples_per_step / dt
                    history.append((self.step, mean))
                    bar.set_postfix(loss=f"{mean:.4f}", samples_s=f"{sps:.0f}")
                    self._log({"train/loss": mean, "train/samples_per_s": sps, "train/grad_norm": grad_norm,
                               "train/lr": self._step_lr,  # the lr this step trained with
                               **{f"train/{k}": v / len(window) for k, v in parts.items()}})
                    window.clear()
                    parts.clear()
                    t_window, n_timed = time.perf_counter(), 0
                if (self.checkpoint_every and self.checkpoint_dir is not None  # None: never written
                        and self.step % self.checkpoint_every == 0 and self.step < self.steps):
                    self.save()
        if self.checkpoint_dir is not None and self._final_save_needed(start):
            self.save()
        seconds = time.perf_counter() - t0
        done = self.step - start
        return TrainSummary(steps=self.step, start_step=start, seconds=seconds,
                            samples_per_second=done * samples_per_step / max(seconds, 1e-9),
                            final_loss=last_loss, history=history)

    def _final_save_needed(self, start: int) -> bool:
        """The end of :meth:`train` writes ``last.pt`` when this call trained steps or there is none
        yet: a call that trains nothing (a checkpoint already at ``steps``) leaves the checkpoint as
        it is, not relabelled with this run's ``checkpoint_extra``. Under DDP rank 0 decides."""
        need = self.step > start or not (self.checkpoint_dir / LAST_CHECKPOINT).is_file()
        if self.dist.world_size > 1 and self.step == start:  # every rank must join save()'s gather, or none
            flag = torch.tensor([1.0 if need else 0.0], device=self.dist.device)
            dist.broadcast(flag, src=0)
            need = bool(flag.item() > 0)
        return need

    def _batch_size(self) -> int:
        return int(getattr(self.sampler, "batch_size", 1) or 1)

    def _log(self, values: dict[str, float]) -> None:
        if self.logger is None or not self.dist.is_main:
            return
        for name, value in values.items():
            if value == value:  # skip NaN (no clipping -> no grad norm)
                self.logger.log_scalar(name, float(value), step=self.step)

    # -- checkpoints ---------------------------------------------------------------------------
    def _rng_state(self) -> dict[str, torch.Tensor]:
        state = {"torch": torch.get_rng_state()}
        gen = getattr(self.sampler, "generator", None)
        if isinstance(gen, torch.Generator):
            state["sampler"] = gen.get_state()
        loss_gen = getattr(self.loss_module, "generator", None)
        if isinstance(loss_gen, torch.Generator):
            state["loss"] = loss_gen.get_state()
        return state

    def _set_rng_state(self, state: dict[str, torch.Tensor]) -> None:
        torch.set_rng_state(state["torch"])
        gen = getattr(self.sampler, "generator", None)
        if "sampler" in state and isinstance(gen, torch.Generator):
            gen.set_state(state["sampler"])
        loss_gen = getattr(self.loss_module, "generator", None)
        if "loss" in state and isinstance(loss_gen, torch.Generator):
            loss_gen.set_state(state["loss"])

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs (weights-only loadable)."""
        rng = self._rng_state()
        if self.dist.world_size > 1:  # every rank's generators, so each replica continues its own stream
            gathered: list = [None] * self.dist.world_size
            dist.all_gather_object(gathered, rng)
            rngs = gathered
        else:
            rngs = [rng]
        return {
            "step": self.step,
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict() if self.scheduler is not None else None,
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "rng": rngs,
            "world_size": self.dist.world_size,
            "log_window": {"losses": list(self._log_window["losses"]), "parts": dict(self._log_window["parts"])},
        }

    def save(self, path: str | os.PathLike | None = None) -> Path | None:
        """Write a checkpoint (rank 0; all ranks must call it under DDP). Default ``checkpoint_dir/last.pt``."""
        state = self.state_dict()  # collective under DDP
        if not self.dist.is_main:
            return None
        if path is None:
            if self.checkpoint_dir is None:
                raise ValueError("Trainer.save: no path given and no checkpoint_dir set")
            path = self.checkpoint_dir / LAST_CHECKPOINT
        extra = {**self.checkpoint_extra, "step": self.step, "trainer": state}
        return save_checkpoint(path, self.eval_policy, extra=extra)

    def resume(self, path: str | os.PathLike | None = None) -> bool:
        """Continue from a checkpoint (default ``checkpoint_dir/last.pt``); ``False`` when there is none.

        The policy configuration must match the checkpoint's (:func:`awp_rl.checkpoint.load_checkpoint`
        refuses otherwise). The optimizer takes the saved moments and this run's hyper-parameters
        (weight decay, betas, ...; a warning names each that differs from the checkpoint's), except
        those a scheduler drives (``cycle_momentum``: the betas / momentum resume as saved); another
        ``amsgrad`` (another state layout) is refused. A ``LambdaLR`` scheduler (the recipes'
        :func:`~awp_rl.builders.make_scheduler`) keeps its own schedule (e.g. more ``steps``) and base
        learning rates (e.g. a lower ``optim.lr`` after a divergence; a warning names the change) and
        takes the saved step count; any other scheduler is restored as saved, schedule and learning
        rate included (a warning says so when this run's base learning rates differ). CSV logs are
        cut back to the resumed step so the loss curve continues without duplicated steps.
        """
        if path is None:
            if self.checkpoint_dir is None:
                return False
            path = self.checkpoint_dir / LAST_CHECKPOINT
        path = Path(path)
        if not path.is_file():
            return False
        payload = read_checkpoint(path)
        state = payload["extra"].get("trainer")
        if state is None:
            raise ValueError(f"{path} holds a policy but no trainer state (not written by Trainer.save)")
        # this run's optimiser settings: the optimiser's own keys (a scheduler's additions, such as
        # OneCycleLR's max_lr / min_lr, are its state and resume with it)
        hparams = [{k: v for k, v in g.items() if k in self.optimizer.defaults and k != "lr"}
                   for g in self.optimizer.param_groups]
        refuse_other_state_layout(state["optimizer"], hparams, f"Trainer.resume: {path}")  # before anything is set
        load_checkpoint(path, self.eval_policy)  # validates the configuration
        self.policy.load_state_dict(state["model"])
        base_lrs = [g.get("initial_lr", g["lr"]) for g in self.optimizer.param_groups]  # this run's
        self.optimizer.load_state_dict(state["optimizer"])
        # a LambdaLR's lr is base * f(step): recomputed on this run's schedule (a MultiplicativeLR has
        # lr_lambdas too, but its lr is a running product: it resumes as saved, as other schedulers)
        is_lambda = isinstance(self.scheduler, torch.optim.lr_scheduler.LambdaLR)
        lambdas = self.scheduler.lr_lambdas if is_lambda else None
        # this run's settings, except those a scheduler drives (OneCycleLR / CyclicLR with cycle_momentum
        # set the betas or momentum every step: those resume as saved, with the rest of its state)
        driven = {"betas", "momentum"} if _cycles_momentum(self.scheduler) else set()
        for i, (group, mine) in enumerate(zip(self.optimizer.param_groups, hparams)):
            mine = {k: v for k, v in mine.items() if k not in driven}
            changed = [f"{k}={mine[k]!r} (checkpoint {group.get(k)!r})" for k in mine if group.get(k) != mine[k]]
            if changed:
                warnings.warn(f"Trainer.resume: optimizer param group {i} takes this run's {', '.join(changed)}",
                              stacklevel=2)
            group.update(mine)
        if self.scheduler is not None and state["scheduler"] is not None and lambdas is not None:
            sched = dict(state["scheduler"])
            sched["lr_lambdas"] = [None] * len(sched.get("lr_lambdas", lambdas))  # keep this run's schedule
            self.scheduler.load_state_dict(sched)
            saved = list(self.scheduler.base_lrs)
            if saved != base_lrs:
                warnings.warn(f"Trainer.resume: base learning rate(s) {base_lrs} instead of the checkpoint's {saved}",
                              stacklevel=2)
            self.scheduler.base_lrs = base_lrs
            for group, base, fn in zip(self.optimizer.param_groups, base_lrs, lambdas):
                group["initial_lr"] = base
                group["lr"] = base * fn(state["step"])  # the current schedule's lr at the resumed step
            self.scheduler._last_lr = [g["lr"] for g in self.optimizer.param_groups]
        elif self.scheduler is not None and state["scheduler"] is not None:  # restored as saved
            self.scheduler.load_state_dict(state["scheduler"])
            saved = list(getattr(self.scheduler, "base_lrs", base_lrs))  # SequentialLR, ReduceLROnPlateau: none
            if saved != base_lrs:
                warnings.warn(f"Trainer.resume: a {type(self.scheduler).__name__} resumes the checkpoint's "
                              f"schedule and base learning rate(s) {saved}, not this run's {base_lrs} (only a "
                              "LambdaLR takes this run's schedule)", stacklevel=2)
        elif self.scheduler is None:  # a constant lr: this run's
            for group, base in zip(self.optimizer.param_groups, base_lrs):
                group["lr"] = base
        if self.ema is not None and state["ema"] is not None:
            self.ema.load_state_dict(state["ema"])
        rngs = state["rng"]
        rank = self.dist.rank
        if len(rngs) == self.dist.world_size:
            self._set_rng_state(rngs[rank])
        else:  # resumed with another number of processes: fresh, distinct streams per rank
            # mixed with this run's seeds: runs of other seeds resumed alike must not draw alike
            torch.manual_seed(hash((torch.initial_seed(), state["step"], rank)) % 2**63)
            # the sampler (and a loss generator) too, or they would replay their construction seed's windows
            _reseed_generator(self.sampler, lambda gen: hash((gen.initial_seed(), state["step"], rank, 1)) % 2**63)
            _reseed_generator(self.loss_module, lambda gen: hash((gen.initial_seed(), state["step"], rank, 2)) % 2**63)
        window = state.get("log_window") or {"losses": [], "parts": {}}  # absent in older checkpoints
        self._log_window = {"losses": [float(v) for v in window["losses"]],
                            "parts": {k: float(v) for k, v in window["parts"].items()}}
        self.step = int(state["step"])
        truncate_csv_logs(self.logger, self.step)
        return True


def _cycles_momentum(scheduler) -> bool:
    """Whether ``scheduler`` (or one it wraps: SequentialLR, ChainedScheduler) sets the betas /
    momentum every step (OneCycleLR, CyclicLR with ``cycle_momentum``)."""
    if scheduler is None:
        return False
    if getattr(scheduler, "cycle_momentum", False):
        return True
    return any(_cycles_momentum(inner) for inner in getattr(scheduler, "_schedulers", ()))


def _reseed_generator(owner, seed) -> None:
    """Reseed ``owner.generator`` with ``seed(generator)`` when ``owner`` has a torch generator."""
    gen = getattr(owner, "generator", None)
    if isinstance(gen, torch.Generator):
        gen.manual_seed(seed(gen))


def truncate_csv_logs(logger, step: int) -> None:
    """Drop CSV log rows after ``step``: those logged after the checkpoint a run resumes from (``0``: a fresh run's)."""
    from torchrl.record.loggers.csv import CSVLogger

    if not isinstance(logger, CSVLogger):
        return
    folder = Path(logger.experiment.log_dir) / "scalars"
    for file in folder.rglob("*.csv"):
        rows = [r for r in csv.reader(file.read_text().splitlines()) if r]
        kept = [r for r in rows if int(float(r[0])) <= step]
        if len(kept) == len(rows):
            continue
        # torchrl's logger appends through an open handle: close it, or its next rows would go to the
        # replaced (deleted) file
        for key in [k for k in logger.experiment.files if Path(k).resolve() == file.resolve()]:
            logger.experiment.files.pop(key).close()
        tmp = file.with_name(f".{file.name}.tmp")
        tmp.write_text("".join(",".join(r) + "\n" for r in kept))
        os.replace(tmp, file)
        name = file.relative_to(folder).with_suffix("").as_posix()
        if name in logger.experiment.scalars:  # the logger's in-memory copy of the rows
            logger.experiment.scalars[name] = [(s, v) for s, v in logger.experiment.scalars[name] if s <= step]


# -------------------------------------------------------------------------------------- tokenizer
def _frames(storage, keys: Sequence[str]) -> torch.Tensor:
    from awp_rl.data.storage import storage_data

    data = storage_data(storage)
    present = [k for k in keys if k in data.keys()]
    if not present:
        raise KeyError(f"the storage has none of the pixel keys {list(keys)}")
    return torch.cat([data.get(k) for k in present])  # [N * views, 3, H, W] uint8


def train_tokenizer(tokenizer, storage, *, steps: int, batch_size: int = 64, lr: float = 1e-3,
                    keys: Sequence[str] = ("pixels",), seed: int = 0, progress: bool = True,
                    logger=None, calibration_frames: int = 512) -> list[float]:
    """Train a trainable tokenizer (``tokenizer.loss``, e.g. the conv autoencoder) on the stored frames.

    Random frames of every view, AdamW with a cosine-free constant lr; afterwards the latent
    statistics are calibrated (``tokenizer.calibrate``) on ``calibration_frames`` frames. Returns
    the loss per step. Deterministic given ``seed``.
    """
    if not getattr(tokenizer, "trainable", False):
        raise ValueError(f"{type(tokenizer).__name__} is not trainable (it has no training loss)")
    frames = _frames(storage, keys)
    gen = torch.Generator().manual_seed(int(seed))
    tokenizer.requires_grad_(True)
    tokenizer.train()
    opt = torch.optim.AdamW(tokenizer.parameters(), lr=lr)
    losses = []
    bar = tqdm(range(int(steps)), disable=not progress, desc="tokenizer", unit="step", dynamic_ncols=True)
    for step in bar:
        idx = torch.randint(frames.shape[0], (batch_size,), generator=gen)
        loss = tokenizer.loss(frames[idx][:, None])  # [B, 1, 3, H, W]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step % 10 == 0:
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            if logger is not None:
                logger.log_scalar("tokenizer/loss", losses[-1], step=step)
    tokenizer.eval()
    idx = torch.randint(frames.shape[0], (min(calibration_frames, frames.shape[0]),), generator=gen)
    tokenizer.calibrate(frames[idx][:, None])
    tokenizer.requires_grad_(False)
    return losses


def _tokenizer_train_settings(kwargs: dict) -> dict:
    """What :func:`train_tokenizer` trains with (its defaults filled in), as plain values."""
    import inspect

    params = inspect.signature(train_tokenizer).parameters
    get = lambda name: kwargs.get(name, params[name].default)  # noqa: E731
    return {"batch_size": int(get("batch_size")), "lr": float(get("lr")), "keys": [str(k) for k in get("keys")],
            "seed": int(get("seed")), "calibration_frames": int(get("calibration_frames"))}


def _frames_fingerprint(storage, keys: Sequence[str], n: int = 8) -> dict:
    """A cheap fingerprint of the frames a tokenizer trains on: the step count and a CRC-32 of
    ``n`` evenly spaced frames of every present key (other data of the same size differs)."""
    import zlib

    from awp_rl.data.storage import storage_data

    data = storage_data(storage)
    total = int(data.batch_size[0])
    idx = torch.linspace(0, total - 1, min(n, total)).round().long().unique()
    crc = 0
    for key in keys:
        if key in data.keys():
            frames = torch.as_tensor(data.get(key)[idx]).detach().cpu().contiguous()
            crc = zlib.crc32(frames.numpy().tobytes(), crc)
    return {"n_steps": total, "frames_crc32": crc}


def require_training_steps(tokenizer, steps: int) -> None:
    """A trainable tokenizer with ``steps <= 0`` is refused: the policy freezes its tokenizer, so it
    would freeze a random, uncalibrated encoder."""
    if getattr(tokenizer, "trainable", False) and int(steps) <= 0:
        raise ValueError(f"tokenizer.train.steps={int(steps)}: {tokenizer.kind} is trainable: set tokenizer.train.steps > 0, "
                         "or the policy freezes a random encoder")


def fit_tokenizer(tokenizer, storage, path: str | os.PathLike, *, steps: int, resume: bool = True,
                  **kwargs) -> tuple[Any, dict]:
    """Train ``tokenizer`` (if trainable) and save it to ``path`` atomically; with ``resume`` and
    a tokenizer saved at ``path`` with the same configuration, training settings (``steps``,
    ``batch_size``, ``lr``, ``seed``, ``keys``, ``calibration_frames``) and data (the step count
    and a CRC of a few frames), load that one instead; otherwise retrain and replace it.

    Returns ``(tokenizer, info)``; ``info`` has ``trained`` / ``loaded`` and the final loss. A
    trainable tokenizer needs ``steps > 0`` (the policy freezes its tokenizer); a fixed one is
    returned as is.
    """
    if not getattr(tokenizer, "trainable", False):
        return tokenizer, {"trained": False, "loaded": False}
    require_training_steps(tokenizer, steps)
    path = Path(path)
    settings = _tokenizer_train_settings(kwargs)
    data = _frames_fingerprint(storage, settings["keys"])
    if resume and path.is_file():
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a damaged file (truncated by hand, bytes lost): retrained and replaced
            warnings.warn(f"{path}: cannot read the saved tokenizer ({type(exc).__name__}); training it again",
                          stacklevel=2)
            saved = {}
        if not isinstance(saved, dict):
            saved = {}
        if (saved.get("config") == tokenizer.config() and saved.get("steps") == int(steps)
                and saved.get("train") == settings and saved.get("data") == data):
            # a file saved before the checksum has none: reused, as before (adapter files likewise)
            if "crc32" not in saved or saved["crc32"] == tree_crc32(saved.get("state_dict")):
                tokenizer.load_state_dict(saved["state_dict"])
                tokenizer.requires_grad_(False)
                return tokenizer, {"trained": False, "loaded": True, "final_loss": saved.get("final_loss")}
            warnings.warn(f"{path}: the saved tokenizer's weights fail their checksum (the file is damaged); "
                          "training it again", stacklevel=2)
    losses = train_tokenizer(tokenizer, storage, steps=int(steps), **kwargs)
    state = tokenizer.state_dict()
    atomic_torch_save({"config": tokenizer.config(), "steps": int(steps), "train": settings, "data": data,
                       "state_dict": state, "crc32": tree_crc32(state), "final_loss": losses[-1]}, path)
    return tokenizer, {"trained": True, "loaded": False, "final_loss": losses[-1]}


# ----------------------------------------------------------------------------------------- logger
def make_logger(backend: str | None, log_dir: str | os.PathLike, name: str = "train"):
    """A ``torchrl.record.loggers`` logger: ``"csv"`` (default), ``"tensorboard"``, ``"wandb"``, or
    ``None`` / ``"none"``. A fixed ``name`` keeps one log per run, so a resumed run appends to it."""
    if backend in (None, "", "none"):
        return None
    from torchrl.record.loggers import get_logger

    needs = {"tensorboard": "tensorboard", "wandb": "wandb"}
    if backend in needs:
        import importlib.util

        if importlib.util.find_spec(needs[backend]) is None:
            raise ImportError(f"logger backend {backend!r} needs the package {needs[backend]!r}: "
                              f"pip install {needs[backend]} (or use logger.backend=csv)")
    if backend not in ("csv", "tensorboard", "wandb"):
        raise ValueError(f"unknown logger backend {backend!r}; expected csv, tensorboard, wandb or none")
    return get_logger(backend, logger_name=str(log_dir), experiment_name=name)
