"""Noise-level and conditioning embeddings (Cosmos-Predict2 adaLN-LoRA timestep embedding)."""
from __future__ import annotations

import math

import torch
from torch import nn


def timestep_sinusoid(t: torch.Tensor, dim: int) -> torch.Tensor:
    """[cos, sin] features of ``t`` (any shape) -> ``[*t.shape, dim]``; frequencies 1 .. 1e-4."""
    half = dim // 2
    exponent = -math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half
    angles = t.float().unsqueeze(-1) * exponent.exp()  # [..., half]
    return torch.cat([angles.cos(), angles.sin()], dim=-1)


class Timesteps(nn.Module):
    """Sinusoidal features of the (scaled) flow time; no parameters (Cosmos ``t_embedder.0``)."""

    def __init__(self, dim: int, scale: float = 1.0) -> None:
        super().__init__()
        self.dim = dim
        self.scale = scale

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return timestep_sinusoid(t * self.scale, self.dim)


class TimestepEmbedding(nn.Module):
    """Cosmos ``t_embedder.1``: returns the raw sinusoid and the shared adaLN-LoRA vector.

    ``linear_2(silu(linear_1(s)))`` gives the ``3 * dim`` vector added to every block's
    modulation; the raw sinusoid ``s`` (RMS-normalised by the caller) is the block embedding.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.linear_1 = nn.Linear(dim, dim, bias=False)
        self.activation = nn.SiLU()
        self.linear_2 = nn.Linear(dim, 3 * dim, bias=False)

    def forward(self, sinusoid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sinusoid, self.linear_2(self.activation(self.linear_1(sinusoid)))


class ConditionEmbedder(nn.Module):
    """Shared conditioning of the paper: MLP(robot state) + MLP(pooled text), added to the noise-level
    embedding of every stream. The last layers are zero-initialised so that a stream loaded from a
    checkpoint without them (e.g. Cosmos) is unchanged until they are trained.
    """

    def __init__(self, dim: int, state_dim: int | None, text_pool_dim: int | None) -> None:
        super().__init__()
        self.state_mlp = _mlp(state_dim, dim) if state_dim else None
        self.text_mlp = _mlp(text_pool_dim, dim) if text_pool_dim else None

    def forward(self, state: torch.Tensor | None, text_pooled: torch.Tensor | None) -> torch.Tensor | None:
        out = None
        if self.state_mlp is not None and state is not None:
            out = self.state_mlp(state)
        if self.text_mlp is not None and text_pooled is not None:
            text = self.text_mlp(text_pooled)
            out = text if out is None else out + text
        return out  # [B, D] or None

    def reset_parameters(self) -> None:
        for mlp in (self.state_mlp, self.text_mlp):
            if mlp is not None:
                nn.init.zeros_(mlp[-1].weight)
                nn.init.zeros_(mlp[-1].bias)


def _mlp(in_dim: int, dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
