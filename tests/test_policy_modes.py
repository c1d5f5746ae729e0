"""AdaWorldPolicy: shapes and keys of every stream subset, single- and multi-view, in both modes
and every fusion; masking (what each mode reads and generates); the sampler keeps known tokens;
fusion carries information between streams."""
import itertools

import pytest
import torch
from tensordict import TensorDict

from awp_rl.modules import (ActionExpert, AdaWorldPolicy, AWPKeys, ForcePredictor, PixelPatchTokenizer, WorldModel,
                            euler_sample, preset)

FUSIONS = ["mmsa", "cross_attention", "concat"]
SUBSETS = [s for s in itertools.product([False, True], repeat=3) if any(s)]  # (world model, action, force)
MULTI_VIEW = ("pixels", "pixels_wrist")
B = 2


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is faster, and the machine's cores are shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _subset_id(s) -> str:
    return "+".join(n for n, on in zip(("wm", "act", "force"), s) if on)


def _make_policy(wm=True, act=True, force=True, fusion="mmsa", views=("pixels",), randomise=True,
                 num_steps=3) -> AdaWorldPolicy:
    torch.manual_seed(0)
    sizes = preset("tiny", latent_channels=192)
    policy = AdaWorldPolicy(WorldModel(sizes.world_model) if wm else None,
                            ActionExpert(sizes.action_expert) if act else None,
                            ForcePredictor(sizes.force_predictor) if force else None,
                            tokenizer=PixelPatchTokenizer(8) if wm else None, horizons=sizes.horizons,
                            fusion=fusion, keys=AWPKeys(views=views), num_steps=num_steps)
    if randomise:  # adaLN-Zero gives zero velocities at init, which would hide every dependence
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for p in policy.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return policy


