"""LoRA adapters (peft) on AdaWorldPolicy: exactly which modules, frozen base, save/load/merge/remove."""
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict

from awp_rl.modules import AdaWorldPolicy, ActionExpert, ConvAutoencoderTokenizer, ForcePredictor, PixelPatchTokenizer, WorldModel
from awp_rl.modules.config import preset
from awp_rl.modules.lora import (add_lora, has_lora, load_adapters, lora_parameter_count, lora_parameters, lora_spec,
                                 lora_state_dict, merge_lora, remove_lora, save_adapters)

PROJ = ("k_proj", "output_proj", "q_proj", "v_proj")


def _make_policy(seed=0, text_dim=None, fusion="mmsa", depth=None):
    """A tiny policy with all three streams and non-zero weights everywhere (adaLN-Zero would
    otherwise zero every gate, hiding the blocks and their adapters)."""
    torch.manual_seed(seed)
    sizes = preset("tiny", latent_channels=12, action_dim=2, state_dim=2)

    def cfg(c):
        c = replace(c, text_dim=text_dim) if text_dim else c
        return replace(c, depth=depth) if depth else c

    policy = AdaWorldPolicy(WorldModel(cfg(sizes.world_model)), ActionExpert(cfg(sizes.action_expert)),
                            ForcePredictor(cfg(sizes.force_predictor)), tokenizer=PixelPatchTokenizer(2),
                            horizons=sizes.horizons, fusion=fusion, num_steps=2)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def _batch(b=2, seed=1, text_dim=None):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        "pixels": torch.randint(0, 256, (b, 2, 3, 8, 8), dtype=torch.uint8, generator=g),
        ("next", "pixels"): torch.randint(0, 256, (b, 2, 3, 8, 8), dtype=torch.uint8, generator=g),
        "state": torch.randn(b, 2, 2, generator=g), "force": torch.randn(b, 2, 6, generator=g),
        ("next", "force"): torch.randn(b, 8, 6, generator=g), "action": torch.randn(b, 8, 2, generator=g),
    }, batch_size=[b])
    if text_dim:
        td["text_embedding"] = torch.randn(b, 3, text_dim, generator=g)
    return td


def _outputs(policy, td):
    """Velocities of both modes at a fixed flow time: a deterministic function of the weights."""
    p = policy.prepare(td, future=True, action=True)
    t = torch.full((p.batch,), 0.6)
    with torch.no_grad():
        out = {f"act/{k}": v for k, v in policy.velocity(policy.flow(p, "act"), t, p.state, p.text).items()}
        out.update({f"imagine/{k}": v for k, v in policy.velocity(policy.flow(p, "imagine"), t, p.state, p.text).items()})
    return out


def _perturb_lora(policy, seed=2, scale=0.5):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in lora_parameters(policy):
            p.add_(scale * torch.randn(p.shape, generator=g))


def _assert_same(a, b, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=atol, msg=k)


def _expected(streams, blocks, suffixes):
    return sorted(f"streams.{s}.module.blocks.{i}.{x}" for s in streams for i in blocks for x in suffixes)


