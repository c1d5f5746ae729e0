"""AdaWorldPolicy: world model, action expert and force predictor joined layer by layer.

Data flow (paper §Methodology)::

    pixels [B,T_c,3,H,W] per view --tokenizer E--> latents [B,V,T_c,C,h,w] --+
    force  [B,T_c,6]  (normalised) ------------------------------------------+--> streams --> velocities
    action [B,T_a,A]  (normalised; noise in mode I, known in mode II) -------+      ^
    state [B,S], text [B,L,Dt] --> shared conditioning (adaLN of every stream) -----+

    mode I  "act":     history known, action tokens = targets          -> action [B,T_a,A]
    mode II "imagine": history + action known, future latents/force = targets
                       -> ("next","latents_imagined") [B,V,T_f,C,h,w], ("next","force_imagined") [B,T_a,6]

Every token carries a mask (1 known, 0 target). Known tokens enter clean at flow time ``t_known``
(~0) and are copied back after the last Euler step.
"""
from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from awp_rl._checks import is_int
from awp_rl.modules.action_expert import ActionExpert
from awp_rl.modules.config import Horizons, StreamConfig
from awp_rl.modules.force_predictor import ForcePredictor
from awp_rl.modules.fusion import (FUSIONS, attention_mask, group_index, owner_mask, run_blocks, scatter_groups,
                                   select_groups)
from awp_rl.modules.sampler import Flow, euler_sample
from awp_rl.modules.stream import StreamModule, StreamTokens
from awp_rl.modules.tokenizers import Tokenizer
from awp_rl.modules.world_model import WorldModel

STREAMS = ("world_model", "action", "force")
X0_T_MIN = 0.05  # x0-prediction in training: v = (x_t - x0_hat) / max(t, X0_T_MIN)
# keys added to config() after the first checkpoints were written, with the value that reproduces
# those older files' behaviour (from_config and load_checkpoint fill them in)
CONFIG_DEFAULTS: dict[str, Any] = {"x0_prediction": []}


@dataclass(frozen=True)
class AWPKeys:
    """Tensordict keys the policy reads and writes (TorchRL style: keys are configuration)."""

    views: tuple = ("pixels",)
    state: Any = "state"
    force: Any = "force"
    action: Any = "action"
    text: Any = "text_embedding"
    action_is_pad: Any = "action_is_pad"
    imagined_latents: Any = ("next", "latents_imagined")
    imagined_force: Any = ("next", "force_imagined")

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", tuple(self.views))
        if not self.views:
            raise ValueError("AWPKeys.views must name at least one camera key")


@dataclass
class Prepared:
    """A batch read from a tensordict and brought to model space (normalised, tokenised)."""

    batch: int
    latents: torch.Tensor | None = None  # [B, V, T_c, C, h, w]
    future_latents: torch.Tensor | None = None  # [B, V, T_f, C, h, w]
    state: torch.Tensor | None = None  # [B, S]
    text: torch.Tensor | None = None  # [B, L, Dt]
    force: torch.Tensor | None = None  # [B, T_fh, F]
    future_force: torch.Tensor | None = None  # [B, T_a, F]
    action: torch.Tensor | None = None  # [B, T_a, A]
    action_is_pad: torch.Tensor | None = None  # [B, T_a] bool
    extra: dict = field(default_factory=dict)


def _shape_error(key, got, expected: str) -> ValueError:
    return ValueError(f"key {key!r}: expected shape {expected}, got {tuple(got)}")


