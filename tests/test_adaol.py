"""AdaOL: the chunk actor, the online transition buffer, the LoRA hook (updates, safety, state), a Trainer run.

Most tests run on :class:`SquareWorld`, a tiny seeded image world (a blob moved by velocity actions)
whose ``domain`` changes the colours: a visual shift like PushT's, fast enough to train a tiny
model on in seconds. The chunk actor is also rolled out on PushT.
"""
import copy
import time
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatFrames, Compose, EnvBase, InitTracker, StepCounter, TransformedEnv, UnsqueezeTransform

from awp_rl.collectors import add_init_tracker, make_chunk_actor
from awp_rl.collectors.adaol import COUNTERS, AdaOLHook, make_adaol_trainer
from awp_rl.collectors.online import OnlineTransitionBuffer
from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
from awp_rl.modules.lora import lora_parameters
from awp_rl.objectives import AWPLoss

SIZE = 16


class SquareWorld(EnvBase):
    """A Gaussian blob at ``state`` in [0,1]², moved by ``0.08 * action`` (action in [-1,1]²).

    ``domain`` "A" draws white on black, "B" blue on orange (the shift). ``pixels_mode`` turns the
    camera into a garbage stream: "blank" (zeros), "noise" (uniform noise), "frozen" (the first
    frame forever). Reward = 1 - distance to the centre; success within 0.05 of it.
    """

    COLOURS = {"A": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)), "B": ((0.8, 0.3, 0.1), (0.1, 0.2, 0.9))}

    def __init__(self, domain="A", pixels_mode="normal"):
        super().__init__(batch_size=torch.Size([]))
        self.domain, self.pixels_mode = domain, pixels_mode
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, (3, SIZE, SIZE), dtype=torch.uint8), state=Unbounded((2,)),
            is_success=Categorical(2, (1,), dtype=torch.bool))
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        flag = Categorical(2, (1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone())
        self.rng = torch.Generator().manual_seed(0)
        self.goal = torch.tensor([0.5, 0.5])
        self._frozen = None

    def _set_seed(self, seed):
        self.rng.manual_seed(int(seed))

    def _render(self):
        if self.pixels_mode == "blank":
            return torch.zeros(3, SIZE, SIZE, dtype=torch.uint8)
        if self.pixels_mode == "noise":
            return torch.randint(0, 256, (3, SIZE, SIZE), dtype=torch.uint8, generator=self.rng)
        if self.pixels_mode == "frozen" and self._frozen is not None:
            return self._frozen.clone()
        bg, fg = (torch.tensor(c).view(3, 1, 1) for c in self.COLOURS[self.domain])
        ys, xs = torch.meshgrid(torch.arange(SIZE) + 0.5, torch.arange(SIZE) + 0.5, indexing="ij")
        c = self.pos * SIZE
        blob = torch.exp(-((xs - c[0]) ** 2 + (ys - c[1]) ** 2) / (2 * 1.5 ** 2))
        frame = ((bg * (1 - blob) + fg * blob) * 255).round().to(torch.uint8)
        self._frozen = frame if self.pixels_mode == "frozen" else None
        return frame

    def _obs(self):
        success = bool((self.pos - self.goal).norm() < 0.05)
        return {"pixels": self._render(), "state": self.pos.clone(), "is_success": torch.tensor([success])}

    def _reset(self, td=None, **kw):
        self.pos = 0.15 + 0.7 * torch.rand(2, generator=self.rng)
        self._frozen = None
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict({**self._obs(), "done": false, "terminated": false.clone(), "truncated": false.clone()}, [])

    def _step(self, td):
        self.pos = (self.pos + 0.08 * td["action"].clamp(-1, 1)).clamp(0.05, 0.95)
        obs = self._obs()
        done = obs["is_success"].clone()
        return TensorDict({**obs, "reward": 1.0 - (self.pos - self.goal).norm().reshape(1), "done": done,
                           "terminated": done.clone(), "truncated": torch.zeros(1, dtype=torch.bool)}, [])


def make_square_env(domain="A", seed=0, history=2, max_steps=40, pixels_mode="normal"):
    """SquareWorld with a frame history (pixels [T_c, 3, H, W], state [T_c, 2]), a step limit and InitTracker."""
    transforms = []
    for key, dim in (("pixels", -4), ("state", -2)):
        transforms += [UnsqueezeTransform(dim, in_keys=[key]), CatFrames(N=history, dim=dim, in_keys=[key])]
    env = TransformedEnv(SquareWorld(domain, pixels_mode), Compose(*transforms, StepCounter(max_steps), InitTracker()))
    env.set_seed(seed)
    return env


class WanderActor(torch.nn.Module):
    """A seeded smooth random walk of velocity actions (the data-collecting policy)."""

    def __init__(self, seed=0):
        super().__init__()
        self.g = torch.Generator().manual_seed(seed)
        self.a = torch.zeros(2)

    def forward(self, td):
        self.a = (0.8 * self.a + 0.6 * torch.randn(2, generator=self.g)).clamp(-1, 1)
        td["action"] = self.a.clone()
        return td


def square_rollout(domain="A", seed=0, steps=40, pixels_mode="normal", max_steps=None):
    """``steps`` steps of the wandering actor; episodes are truncated at ``max_steps`` (default ``steps``)."""
    env = make_square_env(domain, seed=seed, max_steps=max_steps or steps, pixels_mode=pixels_mode)
    return env.rollout(steps, WanderActor(seed), break_when_any_done=False)


def _make_policy(seed=0, **kw):
    torch.manual_seed(seed)
    return AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8), num_steps=2, **kw)


def _square_policy(seed=0):
    """Tiny policy for 16x16 SquareWorld frames, weights perturbed off adaLN-Zero (all gates open)."""
    torch.manual_seed(seed)
    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(4), num_steps=4)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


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


