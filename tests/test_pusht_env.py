"""PushT TorchRL env: specs, keys, seeding, coverage, simulator-state access."""
from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from awp_rl.envs.pusht import (  # noqa: E402
    SIM_STATE_FIELDS,
    PushTEnv,
    block_coverage,
    get_sim_state,
    make_pusht_env,
    set_sim_state,
    unwrap_pusht,
)

SIZE = 48  # small frames keep the tests fast; the defaults (96) are exercised by the benchmark


def _actions(n: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) * 512


def _run(env, actions: torch.Tensor) -> tuple[torch.Tensor, list]:
    """Reset, then step through ``actions``; returns the reset td and the list of next tds."""
    td = env.reset()
    first, steps = td.clone(), []
    for action in actions:
        td = env.step(td.set("action", action))
        steps.append(td["next"].clone())
        td = td["next"]
    return first, steps


class TestSpecs:
    @pytest.mark.parametrize("history", [1, 3])
    def test_check_env_specs(self, history):
        check_env_specs(make_pusht_env(image_size=SIZE, history=history, seed=0))

    def test_check_env_specs_state_only(self):
        check_env_specs(make_pusht_env(obs_keys=("state", "block_pose"), seed=0))

    def test_base_env_with_layers(self):
        env = PushTEnv(image_size=SIZE, render_layers=True)
        env.set_seed(0)
        check_env_specs(env)
        layers = env.reset()["pixels_layers"]
        assert layers.shape == (4, SIZE, SIZE) and layers.dtype == torch.uint8
        # the four layers plus the walls cover every pixel once
        assert int(layers.int().sum(0).max()) <= 255 + 4

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="history"):
            make_pusht_env(history=0)
        with pytest.raises(ValueError, match="obs_keys"):
            make_pusht_env(obs_keys=("pixels", "velocity"))
        with pytest.raises(ValueError, match="needs 'pixels'"):
            make_pusht_env(obs_keys=("state",), shift="texture")
        with pytest.raises(ValueError, match="unknown shift"):
            make_pusht_env(shift="fog")

    def test_repeated_obs_keys_bad_seeds_and_render_layers_kw(self):
        """A repeated obs key stacked its frame history twice; numpy seeds crashed in gymnasium at the
        next reset; ``render_layers=True`` passed through ``**kw`` collided with the shifts' own."""
        with pytest.raises(ValueError, match="without repeats"):
            make_pusht_env(obs_keys=("state", "state"), history=2)
        env = make_pusht_env(image_size=16)
        env.set_seed(np.int64(3))
        first = env.reset()["state"]
        env.set_seed(3)
        assert torch.equal(env.reset()["state"], first)
        for bad in (-1, 2.5, True):
            with pytest.raises(ValueError, match="non-negative int"):
                env.set_seed(bad)
        assert "pixels_layers" in make_pusht_env(image_size=16, render_layers=True).reset().keys()
        for shift in ("texture", "color"):  # shifts that need the layers themselves: the caller's are kept
            assert "pixels_layers" in make_pusht_env(image_size=16, shift=shift, render_layers=True).reset().keys()
            assert "pixels_layers" not in make_pusht_env(image_size=16, shift=shift).reset().keys()

    def test_out_of_range_actions_are_clipped_to_the_spec(self):
        """gym-pusht takes any target: one outside [0, 512] drove the agent through the walls (and far
        ones broke the renderer); the env clips to the action spec's bounds."""
        wild, clipped = make_pusht_env(image_size=16, seed=0), make_pusht_env(image_size=16, seed=0)
        a, b = wild.reset(), clipped.reset()
        for _ in range(5):
            a = wild.step(a.set("action", torch.tensor([1e6, -300.0])))["next"]
            b = clipped.step(b.set("action", torch.tensor([512.0, 0.0])))["next"]
        assert torch.equal(a["state"], b["state"]) and torch.equal(a["pixels"], b["pixels"])
        assert ((a["state"] >= 0) & (a["state"] <= 512)).all()

    def test_non_finite_action_raises(self):
        env = make_pusht_env(image_size=16, seed=0)
        td = env.reset()
        with pytest.raises(ValueError, match="finite"):
            env.step(td.set("action", torch.tensor([float("nan"), 100.0])))


