"""A Cosmos-loaded world model inside AdaWorldPolicy (issue 5, acceptance 5).

Cosmos-structured weights (a tiny random-init diffusers ``CosmosTransformer3DModel``, saved as a
diffusers folder or as an NVIDIA ``net.``-prefixed ``.pt``) are loaded into the world model; an
action expert and a force predictor are attached under MMSA. Checked here: the world-model output
of the policy, when the other streams are absent from the flow, is the Cosmos network's own output
(the AWP additions are zero-initialised); both modes run; the T5 text embeddings reach the
cross-attention; LoRA lands exactly on the Cosmos-named attention projections of the first blocks.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

diffusers = pytest.importorskip("diffusers", reason="needs the 'cosmos' extra (diffusers)")

# helpers shared with the parity tests: a tiny diffusers Cosmos net, its StreamConfig, the torchvision stand-in
from test_cosmos import _make_diffusers, _no_torchvision, _stream_config  # noqa: E402,F401

from awp_rl.modules import ActionExpert, AdaWorldPolicy, ForcePredictor, Horizons, StreamConfig, WorldModel  # noqa: E402
from awp_rl.modules.cosmos import (cosmos_lora_targets, diffusers_to_ours, load_cosmos_checkpoint,  # noqa: E402
                                   ours_to_nvidia)
from awp_rl.modules.wan_vae import WanVAETokenizer  # noqa: E402

pytestmark = pytest.mark.usefixtures("_no_torchvision")

TEXT_DIM, TEXT_LEN, STATE_DIM = 1024, 512, 2  # T5-XXL width, Cosmos' prompt length
REF = dict(num_attention_heads=2, attention_head_dim=24, num_layers=2, text_embed_dim=TEXT_DIM, adaln_lora_dim=8,
           max_size=(8, 16, 16), rope_scale=(1.0, 2.0, 3.0))
HORIZONS = Horizons(history=5, horizon=8, future_frames=5, frame_stride=1)  # 5 frames -> 2 Wan latent frames
B, H, W = 2, 32, 48  # pixels -> latents 4 x 6 -> 2 x 3 patches per frame
WM_PREFIX = "streams.world_model.module."


@pytest.fixture(scope="module")
def reference():
    return _make_diffusers(seed=11, **REF)


@pytest.fixture(scope="module")
def checkpoints(reference, tmp_path_factory):
    """The reference's weights as a diffusers pipeline folder and as an NVIDIA training checkpoint."""
    folder = tmp_path_factory.mktemp("cosmos")
    reference.save_pretrained(folder / "pipe" / "transformer")
    torch.save({"model": ours_to_nvidia(diffusers_to_ours(reference.state_dict()))}, folder / "model.pt")
    return {"diffusers": folder / "pipe", "nvidia": folder / "model.pt"}


@pytest.fixture(scope="module")
def checkpoint(checkpoints):
    return checkpoints["diffusers"]


@pytest.fixture(scope="module")
def tokenizer():
    torch.manual_seed(0)
    return WanVAETokenizer(config={"base_dim": 16, "num_res_blocks": 1})


def _randomise(module: torch.nn.Module, seed: int) -> None:
    """Stand-in for trained weights (fresh adaLN-Zero streams would output zero velocity)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)


def _make_policy(reference, checkpoint, tokenizer, streams=("action", "force"), **kwargs) -> AdaWorldPolicy:
    wm = WorldModel(_stream_config(reference.config, state_dim=STATE_DIM, text_pool_dim=TEXT_DIM))
    result = load_cosmos_checkpoint(wm.module, checkpoint)  # strict; the AWP additions may be missing
    assert sorted({k.split(".")[0] for k in result.missing}) == ["cond_embedder", "view_embed"]
    seq = dict(depth=REF["num_layers"], num_heads=REF["num_attention_heads"], head_dim=REF["attention_head_dim"],
               adaln_lora_dim=8, state_dim=STATE_DIM, text_pool_dim=TEXT_DIM, timestep_scale=1000.0)
    ae = ActionExpert(StreamConfig(dim=32, in_channels=2, **seq)) if "action" in streams else None
    fp = ForcePredictor(StreamConfig(dim=24, in_channels=6, **seq)) if "force" in streams else None
    for i, stream in enumerate((ae, fp)):
        if stream is not None:
            _randomise(stream, seed=20 + i)
    return AdaWorldPolicy(wm, ae, fp, tokenizer=tokenizer, horizons=HORIZONS, fusion="mmsa", num_steps=3, **kwargs)


def _text(seed: int = 3) -> torch.Tensor:
    """T5-like embeddings [B, 512, 1024]: zero past each prompt's length, as Cosmos stores them."""
    g = torch.Generator().manual_seed(seed)
    text = torch.randn(B, TEXT_LEN, TEXT_DIM, generator=g)
    text[0, 7:] = 0.0
    text[1, 12:] = 0.0
    return text