class TestWhichModules:
    def test_attention_of_first_blocks_of_every_stream(self):
        policy = _make_policy(depth=3)
        names = add_lora(policy, rank=4, layers=2)
        assert names == _expected(("world_model", "action", "force"), (0, 1), [f"self_attn.{p}" for p in PROJ])
        assert lora_spec(policy).streams == {s: [f"self_attn.{p}" for p in ("q_proj", "k_proj", "v_proj", "output_proj")]
                                             for s in ("world_model", "action", "force")}

    def test_cross_attention_and_mlp(self):
        policy = _make_policy(text_dim=8)
        names = add_lora(policy, rank=2, layers=1, targets=("attention", "mlp"))
        suffixes = [f"{a}.{p}" for a in ("self_attn", "cross_attn") for p in PROJ] + ["mlp.layer1", "mlp.layer2"]
        assert names == _expected(("world_model", "action", "force"), (0,), suffixes)
        # nothing outside blocks.0 (the conditioning MLPs are also called *mlp*)
        lora_params = {n for n, _ in policy.named_parameters() if ".lora_" in n}
        assert all(".blocks.0." in n for n in lora_params) and len(lora_params) == 2 * len(names)

    def test_layers_capped_at_depth_and_concat_adapts_the_shared_blocks(self):
        policy = _make_policy(fusion="concat")
        names = add_lora(policy, rank=2, layers=4, targets=("self_attn",))
        # concat: the primary (world model) blocks are shared by all streams; depth 2 < 4
        assert names == _expected(("world_model",), (0, 1), [f"self_attn.{p}" for p in PROJ])

    def test_paper_preset_on_meta(self):
        tok = ConvAutoencoderTokenizer(latent_channels=16, downsample=8)
        policy = AdaWorldPolicy.from_preset("paper", tokenizer=tok, with_force=True, device="meta")
        names = add_lora(policy)  # rank 16, first 4 blocks, attention (self + the world model's cross-attention)
        wm = [f"{a}.{p}" for a in ("self_attn", "cross_attn") for p in PROJ]
        seq = [f"self_attn.{p}" for p in PROJ]  # the sequence streams have no cross-attention
        assert names == sorted(_expected(("world_model",), range(4), wm) + _expected(("action", "force"), range(4), seq))
        lora, total = lora_parameter_count(policy)
        # r·(in + out) per projection; world model: 6 of 2048->2048, 2 of 1024->2048 (cross k, v) per block;
        # action and force: 4 of 832->2048 or back per block; 4 blocks each
        assert lora == 4 * 16 * (6 * 4096 + 2 * 3072) + 2 * 4 * 4 * 16 * (832 + 2048) == 3_440_640
        assert 0.0012 < lora / total < 0.00125  # 0.124 %
        remove_lora(policy)
        add_lora(policy, targets=("self_attn",))
        lora, total = lora_parameter_count(policy)
        assert lora / total < 0.001  # the paper's "< 0.1 %": self-attention projections only (0.091 %)

    def test_bad_arguments(self):
        policy = _make_policy()
        with pytest.raises(ValueError, match="unknown target group"):
            add_lora(policy, targets=("ff",))
        with pytest.raises(ValueError, match="rank"):
            add_lora(policy, rank=0)
        with pytest.raises(ValueError, match="streams"):
            add_lora(policy, streams=["vision"])
        add_lora(policy, rank=2, layers=1)
        with pytest.raises(ValueError, match="already carries"):
            add_lora(policy)


class TestFrozenBase:
    def test_only_lora_trainable_fp32_on_bf16_base(self):
        policy = _make_policy().to(torch.bfloat16)
        add_lora(policy, rank=2, layers=1)
        trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
        assert trainable == {n for n, _ in policy.named_parameters() if ".lora_" in n} and trainable
        assert all(p.dtype == torch.float32 for p in lora_parameters(policy))
        base = [p for n, p in policy.named_parameters() if ".lora_" not in n]
        assert all(p.dtype == torch.bfloat16 for p in base)

    def test_identity_at_injection_and_remove_gives_the_pretrained_policy_back(self):
        policy, td = _make_policy(), _batch()
        flags = {n: p.requires_grad for n, p in policy.named_parameters()}
        before_sd = {k: v.clone() for k, v in policy.state_dict().items()}
        before = _outputs(policy, td)
        add_lora(policy, rank=4, layers=2)
        _assert_same(_outputs(policy, td), before)  # lora_B = 0 at injection
        _perturb_lora(policy)
        assert not torch.equal(_outputs(policy, td)["imagine/world_model"], before["imagine/world_model"])
        remove_lora(policy)
        assert not has_lora(policy)
        _assert_same(_outputs(policy, td), before)
        after_sd = policy.state_dict()
        assert after_sd.keys() == before_sd.keys() and all(torch.equal(after_sd[k], before_sd[k]) for k in after_sd)
        assert {n: p.requires_grad for n, p in policy.named_parameters()} == flags
        assert not hasattr(policy.net("world_model"), "peft_config")


