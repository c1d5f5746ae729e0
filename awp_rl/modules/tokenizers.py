"""Image tokenizers: the encoder E(.) of the paper, with a common interface.

``encode(pixels [B, T, 3, H, W]) -> latents [B, T', C, h, w]`` (uint8 0..255 or float in [0, 1])
and ``decode(latents) -> pixels`` (float in [0, 1]). Latents are what the world model predicts and
what AdaOL's discrepancy ||E(o') - E(ô')||² is measured in.
"""
from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


def to_unit(pixels: torch.Tensor) -> torch.Tensor:
    """uint8 0..255 or float 0..1 -> float in [0, 1]."""
    if pixels.dtype == torch.uint8:
        return pixels.float() / 255.0
    if not pixels.is_floating_point():
        raise TypeError(f"pixels must be uint8 or floating point, got {pixels.dtype}")
    if pixels.numel():
        low, high = float(pixels.amin()), float(pixels.amax())
        if not (-1e-3 <= low and high <= 1 + 1e-3):  # NaN fails too
            raise ValueError(f"float pixels must be in [0, 1], got values in [{low:.4g}, {high:.4g}]; "
                             "pass uint8 0..255 frames, or divide by 255")
    return pixels


class Tokenizer(nn.Module):
    """Base class. Attributes: ``latent_channels``, ``spatial_factor``, ``temporal_factor``."""

    latent_channels: int
    spatial_factor: int
    temporal_factor: int = 1
    trainable = False
    kind = "base"

    def _check(self, pixels: torch.Tensor) -> None:
        if pixels.dim() != 5 or pixels.shape[2] != 3:
            raise ValueError(f"{type(self).__name__}.encode: expected pixels [B, T, 3, H, W], got {tuple(pixels.shape)}")
        h, w = pixels.shape[-2:]
        if h % self.spatial_factor or w % self.spatial_factor:
            raise ValueError(f"{type(self).__name__}.encode: image size {h}x{w} must be divisible by {self.spatial_factor}")

    def latent_shape(self, t: int, h: int, w: int) -> tuple[int, int, int, int]:
        """(T', C, h', w') of the latents of ``t`` frames of ``h x w`` pixels."""
        return (t, self.latent_channels, h // self.spatial_factor, w // self.spatial_factor)

    def config(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError


class PixelPatchTokenizer(Tokenizer):
    """No training: each ``p x p`` RGB patch becomes ``3 p²`` channels in [-1, 1]; exact inverse.

    Example:
        >>> import torch
        >>> tok = PixelPatchTokenizer(patch=4)
        >>> px = torch.randint(0, 256, (2, 3, 3, 16, 16), dtype=torch.uint8)
        >>> z = tok.encode(px); z.shape
        torch.Size([2, 3, 48, 4, 4])
        >>> bool(((tok.decode(z) * 255).round().to(torch.uint8) == px).all())
        True
    """

    kind = "pixel_patch"

    def __init__(self, patch: int = 4) -> None:
        super().__init__()
        if patch < 1:
            raise ValueError(f"PixelPatchTokenizer: patch must be >= 1, got {patch}")
        self.patch = patch
        self.spatial_factor = patch
        self.latent_channels = 3 * patch * patch

    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        self._check(pixels)
        x = to_unit(pixels) * 2 - 1
        return rearrange(x, "b t c (h p) (w q) -> b t (c p q) h w", p=self.patch, q=self.patch)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        x = rearrange(latents, "b t (c p q) h w -> b t c (h p) (w q)", p=self.patch, q=self.patch)
        return ((x + 1) / 2).clamp(0, 1)

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "patch": self.patch}


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    groups = next(g for g in range(min(8, cout), 0, -1) if cout % g == 0)  # 8 where the width allows
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(groups, cout), nn.SiLU())