class TestOnlineBuffer:
    def _buffer(self, **kw):
        return OnlineTransitionBuffer(history=2, horizon=8, future_frames=2, frame_stride=4, views=("pixels",),
                                      state_key="state", **kw)

    def test_windows_are_the_executed_transitions(self):
        roll = square_rollout(seed=3, steps=30, max_steps=40)
        assert not roll["next", "done"].any()
        windows = self._buffer(sample_every=5).extend(roll)
        # centres 0, 5, ..., 20 have their 8 following steps (the episode has not ended: 20 + 8 <= 30)
        assert len(windows) == 5
        for w, t in zip(windows, range(0, 30, 5)):
            # the history equals the env's own frame history (CatFrames pads the start by repetition)
            assert torch.equal(w["pixels"][0], roll["pixels"][t]) and torch.equal(w["state"][0], roll["state"][t])
            assert torch.equal(w["action"][0], roll["action"][t:t + 8])
            # o_{t+4}, o_{t+8}: the newest frame of ("next", pixels) at t+3, t+7
            assert torch.equal(w["next", "pixels"][0], roll["next", "pixels"][[t + 3, t + 7], -1])
            assert not w["action_is_pad"].any()

    def test_split_batches_capacity_wrap_and_episode_ends(self):
        rolls = [square_rollout(seed=s, steps=21) for s in (4, 5, 7)]
        whole = torch.cat(rolls)
        assert whole["next", "done"].nonzero()[:, 0].tolist() == [20, 41, 62]  # truncations only
        one = self._buffer(sample_every=4, capacity=512).extend(whole)
        buf = self._buffer(sample_every=4, capacity=32)  # wraps around twice
        split = []
        for i in range(0, 63, 5):
            split += buf.extend(whole[i:i + 5])
        assert buf.dropped == 0 and buf.pending == 0 and len(buf) == 32
        # every episode of 21 steps ends with a truncation: all its points 0, 4, ..., 20 become windows
        assert len(one) == len(split) == 3 * 6
        for a, b in zip(one, split):
            assert (a == b).all()
        last = one[5]  # centre 20 of the first episode: 7 of its 8 actions are padding
        assert last["action_is_pad"][0].tolist() == [False] + [True] * 7
        assert torch.equal(last["action"][0], rolls[0]["action"][[20] * 8])

    def test_sample_points_follow_the_chunk_actor(self):
        policy = _square_policy()
        env = make_square_env(seed=1, max_steps=40)
        roll = env.rollout(20, make_chunk_actor(policy, n_action_steps=6), break_when_any_done=False)
        buf = OnlineTransitionBuffer.for_policy(policy)
        windows = buf.extend(roll)
        # plans at steps 0, 6, 12, 18; windows of 8 steps are complete for 0, 6, 12
        assert len(windows) == 3 and buf.pending == 1
        assert [int(w["episode"]) for w in windows] == [0, 0, 0]
        torch.testing.assert_close(windows[1]["action"][0], roll["action"][6:14], rtol=0, atol=0)

    def test_rejects_batched_input(self):
        # [B, N] (B envs) is taken, env by env (test_batched_envs_are_kept_env_by_env); more dims are not
        with pytest.raises(ValueError, match="batch_size"):
            self._buffer().extend(torch.stack([torch.stack([square_rollout(steps=4)] * 2)] * 2))
        with pytest.raises(ValueError, match="capacity"):
            self._buffer(capacity=8)


def _probe(n=4, seed=50, domain="A"):
    """Windows (history, executed actions, futures) to evaluate a policy on."""
    buf = OnlineTransitionBuffer(history=2, horizon=8, future_frames=2, frame_stride=4, capacity=512, sample_every=8)
    windows = []
    for s in range(seed, seed + n):
        windows += buf.extend(square_rollout(domain, seed=s, steps=24))
    return torch.cat(windows)


def _outputs(policy, td):
    """Velocities of both modes at a fixed flow time: a deterministic function of the weights."""
    p = policy.prepare(td, future=True, action=True)
    t = torch.full((p.batch,), 0.6)
    with torch.no_grad():
        out = {f"act/{k}": v for k, v in policy.velocity(policy.flow(p, "act"), t, p.state, p.text).items()}
        out.update({f"imagine/{k}": v for k, v in policy.velocity(policy.flow(p, "imagine"), t, p.state, p.text).items()})
    return out


def _stream(domain="B", seeds=(200, 201), steps=32, pixels_mode="normal"):
    return [square_rollout(domain, seed=s, steps=steps, pixels_mode=pixels_mode) for s in seeds]


def _hook(policy, **kw):
    kw = {"lr": 1e-3, "lora": {"rank": 4, "layers": 2}, "buffer": {"sample_every": 8}, **kw}
    return AdaOLHook(policy, **kw)


class TestAdaOLHook:
    def test_only_lora_changes_and_reset_restores_exactly(self):
        policy, probe = _square_policy(), _probe(2)
        base_before = {k: v.clone() for k, v in policy.state_dict().items()}
        out_before = _outputs(policy, probe)
        hook = _hook(policy)
        lora_before = [p.detach().clone() for p in lora_parameters(policy)]
        for roll in _stream():
            stats = hook.observe(roll)
        assert stats["updates"] == 2 * stats["samples"] > 0
        # every base weight is bit-identical; the adapters moved
        base_after = policy.state_dict()
        base_keys = [k for k in base_after if ".lora_" not in k]
        assert {k.replace(".base_layer", "") for k in base_keys} == set(base_before)
        assert all(torch.equal(base_after[k], base_before[k.replace(".base_layer", "")]) for k in base_keys)
        assert any(not torch.equal(p, p0) for p, p0 in zip(lora_parameters(policy), lora_before))
        assert not torch.equal(_outputs(policy, probe)["imagine/world_model"], out_before["imagine/world_model"])
        hook.reset()
        assert all(torch.equal(p, p0) for p, p0 in zip(lora_parameters(policy), lora_before))
        after = _outputs(policy, probe)
        assert all(torch.equal(after[k], out_before[k]) for k in out_before)
        assert hook.counters == dict.fromkeys(COUNTERS, 0) and len(hook.buffer) == 0 and not hook.frozen

    def test_freeze_measures_without_updating(self):
        policy = _square_policy()
        hook = _hook(policy)
        hook.freeze()
        lora_before = [p.detach().clone() for p in lora_parameters(policy)]
        stats = hook.observe(_stream(seeds=(7,))[0])
        assert stats["samples"] == 4 and stats["updates"] == 0 and stats["measurements"] == 4
        assert stats["discrepancy"] > 0 and all(r["frozen"] for r in hook.history)
        assert all(torch.equal(p, p0) for p, p0 in zip(lora_parameters(policy), lora_before))
        hook.unfreeze()
        assert hook.observe(_stream(seeds=(8,))[0])["updates"] == 8

    def test_state_dict_round_trip(self):
        policy = _square_policy()
        twin = copy.deepcopy(policy)
        hook = _hook(policy, log_interval=0)
        hook.observe(_stream(seeds=(9,))[0])
        other = _hook(twin, log_interval=0)
        other.load_state_dict(copy.deepcopy(hook.state_dict()))
        assert other.counters == hook.counters
        assert all(torch.equal(a, b) for a, b in zip(lora_parameters(policy), lora_parameters(twin)))
        # optimiser moments, generator and outlier history came along: the next update is identical
        window = _probe(1)[:1]
        hook.update(window)
        other.update(window)
        assert all(torch.equal(a, b) for a, b in zip(lora_parameters(policy), lora_parameters(twin)))

    def test_skips_non_finite_and_outlier_losses(self):
        policy = _square_policy()
        hook = _hook(policy, outlier_warmup=4)
        window = _probe(1)[:1]
        for _ in range(6):
            hook.update(window)
        assert hook.counters["updates"] == 6
        before = [p.detach().clone() for p in lora_parameters(policy)]
        bad = window.clone()
        bad["state"] = torch.full_like(bad["state"], float("nan"))
        hook.update(bad)
        huge = window.clone()
        huge["state"] = huge["state"] * 1e4  # conditioning far off: a loss far above the recent ones
        hook.update(huge)
        assert hook.counters["skipped_nonfinite"] == 1 and hook.counters["skipped_outlier"] == 1
        assert all(torch.equal(p, p0) for p, p0 in zip(lora_parameters(policy), before))

    def test_adapter_norm_bound_and_stochastic_restore(self):
        from awp_rl.modules.lora import ADAPTER_NAME, lora_spec

        policy = _square_policy()
        hook = _hook(policy, lr=0.05, max_relative_norm=0.02, max_grad_norm=None, outlier_k=1e9)
        for roll in _stream():
            hook.observe(roll)
        assert hook.counters["clamped"] > 0
        for name in lora_spec(policy).modules:
            m = policy.get_submodule(name)
            delta = m.scaling[ADAPTER_NAME] * m.lora_B[ADAPTER_NAME].weight @ m.lora_A[ADAPTER_NAME].weight
            assert float(delta.detach().norm()) <= 0.02 * float(m.get_base_layer().weight.norm()) * (1 + 1e-4)
        restoring = _hook(_square_policy(), restore_prob=1.0)
        pretrained = [p.detach().clone() for p in restoring.params]
        stats = restoring.observe(_stream(seeds=(11,))[0])
        assert stats["restores"] == stats["updates"] > 0
        assert all(torch.equal(p, p0) for p, p0 in zip(restoring.params, pretrained))

    def test_rejects_bad_settings(self):
        with pytest.raises(ValueError, match="lr"):
            AdaOLHook(_square_policy(), lr=0.0)
        with pytest.raises(ValueError, match="restore_prob"):
            AdaOLHook(_square_policy(), restore_prob=2.0)


