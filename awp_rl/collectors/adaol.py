"""AdaOL: test-time online adaptation of the LoRA adapters on real transitions (paper §Closed-loop Online
Adaptive Learning, REFERENCE.md §1).

After a chunk is executed, its real transition (o, a, o′) (from :class:`OnlineTransitionBuffer`)
drives ``updates_per_sample`` gradient steps (batch 1, constant lr) on the LoRA parameters with the
mode-II loss (future latents + future force: ``AWPLoss(policy, p_action=0)``). Before adapting on it,
the hook measures the imagined-vs-real discrepancy ``mean((E(o′) − E(ô′))²)`` in tokenizer latent
space, ô′ being mode-II sampling on the same (o, a): the signal the paper plots.

Safe adaptation (online learning must not wreck a working policy): an update is skipped when its
loss is non-finite or an outlier (above ``median + outlier_k · 1.4826 · MAD`` of the recent losses),
when the gradient is non-finite, or reverted when a parameter became non-finite; gradients are
clipped; each adapter's contribution ``‖s·B·A‖_F`` is bounded by ``max_relative_norm · ‖W‖_F`` of the
weight it adapts; an optional stochastic restore (CoTTA) resets each adapter element to its
pre-trained value with probability ``restore_prob`` after every update. Every skip, clamp and
restore is counted (:attr:`AdaOLHook.counters`, logged by a Trainer's ``post_steps_log`` stage;
``AdaOLHook(logger=)`` logs the discrepancy of each measurement made in :meth:`~AdaOLHook.observe`).

In a torchrl :class:`~torchrl.trainers.Trainer` (stages per collected batch)::

    batch_process        hook.ingest        -> steps into the online buffer, ready windows queued
    process_optim_batch  hook.next_sample   -> the next window (discrepancy measured first), each
                                               given updates_per_sample times; then StopIteration
    step                 hook.stepper       -> an OptimizationStepper: one safe update on the LoRA params
    post_steps_log       hook.log_batch     -> counters and the batch's mean discrepancy to the logger

Build the trainer with :func:`make_adaol_trainer` (``optimization_stepper=hook.stepper``,
``optim_steps_per_batch=None``). Without a trainer, :meth:`AdaOLHook.observe` does the same on a batch.

Overlapped adaptation (``background=True``): the hook adapts a *shadow* of the policy (its own LoRA
adapters, the frozen base weights shared, not copied) in a worker thread, while the robot plans and
executes the next chunk with the acting policy; at the next :meth:`~AdaOLHook.observe` the hook
waits for that work and copies the shadow's adapters into the acting policy. The learner runs the
same sequence of measurements and updates as the synchronous hook; the acting policy lags it by
exactly one chunk (chunk k+1 is planned with the adapters updated on the transitions completed up
to chunk k−1), whatever the timing, so runs stay reproducible, provided the worker draws no random
numbers but from the hook's own generator: LoRA dropout (peft's ``nn.Dropout``) draws the
process-global RNG, which the control thread draws too, so :meth:`~AdaOLHook.observe` refuses to
start background work while a dropout module of the policy is active (dropout > 0 in train mode;
in eval mode, as :func:`~awp_rl.collectors.protocol.run_adaol_protocol` acts, it is off). With
one torch thread per Python thread and a spare core, the adaptation then costs the control loop
only the time by which it exceeds one chunk of planning and execution; on this project's 2-vCPU
machine two busy threads overlap only 1.3-1.5x (measured in ``benchmarks/bench_adaol_overhead.py``)::

    control thread:  plan k+1 ─ execute k+1 ─ observe(k+1): wait ▸ publish ▸ submit ─ plan k+2 ...
    worker thread:   measure + update on chunk k ────┘                      └─ measure + update on k+1
"""
from __future__ import annotations

import contextlib
import copy
import math
import warnings
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

with warnings.catch_warnings():
    # importing torchrl.trainers imports torchrl.collectors, which defines its own deprecated
    # WeightUpdaterBase subclasses at import time (torchrl 0.14): not a use of a deprecated API here
    warnings.filterwarnings("ignore", message="Creating .* which inherits from WeightUpdaterBase",
                            category=DeprecationWarning)
    from torchrl.trainers import OptimizationStepper, Trainer, TrainerHookBase

