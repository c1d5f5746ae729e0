"""Rotary position embeddings: 1-D for action/force tokens, 3-D (t, h, w) for video tokens.

The 3-D layout follows Cosmos-Predict2: the head dim is split h = w = 2*(hd // 6), t = the rest;
the base theta of each axis is stretched by ``ratio ** (d / (d - 2))`` (NTK extrapolation); the
angles are laid out ``cat([t, h, w] * 2)`` and applied with non-interleaved rotate-half.
"""
from __future__ import annotations

import functools

import torch


def _axis_freqs(dim: int, ratio: float, device=None) -> torch.Tensor:
    theta = 10000.0 * ratio ** (dim / (dim - 2)) if dim > 2 else 10000.0
    exponents = torch.arange(0, dim, 2, device=device, dtype=torch.float32)[: dim // 2] / dim
    return 1.0 / theta**exponents  # [dim // 2], float32 as Cosmos computes it


def _cached(fn):
    """Memoise a table builder (the streams ask for the same tables at every denoising step).

    The tables are shared: treat them as read-only. They are built outside inference mode so that
    a table first made under ``torch.inference_mode`` can still be saved for a later backward."""
    memo = functools.lru_cache(maxsize=64)(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        kwargs["device"] = torch.device(kwargs["device"]) if kwargs.get("device") is not None else None
        with torch.inference_mode(False):
            return memo(*args, **kwargs)

    wrapper.cache_clear = memo.cache_clear
    return wrapper


@_cached
def rope_1d(n: int, head_dim: int, offset: int = 0, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin of shape ``[n, head_dim]`` for positions ``offset .. offset + n - 1`` (cached, read-only)."""
    pos = torch.arange(offset, offset + n, device=device, dtype=torch.float32)
    freqs = torch.outer(pos, _axis_freqs(head_dim, 1.0, device))  # [n, hd/2]
    angles = torch.cat([freqs, freqs], dim=-1)
    return angles.cos(), angles.sin()


@_cached
def rope_3d(t: int, h: int, w: int, head_dim: int, ratios=(1.0, 1.0, 1.0),
            device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin of shape ``[t * h * w, head_dim]`` over a (t, h, w) grid, tokens ordered t-major
    (cached, read-only)."""
    dim_h = head_dim // 6 * 2
    dim_w = dim_h
    dim_t = head_dim - dim_h - dim_w
    ratio_t, ratio_h, ratio_w = ratios
    ft = torch.outer(torch.arange(t, device=device, dtype=torch.float32), _axis_freqs(dim_t, ratio_t, device))
    fh = torch.outer(torch.arange(h, device=device, dtype=torch.float32), _axis_freqs(dim_h, ratio_h, device))
    fw = torch.outer(torch.arange(w, device=device, dtype=torch.float32), _axis_freqs(dim_w, ratio_w, device))
    grid = torch.cat(
        [
            ft[:, None, None, :].expand(t, h, w, -1),
            fh[None, :, None, :].expand(t, h, w, -1),
            fw[None, None, :, :].expand(t, h, w, -1),
        ],
        dim=-1,
    ).reshape(t * h * w, head_dim // 2)
    angles = torch.cat([grid, grid], dim=-1)  # [N, hd]
    return angles.cos(), angles.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``x`` [..., N, hd] by the angles of ``cos``/``sin`` (broadcastable to ``x``; e.g.
    [N, hd] for ``x`` [B, H, N, hd], or [N, 1, hd] for ``x`` [B, N, H, hd]), rotate-half layout.

    Computed in ``x``'s dtype (fp32 stays exact; under bf16 autocast this avoids three fp32
    round trips of q and k): ``x * cos + rotate_half(x) * sin`` in two passes."""
    x1, x2 = x.chunk(2, dim=-1)
    rotated = torch.cat([-x2, x1], dim=-1)
    return torch.addcmul(x * cos.to(x.dtype), rotated, sin.to(x.dtype))
