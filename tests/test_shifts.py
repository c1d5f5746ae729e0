"""Visual domain shifts: they change pixels only, reproducibly, with correct masks."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("gym_pusht")

from torchrl.envs import ParallelEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from awp_rl.envs import shifts as S  # noqa: E402
from awp_rl.envs.pusht import PushTEnv, make_pusht_env, unwrap_pusht  # noqa: E402
from awp_rl.envs.textures import TEXTURE_KINDS, make_texture, random_texture  # noqa: E402

SIZE = 48
SHIFTS = ("texture", "light", "color")
NON_PIXEL_KEYS = ("state", "coverage", "is_success", "reward", "done", "terminated", "truncated")


def _actions(n: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) * 512


def _episodes(env, actions: torch.Tensor, n_episodes: int = 1) -> list[list]:
    """Per episode: the reset td then each step's next td (cloned)."""
    out = []
    for _ in range(n_episodes):
        td = env.reset()
        frames = [td.clone()]
        for action in actions:
            td = env.step(td.set("action", action))["next"]
            frames.append(td.clone())
        out.append(frames)
    return out


@functools.lru_cache(maxsize=None)
def _pusht_frame(seed: int = 3, steps: int = 8, size: int = 96):
    """A base-env frame with its layers, after the agent has pushed a little (cached: clone it)."""
    env = PushTEnv(image_size=size, render_layers=True)
    env.set_seed(seed)
    td = env.reset()
    for action in _actions(steps, seed):
        td = env.step(td.set("action", action))["next"]
    return env, td


def _goal_interior(env, size: int, margin: float = 3.0) -> torch.Tensor:
    """Pixels whose sample point lies ``margin`` px (of 512) inside the goal T (shapely, no layers).

    cv2's bilinear resize reads the 2x2 source pixels around that point, so 3 px is enough.
    """
    import shapely.geometry as sg
    from shapely.ops import unary_union

    gym_env = unwrap_pusht(env)
    body = gym_env.get_goal_pose_body(gym_env.goal_pose)
    goal = unary_union(
        [sg.Polygon([body.local_to_world(v) for v in s.get_vertices()]) for s in gym_env.block.shapes]
    ).buffer(-margin)
    scale = 512 / size
    mask = torch.zeros(size, size, dtype=torch.bool)
    for y in range(size):
        for x in range(size):
            mask[y, x] = goal.contains(sg.Point((x + 0.5) * scale - 0.5, (y + 0.5) * scale - 0.5))
    return mask