class ConvAutoencoderTokenizer(Tokenizer):
    """A small convolutional autoencoder trained on demonstration frames (MSE reconstruction).

    Args:
        latent_channels: C of the latents.
        downsample: spatial factor, a power of two (8 or 16 typical).
        base_channels: width of the first conv stage (doubles per stage, capped at 8x).

    Latents are standardised with per-channel statistics set by :meth:`calibrate` (buffers, saved
    with the model).

    Example:
        >>> import torch
        >>> tok = ConvAutoencoderTokenizer(latent_channels=4, downsample=8, base_channels=8)
        >>> px = torch.rand(2, 1, 3, 32, 32)
        >>> tok.encode(px).shape, tok.decode(tok.encode(px)).shape
        (torch.Size([2, 1, 4, 4, 4]), torch.Size([2, 1, 3, 32, 32]))
        >>> tok.loss(px).item() > 0
        True
    """

    kind = "conv_autoencoder"
    trainable = True

    def __init__(self, latent_channels: int = 8, downsample: int = 8, base_channels: int = 32) -> None:
        super().__init__()
        n = int(round(math.log2(downsample)))
        if downsample < 2 or 2**n != downsample:
            raise ValueError(f"ConvAutoencoderTokenizer: downsample must be a power of two >= 2, got {downsample}")
        self.latent_channels = latent_channels
        self.spatial_factor = downsample
        self.base_channels = base_channels
        widths = [min(base_channels * 2**i, base_channels * 8) for i in range(n + 1)]
        enc = [_block(3, widths[0], 1)] + [_block(widths[i], widths[i + 1], 2) for i in range(n)]
        self.encoder = nn.Sequential(*enc, nn.Conv2d(widths[-1], latent_channels, 1))
        dec = [nn.Conv2d(latent_channels, widths[-1], 3, 1, 1), nn.SiLU()]
        for i in reversed(range(n)):
            dec += [nn.Upsample(scale_factor=2, mode="nearest"), _block(widths[i + 1], widths[i], 1)]
        self.decoder = nn.Sequential(*dec, nn.Conv2d(widths[0], 3, 3, 1, 1))
        self.register_buffer("latent_mean", torch.zeros(latent_channels))
        self.register_buffer("latent_std", torch.ones(latent_channels))

    def _weight_dtype(self) -> torch.dtype:
        return self.encoder[-1].weight.dtype

    def _raw_encode(self, pixels: torch.Tensor) -> torch.Tensor:
        self._check(pixels)
        b = pixels.shape[0]
        x = rearrange(to_unit(pixels) * 2 - 1, "b t c h w -> (b t) c h w")
        x = x.to(self._weight_dtype())  # to_unit gives float32; a float64 / bf16 tokenizer computes in its own dtype
        return rearrange(self.encoder(x), "(b t) c h w -> b t c h w", b=b)

    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        z = self._raw_encode(pixels)
        return (z - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        b = latents.shape[0]
        z = latents * self.latent_std[:, None, None] + self.latent_mean[:, None, None]
        x = self.decoder(rearrange(z, "b t c h w -> (b t) c h w").to(self._weight_dtype()))
        return rearrange((x + 1) / 2, "(b t) c h w -> b t c h w", b=b).clamp(0, 1)

    def loss(self, pixels: torch.Tensor) -> torch.Tensor:
        """Reconstruction MSE in [-1, 1] pixel space (the tokenizer's training loss)."""
        target = (to_unit(pixels) * 2 - 1).to(self._weight_dtype())
        z = self._raw_encode(pixels)
        b = z.shape[0]
        recon = self.decoder(rearrange(z, "b t c h w -> (b t) c h w"))
        return F.mse_loss(rearrange(recon, "(b t) c h w -> b t c h w", b=b), target)

    @torch.no_grad()
    def calibrate(self, pixels: torch.Tensor) -> None:
        """Set the per-channel latent mean/std from a batch of frames ``[B, T, 3, H, W]``."""
        z = self._raw_encode(pixels)
        self.latent_mean.copy_(z.mean(dim=(0, 1, 3, 4)))
        self.latent_std.copy_(z.std(dim=(0, 1, 3, 4)).clamp_min(1e-4))

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "latent_channels": self.latent_channels, "downsample": self.spatial_factor,
                "base_channels": self.base_channels}


TOKENIZERS: dict[str, type[Tokenizer]] = {
    PixelPatchTokenizer.kind: PixelPatchTokenizer,
    ConvAutoencoderTokenizer.kind: ConvAutoencoderTokenizer,
}


WAN_VAE_OPTIONS = ("config", "pretrained_path", "temporal_pad", "freeze")  # what make_tokenizer hands on


def make_tokenizer(config: dict[str, Any]) -> Tokenizer:
    """Build a tokenizer from its :meth:`Tokenizer.config` dict.

    >>> make_tokenizer({"kind": "pixel_patch", "patch": 8}).latent_channels
    192
    """
    config = dict(config)
    kind = config.pop("kind", None)
    if kind == "wan_vae":
        from awp_rl.modules.wan_vae import WanVAETokenizer

        unknown = sorted(set(config) - set(WAN_VAE_OPTIONS))
        if unknown:  # e.g. a misspelt "temporal_pad" would have been dropped silently
            raise ValueError(f"wan_vae tokenizer: unknown option(s) {unknown}; expected a subset of {list(WAN_VAE_OPTIONS)}")
        return WanVAETokenizer(**config)
    if kind not in TOKENIZERS:
        raise ValueError(f"unknown tokenizer kind {kind!r}; expected one of {sorted(TOKENIZERS) + ['wan_vae']}")
    return TOKENIZERS[kind](**config)
