"""Wan2.1 VAE (diffusers ``AutoencoderKLWan``) behind the awp_rl tokenizer interface.

Cosmos-Predict2 encodes video with the Wan2.1 causal video VAE: 8x spatial and 4x causal temporal
compression into 16 channels, then normalises each channel with 16 fixed statistics,
``z = (mu - mean) / std`` (REFERENCE.md §2). This module reproduces that tokenizer so that a world
model loaded from a Cosmos checkpoint sees latents on the scale it was trained on.

Time layout (causal compression, ``temporal_factor`` = 4)::

    pixel frames   0 | 1 2 3 4 | 5 6 7 8 | ...      T = 1 + 4k
    latent frames  0 |    1    |    2    | ...      T_lat = 1 + k

A clip whose length is not ``1 + 4k`` is handled by ``temporal_pad``: ``"repeat"`` (default)
repeats the last frame up to the next ``1 + 4k`` so no frame is lost
(``T_lat = 1 + ceil((T - 1) / 4)``); ``"truncate"`` drops the trailing frames as diffusers does
(``T_lat = 1 + (T - 1) // 4``). Both agree whenever ``T = 1 + 4k``.
"""
from __future__ import annotations

import math
import os
from typing import Any

import torch
from einops import rearrange
from torch import nn

from awp_rl._extras import require
from awp_rl.modules.tokenizers import Tokenizer, to_unit

# Wan2.1 per-channel latent statistics, as Cosmos-Predict2 (cosmos_predict2/tokenizers/tokenizer.py)
# and diffusers (AutoencoderKLWan defaults) hold them.
WAN21_LATENT_MEAN = (
    -0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508,
    0.4134, -0.0715, 0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921,
)
WAN21_LATENT_STD = (
    2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743,
    3.2687, 2.1526, 2.8652, 1.5579, 1.6382, 1.1253, 2.8251, 1.9160,
)

_TEMPORAL_PADS = ("repeat", "truncate")


