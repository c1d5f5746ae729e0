"""Cosmos-Predict2 compatibility: key maps, checkpoint loading, the Wan2.1 VAE tokenizer, and
WorldModelNet against diffusers' CosmosTransformer3DModel at tiny random-init configs.

The checks against diffusers are skipped (with the reason) without the 'cosmos' extra; the key
maps, the 2B preset's counts and the missing-extra errors are checked either way."""
from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F

from awp_rl.modules import cosmos
from awp_rl.modules.cosmos import (
    cosmos_2b_config,
    cosmos_lora_targets,
    diffusers_config,
    diffusers_to_ours,
    load_cosmos_checkpoint,
    nvidia_to_ours,
    ours_to_diffusers,
    ours_to_nvidia,
)
from awp_rl.modules.wan_vae import WAN21_LATENT_MEAN, WAN21_LATENT_STD, WanVAETokenizer

try:
    import diffusers
    import safetensors.torch as safetensors_torch
except ImportError:  # the 'cosmos' extra is not installed
    diffusers = safetensors_torch = None
needs_cosmos = pytest.mark.skipif(diffusers is None, reason="needs the 'cosmos' extra (diffusers, safetensors)")

TINY_VAE = {"base_dim": 16, "num_res_blocks": 1}


def _make_diffusers(seed: int = 0, **overrides):
    """A tiny random-init CosmosTransformer3DModel (with non-trivial norm weights)."""
    kwargs = dict(in_channels=17, out_channels=16, num_attention_heads=2, attention_head_dim=24, num_layers=2,
                  mlp_ratio=4.0, text_embed_dim=16, adaln_lora_dim=8, max_size=(8, 16, 16), patch_size=(1, 2, 2),
                  rope_scale=(1.0, 3.0, 3.0), concat_padding_mask=True, extra_pos_embed_type=None)
    kwargs.update(overrides)
    torch.manual_seed(seed)
    model = diffusers.CosmosTransformer3DModel(**kwargs).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight") or ".norm_q." in name or ".norm_k." in name:
                p.copy_(1.0 + 0.2 * torch.randn_like(p))
    for m in model.modules():  # diffusers' QK RMSNorm eps is 1e-5, Cosmos' 1e-6
        if hasattr(m, "norm_q"):
            m.norm_q.eps = 1e-6
            m.norm_k.eps = 1e-6
    return model


