"""PushT as a TorchRL environment (pixels + agent state), with simulator-state access.

What this module exposes:

- :class:`PushTEnv` — an ``EnvBase`` around gym-pusht's ``PushTEnv`` (REFERENCE §5). Every reset and
  step tensordict holds the observation keys asked for (``pixels`` uint8 ``[3, H, W]``, ``state``
  float32 ``[2]`` agent xy, ``block_pose`` float32 ``[3]`` block x, y, angle in radians, or ``[4]`` x, y, cos, sin with
  ``block_angle="cos_sin"``), ``coverage`` float32
  ``[1]`` = area(block ∩ goal) / area(goal) (computed at reset too), ``is_success`` bool ``[1]``
  (coverage > 0.95, the env's termination) and, with ``render_layers=True``, ``pixels_layers`` uint8
  ``[4, H, W]``: the soft coverage (×255) of background, goal region, T block and agent in each
  pixel, drawn by a second render of the same scene with label colours and resized exactly like the
  image (the shifts of :mod:`awp_rl.envs.shifts` read it). Steps add ``reward`` = clip(coverage /
  0.95, 0, 1) and ``done``/``terminated`` (success); ``truncated`` comes from ``StepCounter``.
  Actions are float32 ``[2]`` target positions, clipped to [0, 512] (gym-pusht itself does not
  clip). ``set_seed(s)`` (or ``reset(seed=s)``) makes that reset seed gym-pusht with ``s``; later
  resets continue its generator, so a seed and a sequence of actions reproduce every pixel.
- :func:`make_pusht_env` — the base env plus the transform stack (shift, frame history, step
  counter); :func:`make_shift` builds one shift of :mod:`awp_rl.envs.shifts` by name.
- :class:`LayerRenderer` — the label render behind ``pixels_layers``.
- :func:`get_sim_state` / :func:`set_sim_state` — the 10 floats of :data:`SIM_STATE_FIELDS`
  (deepcopy of the gym env fails on a cffi callback; saving and restoring these works in µs).
- :func:`block_coverage`, :func:`unwrap_pusht` — helpers on the underlying gym env.

>>> env = make_pusht_env(image_size=96, seed=0)
>>> td = env.reset()
>>> td["pixels"].shape, td["state"].shape, td["coverage"].shape
(torch.Size([3, 96, 96]), torch.Size([2]), torch.Size([1]))
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import (
    CatFrames,
    Compose,
    EnvBase,
    ExcludeTransform,
    StepCounter,
    Transform,
    TransformedEnv,
    UnsqueezeTransform,
)

from awp_rl._extras import require

__all__ = [
    "BLOCK_ANGLES",
    "OBS_KEYS",
    "LAYER_NAMES",
    "SIM_STATE_FIELDS",
    "SUCCESS_THRESHOLD",
    "PushTEnv",
    "make_pusht_env",
    "get_sim_state",
    "set_sim_state",
    "block_coverage",
    "unwrap_pusht",
    "LayerRenderer",
    "SHIFTS",
    "make_shift",
    "parse_shift",
]

OBS_KEYS = ("pixels", "state", "block_pose")
"""Observation keys :class:`PushTEnv` can emit (``coverage`` and ``is_success`` are always there)."""
BLOCK_ANGLES = ("radians", "cos_sin")
"""Codes of the block angle in ``block_pose`` (``PushTEnv(block_angle=...)``)."""
LAYER_NAMES = ("background", "goal", "block", "agent")
"""Channels of ``pixels_layers``; what is left (255 - sum) is the walls and contact markers."""
SIM_STATE_FIELDS = (
    "agent_x", "agent_y", "agent_vx", "agent_vy",
    "block_x", "block_y", "block_angle", "block_vx", "block_vy", "block_angular_velocity",
)
"""Layout of the float64 vector of :func:`get_sim_state` / :func:`set_sim_state`."""
SUCCESS_THRESHOLD = 0.95
WORKSPACE = 512.0  # gym-pusht's simulator and render canvas size

# label colours of the layer render, RGBA: one channel per layer, the alpha channel is the background
_LABEL = {
    "background": (0, 0, 0, 255),
    "goal": (255, 0, 0, 0),
    "block": (0, 255, 0, 0),
    "agent": (0, 0, 255, 0),
    "other": (0, 0, 0, 0),
}
_LAYER_OF_CHANNEL = (3, 0, 1, 2)  # RGBA channel holding background, goal, block, agent


def _gym_pusht():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    return require("gym_pusht.envs.pusht", "the PushT environment")


def unwrap_pusht(env):
    """The gym-pusht ``PushTEnv`` under ``env`` (a TransformedEnv, a :class:`PushTEnv`, a gym wrapper).

    >>> unwrap_pusht(make_pusht_env(obs_keys=("state",))).__class__.__name__
    'PushTEnv'
    """
    env = getattr(env, "unwrapped", env)  # TransformedEnv -> PushTEnv -> gym env; gym wrappers
    if not isinstance(env, _gym_pusht().PushTEnv):
        raise TypeError(
            f"expected a PushT env (gym-pusht PushTEnv or awp_rl PushTEnv), got {type(env).__name__}"
        )
    return env


def _reset_pusht(env):
    gym_env = unwrap_pusht(env)
    if not hasattr(gym_env, "space"):
        raise RuntimeError("the PushT simulator is built at the first reset: call env.reset() first")
    return gym_env


def get_sim_state(env) -> np.ndarray:
    """Save the simulator state: float64 ``[10]`` laid out as :data:`SIM_STATE_FIELDS`.

    >>> env = make_pusht_env(obs_keys=("state",), seed=0); _ = env.reset()
    >>> get_sim_state(env).shape
    (10,)
    """
    gym_env = _reset_pusht(env)
    agent, block = gym_env.agent, gym_env.block
    return np.array(
        [*agent.position, *agent.velocity, *block.position, block.angle, *block.velocity,
         block.angular_velocity],
        dtype=np.float64,
    )


def set_sim_state(env, state: Sequence[float] | np.ndarray) -> None:
    """Restore a state saved by :func:`get_sim_state` (angle before position; shapes reindexed).

    The observation of the TorchRL env is not re-rendered: the next step's tensordict shows the
    restored scene. The physics engine's contact caches are not part of the state, so bodies in
    contact may continue slightly differently from the original run (apart from contacts a restored
    state replays exactly); replay seed + actions where frames must be bit-exact.

    >>> env = make_pusht_env(obs_keys=("state",), seed=0); td = env.reset()
    >>> s = get_sim_state(env); _ = env.rand_step(td); set_sim_state(env, s)
    >>> bool(np.allclose(get_sim_state(env), s))
    True
    """
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (len(SIM_STATE_FIELDS),) or not np.isfinite(state).all():
        raise ValueError(
            f"sim state must be {len(SIM_STATE_FIELDS)} finite floats laid out as {SIM_STATE_FIELDS}, "
            f"got shape {state.shape}"
        )
    gym_env = _reset_pusht(env)
    agent, block = gym_env.agent, gym_env.block
    agent.position = (state[0], state[1])
    agent.velocity = (state[2], state[3])
    block.angle = state[6]  # the angle first: setting it rotates about the centre of gravity
    block.position = (state[4], state[5])
    block.velocity = (state[7], state[8])
    block.angular_velocity = state[9]
    gym_env.space.reindex_shapes_for_body(agent)
    gym_env.space.reindex_shapes_for_body(block)


def _block_polygons(gym_env, body):
    sg = require("shapely.geometry", "PushT coverage")
    return [sg.Polygon([body.local_to_world(v) for v in s.get_vertices()]) for s in gym_env.block.shapes]


def block_coverage(env) -> float:
    """area(block ∩ goal) / area(goal), the formula gym-pusht uses for its reward (REFERENCE §5).

    >>> env = make_pusht_env(obs_keys=("state",), seed=0); _ = env.reset()
    >>> 0.0 <= block_coverage(env) <= 1.0
    True
    """
    union = require("shapely.ops", "PushT coverage").unary_union
    gym_env = _reset_pusht(env)
    goal = union(_block_polygons(gym_env, gym_env.get_goal_pose_body(gym_env.goal_pose)))
    block = union(_block_polygons(gym_env, gym_env.block))
    return float(goal.intersection(block).area / goal.area)


class LayerRenderer:
    """Second render of the scene in label colours -> uint8 ``[4, H, W]`` layer coverage ×255.

    It replays gym-pusht's ``_draw`` (goal polygons, then ``space.debug_draw``) on an RGBA canvas
    with one channel per layer (:data:`LAYER_NAMES`), then resizes it with the same ``cv2.resize``
    as the image, so the soft edges match the image's resampling. The canvas is reused between
    frames (a fresh 512² surface per frame costs more than the drawing).

    >>> env = PushTEnv(image_size=32); _ = env.set_seed(0); _ = env.reset()
    >>> LayerRenderer(32, 32)(env.unwrapped).shape
    (4, 32, 32)
    """

    def __init__(self, width: int, height: int):
        import pygame
        from gym_pusht.envs.pymunk_override import DrawOptions
        from pymunk.space_debug_draw_options import SpaceDebugColor

        self.size = (int(width), int(height))
        self.surface = pygame.Surface((int(WORKSPACE), int(WORKSPACE)), pygame.SRCALPHA, 32)
        renderer = self

        class _LabelDrawOptions(DrawOptions):
            def color_for_shape(self, shape):
                return SpaceDebugColor(*_LABEL[renderer.labels.get(shape.body, "other")])

            def draw_segment(self, a, b, color):
                # gym-pusht anti-aliases these contact markers; label them, aliased, as "other"
                pygame.draw.line(self.surface, _LABEL["other"], (round(a[0]), round(a[1])),
                                 (round(b[0]), round(b[1])), 2)

        self.options = _LabelDrawOptions(self.surface)
        self.options.collision_point_color = SpaceDebugColor(*_LABEL["other"])
        self.labels: dict = {}

    def __call__(self, gym_env) -> np.ndarray:
        import cv2
        import pygame
        import pymunk.pygame_util

        self.labels = {gym_env.block: "block", gym_env.agent: "agent"}
        surface = self.surface
        surface.fill(_LABEL["background"])
        goal_body = gym_env.get_goal_pose_body(gym_env.goal_pose)
        for shape in gym_env.block.shapes:
            points = [pymunk.pygame_util.to_pygame(goal_body.local_to_world(v), surface)
                      for v in shape.get_vertices()]
            pygame.draw.polygon(surface, _LABEL["goal"], points + [points[0]])
        gym_env.space.debug_draw(self.options)
        rgba = np.frombuffer(pygame.image.tobytes(surface, "RGBA"), np.uint8).reshape(512, 512, 4)
        small = cv2.resize(rgba, self.size)  # [H, W, 4], same interpolation as gym-pusht
        return np.ascontiguousarray(small.transpose(2, 0, 1)[list(_LAYER_OF_CHANNEL)])  # [4, H, W]


class PushTEnv(EnvBase):
    """TorchRL env over gym-pusht's ``PushTEnv``; see the module docstring for the keys.

    Args:
        image_size: side of the square ``pixels`` rendered by gym-pusht itself (drawn at 512²,
            resized).
        obs_keys: subset of :data:`OBS_KEYS`; without ``"pixels"`` nothing is rendered (fast).
        render_layers: also emit ``pixels_layers`` (needed by the texture and colour shifts).
        block_angle: how ``block_pose`` carries the angle: ``"radians"`` (gym-pusht's body angle,
            unwrapped: a turn adds 2π, so one pose has many values) or ``"cos_sin"`` (a continuous,
            one-to-one code for a policy's input).
        device: device of the output tensors.
        **gym_kwargs: passed to gym-pusht's ``PushTEnv`` (``block_cog``, ``damping``).

    >>> env = PushTEnv(image_size=64, render_layers=True); _ = env.set_seed(0)
    >>> env.reset()["pixels_layers"].shape
    torch.Size([4, 64, 64])
    """

    def __init__(
        self,
        image_size: int = 96,
        obs_keys: Sequence[str] = ("pixels", "state"),
        render_layers: bool = False,
        block_angle: str = "radians",
        device: torch.device | str = "cpu",
        **gym_kwargs,
    ):
        obs_keys = tuple(obs_keys)
        if block_angle not in BLOCK_ANGLES:
            raise ValueError(f"block_angle must be one of {BLOCK_ANGLES}, got {block_angle!r}")
        unknown = set(obs_keys) - set(OBS_KEYS)
        if unknown or not obs_keys or len(set(obs_keys)) != len(obs_keys):
            raise ValueError(f"obs_keys must be a non-empty subset of {OBS_KEYS} without repeats, got {obs_keys}")
        if int(image_size) < 8:
            raise ValueError(f"image_size must be an int >= 8, got {image_size!r}")
        if render_layers and "pixels" not in obs_keys:
            raise ValueError("render_layers=True needs 'pixels' in obs_keys")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.image_size = int(image_size)
        self.obs_keys = obs_keys
        self.render_layers = bool(render_layers)
        self.block_angle = block_angle
        self._layer_renderer: LayerRenderer | None = None
        self.gym_env = _gym_pusht().PushTEnv(
            obs_type="pixels" if "pixels" in obs_keys else "state",
            render_mode="rgb_array",
            observation_width=self.image_size,
            observation_height=self.image_size,
            **gym_kwargs,
        )
        # last seed given to set_seed and how many times it was called: the shifts follow both
        self.seed: int | None = None
        self.seed_calls = 0
        self._pending_seed: int | None = None
        self._make_specs()

    @property
    def unwrapped(self):
        """The gym-pusht env, as gymnasium's ``env.unwrapped`` (also reachable from a TransformedEnv)."""
        return self.gym_env

    def _make_specs(self) -> None:
        size = self.image_size
        obs = {
            "coverage": Bounded(0.0, 1.0, (1,), dtype=torch.float32, device=self.device),
            "is_success": Categorical(2, (1,), dtype=torch.bool, device=self.device),
        }
        if "pixels" in self.obs_keys:
            obs["pixels"] = Bounded(0, 255, (3, size, size), dtype=torch.uint8, device=self.device)
        if self.render_layers:
            obs["pixels_layers"] = Bounded(0, 255, (4, size, size), dtype=torch.uint8, device=self.device)
        if "state" in self.obs_keys:
            # the PD-driven agent can overshoot the [0, 512] targets a little: no bounds here
            obs["state"] = Unbounded((2,), dtype=torch.float32, device=self.device)
        if "block_pose" in self.obs_keys:
            width = 3 if self.block_angle == "radians" else 4
            obs["block_pose"] = Unbounded((width,), dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(obs, device=self.device)
        self.action_spec = Bounded(0.0, WORKSPACE, (2,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=self.device)
        flag = Categorical(2, (1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), device=self.device
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            if isinstance(seed, bool) or int(seed) != seed or int(seed) < 0:
                raise ValueError(f"PushT seed must be a non-negative int, got {seed!r}")
            seed = int(seed)  # numpy ints: gymnasium takes Python ints only
        self.seed = seed
        self.seed_calls += 1
        self._pending_seed = seed

    def _observation(self, pixels: np.ndarray | None, coverage: float) -> dict[str, torch.Tensor]:
        gym_env, dev = self.gym_env, self.device
        out = {
            "coverage": torch.tensor([coverage], dtype=torch.float32, device=dev),
            "is_success": torch.tensor([coverage > SUCCESS_THRESHOLD], device=dev),
        }
        if pixels is not None:
            # [H, W, 3] -> [3, H, W]
            out["pixels"] = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1))).to(dev)
        if self.render_layers:
            if self._layer_renderer is None:
                self._layer_renderer = LayerRenderer(self.image_size, self.image_size)
            layers = self._layer_renderer(gym_env)
            out["pixels_layers"] = torch.from_numpy(layers).to(dev)
        if "state" in self.obs_keys:
            out["state"] = torch.tensor(tuple(gym_env.agent.position), dtype=torch.float32, device=dev)
        if "block_pose" in self.obs_keys:
            block = gym_env.block
            angle = (block.angle,) if self.block_angle == "radians" else (math.cos(block.angle), math.sin(block.angle))
            out["block_pose"] = torch.tensor((*block.position, *angle), dtype=torch.float32, device=dev)
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, seed: int | None = None, options: dict | None = None,
               **kwargs) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"PushT reset: unexpected arguments {sorted(kwargs)} (it takes seed and options)")
        if seed is not None:  # reset(seed=s) as in gym and torchrl's GymEnv: the shifts follow it too
            self.set_seed(seed)
        seed, self._pending_seed = self._pending_seed, None
        obs, _ = self.gym_env.reset(seed=seed, options=options)
        pixels = obs if "pixels" in self.obs_keys else None
        out = self._observation(pixels, block_coverage(self.gym_env))
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().to("cpu", torch.float64).numpy()
        if action.shape != (2,):
            raise ValueError(f"PushT action must have shape (2,), got {tuple(action.shape)}")
        if not np.isfinite(action).all():  # pymunk would carry NaN into the state and the renderer
            raise ValueError(f"PushT action must be finite, got {action.tolist()}")
        # the action spec's bounds (gym-pusht does not clip: a target outside the arena drives the agent
        # through its walls, and far ones break the renderer)
        action = np.clip(action, 0.0, WORKSPACE)
        obs, reward, terminated, _, info = self.gym_env.step(action)
        pixels = obs if "pixels" in self.obs_keys else None
        out = self._observation(pixels, float(info["coverage"]))
        term = torch.tensor([bool(terminated)], device=self.device)
        out.update(
            reward=torch.tensor([reward], dtype=torch.float32, device=self.device),
            done=term,
            terminated=term.clone(),
            truncated=torch.zeros(1, dtype=torch.bool, device=self.device),
        )
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.gym_env.close()
        super().close(raise_if_closed=raise_if_closed)