class WanVAETokenizer(Tokenizer):
    """Wan2.1 video VAE as an image-sequence tokenizer: ``encode`` pixels, ``decode`` latents.

    Pixels are ``[B, T, 3, H, W]``, either uint8 in 0..255 or floating point in [0, 1]; latents are
    ``[B, T_lat, 16, H/8, W/8]`` normalised with the VAE config's ``latents_mean`` / ``latents_std``
    (diffusers' defaults: the Wan2.1 statistics). ``encode`` uses the
    posterior mean (deterministic, as Cosmos does). The VAE is frozen by default; gradients still
    flow through ``encode``/``decode`` to their inputs.

    Args:
        vae: a built ``diffusers.AutoencoderKLWan``.
        config: keyword arguments for a fresh ``AutoencoderKLWan`` (random init), e.g.
            ``{"base_dim": 16, "num_res_blocks": 1}`` for tests. With neither ``vae``,
            ``config`` nor ``pretrained_path``, the full-size Wan2.1 architecture is built.
        pretrained_path: a diffusers folder or hub id (a pipeline folder's ``vae/`` is found).
        temporal_pad: ``"repeat"`` or ``"truncate"``, for clips whose length is not ``1 + 4k``.
        freeze: put the VAE in eval mode without parameter gradients.

    Example:
        >>> import torch
        >>> tok = WanVAETokenizer(config={"base_dim": 16, "num_res_blocks": 1})
        >>> pixels = torch.randint(0, 256, (1, 5, 3, 16, 16), dtype=torch.uint8)
        >>> z = tok.encode(pixels)
        >>> z.shape
        torch.Size([1, 2, 16, 2, 2])
        >>> tok.decode(z).shape
        torch.Size([1, 5, 3, 16, 16])
    """

    latent_channels = 16
    spatial_factor = 8
    temporal_factor = 4
    kind = "wan_vae"

    def __init__(
        self,
        vae: nn.Module | None = None,
        config: dict[str, Any] | None = None,
        pretrained_path: str | os.PathLike | None = None,
        *,
        temporal_pad: str = "repeat",
        freeze: bool = True,
    ) -> None:
        super().__init__()
        given = [name for name, v in (("vae", vae), ("config", config), ("pretrained_path", pretrained_path))
                 if v is not None]
        if len(given) > 1:
            raise ValueError(f"WanVAETokenizer takes at most one of vae, config, pretrained_path; got {given}")
        if temporal_pad not in _TEMPORAL_PADS:
            raise ValueError(f"temporal_pad must be one of {_TEMPORAL_PADS}, got {temporal_pad!r}")
        if vae is None:
            diffusers = require("diffusers", "the Wan2.1 VAE tokenizer")
            if pretrained_path is not None:
                vae = _load_pretrained(diffusers.AutoencoderKLWan, pretrained_path)
            else:
                vae = diffusers.AutoencoderKLWan(**(config or {}))
        _check_vae(vae)
        self.vae = vae
        self.temporal_pad = temporal_pad
        self.frozen = bool(freeze)
        if freeze:
            self.vae.eval().requires_grad_(False)
        # [16] each, the VAE config's own (diffusers' latents_mean / latents_std: a fine-tuned VAE
        # carries its statistics there) or Wan2.1's; not persistent: they travel with the config
        mean, std = _latent_stats(vae)
        self.register_buffer("latent_mean", mean, persistent=False)
        self.register_buffer("latent_std", std, persistent=False)

    def train(self, mode: bool = True) -> "WanVAETokenizer":
        """A frozen VAE stays in eval mode whatever mode a parent module is put in."""
        super().train(mode)
        if self.frozen:
            self.vae.eval()
        return self

    def latent_frames(self, num_frames: int) -> int:
        """Number of latent frames ``encode`` returns for ``num_frames`` pixel frames."""
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        if self.temporal_pad == "repeat":
            return 1 + math.ceil((num_frames - 1) / self.temporal_factor)
        return 1 + (num_frames - 1) // self.temporal_factor

    def pixel_frames(self, num_latent_frames: int) -> int:
        """Number of pixel frames ``decode`` returns for ``num_latent_frames`` latent frames."""
        return 1 + self.temporal_factor * (num_latent_frames - 1)

    def latent_shape(self, t: int, h: int, w: int) -> tuple[int, int, int, int]:
        """(T_lat, 16, h/8, w/8) of the latents of ``t`` frames of ``h x w`` pixels."""
        return (self.latent_frames(t), self.latent_channels, h // self.spatial_factor, w // self.spatial_factor)

    def config(self) -> dict[str, Any]:
        """Rebuilds the architecture with ``make_tokenizer`` (weights travel in the state dict)."""
        arch = {k: list(v) if isinstance(v, tuple) else v
                for k, v in self.vae.config.items() if not k.startswith("_")}
        return {"kind": self.kind, "config": arch, "temporal_pad": self.temporal_pad}

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.encode(pixels)

    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """``[B, T, 3, H, W]`` uint8 or [0, 1] float -> normalised latents ``[B, T_lat, 16, H/8, W/8]``."""
        self._check(pixels)
        x = rearrange(to_unit(pixels), "b t c h w -> b c t h w").to(self._vae_dtype()) * 2.0 - 1.0  # [0, 1] -> [-1, 1]
        x = self._fit_length(x)
        mu = self.vae.encode(x).latent_dist.mode()  # [B, 16, T_lat, h, w]
        mean, std = self._stats(mu)
        z = (mu - mean) / std
        return rearrange(z, "b c t h w -> b t c h w")

    def decode(self, latents: torch.Tensor, num_frames: int | None = None) -> torch.Tensor:
        """Normalised latents ``[B, T_lat, 16, h, w]`` -> pixels ``[B, T, 3, 8h, 8w]`` in [0, 1].

        ``T = 1 + 4 (T_lat - 1)``, or the first ``num_frames`` of them (to undo ``"repeat"`` padding).
        """
        if latents.ndim != 5 or latents.shape[2] != self.latent_channels:
            raise ValueError(f"latents must be [B, T_lat, {self.latent_channels}, h, w], got {tuple(latents.shape)}")
        full = self.pixel_frames(latents.shape[1])
        if num_frames is not None and not 1 <= num_frames <= full:
            raise ValueError(
                f"num_frames must be in [1, {full}] for {latents.shape[1]} latent frames, got {num_frames}")
        z = rearrange(latents, "b t c h w -> b c t h w").to(self._vae_dtype())
        mean, std = self._stats(z)
        x = self.vae.decode(z * std + mean).sample  # [B, 3, T, H, W] in [-1, 1]
        pixels = rearrange((x + 1.0) / 2.0, "b c t h w -> b t c h w").clamp(0.0, 1.0)
        return pixels if num_frames is None else pixels[:, :num_frames]

    def _fit_length(self, x: torch.Tensor) -> torch.Tensor:
        """Pad (repeat the last frame) or truncate ``[B, C, T, H, W]`` to ``T = 1 + 4k``."""
        num_frames = x.shape[2]
        target = self.pixel_frames(self.latent_frames(num_frames))
        if target > num_frames:
            x = torch.cat([x, x[:, :, -1:].expand(-1, -1, target - num_frames, -1, -1)], dim=2)
        return x[:, :, :target]

    def _stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (1, self.latent_channels, 1, 1, 1)
        return (self.latent_mean.to(like).view(shape), self.latent_std.to(like).view(shape))

    def _vae_dtype(self) -> torch.dtype:
        return next(self.vae.parameters()).dtype


def _latent_stats(vae: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """The per-channel latent statistics of ``vae``'s config, Wan2.1's where it has none."""
    cfg = vae.config
    out = []
    for field, default in (("latents_mean", WAN21_LATENT_MEAN), ("latents_std", WAN21_LATENT_STD)):
        value = getattr(cfg, field, None)
        value = default if value is None else tuple(float(v) for v in value)
        if len(value) != WanVAETokenizer.latent_channels:
            raise ValueError(f"the VAE config's {field} holds {len(value)} values, expected "
                             f"{WanVAETokenizer.latent_channels} (one per latent channel)")
        if field == "latents_std" and min(value) <= 0:
            raise ValueError(f"the VAE config's latents_std must be positive, got {list(value)}")
        out.append(torch.tensor(value, dtype=torch.float32))
    return out[0], out[1]


def _check_vae(vae: nn.Module) -> None:
    """The tokenizer's fixed factors and statistics only fit a Wan2.1-shaped VAE."""
    cfg = getattr(vae, "config", None)
    if cfg is None:
        raise TypeError(f"vae must be a diffusers AutoencoderKLWan, got {type(vae).__name__}")
    expected = {
        "z_dim": WanVAETokenizer.latent_channels,
        "spatial": WanVAETokenizer.spatial_factor,
        "temporal": WanVAETokenizer.temporal_factor,
    }
    got = {
        "z_dim": cfg.z_dim,
        "spatial": 2 ** (len(cfg.dim_mult) - 1) * (cfg.patch_size or 1),
        "temporal": 2 ** sum(bool(d) for d in cfg.temperal_downsample),
    }
    if got != expected:
        raise ValueError(f"WanVAETokenizer needs a Wan2.1-shaped VAE {expected}, got {got}")


def _load_pretrained(cls: Any, path: str | os.PathLike) -> nn.Module:
    path = os.fspath(path)
    if os.path.isdir(os.path.join(path, "vae")):
        return cls.from_pretrained(path, subfolder="vae")
    return cls.from_pretrained(path)
