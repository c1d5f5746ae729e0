"""AWPLoss: one flow-matching loss over both modes (paper eq. 1-3).

Per sample, mode I ("act") with probability ``p_action``, else mode II ("imagine"). The flow time t
is sampled per sample (logit-normal by default), targets are noised ``x_t = (1-t) x0 + t eps`` and
the model's velocity is regressed onto ``v = eps - x0`` on *target* tokens only (for a stream of
``x0_prediction`` below ``X0_T_MIN``, onto ``(x_t - x0) / X0_T_MIN``: its velocity there is
``(x_t - x0_hat) / X0_T_MIN``, so the clean sample stays the minimiser):

    loss_action      = (n_I / B)  * w_a  * MSE over the action chunk (padded steps excluded)
    loss_world_model = (n_II / B) * w_wm * MSE over the future latents
    loss_force       = (n_II / B) * w_f  * MSE over the future force

so that their sum is, in expectation, ``p_a L1 + (1 - p_a) L2``. Near an episode's end the window's
future frames and force repeat the last observation (docs/data_contract.md) while the chunk repeats
the last action: L1 leaves those padded actions out, L2 keeps the padded futures on purpose — they
teach the world model that the scene rests once the commanded position holds (PushT's PD target,
the contact arm at its last pose); ``action_is_pad`` marks which of them are padding. Noise is sampled explicitly here
(TorchRL's loss metaclass runs forward in deterministic exploration mode).
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from awp_rl.modules.policy import X0_T_MIN, AdaWorldPolicy, AWPKeys, Prepared
from awp_rl.modules.sampler import Flow, expand_mask

TIME_SAMPLERS = ("logit_normal", "uniform")
MODE_SPLITS = ("bernoulli", "exact")


def _subset(p: Prepared, idx: torch.Tensor) -> Prepared:
    out = Prepared(batch=int(idx.numel()))
    for f in fields(Prepared):
        value = getattr(p, f.name)
        if isinstance(value, torch.Tensor):
            setattr(out, f.name, value[idx])
    return out


class AWPLoss(LossModule):
    """Joint flow-matching loss of :class:`~awp_rl.modules.AdaWorldPolicy`.

    Args:
        policy: the composite policy.

    Keyword Args:
        p_action: probability of mode I per sample (1.0 = action expert only, the paper's
            "w/o world-model supervision"; 0.0 = mode II only, the AdaOL loss).
        mode_split: how the batch is split between the modes. ``"bernoulli"``: each sample draws
            its mode independently (the number in mode I varies from step to step).
            ``"exact"``: ``p_action * B`` samples (stochastically rounded) of a random permutation
            take mode I: each sample still has probability ``p_action``, but the two halves keep
            one or two sizes, so a compiled model (:meth:`AdaWorldPolicy.compile_blocks`) does not
            recompile every step.
        time_sampling: ``"logit_normal"`` (t = sigmoid(N(mean, std))) or ``"uniform"``.
        logit_mean, logit_std: parameters of the logit-normal.
        action_weight, world_model_weight, force_weight: loss weights.
        generator: optional RNG for modes, times and noise (reproducible losses).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
        >>> policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8))
        >>> loss_fn = AWPLoss(policy, p_action=0.5)
        >>> td = TensorDict({"pixels": torch.randint(0, 255, (4, 2, 3, 32, 32), dtype=torch.uint8),
        ...                  ("next", "pixels"): torch.randint(0, 255, (4, 2, 3, 32, 32), dtype=torch.uint8),
        ...                  "state": torch.randn(4, 2, 2), "action": torch.randn(4, 8, 2)}, batch_size=[4])
        >>> losses = loss_fn(td)
        >>> sorted(k for k in losses.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_force', 'loss_world_model']
        >>> sum(losses[k] for k in ("loss_action", "loss_world_model", "loss_force")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (defaults follow :class:`~awp_rl.modules.AWPKeys`).

        Attributes:
            views: camera keys (history frames; future frames under ``("next", view)``).
            state: robot state key.
            force: force-torque key (future force under ``("next", force)``).
            action: the demonstrated action chunk.
            text: text embedding key.
            action_is_pad: bool mask of padded action steps.
        """

        views: tuple = ("pixels",)
        state: NestedKey = "state"
        force: NestedKey = "force"
        action: NestedKey = "action"
        text: NestedKey = "text_embedding"
        action_is_pad: NestedKey = "action_is_pad"

    default_keys = _AcceptedKeys

    def __init__(self, policy: AdaWorldPolicy, *, p_action: float = 0.5, time_sampling: str = "logit_normal",
                 logit_mean: float = 0.0, logit_std: float = 1.0, action_weight: float = 1.0,
                 world_model_weight: float = 1.0, force_weight: float = 1.0, mode_split: str = "bernoulli",
                 generator: torch.Generator | None = None) -> None:
        if not isinstance(policy, AdaWorldPolicy):
            raise TypeError(f"AWPLoss: expected an AdaWorldPolicy, got {type(policy).__name__}")
        if not 0.0 <= p_action <= 1.0:
            raise ValueError(f"AWPLoss: p_action must be in [0, 1], got {p_action}")
        if time_sampling not in TIME_SAMPLERS:
            raise ValueError(f"AWPLoss: time_sampling must be one of {TIME_SAMPLERS}, got {time_sampling!r}")
        if mode_split not in MODE_SPLITS:
            raise ValueError(f"AWPLoss: mode_split must be one of {MODE_SPLITS}, got {mode_split!r}")
        if p_action > 0 and not policy.has("action"):
            raise ValueError("AWPLoss: p_action > 0 needs an action expert in the policy")
        if p_action < 1 and not (policy.has("world_model") or policy.has("force")):
            raise ValueError("AWPLoss: p_action < 1 needs a world model or a force predictor in the policy")
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.policy = policy
        self.p_action = p_action
        self.time_sampling = time_sampling
        self.mode_split = mode_split
        self.logit_mean = logit_mean
        self.logit_std = logit_std
        self.weights = {"action": action_weight, "world_model": world_model_weight, "force": force_weight}
        self.generator = generator
        pk = policy.keys
        self.set_keys(views=pk.views, state=pk.state, force=pk.force, action=pk.action, text=pk.text,
                      action_is_pad=pk.action_is_pad)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        # exactly what forward reads: the future only when mode II can be drawn, the action only
        # with an action expert
        k, policy, future = self.tensor_keys, self.policy, self.p_action < 1
        keys = []
        if policy.has("world_model"):
            keys += list(k.views) + ([("next", v) for v in k.views] if future else [])
        if policy.has("action"):
            keys.append(k.action)
        if policy._uses_state():
            keys.append(k.state)
        if policy.has("force"):
            keys += [k.force] + ([("next", k.force)] if future else [])
        return keys

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    @property
    def out_keys(self):
        return ["loss_action", "loss_world_model", "loss_force"]

    @out_keys.setter
    def out_keys(self, value):
        self._out_keys = value

    def _policy_keys(self) -> AWPKeys:
        k = self.tensor_keys
        return replace(self.policy.keys, views=tuple(k.views), state=k.state, force=k.force, action=k.action,
                       text=k.text, action_is_pad=k.action_is_pad)

    def sample_time(self, n: int, device) -> torch.Tensor:
        if self.time_sampling == "uniform":
            return torch.rand(n, generator=self.generator).to(device)
        z = torch.randn(n, generator=self.generator) * self.logit_std + self.logit_mean
        return torch.sigmoid(z).to(device)

    def sample_modes(self, b: int) -> torch.Tensor:
        """Bool ``[b]``: which samples of a batch take mode I (see ``mode_split``)."""
        if self.mode_split == "bernoulli":
            return torch.rand(b, generator=self.generator) < self.p_action
        expected = self.p_action * b
        n_act = int(expected) + int(float(torch.rand((), generator=self.generator)) < expected - int(expected))
        mode_act = torch.zeros(b, dtype=torch.bool)
        mode_act[torch.randperm(b, generator=self.generator)[:n_act]] = True
        return mode_act

    def _flow_loss(self, p: Prepared, mode: str, weights: dict[str, torch.Tensor | None]) -> dict[str, torch.Tensor]:
        """Noise the targets of ``mode``'s flow at random t, predict, masked MSE per stream."""
        flow = self.policy.flow(p, mode)
        t = self.sample_time(p.batch, p.latents.device if p.latents is not None else next(iter(flow.values()))[0].device)
        noisy: Flow = {}
        targets = {}
        for name, (x0, mask) in flow.items():
            eps = torch.randn(x0.shape, generator=self.generator).to(x0)
            tb = t.view(-1, *([1] * (x0.dim() - 1)))
            known = expand_mask(mask, x0)
            noisy[name] = (torch.where(known, x0, (1 - tb) * x0 + tb * eps), mask)
            targets[name] = eps - x0
            if name in self.policy.x0_prediction:  # below X0_T_MIN the velocity is (x_t - x0_hat) / X0_T_MIN:
                # its target is x0's velocity in that form, so that x0_hat = x0 stays the minimiser
                small = tb < X0_T_MIN
                targets[name] = torch.where(small, (noisy[name][0] - x0) / X0_T_MIN, targets[name])
        v = self.policy.velocity(noisy, t, p.state, p.text)
        out = {}
        for name, w in weights.items():
            if name not in flow:
                continue
            x0, mask = flow[name]
            sel = ~mask.bool()  # target tokens
            if w is not None:
                sel = sel & w
            sel = expand_mask(sel, x0).expand_as(x0)
            err = (v[name].float() - targets[name].float()).pow(2)
            out[name] = (err * sel).sum() / sel.sum().clamp_min(1)  # masked mean (0 without targets), no indexing
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        policy = self.policy
        p = policy.prepare(tensordict, future=self.p_action < 1, action=policy.has("action"), keys=self._policy_keys())
        b = p.batch
        if b == 0:  # a mean over no samples (the policy acts on empty batches; training on one is a bug upstream)
            raise ValueError(f"AWPLoss: the batch holds no samples (batch_size {list(tensordict.batch_size)})")
        device = p.action.device if p.action is not None else (p.latents.device if p.latents is not None else p.force.device)
        mode_act = self.sample_modes(b).to(device)
        zero = torch.zeros((), device=device)
        losses = {"action": zero, "world_model": zero, "force": zero}
        n_act = int(mode_act.sum())
        if n_act > 0:
            sub = _subset(p, mode_act.nonzero().squeeze(1))
            out = self._flow_loss(sub, "act", {"action": ~sub.action_is_pad})
            losses["action"] = out["action"] * (n_act / b)
        if n_act < b:
            sub = _subset(p, (~mode_act).nonzero().squeeze(1))
            out = self._flow_loss(sub, "imagine", {"world_model": None, "force": None})
            for name in ("world_model", "force"):
                if name in out:
                    losses[name] = out[name] * ((b - n_act) / b)
        result = {f"loss_{n}": self.weights[n] * l for n, l in losses.items()}
        result["fraction_act"] = torch.tensor(n_act / b, device=device)
        return TensorDict(result, batch_size=[])