SHIFTS = ("color", "texture", "light")
"""Shift names, in the order :func:`make_pusht_env` applies them: colour reads the renderer's own
background colour, texture only swaps the background term, lighting acts on the finished frame."""


def parse_shift(name: str) -> tuple[str, int | None]:
    """A shift name's kind and texture seed: ``"texture@3"`` (one texture, drawn from seed 3, kept in
    every episode) is ``("texture", 3)``; the names of :data:`SHIFTS` are ``(name, None)``.

    >>> parse_shift("texture@3"), parse_shift("light")
    (('texture', 3), ('light', None))
    """
    kind, sep, arg = str(name).partition("@")
    if kind not in SHIFTS or (sep and (kind != "texture" or not arg.isdigit())):
        raise ValueError(f"unknown shift {name!r}; expected one of {SHIFTS}, 'texture@<k>' "
                         "(k a non-negative int: one texture kept in every episode) or None")
    return kind, int(arg) if sep else None


def make_shift(name: str, strength: float = 1.0, seed: int | None = None) -> Transform:
    """Build one visual shift of :mod:`awp_rl.envs.shifts` by name (one of ``SHIFTS``, or
    ``"texture@<k>"``: the texture drawn from seed ``k``, the same in every episode).

    >>> make_shift("light", 0.5).__class__.__name__
    'RandomLighting'
    >>> make_shift("texture@3").texture_seed
    3
    """
    from awp_rl.envs import shifts

    kind, texture_seed = parse_shift(name)
    if kind == "texture":
        return shifts.BackgroundTexture(strength=strength, seed=seed, texture_seed=texture_seed)
    return {"light": shifts.RandomLighting, "color": shifts.RandomColor}[kind](strength=strength, seed=seed)