def _td(seed: int = 1, text: torch.Tensor | None = None) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        "pixels": torch.randint(0, 256, (B, 5, 3, H, W), dtype=torch.uint8, generator=g),
        "state": torch.randn(B, 5, STATE_DIM, generator=g),
        "force": torch.randn(B, 5, 6, generator=g),
        "action": torch.randn(B, 8, 2, generator=g),
    }, batch_size=[B])
    td["text_embedding"] = _text() if text is None else text
    return td


def _cosmos_velocity(reference, x, mask, t, t_known, text) -> torch.Tensor:
    """The diffusers network on the policy's world-model flow: x [B, 1, T, C, h, w], mask [B, 1, T]."""
    b, _, tt, _, h, w = x.shape
    cond = mask[:, 0].float()  # [B, T]
    t_frames = torch.where(cond.bool(), torch.full_like(cond, t_known), t[:, None].expand(b, tt))
    with torch.no_grad():
        out = reference(hidden_states=x[:, 0].permute(0, 2, 1, 3, 4), timestep=t_frames[:, None, :, None, None],
                        encoder_hidden_states=text, fps=None, condition_mask=cond[:, None, :, None, None].expand(b, 1, tt, h, w),
                        padding_mask=torch.zeros(1, 1, h, w), return_dict=False)[0]
    return out.permute(0, 2, 1, 3, 4)[:, None]  # [B, C, T, h, w] -> [B, 1, T, C, h, w]


def _world_model_flow(policy, td, seed: int = 4):
    """The imagine-mode world-model flow (2 known latent frames, 2 target frames as noise), and the prepared batch."""
    p = policy.prepare(td, action=policy.has("action"))
    x, mask = policy.flow(p, "imagine")["world_model"]
    noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(seed))
    x = torch.where(mask.bool()[..., None, None, None], x, noise)
    return p, (x, mask)


T = torch.tensor([0.7, 0.25])


