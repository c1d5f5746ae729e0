"""Tests of the scripted PushT expert (awp_rl/envs/pusht_expert.py)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # pygame's pkg_resources warning on import (also filtered in pyproject)
    from gym_pusht.envs.pusht import PushTEnv

from awp_rl.envs.pusht_expert import (
    DEMO_SEED_OFFSET,
    PushTExpert,
    block_keypoints,
    get_sim_state,
    run_expert_episode,
    set_sim_state,
)

# Seeds whose episodes are short (< 70 steps), so the suite stays fast.
FAST_SEEDS = (DEMO_SEED_OFFSET + 2, DEMO_SEED_OFFSET + 19)


def _make_env(seed: int, n_random_steps: int = 0) -> PushTEnv:
    env = PushTEnv(obs_type="state")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(n_random_steps):
        env.step(rng.uniform(100, 412, size=2))
    return env


@pytest.fixture(scope="module")
def episode():
    return run_expert_episode(FAST_SEEDS[0])


class TestSimState:
    def test_round_trip_is_exact(self):
        for seed in range(5):
            src = _make_env(seed, n_random_steps=8)  # random pushes: nonzero velocities, any angle
            dst = _make_env(seed + 100)
            state = get_sim_state(src)
            set_sim_state(dst, state)
            np.testing.assert_array_equal(get_sim_state(dst), state)
            np.testing.assert_array_equal(
                dst.get_keypoints(dst._block_shapes), src.get_keypoints(src._block_shapes)
            )
            np.testing.assert_array_equal(dst.get_obs(), src.get_obs())

    def test_restored_env_simulates_alike(self):
        src, dst = _make_env(3, n_random_steps=5), _make_env(7)
        set_sim_state(dst, get_sim_state(src))
        rng = np.random.default_rng(0)
        for _ in range(20):
            action = rng.uniform(100, 412, size=2)
            np.testing.assert_allclose(dst.step(action)[0], src.step(action)[0], rtol=0, atol=1e-6)

    def test_keypoints_match_env(self):
        env = _make_env(11, n_random_steps=3)
        pose = get_sim_state(env)[4:7]
        expected = env.get_keypoints(env._block_shapes)
        got = block_keypoints(pose)
        # same 8 points, up to order
        assert np.abs(got[:, None] - expected[None]).sum(-1).min(axis=1).max() < 1e-9

    def test_bad_state_is_rejected(self):
        env = _make_env(0)
        with pytest.raises(ValueError, match="10 finite floats"):
            set_sim_state(env, np.zeros(5))
        with pytest.raises(TypeError, match="PushTEnv"):
            get_sim_state(object())
        with pytest.raises(RuntimeError, match="reset"):
            get_sim_state(PushTEnv(obs_type="state"))


class TestExpert:
    @pytest.mark.parametrize("seed", FAST_SEEDS)
    def test_solves_fixed_seeds(self, seed):
        out = run_expert_episode(seed)
        assert out["success"], f"seed {seed}: max coverage {max(out['coverage']):.3f} in {out['steps']} steps"
        assert out["coverage"][-1] > 0.95
        assert out["actions"].shape == (out["steps"], 2)
        assert ((out["actions"] >= 0) & (out["actions"] <= 512)).all()

    def test_replay_is_bit_exact(self, episode):
        env = PushTEnv(obs_type="state")
        obs, _ = env.reset(seed=FAST_SEEDS[0])
        states, sim_states, coverage = [obs], [get_sim_state(env)], []
        for step, action in enumerate(episode["actions"]):
            obs, _, terminated, _, info = env.step(action)
            states.append(obs)
            sim_states.append(get_sim_state(env))
            coverage.append(info["coverage"])
            assert terminated == (step == episode["steps"] - 1)
        np.testing.assert_array_equal(np.array(states), episode["states"])
        np.testing.assert_array_equal(np.array(sim_states), episode["sim_states"])
        # coverage comes from shapely, whose intersection area can differ in the last bit between
        # env instances (GEOS), although the physics above is bit-exact
        np.testing.assert_allclose(coverage, episode["coverage"], rtol=0, atol=1e-12)
        assert info["is_success"]

    def test_replay_through_pixel_env(self, episode):
        env = PushTEnv(obs_type="pixels_agent_pos", observation_width=96, observation_height=96)
        obs, _ = env.reset(seed=FAST_SEEDS[0])
        agent_pos = [obs["agent_pos"]]
        for action in episode["actions"]:
            obs, _, terminated, _, info = env.step(action)
            agent_pos.append(obs["agent_pos"])
        assert obs["pixels"].shape == (96, 96, 3)
        np.testing.assert_array_equal(np.array(agent_pos), episode["states"][:, :2])
        assert terminated and info["is_success"]

    def test_episode_is_deterministic(self, episode):
        again = run_expert_episode(FAST_SEEDS[0], expert=PushTExpert(seed=0))
        np.testing.assert_array_equal(again["actions"], episode["actions"])

    def test_act_only_reads_env(self):
        env = _make_env(DEMO_SEED_OFFSET + 5)
        before = get_sim_state(env)
        expert = PushTExpert()
        expert.reset(env)
        expert.act(env)
        np.testing.assert_array_equal(get_sim_state(env), before)

    def test_replans_when_block_is_moved(self):
        env = _make_env(FAST_SEEDS[1])
        expert = PushTExpert()
        expert.reset(env)
        for _ in range(15):
            env.step(expert.act(env))
        plans = expert.n_plans
        state = get_sim_state(env)
        state[4:6] += 40.0  # an outside disturbance the plan did not foresee
        set_sim_state(env, state)
        info = {"is_success": False}
        for _ in range(285):
            _, _, terminated, _, info = env.step(expert.act(env))
            if terminated:
                break
        assert expert.n_plans > plans
        assert info["is_success"]

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="n_candidates"):
            PushTExpert(n_candidates=0)
        with pytest.raises(ValueError, match="push_step"):
            PushTExpert(push_step=0.0)
        with pytest.raises(ValueError, match="max_steps"):
            run_expert_episode(DEMO_SEED_OFFSET, max_steps=0)