@pytest.fixture(scope="module")
def policy_a():
    """A tiny policy trained briefly on domain A (both modes: 100 steps of batch 8, Adam 3e-3, ~5 s)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    policy = _square_policy()
    buf = OnlineTransitionBuffer(history=2, horizon=8, future_frames=2, frame_stride=4, capacity=2048, sample_every=1)
    data = torch.cat(sum([buf.extend(square_rollout("A", seed=s, steps=40)) for s in range(12)], []))
    loss = AWPLoss(policy, p_action=0.5, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(100):
        losses = loss(data[torch.randint(len(data), (8,), generator=g)])
        opt.zero_grad()
        (losses["loss_action"] + losses["loss_world_model"]).backward()
        opt.step()
    torch.set_num_threads(n)
    return policy


def _mode2_loss(policy, windows, repeats=4):
    """Mode-II loss on ``windows``, averaged over the same ``repeats`` draws of (t, noise) for every model."""
    loss = AWPLoss(policy, p_action=0.0, generator=torch.Generator().manual_seed(123))
    with torch.no_grad():
        return sum(float(loss(windows)["loss_world_model"]) for _ in range(repeats)) / repeats


def _mean_discrepancy(hook, windows):
    hook.generator.manual_seed(7)  # the same imagination noise for every model
    return sum(hook.discrepancy(windows[i:i + 1])["discrepancy"] for i in range(len(windows))) / len(windows)


class TestAdaptation:
    def test_online_adaptation_beats_the_frozen_model_on_the_shifted_domain(self, policy_a):
        """Acceptance 2: a model trained on A, adapted online on a stream of B transitions (4 episodes,
        41 transitions, 2 updates each) has a lower mode-II loss and latent discrepancy on held-out B
        episodes than the frozen model. A tiny model needs lr ~1e-3 (the paper's 5e-7 is for 2B weights)
        and room to move: adapters bounded at 30 % of each weight's norm (the default 10 % gives -6 %)."""
        held_out_b = _probe(4, seed=100, domain="B")
        frozen, adapted = copy.deepcopy(policy_a), copy.deepcopy(policy_a)
        frozen_hook = _hook(frozen, log_interval=0)
        hook = _hook(adapted, lr=3e-3, max_relative_norm=0.3, log_interval=0, buffer={"sample_every": 4})
        for seed in range(200, 204):
            stats = hook.observe(square_rollout("B", seed=seed, steps=40))
        assert stats["samples"] == 41 and stats["updates"] == 82
        loss_frozen, loss_adapted = _mode2_loss(frozen, held_out_b), _mode2_loss(adapted, held_out_b)
        disc_frozen, disc_adapted = _mean_discrepancy(frozen_hook, held_out_b), _mean_discrepancy(hook, held_out_b)
        # measured (adapter-init seeds 0-2): loss -22 %, discrepancy -23 %
        assert loss_adapted < 0.88 * loss_frozen, (loss_adapted, loss_frozen)
        assert disc_adapted < 0.88 * disc_frozen, (disc_adapted, disc_frozen)
        # and domain A is not wrecked (measured +11 %)
        held_out_a = _probe(2, seed=100, domain="A")
        assert _mode2_loss(adapted, held_out_a) < 1.25 * _mode2_loss(frozen, held_out_a)

    def test_bounded_harm_on_garbage_streams(self, policy_a):
        """Acceptance 5: after 34 updates at a 10x stressed lr (1e-2) on each garbage camera stream
        (blank, uniform noise, frozen frames), with the default safety (adapters bounded at 10 % of each
        weight's norm), the mode-I actions stay within 0.3 (max) / 0.08 (mean) of the frozen policy's
        (actions in [-1, 1]; measured over adapter-init seeds 0-2: max 0.07-0.23, mean 0.02-0.06) and
        nothing becomes non-finite. ``reset()`` between streams."""
        policy = copy.deepcopy(policy_a)
        probe = _probe(2, seed=100, domain="A").exclude("action")

        def act():
            return policy.act(probe.clone(), generator=torch.Generator().manual_seed(5))["action"]

        before = act()
        hook = _hook(policy, lr=1e-2, log_interval=0, buffer={"sample_every": 4})
        for garbage in ("blank", "noise", "frozen"):
            hook.reset()
            assert torch.equal(act(), before)
            for seed in (300, 301):
                stats = hook.observe(square_rollout("A", seed=seed, steps=32, pixels_mode=garbage))
            assert stats["updates"] + stats["skipped_outlier"] + stats["skipped_nonfinite"] == 2 * stats["samples"] == 34
            assert stats["clamped"] > 0, garbage  # the bound did engage
            after = act()
            assert torch.isfinite(after).all() and all(torch.isfinite(p).all() for p in policy.parameters())
            deviation = (after - before).abs()
            assert float(deviation.max()) <= 0.3 and float(deviation.mean()) <= 0.08, (garbage, deviation.max())


class _Recorder:
    """A duck-typed torchrl logger: the Trainer only calls ``log_scalar``."""

    def __init__(self):
        self.scalars = []

    def log_scalar(self, name, value, step=None):
        self.scalars.append((name, float(value), step))


def test_hook_in_a_torchrl_trainer_with_a_collector():
    """Acceptance 3: Collector -> Trainer -> AdaOLHook stages, no warnings (pytest: errors), 2 updates per batch."""
    from torchrl.collectors import Collector  # already imported by awp_rl.collectors.adaol (its import-time warning)

    policy = _square_policy()
    hook = _hook(policy, buffer={})  # sample points = the actor's plans
    actor = make_chunk_actor(policy, n_action_steps=8)  # one plan per 8-step batch
    collector = Collector(make_square_env(seed=1, max_steps=100), actor, frames_per_batch=8, total_frames=32,
                          auto_register_policy_transforms=False)
    assert collector.policy is actor  # the collector acts with the adapted weights
    events = []
    for name in ("ingest", "next_sample", "log_batch"):
        method = getattr(hook, name)
        setattr(hook, name, lambda *a, _m=method, _n=name, **k: (events.append(_n), _m(*a, **k))[1])
    step = hook.stepper.step
    hook.stepper.step = lambda trainer, sub: (events.append("step"), step(trainer, sub))[1]
    logger = _Recorder()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trainer = make_adaol_trainer(collector, hook, total_frames=32, logger=logger)
        trainer.train()
    per_batch = ["ingest", "next_sample", "step", "next_sample", "step", "next_sample", "log_batch"]
    assert events == per_batch * 4
    assert trainer._log_dict["adaol/updates"] == [2.0, 4.0, 6.0, 8.0]
    assert hook.counters["samples"] == 4 and hook.counters["measurements"] == 4
    logged = {name for name, _, _ in logger.scalars}
    assert {"adaol/updates", "adaol/discrepancy", "loss_world_model"} <= logged


def test_end_episode_flushes_the_last_transitions():
    """A trial stopped by a step limit (no done): its waiting plans become padded transitions."""
    policy = _square_policy()
    hook = _hook(policy)
    roll = square_rollout(seed=3, steps=12, max_steps=40)  # centres 0, 8; only 0 has its 8 steps
    assert hook.observe(roll)["samples"] == 1
    stats = hook.end_episode()
    assert stats["samples"] == 2 and stats["updates"] == 4 and hook.buffer.pending == 0


class TestBackgroundAdaptation:
    """``background=True``: a shadow learner in a worker thread; the acting policy one chunk behind."""

    def test_learner_matches_the_synchronous_hook_and_the_actor_lags_one_batch(self):
        sync_policy, bg_policy = _square_policy(), _square_policy()
        sync, bg = _hook(sync_policy), _hook(bg_policy, background=True)
        # the shadow shares the frozen base weights (same storage), owns its adapters
        acting = dict(bg_policy.named_parameters())
        learner = dict(bg.learner.named_parameters())
        assert acting.keys() == learner.keys()
        for name, p in acting.items():
            same = p.data_ptr() == learner[name].data_ptr()
            assert same == (".lora_" not in name), name
        pretrained = [p.detach().clone() for p in lora_parameters(bg_policy)]
        rolls = _stream(seeds=(200, 201, 202))
        snapshots = []
        for i, roll in enumerate(rolls):
            sync.observe(roll)
            stats = bg.observe(roll)
            # the acting policy holds what the learner had after the previous batch
            expected = pretrained if i == 0 else snapshots[-1]
            assert all(torch.equal(p, q) for p, q in zip(lora_parameters(bg_policy), expected))
            bg.wait()
            snapshots.append([p.detach().clone() for p in bg.params])
            assert stats["samples"] == (4 * i)
        bg.end_episode(), sync.end_episode()
        # the learner did exactly what the synchronous hook did (same transitions, same order)
        assert all(torch.equal(p, q) for p, q in zip(bg.params, lora_parameters(sync_policy)))
        assert all(torch.equal(p, q) for p, q in zip(lora_parameters(bg_policy), bg.params))
        assert bg.counters == sync.counters and bg.counters["updates"] > 0
        assert [r.get("discrepancy") for r in bg.history] == [r.get("discrepancy") for r in sync.history]
        # base weights untouched, reset restores the acting policy exactly
        bg.reset()
        assert all(torch.equal(p, q) for p, q in zip(lora_parameters(bg_policy), pretrained))
        bg.close()

    def test_protocol_runs_in_background_and_records_every_transition(self):
        from awp_rl.collectors.protocol import run_adaol_protocol

        policy = _square_policy()
        result = run_adaol_protocol(policy, lambda s: make_square_env("B", seed=s, max_steps=24), trials=2, adapt_trials=1,
                                    n_action_steps=8, max_steps=24, seeds=[3, 4],
                                    hook_kwargs={"lr": 1e-3, "lora": {"rank": 4, "layers": 2}, "background": True})
        adapt, frozen = result.trials
        assert adapt.transitions == 3 and adapt.updates == 6 and frozen.updates == 0 and frozen.transitions == 3
        assert adapt.discrepancy is not None and frozen.discrepancy is not None


def test_add_init_tracker_on_an_env_with_a_single_transform():
    env = TransformedEnv(SquareWorld("A"), InitTracker())  # .transform is the InitTracker itself, not a Compose
    assert add_init_tracker(env) is env and isinstance(env.transform, InitTracker)
    other = add_init_tracker(TransformedEnv(SquareWorld("A"), StepCounter(5)))
    assert "is_init" in other.reset().keys()


@pytest.mark.parametrize("bad", [{"buffer": {"capacity": 8}}, {"loss_kwargs": {"time_sampling": "bogus"}},
                                 {"optimizer_kwargs": {"bogus": 1.0}}])
def test_bad_hook_arguments_leave_the_policy_unchanged(bad):
    """A hook that fails to build removes the adapters it added (state dict, flags), and a retry works."""
    from awp_rl.modules.lora import has_lora

    policy = _square_policy()
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    flags = {n: p.requires_grad for n, p in policy.named_parameters()}
    with pytest.raises((ValueError, TypeError)):
        _hook(policy, **bad)
    assert not has_lora(policy) and {n: p.requires_grad for n, p in policy.named_parameters()} == flags
    now = policy.state_dict()
    assert now.keys() == state.keys() and all(torch.equal(now[k], state[k]) for k in now)
    assert _hook(policy).counters["samples"] == 0


def test_resume_continues_record_numbers_and_measurement_cadence():
    """After load_state_dict the records, logger steps and every-2nd measurements go on where they were."""
    policy = _square_policy()
    twin = copy.deepcopy(policy)
    logs = _Recorder(), _Recorder()
    hook = _hook(policy, log_interval=2, logger=logs[0])
    hook.observe(_stream(seeds=(9,))[0])
    resumed = _hook(twin, log_interval=2, logger=logs[1])
    resumed.load_state_dict(copy.deepcopy(hook.state_dict()))
    done = len(hook.history)
    roll = _stream(seeds=(10,))[0]
    hook.observe(roll), resumed.observe(roll)
    assert [r["sample"] for r in resumed.history] == [r["sample"] for r in hook.history[done:]]
    assert [r.get("discrepancy") for r in resumed.history] == [r.get("discrepancy") for r in hook.history[done:]]
    assert [s for _, _, s in logs[1].scalars] == [s for _, _, s in logs[0].scalars if s > done]
    assert resumed.counters == hook.counters and resumed.records == hook.records == done + len(resumed.history)


def test_background_end_episode_adapts_in_the_policys_mode():
    """An episode cut by end_episode() only: the shadow learner runs in eval mode like the synchronous hook."""
    adapters = []
    for background in (False, True):
        policy = _square_policy()
        hook = _hook(policy, lr=1e-2, lora={"rank": 4, "layers": 2, "dropout": 0.5}, background=background)
        policy.eval()  # dropout off: as run_adaol_protocol acts
        torch.manual_seed(1)  # LoRA dropout draws from the global RNG (if it is on)
        hook.observe(square_rollout(seed=3, steps=6, max_steps=40))  # shorter than T_a: nothing queued yet
        assert hook.end_episode()["updates"] == 2
        assert not hook.learner.training
        adapters.append([p.detach().clone() for p in lora_parameters(policy)])
        hook.close()
    assert all(torch.equal(a, b) for a, b in zip(*adapters))


@pytest.mark.parametrize("key", ["latents", "force"])
def test_discrepancy_rejects_imagined_and_real_of_different_shapes(monkeypatch, key):
    """An imagined tensor that would broadcast against the real one is an error naming both shapes."""
    torch.manual_seed(0)
    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(4), num_steps=2, with_force=True)
    hook = _hook(policy, lora={"rank": 4, "layers": 1})
    g = torch.Generator().manual_seed(1)
    window = TensorDict({
        "pixels": torch.randint(0, 256, (1, 2, 3, SIZE, SIZE), dtype=torch.uint8, generator=g),
        ("next", "pixels"): torch.randint(0, 256, (1, 2, 3, SIZE, SIZE), dtype=torch.uint8, generator=g),
        "state": torch.randn(1, 2, 2, generator=g), "force": torch.randn(1, 2, 6, generator=g),
        ("next", "force"): torch.randn(1, 8, 6, generator=g), "action": torch.randn(1, 8, 2, generator=g),
    }, batch_size=[1])
    assert set(hook.discrepancy(window)) == {"discrepancy", "force_discrepancy"}
    imagine, out_key = policy.imagine, getattr(policy.keys, f"imagined_{key}")

    def truncated(td, **kw):  # [1, V, T_f, C, h, w] -> T_f = 1, or [1, T_a, 6] -> T_a = 1: broadcastable
        td = imagine(td, **kw)
        value = td.get(out_key)
        td.set(out_key, value[:, :, :1] if key == "latents" else value[:, :1])
        return td

    monkeypatch.setattr(policy, "imagine", truncated)
    shapes = {"latents": r"\(1, 1, 1, 48, 4, 4\).*\(1, 1, 2, 48, 4, 4\)", "force": r"\(1, 1, 6\).*\(1, 8, 6\)"}
    with pytest.raises(ValueError, match=shapes[key]):
        hook.discrepancy(window)