def _stream_config(c, **extra):
    """Our StreamConfig of a diffusers CosmosTransformer3DModel config (``extra``: AWP-only fields)."""
    from awp_rl.modules.config import StreamConfig

    return StreamConfig(dim=c.num_attention_heads * c.attention_head_dim, depth=c.num_layers,
                        num_heads=c.num_attention_heads, head_dim=c.attention_head_dim, mlp_ratio=c.mlp_ratio,
                        adaln_lora_dim=c.adaln_lora_dim, in_channels=c.in_channels - 1, out_channels=c.out_channels,
                        patch_size=tuple(c.patch_size), rope_scale=tuple(c.rope_scale),
                        max_size=tuple(m // p for m, p in zip(c.max_size, c.patch_size)), text_dim=c.text_embed_dim,
                        concat_padding_mask=True, qk_norm_eps=1e-6, **extra)


def _random_cosmos_state(depth: int = 2, dim: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    """Every Cosmos-Predict2 parameter name (ours) with a random tensor."""
    g = torch.Generator().manual_seed(seed)
    names = ["x_embedder.proj.1.weight", "t_embedder.1.linear_1.weight", "t_embedder.1.linear_2.weight",
             "t_embedding_norm.weight", "final_layer.linear.weight", "final_layer.adaln_modulation.1.weight",
             "final_layer.adaln_modulation.2.weight"]
    for i in range(depth):
        for attn in ("self_attn", "cross_attn"):
            names += [f"blocks.{i}.{attn}.{p}.weight" for p in ("q_proj", "k_proj", "v_proj", "output_proj",
                                                                  "q_norm", "k_norm")]
        names += [f"blocks.{i}.mlp.layer1.weight", f"blocks.{i}.mlp.layer2.weight"]
        names += [f"blocks.{i}.adaln_modulation_{s}.{j}.weight" for s in ("self_attn", "cross_attn", "mlp")
                  for j in (1, 2)]
    return {n: torch.randn(dim, dim, generator=g) for n in names}


@pytest.fixture
def _no_torchvision(monkeypatch):
    """Stand in for ``torchvision.transforms`` inside diffusers' transformer_cosmos (nearest resize)."""
    from diffusers.models.transformers import transformer_cosmos

    def resize(x, size, interpolation=None):
        return F.interpolate(x, size=tuple(size), mode="nearest")

    stub = SimpleNamespace(functional=SimpleNamespace(resize=resize),
                           InterpolationMode=SimpleNamespace(NEAREST="nearest"))
    monkeypatch.setattr(transformer_cosmos, "transforms", stub, raising=False)


class TestKeyMaps:
    def test_round_trip_ours_nvidia_diffusers(self):
        ours = _random_cosmos_state()
        nvidia = ours_to_nvidia(ours)
        assert all(k.startswith("net.") for k in nvidia)
        dif = ours_to_diffusers(nvidia_to_ours(nvidia))
        back = diffusers_to_ours(dif)
        assert list(back) == list(ours)
        assert all(back[k] is ours[k] for k in ours)  # renamed only, never copied or reshaped
        assert ours_to_nvidia(back) == nvidia

    @needs_cosmos
    def test_covers_every_diffusers_parameter(self):
        model = _make_diffusers(num_layers=2)
        dif_names = set(model.state_dict())
        ours = set(_random_cosmos_state(depth=2))
        assert set(ours_to_diffusers(dict.fromkeys(ours))) == dif_names
        assert set(diffusers_to_ours(dict.fromkeys(dif_names))) == ours

    def test_nvidia_extras_dropped_and_ema_selected(self):
        sd = {"net.blocks.0.mlp.layer1.weight": 1, "net_ema.blocks.0.mlp.layer1.weight": 2,
              "net.pos_embedder.seq": 3, "net.pos_embedder.dim_spatial_range": 4, "net.accum_iteration": 5,
              "net.blocks.0.self_attn.attn_op._extra_state": 6, "logvar.0.freqs": 7}
        assert nvidia_to_ours(sd) == {"blocks.0.mlp.layer1.weight": 1}
        assert nvidia_to_ours(sd, ema=True) == {"blocks.0.mlp.layer1.weight": 2}
        with pytest.raises(KeyError, match="ema=True"):
            nvidia_to_ours({"net_ema.t_embedding_norm.weight": 0})

    def test_awp_additions_pass_through(self):
        sd = {"cond_embedder.state_mlp.0.weight": 0, "view_embed": 1, "t_embedding_norm.weight": 2}
        dif = ours_to_diffusers(sd)
        assert dif == {"cond_embedder.state_mlp.0.weight": 0, "view_embed": 1, "time_embed.norm.weight": 2}
        assert diffusers_to_ours(dif) == sd

    def test_lora_targets(self):
        names = cosmos_lora_targets(4)
        assert len(names) == 4 * 2 * 4
        assert names[0] == "blocks.0.self_attn.q_proj" and names[-1] == "blocks.3.cross_attn.output_proj"
        with_mlp = cosmos_lora_targets(2, include_mlp=True, prefix="world_model.")
        assert "world_model.blocks.1.mlp.layer2" in with_mlp and len(with_mlp) == 2 * 10
        assert cosmos_lora_targets(3, include_cross_attn=False) == [
            f"blocks.{i}.self_attn.{p}" for i in range(3) for p in ("q_proj", "k_proj", "v_proj", "output_proj")]
        with pytest.raises(ValueError, match="num_layers must be an int >= 0, got -1"):
            cosmos_lora_targets(-1)
        assert cosmos_lora_targets(2, depth=2) == cosmos_lora_targets(2)
        with pytest.raises(ValueError, match="num_layers=3 exceeds the model's 2 blocks"):  # not silently fewer
            cosmos_lora_targets(3, depth=2)

    @pytest.mark.parametrize("include_cross_attn, include_mlp", [(True, False), (False, False), (True, True)])
    def test_lora_targets_are_exactly_the_attention_linears_of_the_first_blocks(self, include_cross_attn,
                                                                                 include_mlp):
        """Checked against the modules of a Cosmos-configured WorldModelNet (tiny), not against the name list."""
        from awp_rl.modules.config import StreamConfig
        from awp_rl.modules.world_model import WorldModelNet

        net = WorldModelNet(StreamConfig(dim=48, depth=3, num_heads=2, head_dim=24, adaln_lora_dim=8,
                                         in_channels=16, text_dim=32, state_dim=2, text_pool_dim=32))
        k = 2
        wanted = {"self_attn"} | ({"cross_attn"} if include_cross_attn else set()) | ({"mlp"} if include_mlp else set())
        expected = [name for name, m in net.named_modules() if isinstance(m, torch.nn.Linear)
                    and name.startswith("blocks.") and int(name.split(".")[1]) < k and name.split(".")[2] in wanted]
        got = cosmos_lora_targets(k, include_cross_attn=include_cross_attn, include_mlp=include_mlp)
        assert sorted(got) == sorted(expected) and len(got) == len(set(got))
        assert len(got) == k * (4 + 4 * include_cross_attn + 2 * include_mlp)
        modules = dict(net.named_modules())
        assert all(isinstance(modules[n], torch.nn.Linear) for n in got)


class TestConfig:
    def test_2b_config_matches_preset_and_diffusers(self):
        from awp_rl.modules.config import cosmos_2b_world_model

        cfg = cosmos_2b_config()
        preset = cosmos_2b_world_model()
        for name in cosmos.COSMOS_2B:
            assert getattr(preset, name) == getattr(cfg, name), name
        dif = diffusers_config(cfg)
        # the published diffusers conversion config of Cosmos-2.0-Diffusion-2B-Video2World
        expected = dict(in_channels=17, out_channels=16, num_attention_heads=16, attention_head_dim=128,
                        num_layers=28, mlp_ratio=4.0, text_embed_dim=1024, adaln_lora_dim=256,
                        max_size=(128, 240, 240), patch_size=(1, 2, 2), rope_scale=(1.0, 3.0, 3.0),
                        concat_padding_mask=True, extra_pos_embed_type=None)
        assert dif == expected

    def test_2b_parameter_count_on_meta(self):
        from awp_rl.modules.world_model import WorldModelNet

        with torch.device("meta"):
            net = WorldModelNet(cosmos_2b_config())
        cosmos_params = sum(p.numel() for n, p in net.named_parameters() if not n.startswith(cosmos.AWP_ADDITIONS))
        assert cosmos_params == cosmos.COSMOS_2B_PARAMETERS
        assert net.x_embedder.proj[1].weight.shape == (2048, 72)

    @needs_cosmos
    def test_2b_count_equals_diffusers_on_meta(self):
        """The published figure is also diffusers' CosmosTransformer3DModel at the 2B config."""
        with torch.device("meta"):
            ref = diffusers.CosmosTransformer3DModel(**diffusers_config(cosmos_2b_config()))
        assert sum(p.numel() for p in ref.parameters()) == cosmos.COSMOS_2B_PARAMETERS

    @pytest.mark.parametrize("name", ["paper", "paper_sim"])
    def test_paper_preset_counts(self, name, capsys):
        """``paper`` on meta: world model = Cosmos 2B + the AWP additions (view embeddings, state and
        pooled-text MLPs), each counted from its shape here; the figures are printed."""
        from awp_rl.modules import AdaWorldPolicy, ConvAutoencoderTokenizer

        state_dim, d, text, views = 2, 2048, 1024, 4
        with torch.device("meta"):  # the paper's tokenizer is the Wan2.1 VAE (any 16-channel one would do)
            tokenizer = WanVAETokenizer() if diffusers is not None else ConvAutoencoderTokenizer(latent_channels=16)
        policy = AdaWorldPolicy.from_preset(name, tokenizer=tokenizer, state_dim=state_dim,
                                            with_force=name == "paper", device="meta")
        wm_net = policy.net("world_model")
        assert all(p.is_meta for p in policy.parameters())
        linear = lambda i, o: i * o + o  # noqa: E731 - conditioning MLPs have biases
        additions = {"view_embed": views * d,
                     "cond_embedder.state_mlp": linear(state_dim, d) + linear(d, d),
                     "cond_embedder.text_mlp": linear(text, d) + linear(d, d)}
        got = {k: sum(p.numel() for n, p in wm_net.named_parameters() if n.startswith(k)) for k in additions}
        assert got == additions
        counts = policy.parameter_counts()
        assert counts["world_model"] == cosmos.COSMOS_2B_PARAMETERS + sum(additions.values()) == 1_966_919_680
        if name == "paper":  # 0.4 B action expert and force predictor
            assert 0.39e9 < counts["action"] < 0.41e9 and 0.39e9 < counts["force"] < 0.41e9
        else:  # simulation: 0.6 B action expert, no force stream
            assert 0.59e9 < counts["action"] < 0.61e9 and "force" not in counts
        with capsys.disabled():
            print(f"\n{name} world model: {counts['world_model']:,} = Cosmos-Predict2-2B "
                  f"{cosmos.COSMOS_2B_PARAMETERS:,} + AWP additions {sum(additions.values()):,} {additions}")
            print(f"{name} parameter counts:", {k: f"{v:,}" for k, v in counts.items()})


@needs_cosmos
class TestLoad:
    def _net(self, text_dim=16):
        from awp_rl.modules.config import StreamConfig
        from awp_rl.modules.world_model import WorldModelNet

        cfg = StreamConfig(dim=48, depth=2, num_heads=2, head_dim=24, adaln_lora_dim=8, in_channels=16,
                           out_channels=16, text_dim=text_dim, state_dim=3, rope_scale=(1.0, 3.0, 3.0),
                           max_size=(8, 8, 8))
        return WorldModelNet(cfg)

    def _assert_loaded(self, net, ref_ours):
        own = net.state_dict()
        for k, v in ref_ours.items():
            assert torch.equal(own[k], v), k

    def test_nvidia_pt_nested(self, tmp_path):
        net, ref = self._net(), diffusers_to_ours(_make_diffusers(seed=1).state_dict())
        sd = {"model": {**ours_to_nvidia(ref), "net.pos_embedder.seq": torch.arange(4.0),
                        **ours_to_nvidia({k: torch.zeros_like(v) for k, v in ref.items()}, prefix="net_ema.")}}
        torch.save(sd, tmp_path / "model.pt")
        result = load_cosmos_checkpoint(net, tmp_path / "model.pt")
        assert result.format == "nvidia" and not result.unexpected
        assert all(k.startswith(cosmos.AWP_ADDITIONS) for k in result.missing) and result.missing
        self._assert_loaded(net, ref)

    def test_diffusers_folder_sharded(self, tmp_path):
        net, model = self._net(), _make_diffusers(seed=2)
        folder = tmp_path / "pipe" / "transformer"
        model.save_pretrained(folder, max_shard_size="20KB")
        assert list(folder.glob("*.index.json")), "expected a sharded checkpoint"
        result = load_cosmos_checkpoint(net, tmp_path / "pipe")
        assert result.format == "diffusers"
        self._assert_loaded(net, diffusers_to_ours(model.state_dict()))

    def test_diffusers_folder_with_an_fp16_variant_reads_one_set_of_weights(self, tmp_path, monkeypatch):
        """diffusers saves ``*.fp16.safetensors`` beside the full-precision files: the loader reads the
        plain ones (or ``variant="fp16"``), never both; a folder of variants only names them."""
        net, model = self._net(), _make_diffusers(seed=2)
        model.save_pretrained(tmp_path)
        other = _make_diffusers(seed=3).to(torch.float16)
        other.save_pretrained(tmp_path, variant="fp16")
        read = []
        real = cosmos._load_safetensors
        monkeypatch.setattr(cosmos, "_load_safetensors", lambda f: read.append(f.name) or real(f))
        load_cosmos_checkpoint(net, tmp_path)
        assert read == ["diffusion_pytorch_model.safetensors"]
        self._assert_loaded(net, diffusers_to_ours(model.state_dict()))
        read.clear()
        load_cosmos_checkpoint(net, tmp_path, variant="fp16")
        assert read == ["diffusion_pytorch_model.fp16.safetensors"]
        self._assert_loaded(net, {k: v.to(torch.float32) for k, v in diffusers_to_ours(other.state_dict()).items()})
        (tmp_path / "diffusion_pytorch_model.safetensors").rename(tmp_path / "diffusion_pytorch_model.bf16.safetensors")
        with pytest.raises(FileNotFoundError, match=r"variants there: \['bf16', 'fp16'\]"):
            load_cosmos_checkpoint(net, tmp_path)

    def test_diffusers_config_mismatch_is_reported(self, tmp_path):
        model = _make_diffusers(seed=2, rope_scale=(1.0, 2.0, 2.0))  # same shapes, other RoPE
        model.save_pretrained(tmp_path)
        with pytest.raises(RuntimeError, match=r"rope_scale: \(1\.0, 2\.0, 2\.0\) vs \(1\.0, 3\.0, 3\.0\)"):
            load_cosmos_checkpoint(self._net(), tmp_path)
        # strict=False loads the weights, but says so and reports it (it was silent: the net's own RoPE ran)
        with pytest.warns(UserWarning, match=r"(?s)config\.json differs.*rope_scale: \(1\.0, 2\.0, 2\.0\) vs"):
            result = load_cosmos_checkpoint(self._net(), tmp_path, strict=False)
        assert result.config_mismatch == ["rope_scale: (1.0, 2.0, 2.0) vs (1.0, 3.0, 3.0)"] and result.loaded

    def test_strict_lists_missing_and_unexpected(self, tmp_path):
        net = self._net()
        ref = diffusers_to_ours(_make_diffusers(seed=3).state_dict())
        ref.pop("blocks.1.mlp.layer2.weight")
        ref["blocks.0.extra.weight"] = torch.zeros(1)
        safetensors_torch.save_file(ref, str(tmp_path / "w.safetensors"))
        expected = r"(?s)missing.*blocks\.1\.mlp\.layer2\.weight.*unexpected.*blocks\.0\.extra"
        with pytest.raises(RuntimeError, match=expected):
            load_cosmos_checkpoint(net, tmp_path / "w.safetensors")
        result = load_cosmos_checkpoint(net, tmp_path / "w.safetensors", strict=False)
        assert "blocks.1.mlp.layer2.weight" in result.missing and result.unexpected == ["blocks.0.extra.weight"]

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
    def test_file_round_trip_is_bit_identical(self, tmp_path, dtype):
        """ours -> NVIDIA .pt -> diffusers safetensors folder -> ours, through real files and the loader."""
        import json

        src, dst = self._net().to(dtype), self._net().to(dtype)
        g = torch.Generator().manual_seed(7)
        with torch.no_grad():  # every weight random, the AWP additions included
            for p in src.parameters():
                p.copy_(torch.randn(p.shape, generator=g).to(dtype))
        torch.save({"model": ours_to_nvidia(src.state_dict())}, tmp_path / "nvidia.pt")
        nvidia = torch.load(tmp_path / "nvidia.pt", weights_only=True)["model"]
        folder = tmp_path / "pipe" / "transformer"
        folder.mkdir(parents=True)
        safetensors_torch.save_file({k: v.contiguous() for k, v in ours_to_diffusers(nvidia_to_ours(nvidia)).items()},
                                    str(folder / "diffusion_pytorch_model.safetensors"))
        (folder / "config.json").write_text(json.dumps(diffusers_config(src.cfg)))
        result = load_cosmos_checkpoint(dst, tmp_path / "pipe")
        assert result.format == "diffusers" and not result.missing and not result.unexpected
        theirs = dst.state_dict()
        for k, v in src.state_dict().items():
            assert theirs[k].dtype == v.dtype and torch.equal(theirs[k], v), k


class TestWithoutExtra:
    def test_entry_points_name_the_extra(self, monkeypatch, tmp_path):
        from awp_rl.modules.config import StreamConfig
        from awp_rl.modules.world_model import WorldModelNet

        for module in ("diffusers", "safetensors", "safetensors.torch"):
            monkeypatch.setitem(sys.modules, module, None)  # import -> ImportError
        with pytest.raises(ImportError, match=r"'diffusers' for the Wan2.1 VAE tokenizer.*awp_rl\[cosmos\]"):
            WanVAETokenizer(config={"base_dim": 16})
        net = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=16))
        (tmp_path / "w.safetensors").write_bytes(b"")
        with pytest.raises(ImportError, match=r"'safetensors' for loading Cosmos.*awp_rl\[cosmos\]"):
            load_cosmos_checkpoint(net, tmp_path / "w.safetensors")
        # NVIDIA .pt checkpoints and the key maps need no extra
        torch.save(ours_to_nvidia(net.state_dict()), tmp_path / "w.pt")
        assert load_cosmos_checkpoint(net, tmp_path / "w.pt").format == "nvidia"