class TestBlockAngle:
    def test_cos_sin_codes_the_same_angle_without_turns(self):
        """One physical pose, one code: the radians variant reads the unwrapped body angle (a turn
        adds 2π), cos_sin reads the same angle's cosine and sine."""
        envs = {code: make_pusht_env(obs_keys=("state", "block_pose"), block_angle=code, seed=3)
                for code in ("radians", "cos_sin")}
        actions = _actions(25, seed=1)
        runs = {code: _run(env, actions) for code, env in envs.items()}
        (first_r, steps_r), (first_c, steps_c) = runs["radians"], runs["cos_sin"]
        for td_r, td_c in zip([first_r, *steps_r], [first_c, *steps_c]):
            pose_r, pose_c = td_r["block_pose"], td_c["block_pose"]
            assert pose_r.shape == (3,) and pose_c.shape == (4,)
            torch.testing.assert_close(pose_c[:2], pose_r[:2])
            torch.testing.assert_close(pose_c[2:], torch.stack([pose_r[2].cos(), pose_r[2].sin()]))
        # the same pose one turn later (the body angle + 2π): a new radians value, the same code
        turned = {}
        for code, env in envs.items():
            unwrap_pusht(env).block.angle += 2 * np.pi
            turned[code] = env.base_env._observation(None, 0.0)["block_pose"]
        assert float(turned["radians"][2] - steps_r[-1]["block_pose"][2]) == pytest.approx(2 * np.pi, abs=1e-5)
        torch.testing.assert_close(turned["cos_sin"], steps_c[-1]["block_pose"], atol=1e-5, rtol=0)

    def test_bad_block_angle(self):
        with pytest.raises(ValueError, match="block_angle must be one of"):
            PushTEnv(obs_keys=("state",), block_angle="degrees")

    def test_recipe_state_carries_the_code(self):
        from awp_rl.builders import make_env, task_dims

        cfg = {"env": {"name": "pusht", "image_size": 16, "obs_keys": ["state"], "block_pose_in_state": True,
                       "block_angle": "cos_sin"}}
        assert task_dims(cfg)["state_dim"] == 6
        state = make_env(cfg, history=2, seed=0).reset()["state"]
        assert state.shape == (2, 6)
        torch.testing.assert_close(state[:, 4] ** 2 + state[:, 5] ** 2, torch.ones(2))
        cfg["env"]["block_angle"] = "radians"
        assert task_dims(cfg)["state_dim"] == 5 and make_env(cfg, history=2, seed=0).reset()["state"].shape == (2, 5)


class TestKeys:
    @pytest.mark.parametrize("history", [1, 3])
    def test_reset_and_step_keys(self, history):
        env = make_pusht_env(image_size=SIZE, history=history, seed=0)
        first, steps = _run(env, _actions(2))
        lead = () if history == 1 else (history,)
        for td in (first, steps[-1]):
            assert td["pixels"].shape == (*lead, 3, SIZE, SIZE) and td["pixels"].dtype == torch.uint8
            assert td["state"].shape == (*lead, 2) and td["state"].dtype == torch.float32
            assert td["coverage"].shape == (1,) and td["coverage"].dtype == torch.float32
            assert td["is_success"].shape == (1,) and td["is_success"].dtype == torch.bool
            for key in ("done", "terminated", "truncated"):
                assert td[key].shape == (1,) and td[key].dtype == torch.bool
            assert td["step_count"].shape == (1,)
        step = steps[-1]
        assert step["reward"].shape == (1,) and step["reward"].dtype == torch.float32
        assert int(step["step_count"]) == 2

    def test_history_repeats_first_frame_at_reset(self):
        env = make_pusht_env(image_size=SIZE, history=3, seed=0)
        first, steps = _run(env, _actions(1))
        assert (first["pixels"] == first["pixels"][:1]).all()
        assert (first["state"] == first["state"][:1]).all()
        # after one step the newest slot is the new frame, the older ones the reset frame
        assert (steps[0]["pixels"][:2] == first["pixels"][:2]).all()
        assert torch.equal(steps[0]["state"][:2], first["state"][:2])
        assert not torch.equal(steps[0]["state"][2], first["state"][2])

    def test_state_is_agent_position(self):
        env = make_pusht_env(image_size=SIZE, seed=0)
        _, steps = _run(env, _actions(2))
        agent = unwrap_pusht(env).agent.position
        assert torch.allclose(steps[-1]["state"], torch.tensor(tuple(agent), dtype=torch.float32))

    def test_truncation_by_step_counter(self):
        env = make_pusht_env(obs_keys=("state",), seed=0, max_steps=3)
        rollout = env.rollout(10, break_when_any_done=True)
        assert rollout.shape == (3,)
        assert bool(rollout["next", "truncated"][-1]) and not bool(rollout["next", "terminated"][-1])