class TestWorldModelAloneIsCosmos:
    @pytest.mark.parametrize("fmt", ["diffusers", "nvidia"])
    @pytest.mark.parametrize("streams", [(), ("action", "force")], ids=["world_model_only", "with_action_and_force"])
    def test_matches_the_loaded_cosmos_net(self, reference, checkpoints, tokenizer, streams, fmt):
        policy = _make_policy(reference, checkpoints[fmt], tokenizer, streams=streams).eval()
        p, (x, mask) = _world_model_flow(policy, _td())
        assert x.shape == (B, 1, 4, 16, 4, 6) and mask[0, 0].tolist() == [1, 1, 0, 0]
        assert p.text is not None and p.state is not None  # text_embedding and state are read and used
        with torch.no_grad():
            got = policy.velocity({"world_model": (x, mask)}, T, p.state, p.text)["world_model"]
        expected = _cosmos_velocity(reference, x, mask, T, policy.t_known, p.text)
        diff = (got - expected).abs().max().item()
        assert diff <= 1e-5, f"max |diff| {diff:.3e}"
        assert expected.abs().max() > 0.1  # a non-trivial output

    def test_imagine_is_euler_sampling_of_the_cosmos_net(self, reference, checkpoint, tokenizer):
        """End to end through the tensordict entry point: a world-model-only policy's ``imagine`` equals
        the Euler sampler driven by the diffusers network."""
        from awp_rl.modules.sampler import euler_sample

        policy = _make_policy(reference, checkpoint, tokenizer, streams=())
        td = _td()
        got = policy.imagine(td.clone(), generator=torch.Generator().manual_seed(0))["next", "latents_imagined"]
        p = policy.prepare(td)
        flow = {"world_model": policy.flow(p, "imagine")["world_model"]}
        ref = euler_sample(lambda f, t: {"world_model": _cosmos_velocity(reference, *f["world_model"], t,
                                                                         policy.t_known, td["text_embedding"])},
                           flow, policy.num_steps, torch.Generator().manual_seed(0))["world_model"][:, :, 2:]
        assert got.shape == ref.shape == (B, 1, 2, 16, 4, 6)
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)

    def test_awp_additions_are_zero_and_live(self, reference, checkpoint, tokenizer):
        """The additions start at zero (so the equality above holds) yet are wired in: making any of
        them non-zero moves the output (so the equality is not vacuous)."""
        policy = _make_policy(reference, checkpoint, tokenizer, streams=())
        net = policy.net("world_model")
        zero = {"view_embed": net.view_embed,
                "state_mlp[-1]": torch.cat([net.cond_embedder.state_mlp[-1].weight.flatten(),
                                            net.cond_embedder.state_mlp[-1].bias]),
                "text_mlp[-1]": torch.cat([net.cond_embedder.text_mlp[-1].weight.flatten(),
                                           net.cond_embedder.text_mlp[-1].bias])}
        assert all(bool((v == 0).all()) for v in zero.values()), {k: v.abs().max().item() for k, v in zero.items()}
        p, flow = _world_model_flow(policy, _td())

        def velocity():
            with torch.no_grad():
                return policy.velocity({"world_model": flow}, T, p.state, p.text)["world_model"]

        base = velocity()
        g = torch.Generator().manual_seed(5)
        for perturb in (net.view_embed, net.cond_embedder.state_mlp[-1].bias, net.cond_embedder.text_mlp[-1].bias):
            with torch.no_grad():  # random, not constant: a constant token offset is removed by the LayerNorms
                perturb.copy_(torch.randn(perturb.shape, generator=g))
            assert (velocity() - base).abs().max() > 1e-3
            with torch.no_grad():
                perturb.zero_()
        torch.testing.assert_close(velocity(), base, rtol=0, atol=0)

    def test_the_action_stream_joins_under_mmsa(self, reference, checkpoint, tokenizer):
        """With the action tokens present the world model attends to them: its output is no longer
        Cosmos' alone, and it depends on the action (the control for the test above)."""
        policy = _make_policy(reference, checkpoint, tokenizer, streams=("action",))
        p, (x, mask) = _world_model_flow(policy, _td())
        a_mask = torch.ones(B, HORIZONS.horizon)
        with torch.no_grad():
            alone = policy.velocity({"world_model": (x, mask)}, T, p.state, p.text)["world_model"]
            joint = policy.velocity({"world_model": (x, mask), "action": (p.action, a_mask)}, T, p.state, p.text)
            other = policy.velocity({"world_model": (x, mask), "action": (p.action + 1.0, a_mask)}, T, p.state, p.text)
        assert (joint["world_model"] - alone).abs().max() > 1e-3
        assert (joint["world_model"] - other["world_model"]).abs().max() > 1e-4


class TestModes:
    def test_act_and_imagine_run(self, reference, checkpoint, tokenizer):
        policy = _make_policy(reference, checkpoint, tokenizer)
        td = _td()
        out = policy.act(td.clone(), generator=torch.Generator().manual_seed(0))
        action = out["action"]
        assert action.shape == (B, 8, 2) and torch.isfinite(action).all()
        again = policy.act(td.clone(), generator=torch.Generator().manual_seed(0))["action"]
        torch.testing.assert_close(again, action, rtol=0, atol=0)
        assert (action - td["action"]).abs().max() > 1e-3  # sampled, not the input chunk

        img = policy.imagine(td.clone(), generator=torch.Generator().manual_seed(0), decode=True)
        latents = img["next", "latents_imagined"]
        assert latents.shape == (B, 1, 2, 16, 4, 6) and torch.isfinite(latents).all()
        assert img["next", "force_imagined"].shape == (B, 8, 6)
        assert img["next", "pixels_imagined"].shape == (B, 5, 3, H, W)  # decoded by the Wan VAE

        # mode II conditions on the executed action (MMSA) and on the text (cross-attention)
        moved = td.clone()
        moved["action"] = td["action"] + 1.0
        other_text = _td(text=_text(seed=9))
        for changed in (moved, other_text):
            lat = policy.imagine(changed, generator=torch.Generator().manual_seed(0))["next", "latents_imagined"]
            assert (lat - latents).abs().max() > 1e-4

    def test_known_token_cache_with_cosmos_weights(self, reference, checkpoint, tokenizer):
        """The cached sampler (known tokens attend to known tokens only) equals the uncached masked model."""
        from awp_rl.modules.sampler import euler_sample

        policy = _make_policy(reference, checkpoint, tokenizer, known_attends_known=True)
        p = policy.prepare(_td(), action=True)
        for mode in ("act", "imagine"):
            flow = policy.flow(p, mode)
            cached = policy.sample(flow, p.state, p.text, 3, torch.Generator().manual_seed(0))
            plain = euler_sample(lambda f, t: policy.velocity(f, t, p.state, p.text), flow, 3,
                                 torch.Generator().manual_seed(0))
            for name in cached:
                torch.testing.assert_close(cached[name], plain[name], rtol=1e-5, atol=1e-5)


