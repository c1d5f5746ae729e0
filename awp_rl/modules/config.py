"""Configuration dataclasses and size presets for the AWP streams and the composite policy.

A stream is one flow-matching DiT (world model, action expert or force predictor). Every stream
has its own width and depth; streams that are joined by multi-modal self-attention share the
attention head count and head dim (each projects its width to ``num_heads * head_dim``).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from awp_rl._checks import is_int


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _positive_int(value: Any) -> bool:
    """An int > 0 (see :func:`awp_rl._checks.is_int`)."""
    return is_int(value) and value > 0


@dataclass(frozen=True)
class StreamConfig:
    """Size and layout of one DiT stream.

    Attributes:
        dim: token width D of this stream.
        depth: number of DiT blocks.
        num_heads: attention heads (shared by all joined streams).
        head_dim: per-head width (shared by all joined streams).
        mlp_ratio: MLP hidden width = ``mlp_ratio * dim``.
        adaln_lora_dim: rank of the adaLN-LoRA modulation (Cosmos: 256).
        in_channels: feature size of one input element: latent channels for the world model,
            the action / force dimension for the sequence streams.
        out_channels: output feature size (defaults to ``in_channels``).
        patch_size: (t, h, w) patch of the world model's latent video; unused by sequence streams.
        rope_scale: (t, h, w) RoPE extrapolation ratios (Cosmos 2B: (1, 3, 3)).
        max_size: (t, h, w) largest latent grid in patches, for RoPE tables.
        max_len: longest token sequence of a sequence stream (1-D RoPE table).
        text_dim: width of text tokens for cross-attention (T5-XXL: 1024); ``None`` = no cross-attn.
        state_dim: robot-state size for the shared conditioning MLP; ``None`` = no state input.
        text_pool_dim: width of the pooled text embedding for the conditioning MLP; ``None`` = off.
        timestep_scale: the sinusoid sees ``t * timestep_scale`` (Cosmos feeds t in [0, 1]: 1.0).
        concat_padding_mask: add Cosmos' padding-mask input channel (world model).
        max_views: camera views supported by the per-view embedding (world model).
        qk_norm_eps: eps of the per-head RMSNorm of queries and keys (Cosmos: 1e-6).
    """

    dim: int = 64
    depth: int = 2
    num_heads: int = 4
    head_dim: int = 16
    mlp_ratio: float = 4.0
    adaln_lora_dim: int = 32
    in_channels: int = 2
    out_channels: int | None = None
    patch_size: tuple[int, int, int] = (1, 2, 2)
    rope_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    max_size: tuple[int, int, int] = (64, 64, 64)
    max_len: int = 512
    text_dim: int | None = None
    state_dim: int | None = None
    text_pool_dim: int | None = None
    timestep_scale: float = 1.0
    concat_padding_mask: bool = True
    max_views: int = 4
    qk_norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("dim", "depth", "num_heads", "head_dim", "adaln_lora_dim", "in_channels", "max_len", "max_views"):
            value = getattr(self, name)
            _check(_positive_int(value), f"StreamConfig.{name} must be a positive int, got {value!r}")
            object.__setattr__(self, name, int(value))  # numpy ints: plain ints in config() / checkpoints
        for name in ("out_channels", "text_dim", "state_dim", "text_pool_dim"):
            value = getattr(self, name)
            _check(value is None or _positive_int(value),
                   f"StreamConfig.{name} must be a positive int or None (off), got {value!r}")
            object.__setattr__(self, name, None if value is None else int(value))
        _check(isinstance(self.timestep_scale, (int, float)) and not isinstance(self.timestep_scale, bool)
               and math.isfinite(self.timestep_scale) and self.timestep_scale > 0,
               f"StreamConfig.timestep_scale must be a finite number > 0, got {self.timestep_scale!r}")
        _check(self.head_dim % 2 == 0, f"StreamConfig.head_dim must be even for RoPE, got {self.head_dim}")
        _check(self.dim % 2 == 0, f"StreamConfig.dim must be even (sin and cos halves of the timestep embedding), "
                                  f"got {self.dim}")
        _check(self.mlp_ratio > 0 and int(self.dim * self.mlp_ratio) > 0,
               f"StreamConfig.mlp_ratio must give an MLP of at least one unit (mlp_ratio * dim >= 1), got {self.mlp_ratio}")
        for name in ("patch_size", "max_size"):
            value = getattr(self, name)
            _check(len(value) == 3 and all(_positive_int(v) for v in value),
                   f"StreamConfig.{name} must be three positive ints (t, h, w), got {value!r}")
        value = self.rope_scale
        _check(len(value) == 3 and all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                                       and v > 0 for v in value),
               f"StreamConfig.rope_scale must be three positive values (t, h, w; finite), got {value!r}")
        # dataclasses from YAML/JSON come back as lists: normalise to tuples
        object.__setattr__(self, "patch_size", tuple(int(p) for p in self.patch_size))
        object.__setattr__(self, "rope_scale", tuple(float(r) for r in self.rope_scale))
        object.__setattr__(self, "max_size", tuple(int(m) for m in self.max_size))

    @property
    def inner_dim(self) -> int:
        return self.num_heads * self.head_dim

    @property
    def out_features(self) -> int:
        return self.in_channels if self.out_channels is None else self.out_channels

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StreamConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        _check(not unknown, f"unknown StreamConfig fields {sorted(unknown)}; expected a subset of {sorted(known)}")
        return cls(**d)


@dataclass(frozen=True)
class Horizons:
    """Temporal layout of a sample (paper Table: history T_c, action horizon T_a, imagined frames).

    Attributes:
        history: T_c observation steps t-T_c+1 .. t.
        horizon: T_a actions a_t .. a_{t+T_a-1}.
        future_frames: T_f imagined frames o_{t+k}, o_{t+2k}, ... (k = frame_stride).
        frame_stride: k, the step between imagined frames (sparse imagination).
        force_history: force readings in the history (defaults to ``history``).
    """

    history: int = 2
    horizon: int = 8
    future_frames: int = 2
    frame_stride: int = 4
    force_history: int | None = None

    def __post_init__(self) -> None:
        for name in ("history", "horizon", "future_frames", "frame_stride"):
            value = getattr(self, name)
            _check(isinstance(value, int) and value > 0, f"Horizons.{name} must be a positive int, got {value!r}")
        _check(self.force_history is None or (isinstance(self.force_history, int) and self.force_history > 0),
               f"Horizons.force_history must be a positive int or None, got {self.force_history!r}")
        _check(
            self.future_frames * self.frame_stride <= self.horizon,
            f"Horizons: future_frames*frame_stride = {self.future_frames * self.frame_stride} must be <= "
            f"horizon = {self.horizon} (imagined frames lie inside the executed chunk)",
        )

    @property
    def n_force_history(self) -> int:
        return self.history if self.force_history is None else self.force_history


@dataclass(frozen=True)
class PresetSizes:
    """The three stream configs of a preset (any may be ``None``)."""

    world_model: StreamConfig | None
    action_expert: StreamConfig | None
    force_predictor: StreamConfig | None
    horizons: Horizons = field(default_factory=Horizons)


def _tiny(latent_channels: int, action_dim: int, force_dim: int, state_dim: int | None) -> PresetSizes:
    common = dict(depth=2, num_heads=2, head_dim=16, adaln_lora_dim=16, state_dim=state_dim)
    return PresetSizes(
        world_model=StreamConfig(dim=64, in_channels=latent_channels, timestep_scale=1.0, **common),
        action_expert=StreamConfig(dim=48, in_channels=action_dim, timestep_scale=1000.0, **common),
        force_predictor=StreamConfig(dim=32, in_channels=force_dim, timestep_scale=1000.0, **common),
        horizons=Horizons(history=2, horizon=8, future_frames=2, frame_stride=4),
    )


def _small(latent_channels: int, action_dim: int, force_dim: int, state_dim: int | None) -> PresetSizes:
    common = dict(depth=8, num_heads=6, head_dim=64, adaln_lora_dim=64, state_dim=state_dim)
    return PresetSizes(
        world_model=StreamConfig(dim=384, in_channels=latent_channels, timestep_scale=1.0, **common),
        action_expert=StreamConfig(dim=256, in_channels=action_dim, timestep_scale=1000.0, **common),
        force_predictor=StreamConfig(dim=192, in_channels=force_dim, timestep_scale=1000.0, **common),
        horizons=Horizons(history=2, horizon=16, future_frames=4, frame_stride=4),
    )


def cosmos_2b_world_model(state_dim: int | None = None, text_pool_dim: int | None = None) -> StreamConfig:
    """The Cosmos-Predict2-2B Video2World DiT (REFERENCE.md §2): 1,956,413,440 parameters."""
    from awp_rl.modules.cosmos import cosmos_2b_config

    return cosmos_2b_config(state_dim=state_dim, text_pool_dim=text_pool_dim)


def _paper(latent_channels: int, action_dim: int, force_dim: int, state_dim: int | None,
           with_force: bool = True) -> PresetSizes:
    # Sequence streams join the 28 Cosmos blocks layer by layer, so they share depth 28 and the
    # 16 x 128 attention heads; the width sets the size: 832 -> ~0.40 B, 1104 -> ~0.60 B.
    seq = dict(depth=28, num_heads=16, head_dim=128, adaln_lora_dim=256, state_dim=state_dim,
               text_pool_dim=1024, timestep_scale=1000.0)
    wm = cosmos_2b_world_model(state_dim=state_dim, text_pool_dim=1024)
    if latent_channels != 16:
        wm = replace(wm, in_channels=latent_channels, out_channels=latent_channels)
    return PresetSizes(
        world_model=wm,
        action_expert=StreamConfig(dim=832 if with_force else 1104, in_channels=action_dim, **seq),
        force_predictor=StreamConfig(dim=832, in_channels=force_dim, **seq) if with_force else None,
        horizons=Horizons(history=5, horizon=20, future_frames=5, frame_stride=4),
    )


PRESETS = ("tiny", "small", "paper", "paper_sim")


def preset(name: str, *, latent_channels: int = 16, action_dim: int = 2, force_dim: int = 6,
           state_dim: int | None = 2) -> PresetSizes:
    """Stream sizes of a named preset.

    ``tiny`` (tests, < 1 M parameters), ``small`` (CPU recipes, 10-40 M), ``paper`` (Cosmos 2B world
    model + 0.4 B action expert + 0.4 B force predictor) and ``paper_sim`` (the simulation variant:
    0.6 B action expert, no force predictor).

    >>> preset("tiny", latent_channels=8).world_model.dim
    64
    """
    if name == "tiny":
        return _tiny(latent_channels, action_dim, force_dim, state_dim)
    if name == "small":
        return _small(latent_channels, action_dim, force_dim, state_dim)
    if name == "paper":
        return _paper(latent_channels, action_dim, force_dim, state_dim, with_force=True)
    if name == "paper_sim":
        return _paper(latent_channels, action_dim, force_dim, state_dim, with_force=False)
    raise ValueError(f"unknown preset {name!r}; expected one of {PRESETS}")