class TestSeeding:
    def test_same_seed_same_pixels(self):
        actions = _actions(5)
        runs = [_run(make_pusht_env(image_size=SIZE, seed=7), actions) for _ in range(2)]
        (f0, s0), (f1, s1) = runs
        assert torch.equal(f0["pixels"], f1["pixels"])
        for a, b in zip(s0, s1):
            assert torch.equal(a["pixels"], b["pixels"]) and torch.equal(a["state"], b["state"])

    def test_different_seed_different_start(self):
        a = make_pusht_env(image_size=SIZE, seed=1).reset()
        b = make_pusht_env(image_size=SIZE, seed=2).reset()
        assert not torch.equal(a["pixels"], b["pixels"])

    def test_reset_seed_argument_seeds_like_set_seed(self):
        """``env.reset(seed=s)`` (as in gym and torchrl's GymEnv) seeds the episode — it was ignored —
        shifts included; an unknown reset argument is refused."""
        env = make_pusht_env(image_size=SIZE, shift="texture")
        first = env.reset(seed=3)
        again = env.reset(seed=3)
        assert torch.equal(first["pixels"], again["pixels"]) and torch.equal(first["state"], again["state"])
        ref = make_pusht_env(image_size=SIZE, shift="texture", seed=3).reset()
        assert torch.equal(first["pixels"], ref["pixels"])
        with pytest.raises(TypeError, match="unexpected arguments"):
            env.reset(sed=3)

    def test_set_seed_restarts_the_episode_stream(self):
        env = make_pusht_env(image_size=SIZE, seed=3)
        first = env.reset()["pixels"]
        second = env.reset()["pixels"]
        env.set_seed(3)
        assert torch.equal(env.reset()["pixels"], first)
        assert not torch.equal(first, second)


class TestCoverage:
    def test_reset_coverage_is_the_formula(self):
        env = make_pusht_env(obs_keys=("state",), seed=0)
        for _ in range(3):
            td = env.reset()
            assert td["coverage"].item() == pytest.approx(block_coverage(env), abs=1e-6)
            assert bool(td["is_success"]) == (td["coverage"].item() > 0.95)

    def test_step_coverage_matches_gym_info_and_reward(self):
        env = make_pusht_env(obs_keys=("state",), seed=0)
        _, steps = _run(env, _actions(3))
        td = steps[-1]
        assert td["coverage"].item() == pytest.approx(block_coverage(env), abs=1e-5)
        assert td["reward"].item() == pytest.approx(min(td["coverage"].item() / 0.95, 1.0), abs=1e-6)

    def test_block_on_goal_is_success_and_terminates(self):
        env = make_pusht_env(obs_keys=("state",), seed=0)
        td = env.reset()
        # agent in a corner at rest, block exactly on the goal pose (256, 256, pi/4) at rest
        set_sim_state(env, [60.0, 60.0, 0.0, 0.0, 256.0, 256.0, np.pi / 4, 0.0, 0.0, 0.0])
        assert block_coverage(env) == pytest.approx(1.0, abs=1e-6)
        td = env.step(td.set("action", torch.tensor([60.0, 60.0])))["next"]
        assert bool(td["is_success"]) and bool(td["terminated"]) and bool(td["done"])
        assert td["reward"].item() == pytest.approx(1.0)


class TestSimState:
    def test_roundtrip(self):
        env = make_pusht_env(obs_keys=("state",), seed=0)
        _run(env, _actions(4))
        saved = get_sim_state(env)
        assert saved.shape == (len(SIM_STATE_FIELDS),) and saved.dtype == np.float64
        _run(env, _actions(3, seed=1))
        set_sim_state(env, saved)
        np.testing.assert_array_equal(get_sim_state(env), saved)

    def test_restore_without_contact_replays_exactly(self):
        env = make_pusht_env(obs_keys=("state",), seed=0)
        # the agent far from the block: no contact caches involved
        state = np.array([60.0, 60.0, 0, 0, 300.0, 300.0, 0.3, 0, 0, 0])
        actions = torch.tensor([[80.0, 60.0], [100.0, 70.0], [90.0, 90.0]])
        td, runs = env.reset(), []
        for _ in range(2):
            set_sim_state(env, state)
            for action in actions:
                td = env.step(td.set("action", action))["next"]
            runs.append(get_sim_state(env))
        np.testing.assert_array_equal(runs[0], runs[1])
        assert np.linalg.norm(runs[0][:2] - [90.0, 90.0]) < 40.0  # the agent followed its targets

    def test_set_rejects_bad_state(self):
        env = make_pusht_env(obs_keys=("state",), seed=0)
        env.reset()
        with pytest.raises(ValueError, match="shape"):
            set_sim_state(env, np.zeros(5))
        with pytest.raises(ValueError, match="finite"):
            set_sim_state(env, np.full(10, np.nan))

    def test_unwrapped_is_the_gym_env(self):
        # gymnasium-style helpers that read ``env.unwrapped`` work on the TorchRL env too
        env = make_pusht_env(obs_keys=("state",), seed=0)
        env.reset()
        assert env.unwrapped is unwrap_pusht(env) is env.base_env.gym_env

    def test_needs_a_reset_first(self):
        with pytest.raises(RuntimeError, match="reset"):
            get_sim_state(make_pusht_env(obs_keys=("state",)))

    def test_unwrap_rejects_other_envs(self):
        with pytest.raises(TypeError, match="PushT"):
            unwrap_pusht(object())