def make_pusht_env(
    image_size: int = 96,
    history: int = 1,
    obs_keys: Sequence[str] = ("pixels", "state"),
    seed: int | None = None,
    shift: str | Sequence[str] | None = None,
    device: torch.device | str = "cpu",
    max_steps: int = 300,
    shift_strength: float = 1.0,
    **kw,
) -> TransformedEnv:
    """PushT with the transform stack: shift(s) -> drop layers -> frame history -> StepCounter.

    Args:
        image_size: side of ``pixels``.
        history: frames kept per observation; > 1 turns ``pixels`` into ``[history, 3, H, W]``
            and ``state`` into ``[history, 2]`` (the first frame repeated at reset).
        obs_keys: subset of :data:`OBS_KEYS`.
        seed: seed of the first reset (``None``: unseeded).
        shift: ``"texture"``, ``"light"``, ``"color"``, several of them (applied in the order of
            :data:`SHIFTS`), or ``None``; ``"texture@<k>"`` keeps one texture (seed ``k``) in every
            episode instead of drawing a new one at each reset.
        device: device of the env's tensors.
        max_steps: episode length before truncation.
        shift_strength: strength in [0, 1] of every shift.
        **kw: forwarded to :class:`PushTEnv` (``block_angle``) and on to gym-pusht's ``PushTEnv``
            (``block_cog``, ``damping``).

    >>> env = make_pusht_env(history=2, shift="texture", seed=0)
    >>> env.rollout(3)["next", "pixels"].shape
    torch.Size([3, 2, 3, 96, 96])
    """
    if int(history) < 1:
        raise ValueError(f"history must be >= 1, got {history!r}")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
    names = () if shift is None else (shift,) if isinstance(shift, str) else tuple(shift)
    kinds = {name: parse_shift(name)[0] for name in names}
    if len(set(kinds.values())) != len(names):
        raise ValueError(f"shift={shift!r} names the same shift twice")
    names = tuple(sorted(names, key=lambda name: SHIFTS.index(kinds[name])))
    obs_keys = tuple(obs_keys)
    if names and "pixels" not in obs_keys:
        raise ValueError(f"shift={shift!r} needs 'pixels' in obs_keys, got {obs_keys}")
    shifts = [make_shift(name, shift_strength) for name in names]  # seed=None: follow the env seed
    needs_layers = any(getattr(t, "needs_layers", False) for t in shifts)
    want_layers = bool(kw.pop("render_layers", False))  # the caller's own: kept in the output
    base = PushTEnv(image_size=image_size, obs_keys=obs_keys, render_layers=needs_layers or want_layers,
                    device=device, **kw)
    transforms: list[Transform] = list(shifts)
    if needs_layers and not want_layers:
        transforms.append(ExcludeTransform("pixels_layers"))
    if history > 1:
        for key in obs_keys:
            dim = -4 if key == "pixels" else -2
            transforms += [
                UnsqueezeTransform(dim, in_keys=[key]),  # [3, H, W] -> [1, 3, H, W]; [2] -> [1, 2]
                CatFrames(N=history, dim=dim, in_keys=[key]),  # -> [history, ...]
            ]
    transforms.append(StepCounter(max_steps=max_steps))
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env