def test_a_refused_batch_leaves_the_online_buffer_as_it_was():
    """A batch the storage refuses (another action width) changes nothing: the next valid batch gives
    each window once, at its own steps (the refused batch's sample points used to take the next
    batch's positions: windows came twice, or a shorter batch raised IndexError)."""

    def batch(first, n, adim=2, init=False):
        steps = torch.arange(first, first + n, dtype=torch.float32)
        is_init = torch.zeros(n, 1, dtype=torch.bool)
        is_init[0] = init
        return TensorDict({"state": steps[:, None].repeat(1, 2), "action": steps[:, None].repeat(1, adim),
                           "is_init": is_init, ("next", "done"): torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n])

    buf = OnlineTransitionBuffer(history=2, horizon=4, views=(), state_key="state", capacity=64, sample_every=4)
    assert len(buf.extend(batch(0, 8, init=True))) == 2  # centred on steps 0 and 4
    before = (buf.steps, buf.episode, buf.pending)
    with pytest.raises(RuntimeError):
        buf.extend(batch(8, 8, adim=3))
    assert (buf.steps, buf.episode, buf.pending) == before
    windows = buf.extend(batch(8, 2)) + buf.extend(batch(10, 10))
    assert [int(w["state"][0, -1, 0]) for w in windows] == [8, 12, 16]
    # the history reaches back over the refused batch into the steps before it (the refused batch
    # used to leave uninitialised rows in the storage, which cut the episode there)
    assert [w["state"][0, :, 0].tolist() for w in windows] == [[7.0, 8.0], [11.0, 12.0], [15.0, 16.0]]
    assert len(buf.buffer) == 20


