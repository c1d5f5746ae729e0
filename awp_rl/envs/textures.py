"""Procedural background textures for the visual domain shifts (no downloads, numpy only).

Each generator maps ``(height, width, rng)`` to a uint8 ``[H, W, 3]`` image; the randomness (colours,
scale, orientation, phase) comes only from ``rng``, so a texture is reproducible from its seed.

>>> import numpy as np
>>> tex = make_texture("wood", 96, 96, np.random.default_rng(0))
>>> tex.shape, tex.dtype
((96, 96, 3), dtype('uint8'))
"""
from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["TEXTURE_KINDS", "make_texture", "random_texture"]


def _two_colours(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two random RGB colours (float, [0, 255]) that differ by at least 60 in some channel."""
    c0 = rng.uniform(0.0, 255.0, size=3)
    c1 = rng.uniform(0.0, 255.0, size=3)
    while np.abs(c0 - c1).max() < 60.0:
        c1 = rng.uniform(0.0, 255.0, size=3)
    return c0, c1


def _grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates in [0, 1): ``y`` [H, 1] and ``x`` [1, W]."""
    y = (np.arange(height, dtype=np.float64)[:, None] + 0.5) / height
    x = (np.arange(width, dtype=np.float64)[None, :] + 0.5) / width
    return y, x


def _mix(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Blend two random colours with weights ``t`` in [0, 1] ([H, W]) -> uint8 [H, W, 3]."""
    c0, c1 = _two_colours(rng)
    img = c0 + np.clip(t, 0.0, 1.0)[..., None] * (c1 - c0)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _value_noise(height: int, width: int, rng: np.random.Generator, octaves: int = 4) -> np.ndarray:
    """Fractal value noise (smoothstep-interpolated random lattices, halving amplitude) in [0, 1]."""
    y, x = _grid(height, width)
    total = np.zeros((height, width))
    amp, norm = 1.0, 0.0
    cells = int(rng.integers(3, 7))
    for _ in range(octaves):
        lattice = rng.uniform(size=(cells + 1, cells + 1))
        gy, gx = y * cells, x * cells  # lattice coordinates
        iy, ix = np.floor(gy).astype(int), np.floor(gx).astype(int)
        fy, fx = gy - iy, gx - ix
        sy, sx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)  # smoothstep
        top = lattice[iy, ix] * (1 - sx) + lattice[iy, ix + 1] * sx
        bottom = lattice[iy + 1, ix] * (1 - sx) + lattice[iy + 1, ix + 1] * sx
        total += amp * (top * (1 - sy) + bottom * sy)
        norm += amp
        amp *= 0.5
        cells *= 2
    return total / norm


def checker(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """A (possibly rotated) checkerboard with 3 to 12 squares per side."""
    y, x = _grid(height, width)
    n = rng.uniform(3.0, 12.0)
    a = rng.uniform(0.0, np.pi / 2)
    u, v = np.cos(a) * x + np.sin(a) * y, -np.sin(a) * x + np.cos(a) * y
    t = (np.floor(u * n) + np.floor(v * n)) % 2
    return _mix(t, rng)


def stripes(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Soft or hard stripes at a random angle and frequency."""
    y, x = _grid(height, width)
    freq = rng.uniform(3.0, 14.0)
    a = rng.uniform(0.0, np.pi)
    phase = rng.uniform(0.0, 2 * np.pi)
    wave = np.sin(2 * np.pi * freq * (np.cos(a) * x + np.sin(a) * y) + phase)
    t = (wave > 0).astype(np.float64) if rng.uniform() < 0.5 else 0.5 * (wave + 1)
    return _mix(t, rng)


def noise(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Perlin-like fractal value noise (clouds)."""
    return _mix(_value_noise(height, width, rng), rng)


def wood(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Wood-like rings: concentric bands around an off-screen centre, perturbed by noise."""
    y, x = _grid(height, width)
    cy, cx = rng.uniform(-0.5, 1.5, size=2)
    r = np.sqrt((y - cy) ** 2 + (x - cx) ** 2)
    rings = rng.uniform(6.0, 18.0)
    t = (r * rings + 1.5 * _value_noise(height, width, rng, octaves=3)) % 1.0
    return _mix(t ** 0.6, rng)


def dots(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """A regular lattice of discs, randomly spaced and sized."""
    y, x = _grid(height, width)
    n = rng.uniform(4.0, 12.0)
    radius = rng.uniform(0.15, 0.4)
    oy, ox = rng.uniform(size=2)
    dy, dx = (y * n + oy) % 1.0 - 0.5, (x * n + ox) % 1.0 - 0.5
    t = (dy ** 2 + dx ** 2 < radius ** 2).astype(np.float64)
    return _mix(t, rng)


_GENERATORS: dict[str, Callable[[int, int, np.random.Generator], np.ndarray]] = {
    "checker": checker,
    "stripes": stripes,
    "noise": noise,
    "wood": wood,
    "dots": dots,
}
TEXTURE_KINDS: tuple[str, ...] = tuple(_GENERATORS)


def make_texture(kind: str, height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Generate one texture of ``kind`` (one of :data:`TEXTURE_KINDS`).

    Args:
        kind: texture family.
        height, width: output size in pixels.
        rng: the only source of randomness.

    Returns:
        uint8 array ``[height, width, 3]``.

    >>> make_texture("checker", 8, 8, np.random.default_rng(1)).shape
    (8, 8, 3)
    """
    if kind not in _GENERATORS:
        raise ValueError(f"unknown texture kind {kind!r}; expected one of {TEXTURE_KINDS}")
    if height < 1 or width < 1:
        raise ValueError(f"texture size must be positive, got {height}x{width}")
    return _GENERATORS[kind](height, width, rng)


def random_texture(
    height: int, width: int, rng: np.random.Generator, kinds: tuple[str, ...] = TEXTURE_KINDS
) -> np.ndarray:
    """Pick a kind uniformly from ``kinds`` with ``rng`` and generate it.

    >>> random_texture(16, 16, np.random.default_rng(2), kinds=("dots",)).dtype
    dtype('uint8')
    """
    if not kinds:
        raise ValueError("kinds must name at least one texture kind")
    kind = kinds[int(rng.integers(len(kinds)))]
    return make_texture(kind, height, width, rng)