class TestSaveLoadMerge:
    def test_save_load_reproduces_outputs(self, tmp_path):
        policy, td = _make_policy(), _batch()
        add_lora(policy, rank=4, layers=2, targets=("attention", "mlp"))
        _perturb_lora(policy)
        expected = _outputs(policy, td)
        path = save_adapters(policy, tmp_path / "adapters.pt")
        assert not list(tmp_path.glob("*.tmp"))
        fresh = _make_policy()  # same base weights (same seed), no adapters
        names = load_adapters(fresh, path)
        assert names == lora_spec(policy).modules
        _assert_same(_outputs(fresh, td), expected)  # bit-identical
        sd = torch.load(path, weights_only=True)["adapters"]
        assert set(sd) == {"world_model", "action", "force"}
        assert all(k.endswith(("lora_A.weight", "lora_B.weight")) for v in sd.values() for k in v)

    def test_load_rejects_mismatched_adapters(self, tmp_path):
        policy = _make_policy()
        add_lora(policy, rank=4, layers=1)
        path = save_adapters(policy, tmp_path / "a.pt")
        other = _make_policy()
        add_lora(other, rank=2, layers=1)
        with pytest.raises(ValueError, match="rank"):
            load_adapters(other, path)
        torch.save({"format": "something"}, tmp_path / "b.pt")
        with pytest.raises(ValueError, match="not an awp_rl adapter file"):
            load_adapters(other, tmp_path / "b.pt")

    def test_load_refuses_a_damaged_adapter_file(self, tmp_path):
        """Bytes changed inside a saved tensor were loaded as other adapters without a word (the
        checkpoint refuses the same damage by its checksum)."""
        policy = _make_policy()
        add_lora(policy, rank=4, layers=1)
        _perturb_lora(policy)
        path = save_adapters(policy, tmp_path / "a.pt")
        payload = torch.load(path, weights_only=True)
        first = next(iter(payload["adapters"].values()))
        key = sorted(first)[0]
        first[key] = first[key] + 1e-3  # the damage; the stored checksum is the original's
        torch.save(payload, path)
        fresh = _make_policy()
        with pytest.raises(ValueError, match="checksum mismatch"):
            load_adapters(fresh, path)
        assert not has_lora(fresh)  # left as it was
        del payload["crc32"]  # a file saved before the checksum still loads
        torch.save(payload, path)
        load_adapters(_make_policy(), path)

    def test_state_dict_round_trip(self):
        policy = _make_policy()
        add_lora(policy, rank=4, layers=1)
        state = lora_state_dict(policy)
        _perturb_lora(policy)
        from awp_rl.modules.lora import load_lora_state_dict

        load_lora_state_dict(policy, state)
        now = lora_state_dict(policy)
        assert all(torch.equal(now[s][k], state[s][k]) for s in state for k in state[s])
        with pytest.raises(ValueError, match="missing"):
            load_lora_state_dict(policy, {s: {} for s in state})

    def test_merge_reproduces_outputs(self):
        policy, td = _make_policy(), _batch()
        add_lora(policy, rank=4, layers=2)
        _perturb_lora(policy)
        expected = _outputs(policy, td)
        merge_lora(policy)
        assert not has_lora(policy) and not any(".lora_" in n for n, _ in policy.named_parameters())
        # fp32: merging changes the summation order only
        _assert_same(_outputs(policy, td), expected, atol=1e-5)


def test_seeded_initialisation_leaves_the_global_rng_alone():
    a, b = _make_policy(), _make_policy()
    torch.manual_seed(5)
    state = torch.random.get_rng_state()
    add_lora(a, rank=4, layers=1, seed=3)
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.manual_seed(99)
    add_lora(b, rank=4, layers=1, seed=3)
    assert all(torch.equal(p, q) for p, q in zip(lora_parameters(a), lora_parameters(b)))
    assert any(float(p.detach().abs().sum()) > 0 for p in lora_parameters(a))  # lora_A is random, lora_B zero


def _snapshot(policy):
    """Everything a failed load must leave alone: the state dict, the trainable flags, the LoRA spec."""
    state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    return state, {n: p.requires_grad for n, p in policy.named_parameters()}, has_lora(policy)


def _assert_unchanged(policy, snapshot):
    state, flags, lora = snapshot
    now = policy.state_dict()
    assert now.keys() == state.keys() and all(torch.equal(now[k], state[k]) for k in now)
    assert {n: p.requires_grad for n, p in policy.named_parameters()} == flags
    assert has_lora(policy) == lora
    if not lora:
        assert not hasattr(policy.net("world_model"), "peft_config")


class TestFailedLoad:
    def test_spec_mismatch_leaves_a_policy_without_adapters_unchanged(self, tmp_path):
        """Adapters of 2 blocks into a 1-block policy: the ones the load injected are removed again."""
        src = _make_policy()
        add_lora(src, rank=4, layers=2)
        path = save_adapters(src, tmp_path / "a.pt")
        dst = _make_policy(depth=1)
        snapshot = _snapshot(dst)
        with pytest.raises(ValueError, match="modules"):
            load_adapters(dst, path)
        _assert_unchanged(dst, snapshot)

    @pytest.mark.parametrize("with_adapters", [False, True])
    def test_shape_mismatch_in_a_later_stream_loads_nothing(self, tmp_path, with_adapters):
        """A wrong shape in the action stream: the world model's (checked first) are not loaded either."""
        src = _make_policy()
        add_lora(src, rank=4, layers=1, seed=1)
        _perturb_lora(src)
        path = save_adapters(src, tmp_path / "a.pt")
        payload = torch.load(path, weights_only=True)
        assert list(payload["adapters"])[0] == "world_model"
        key = sorted(payload["adapters"]["action"])[0]
        payload["adapters"]["action"][key] = payload["adapters"]["action"][key][:, :-1].clone()
        torch.save(payload, tmp_path / "bad.pt")
        dst = _make_policy()
        if with_adapters:
            add_lora(dst, rank=4, layers=1, seed=2)
        snapshot = _snapshot(dst)
        with pytest.raises(ValueError, match="shape"):
            load_adapters(dst, tmp_path / "bad.pt")
        _assert_unchanged(dst, snapshot)