@needs_cosmos
class TestWanVAETokenizer:
    def test_make_tokenizer_passes_freeze_and_refuses_unknown_options(self):
        """``make_tokenizer`` hands every option to the Wan VAE (``freeze`` was dropped) and names an
        unknown one instead of ignoring it."""
        from awp_rl.modules.tokenizers import make_tokenizer

        tok = make_tokenizer({"kind": "wan_vae", "config": TINY_VAE, "freeze": False})
        assert any(p.requires_grad for p in tok.vae.parameters())
        with pytest.raises(ValueError, match=r"unknown option\(s\) \['temporal_padding'\]"):
            make_tokenizer({"kind": "wan_vae", "config": TINY_VAE, "temporal_padding": "truncate"})

    def test_a_frozen_vae_stays_in_eval_mode_inside_a_training_model(self):
        """A parent's ``.train()`` leaves a frozen VAE in eval mode (its dropout, if any, stays off);
        an unfrozen one follows the parent."""
        frozen, trained = WanVAETokenizer(config=TINY_VAE), WanVAETokenizer(config=TINY_VAE, freeze=False)
        torch.nn.ModuleList([frozen, trained]).train()
        assert frozen.training and not frozen.vae.training and trained.vae.training

    @pytest.mark.parametrize("future_frames", [2, 4, 5])
    def test_policy_imagines_as_many_future_latents_as_training_encodes(self, future_frames):
        """Mode II sampling makes the latent frames the tokenizer encodes from ``future_frames`` real
        frames (its temporal padding: 2 and 4 frames give 2 latents, not the truncating 1), so the
        imagination and the AdaOL discrepancy compare like with like."""
        from tensordict import TensorDict

        from awp_rl.modules import AdaWorldPolicy
        from awp_rl.modules.config import Horizons

        torch.manual_seed(0)
        tok = WanVAETokenizer(config=TINY_VAE)
        h = Horizons(history=1, horizon=8, future_frames=future_frames, frame_stride=1)
        policy = AdaWorldPolicy.from_preset("tiny", tokenizer=tok, horizons=h, num_steps=1)
        g = torch.Generator().manual_seed(0)
        td = TensorDict({"pixels": torch.randint(0, 256, (1, 1, 3, 16, 16), dtype=torch.uint8, generator=g),
                         ("next", "pixels"): torch.randint(0, 256, (1, future_frames, 3, 16, 16), dtype=torch.uint8,
                                                           generator=g),
                         "state": torch.randn(1, 1, 2), "action": torch.randn(1, 8, 2)}, batch_size=[1])
        with torch.no_grad():
            real = policy.encode(td, future=True)
            imagined = policy.imagine(td.clone())["next", "latents_imagined"]
        assert real.shape[2] == tok.latent_frames(future_frames) == 2
        assert imagined.shape == real.shape

    def test_encode_decode_shapes_and_normalisation(self):
        torch.manual_seed(0)
        tok = WanVAETokenizer(config=TINY_VAE)
        assert (tok.latent_channels, tok.spatial_factor, tok.temporal_factor) == (16, 8, 4)
        assert tuple(tok.vae.config.latents_mean) == WAN21_LATENT_MEAN
        assert tuple(tok.vae.config.latents_std) == WAN21_LATENT_STD
        pixels = torch.randint(0, 256, (1, 5, 3, 16, 24), dtype=torch.uint8)
        with torch.no_grad():
            z = tok.encode(pixels)
            assert z.shape == (1, 2, 16, 2, 3)
            # normalisation: z = (mu - mean) / std with mu the posterior mean of the [-1, 1] video
            x = pixels.permute(0, 2, 1, 3, 4).float() / 127.5 - 1.0
            mu = tok.vae.encode(x).latent_dist.mode()
            mean = torch.tensor(WAN21_LATENT_MEAN).view(1, 16, 1, 1, 1)
            std = torch.tensor(WAN21_LATENT_STD).view(1, 16, 1, 1, 1)
            torch.testing.assert_close(z, ((mu - mean) / std).permute(0, 2, 1, 3, 4), rtol=1e-5, atol=1e-5)
            # float [0, 1] input is the same video as uint8 / 255
            torch.testing.assert_close(tok.encode(pixels.float() / 255.0), z)
            out = tok.decode(z)
            assert out.shape == (1, 5, 3, 16, 24)
            assert out.min() >= 0.0 and out.max() <= 1.0
            ref = tok.vae.decode(z.permute(0, 2, 1, 3, 4) * std + mean).sample
            torch.testing.assert_close(out, ((ref + 1) / 2).clamp(0, 1).permute(0, 2, 1, 3, 4))

    def test_latents_are_normalised_with_the_vae_configs_statistics(self):
        """A VAE whose config holds other latents_mean / latents_std (a fine-tuned one) was normalised
        with Wan2.1's constants all the same."""
        torch.manual_seed(0)
        mean, std = [0.5 * i for i in range(16)], [1.0 + 0.1 * i for i in range(16)]
        tok = WanVAETokenizer(config={**TINY_VAE, "latents_mean": mean, "latents_std": std})
        pixels = torch.randint(0, 256, (1, 5, 3, 16, 16), dtype=torch.uint8)
        with torch.no_grad():
            mu = tok.vae.encode(pixels.permute(0, 2, 1, 3, 4).float() / 127.5 - 1.0).latent_dist.mode()
            want = (mu - torch.tensor(mean).view(1, 16, 1, 1, 1)) / torch.tensor(std).view(1, 16, 1, 1, 1)
            torch.testing.assert_close(tok.encode(pixels), want.permute(0, 2, 1, 3, 4), rtol=1e-5, atol=1e-5)
        with pytest.raises(ValueError, match="latents_mean holds 3 values, expected 16"):
            WanVAETokenizer(config={**TINY_VAE, "latents_mean": [0.0, 0.0, 0.0]})

    def test_lengths_not_one_plus_4k(self):
        torch.manual_seed(0)
        vae = diffusers.AutoencoderKLWan(**TINY_VAE)
        pixels = torch.rand(1, 3, 3, 8, 8)
        with torch.no_grad():
            rep = WanVAETokenizer(vae=vae)
            z = rep.encode(pixels)  # 3 frames -> padded to 5 by repeating the last one
            assert z.shape[1] == rep.latent_frames(3) == 2
            padded = torch.cat([pixels, pixels[:, -1:].expand(-1, 2, -1, -1, -1)], dim=1)
            torch.testing.assert_close(z, rep.encode(padded))
            assert rep.decode(z, num_frames=3).shape[1] == 3
            trunc = WanVAETokenizer(vae=vae, temporal_pad="truncate")
            assert trunc.encode(pixels).shape[1] == trunc.latent_frames(3) == 1
        assert rep.latent_shape(9, 16, 24) == (3, 16, 2, 3) and rep.pixel_frames(3) == 9

    def test_config_rebuilds_the_architecture(self):
        from awp_rl.modules.tokenizers import make_tokenizer

        tok = WanVAETokenizer(config=TINY_VAE)
        twin = make_tokenizer(tok.config())
        assert isinstance(twin, WanVAETokenizer)
        twin.load_state_dict(tok.state_dict())  # strict: same architecture, same parameter names
        assert torch.equal(twin.vae.decoder.conv_out.weight, tok.vae.decoder.conv_out.weight)
        assert twin.config() == tok.config()

    def test_rejects_bad_input(self):
        tok = WanVAETokenizer(config=TINY_VAE)
        with pytest.raises(ValueError, match="divisible by 8"):
            tok.encode(torch.rand(1, 1, 3, 12, 16))
        with pytest.raises(ValueError, match=r"\[B, T, 3, H, W\]"):
            tok.encode(torch.rand(1, 3, 16, 16))
        with pytest.raises(ValueError, match="Wan2.1-shaped"):
            WanVAETokenizer(config={**TINY_VAE, "z_dim": 8})