def test_add_init_tracker_adds_a_tracker_for_another_init_key():
    """An InitTracker writing "is_init" does not serve an actor reading another init key: a second
    tracker is appended (the env used to be returned unchanged, and the actor found no init key)."""
    env = make_square_env("A", max_steps=10)  # its own InitTracker writes "is_init"
    assert add_init_tracker(env) is env
    trackers = lambda: [t for t in env.transform if isinstance(t, InitTracker)]  # noqa: E731
    assert len(trackers()) == 1
    assert add_init_tracker(env, init_key="episode_start") is env
    assert [t.init_key for t in trackers()] == ["is_init", "episode_start"]
    assert add_init_tracker(env, init_key="episode_start") is env and len(trackers()) == 2  # once per key
    td = env.rollout(3, make_chunk_actor(_square_policy(), 2, init_key="episode_start"))
    assert td["episode_start"][:, 0].tolist() == [True, False, False]
    assert td["counter"][:, 0].tolist() == [1, 2, 1]


def test_chunk_actor_runs_a_multi_dim_batch_flattened():
    """A [B1, B2] batch (a SerialEnv of SerialEnvs) is planned as [B1·B2] and written back in its shape
    (torchrl's wrapper failed on it: a [6, T_a, A] chunk set into a [2, 3] tensordict)."""
    policy = _make_policy()
    g = torch.Generator().manual_seed(3)
    td = TensorDict({"pixels": torch.randint(0, 256, (2, 3, 2, 3, 32, 32), dtype=torch.uint8, generator=g),
                     "state": torch.randn(2, 3, 2, 2, generator=g), "is_init": torch.ones(2, 3, 1, dtype=torch.bool)},
                    batch_size=[2, 3])
    actor = make_chunk_actor(policy, 2, generator=torch.Generator().manual_seed(0))
    flat_actor = make_chunk_actor(policy, 2, generator=torch.Generator().manual_seed(0))
    out, ref = actor(td.clone()), flat_actor(td.reshape(-1).clone())
    assert out.batch_size == (2, 3)
    assert out["action"].shape == (2, 3, 2) and out["action_chunk"].shape == (2, 3, 8, 2)
    assert out["counter"].shape == (2, 3, 1)
    for key in ("action", "action_chunk", "counter"):
        assert torch.equal(out[key].reshape(ref[key].shape), ref[key])
    # next step: one env resets and replans alone, the others execute their cached chunk's second action
    out["is_init"].zero_()
    out["is_init"][0, 1] = True
    ref["is_init"].zero_()
    ref["is_init"][1] = True
    out, ref = actor(out), flat_actor(ref)
    assert out["counter"][..., 0].tolist() == [[2, 1, 2], [2, 2, 2]]
    for key in ("action", "action_chunk", "counter"):
        assert torch.equal(out[key].reshape(ref[key].shape), ref[key])
    assert actor.actor.calls == flat_actor.actor.calls == 2  # one batched plan per step