def test_seeded_initialisation_reseeds_no_other_device(monkeypatch):
    """seed= seeds the CPU generator only (fork_rng(devices=[]) would not restore a reseeded CUDA one)."""
    policy, calls = _make_policy(), []  # (_make_policy itself calls torch.manual_seed)
    monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda s: calls.append(s))
    add_lora(policy, rank=4, layers=1, seed=3)
    assert calls == []


def test_seeded_initialisation_values_are_those_of_torch_manual_seed():
    """The adapters of seed=s are those drawn after torch.manual_seed(s), as before the CPU-only seeding."""
    a, b = _make_policy(), _make_policy()
    add_lora(a, rank=4, layers=1, seed=3)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        add_lora(b, rank=4, layers=1)
    assert all(torch.equal(p, q) for p, q in zip(lora_parameters(a), lora_parameters(b)))


class TestFailedAdd:
    @pytest.mark.parametrize("when", ["before", "after"])
    def test_failure_in_the_second_stream_leaves_the_policy_unchanged(self, monkeypatch, when):
        """peft fails on the second stream (before or after replacing its modules): the first stream's
        adapters are removed again, the flags restored, no spec recorded; a later add_lora works."""
        import peft

        policy = _make_policy()
        for n, p in policy.named_parameters():  # a mixed trainable pattern, so that restoring it is seen
            if n.startswith("streams.action.") and n.endswith(".bias"):
                p.requires_grad_(False)
        snapshot = _snapshot(policy)
        real, calls = peft.inject_adapter_in_model, []

        def flaky(cfg, net, *args, **kwargs):
            calls.append(net)
            if len(calls) == 2 and when == "before":
                raise RuntimeError("injection failed")
            out = real(cfg, net, *args, **kwargs)
            if len(calls) == 2:
                raise RuntimeError("injection failed")
            return out

        monkeypatch.setattr(peft, "inject_adapter_in_model", flaky)
        with pytest.raises(RuntimeError, match="injection failed"):
            add_lora(policy, rank=4, layers=2, targets=("attention", "mlp"))
        assert len(calls) == 2
        _assert_unchanged(policy, snapshot)
        assert not any(".lora_" in n or ".base_layer." in n for n, _ in policy.named_modules())
        assert not any(hasattr(policy.net(s), "peft_config") for s in policy.stream_names())
        monkeypatch.setattr(peft, "inject_adapter_in_model", real)
        names = add_lora(policy, rank=4, layers=1)
        assert has_lora(policy) and names == lora_spec(policy).modules and len(names) > 0
        remove_lora(policy)
        _assert_unchanged(policy, snapshot)


def test_load_adapters_into_a_bare_policy_leaves_the_global_rng_alone(tmp_path):
    """load_adapters injects the adapters of a policy without any with a fixed seed: their init is
    overwritten by the loaded weights, and must not draw (shift) the global RNG."""
    policy = _make_policy()
    add_lora(policy, rank=4, layers=1, seed=0)
    _perturb_lora(policy)
    path = save_adapters(policy, tmp_path / "a.pt")
    fresh = _make_policy()
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    load_adapters(fresh, path)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(p, q) for p, q in zip(lora_parameters(fresh), lora_parameters(policy)))


def test_a_merge_refused_for_a_diverged_adapter_leaves_the_policy_as_it_was():
    """merge_lora merged module by module: a NaN adapter in the last module (peft's safe_merge refuses it)
    left the others merged into the base weights and the policy stuck (remove_lora raised, the base was
    lost). Now nothing is merged, and remove_lora gives the pre-trained policy back."""
    from peft.tuners.lora import LoraLayer

    from awp_rl.modules.lora import merge_lora, remove_lora

    torch.manual_seed(0)
    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8))
    base = {k: v.clone() for k, v in policy.state_dict().items()}
    names = add_lora(policy, rank=2, layers=1)
    params = dict(policy.named_parameters())
    with torch.no_grad():
        for n, p in params.items():
            if ".lora_B." in n:
                p.normal_()
        params[f"{names[-1]}.lora_B.adaol.weight"].fill_(float("nan"))
    with pytest.raises(ValueError, match=r"non-finite weights .*nothing was merged"):
        merge_lora(policy)
    assert has_lora(policy) and all(isinstance(policy.get_submodule(n), LoraLayer) for n in names)
    assert not any(policy.get_submodule(n).merged for n in names)
    remove_lora(policy)
    assert all(torch.equal(v, base[k]) for k, v in policy.state_dict().items())