from awp_rl._checks import refuse_other_state_layout
from awp_rl.collectors.online import OnlineTransitionBuffer
from awp_rl.modules.lora import add_lora, has_lora, lora_parameters, lora_spec, remove_lora
from awp_rl.modules.policy import AdaWorldPolicy
from awp_rl.objectives.awp_loss import AWPLoss

__all__ = ["AdaOLHook", "AdaOLStepper", "make_adaol_trainer", "COUNTERS"]

COUNTERS = ("samples", "updates", "skipped_nonfinite", "skipped_outlier", "skipped_grad", "reverted", "clamped",
            "restores", "measurements")
"""Counters of :class:`AdaOLHook` (``hook.counters``): transitions seen, updates applied, updates
skipped (non-finite loss / outlier loss / non-finite gradient), reverted (non-finite parameters),
adapter clamps by the norm bound, stochastic restores, discrepancy measurements."""


class AdaOLStepper(OptimizationStepper):
    """The :class:`~torchrl.trainers.OptimizationStepper` of an :class:`AdaOLHook`: one safe update per call."""

    def __init__(self, hook: "AdaOLHook") -> None:
        self.hook = hook

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        return self.hook.update(sub_batch)


class AdaOLHook(TrainerHookBase):
    """Online LoRA adaptation of an :class:`~awp_rl.modules.AdaWorldPolicy` on the transitions it executes.

    Args:
        policy: the policy (adapters are added with ``lora`` if it has none; the base stays frozen).

    Keyword Args:
        lr: constant learning rate (paper: 5e-7 at 2B scale; a tiny test model needs ~1e-3).
        updates_per_sample: gradient steps per transition (paper: 2).
        log_interval: measure the discrepancy every this many transitions (0 = never).
        discrepancy_steps: Euler steps of the mode-II sampling for ô′ (``None``: the policy's).
        lora: keyword arguments of :func:`~awp_rl.modules.lora.add_lora` (rank, layers, targets, ...; the
            adapters' init is seeded with ``seed`` unless ``lora["seed"]`` says otherwise).
        buffer: keyword arguments of :meth:`OnlineTransitionBuffer.for_policy` (capacity, sample_every, ...).
        optimizer: ``"adam"`` (default) or ``"sgd"``; betas etc. through ``optimizer_kwargs``.
        max_grad_norm: gradient clipping (``None``: off).
        outlier_k, outlier_window, outlier_warmup: the outlier rule on the recent finite losses.
        max_relative_norm: bound of ``‖s·B·A‖_F / ‖W‖_F`` per adapted weight (``None``: off). It binds
            in practice: on PushT's texture shifts 0.1 holds the adapters at the bound and the world
            model does not adapt; without it, it adapts and the policy degraded
            (``recipes/pusht/README.md``, "A persistent texture").
        restore_prob: stochastic restore probability per element and update (0: off).
        loss_kwargs: extra keyword arguments of :class:`~awp_rl.objectives.AWPLoss` (weights, time sampling).
        seed: seeds the hook's generator (loss noise, imagination noise, restores).
        logger: optional torchrl :class:`~torchrl.record.loggers.Logger` for :meth:`observe` (a Trainer
            logs through its own logger).
        background: adapt a shadow of the policy in a worker thread, overlapped with the next chunk
            (see the module docstring): :meth:`observe` returns at once and the acting policy gets the
            new adapters one chunk later. ``False`` (default): the paper's order, adapt then plan.
            :meth:`observe` refuses a policy in train mode with active dropout (LoRA ``dropout`` > 0):
            the worker's dropout masks would come from the global RNG and depend on thread timing.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
        >>> policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8), num_steps=2)
        >>> hook = AdaOLHook(policy, lr=1e-3, lora={"rank": 4, "layers": 1}, buffer={"sample_every": 8})
        >>> n = 16
        >>> steps = TensorDict({"pixels": torch.randint(0, 255, (n, 2, 3, 32, 32), dtype=torch.uint8),
        ...                     "state": torch.randn(n, 2, 2), "action": torch.randn(n, 2),
        ...                     "next": {"pixels": torch.randint(0, 255, (n, 2, 3, 32, 32), dtype=torch.uint8),
        ...                              "done": torch.zeros(n, 1, dtype=torch.bool)}}, batch_size=[n])
        >>> stats = hook.observe(steps)  # centres 0 and 8 have their T_a = 8 steps: 2 transitions
        >>> stats["samples"], stats["updates"], stats["measurements"]
        (2, 4, 2)
    """

    def __init__(self, policy: AdaWorldPolicy, *, lr: float = 5e-7, updates_per_sample: int = 2, log_interval: int = 1,
                 discrepancy_steps: int | None = None, lora: dict | None = None, buffer: dict | None = None,
                 optimizer: str = "adam", optimizer_kwargs: dict | None = None, max_grad_norm: float | None = 1.0,
                 outlier_k: float = 6.0, outlier_window: int = 64, outlier_warmup: int = 8,
                 max_relative_norm: float | None = 0.1, restore_prob: float = 0.0, loss_kwargs: dict | None = None,
                 seed: int = 0, logger=None, background: bool = False) -> None:
        if not isinstance(policy, AdaWorldPolicy):
            raise TypeError(f"AdaOLHook: expected an AdaWorldPolicy, got {type(policy).__name__}")
        if not (policy.has("world_model") or policy.has("force")):
            raise ValueError("AdaOLHook: the mode-II loss needs a world model or a force predictor")
        checks = [("lr", lr > 0), ("updates_per_sample", int(updates_per_sample) == updates_per_sample >= 0),
                  ("log_interval", int(log_interval) == log_interval >= 0), ("outlier_k", outlier_k > 0),
                  ("outlier_window", int(outlier_window) == outlier_window >= 2),
                  ("outlier_warmup", int(outlier_warmup) == outlier_warmup >= 1),
                  ("discrepancy_steps", discrepancy_steps is None or int(discrepancy_steps) == discrepancy_steps >= 1),
                  ("restore_prob", 0.0 <= restore_prob <= 1.0),
                  ("max_relative_norm", max_relative_norm is None or max_relative_norm > 0),
                  ("max_grad_norm", max_grad_norm is None or max_grad_norm > 0),
                  ("optimizer", optimizer in ("adam", "sgd"))]
        for name, ok in checks:
            if not ok:
                raise ValueError(f"AdaOLHook: invalid {name}={locals()[name]!r}")
        if outlier_warmup > outlier_window:  # the window would never hold `warmup` losses: the rule would be off
            raise ValueError(f"AdaOLHook: outlier_warmup={outlier_warmup!r} exceeds outlier_window={outlier_window!r} "
                             "(the outlier rule would never apply)")
        self.policy = policy
        self.seed = int(seed)
        added = not has_lora(policy)
        if added:
            add_lora(policy, **{"seed": self.seed, **(lora or {})})  # seeded adapter init: reproducible runs
        elif lora:
            raise ValueError("AdaOLHook: the policy already carries LoRA adapters; do not pass lora=")
        try:  # a bad buffer= / loss_kwargs= / optimizer_kwargs=: remove the adapters added here, re-raise
            self.background = bool(background)
            # the learner: the policy itself, or (background) a shadow sharing its frozen base weights
            self.learner = _shadow_policy(policy) if self.background else policy
            self._acting_params = lora_parameters(policy)
            self._executor: ThreadPoolExecutor | None = None
            self._job: Future | None = None
            self.lr = float(lr)
            self.updates_per_sample = int(updates_per_sample)
            self.log_interval = int(log_interval)
            self.discrepancy_steps = None if discrepancy_steps is None else int(discrepancy_steps)
            self.max_grad_norm = max_grad_norm
            self.outlier_k, self.outlier_warmup = float(outlier_k), int(outlier_warmup)
            self.outlier_window = int(outlier_window)
            self.max_relative_norm = max_relative_norm
            self.restore_prob = float(restore_prob)
            self.logger = logger
            self.generator = torch.Generator().manual_seed(self.seed)
            self.loss = AWPLoss(self.learner, p_action=0.0, generator=self.generator, **(loss_kwargs or {}))
            self.buffer = OnlineTransitionBuffer.for_policy(self.learner, **(buffer or {}))
            self.params = lora_parameters(self.learner)
            self._optimizer_name, self._optimizer_kwargs = optimizer, dict(optimizer_kwargs or {})
            self.optimizer = self._make_optimizer()
            self._pretrained = [p.detach().clone() for p in self.params]
            self._bounds = self._adapter_bounds()
            self.stepper = AdaOLStepper(self)
            self.frozen = False
            self._reset_state()
        except BaseException:
            if added:
                remove_lora(policy)
            raise

    # -- set-up ---------------------------------------------------------------------------------
    def _make_optimizer(self) -> torch.optim.Optimizer:
        if self._optimizer_name == "sgd":
            return torch.optim.SGD(self.params, lr=self.lr, **self._optimizer_kwargs)
        return torch.optim.Adam(self.params, lr=self.lr, **self._optimizer_kwargs)

    def _adapter_bounds(self) -> list[tuple[torch.Tensor, torch.Tensor, float, float]]:
        """(A, B, scaling, bound on ‖s·B·A‖_F) of every LoRA module."""
        from awp_rl.modules.lora import ADAPTER_NAME

        out = []
        if self.max_relative_norm is None:
            return out
        for name in lora_spec(self.learner).modules:
            m = self.learner.get_submodule(name)
            a, b = m.lora_A[ADAPTER_NAME].weight, m.lora_B[ADAPTER_NAME].weight
            w_norm = float(m.get_base_layer().weight.detach().float().norm())
            out.append((a, b, float(m.scaling[ADAPTER_NAME]), self.max_relative_norm * w_norm))
        return out

    def _reset_state(self) -> None:
        self.counters = {name: 0 for name in COUNTERS}
        self._losses: deque[float] = deque(maxlen=self.outlier_window)
        self._queue: deque[list] = deque()  # [window, updates left, measured]
        self.history: list[dict[str, Any]] = []  # one record per transition
        self.records = 0  # transitions recorded so far (saved: numbers records and paces measurements across a resume)
        self._batch_records: list[dict[str, Any]] = []

    # -- phases -----------------------------------------------------------------------------------
    def freeze(self) -> None:
        """Stop updating (the frozen phase); transitions are still recorded and measured.

        A frozen hook queues no updates; a direct :meth:`update` (or a custom stepper's call) computes
        and returns the loss but takes no optimiser step (``updated`` 0) and leaves the adapters, the
        optimiser, the counters and the outlier history as they are."""
        self.wait()
        self.frozen = True

    def unfreeze(self) -> None:
        self.wait()
        self.frozen = False

    def reset(self) -> None:
        """Back to the pre-trained adapters (bit for bit), a fresh optimiser, empty buffer and counters, unfrozen."""
        self.wait()
        with torch.no_grad():
            for p, p0 in zip(self.params, self._pretrained):
                p.copy_(p0)
                p.grad = None
        self._publish()
        self.optimizer = self._make_optimizer()
        self.buffer.clear()
        self.generator.manual_seed(self.seed)
        self.frozen = False
        self._reset_state()

    # -- background adaptation ------------------------------------------------------------------
    def wait(self) -> None:
        """Finish the background work in flight (re-raising its error) and give its adapters to the acting policy."""
        job, self._job = self._job, None
        if job is not None:
            job.result()
            self._publish()

    @torch.no_grad()
    def _publish(self) -> None:
        if self.learner is not self.policy:
            for acting, learned in zip(self._acting_params, self.params):
                acting.copy_(learned)
            torch.clear_autocast_cache()  # the caller's autocast would act with its casts of the old adapters

    def _drain(self, autocast: tuple[str, torch.dtype] | None = None) -> None:
        """Measure and update on the queued transitions; in the worker thread under the caller's
        autocast (``autocast``: its device type and dtype — autocast is per thread)."""
        with torch.autocast(autocast[0], dtype=autocast[1]) if autocast else contextlib.nullcontext():
            while (sample := self.next_sample()) is not None:
                self.update(sample)

    @contextlib.contextmanager
    def _fresh_casts(self):
        """Under autocast, run without its weight-cast cache (it would hand a measurement or an update
        the adapters as cast before the last updates) and drop the cache afterwards (the policy then
        acts with the updated adapters). Nothing under no autocast."""
        state = self._caller_autocast()
        if state is None:
            yield
            return
        try:
            with torch.autocast(state[0], dtype=state[1], cache_enabled=False):
                yield
        finally:
            torch.clear_autocast_cache()

    def close(self) -> None:
        """Finish the background work and stop the worker thread (a later :meth:`observe` starts a new one).
        The worker stops even when its last work failed (the error is re-raised after)."""
        try:
            self.wait()
        finally:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None

    # -- data in ------------------------------------------------------------------------------
    def ingest(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch_process`` stage: store the steps, queue the transitions that became ready."""
        self._sync_mode()
        self._enqueue(self.buffer.extend(batch))
        return batch

    def _sync_mode(self) -> None:
        # a shadow learner measures and updates in the acting policy's train/eval mode, read on the
        # caller's thread when the work is queued (not in the worker, while the policy acts)
        if self.learner is not self.policy:
            self.learner.train(self.policy.training)

    def _enqueue(self, windows: list[TensorDictBase]) -> None:
        for window in windows:
            self.counters["samples"] += 1
            self._queue.append([window, 0 if self.frozen else self.updates_per_sample, False])

    def end_episode(self) -> dict[str, Any]:
        """The current episode is over (a trial hit its step limit): adapt on its last, padded transitions.

        Also in background mode this returns with every transition of the episode measured and
        adapted on (the per-trial records are complete) and the acting policy up to date.
        """
        _refuse_inference_mode("AdaOLHook.end_episode")
        self.wait()
        self._sync_mode()
        self._enqueue(self.buffer.end_episode())
        self._drain()
        self._publish()
        return self.log_batch()

    def next_sample(self, batch: TensorDictBase | None = None) -> TensorDictBase | None:
        """``process_optim_batch`` stage: the next transition to update on (None: nothing left)."""
        while self._queue:
            item = self._queue[0]
            if not item[2]:
                item[2] = True
                self._record_sample(item[0])
            if item[1] > 0 and not self.frozen:
                item[1] -= 1
                return item[0]
            self._queue.popleft()
        return None

    def _record_sample(self, window: TensorDictBase) -> None:
        n = self.records  # transitions recorded before this one (also before a resume)
        record: dict[str, Any] = {"sample": n + 1, "frozen": self.frozen, "updates": 0, "skips": 0}
        if self.log_interval and n % self.log_interval == 0:
            record.update(self.discrepancy(window))
            self.counters["measurements"] += 1
        self.records = n + 1
        self.history.append(record)
        self._batch_records.append(record)
        if self.logger is not None:
            for key in ("discrepancy", "force_discrepancy"):
                if key in record:
                    self.logger.log_scalar(f"adaol/{key}", record[key], step=record["sample"])

    def _trainer_next_sample(self, batch: TensorDictBase) -> TensorDictBase:
        sample = self.next_sample(batch)
        if sample is None:  # the Trainer ends its optimisation loop on StopIteration
            raise StopIteration
        return sample

    @torch.no_grad()
    def discrepancy(self, window: TensorDictBase) -> dict[str, float]:
        """``mean((E(o′) − E(ô′))²)`` over latent elements (and the future force's, raw units) of one transition."""
        with self._fresh_casts():
            return self._discrepancy(window)

    def _discrepancy(self, window: TensorDictBase) -> dict[str, float]:
        policy, out = self.learner, {}
        work = window.clone(False)
        policy.imagine(work, num_steps=self.discrepancy_steps, generator=self.generator)
        if policy.has("world_model"):
            real = policy.encode(window, future=True)
            imagined = _same_shape("latents", work.get(policy.keys.imagined_latents), real).to(real)
            out["discrepancy"] = float((real - imagined).pow(2).mean())
        if policy.has("force"):
            real = window.get(("next", policy.keys.force))[:, : policy.horizons.horizon].float()
            imagined = _same_shape("force", work.get(policy.keys.imagined_force), real).to(real)
            out["force_discrepancy"] = float((real - imagined).pow(2).mean())
        return out

    # -- the update ------------------------------------------------------------------------------
    def _is_outlier(self, value: float) -> bool:
        if len(self._losses) < self.outlier_warmup:
            return False
        hist = torch.tensor(list(self._losses))
        med = float(hist.median())
        mad = float((hist - med).abs().median()) * 1.4826
        spread = max(mad, 0.05 * abs(med), 1e-8)
        return value > med + self.outlier_k * spread

    def update(self, window: TensorDictBase) -> TensorDictBase:
        """One safe gradient step on the LoRA parameters with the mode-II loss of ``window``.

        The loss and its backward run with gradients enabled, also when called inside the caller's
        ``torch.no_grad()`` (an env loop's); inference mode is refused (see :meth:`observe`).

        On a frozen hook (see :meth:`freeze`) the loss is computed and returned, but no step is taken."""
        _refuse_inference_mode("AdaOLHook.update")
        with self._fresh_casts():
            if self.frozen:
                return self._frozen_loss(window)
            with torch.enable_grad():  # a no_grad() env loop around observe() used to crash in backward()
                return self._update(window)

    @torch.no_grad()
    def _frozen_loss(self, window: TensorDictBase) -> TensorDictBase:
        losses = self.loss(window)
        return TensorDict({
            "loss_world_model": losses["loss_world_model"].detach(), "loss_force": losses["loss_force"].detach(),
            "grad_norm": torch.tensor(float("nan")), "updated": torch.tensor(0.0),
        }, batch_size=[])

    def _update(self, window: TensorDictBase) -> TensorDictBase:
        losses = self.loss(window)
        loss = losses["loss_world_model"] + losses["loss_force"]
        value = float(loss.detach())
        status = "updated"
        grad_norm = float("nan")
        if not math.isfinite(value):
            status = "skipped_nonfinite"
        elif self._is_outlier(value):
            status = "skipped_outlier"
        if math.isfinite(value):
            self._losses.append(value)
        if status == "updated":
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.max_grad_norm is not None:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm))
            else:
                grad_norm = float(torch.norm(torch.stack([p.grad.norm() for p in self.params if p.grad is not None])))
            if not math.isfinite(grad_norm):
                status = "skipped_grad"
            else:
                before = [p.detach().clone() for p in self.params]
                self.optimizer.step()
                if not all(bool(torch.isfinite(p).all()) for p in self.params):
                    with torch.no_grad():
                        for p, b in zip(self.params, before):
                            p.copy_(b)
                    self.optimizer = self._make_optimizer()
                    status = "reverted"
                else:  # restore first: a restored element must not take an adapter past the bound
                    self._restore()
                    self._bound()
            self.optimizer.zero_grad(set_to_none=True)
        self.counters["updates" if status == "updated" else status] += 1
        record = self._batch_records[-1] if self._batch_records else None
        if record is not None:
            record.setdefault("losses", []).append(value)
            record["updates"] += status == "updated"
            record["skips"] += status != "updated"
        return TensorDict({
            "loss_world_model": losses["loss_world_model"].detach(), "loss_force": losses["loss_force"].detach(),
            "grad_norm": torch.tensor(grad_norm), "updated": torch.tensor(float(status == "updated")),
        }, batch_size=[])

    @torch.no_grad()
    def _bound(self) -> None:
        for a, b, scale, bound in self._bounds:
            # ‖s·B·A‖_F² = s²·tr((BᵀB)(AAᵀ)), r×r products only
            norm = scale * float(torch.trace((b.T @ b) @ (a @ a.T)).clamp_min(0).sqrt())
            if norm > bound:
                b.mul_(bound / norm)
                self.counters["clamped"] += 1

    @torch.no_grad()
    def _restore(self) -> None:
        if self.restore_prob <= 0:
            return
        for p, p0 in zip(self.params, self._pretrained):
            mask = torch.rand(p.shape, generator=self.generator) < self.restore_prob
            p.copy_(torch.where(mask.to(p.device), p0, p))
        self.counters["restores"] += 1

    # -- plain Python ------------------------------------------------------------------------------
    def observe(self, batch: TensorDictBase) -> dict[str, Any]:
        """Ingest ``batch`` and adapt on every transition it completed (no Trainer needed); returns :meth:`log_batch`.

        ``batch``: ``[N]`` steps of one env, or ``[B, N]`` of B envs (a batched env's chunk), whose
        transitions are kept apart env by env and adapted on in env order (see
        :meth:`OnlineTransitionBuffer.extend`).

        In background mode: wait for the previous batch's work, give its adapters to the acting
        policy, then start this batch's work in the worker thread and return the statistics of the
        work finished so far.

        It may be called inside ``torch.no_grad()`` (the updates enable gradients themselves), not
        inside ``torch.inference_mode()``: its tensors cannot be adapted on, so that raises before
        anything is stored.
        """
        _refuse_inference_mode("AdaOLHook.observe")
        if not self.background:
            self.ingest(batch)
            self._drain()
            return self.log_batch(batch)
        self._refuse_active_dropout()
        job = self._job
        try:
            self.wait()
        except BaseException:
            # the previous batch's work failed: store this batch all the same, as the synchronous hook
            # stores its batch before its updates raise, and give the acting policy the updates made
            # before the error, as the synchronous hook's policy has them (once the worker is done)
            if job is None or job.done():
                self._publish()
                self.ingest(batch)
            raise
        stats = self.log_batch(batch)
        self.ingest(batch)  # also syncs the learner's train/eval mode
        if self._queue:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="adaol")
            self._job = self._executor.submit(self._drain, self._caller_autocast())
        return stats

    def _caller_autocast(self) -> tuple[str, torch.dtype] | None:
        """The autocast the calling thread runs under for the policy's device, if any."""
        device = next(self.policy.parameters()).device.type
        return (device, torch.get_autocast_dtype(device)) if torch.is_autocast_enabled(device) else None

    def _refuse_active_dropout(self) -> None:
        # the worker would draw dropout masks from the process-global RNG, concurrently with the
        # control thread: the adapters would depend on the thread timing
        active = [name for name, m in self.policy.named_modules()
                  if isinstance(m, torch.nn.modules.dropout._DropoutNd) and m.p > 0 and m.training]
        if active:
            raise ValueError(f"AdaOLHook(background=True): the policy is in train mode with active dropout "
                             f"({active[0]!r}{' ...' if len(active) > 1 else ''}, e.g. LoRA dropout > 0), whose masks "
                             "the worker thread would draw from the process-global RNG: not reproducible. Put the "
                             "policy in eval mode (as run_adaol_protocol does), use LoRA dropout=0, or background=False")

    def log_batch(self, batch: TensorDictBase | None = None) -> dict[str, Any]:
        """``post_steps_log`` stage: counters and this batch's mean discrepancy (``adaol/...`` keys for a Trainer)."""
        records, self._batch_records = self._batch_records, []
        out: dict[str, Any] = dict(self.counters)
        for key in ("discrepancy", "force_discrepancy"):
            values = [r[key] for r in records if key in r]
            if values:
                out[key] = sum(values) / len(values)
        out["batch_samples"] = len(records)
        return out

    def _trainer_log(self, batch: TensorDictBase) -> dict[str, float]:
        self._publish()  # a background hook driven by a Trainer updates in the trainer's thread
        return {f"adaol/{k}": float(v) for k, v in self.log_batch(batch).items()}

    # -- torchrl Trainer ------------------------------------------------------------------------------
    def register(self, trainer: Trainer, name: str = "adaol") -> None:
        if trainer.optimization_stepper is not self.stepper or trainer.optim_steps_per_batch is not None:
            raise ValueError("AdaOLHook.register: build the Trainer with optimization_stepper=hook.stepper and "
                             "optim_steps_per_batch=None (see make_adaol_trainer)")
        trainer.register_op("batch_process", self.ingest)
        trainer.register_op("process_optim_batch", self._trainer_next_sample)
        trainer.register_op("post_steps_log", self._trainer_log)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        """Adapters, pre-trained adapters, optimiser (and its name), counters, record count and the
        outlier history (not the step buffer)."""
        self.wait()
        return {
            "adapters": [p.detach().clone() for p in self.params],
            "pretrained": [p.clone() for p in self._pretrained],
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),  # a snapshot: not the live moments
            "optimizer_name": self._optimizer_name,
            "counters": dict(self.counters),
            "records": self.records,
            "losses": list(self._losses),
            "frozen": self.frozen,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Resume from :meth:`state_dict`; all or nothing: everything is checked before anything is set.

        The adapters and pre-trained adapters must fit the policy's LoRA parameters (count and
        shapes), the optimiser must be of the hook's kind (``optimizer_name``; older states without
        it are told apart by their parameter groups). The optimiser's state (moments, step counts)
        is restored (copied), but its settings are the hook's ``lr`` and ``optimizer_kwargs``, not the
        saved ones: a hook built with another ``lr`` resumes at its own (as a Trainer resumed with
        another ``optim.lr``), and a later :meth:`reset` keeps them."""
        self.wait()
        where = "AdaOLHook.load_state_dict"
        n = len(self.params)
        for key in ("adapters", "pretrained"):
            given = state_dict[key]
            wrong = [i for i, (a, p) in enumerate(zip(given, self.params))
                     if not isinstance(a, torch.Tensor) or a.shape != p.shape]
            if len(given) != n or wrong:
                detail = (f"{len(given)} tensors for {n}" if len(given) != n else
                          f"tensor {wrong[0]} of shape {tuple(getattr(given[wrong[0]], 'shape', ()))} for "
                          f"{tuple(self.params[wrong[0]].shape)}")
                raise ValueError(f"{where}: {key!r} do not fit the policy's {n} LoRA parameters ({detail})")
        saved = state_dict.get("optimizer_name", _optimizer_kind(state_dict["optimizer"]))
        if saved is not None and saved != self._optimizer_name:
            raise ValueError(f"{where}: the state holds a {saved!r} optimiser, the hook uses {self._optimizer_name!r}")
        optimizer = self._make_optimizer()
        own = [{k: v for k, v in g.items() if k != "params"} for g in optimizer.param_groups]
        refuse_other_state_layout(state_dict["optimizer"], own, where)
        # a copy (the loaded optimiser would share the given moments and steps); raises on groups
        # that do not fit, before any copy
        optimizer.load_state_dict(copy.deepcopy(state_dict["optimizer"]))
        for group, settings in zip(optimizer.param_groups, own):
            group.update(settings)  # the hook's lr and optimizer_kwargs win over the saved ones
        counters = {name: int(state_dict["counters"].get(name, 0)) for name in COUNTERS}
        # older states have no record count: every transition counted was recorded, up to the queue
        records = int(state_dict.get("records", counters["samples"]))
        losses = deque((float(v) for v in state_dict["losses"]), maxlen=self.outlier_window)
        frozen = bool(state_dict["frozen"])
        torch.Generator().set_state(state_dict["generator"])  # a bad generator state raises here, before any copy
        with torch.no_grad():
            for p, a in zip(self.params, state_dict["adapters"]):
                p.copy_(a)
            for p0, a in zip(self._pretrained, state_dict["pretrained"]):
                p0.copy_(a)
        self.optimizer = optimizer
        self.counters, self.records, self._losses, self.frozen = counters, records, losses, frozen
        self.generator.set_state(state_dict["generator"])
        self._publish()


def _optimizer_kind(state: dict[str, Any]) -> str | None:
    """``"adam"`` / ``"sgd"`` from an optimiser state's parameter groups (states saved before the name was)."""
    groups = state.get("param_groups") or [{}]
    if "betas" in groups[0]:
        return "adam"
    if "momentum" in groups[0]:
        return "sgd"
    return None