@pytest.mark.parametrize("background", [False, True])
def test_observe_inside_no_grad_adapts_like_outside_and_inference_mode_is_refused(background):
    """An env loop under torch.no_grad(): observe() crashed in loss.backward() after having taken part of
    the transition's update budget. It now adapts exactly as outside no_grad; inference_mode raises first."""
    roll = square_rollout("B", seed=200, steps=24)
    runs = []
    for ctx in (torch.enable_grad, torch.no_grad):
        hook = _hook(_square_policy(), background=background)
        with ctx():
            hook.observe(roll)
            stats = hook.end_episode()
        hook.close()
        runs.append((stats, [p.detach().clone() for p in hook.params]))
    (ref, ref_params), (got, got_params) = runs
    assert got["updates"] == ref["updates"] == 2 * ref["samples"] > 0
    assert got == ref and all(torch.equal(a, b) for a, b in zip(ref_params, got_params))
    hook = _hook(_square_policy(), background=background)
    before = [p.detach().clone() for p in hook.params]
    with torch.inference_mode():
        with pytest.raises(RuntimeError, match="inference_mode"):
            hook.observe(roll)
        with pytest.raises(RuntimeError, match="inference_mode"):
            hook.end_episode()
    assert len(hook.buffer) == 0 and hook.counters == {name: 0 for name in COUNTERS} and not hook.history
    assert all(torch.equal(a, b) for a, b in zip(before, hook.params))
    stats = hook.end_episode()  # nothing was stored: nothing to adapt on
    assert stats["samples"] == 0
    hook.observe(roll)
    assert hook.end_episode() == ref  # the refusals left no trace
    hook.close()


def test_batched_envs_are_kept_env_by_env():
    """A collector over SerialEnv(2) gives [2, T] batches, from the second on mid-episode. The buffer
    refused them and advised to flatten or split them per env into it, which spliced env 1's steps onto
    env 0's episode; now each env keeps its own steps and episodes: the windows are those of one buffer
    per env, and none mixes the envs."""
    from functools import partial

    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    from awp_rl.evaluation import RandomActor

    env = SerialEnv(2, [partial(make_square_env, "A", seed=s, max_steps=10) for s in (0, 1)])
    collector = Collector(env, RandomActor(env.action_spec[0], seed=0), frames_per_batch=12, total_frames=36,
                          auto_register_policy_transforms=False)
    kw = dict(history=2, horizon=4, views=("pixels",), state_key="state", sample_every=2)
    buf, per_env = OnlineTransitionBuffer(**kw), [OnlineTransitionBuffer(**kw) for _ in range(2)]
    windows, expected, executed = [], [], [[], []]
    for batch in collector:
        assert batch.batch_size == (2, 6)
        windows += buf.extend(batch)
        for i in range(2):
            executed[i].append(batch[i]["action"])
            expected += per_env[i].extend(batch[i])
    collector.shutdown()
    windows += buf.end_episode()  # each env's second episode (8 of its 18 steps) is still open
    expected += per_env[0].end_episode() + per_env[1].end_episode()
    assert len(windows) == len(expected) == 2 * (5 + 4)  # per env: centres 0, 2, .., 8 of each episode
    assert all((a == b).all() for a, b in zip(windows, expected))
    executed = [torch.cat(a) for a in executed]
    for w in windows:
        owners = {i for a in w["action"][0] for i in range(2) if (executed[i] == a).all(-1).any()}
        assert len(owners) == 1, owners
    assert (buf.steps, len(buf), buf.pending, buf.dropped, len(buf.envs)) == (36, 36, 0, 0, 2)
    assert [e.episode for e in buf.envs] == [1, 1]
    with pytest.raises(ValueError, match="one buffer per env"):  # a [T] batch says not whose steps they are
        buf.extend(batch[0])
    with pytest.raises(ValueError, match="its own buffer"):  # nor does a one-env buffer take B envs
        per_env[0].extend(batch)
    with pytest.raises(ValueError, match="time-major"):  # [T, B] (named by the collector) is not [B, T]
        OnlineTransitionBuffer(**kw).extend(batch.transpose(0, 1))
    buf.clear()
    assert buf.envs is None and len(buf) == 0 and buf.steps == 0