class TestEnvWithShifts:
    @pytest.mark.parametrize("shift", SHIFTS)
    def test_check_env_specs(self, shift):
        check_env_specs(make_pusht_env(image_size=SIZE, shift=shift, seed=0))

    @pytest.mark.parametrize("shift", SHIFTS)
    def test_changes_pixels_not_dynamics(self, shift):
        actions = _actions(4)
        base = _episodes(make_pusht_env(image_size=SIZE, seed=5), actions)[0]
        shifted = _episodes(make_pusht_env(image_size=SIZE, seed=5, shift=shift), actions)[0]
        assert "pixels_layers" not in shifted[0].keys()
        changed = 0
        for b, s in zip(base, shifted):
            changed += int(not torch.equal(b["pixels"], s["pixels"]))
            for key in NON_PIXEL_KEYS:
                if key in b.keys():
                    assert torch.equal(b[key], s[key]), key
        assert changed == len(base)  # every frame, the reset one included

    @pytest.mark.parametrize("shift", SHIFTS)
    def test_reproducible_per_seed(self, shift):
        actions = _actions(3)
        runs = [_episodes(make_pusht_env(image_size=SIZE, seed=2, shift=shift), actions, 2) for _ in range(2)]
        for ep0, ep1 in zip(*runs):
            for a, b in zip(ep0, ep1):
                assert torch.equal(a["pixels"], b["pixels"])
        other = _episodes(make_pusht_env(image_size=SIZE, seed=9, shift=shift), actions)[0]
        assert not torch.equal(other[0]["pixels"], runs[0][0][0]["pixels"])

    def test_reseeding_the_env_replays_the_shift(self):
        env = make_pusht_env(image_size=SIZE, seed=3, shift="texture")
        first, second = env.reset()["pixels"], env.reset()["pixels"]
        env.set_seed(3)
        assert torch.equal(env.reset()["pixels"], first)
        assert torch.equal(env.reset()["pixels"], second)

    @pytest.mark.parametrize("shift", SHIFTS)
    def test_with_history(self, shift):
        env = make_pusht_env(image_size=SIZE, history=2, seed=0, shift=shift)
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", "pixels"].shape == (3, 2, 3, SIZE, SIZE)
        assert td["next", "pixels"].dtype == torch.uint8

    def test_combined_shifts(self):
        actions = _actions(3)
        base = _episodes(make_pusht_env(image_size=SIZE, seed=5), actions)[0]
        shifts = ["light", "texture", "color"]
        check_env_specs(make_pusht_env(image_size=SIZE, seed=5, shift=shifts))
        env = make_pusht_env(image_size=SIZE, seed=5, shift=shifts)
        names = [type(t).__name__ for t in env.transform[:3]]
        assert names == ["RandomColor", "BackgroundTexture", "RandomLighting"]
        for b, s in zip(base, _episodes(env, actions)[0]):
            assert not torch.equal(b["pixels"], s["pixels"])
            assert torch.equal(b["state"], s["state"]) and torch.equal(b["coverage"], s["coverage"])

    def test_strength_zero_is_identity(self):
        actions = _actions(2)
        base = _episodes(make_pusht_env(image_size=SIZE, seed=4), actions)[0]
        for shift in SHIFTS:
            env = make_pusht_env(image_size=SIZE, seed=4, shift=shift, shift_strength=0.0)
            for b, s in zip(base, _episodes(env, actions)[0]):
                assert torch.equal(b["pixels"], s["pixels"])


class TestTimeVariation:
    @pytest.mark.parametrize("shift", ["light", "color"])
    def test_changes_every_step(self, shift):
        actions = torch.full((3, 2), 100.0)  # keep the agent away from the block
        base = _episodes(make_pusht_env(image_size=SIZE, seed=6), actions)[0]
        shifted = _episodes(make_pusht_env(image_size=SIZE, seed=6, shift=shift), actions)[0]
        deltas = [s["pixels"].float() - b["pixels"].float() for b, s in zip(base, shifted)]
        for d0, d1 in zip(deltas, deltas[1:]):
            assert not torch.allclose(d0, d1, atol=2.0)

    def test_texture_fixed_within_episode_new_across(self):
        env = PushTEnv(image_size=SIZE, render_layers=True)
        env.set_seed(1)
        from torchrl.envs import TransformedEnv

        env = TransformedEnv(env, S.BackgroundTexture(seed=0))
        episodes = _episodes(env, _actions(3), n_episodes=2)
        for frames in episodes:  # background seen in two frames: same texture pixel
            a, b = frames[0], frames[-1]
            both_bg = (a["pixels_layers"][0] == 255) & (b["pixels_layers"][0] == 255)
            assert both_bg.sum() > 100
            assert torch.equal(a["pixels"][:, both_bg], b["pixels"][:, both_bg])
        a, b = episodes[0][0], episodes[1][0]
        both_bg = (a["pixels_layers"][0] == 255) & (b["pixels_layers"][0] == 255)
        assert not torch.equal(a["pixels"][:, both_bg], b["pixels"][:, both_bg])


    def test_texture_seed_keeps_one_texture_across_episodes_and_env_seeds(self):
        """``texture@k``: the same background in every episode of every env seed; another k differs."""
        actions = _actions(1)

        def first_frames(name, env_seed, n_episodes=2):
            env = make_pusht_env(image_size=SIZE, seed=env_seed, shift=name)
            layers_env = PushTEnv(image_size=SIZE, render_layers=True)  # same scene: the background mask
            layers_env.set_seed(env_seed)
            out = []
            for frames in _episodes(env, actions, n_episodes):
                out.append(frames[0]["pixels"])
            masks = [layers_env.reset()["pixels_layers"][0] == 255 for _ in range(n_episodes)]
            return out, masks

        (a0, a1), (m0, m1) = first_frames("texture@3", env_seed=1)
        (b0, _), (n0, _) = first_frames("texture@3", env_seed=7)
        (c0, _), (k0, _) = first_frames("texture@4", env_seed=1)
        (d0, d1), _ = first_frames("texture", env_seed=1)
        bg = m0 & m1 & n0 & k0
        assert bg.sum() > 100
        assert torch.equal(a0[:, bg], a1[:, bg])  # next episode, same texture
        assert torch.equal(a0[:, bg], b0[:, bg])  # another env seed, same texture
        assert not torch.equal(a0[:, bg], c0[:, bg])  # another texture seed
        assert not torch.equal(d0[:, m0 & m1], d1[:, m0 & m1])  # the default still draws per episode

    def test_texture_seed_names(self):
        from awp_rl.envs.pusht import make_shift, parse_shift

        assert parse_shift("texture@0") == ("texture", 0) and parse_shift("color") == ("color", None)
        assert make_shift("texture@12").texture_seed == 12
        assert make_shift("texture").texture_seed is None
        assert "texture_seed=12" in repr(make_shift("texture@12"))
        for bad in ("texture@", "texture@-1", "texture@x", "light@2", "fog"):
            with pytest.raises(ValueError, match="unknown shift"):
                make_shift(bad)
        with pytest.raises(ValueError, match="twice"):
            make_pusht_env(image_size=SIZE, shift=("texture", "texture@1"))
        with pytest.raises(ValueError, match="texture_seed"):
            S.BackgroundTexture(texture_seed=-2)