def _refuse_inference_mode(where: str) -> None:
    """Online updates need autograd: refuse ``torch.inference_mode()`` before any state changes."""
    if torch.is_inference_mode_enabled():
        raise RuntimeError(f"{where}: called inside torch.inference_mode(), where the online updates cannot compute "
                           "gradients (and the collected steps become inference tensors); call it outside "
                           "inference_mode (torch.no_grad() is fine: the updates enable gradients themselves)")


def _same_shape(what: str, imagined: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """``imagined`` itself; raises when its shape is not ``real``'s (a difference would broadcast silently)."""
    if imagined.shape != real.shape:
        raise ValueError(f"AdaOLHook.discrepancy: imagined {what} of shape {tuple(imagined.shape)} do not match "
                         f"the real {what} of shape {tuple(real.shape)}")
    return imagined


def _shadow_policy(policy: AdaWorldPolicy) -> AdaWorldPolicy:
    """A deep copy of ``policy`` whose LoRA parameters are its own and whose other parameters and
    buffers are the very tensors of ``policy`` (frozen base weights: shared, not copied)."""
    lora = {id(p) for p in lora_parameters(policy)}
    memo = {id(t): t for t in (*policy.parameters(), *policy.buffers()) if id(t) not in lora}
    shadow = copy.deepcopy(policy, memo)
    if any(p.requires_grad for p in shadow.parameters() if id(p) in memo):
        raise ValueError("AdaOLHook(background=True): the base weights must be frozen (only LoRA trains)")
    return shadow


def make_adaol_trainer(collector, hook: AdaOLHook, *, total_frames: int, logger=None, log_interval: int = 1,
                       progress_bar: bool = False, **kwargs) -> Trainer:
    """A torchrl :class:`~torchrl.trainers.Trainer` that adapts online with ``hook`` on ``collector``'s batches.

    The stepper owns its optimiser (no deprecated ``optimizer=`` path); ``optim_steps_per_batch=None``
    lets the hook decide how many updates a batch gets (``updates_per_sample`` per completed transition).
    """
    trainer = Trainer(collector=collector, total_frames=total_frames, frame_skip=1, optim_steps_per_batch=None,
                      loss_module=hook.loss, optimization_stepper=hook.stepper, logger=logger,
                      log_interval=log_interval, progress_bar=progress_bar, **kwargs)
    hook.register(trainer)
    return trainer
