"""AdaOL: the chunk actor, the online hook (LoRA updates on mode-II loss), safety, a Trainer run."""
import pytest
import torch

from awp_rl.collectors import add_init_tracker, make_chunk_actor
from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer


def _make_policy(seed=0, **kw):
    torch.manual_seed(seed)
    return AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8), num_steps=2, **kw)


def _make_env(seed=0, max_steps=300, **kw):
    from awp_rl.envs import make_pusht_env

    return add_init_tracker(make_pusht_env(image_size=32, history=2, seed=seed, max_steps=max_steps, **kw))


class TestChunkActor:
    def test_rollout_executes_n_steps_then_replans(self):
        policy = _make_policy()
        actor = make_chunk_actor(policy, n_action_steps=3)
        td = _make_env(max_steps=4).rollout(8, actor, break_when_any_done=False)
        # episode 1: steps 0-3 (truncated at 4), episode 2 starts at step 4 and replans at once
        assert td["counter"][:, 0].tolist() == [1, 2, 3, 1, 1, 2, 3, 1]
        assert actor.actor.calls == 4
        chunk, counter = td["action_chunk"], td["counter"][:, 0].long()
        assert chunk.shape == (8, policy.horizons.horizon, 2)
        torch.testing.assert_close(td["action"], chunk[torch.arange(8), counter - 1], rtol=0, atol=0)
        # the chunk is held between plans and renewed at each plan
        assert torch.equal(chunk[0], chunk[2]) and not torch.equal(chunk[2], chunk[3])

    def test_plans_from_the_frame_history(self):
        policy = _make_policy()
        actor = make_chunk_actor(policy, n_action_steps=8, generator=torch.Generator().manual_seed(3))
        td = _make_env().reset()
        assert td["pixels"].shape == (2, 3, 32, 32)  # [T_c, 3, H, W]
        actor(td)
        expected = policy.act(td.select("pixels", "state").unsqueeze(0).clone(),
                              generator=torch.Generator().manual_seed(3))["action"][0]
        torch.testing.assert_close(td["action_chunk"], expected, rtol=0, atol=0)
        torch.testing.assert_close(td["action"], expected[0], rtol=0, atol=0)

    @pytest.mark.parametrize("n", [0, 9, 2.5])
    def test_rejects_bad_n_action_steps(self, n):
        with pytest.raises(ValueError, match="n_action_steps"):
            make_chunk_actor(_make_policy(), n_action_steps=n)

    def test_needs_an_action_expert(self):
        policy = _make_policy(with_action=False)
        with pytest.raises(ValueError, match="action expert"):
            make_chunk_actor(policy, n_action_steps=2)

    def test_init_tracker_added_once(self):
        env = _make_env()
        n = len(env.transform)
        assert len(add_init_tracker(env).transform) == n