class TestMasks:
    def test_layers_reconstruct_the_frame(self):
        # the renderer's fixed colours blended by the layers give back every non-object pixel
        _, td = _pusht_frame()
        alpha = td["pixels_layers"].float() / 255
        other = (1 - alpha.sum(0)).clamp(min=0)
        rgb = lambda c: torch.tensor(c, dtype=torch.float32).view(3, 1, 1)  # noqa: E731
        recon = alpha[0] * rgb(S.BACKGROUND_RGB) + alpha[1] * rgb(S.GOAL_RGB) + other * rgb(S.WALL_RGB)
        no_object = (alpha[2] + alpha[3]) == 0
        assert (td["pixels"].float() - recon).abs()[:, no_object].max() <= 2.0

    def test_texture_leaves_goal_region(self):
        env, td = _pusht_frame()
        goal = _goal_interior(env, 96)
        assert goal.sum() > 100
        out = S.BackgroundTexture(seed=0)(td.clone())["pixels"]
        assert torch.equal(out[:, goal], td["pixels"][:, goal])
        background = td["pixels_layers"][0] == 255
        assert (out[:, background] != 255).any(0).float().mean() > 0.5

    def test_texture_leaves_block_and_agent(self):
        _, td = _pusht_frame()
        objects = (td["pixels_layers"][2] + td["pixels_layers"][3]) >= 255
        assert objects.sum() > 10
        out = S.BackgroundTexture(seed=1)(td.clone())["pixels"]
        assert torch.equal(out[:, objects], td["pixels"][:, objects])

    def test_color_changes_objects_only(self):
        env, td = _pusht_frame()
        out = S.RandomColor(seed=0)(td.clone())["pixels"]
        layers = td["pixels_layers"]
        no_object = (layers[2] == 0) & (layers[3] == 0)
        assert torch.equal(out[:, no_object], td["pixels"][:, no_object])
        block = layers[2] == 255
        assert (out[:, block] != td["pixels"][:, block]).any(0).float().mean() > 0.9
        goal = _goal_interior(env, 96) & no_object
        assert torch.equal(out[:, goal], td["pixels"][:, goal])


