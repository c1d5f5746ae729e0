"""Visual domain shifts for PushT as TorchRL transforms (test-time distribution shifts for AdaOL).

Each shift acts on pixel keys only (uint8 ``[..., 3, H, W]`` in and out: one frame, a frame stack
or a batch), has a ``strength`` in [0, 1] (0 leaves pixels untouched) and is seeded: episode ``k``
after the seed ``s`` draws its parameters from ``numpy.random.default_rng([s, salt, k])``, so a seed
and a sequence of resets and steps reproduce every frame. With ``seed=None`` a shift follows the
seed given to its env's ``set_seed`` (each worker of a ``ParallelEnv`` then gets its own stream),
or, if its env has none, a random seed drawn once. Re-seeding the env restarts the episode count,
so ``env.set_seed(s)`` replays the same scenes and the same shifts.

- :class:`BackgroundTexture` — the background becomes a texture: a new one per episode, or one
  texture kept for every episode (``texture_seed``: the test-time shift that persists, which online
  adaptation can learn across trials).
- :class:`RandomLighting` — brightness and a spatial gradient, new every step.
- :class:`RandomColor` — colour of the T block and of the agent, new every step.

Texture and colour need to know which pixel shows what: they read ``<key>_layers`` (uint8
``[..., 4, H, W]``, the soft coverage ×255 of background, goal, block and agent), produced by
``awp_rl.envs.pusht.PushTEnv(render_layers=True)`` from a second render of the scene with the
renderer's geometry, so anti-aliased and resized edges are blended exactly and the goal region is
never mistaken for background. Put the shifts inside each worker env (they are stateful), before
frame stacking, as :func:`awp_rl.envs.pusht.make_pusht_env` does.

>>> from awp_rl.envs.pusht import make_pusht_env
>>> env = make_pusht_env(shift="texture", seed=0)
>>> env.reset()["pixels"].dtype
torch.uint8
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, Transform

from awp_rl.envs.textures import TEXTURE_KINDS, random_texture

__all__ = ["PixelShift", "BackgroundTexture", "RandomLighting", "RandomColor", "layers_key"]

# Fixed colours of gym-pusht's renderer (gym_pusht/envs/pusht.py, pymunk_override.DrawOptions)
BACKGROUND_RGB = (255, 255, 255)  # screen.fill((255, 255, 255))
GOAL_RGB = (144, 238, 144)  # pygame.Color("LightGreen")
WALL_RGB = (211, 211, 211)  # pygame.Color("LightGray")
BLOCK_RGB = (119, 136, 153)  # pygame.Color("LightSlateGray"), outline; the fill is 1.2x lighter
AGENT_RGB = (65, 105, 225)  # pygame.Color("RoyalBlue"), rim; the centre is 1.2x lighter
_BG, _GOAL, _BLOCK, _AGENT = range(4)  # channels of the layers tensor


def layers_key(key: NestedKey) -> NestedKey:
    """The layer-coverage key paired with a pixel key: ``"pixels"`` -> ``"pixels_layers"``.

    >>> layers_key(("next", "pixels"))
    ('next', 'pixels_layers')
    """
    if isinstance(key, str):
        return f"{key}_layers"
    return (*key[:-1], f"{key[-1]}_layers")


def _rgb(colour: Sequence[float], like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(colour, dtype=torch.float32, device=like.device).view(3, 1, 1)


def _to_uint8(x: torch.Tensor) -> torch.Tensor:
    return x.round_().clamp_(0, 255).to(torch.uint8)


class PixelShift(Transform):
    """Base class: seeded, per-episode and per-step parameters applied to uint8 pixel keys.

    Subclasses set ``needs_layers``, a ``salt`` and implement ``_new_episode(rng)``,
    ``_new_step(rng)`` and ``_shift(pixels, layers)``.

    Args:
        strength: amount of shift in [0, 1].
        seed: seed of the parameter stream (``None``: follow the env's ``set_seed``).
        in_keys: pixel keys to shift (default ``["pixels"]``).
    """

    needs_layers = False
    salt = 0

    def __init__(
        self,
        strength: float = 1.0,
        seed: int | None = None,
        in_keys: Sequence[NestedKey] | None = None,
    ):
        in_keys = ["pixels"] if in_keys is None else list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        if not 0.0 <= float(strength) <= 1.0:
            raise ValueError(f"strength must be in [0, 1], got {strength!r}")
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        self.strength = float(strength)
        self.seed = None if seed is None else int(seed)
        self._fallback_seed = int(np.random.SeedSequence().entropy % (2**63))
        self._stream_seed: tuple[int, int] | None = None
        self._episode = -1
        self._rng: np.random.Generator | None = None

    # -- seeding -------------------------------------------------------------------------
    def _env_seed(self) -> tuple[int | None, int]:
        """The seed of the base env's last ``set_seed`` and the number of such calls.

        awp_rl's PushTEnv keeps them in ``seed`` and ``seed_calls``; other envs give ``(None, 0)``.
        """
        obj = self
        for _ in range(8):  # transform -> Compose -> TransformedEnv
            try:
                obj = obj.container
            except AttributeError:
                return None, 0
            if obj is None:
                return None, 0
            if isinstance(obj, EnvBase):
                base = getattr(obj, "base_env", obj)
                seed = getattr(base, "seed", None)
                seed = int(seed) if isinstance(seed, (int, np.integer)) else None
                return seed, int(getattr(base, "seed_calls", 0))
        return None, 0

    @property
    def episode(self) -> int:
        """Index of the current episode in the current seed's stream (-1 before the first reset)."""
        return self._episode

    def _start_episode(self) -> None:
        env_seed, seed_calls = self._env_seed()
        seed = self.seed if self.seed is not None else env_seed
        seed = self._fallback_seed if seed is None else seed % (2**63)
        if (seed, seed_calls) != self._stream_seed:  # new seed, or the env was re-seeded
            self._stream_seed, self._episode = (seed, seed_calls), -1
        self._episode += 1
        self._rng = np.random.default_rng([seed, self.salt, self._episode])
        self._new_episode(self._rng)
        self._new_step(self._rng)

    def _new_episode(self, rng: np.random.Generator) -> None:
        """Draw the per-episode parameters."""

    def _new_step(self, rng: np.random.Generator) -> None:
        """Draw the per-step parameters (also called once at reset)."""

    # -- transform hooks -----------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._start_episode()
        return self._call(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._rng is None:
            self._start_episode()
        else:
            self._new_step(self._rng)
        return self._call(next_tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._rng is None:
            self._start_episode()
        for key in self.in_keys:
            pixels = next_tensordict.get(key, None)
            if pixels is None:
                if self.missing_tolerance:
                    continue
                raise KeyError(f"{type(self).__name__}: pixel key {key!r} not found")
            if pixels.dtype != torch.uint8 or pixels.ndim < 3 or pixels.shape[-3] != 3:
                raise ValueError(
                    f"{type(self).__name__} expects uint8 [..., 3, H, W] under {key!r}, "
                    f"got {pixels.dtype} {tuple(pixels.shape)}"
                )
            layers = None
            if self.needs_layers:
                layers = next_tensordict.get(layers_key(key), None)
                if layers is None:
                    raise KeyError(
                        f"{type(self).__name__} needs {layers_key(key)!r} next to {key!r}: build the "
                        "env with PushTEnv(render_layers=True) and keep this shift before the "
                        "transform that drops the layers"
                    )
                if layers.shape[:-3] != pixels.shape[:-3] or layers.shape[-3:] != (4, *pixels.shape[-2:]):
                    raise ValueError(
                        f"layers {tuple(layers.shape)} do not match pixels {tuple(pixels.shape)}"
                    )
            if self.strength > 0:
                next_tensordict.set(key, self._shift(pixels, layers))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Apply the current parameters (for replay-buffer or offline use)."""
        return self._call(tensordict)

    def _shift(self, pixels: torch.Tensor, layers: torch.Tensor | None) -> torch.Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        extra = "".join(f", {k}={v}" for k, v in self._repr_extra().items())
        return f"{type(self).__name__}(strength={self.strength}, seed={self.seed}{extra}, in_keys={self.in_keys})"

    def _repr_extra(self) -> dict:
        return {}


class BackgroundTexture(PixelShift):
    """Replace the background with a texture, fixed within an episode, new at each reset.

    Args:
        textures: ``"procedural"`` (generated by :mod:`awp_rl.envs.textures`) or a list of
            ``[H, W, 3]`` uint8 arrays or image paths (resized to the frame).
        kinds: procedural kinds to draw from (default: all of ``TEXTURE_KINDS``).
        strength: 0 keeps the white background, 1 shows the texture, in between blends.
        texture_seed: ``None`` draws a new texture at every reset (from the episode's stream);
            an int keeps one texture, drawn from this seed alone, in every episode of every env
            whatever their seeds (a persistent shift: ``make_shift("texture@3")``).
        seed, in_keys: see :class:`PixelShift`.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> px = torch.full((3, 8, 8), 255, dtype=torch.uint8)
    >>> layers = torch.zeros(4, 8, 8, dtype=torch.uint8); layers[0] = 255  # all background
    >>> td = BackgroundTexture(seed=0)(TensorDict(pixels=px, pixels_layers=layers))
    >>> bool((td["pixels"] != 255).any())
    True
    """

    needs_layers = True
    salt = 1

    def __init__(
        self,
        textures: str | Sequence[np.ndarray | str | Path] = "procedural",
        kinds: Sequence[str] = TEXTURE_KINDS,
        strength: float = 1.0,
        seed: int | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        texture_seed: int | None = None,
    ):
        super().__init__(strength=strength, seed=seed, in_keys=in_keys)
        if texture_seed is not None and (not isinstance(texture_seed, (int, np.integer)) or texture_seed < 0):
            raise ValueError(f"texture_seed must be a non-negative int or None, got {texture_seed!r}")
        self.texture_seed = None if texture_seed is None else int(texture_seed)
        self.kinds = tuple(kinds)
        bad = set(self.kinds) - set(TEXTURE_KINDS)
        if bad or not self.kinds:
            raise ValueError(f"kinds must be a non-empty subset of {TEXTURE_KINDS}, got {self.kinds}")
        if isinstance(textures, str):
            if textures != "procedural":
                raise ValueError(f"textures must be 'procedural' or a list, got {textures!r}")
            self._images: list[torch.Tensor] | None = None
        else:
            self._images = [self._load(t) for t in textures]
            if not self._images:
                raise ValueError("textures list is empty")
        # a persistent texture's seed is fixed here; otherwise each episode draws one
        self._texture_seed: list[int] | None = None if texture_seed is None else [int(texture_seed), self.salt]
        self._texture: torch.Tensor | None = None  # float32 [3, H, W] for the current episode

    @staticmethod
    def _load(texture: np.ndarray | str | Path) -> torch.Tensor:
        if isinstance(texture, (str, Path)):
            from PIL import Image

            with Image.open(texture) as img:
                texture = np.asarray(img.convert("RGB"))
        array = np.asarray(texture)
        if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
            raise ValueError(f"a texture must be a uint8 [H, W, 3] array, got {array.dtype} {array.shape}")
        return torch.from_numpy(np.ascontiguousarray(array.transpose(2, 0, 1))).float()  # [3, h, w]

    def _new_episode(self, rng: np.random.Generator) -> None:
        if self.texture_seed is not None:  # one texture for every episode: keep it
            return
        self._texture_seed = [int(x) for x in rng.integers(0, 2**63, size=2)]
        self._texture = None  # generated at the frame size on first use

    def _repr_extra(self) -> dict:
        return {} if self.texture_seed is None else {"texture_seed": self.texture_seed}

    def _make_texture(self, height: int, width: int) -> torch.Tensor:
        rng = np.random.default_rng(self._texture_seed)
        if self._images is None:
            tex = torch.from_numpy(random_texture(height, width, rng, self.kinds).transpose(2, 0, 1)).float()
        else:
            image = self._images[int(rng.integers(len(self._images)))]
            tex = F.interpolate(image[None], size=(height, width), mode="bilinear", antialias=True,
                                align_corners=False)[0]
        return tex  # [3, H, W]

    def _shift(self, pixels: torch.Tensor, layers: torch.Tensor) -> torch.Tensor:
        height, width = pixels.shape[-2:]
        if self._texture is None or self._texture.shape[-2:] != (height, width):
            self._texture = self._make_texture(height, width)
        tex = self._texture.to(pixels.device)
        white = _rgb(BACKGROUND_RGB, pixels)
        alpha = layers[..., _BG : _BG + 1, :, :].float() / 255.0  # [..., 1, H, W]
        # the frame is a linear blend of layers; swap the background term: white -> texture
        out = pixels.float() + alpha * (self.strength * (tex - white))
        return _to_uint8(out)


class RandomLighting(PixelShift):
    """Global brightness and a linear spatial gradient of illumination, redrawn every step.

    gain(x, y) = 1 + strength * (b + g · (x, y)) with b ~ U(-0.4, 0.4), |g| ~ U(0, 0.4) in a random
    direction, (x, y) in [-1, 1]²; pixels are multiplied by the gain and clipped.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> px = torch.full((3, 8, 8), 128, dtype=torch.uint8)
    >>> bool((RandomLighting(seed=0)(TensorDict(pixels=px))["pixels"] != 128).any())
    True
    """

    salt = 2

    def _new_step(self, rng: np.random.Generator) -> None:
        self._brightness = float(rng.uniform(-0.4, 0.4))
        angle, magnitude = rng.uniform(0.0, 2 * np.pi), rng.uniform(0.0, 0.4)
        self._gradient = (float(magnitude * np.cos(angle)), float(magnitude * np.sin(angle)))

    def _shift(self, pixels: torch.Tensor, layers: torch.Tensor | None) -> torch.Tensor:
        height, width = pixels.shape[-2:]
        y = torch.linspace(-1.0, 1.0, height, device=pixels.device).view(height, 1)
        x = torch.linspace(-1.0, 1.0, width, device=pixels.device).view(1, width)
        gx, gy = self._gradient
        gain = (1.0 + self.strength * (self._brightness + gx * x + gy * y)).clamp_(min=0.0)  # [H, W]
        return _to_uint8(pixels.float() * gain)


class RandomColor(PixelShift):
    """Recolour the T block and the agent, with new random colours every step.

    Each object's contribution to a pixel (the pixel minus its background, goal and wall parts,
    known from the layers) is scaled per channel by ``1 + strength * (target / base - 1)``, so
    shading and soft edges are kept and background/goal pixels are untouched.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> px = torch.tensor(BLOCK_RGB, dtype=torch.uint8).view(3, 1, 1).expand(3, 4, 4).clone()
    >>> layers = torch.zeros(4, 4, 4, dtype=torch.uint8); layers[2] = 255  # all block
    >>> bool((RandomColor(seed=0)(TensorDict(pixels=px, pixels_layers=layers))["pixels"] != px).any())
    True
    """

    needs_layers = True
    salt = 3

    def _new_step(self, rng: np.random.Generator) -> None:
        self._targets = rng.uniform(20.0, 235.0, size=(2, 3))  # block, agent RGB

    def _gain(self, target: np.ndarray, base: Sequence[int], like: torch.Tensor) -> torch.Tensor:
        ratio = target / np.asarray(base, dtype=np.float64)
        return _rgb(1.0 + self.strength * (ratio - 1.0), like)  # [3, 1, 1]

    def _shift(self, pixels: torch.Tensor, layers: torch.Tensor) -> torch.Tensor:
        alpha = layers.float() / 255.0  # [..., 4, H, W]
        a_bg, a_goal, a_block, a_agent = alpha.split(1, dim=-3)  # each [..., 1, H, W]
        a_other = (1.0 - alpha.sum(dim=-3, keepdim=True)).clamp_(min=0.0)
        known = a_bg * _rgb(BACKGROUND_RGB, pixels) + a_goal * _rgb(GOAL_RGB, pixels) \
            + a_other * _rgb(WALL_RGB, pixels)
        objects = (pixels.float() - known).clamp_(min=0.0)  # block + agent contribution
        total = (a_block + a_agent).clamp_(min=1e-6)
        gain_block = self._gain(self._targets[0], BLOCK_RGB, pixels)
        gain_agent = self._gain(self._targets[1], AGENT_RGB, pixels)
        delta = objects * (a_block * (gain_block - 1.0) + a_agent * (gain_agent - 1.0)) / total
        return _to_uint8(pixels.float() + delta)
