"""Size presets: ``tiny`` < 1 M parameters, ``small`` 10-40 M, ``paper`` on the meta device with the
paper's stream sizes (world model 1.96 B within 1 %, action/force 0.4 B within 10 %; ``paper_sim``:
action 0.6 B, no force). ``pytest -s`` prints the figures."""
import pytest
import torch

from awp_rl.modules import AdaWorldPolicy, ConvAutoencoderTokenizer, PixelPatchTokenizer, preset
from awp_rl.modules.config import PRESETS, Horizons, StreamConfig

PAPER_WORLD_MODEL = 1.96e9


def _policy(name, device=None, tokenizer=None):
    tokenizer = tokenizer or ConvAutoencoderTokenizer(latent_channels=16, downsample=8)  # 16 ch like Wan2.1
    return AdaWorldPolicy.from_preset(name, tokenizer=tokenizer, with_force=name != "paper_sim", device=device)


def _report(name, counts):
    print(f"\n[{name}] " + ", ".join(f"{k} {v / 1e6:,.2f} M" for k, v in counts.items()))


def test_tiny_is_under_a_million():
    policy = _policy("tiny", tokenizer=PixelPatchTokenizer(4))
    counts = policy.parameter_counts()
    _report("tiny", counts)
    streams = sum(v for k, v in counts.items() if k != "tokenizer")
    assert streams == sum(p.numel() for p in policy.streams.parameters())
    assert 1e5 < streams < 1e6


def test_small_is_10_to_40_million():
    policy = _policy("small", device="meta")
    counts = policy.parameter_counts()
    _report("small", counts)
    streams = sum(v for k, v in counts.items() if k != "tokenizer")
    assert 10e6 <= streams <= 40e6


@pytest.mark.parametrize("name", ["paper", "paper_sim"])
def test_paper_sizes_on_meta(name):
    policy = _policy(name, device="meta")
    assert all(p.is_meta for p in policy.streams.parameters())  # nothing allocated
    counts = policy.parameter_counts()
    _report(name, counts)
    assert abs(counts["world_model"] / PAPER_WORLD_MODEL - 1) < 0.01
    target = 0.4e9 if name == "paper" else 0.6e9
    assert abs(counts["action"] / target - 1) < 0.10
    if name == "paper":
        assert abs(counts["force"] / 0.4e9 - 1) < 0.10
    else:
        assert "force" not in counts and not policy.has("force")
    # the streams are joined layer by layer: one depth, one head layout
    cfgs = [policy.net(n).cfg for n in policy.stream_names()]
    assert {c.depth for c in cfgs} == {28} and {(c.num_heads, c.head_dim) for c in cfgs} == {(16, 128)}
    assert policy.net("world_model").cfg.dim == 2048


def test_paper_world_model_is_cosmos_2b():
    wm = preset("paper").world_model
    assert (wm.dim, wm.depth, wm.num_heads, wm.head_dim, wm.adaln_lora_dim, wm.text_dim) == (2048, 28, 16, 128, 256, 1024)
    assert wm.patch_size == (1, 2, 2) and wm.rope_scale == (1.0, 3.0, 3.0) and wm.in_channels == 16


@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_consistent(name):
    sizes = preset(name, latent_channels=12, action_dim=7, force_dim=6, state_dim=9)
    assert isinstance(sizes.horizons, Horizons)
    cfgs = [c for c in (sizes.world_model, sizes.action_expert, sizes.force_predictor) if c is not None]
    assert all(isinstance(c, StreamConfig) for c in cfgs)
    assert len({(c.num_heads, c.head_dim) for c in cfgs}) == 1  # MMSA needs a shared head layout
    assert len({c.depth for c in cfgs}) == 1
    assert sizes.world_model.in_channels == 12 and sizes.action_expert.in_channels == 7
    assert all(c.state_dim == 9 for c in cfgs)
    if sizes.force_predictor is not None:
        assert sizes.force_predictor.in_channels == 6
    h = sizes.horizons
    assert h.future_frames * h.frame_stride <= h.horizon


@pytest.mark.parametrize("bad, match", [
    (dict(dim=33), "dim must be even"), (dict(rope_scale=(1.0, 3.0)), "rope_scale must be three positive"),
    (dict(max_size=(4, 4)), "max_size must be three positive"), (dict(patch_size=(1, 0, 2)), "patch_size must be three"),
    (dict(out_channels=0), "out_channels must be a positive int"), (dict(max_len=0), "max_len must be a positive"),
    (dict(mlp_ratio=0.001), "MLP of at least one unit"),
])
def test_stream_configs_that_would_fail_later_are_refused(bad, match):
    """Values that built a stream which then crashed (or silently mis-sized a table) are refused by name."""
    with pytest.raises(ValueError, match=match):
        StreamConfig(**bad)
    with pytest.raises(ValueError, match="force_history must be a positive int or None, got -3"):
        Horizons(force_history=-3)