def _make_td(views=("pixels",), b=B, seed=2) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    data = {"state": torch.randn(b, 2, 2, generator=g), "force": torch.randn(b, 2, 6, generator=g),
            ("next", "force"): torch.randn(b, 8, 6, generator=g), "action": torch.randn(b, 8, 2, generator=g)}
    for view in views:
        data[view] = torch.randint(0, 256, (b, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
        data[("next", view)] = torch.randint(0, 256, (b, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    return TensorDict(data, batch_size=[b])


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _differs(a, b, tol=1e-4) -> bool:
    return bool((a - b).abs().max() > tol)


# -- shapes and keys ----------------------------------------------------------------------------
@pytest.mark.parametrize("views", [("pixels",), MULTI_VIEW], ids=["1view", "2views"])
@pytest.mark.parametrize("subset", SUBSETS, ids=_subset_id)
@pytest.mark.parametrize("fusion", FUSIONS)
def test_shapes_and_keys(fusion, subset, views):
    wm, act, force = subset
    policy = _make_policy(wm, act, force, fusion, views, randomise=False, num_steps=2)
    td = _make_td(views)
    expected_in = (list(views) if wm else []) + ["state"] + (["force"] if force else [])
    assert policy.in_keys == expected_in
    if act:
        out = policy.act(td.exclude("action"))
        assert out["action"].shape == (B, 8, 2) and out["action"].dtype == torch.float32
        assert ("next", "latents_imagined") not in out.keys(True) and ("next", "force_imagined") not in out.keys(True)
    else:
        with pytest.raises(ValueError, match="needs an action expert"):
            policy.act(td.clone())
    if wm or force:
        out = policy.imagine(td.clone())
        keys = set(out.keys(True))
        assert (("next", "latents_imagined") in keys) == wm
        assert (("next", "force_imagined") in keys) == force
        if wm:  # [B, V, T_f, C, h, w]: 32x32 pixels / patch 8 -> 4x4 latents of 3*8*8 channels
            assert out["next", "latents_imagined"].shape == (B, len(views), 2, 192, 4, 4)
        if force:
            assert out["next", "force_imagined"].shape == (B, 8, 6)
        torch.testing.assert_close(out["action"], td["action"])  # the given action is not overwritten
    else:
        with pytest.raises(ValueError, match="needs a world model or a force predictor"):
            policy.imagine(td.clone())


@pytest.mark.parametrize("fusion", FUSIONS)
def test_in_keys_are_exactly_what_act_reads(fusion):
    policy = _make_policy(fusion=fusion, views=MULTI_VIEW, randomise=False, num_steps=2)
    td = _make_td(MULTI_VIEW).select(*policy.in_keys)
    assert policy(td)["action"].shape == (B, 8, 2)  # forward = act, on the in_keys alone
    for key in policy.in_keys:
        with pytest.raises(KeyError, match=repr(key)):
            policy.act(td.exclude(key))


@pytest.mark.parametrize("subset", SUBSETS, ids=_subset_id)
def test_forward_writes_the_out_keys(subset):
    policy = _make_policy(*subset, randomise=False, num_steps=2)
    out = policy(_make_td().exclude("action") if subset[1] else _make_td())
    written = set(out.keys(True))
    assert set(policy.out_keys) <= written, (policy.out_keys, written)


def test_unbatched_tensordict():
    policy = _make_policy(randomise=False, num_steps=2)
    td = _make_td(b=1)[0]
    assert td.batch_size == torch.Size([])
    assert policy.act(td.clone())["action"].shape == (8, 2)
    out = policy.imagine(td.clone())
    assert out["next", "latents_imagined"].shape == (1, 2, 192, 4, 4)
    assert out["next", "force_imagined"].shape == (8, 6)


@pytest.mark.parametrize("num_steps", [2, 5, 10, 20])
def test_sampling_steps(num_steps):
    policy = _make_policy(force=False)
    td = _make_td()
    a = policy.act(td.clone(), num_steps=num_steps, generator=_gen())["action"]
    assert a.shape == (B, 8, 2) and torch.isfinite(a).all()
    other = policy.act(td.clone(), num_steps=1 if num_steps != 1 else 3, generator=_gen())["action"]
    assert _differs(a, other)  # the step count is used


def test_same_generator_same_sample():
    policy = _make_policy()
    td = _make_td()
    a1 = policy.act(td.clone(), generator=_gen(5))["action"]
    a2 = policy.act(td.clone(), generator=_gen(5))["action"]
    a3 = policy.act(td.clone(), generator=_gen(6))["action"]
    assert torch.equal(a1, a2) and _differs(a1, a3)


# -- masking --------------------------------------------------------------------------------------
@pytest.mark.parametrize("fusion", FUSIONS)
def test_mode_one_ignores_the_future(fusion):
    """In mode I future observations take no part: replacing ("next", ...) changes nothing."""
    policy = _make_policy(fusion=fusion, views=MULTI_VIEW)
    td = _make_td(MULTI_VIEW)
    other = td.clone()
    for key in [("next", v) for v in MULTI_VIEW]:
        other[key] = 255 - other[key]
    other["next", "force"] = other["next", "force"] * 10 + 3
    a = policy.act(td.exclude("action"), generator=_gen())["action"]
    assert torch.equal(a, policy.act(other.exclude("action"), generator=_gen())["action"])
    assert torch.equal(a, policy.act(td.exclude("action", "next"), generator=_gen())["action"])
    # ... while the history is read: other history pixels give another action
    hist = td.clone()
    hist["pixels"] = 255 - hist["pixels"]
    assert _differs(a, policy.act(hist.exclude("action"), generator=_gen())["action"])


@pytest.mark.parametrize("fusion", ["mmsa", "concat", "cross_attention"])
def test_mode_two_reads_the_given_action(fusion):
    """In mode II the action chunk is an input: another action gives another imagined future."""
    policy = _make_policy(fusion=fusion)
    td = _make_td()
    out = policy.imagine(td.clone(), generator=_gen())
    other = td.clone()
    other["action"] = other["action"] + 1.0
    out2 = policy.imagine(other, generator=_gen())
    assert _differs(out["next", "latents_imagined"], out2["next", "latents_imagined"])
    assert _differs(out["next", "force_imagined"], out2["next", "force_imagined"])
    # the recorded future is a target, never an input
    fut = td.clone()
    fut["next", "pixels"] = 255 - fut["next", "pixels"]
    fut["next", "force"] = fut["next", "force"] + 5
    out3 = policy.imagine(fut, generator=_gen())
    assert torch.equal(out["next", "latents_imagined"], out3["next", "latents_imagined"])
    assert torch.equal(out["next", "force_imagined"], out3["next", "force_imagined"])


def test_euler_sample_returns_known_entries_exactly():
    g = _gen(3)
    x = torch.randn(4, 5, 3, generator=g)
    mask = (torch.rand(4, 5, generator=g) > 0.5).float()
    calls = []

    def wild_velocity(flow, t):  # large, input-dependent velocities everywhere, known entries included
        calls.append(t.clone())
        xt, _ = flow["a"]
        return {"a": 1e3 * torch.sin(xt * 7.0) + 50.0}

    out = euler_sample(wild_velocity, {"a": (x, mask)}, num_steps=5, generator=_gen())
    known = mask.bool()
    assert torch.equal(out["a"][known], x[known])
    assert (out["a"][~known] - x[~known]).abs().min() > 1.0  # targets moved
    assert len(calls) == 5
    torch.testing.assert_close(torch.stack([c[0] for c in calls]), torch.tensor([1.0, 0.8, 0.6, 0.4, 0.2]))


@pytest.mark.parametrize("fusion", FUSIONS)
@pytest.mark.parametrize("mode", ["act", "imagine"])
def test_policy_sampler_keeps_known_tokens(fusion, mode):
    policy = _make_policy(fusion=fusion, views=MULTI_VIEW)
    p = policy.prepare(_make_td(MULTI_VIEW), action=True)
    flow = policy.flow(p, mode)
    out = policy.sample(flow, p.state, None, 3, _gen())
    for name, (x, mask) in flow.items():
        known = mask.bool()
        assert torch.equal(out[name][known], x[known]), name
        if not known.all():
            assert _differs(out[name][~known], x[~known]), name
    t_c = p.latents.shape[2]
    assert torch.equal(out["world_model"][:, :, :t_c], p.latents)
    assert torch.equal(out["force"][:, :2], p.force)
    if mode == "imagine":
        assert torch.equal(out["action"], p.action)


# -- fusion -----------------------------------------------------------------------------------------
def _action_with_force(policy, td, scale):
    td = td.exclude("action")
    td["force"] = td["force"] * scale + (scale - 1.0)
    return policy.act(td, generator=_gen())["action"]


@pytest.mark.parametrize("fusion", ["mmsa", "concat"])
def test_force_history_reaches_the_action(fusion):
    """Under joint attention (mmsa, and concat's shared blocks) the force history conditions the action."""
    policy = _make_policy(fusion=fusion)
    td = _make_td()
    a = _action_with_force(policy, td, 1.0)
    assert torch.equal(a, _action_with_force(policy, td, 1.0))
    assert _differs(a, _action_with_force(policy, td, 3.0))


@pytest.mark.parametrize("mode", ["act", "imagine"])
def test_cross_attention_reaches_conditions_not_targets(mode):
    """Under cross_attention a stream attends to its own tokens and to the other streams' known
    tokens only: conditions reach every stream (the force history the action in mode I, the action
    the imagined future in mode II), but no stream sees another stream's targets."""
    from awp_rl.modules.fusion import attention_mask

    policy = _make_policy(fusion="cross_attention")
    p = policy.prepare(_make_td(), action=True)
    flow = policy.flow(p, mode)
    names, sts, _, _ = policy._tokens(flow, torch.full((B,), 0.5), p.state, None)
    mask = attention_mask(sts, "cross_attention")[0, 0]  # [N, N]
    owner = torch.cat([torch.full((s.tokens.shape[1],), i) for i, s in enumerate(sts)])
    known = torch.cat([s.known[0] for s in sts]).bool()
    same = owner[:, None] == owner[None, :]
    assert torch.equal(mask, same | known[None, :])
    assert (~known).any() and known.any()
    assert not mask[~same & ~known[None, :]].any()  # another stream's targets: never
    a = _action_with_force(policy, _make_td(), 1.0)
    assert _differs(a, _action_with_force(policy, _make_td(), 3.0))  # the force history reaches the action


def test_fusions_build_different_models():
    mmsa, cross, concat = (_make_policy(fusion=f, randomise=False) for f in FUSIONS)
    n = lambda pol: sum(p.numel() for p in pol.parameters())  # noqa: E731
    assert n(mmsa) == n(cross)  # same weights, another attention pattern
    assert n(concat) < n(mmsa)  # one shared set of blocks (the primary stream's)
    assert len(concat.net("action").blocks) == 0 and len(concat.net("force").blocks) == 0
    assert len(concat.net("world_model").blocks) == preset("tiny").world_model.depth
    with pytest.raises(ValueError, match="unknown fusion 'sum'"):
        _make_policy(fusion="sum", randomise=False)


def test_cross_attention_targets_meet_only_through_known_tokens():
    """Under cross_attention another stream's targets reach a stream's targets from the second layer on,
    through the known tokens (which attend to their own stream's targets); with known_attends_known they
    never do: perturbing only the world model's future latents leaves the force velocities unchanged."""
    for known_only, reaches in ((False, True), (True, False)):
        policy = _make_policy(fusion="cross_attention")
        policy.known_attends_known = known_only
        p = policy.prepare(_make_td(), action=True)
        flow = policy.flow(p, "imagine")
        t = torch.full((B,), 0.5)
        x, m = flow["world_model"]
        moved = x.clone()
        moved[:, :, ~m[0, 0].bool()] += 3.0  # the world model's targets only
        with torch.no_grad():
            v = policy.velocity(flow, t, p.state)["force"]
            w = policy.velocity({**flow, "world_model": (moved, m)}, t, p.state)["force"]
        assert _differs(v, w, tol=1e-6) == reaches, known_only


def test_float64_policy_samples_in_float64():
    """A float64 model reads float64 (the tokenizer's float32 latents and the sampling targets are cast)."""
    policy = _make_policy().double()
    td = _make_td()
    assert policy.act(td.clone(), generator=_gen())["action"].dtype == torch.float64
    assert policy.imagine(td.clone(), generator=_gen())["next", "latents_imagined"].dtype == torch.float64


def test_zero_sampling_steps_and_bad_padding_flags_are_refused():
    """``num_steps=0`` is refused, not read as "the default"; padding flags of the wrong shape are named."""
    policy = _make_policy(force=False)
    with pytest.raises(ValueError, match="num_steps"):
        policy.act(_make_td(), num_steps=0)
    for bad in (torch.zeros(B, dtype=torch.bool), torch.zeros(B, 3, dtype=torch.bool)):
        td = _make_td()
        td["action_is_pad"] = bad
        with pytest.raises(ValueError, match="action_is_pad.*T_a >= 8"):
            policy.prepare(td, action=True)
    td = _make_td()
    td["action_is_pad"] = torch.zeros(B, 8, dtype=torch.bool)
    assert policy.prepare(td, action=True).action_is_pad.shape == (B, 8)


def test_streams_that_read_text_warn_once_when_the_input_has_none():
    """A stream built with ``text_dim`` (a Cosmos world model's cross-attention) given no text runs
    without it: that is said once per policy, and not at all when the text is there."""
    import warnings

    from test_lora import _batch, _make_policy

    policy = _make_policy(text_dim=16)
    with pytest.warns(UserWarning, match=r"'world_model'.*text_dim.*'text_embedding'"):
        policy.act(_batch())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.act(_batch())  # once per policy
        fresh = _make_policy(text_dim=16)
        fresh.act(_batch(text_dim=16))
        _make_policy().act(_batch())  # no stream reads text


def test_t_known_outside_the_flow_and_fractional_steps_are_refused():
    """``t_known`` must be a flow time in [0, 1) (NaN gave non-finite actions, silently); ``num_steps``
    an int >= 1 (2.5 failed later inside ``torch.linspace``); numpy ints are fine."""
    import numpy as np

    sizes = preset("tiny", latent_channels=192)
    for kwargs in ({"t_known": float("nan")}, {"t_known": -3.0}, {"t_known": 1.0}, {"num_steps": 2.5},
                   {"num_steps": True}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            AdaWorldPolicy(None, ActionExpert(sizes.action_expert), None, horizons=sizes.horizons, **kwargs)
    policy = _make_policy(wm=False, force=False)
    with pytest.raises(ValueError, match="num_steps"):
        policy.act(_make_td(), num_steps=2.5)
    ref = policy.act(_make_td(), num_steps=2, generator=torch.Generator().manual_seed(0))["action"]
    out = policy.act(_make_td(), num_steps=np.int64(2), generator=torch.Generator().manual_seed(0))["action"]
    assert torch.equal(ref, out)


def test_initial_noise_is_drawn_on_the_generators_device(monkeypatch):
    """A CPU generator (the AdaOL hook's, the protocol's planner seeds) with a policy elsewhere: the
    noise is drawn on the CPU and moved (``randn(generator=cpu, device=cuda)`` raises on a GPU)."""
    from awp_rl.modules import sampler

    devices = []
    real = torch.randn

    def randn(*args, generator=None, device=None, **kwargs):
        devices.append((torch.device(device), None if generator is None else generator.device))
        return real(*args, generator=generator, device=device, **kwargs)

    monkeypatch.setattr(sampler.torch, "randn", randn)
    x = torch.zeros(2, 3, device="meta")
    mask = torch.zeros(2, dtype=torch.bool, device="meta")
    out = sampler.noise_targets({"a": (x, mask)}, torch.Generator())
    assert devices == [(torch.device("cpu"), torch.device("cpu"))] and out["a"][0].device.type == "meta"
    sampler.noise_targets({"a": (x, mask)})
    assert devices[-1] == (torch.device("meta"), None)


@pytest.mark.parametrize("known_attends_known", [False, True], ids=["uncached", "cached"])
def test_empty_batch_gives_empty_outputs(known_attends_known):
    """``td[need_replan]`` with no env to replan is a batch [0]: act/imagine return empty outputs (the
    batch size was read as max(1, 0) = 1 and reshaping the empty inputs failed); unbatched stays 1."""
    policy = _make_policy(num_steps=2)
    policy.known_attends_known = known_attends_known
    td = _make_td(b=3)
    td["action_is_pad"] = torch.zeros(3, 8, dtype=torch.bool)
    empty = td[torch.zeros(3, dtype=torch.bool)]
    assert empty.batch_size == (0,)
    assert policy.act(empty.exclude("action"))["action"].shape == (0, 8, 2)
    out = policy.imagine(empty.clone(), decode=True)
    assert out["next", "latents_imagined"].shape == (0, 1, 2, 192, 4, 4)
    assert out["next", "pixels_imagined"].shape == (0, 2, 3, 32, 32)
    assert out["next", "force_imagined"].shape == (0, 8, 6)
    assert policy.prepare(empty).batch == 0 and policy.prepare(td[0]).batch == 1
    g, ref = _gen(), _gen()
    policy.act(empty.exclude("action"), generator=g)  # draws no noise: the next plan is unchanged
    assert torch.equal(policy.act(td.clone(), generator=g)["action"], policy.act(td.clone(), generator=ref)["action"])


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")  # Inductor freezing
def test_compiled_policy_pickles_and_acts_the_same_after_loading():
    """compile_sampling()/compile_blocks() left torch.compile'd functions on the policy, which neither
    pickle nor torch.save could write; now their settings travel and the loaded policy compiles anew.
    (The "eager" backend traces with dynamo but builds no kernels: the test stays fast.)"""
    import io
    import pickle

    from awp_rl.modules.fusion import run_blocks

    policy = _make_policy(force=False, num_steps=2)
    policy.known_attends_known = True
    policy.compile_sampling(backend="eager").compile_blocks(backend="eager")
    td = _make_td().exclude("action")

    def chunks(p):  # cached sampling (the compile_sampling passes), then the uncached pass (compile_blocks)
        out = [p.act(td.clone(), generator=_gen())["action"]]
        p.known_attends_known = False
        out.append(p.act(td.clone(), generator=_gen())["action"])
        p.known_attends_known = True
        return out

    expected = chunks(policy)
    buffer = io.BytesIO()
    torch.save(policy, buffer)
    buffer.seek(0)
    for restored in (pickle.loads(pickle.dumps(policy)), torch.load(buffer, weights_only=False)):
        for name in ("_known_blocks", "_step_blocks", "_full_blocks"):
            blocks = getattr(restored, name)
            assert blocks is not run_blocks and blocks.kwargs == {"dynamic": False, "backend": "eager"}
        assert all(torch.equal(a, b) for a, b in zip(chunks(restored), expected))
        restored.compile_sampling(False).compile_blocks(False)
        assert all(torch.equal(a, b) for a, b in zip(chunks(restored), expected))  # eager: the same chunks
    fast = policy.for_inference(dtype=None)  # frozen-weight Inductor settings; nothing compiles until it acts
    restored = pickle.loads(pickle.dumps(fast))
    assert restored._full_blocks.kwargs == fast._full_blocks.kwargs
    assert restored._full_blocks.kwargs["options"]["freezing"]
    restored._check_frozen()  # new tensors, new version counters: not "weights changed after compiling"
    with torch.no_grad():
        next(restored.parameters()).add_(1.0)
    with pytest.raises(RuntimeError, match="for_inference"):
        restored._check_frozen()


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_text_embedding_is_cast_to_the_model_dtype(dtype):
    """A float64 (numpy) or bf16 (T5 in bf16) text embedding is read in the model's dtype, like state."""
    from dataclasses import replace
    sizes = preset("tiny", latent_channels=192)
    wm = WorldModel(replace(sizes.world_model, text_dim=16, text_pool_dim=16))
    ae = ActionExpert(replace(sizes.action_expert, text_pool_dim=16))
    pol = AdaWorldPolicy(wm, ae, tokenizer=PixelPatchTokenizer(8), horizons=sizes.horizons, num_steps=1)
    td = TensorDict({"pixels": torch.randint(0, 255, (B, 2, 3, 32, 32), dtype=torch.uint8),
                     "state": torch.randn(B, 2, 2), "text_embedding": torch.randn(B, 5, 16).to(dtype)}, batch_size=[B])
    assert pol.prepare(td).text.dtype == torch.float32
    out = pol.act(td)
    assert out["action"].dtype == torch.float32 and torch.isfinite(out["action"]).all()


def test_policy_api_review_fixes():
    """Streams of another state_dim built a policy that could never act (refused now, naming them); a
    float64 inference copy crashed in act() (CPU autocast has no float64: refused, naming policy.double());
    the chunk planner truncated a fractional num_steps (2.5 -> 2) and took n_action_steps=True as 1."""
    import dataclasses

    from awp_rl.collectors.actor import make_chunk_actor
    from awp_rl.modules import preset

    s = preset("tiny", latent_channels=192, action_dim=2, state_dim=2)
    with pytest.raises(ValueError, match=r"must share its state_dim, got \{'world_model': 2, 'action': 3\}"):
        AdaWorldPolicy(WorldModel(s.world_model), ActionExpert(dataclasses.replace(s.action_expert, state_dim=3)),
                       tokenizer=PixelPatchTokenizer(8), horizons=s.horizons)
    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8))
    with pytest.raises(ValueError, match=r"bfloat16 or torch.float16 .*policy.double\(\)"):
        policy.for_inference(torch.float64, compile=False)
    with pytest.raises(ValueError, match=r"num_steps must be an int >= 1 or None, got 2.5"):
        make_chunk_actor(policy, 4, num_steps=2.5)
    with pytest.raises(ValueError, match=r"n_action_steps must be an int in \[1, T_a=\d+\], got True"):
        make_chunk_actor(policy, True)


def test_decoded_imagination_of_a_nested_view_lands_under_its_nested_key():
    """views=(("obs", "pixels"),): the frames went to ("next", "('obs', 'pixels')_imagined")."""
    from awp_rl.modules.policy import imagined_key

    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8),
                                        keys=AWPKeys(views=(("obs", "pixels"),), state=("obs", "state")))
    td = TensorDict({("obs", "pixels"): torch.randint(0, 255, (2, 2, 3, 32, 32), dtype=torch.uint8),
                     ("obs", "state"): torch.randn(2, 2, 2), "action": torch.randn(2, 16, 2)}, batch_size=[2])
    out = policy.imagine(td, num_steps=1, decode=True, generator=torch.Generator().manual_seed(0))
    assert imagined_key(("obs", "pixels")) == ("next", "obs", "pixels_imagined")
    assert out["next", "obs", "pixels_imagined"].shape[:2] == (2, policy.horizons.future_frames)


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")  # Inductor freezing
def test_for_inference_without_compile_is_eager_and_fp32_means_fp32():
    """for_inference(compile=False) of a compiled policy (or of an earlier copy) kept the source's
    compiled blocks and its weight guard; dtype=None / float32 kept a float64 or bf16 source's dtype."""
    from awp_rl.modules.fusion import run_blocks

    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8))
    policy.compile_blocks().compile_sampling()  # nothing compiles until it acts
    fast = policy.for_inference(compile=False)
    assert fast._full_blocks is run_blocks and fast._known_blocks is run_blocks and fast._step_blocks is run_blocks
    guarded = policy.for_inference(dtype=None)  # compiled, guarded (nothing compiles until it acts)
    again = guarded.for_inference(compile=False)
    assert again._frozen_versions is None and again._full_blocks is run_blocks
    with torch.no_grad():
        next(again.parameters()).add_(1.0)  # its own weights may change: no guard
    again._check_frozen()
    for source in (policy.double(), AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8)).to(torch.bfloat16),
                   policy.float().for_inference(torch.float16, compile=False)):
        for dtype in (None, torch.float32):
            copy_ = source.for_inference(dtype, compile=False)
            streams = [p.dtype for n, p in copy_.named_parameters() if not n.startswith(("tokenizer", "normalizers"))]
            assert set(streams) == {torch.float32} and copy_._autocast_dtype is None, (source, dtype, set(streams))