class TestTransformUnit:
    def _td(self, lead=()):
        _, td = _pusht_frame()
        px, layers = td["pixels"], td["pixels_layers"]
        px = px.expand(*lead, *px.shape).clone()
        layers = layers.expand(*lead, *layers.shape).clone()
        return TensorDict(pixels=px, pixels_layers=layers, batch_size=lead)

    @pytest.mark.parametrize("cls", [S.BackgroundTexture, S.RandomLighting, S.RandomColor])
    @pytest.mark.parametrize("lead", [(), (3,), (2, 3)])
    def test_single_stacked_batched(self, cls, lead):
        td = self._td(lead)
        out = cls(seed=0)(td.clone())["pixels"]
        assert out.shape == td["pixels"].shape and out.dtype == torch.uint8
        assert not torch.equal(out, td["pixels"])
        single = cls(seed=0)(self._td())["pixels"]  # same parameters -> same per frame
        assert torch.equal(out.reshape(-1, *single.shape)[0], single)

    def test_needs_layers(self):
        td = TensorDict(pixels=torch.zeros(3, 8, 8, dtype=torch.uint8))
        with pytest.raises(KeyError, match="pixels_layers"):
            S.BackgroundTexture(seed=0)(td)
        with pytest.raises(ValueError, match="uint8"):
            S.RandomLighting(seed=0)(TensorDict(pixels=torch.zeros(3, 8, 8)))

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="strength"):
            S.RandomLighting(strength=1.5)
        with pytest.raises(ValueError, match="kinds"):
            S.BackgroundTexture(kinds=("marble",))
        with pytest.raises(ValueError, match="uint8"):
            S.BackgroundTexture(textures=[np.zeros((4, 4), np.uint8)])

    def test_custom_textures_arrays_and_paths(self, tmp_path):
        from PIL import Image

        red = np.zeros((10, 12, 3), np.uint8)
        red[..., 0] = 200
        path = tmp_path / "red.png"
        Image.fromarray(red).save(path)
        td = self._td()
        bg = td["pixels_layers"][0] == 255
        for textures in ([red], [str(path)]):
            out = S.BackgroundTexture(textures=textures, seed=0)(td.clone())["pixels"]
            assert (out[:, bg] == torch.tensor([200, 0, 0], dtype=torch.uint8).view(3, 1)).all()

    def test_strength_blends(self):
        td = self._td()
        bg = td["pixels_layers"][0] == 255
        full = S.BackgroundTexture(seed=0, strength=1.0)(td.clone())["pixels"][:, bg].float()
        half = S.BackgroundTexture(seed=0, strength=0.5)(td.clone())["pixels"][:, bg].float()
        assert (half - (full + 255) / 2).abs().max() <= 1.0


class TestTextures:
    @pytest.mark.parametrize("kind", TEXTURE_KINDS)
    def test_kind(self, kind):
        a = make_texture(kind, 32, 40, np.random.default_rng(0))
        b = make_texture(kind, 32, 40, np.random.default_rng(0))
        c = make_texture(kind, 32, 40, np.random.default_rng(1))
        assert a.shape == (32, 40, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        assert a.reshape(-1, 3).std(0).max() > 10  # a pattern, not a flat colour

    def test_random_texture_and_errors(self):
        assert random_texture(8, 8, np.random.default_rng(0), kinds=("dots",)).shape == (8, 8, 3)
        with pytest.raises(ValueError, match="unknown texture kind"):
            make_texture("marble", 8, 8, np.random.default_rng(0))


def _parallel_smoke(mp_start_method: str) -> None:
    factory = functools.partial(make_pusht_env, image_size=32, shift="texture")
    env = ParallelEnv(2, factory, mp_start_method=mp_start_method)
    try:
        env.set_seed(0)
        td = env.rollout(2)
        assert td["next", "pixels"].shape == (2, 2, 3, 32, 32)
        assert td["next", "pixels"].dtype == torch.uint8
        # each worker follows its own seed: different textures (a corner that shows background)
        corner = td["pixels"][:, 0, :, 2:4, 2:4]
        assert not torch.equal(corner[0], corner[1])
    finally:
        env.close()


def test_parallel_env_smoke():
    _parallel_smoke("fork")  # fork: the workers skip re-importing torch (fast)


@pytest.mark.slow
def test_parallel_env_spawn():
    _parallel_smoke("spawn")  # torchrl's default start method: the factory is pickled