# (diffusers kwargs, B, T, H, W, condition frames, nonzero padding mask)
PARITY_CASES = {
    "base": (dict(), 2, 3, 4, 6, 1, False),
    "two_cond_frames_asym_rope": (dict(num_attention_heads=4, attention_head_dim=16, num_layers=3,
                                       rope_scale=(0.8, 2.0, 3.0)), 1, 4, 6, 4, 2, False),
    "padding_mask_wide_heads": (dict(attention_head_dim=32, rope_scale=(2.0, 1.0, 4.0), text_embed_dim=8,
                                     mlp_ratio=2.0), 2, 2, 8, 2, 1, True),
}


@needs_cosmos
@pytest.mark.usefixtures("_no_torchvision")
@pytest.mark.parametrize("case", list(PARITY_CASES))
def test_world_model_matches_diffusers(case):
    from awp_rl.modules.world_model import WorldModelNet

    overrides, b, tt, h, w, n_cond, use_padding = PARITY_CASES[case]
    ref = _make_diffusers(seed=4, **overrides)
    c = ref.config
    cfg = _stream_config(c)
    assert diffusers_config(cfg) == {k: (tuple(v) if isinstance(v, list) else v)
                                      for k, v in c.items() if k in diffusers_config(cfg)}
    net = WorldModelNet(cfg).eval()
    result = net.load_state_dict(diffusers_to_ours(ref.state_dict()), strict=False)
    assert not result.unexpected_keys
    assert all(k.startswith(cosmos.AWP_ADDITIONS) for k in result.missing_keys)

    g = torch.Generator().manual_seed(5)
    x = torch.randn(b, 16, tt, h, w, generator=g)
    cond = torch.zeros(b, tt)
    cond[:, :n_cond] = 1.0
    t = torch.rand(b, tt, generator=g) * (1 - cond) + 1e-4 * cond  # per-frame flow time
    text = torch.randn(b, 5, c.text_embed_dim, generator=g)
    padding = (torch.rand(1, 1, 8 * h, 8 * w, generator=g) > 0.5).float() if use_padding else torch.zeros(1, 1, h, w)
    with torch.no_grad():
        expected = ref(hidden_states=x, timestep=t[:, None, :, None, None], encoder_hidden_states=text, fps=None,
                       condition_mask=cond[:, None, :, None, None].expand(b, 1, tt, h, w), padding_mask=padding,
                       return_dict=False)[0]
        got = net.forward_video(x, t, condition_mask_B_T=cond, crossattn_emb=text, padding_mask=padding)
    assert got.shape == expected.shape == (b, 16, tt, h, w)
    diff = (got - expected).abs().max().item()
    print(f"{case}: max |diff| = {diff:.3e}")
    assert diff <= 1e-5, f"{case}: max |diff| {diff:.3e}"