def test_t5_encoder_output_drives_the_cross_attention(reference, checkpoint, tokenizer, tmp_path):
    """text_embedding from T5TextEncoder (a tiny 1024-wide T5 saved locally) into the policy."""
    transformers = pytest.importorskip("transformers", reason="needs the 'cosmos' extra (transformers)")
    from awp_rl.modules.text import T5TextEncoder

    vocab = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0), ("▁", -2.0)]
    vocab += [(f"▁{w}", -1.0) for w in "push the t block onto goal wipe table".split()]
    transformers.T5Tokenizer(vocab=vocab, extra_ids=0).save_pretrained(tmp_path)
    torch.manual_seed(0)
    transformers.T5EncoderModel(transformers.T5Config(vocab_size=len(vocab), d_model=TEXT_DIM, d_kv=8, num_heads=2,
                                                      num_layers=1, d_ff=32)).save_pretrained(tmp_path)
    encoder = T5TextEncoder(tmp_path)
    text = encoder.encode(["push the t block onto the goal", "wipe the table"])
    assert text.shape == (B, TEXT_LEN, TEXT_DIM)
    policy = _make_policy(reference, checkpoint, tokenizer, streams=())
    p, (x, mask) = _world_model_flow(policy, _td(text=text))
    torch.testing.assert_close(p.text, text, rtol=0, atol=0)
    with torch.no_grad():
        got = policy.velocity({"world_model": (x, mask)}, T, p.state, p.text)["world_model"]
        no_text = policy.velocity({"world_model": (x, mask)}, T, p.state, None)["world_model"]
    torch.testing.assert_close(got, _cosmos_velocity(reference, x, mask, T, policy.t_known, text), rtol=1e-5, atol=1e-5)
    assert (got - no_text).abs().max() > 1e-3


class TestLoRAOnCosmosNames:
    @pytest.mark.parametrize("targets, include_cross_attn, include_mlp",
                             [(("attention",), True, False), (("self_attn",), False, False),
                              (("attention", "mlp"), True, True)])
    def test_exactly_the_cosmos_modules_of_the_first_blocks(self, reference, checkpoint, tokenizer, targets,
                                                            include_cross_attn, include_mlp):
        from awp_rl.modules.lora import add_lora

        policy = _make_policy(reference, checkpoint, tokenizer, streams=("action",))
        p, flow = _world_model_flow(policy, _td())
        with torch.no_grad():
            before = policy.velocity({"world_model": flow}, T, p.state, p.text)["world_model"]
        names = add_lora(policy, rank=4, layers=1, targets=targets)
        expected = cosmos_lora_targets(1, include_cross_attn=include_cross_attn, include_mlp=include_mlp,
                                       prefix=WM_PREFIX)
        assert [n for n in names if n.startswith(WM_PREFIX)] == sorted(expected)
        # the action expert's own first block, and nothing of block 1 anywhere
        assert all(n.startswith(("streams.action.module.blocks.0.", WM_PREFIX)) for n in names)
        assert not any(".blocks.1." in n for n in names)
        assert not any(n.startswith(WM_PREFIX) and ".lora_" not in n and q.requires_grad
                       for n, q in policy.named_parameters())
        with torch.no_grad():  # peft's B = 0: the loaded Cosmos output is unchanged at injection
            after = policy.velocity({"world_model": flow}, T, p.state, p.text)["world_model"]
        torch.testing.assert_close(after, before, rtol=0, atol=0)

    def test_world_model_only(self, reference, checkpoint, tokenizer):
        from awp_rl.modules.lora import add_lora

        policy = _make_policy(reference, checkpoint, tokenizer, streams=("action",))
        names = add_lora(policy, rank=4, layers=2, streams=["world_model"])
        assert names == sorted(cosmos_lora_targets(2, prefix=WM_PREFIX))
