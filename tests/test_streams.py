"""Each stream alone as a TensorDictModule: default and remapped keys, output shapes, and the
inputs it actually depends on (its own tokens, state, text)."""
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from awp_rl.modules import ActionExpert, ForcePredictor, WorldModel, preset


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is faster, and the machine's cores are shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _randomise(module: torch.nn.Module, seed: int = 0) -> None:
    """Non-zero weights everywhere (adaLN-Zero outputs exactly zero at init)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)


def _inputs(prefix: str, b: int = 3, views: int = 1):
    """(x, mask, t) of a stream: the world model [B, V, T, C, h, w], sequences [B, N, F]."""
    g = torch.Generator().manual_seed(1)
    if prefix == "world_model":
        x = torch.randn(b, views, 4, 12, 4, 4, generator=g)
        mask = torch.tensor([1.0, 1.0, 0.0, 0.0]).expand(b, views, 4).clone()
    elif prefix == "action":
        x, mask = torch.randn(b, 8, 2, generator=g), torch.zeros(b, 8)
    else:
        x, mask = torch.randn(b, 10, 6, generator=g), torch.cat([torch.ones(b, 2), torch.zeros(b, 8)], 1)
    return x, mask, torch.rand(mask.shape, generator=g) * (1 - mask)


STREAMS = {"world_model": WorldModel, "action": ActionExpert, "force": ForcePredictor}


def _make(prefix: str, **cfg_overrides):
    sizes = preset("tiny", latent_channels=12, state_dim=None)
    cfg = {"world_model": sizes.world_model, "action": sizes.action_expert, "force": sizes.force_predictor}[prefix]
    return STREAMS[prefix](replace(cfg, **cfg_overrides))


@pytest.mark.parametrize("prefix", list(STREAMS))
def test_default_keys_and_shapes(prefix):
    stream = _make(prefix)
    assert isinstance(stream, TensorDictModule)
    assert set(stream.in_keys) == {(prefix, "x"), (prefix, "mask"), (prefix, "t")}
    assert stream.out_keys == [(prefix, "velocity")]
    x, mask, t = _inputs(prefix)
    td = TensorDict({(prefix, "x"): x, (prefix, "mask"): mask, (prefix, "t"): t}, batch_size=[3])
    out = stream(td)
    assert out is td and out[prefix, "velocity"].shape == x.shape


def test_world_model_multi_view_shapes():
    stream = _make("world_model")
    _randomise(stream)
    x, mask, t = _inputs("world_model", views=2)
    v = stream(TensorDict({("world_model", "x"): x, ("world_model", "mask"): mask, ("world_model", "t"): t},
                          batch_size=[3]))["world_model", "velocity"]
    assert v.shape == (3, 2, 4, 12, 4, 4)
    # views are distinguished (view embedding): the same latents in both views give different velocities
    same = x[:, :1].expand_as(x).clone()
    v_same = stream.module(same, mask, t)
    assert (v_same[:, 0] - v_same[:, 1]).abs().max() > 1e-4


@pytest.mark.parametrize("prefix", list(STREAMS))
def test_remapped_keys(prefix):
    sizes_cfg = {"state_dim": 2}
    stream_cls = STREAMS[prefix]
    base = _make(prefix, **sizes_cfg)
    in_keys = {"x": ("obs", "noisy"), "mask": "known", "t": ("obs", "time"), "state": ("robot", "q")}
    stream = stream_cls(base.cfg, in_keys=in_keys, out_keys=[("pred", "v")])
    assert set(stream.in_keys) == {("obs", "noisy"), "known", ("obs", "time"), ("robot", "q")}
    x, mask, t = _inputs(prefix)
    td = TensorDict({("obs", "noisy"): x, "known": mask, ("obs", "time"): t, ("robot", "q"): torch.randn(3, 2)},
                    batch_size=[3])
    assert stream(td)["pred", "v"].shape == x.shape
    assert (prefix, "velocity") not in td.keys(True)


@pytest.mark.parametrize("prefix", list(STREAMS))
def test_state_and_text_keys_follow_the_config(prefix):
    stream = _make(prefix, state_dim=2, text_pool_dim=16)
    assert "state" in stream.in_keys and "text_embedding" in stream.in_keys
    _randomise(stream)
    x, mask, t = _inputs(prefix)
    g = torch.Generator().manual_seed(2)
    state, text = torch.randn(3, 2, generator=g), torch.randn(3, 5, 16, generator=g)
    base = stream.module(x, mask, t, state, text)
    assert (stream.module(x, mask, t, state + 1.0, text) - base).abs().max() > 1e-4
    assert (stream.module(x, mask, t, state, text + 1.0) - base).abs().max() > 1e-4


def test_pooled_text_is_the_mean_over_the_prompt_not_its_padding():
    """The T5 encoder zeroes every position past the prompt (Cosmos' 512-token layout): the pooled text
    is the mean over the prompt's tokens, so padding a prompt to any length does not change it."""
    stream = _make("action", text_pool_dim=16)
    g = torch.Generator().manual_seed(3)
    prompt = torch.randn(2, 5, 16, generator=g)
    padded = torch.cat([prompt, torch.zeros(2, 507, 16)], dim=1)
    _, pooled = stream.module._text(prompt)
    _, pooled_padded = stream.module._text(padded)
    assert torch.allclose(pooled, prompt.mean(dim=1)) and torch.allclose(pooled_padded, pooled, atol=1e-6)


def test_world_model_text_cross_attention():
    stream = _make("world_model", text_dim=16)
    assert all(block.cross_attn is not None for block in stream.module.blocks)
    _randomise(stream)
    x, mask, t = _inputs("world_model")
    text = torch.randn(3, 5, 16)
    base = stream.module(x, mask, t, None, text)
    assert (stream.module(x, mask, t, None, text * 2) - base).abs().max() > 1e-4
    assert _make("world_model").module.blocks[0].cross_attn is None


@pytest.mark.parametrize("prefix", list(STREAMS))
def test_alone_a_stream_depends_on_its_own_tokens(prefix):
    """A stream alone attends over its own tokens: changing one target token changes the others'
    velocities (attention), and batch elements stay independent."""
    stream = _make(prefix)
    _randomise(stream)
    x, mask, t = _inputs(prefix)
    base = stream.module(x, mask, t)
    x2 = x.clone()
    if prefix == "world_model":
        x2[0, :, -1] += 1.0  # last (target) latent frame of sample 0
        other = base[0, :, 0] - stream.module(x2, mask, t)[0, :, 0]
    else:
        x2[0, -1] += 1.0  # last token of sample 0
        other = base[0, 0] - stream.module(x2, mask, t)[0, 0]
    assert other.abs().max() > 1e-5
    torch.testing.assert_close(stream.module(x2, mask, t)[1:], base[1:])


@pytest.mark.parametrize("prefix", list(STREAMS))
def test_wrong_feature_size_is_named(prefix):
    stream = _make(prefix)
    x, mask, t = _inputs(prefix)
    bad = x[..., :1] if prefix != "world_model" else x[:, :, :, :5]
    with pytest.raises(ValueError, match=r"expected \d+ (latent channels|features per token)"):
        stream.module(bad, mask, t)


def test_wrong_config_type():
    with pytest.raises(TypeError, match="StreamConfig"):
        ActionExpert({"dim": 32})


def test_streams_refuse_a_mask_or_flow_time_of_another_shape():
    """mask and t must have the token layout ([B, V, T] / [B, N]): another shape used to regroup the flow
    times silently (or fail with a bare IndexError for t [B])."""
    from awp_rl.modules.action_expert import ActionExpertNet
    from awp_rl.modules.config import StreamConfig
    from awp_rl.modules.world_model import WorldModelNet
    wm = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4, patch_size=(1, 1, 1)))
    x = torch.randn(1, 1, 2, 4, 2, 2)
    for mask, t in ((torch.ones(1, 1, 2), torch.rand(1, 1, 4)), (torch.ones(1, 1, 2), torch.rand(1, 1, 8)),
                    (torch.ones(1, 1, 3), torch.rand(1, 1, 2)), (torch.ones(1, 1, 2), torch.rand(1))):
        with pytest.raises(ValueError, match=r"WorldModelNet: mask and t must both have shape \[1, 1, 2\]"):
            wm(x, mask, t)
    assert wm(x, torch.ones(1, 1, 2), torch.rand(1, 1, 2)).shape == x.shape
    ae = ActionExpertNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=2))
    xa = torch.randn(2, 8, 2)
    for mask, t in ((torch.zeros(2, 8), torch.rand(2, 4)), (torch.zeros(2, 8), torch.rand(2)),
                    (torch.zeros(2, 4), torch.rand(2, 8))):
        with pytest.raises(ValueError, match=r"ActionExpertNet: mask and t must both have shape \[2, 8\]"):
            ae(xa, mask, t)
    assert ae(xa, torch.zeros(2, 8), torch.rand(2, 8)).shape == xa.shape


def test_world_model_refuses_mixed_frames_in_one_temporal_patch():
    """With a temporal patch pt > 1 a token spans pt latent frames: a known and a target frame (or two flow
    times) in one patch are refused; constant within each patch is accepted."""
    from awp_rl.modules.config import StreamConfig
    from awp_rl.modules.world_model import WorldModelNet
    net = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4, patch_size=(2, 2, 2)))
    x = torch.randn(1, 1, 4, 4, 4, 4)
    with pytest.raises(ValueError, match=r"temporal patch size 2, mask must be constant"):
        net(x, torch.tensor([[[1, 0, 0, 0]]]), torch.tensor([[[0.0, 0.7, 0.7, 0.7]]]))
    with pytest.raises(ValueError, match=r"temporal patch size 2, t must be constant"):
        net(x, torch.zeros(1, 1, 4), torch.tensor([[[0.3, 0.7, 0.7, 0.7]]]))
    out = net(x, torch.tensor([[[1, 1, 0, 0]]]), torch.tensor([[[0.0, 0.0, 0.7, 0.7]]]))
    assert out.shape == x.shape