def test_hook_observes_a_batch_of_envs_like_each_env_in_turn():
    """hook.observe([B, T] chunk): the envs' transitions are measured and adapted on env by env, exactly
    as observing each env's steps in turn."""
    rolls = [square_rollout("B", seed=s, steps=24) for s in (200, 201)]
    batched, in_turn = _hook(_square_policy()), _hook(_square_policy())
    stats = batched.observe(torch.stack(rolls))
    for roll in rolls:
        ref = in_turn.observe(roll)
    assert stats["samples"] == ref["samples"] == 6 and stats["updates"] == ref["updates"] == 12
    assert {k: stats[k] for k in COUNTERS} == {k: ref[k] for k in COUNTERS}
    assert batched.history == in_turn.history
    assert all(torch.equal(a, b) for a, b in zip(batched.params, in_turn.params))


def test_background_observe_stores_the_batch_when_the_previous_work_failed():
    """A failed update: the synchronous observe(k) stores batch k, then raises; the background hook
    raises at observe(k + 1) (where it waits for batch k's work) and stores batch k + 1 all the
    same, once the worker is done: both modes keep every chunk."""
    roll = _stream(seeds=(200,), steps=48)[0]
    chunks = [roll[i:i + 8] for i in range(0, 48, 8)]
    adapters = []
    for background in (False, True):
        hook = _hook(_square_policy(), background=background)
        calls, update = [0], hook._update

        def flaky(window, calls=calls, update=update):
            calls[0] += 1
            if calls[0] == 3:
                raise RuntimeError("boom")
            return update(window)

        hook._update = flaky
        steps, raised = [], 0
        for chunk in chunks:  # a control loop that logs the error and keeps the robot going
            try:
                hook.observe(chunk)
            except RuntimeError:
                raised += 1
            steps.append(hook.buffer.steps)
        hook.close()
        assert raised == 1 and steps == [8, 16, 24, 32, 40, 48], (background, steps)
        adapters.append([p.detach().clone() for p in lora_parameters(hook.policy)])
    assert all(torch.equal(a, b) for a, b in zip(*adapters))  # the same updates, the same adapters