class AdaWorldPolicy(TensorDictModuleBase):
    """The AWP composite: any subset of the three streams, joined by a fusion of choice.

    Args:
        world_model: a :class:`~awp_rl.modules.world_model.WorldModel` (or ``None``).
        action_expert: an :class:`~awp_rl.modules.action_expert.ActionExpert` (or ``None``).
        force_predictor: a :class:`~awp_rl.modules.force_predictor.ForcePredictor` (or ``None``).

    Keyword Args:
        tokenizer: image encoder/decoder E(.) (required with a world model); the policy freezes it
            (train it beforehand with its own ``loss``).
        horizons: history / action horizon / imagined frames / frame stride.
        fusion: ``"mmsa"`` (default), ``"cross_attention"`` or ``"concat"``.
        num_steps: Euler steps of the sampler (2, 5, 10, 20 ...).
        normalizers: ``nn.ModuleDict`` {"action"|"state"|"force": normaliser with
            ``normalize``/``unnormalize``}; missing entries mean identity. Saved with the model.
        keys: :class:`AWPKeys`.
        t_known: flow time of known tokens (Cosmos conditions at sigma = 1e-4).
        known_attends_known: known tokens attend only to known tokens (allows caching their K/V).
        x0_prediction: streams whose network outputs the clean sample x0 instead of the velocity
            (the velocity ``(x_t - x0_hat) / t`` is derived from it, with t floored at
            :data:`X0_T_MIN` in training, unfloored in the sampler). For a world model whose
            tokens carry more values than its width (pixel patches: 8x8x3x2x2 = 768 values per
            token into a 64-wide ``tiny`` stream), v = eps - x0 cannot pass through the stream
            (the noise has full rank) while x0 (clean frames, low-dimensional) can — the argument
            of Li & He, "Back to Basics: Let Denoising Generative Models Denoise" (2025).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
        >>> policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8), action_dim=2, state_dim=2)
        >>> td = TensorDict({"pixels": torch.randint(0, 255, (3, 2, 3, 32, 32), dtype=torch.uint8),
        ...                  "state": torch.randn(3, 2, 2)}, batch_size=[3])
        >>> policy.act(td)["action"].shape
        torch.Size([3, 8, 2])
        >>> policy.imagine(td)["next", "latents_imagined"].shape
        torch.Size([3, 1, 2, 192, 4, 4])
    """

    def __init__(self, world_model: WorldModel | None = None, action_expert: ActionExpert | None = None,
                 force_predictor: ForcePredictor | None = None, *, tokenizer: Tokenizer | None = None,
                 horizons: Horizons | None = None, fusion: str = "mmsa", num_steps: int = 10,
                 normalizers: nn.ModuleDict | None = None, keys: AWPKeys | None = None, t_known: float = 1e-4,
                 known_attends_known: bool = False, x0_prediction: tuple[str, ...] | list[str] = ()) -> None:
        super().__init__()
        given = {"world_model": world_model, "action": action_expert, "force": force_predictor}
        expected = {"world_model": WorldModel, "action": ActionExpert, "force": ForcePredictor}
        for name, mod in given.items():
            if mod is not None and not isinstance(mod, expected[name]):
                raise TypeError(f"AdaWorldPolicy: {name} must be a {expected[name].__name__}, got {type(mod).__name__}")
        streams = {n: m for n, m in given.items() if m is not None}
        if not streams:
            raise ValueError("AdaWorldPolicy needs at least one stream (world_model, action_expert, force_predictor)")
        if fusion not in FUSIONS:
            raise ValueError(f"AdaWorldPolicy: unknown fusion {fusion!r}; expected one of {FUSIONS}")
        if not is_int(num_steps) or num_steps < 1:
            raise ValueError(f"AdaWorldPolicy: num_steps must be an int >= 1, got {num_steps!r}")
        if not 0.0 <= float(t_known) < 1.0:  # NaN fails too
            raise ValueError(f"AdaWorldPolicy: t_known (the flow time of the known tokens) must be in [0, 1), got {t_known!r}")
        unknown = [n for n in x0_prediction if n not in streams]
        if unknown:
            raise ValueError(f"AdaWorldPolicy: x0_prediction names {unknown}, expected streams of this policy {list(streams)}")
        cfgs = {n: m.cfg for n, m in streams.items()}
        heads = {(c.num_heads, c.head_dim) for c in cfgs.values()}
        if len(heads) > 1:
            raise ValueError(f"AdaWorldPolicy: joined streams must share (num_heads, head_dim), got "
                             f"{ {n: (c.num_heads, c.head_dim) for n, c in cfgs.items()} }")
        state_dims = {n: c.state_dim for n, c in cfgs.items() if c.state_dim}
        if len(set(state_dims.values())) > 1:  # one state conditions every stream (prepare reads one width)
            raise ValueError(f"AdaWorldPolicy: the streams that read the state must share its state_dim, got {state_dims}")
        depths = {c.depth for c in cfgs.values()}
        if len(depths) > 1 and fusion != "concat":
            raise ValueError(f"AdaWorldPolicy: joined streams must have equal depth, got { {n: c.depth for n, c in cfgs.items()} }")
        if world_model is not None:
            if tokenizer is None:
                raise ValueError("AdaWorldPolicy: a world model needs a tokenizer (e.g. PixelPatchTokenizer)")
            if tokenizer.latent_channels != world_model.cfg.in_channels:
                raise ValueError(f"AdaWorldPolicy: tokenizer gives {tokenizer.latent_channels} latent channels but the "
                                 f"world model expects in_channels={world_model.cfg.in_channels}")
        self.streams = nn.ModuleDict(streams)
        if tokenizer is not None:  # trained on its own beforehand (tokenizer.loss); frozen inside the policy
            tokenizer.requires_grad_(False)
        self.tokenizer = tokenizer
        self.horizons = horizons or Horizons()
        self.fusion = fusion
        self.num_steps = int(num_steps)
        if normalizers is None:
            from awp_rl.data.normalizers import Normalizers

            normalizers = Normalizers()
        self.normalizers = normalizers
        self.keys = keys or AWPKeys()
        self.t_known = t_known
        self.known_attends_known = known_attends_known
        self.x0_prediction = tuple(x0_prediction)
        # the two passes of cached sampling: known tokens once per chunk, targets every step (compile_sampling)
        self._known_blocks = self._step_blocks = run_blocks
        self._full_blocks = run_blocks  # the uncached pass (training and sampling); compile_blocks(), for_inference()
        self._autocast_dtype: torch.dtype | None = None  # an inference copy in reduced precision (for_inference)
        self._frozen_versions: int | None = None  # weight versions an inference copy was compiled with
        self.primary = next(iter(streams))
        if fusion == "concat":
            # one shared set of blocks (the primary stream's); the others keep embedder + final layer
            d = cfgs[self.primary].dim
            self.concat_heads = nn.ModuleDict({n: streams[n].module.without_blocks() for n in streams if n != self.primary})
            self.concat_in = nn.ModuleDict({n: (nn.Linear(cfgs[n].dim, d) if cfgs[n].dim != d else nn.Identity())
                                            for n in self.concat_heads})
            self.concat_out = nn.ModuleDict({n: (nn.Linear(d, cfgs[n].dim) if cfgs[n].dim != d else nn.Identity())
                                             for n in self.concat_heads})
            self.streams = nn.ModuleDict({self.primary: streams[self.primary]})
        self.in_keys = self._in_keys()
        if self.has("action"):
            self.out_keys = [self.keys.action]
        else:  # no action expert: the policy imagines
            self.out_keys = ([self.keys.imagined_latents] if self.has("world_model") else []) + (
                [self.keys.imagined_force] if self.has("force") else [])

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str, *, tokenizer: Tokenizer | None, action_dim: int = 2, state_dim: int | None = 2,
                    force_dim: int = 6, with_world_model: bool = True, with_action: bool = True,
                    with_force: bool = False, horizons: Horizons | None = None, device=None, **kwargs) -> "AdaWorldPolicy":
        """Build the streams of a named preset (``tiny``, ``small``, ``paper``, ``paper_sim``).

        ``device="meta"`` builds without allocating (parameter counts of ``paper``)."""
        from awp_rl.modules.config import preset

        latent = tokenizer.latent_channels if tokenizer is not None else 16
        sizes = preset(name, latent_channels=latent, action_dim=action_dim, force_dim=force_dim, state_dim=state_dim)
        with torch.device(device) if device is not None else _nullcontext():
            wm = WorldModel(sizes.world_model) if with_world_model else None
            ae = ActionExpert(sizes.action_expert) if with_action else None
            fp = ForcePredictor(sizes.force_predictor) if with_force and sizes.force_predictor is not None else None
        if with_force and sizes.force_predictor is None:
            raise ValueError(f"preset {name!r} has no force predictor")
        return cls(wm, ae, fp, tokenizer=tokenizer, horizons=horizons or sizes.horizons, **kwargs)

    def config(self) -> dict[str, Any]:
        """Everything needed to rebuild this policy (stored in checkpoints)."""
        cfgs = {n: m.cfg.to_dict() for n, m in self.streams.items()}
        if self.fusion == "concat":
            cfgs.update({n: h.cfg.to_dict() for n, h in self.concat_heads.items()})
        return {
            "streams": {n: cfgs[n] for n in STREAMS if n in cfgs},
            "tokenizer": self.tokenizer.config() if self.tokenizer is not None else None,
            "horizons": asdict(self.horizons),
            "fusion": self.fusion,
            "num_steps": self.num_steps,
            "keys": asdict(self.keys),
            "t_known": self.t_known,
            "known_attends_known": self.known_attends_known,
            "x0_prediction": list(self.x0_prediction),
            "normalizers": self.normalizers.spec() if hasattr(self.normalizers, "spec") else {},
        }

    @classmethod
    def from_config(cls, config: dict[str, Any], normalizers: nn.ModuleDict | None = None) -> "AdaWorldPolicy":
        """Rebuild from :meth:`config` (weights and normaliser statistics come from a state dict)."""
        from awp_rl.data.normalizers import Normalizers
        from awp_rl.modules.tokenizers import make_tokenizer

        config = {**CONFIG_DEFAULTS, **config}
        if normalizers is None:
            normalizers = Normalizers.from_spec(config.get("normalizers") or {})

        streams = config["streams"]
        mods = {
            "world_model": WorldModel(StreamConfig.from_dict(streams["world_model"])) if "world_model" in streams else None,
            "action_expert": ActionExpert(StreamConfig.from_dict(streams["action"])) if "action" in streams else None,
            "force_predictor": ForcePredictor(StreamConfig.from_dict(streams["force"])) if "force" in streams else None,
        }
        def nested(v):  # JSON lists back to (nested) key tuples: views=[["obs", "pixels"]] -> (("obs", "pixels"),)
            return tuple(nested(x) for x in v) if isinstance(v, (list, tuple)) else v

        keys = {k: nested(v) for k, v in dict(config["keys"]).items()}
        return cls(**mods, tokenizer=make_tokenizer(config["tokenizer"]) if config["tokenizer"] else None,
                   horizons=Horizons(**config["horizons"]), fusion=config["fusion"], num_steps=config["num_steps"],
                   normalizers=normalizers, keys=AWPKeys(**keys), t_known=config["t_known"],
                   known_attends_known=config["known_attends_known"],
                   x0_prediction=tuple(config["x0_prediction"]))

    def _in_keys(self) -> list:
        keys = []
        if self.has("world_model"):
            keys += list(self.keys.views)
        if self._uses_state():
            keys.append(self.keys.state)
        if self.has("force"):
            keys.append(self.keys.force)
        return keys

    def has(self, name: str) -> bool:
        return name in self.streams or (self.fusion == "concat" and name in self.concat_heads)

    def net(self, name: str):
        if name in self.streams:
            return self.streams[name].module
        return self.concat_heads[name]

    def stream_names(self) -> list[str]:
        return [n for n in STREAMS if self.has(n)]

    def _uses_state(self) -> bool:
        return any(self.net(n).cfg.state_dim for n in self.stream_names())

    # -- reading a tensordict ------------------------------------------------------------------
    def _norm(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return self.normalizers[key].normalize(x) if key in self.normalizers else x

    def _unnorm(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return self.normalizers[key].unnormalize(x) if key in self.normalizers else x

    @staticmethod
    def _get(td: TensorDictBase, key):
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"AdaWorldPolicy: the tensordict has no key {key!r} (keys: {sorted(map(str, td.keys(True, True)))})")
        return value

    def _seq(self, td, key, steps: int, feat: int | None, what: str, batch: int) -> torch.Tensor:
        """Read ``[B, steps, feat]`` (``[B, feat]`` allowed when steps == 1)."""
        x = self._get(td, key)
        if not x.is_floating_point():
            raise TypeError(f"key {key!r}: expected a floating-point tensor, got {x.dtype}")
        x = x.reshape(batch, *x.shape[td.batch_dims:])
        if x.dim() == 2 and steps == 1:
            x = x.unsqueeze(1)
        if x.dim() != 3 or x.shape[1] < steps or (feat is not None and x.shape[2] != feat):
            raise _shape_error(key, x.shape, f"[B, {steps}, {feat if feat is not None else 'F'}] ({what})")
        x = x.to(self._dtype())  # e.g. float64 from numpy: compute in the model's dtype
        return x[:, -steps:] if what.startswith("history") else x[:, :steps]

    def _frames(self, td, key, steps: int, batch: int, history: bool) -> torch.Tensor:
        x = self._get(td, key)
        x = x.reshape(batch, *x.shape[td.batch_dims:])
        if x.dim() == 4 and steps == 1:
            x = x.unsqueeze(1)
        if x.dim() != 5 or x.shape[2] != 3 or x.shape[1] < steps:
            raise _shape_error(key, x.shape, f"[B, {steps}, 3, H, W] ({'history' if history else 'future'} frames)")
        if x.dtype != torch.uint8 and not x.is_floating_point():
            raise TypeError(f"key {key!r}: expected uint8 or float pixels, got {x.dtype}")
        if x.is_floating_point():
            x = x.float()
        return x[:, -steps:] if history else x[:, :steps]

    def _warn_no_text(self, key) -> None:
        """Once per policy: streams built to read text (a Cosmos world model's cross-attention) got none."""
        readers = {n: {f: getattr(self.net(n).cfg, f) for f in ("text_dim", "text_pool_dim") if getattr(self.net(n).cfg, f)}
                   for n in self.stream_names()}
        readers = {n: r for n, r in readers.items() if r}
        if readers:
            warnings.warn(f"AdaWorldPolicy: the streams {readers} read text, but the input has no {key!r}: they run "
                          "without it (no text cross-attention, no pooled text). Pass the prompt's embedding under that "
                          "key (awp_rl.modules.text), or build the streams with text_dim=None, text_pool_dim=None.",
                          UserWarning, stacklevel=4)
        self.__dict__["_warned_no_text"] = True

    def _text(self, text: torch.Tensor, key) -> torch.Tensor:
        """Check a text embedding [B, L, D] against every stream that reads text."""
        if not text.is_floating_point():
            raise TypeError(f"key {key!r}: expected a floating-point text embedding, got {text.dtype}")
        widths = {f"{n}.{f}": getattr(self.net(n).cfg, f) for n in self.stream_names() for f in ("text_dim", "text_pool_dim")}
        widths = {n: w for n, w in widths.items() if w}
        if text.dim() != 3 or any(text.shape[-1] != w for w in widths.values()):
            raise _shape_error(key, text.shape, f"[B, L, D] with D = {sorted(set(widths.values())) or 'any'} "
                                                f"(text width of the streams {widths})")
        return text

    @torch.no_grad()
    def encode(self, td: TensorDictBase, future: bool = False, batch: int | None = None,
               keys: AWPKeys | None = None) -> torch.Tensor:
        """Latents of the history frames (or of the future frames under ``("next", view)``): [B, V, T, C, h, w]."""
        batch = batch if batch is not None else _batch_size(td)
        h = self.horizons
        lat, shapes = [], {}
        for view in (keys or self.keys).views:
            key = ("next", view) if future else view
            frames = self._frames(td, key, h.future_frames if future else h.history, batch, history=not future)
            try:
                z = self.tokenizer.encode(frames.to(self._device()))
            except ValueError as err:
                raise ValueError(f"key {key!r} (frames {tuple(frames.shape)}): {err}") from err
            lat.append(z)
            shapes[key] = tuple(frames.shape[-2:])
        if len(set(shapes.values())) > 1:
            raise ValueError(f"all views must have the same image size, got {shapes}")
        return torch.stack(lat, dim=1).to(self._dtype())

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def _dtype(self) -> torch.dtype:
        """The dtype inputs are read in: the parameters' (a float64 model reads float64); float32 for an
        inference copy in reduced precision, whose autocast does the casting (states stay exact)."""
        if self._autocast_dtype is not None:
            return torch.float32
        return next(p.dtype for p in self.parameters() if p.is_floating_point())

    def _compute(self):
        """Autocast to the streams' dtype for an inference copy in reduced precision, else nothing."""
        if self._autocast_dtype is None:
            return _nullcontext()
        return torch.autocast(self._device().type, dtype=self._autocast_dtype)

    def prepare(self, td: TensorDictBase, *, future: bool = False, action: bool = False,
                keys: AWPKeys | None = None) -> Prepared:
        """Read history (and, if asked, the action chunk and the future) from ``td`` in model space."""
        if td.batch_dims > 1:
            raise ValueError(f"AdaWorldPolicy: expected a tensordict with at most one batch dim, got batch_size {tuple(td.batch_size)}")
        b = _batch_size(td)
        h, k = self.horizons, keys or self.keys
        p = Prepared(batch=b)
        dev = self._device()
        if self.has("world_model"):
            p.latents = self.encode(td, batch=b, keys=k)
            if future:
                p.future_latents = self.encode(td, future=True, batch=b, keys=k)
        if self._uses_state():
            state_dim = next(self.net(n).cfg.state_dim for n in self.stream_names() if self.net(n).cfg.state_dim)
            p.state = self._norm("state", self._seq(td, k.state, 1, state_dim, "history (last state)", b)[:, -1]).to(dev)
        text = td.get(k.text, None)
        if text is not None:
            p.text = self._text(text.reshape(b, *text.shape[td.batch_dims:]), k.text).to(dev, self._dtype())
        elif not self.__dict__.get("_warned_no_text", False):
            self._warn_no_text(k.text)
        if self.has("force"):
            fdim = self.net("force").cfg.in_channels
            p.force = self._norm("force", self._seq(td, k.force, h.n_force_history, fdim, "history force", b)).to(dev)
            if future:
                p.future_force = self._norm("force", self._seq(td, ("next", k.force), h.horizon, fdim, "future force", b)).to(dev)
        if action:
            adim = self.net("action").cfg.in_channels if self.has("action") else None
            p.action = self._norm("action", self._seq(td, k.action, h.horizon, adim, "action chunk", b)).to(dev)
            pad = td.get(k.action_is_pad, None)
            if pad is not None and b == 0:  # an empty batch: no flags to read
                pad = None
            if pad is not None:
                if pad.numel() % max(b, 1) or pad.numel() // max(b, 1) < h.horizon:
                    raise _shape_error(k.action_is_pad, pad.shape, f"[B, T_a] with B = {b}, T_a >= {h.horizon} (padding flags)")
                pad = pad.reshape(b, -1)
            p.action_is_pad = (pad[:, : h.horizon].bool().to(dev) if pad is not None
                               else torch.zeros(b, h.horizon, dtype=torch.bool, device=dev))
        return p

    # -- flows of the two modes ----------------------------------------------------------------
    def flow(self, p: Prepared, mode: str) -> Flow:
        """Token layout of a mode: ``{stream: (x, mask)}``: clean known entries; targets hold the
        data when ``p`` has it (training) and zeros otherwise (sampling replaces them by noise).

        Mode ``"act"``: history latents/force known, action = target (future frames absent, so
        they take no part). Mode ``"imagine"``: history and action known, future latents/force = targets.
        """
        if mode not in ("act", "imagine"):
            raise ValueError(f"mode must be 'act' or 'imagine', got {mode!r}")
        b, h = p.batch, self.horizons
        dev = self._device()
        flow: Flow = {}
        if mode == "act" and not self.has("action"):
            raise ValueError("mode 'act' needs an action expert")
        if mode == "imagine" and not (self.has("world_model") or self.has("force")):
            raise ValueError("mode 'imagine' needs a world model or a force predictor")
        if self.has("world_model"):
            hist = p.latents
            ones = torch.ones(hist.shape[:3], device=dev)
            if mode == "act":
                flow["world_model"] = (hist, ones)
            else:
                fut = p.future_latents if p.future_latents is not None else torch.zeros(
                    hist.shape[0], hist.shape[1], self._future_latent_frames(), *hist.shape[3:], device=dev, dtype=hist.dtype)
                mask = torch.cat([ones, torch.zeros(fut.shape[:3], device=dev)], dim=2)
                flow["world_model"] = (torch.cat([hist, fut.to(hist.dtype)], dim=2), mask)
        if self.has("action"):
            a_dim = self.net("action").cfg.in_channels
            if mode == "act":  # targets: the demonstrated chunk when given (training), else zeros (sampling)
                x = p.action if p.action is not None else torch.zeros(b, h.horizon, a_dim, device=dev, dtype=self._dtype())
                flow["action"] = (x, torch.zeros(b, h.horizon, device=dev))
            else:
                if p.action is None:
                    raise KeyError(f"mode 'imagine' needs the action chunk under {self.keys.action!r}")
                flow["action"] = (p.action, torch.ones(b, h.horizon, device=dev))
        if self.has("force"):
            hist = p.force
            ones = torch.ones(hist.shape[:2], device=dev)
            if mode == "act":
                flow["force"] = (hist, ones)
            else:
                fut = p.future_force if p.future_force is not None else torch.zeros(
                    b, h.horizon, hist.shape[2], device=dev, dtype=hist.dtype)
                flow["force"] = (torch.cat([hist, fut], dim=1), torch.cat([ones, torch.zeros(fut.shape[:2], device=dev)], dim=1))
        return flow

    def _future_latent_frames(self) -> int:
        """Latent frames the tokenizer makes of the ``future_frames`` real frames (what training encodes)."""
        f = self.horizons.future_frames
        latent_frames = getattr(self.tokenizer, "latent_frames", None)
        if callable(latent_frames):  # e.g. the Wan VAE: its temporal padding decides the count
            return int(latent_frames(f))
        t_tok = getattr(self.tokenizer, "temporal_factor", 1)
        return f if t_tok == 1 else 1 + (f - 1) // t_tok

    # -- the joint network ---------------------------------------------------------------------
    def _group_time(self, mask: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Per-group flow time: ``t_known`` on known groups, the sample's ``t`` [B] on targets."""
        return torch.where(mask.bool(), torch.full_like(mask, self.t_known, dtype=torch.float32),
                           t.float().view(-1, *([1] * (mask.dim() - 1))).expand(mask.shape))

    def _tokens(self, flow: Flow, t: torch.Tensor, state, text):
        """Embed every stream of ``flow``: (names, tokens for the blocks, each stream's own tokens, block lists).

        Under ``concat`` the non-primary streams are projected to the primary width and conditioned
        by the primary stream's embedders, since they run through its blocks."""
        names = [n for n in STREAMS if n in flow]
        own = {n: self.net(n).embed(flow[n][0], flow[n][1], self._group_time(flow[n][1], t), state, text) for n in names}
        if self.fusion != "concat":
            return names, [own[n] for n in names], own, [self.net(n).blocks for n in names]
        primary = self.net(self.primary)
        shared = []
        for n in names:
            st = own[n]
            if n != self.primary:
                emb, lora = primary.conditioning(self._group_time(flow[n][1], t), state, primary._text(text)[1])
                st = StreamTokens(self.concat_in[n](st.tokens), emb, lora, st.rope, st.known, None, st.layout)
            shared.append(st)
        return names, shared, own, [primary.blocks] * len(names)

    def _heads(self, names, outs, own) -> dict[str, torch.Tensor]:
        if self.fusion == "concat":
            outs = [o if n == self.primary else self.concat_out[n](o) for n, o in zip(names, outs)]
        return {n: self.net(n).head(o, own[n]) for n, o in zip(names, outs)}

    def velocity(self, flow: Flow, t: torch.Tensor, state: torch.Tensor | None = None,
                 text: torch.Tensor | None = None, *, x0_t_min: float = X0_T_MIN) -> dict[str, torch.Tensor]:
        """Predicted velocity of every stream in ``flow`` at flow time ``t`` [B] (targets) / ``t_known`` (known).

        ``x0_t_min``: the floor of ``t`` in the velocity of ``x0_prediction`` streams (the loss'
        :data:`X0_T_MIN`; the sampler takes 0, its times being at least ``1 / num_steps``)."""
        names, sts, own, block_lists = self._tokens(flow, t, state, text)
        fusion = "mmsa" if self.fusion == "concat" else self.fusion
        outs = self._full_blocks(block_lists, sts, attention_mask(sts, fusion, self.known_attends_known))
        return self._as_velocity(self._heads(names, outs, own), flow, t, x0_t_min)

    def _as_velocity(self, out: dict[str, torch.Tensor], flow: Flow, t: torch.Tensor,
                     t_min: float = X0_T_MIN) -> dict[str, torch.Tensor]:
        """The streams of ``x0_prediction`` output the clean sample ``x0_hat``; their velocity is
        ``v = (x_t - x0_hat) / t`` (from ``x_t = x0 + t v``), with t clamped at ``t_min`` (training:
        :data:`X0_T_MIN`, whose loss regresses onto the velocity of the clamped form; sampling: 0, so
        the last Euler step lands on ``x0_hat`` at any number of steps). Known entries' values are
        unused either way."""
        for name in self.x0_prediction:
            if name in out:
                x = flow[name][0]
                tb = t.to(x.dtype).clamp_min(t_min).view(-1, *([1] * (x.dim() - 1)))
                out[name] = (x - out[name].to(x.dtype)) / tb
        return out

    def sample(self, flow: Flow, state=None, text=None, num_steps: int | None = None,
               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Euler-sample all targets of ``flow`` (known entries returned unchanged).

        With ``known_attends_known`` the known tokens' keys/values are computed once and reused by
        every Euler step (they depend neither on the targets nor on t); the result equals the
        uncached masked model."""
        steps = self.num_steps if num_steps is None else num_steps
        if next(iter(flow.values()))[0].shape[0] == 0:  # an empty batch (e.g. no env replans): no model call
            zero = lambda f, t: {n: torch.zeros_like(x) for n, (x, _) in f.items()}  # noqa: E731
            return euler_sample(zero, flow, steps, generator)
        if self.known_attends_known and _uniform_masks(flow):
            return euler_sample(self._cached_velocity(flow, state, text), flow, steps, generator)
        return euler_sample(lambda f, t: self.velocity(f, t, state, text, x0_t_min=0.0), flow, steps, generator)

    def compile_sampling(self, enable: bool = True, **compile_kwargs) -> "AdaWorldPolicy":
        """Run the two passes of cached sampling (the known tokens once per chunk; the target tokens
        every step, attending to the cached known keys/values) through :func:`torch.compile`; eager
        stays the fallback (``enable=False`` restores it).

        Only used with ``known_attends_known`` (the cached path). The first chunk of each batch
        size compiles (tens of seconds on CPU); afterwards the per-step cost drops (``small``, batch
        1, one core: see ``benchmarks/bench_latency.py --compile``). Outputs match eager up to
        floating-point reassociation. Needs a C++ compiler on CPU (Inductor). The weights stay live
        (training and AdaOL updates are seen); :meth:`for_inference` is the faster, frozen variant.
        """
        if not enable:
            self._known_blocks = self._step_blocks = run_blocks
            return self
        kwargs = {"dynamic": False, **compile_kwargs}
        self._known_blocks = _CompiledBlocks(kwargs)
        self._step_blocks = _CompiledBlocks(kwargs)
        return self

    def compile_blocks(self, enable: bool = True, **compile_kwargs) -> "AdaWorldPolicy":
        """Run the uncached pass through the blocks (training's forward and backward, uncached
        sampling, AdaOL updates) through :func:`torch.compile` with live weights; ``enable=False``
        restores eager.

        Inductor fuses the element-wise work between the matmuls (norms, RoPE, modulation, GELU,
        casts) that dominates a step at ``small`` widths: ``small``, bf16, one CPU core, 1.4-1.55x per
        training step after 3.5-5 minutes of compilation (``benchmarks/bench_train_step.py --compile``).
        Shapes are static by default (``dynamic=False``): each new batch layout compiles once, so
        train with ``AWPLoss(mode_split="exact")``, whose mode-I/II halves keep one or two sizes.
        Parameter names, ``state_dict`` and checkpoints are unchanged; a deep copy shares the
        compiled function (and compiles its own graphs on first use). Needs a C++ compiler on CPU.

        A compiled policy pickles (``torch.save``, multiprocess collectors) without its compiled
        graphs: the compile settings travel, and the loaded policy compiles again on first use
        (this holds for :meth:`compile_sampling` and :meth:`for_inference` copies too).
        """
        if not enable:
            self._full_blocks = run_blocks
            return self
        self._full_blocks = _CompiledBlocks({"dynamic": False, **compile_kwargs})
        return self

    def for_inference(self, dtype: torch.dtype | None = torch.bfloat16, compile: bool = True,
                      **compile_options) -> "AdaWorldPolicy":
        """A frozen copy of this policy for acting fast (deployment, evaluation of a fixed policy).

        The copy's streams hold their weights in ``dtype`` and compute under autocast (the tokenizer
        and the normalisers keep this policy's dtype, the Euler integration runs in fp32; ``None`` or
        fp32 gives fp32 stream weights, also from a float64 or bf16 policy).
        With ``compile`` the blocks' passes (cached sampling's two, the uncached one) go through
        Inductor with the weights folded into the graph as constants (``freezing``: weights
        pre-packed for the CPU GEMM kernels) and ``max_autotune`` (``compile_options`` override
        these Inductor options). On CPU these make bf16 pay off at batch 1: ``small``, 10 steps,
        one core, bf16 + freezing + max-autotune ~5.7 ms per step vs ~13 ms eager fp32
        (``benchmarks/bench_latency.py --inference``).

        It is a snapshot: its parameters do not require grad, later changes to this policy
        (training, AdaOL) do not reach it, and changing its own weights after compiling raises in
        :meth:`act` (the compiled graphs hold the old values). Outputs differ from this policy's by
        the rounding of ``dtype`` (bf16: ~1e-2 relative on the velocities).
        """
        import copy

        fast = copy.deepcopy(self).eval().requires_grad_(False)
        # the copy starts eager and unguarded whatever this policy is (compiled blocks, an earlier copy)
        fast.compile_sampling(False).compile_blocks(False)
        fast._frozen_versions = None
        fast._autocast_dtype = None
        if dtype is None or dtype == torch.float32:
            for name, child in fast.named_children():  # "keeps fp32 weights": also from a float64 / bf16 source
                if name not in ("tokenizer", "normalizers"):
                    child.float()
        else:
            if dtype not in (torch.bfloat16, torch.float16):
                raise ValueError(f"for_inference: dtype must be torch.bfloat16 or torch.float16 (autocast's reduced "
                                 f"precisions) or None / torch.float32, got {dtype}; for float64 inference act "
                                 "with policy.double() itself")
            if dtype == torch.bfloat16 and all(p.device.type == "cpu" for p in self.parameters()):
                from awp_rl._checks import warn_slow_bf16

                warn_slow_bf16("for_inference(dtype=torch.bfloat16)")
            for name, child in fast.named_children():
                if name not in ("tokenizer", "normalizers"):
                    child.to(dtype)
            fast._autocast_dtype = dtype
        if compile:
            quiet = {"autotune_num_choices_displayed": 0, "max_autotune_report_choices_stats": False}
            options = {"freezing": True, "max_autotune": True, **quiet, **compile_options}
            fast.compile_sampling(options=options)
            fast.compile_blocks(options=options)
            fast._frozen_versions = fast._weight_versions()
        return fast

    def _weight_versions(self) -> int:
        return sum(t._version for t in (*self.parameters(), *self.buffers()))

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        if self.__dict__.get("_frozen_versions") is not None:
            # a loaded (or deep-copied) for_inference() copy: new tensors, new version counters; its
            # compiled blocks came without graphs (_CompiledBlocks) and build them from these weights
            self._frozen_versions = self._weight_versions()

    def _check_frozen(self) -> None:
        if self._frozen_versions is not None and self._weight_versions() != self._frozen_versions:
            raise RuntimeError("AdaWorldPolicy: the weights of this for_inference() copy changed after it was "
                               "compiled (its graphs hold the old values); make a new copy with for_inference()")

    def _cached_velocity(self, flow: Flow, state, text):
        """A velocity function that runs only the target tokens through the blocks, attending to
        the known tokens' cached keys/values (computed here, once)."""
        b = next(iter(flow.values()))[0].shape[0]
        names, sts, own, block_lists = self._tokens(flow, torch.zeros(b, device=self._device()), state, text)
        known_idx = [group_index(st, known=True) for st in sts]
        target_idx = [group_index(st, known=False) for st in sts]
        fusion = "mmsa" if self.fusion == "concat" else self.fusion
        with_known = [i for i, idx in enumerate(known_idx) if idx.numel() > 0]
        active = [i for i, idx in enumerate(target_idx) if idx.numel() > 0]
        if not with_known or not active:  # nothing to cache (or nothing to generate)
            return lambda f, t: self.velocity(f, t, state, text, x0_t_min=0.0)
        known_sts = [select_groups(sts[i], known_idx[i]) for i in with_known]
        # stream index of every token (0 = primary) for the cross-attention rule
        k_own = torch.cat([torch.full((st.tokens.shape[1],), i, device=st.tokens.device)
                           for i, st in zip(with_known, known_sts)])
        cache = self._known_blocks([block_lists[i] for i in with_known], known_sts,
                                   owner_mask(k_own, k_own, fusion, torch.ones_like(k_own)), return_kv=True)[1]

        active_names = [names[i] for i in active]

        def velocity(f: Flow, t: torch.Tensor) -> dict[str, torch.Tensor]:
            # only the streams with targets are embedded and decoded; a known-only stream's velocity is unused
            names_t, sts_t, own_t, _ = self._tokens({n: f[n] for n in active_names}, t, state, text)
            tgt = [select_groups(st, target_idx[i]) for i, st in zip(active, sts_t)]
            q_own = torch.cat([torch.full((s.tokens.shape[1],), i, device=s.tokens.device) for i, s in zip(active, tgt)])
            mask = owner_mask(q_own, torch.cat([k_own, q_own]), fusion,
                              torch.cat([torch.ones_like(k_own), torch.zeros_like(q_own)]))
            outs_t = self._step_blocks([block_lists[i] for i in active], tgt, mask, past_kv=cache)
            outs = [scatter_groups(torch.zeros_like(st.tokens), target_idx[i], o, st)  # known groups: unused
                    for i, st, o in zip(active, sts_t, outs_t)]
            v = self._as_velocity(self._heads(names_t, outs, own_t), f, t, 0.0)
            return {n: v[n] if n in v else torch.zeros_like(f[n][0]) for n in f}

        return velocity

    # -- entry points --------------------------------------------------------------------------
    def _batched(self, td: TensorDictBase) -> tuple[TensorDictBase, bool]:
        if td.batch_dims == 0:
            return td.unsqueeze(0), True
        return td, False

    @torch.no_grad()
    def act(self, td: TensorDictBase, num_steps: int | None = None, generator: torch.Generator | None = None) -> TensorDictBase:
        """Mode I: sample the action chunk ``[B, T_a, A]`` into ``keys.action``."""
        self._check_frozen()
        tdb, squeeze = self._batched(td)
        p = self.prepare(tdb)  # outside the autocast: the tokenizer encodes in its own dtype
        with self._compute():
            out = self.sample(self.flow(p, "act"), p.state, p.text, num_steps, generator)
        action = self._unnorm("action", out["action"])
        td.set(self.keys.action, action[0] if squeeze else action)
        return td

    @torch.no_grad()
    def imagine(self, td: TensorDictBase, num_steps: int | None = None, generator: torch.Generator | None = None,
                decode: bool = False) -> TensorDictBase:
        """Mode II: given history and ``keys.action``, sample the future latents (and force)."""
        self._check_frozen()
        tdb, squeeze = self._batched(td)
        p = self.prepare(tdb, action=self.has("action"))  # outside the autocast, as in act()
        with self._compute():
            out = self.sample(self.flow(p, "imagine"), p.state, p.text, num_steps, generator)
        results = {}
        if "world_model" in out:
            t_c = p.latents.shape[2]
            results[self.keys.imagined_latents] = out["world_model"][:, :, t_c:]
            if decode:
                lat = out["world_model"][:, :, t_c:]
                for i, view in enumerate(self.keys.views):
                    results[imagined_key(view)] = self.tokenizer.decode(lat[:, i])
        if "force" in out:
            results[self.keys.imagined_force] = self._unnorm("force", out["force"][:, p.force.shape[1]:])
        for key, value in results.items():
            td.set(key, value[0] if squeeze else value)
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Mode I (:meth:`act`): the whole chunk ``[B, T_a, A]`` (``[T_a, A]`` unbatched) under
        ``keys.action``; without an action expert, mode II (:meth:`imagine`). At most one batch dim
        (the chunk actor below flattens more).

        Not a step actor: an env expects one ``[B, A]`` action per step. In an env loop (``env.rollout``,
        collectors, evaluation) use :func:`awp_rl.collectors.actor.make_chunk_actor`, which executes
        ``n_action_steps`` actions of each chunk and then replans.
        """
        return self.act(tensordict) if self.has("action") else self.imagine(tensordict)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per stream (and the tokenizer), counted without touching storage (meta-safe)."""
        counts = {n: sum(p.numel() for p in self.net(n).parameters()) for n in self.stream_names()}
        if self.fusion == "concat":
            counts["concat_projections"] = sum(p.numel() for p in self.concat_in.parameters()) + sum(
                p.numel() for p in self.concat_out.parameters())
        if self.tokenizer is not None:
            counts["tokenizer"] = sum(p.numel() for p in self.tokenizer.parameters())
        return counts


class _CompiledBlocks:
    """``torch.compile(run_blocks, **kwargs)`` that pickles: its settings travel, not its graphs.

    A compiled function cannot be pickled (``torch.save`` of a compiled policy, multiprocess
    collectors failed); unpickling compiles anew (lazily, on first call). A deep copy shares it,
    as it shared the plain compiled function (each copy compiles its own graphs on first use)."""

    def __init__(self, kwargs: dict) -> None:
        self.kwargs = dict(kwargs)
        self.fn = torch.compile(run_blocks, **self.kwargs)

    def __call__(self, *args, **kwargs):
        return self.fn(*args, **kwargs)

    def __reduce__(self):
        return _CompiledBlocks, (self.kwargs,)

    def __deepcopy__(self, memo) -> "_CompiledBlocks":
        return self


def imagined_key(view: NestedKey) -> tuple:
    """Where :meth:`AdaWorldPolicy.imagine` (``decode=True``) writes the decoded frames of ``view``:
    ``("next", "<view>_imagined")``; a nested view ``("obs", "pixels")`` gives
    ``("next", "obs", "pixels_imagined")``.

    >>> imagined_key("pixels"), imagined_key(("obs", "pixels"))
    (('next', 'pixels_imagined'), ('next', 'obs', 'pixels_imagined'))
    """
    if isinstance(view, tuple):
        return ("next", *view[:-1], f"{view[-1]}_imagined")
    return ("next", f"{view}_imagined")


def _batch_size(td: TensorDictBase) -> int:
    """Samples in ``td``: its batch numel, 1 for an unbatched td (an empty batch ``[0]`` holds none)."""
    return td.batch_size.numel() if td.batch_dims else 1


def _uniform_masks(flow: Flow) -> bool:
    """Caching needs one token layout for the whole batch (true for sampling, not for training)."""
    return all(bool((m == m[:1]).all()) for _, m in flow.values())


class _nullcontext:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False