def test_conv_autoencoder_widths_not_divisible_by_8():
    """Any base width builds (its GroupNorms take the largest group count <= 8 that divides the width)."""
    for base in (6, 12, 20):
        tok = ConvAutoencoderTokenizer(latent_channels=4, downsample=4, base_channels=base)
        assert tok.encode(torch.randint(0, 256, (1, 1, 3, 16, 16), dtype=torch.uint8)).shape[2] == 4


def test_paper_horizons():
    """PushT / LIBERO settings of the paper: history 5, action horizon 20."""
    h = preset("paper").horizons
    assert (h.history, h.horizon) == (5, 20)


def test_unknown_preset_and_bad_configs_are_named():
    with pytest.raises(ValueError, match=r"unknown preset 'huge'; expected one of \('tiny'"):
        preset("huge")
    with pytest.raises(ValueError, match="StreamConfig.head_dim must be even"):
        StreamConfig(head_dim=15)
    with pytest.raises(ValueError, match="StreamConfig.depth must be a positive int, got 0"):
        StreamConfig(depth=0)
    with pytest.raises(ValueError, match="unknown StreamConfig fields"):
        StreamConfig.from_dict({"dim": 8, "width": 3})
    with pytest.raises(ValueError, match="future_frames\\*frame_stride = 12 must be <= horizon = 8"):
        Horizons(horizon=8, future_frames=3, frame_stride=4)


def test_config_round_trip_from_lists():
    cfg = preset("tiny").world_model
    d = cfg.to_dict()
    d["patch_size"], d["max_size"] = list(d["patch_size"]), list(d["max_size"])  # as from YAML / JSON
    assert StreamConfig.from_dict(d) == cfg


def test_joined_streams_must_share_heads():
    from dataclasses import replace

    from awp_rl.modules import ActionExpert, WorldModel

    sizes = preset("tiny", latent_channels=48)
    with pytest.raises(ValueError, match="must share \\(num_heads, head_dim\\)"):
        AdaWorldPolicy(WorldModel(sizes.world_model), ActionExpert(replace(sizes.action_expert, num_heads=4)),
                       tokenizer=PixelPatchTokenizer(4))
    with pytest.raises(ValueError, match="must have equal depth"):
        AdaWorldPolicy(WorldModel(sizes.world_model), ActionExpert(replace(sizes.action_expert, depth=3)),
                       tokenizer=PixelPatchTokenizer(4))
    torch.manual_seed(0)
    assert AdaWorldPolicy(WorldModel(sizes.world_model), ActionExpert(replace(sizes.action_expert, depth=3)),
                          tokenizer=PixelPatchTokenizer(4), fusion="concat").fusion == "concat"


@pytest.mark.parametrize("bad", [dict(patch_size=(1, 2.5, 2)), dict(patch_size=(1, True, 2)), dict(max_size=(0.5, 1, 1)),
                                 dict(max_size=(64.0, 64, 64)), dict(text_dim=0), dict(text_dim=8.0), dict(state_dim=0),
                                 dict(state_dim=-3), dict(state_dim=True), dict(text_pool_dim=-1),
                                 dict(timestep_scale=float("nan")), dict(timestep_scale=0.0),
                                 dict(timestep_scale=float("inf")), dict(timestep_scale=-1.0), dict(dim=True),
                                 dict(rope_scale=(1.0, float("nan"), 1.0))])
def test_stream_config_refuses_values_it_would_truncate_or_misread(bad):
    """Float patch / grid sizes were truncated silently, 0 / negative widths and a NaN / 0 timestep scale accepted."""
    from awp_rl.modules.config import StreamConfig
    field_name = next(iter(bad))
    with pytest.raises(ValueError, match=rf"StreamConfig\.{field_name} must be"):
        StreamConfig(**{**dict(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4), **bad})


def test_stream_config_still_accepts_valid_values():
    import numpy as np

    from awp_rl.modules.config import StreamConfig
    c = StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4, patch_size=[1, np.int64(2), 2],
                     max_size=(8, 8, 8), text_dim=8, state_dim=3, text_pool_dim=8, timestep_scale=1000, rope_scale=(1, 3, 3.0))
    assert c.patch_size == (1, 2, 2) and c.rope_scale == (1.0, 3.0, 3.0) and c.timestep_scale == 1000
    for name in PRESETS:
        sizes = preset(name)
        assert sizes.world_model is not None and sizes.action_expert is not None


def test_stream_config_takes_numpy_ints_as_plain_ints():
    """A numpy int for a scalar size was refused (tuples took them); it is stored as a plain int, so the
    config stays JSON-serialisable for checkpoints."""
    import json
    from dataclasses import asdict, replace

    import numpy as np

    from awp_rl.modules.config import preset

    cfg = replace(preset("tiny").world_model, dim=np.int64(64), state_dim=np.int32(2))
    assert type(cfg.dim) is int and type(cfg.state_dim) is int
    json.dumps(asdict(cfg))