def test_background_close_stops_the_worker_when_its_last_work_failed():
    """close() re-raised the worker's error before shutting the executor down: the thread stayed up
    until a second close()."""
    import threading

    roll = _stream(seeds=(200,), steps=16)[0]
    hook = _hook(_square_policy(), background=True)

    def boom(window):
        raise RuntimeError("boom")

    hook._update = boom
    hook.observe(roll[:8])  # its work starts in the worker and fails there
    with pytest.raises(RuntimeError, match="boom"):
        hook.close()
    assert hook._executor is None
    deadline = time.monotonic() + 10
    while any(t.name.startswith("adaol") for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not any(t.name.startswith("adaol") for t in threading.enumerate())
    hook.close()  # nothing left to finish


def test_background_refuses_active_dropout_in_train_mode():
    """LoRA dropout in train mode draws the process-global RNG from the worker thread (the adapters
    would depend on the timing): a background observe refuses it before storing anything; in eval
    mode (as run_adaol_protocol acts) it runs."""
    policy = _square_policy()
    hook = _hook(policy, lora={"rank": 4, "layers": 2, "dropout": 0.3}, background=True)
    policy.train()
    roll = _stream(seeds=(200,))[0]
    with pytest.raises(ValueError, match="dropout"):
        hook.observe(roll)
    assert hook.buffer.steps == 0 and hook.counters["samples"] == 0
    policy.eval()
    hook.observe(roll)
    hook.close()
    assert hook.counters["updates"] > 0


def test_stochastic_restore_comes_before_the_norm_bound():
    """After an update every adapter is within its bound, also when a stochastic restore moved it."""
    torch.manual_seed(0)
    policy = _square_policy()
    hook = _hook(policy, max_relative_norm=0.02, outlier_k=1e9, restore_prob=0.5)
    with torch.no_grad():  # reachable by adaptation: A drifted far from its init, B at the bound
        for a, b, _, _ in hook._bounds:
            a.mul_(-0.05)
            b.copy_(torch.randn_like(b))
    hook._bound()
    hook.update(_probe(1)[:1])
    assert hook.counters["restores"] == 1 and hook.counters["updates"] == 1
    ratios = [s * float((b @ a).detach().norm()) / bound for a, b, s, bound in hook._bounds]
    assert max(ratios) <= 1 + 1e-5, max(ratios)


@pytest.mark.parametrize("bad", [{"outlier_window": 3, "outlier_warmup": 4}, {"discrepancy_steps": 0},
                                 {"discrepancy_steps": -1}, {"discrepancy_steps": 2.5}])
def test_hook_refuses_an_off_outlier_rule_and_bad_discrepancy_steps(bad):
    """outlier_warmup > outlier_window would switch the outlier rule off silently; discrepancy_steps
    is None or an int >= 1; both refused at construction, the policy left without adapters."""
    from awp_rl.modules.lora import has_lora

    policy = _square_policy()
    with pytest.raises(ValueError, match="outlier_warmup|discrepancy_steps"):
        _hook(policy, **bad)
    assert not has_lora(policy)
    assert _hook(policy, discrepancy_steps=1, outlier_window=4, outlier_warmup=4).discrepancy_steps == 1


def test_load_state_dict_keeps_the_hooks_lr():
    """The saved optimiser's moments come back, its lr does not: the hook's lr wins (also after reset)."""
    policy = _square_policy()
    hook = _hook(policy, lr=1e-3)
    hook.observe(_stream(seeds=(9,))[0])
    state = copy.deepcopy(hook.state_dict())
    other = _hook(_square_policy(), lr=1e-5)
    other.load_state_dict(copy.deepcopy(state))
    assert [g["lr"] for g in other.optimizer.param_groups] == [1e-5]
    assert other.optimizer.state_dict()["state"][0]["step"] == hook.optimizer.state_dict()["state"][0]["step"]
    other.reset()
    assert [g["lr"] for g in other.optimizer.param_groups] == [1e-5]
    assert state["optimizer_name"] == "adam"


def test_load_state_dict_checks_everything_before_setting_anything():
    """Another optimiser kind, pre-trained adapters of another count or shape: refused, the hook unchanged."""
    policy = _square_policy()
    hook = _hook(policy, lr=1e-3)
    hook.observe(_stream(seeds=(9,))[0])
    state = copy.deepcopy(hook.state_dict())
    old = dict(state)
    old.pop("optimizer_name", None)  # a state saved before the name was: told apart by its groups
    bad_shape = dict(state, pretrained=[t[:1] for t in state["pretrained"]])
    bad_count = dict(state, pretrained=state["pretrained"][:3])
    cases = [("sgd", state, "optimiser"), ("sgd", old, "optimiser"), ("adam", bad_shape, "pretrained"),
             ("adam", bad_count, "pretrained")]
    for optimizer, bad, match in cases:
        kwargs = {"momentum": 0.9} if optimizer == "sgd" else None
        target = _hook(_square_policy(), optimizer=optimizer, optimizer_kwargs=kwargs)
        before = ([p.detach().clone() for p in target.params], [p.clone() for p in target._pretrained],
                  copy.deepcopy(target.optimizer.state_dict()), dict(target.counters))
        with pytest.raises(ValueError, match=match):
            target.load_state_dict(copy.deepcopy(bad))
        assert all(torch.equal(a, b) for a, b in zip(before[0], target.params))
        assert all(torch.equal(a, b) for a, b in zip(before[1], target._pretrained))
        assert target.optimizer.state_dict() == before[2] and target.counters == before[3]
        assert type(target.optimizer).__name__.lower() == optimizer


def test_register_refuses_a_trainer_with_optim_steps_per_batch():
    """The hook decides how many updates a batch gets: a Trainer with optim_steps_per_batch is refused."""
    from torchrl.collectors import Collector
    from torchrl.trainers import Trainer

    policy = _square_policy()
    hook = _hook(policy, buffer={})
    collector = Collector(make_square_env(seed=1, max_steps=100), make_chunk_actor(policy, n_action_steps=8),
                          frames_per_batch=8, total_frames=32, auto_register_policy_transforms=False)
    trainer = Trainer(collector=collector, total_frames=32, frame_skip=1, optim_steps_per_batch=1,
                      loss_module=hook.loss, optimization_stepper=hook.stepper, progress_bar=False)
    with pytest.raises(ValueError, match="optim_steps_per_batch=None"):
        hook.register(trainer)
    collector.shutdown()


def test_update_on_a_frozen_hook_takes_no_step():
    """A direct update() (a custom stepper's) on a frozen hook returns the loss, changes nothing."""
    policy = _square_policy()
    hook = _hook(policy)
    window = _probe(1)[:1]
    hook.update(window)
    hook.freeze()
    before = [p.detach().clone() for p in hook.params]
    counters, losses = dict(hook.counters), list(hook._losses)
    out = hook.update(window)
    assert float(out["updated"]) == 0.0 and torch.isfinite(out["loss_world_model"])
    assert all(torch.equal(a, b) for a, b in zip(before, hook.params))
    assert hook.counters == counters and list(hook._losses) == losses
    hook.unfreeze()
    assert float(hook.update(window)["updated"]) == 1.0


def test_a_state_dict_is_a_snapshot_and_a_load_keeps_the_hooks_own_settings():
    """state_dict() handed out the live optimiser's moments and steps (a saved state drifted as the hook
    adapted on), load_state_dict() kept the given tensors (two hooks loaded from one state shared them)
    and took the saved optimiser settings over the hook's own (until the next reset())."""
    import copy

    r1, r2 = _stream(seeds=(200, 201))
    hook = _hook(_square_policy(), log_interval=0)
    hook.observe(r1)
    snap = hook.state_dict()
    pristine = copy.deepcopy(snap)
    hook.observe(r2)  # keep adapting
    assert all(torch.equal(a, b) for a, b in zip(snap["optimizer"]["state"][0].values(),
                                                 pristine["optimizer"]["state"][0].values()))
    a, b = _hook(_square_policy(), log_interval=0), _hook(_square_policy(), log_interval=0)
    a.load_state_dict(snap)
    b.load_state_dict(snap)
    a.update(_probe(1)[:1])
    assert torch.equal(b.optimizer.state_dict()["state"][0]["step"], pristine["optimizer"]["state"][0]["step"])
    sgd = _hook(_square_policy(), optimizer="sgd")
    sgd.update(_probe(1)[:1])
    mine = _hook(_square_policy(), optimizer="sgd", optimizer_kwargs={"momentum": 0.9, "weight_decay": 0.01})
    mine.load_state_dict(sgd.state_dict())
    group = mine.optimizer.param_groups[0]
    assert (group["momentum"], group["weight_decay"]) == (0.9, 0.01)


def test_background_and_synchronous_hooks_agree_under_the_callers_autocast():
    """Autocast is per thread: the background worker adapted in fp32 where the synchronous hook, under
    the caller's bf16 autocast, did not. And inside one long autocast region the synchronous hook
    measured and updated with autocast's cached casts of the adapters made before its updates (stale):
    it now matches a run that enters autocast afresh for every batch."""
    rolls = _stream(seeds=(200, 201))
    adapters = {}
    for mode in ("sync", "background", "fresh_regions"):
        hook = _hook(_square_policy(), background=mode == "background")
        if mode == "fresh_regions":
            for r in rolls:
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    hook.observe(r)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                hook.end_episode()
        else:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                for r in rolls:
                    hook.observe(r)
                hook.end_episode()
        hook.close()
        adapters[mode] = [p.detach().clone() for p in hook.params]
        assert hook.counters["updates"] > 0
    for mode in ("background", "fresh_regions"):
        assert all(torch.equal(a, b) for a, b in zip(adapters["sync"], adapters[mode])), mode


def test_a_trainer_driven_hook_updates_with_fresh_casts_under_one_autocast_region():
    """The Trainer's stages (ingest, next_sample, the stepper) under one caller autocast region used
    the adapters as cast before the first update; they now match fresh regions per step, and observe()."""
    rolls = _stream(seeds=(200, 201))

    def run(hook, fresh):
        def stages(r):
            hook.ingest(r)
            while (sample := hook.next_sample()) is not None:
                if fresh:
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        hook.stepper.step(None, sample)
                else:
                    hook.stepper.step(None, sample)
        if fresh:
            for r in rolls:
                stages(r)
        else:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                for r in rolls:
                    stages(r)
        return [p.detach().clone() for p in hook.params]

    one = run(_hook(_square_policy(), log_interval=0), fresh=False)
    fresh = run(_hook(_square_policy(), log_interval=0), fresh=True)
    assert all(torch.equal(a, b) for a, b in zip(one, fresh))


def test_loading_a_state_of_another_amsgrad_setting_is_refused():
    """amsgrad keeps another moment (max_exp_avg_sq): a state saved without it loaded, then the first
    update raised KeyError. Refused by name, before anything is set."""
    saved = _hook(_square_policy())
    saved.update(_probe(1)[:1])
    other = _hook(_square_policy(), optimizer_kwargs={"amsgrad": True})
    before = [p.detach().clone() for p in other.params]
    with pytest.raises(ValueError, match=r"saved with amsgrad=False, this optimiser has amsgrad=True"):
        other.load_state_dict(saved.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(before, other.params))