def test_strict_false_reports_and_warns_about_shape_mismatches(tmp_path):
    """strict=False skips a weight of another shape: the result lists it (shape_mismatch) and a UserWarning says so."""
    from awp_rl.modules.config import StreamConfig
    from awp_rl.modules.world_model import WorldModelNet
    src = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4))
    f = tmp_path / "w.pt"
    torch.save({"model": ours_to_nvidia(src.state_dict())}, f)
    net = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=8))
    with pytest.warns(UserWarning, match=r"(?s)2 weight\(s\) of another shape.*x_embedder\.proj\.1\.weight"):
        result = load_cosmos_checkpoint(net, f, strict=False)
    assert sorted(result.shape_mismatch) == ["final_layer.linear.weight", "x_embedder.proj.1.weight"]
    assert not set(result.shape_mismatch) & set(result.loaded)
    same = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_cosmos_checkpoint(same, f, strict=False).shape_mismatch == []


def test_assign_on_meta_refuses_parameters_left_on_meta(tmp_path):
    """A meta-built net loaded with assign=True: the AWP additions a Cosmos checkpoint lacks would stay on meta;
    refused, naming them. With every weight in the checkpoint, nothing is left on meta and it loads."""
    from awp_rl.modules.config import StreamConfig
    from awp_rl.modules.cosmos import AWP_ADDITIONS
    from awp_rl.modules.world_model import WorldModelNet
    cfg = StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4, state_dim=3, text_dim=8)
    src = WorldModelNet(cfg)
    f = tmp_path / "cosmos.pt"
    torch.save({"model": ours_to_nvidia({k: v for k, v in src.state_dict().items() if not k.startswith(AWP_ADDITIONS)})}, f)
    with torch.device("meta"):
        net = WorldModelNet(cfg)
    with pytest.raises(RuntimeError, match=r"(?s)still on the meta device.*initialise.*cond_embedder\.state_mlp"):
        load_cosmos_checkpoint(net, f, assign=True)
    full = tmp_path / "full.pt"
    torch.save({"model": ours_to_nvidia(src.state_dict())}, full)
    with torch.device("meta"):
        net = WorldModelNet(cfg)
    load_cosmos_checkpoint(net, full, assign=True)
    assert not any(p.is_meta for p in net.parameters())
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), src.state_dict().values()))
