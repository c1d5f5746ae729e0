"""DiT building blocks: RoPE is a rotation with the relative-position property (1-D and 3-D),
adaLN-Zero makes every block an identity at init, attention has per-head QK-RMSNorm."""
import pytest
import torch

from awp_rl.modules import ActionExpertNet, ForcePredictorNet, WorldModelNet, preset
from awp_rl.modules.blocks import Attention
from awp_rl.modules.rope import apply_rope, rope_1d, rope_3d


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is faster, and the machine's cores are shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, idx) -> torch.Tensor:
    """Rotate vectors x [n, hd] by the RoPE angles of token positions ``idx`` of a table."""
    return apply_rope(x[None, None], cos[idx], sin[idx])[0, 0]


class TestRope:
    @pytest.mark.parametrize("kind", ["1d", "3d"])
    def test_norm_preserving(self, kind):
        hd = 24
        cos, sin = rope_1d(50, hd) if kind == "1d" else rope_3d(3, 4, 5, hd, ratios=(1.0, 3.0, 3.0))
        x = torch.randn(2, 3, cos.shape[0], hd, generator=torch.Generator().manual_seed(0))
        y = apply_rope(x, cos, sin)
        torch.testing.assert_close(y.norm(dim=-1), x.norm(dim=-1))
        assert (y - x).abs().max() > 0.1  # a real rotation, not the identity

    def test_position_zero_is_identity(self):
        cos, sin = rope_1d(4, 16)
        x = torch.randn(1, 1, 1, 16)
        torch.testing.assert_close(apply_rope(x, cos[:1], sin[:1]), x)

    def test_1d_relative_position(self):
        """<R(m) q, R(n) k> depends only on m - n."""
        g = torch.Generator().manual_seed(1)
        q, k = torch.randn(1, 32, generator=g), torch.randn(1, 32, generator=g)
        cos, sin = rope_1d(64, 32)
        dot = lambda m, n: (_rotate(q, cos, sin, [m]) * _rotate(k, cos, sin, [n])).sum()  # noqa: E731
        for m, n in [(0, 3), (5, 1), (10, 10)]:
            for shift in (1, 7, 40):
                torch.testing.assert_close(dot(m + shift, n + shift), dot(m, n), atol=1e-4, rtol=1e-4)
        assert abs(dot(0, 3) - dot(0, 4)) > 1e-3  # ... and it does depend on m - n

    def test_1d_offset(self):
        cos, sin = rope_1d(10, 16)
        cos_o, sin_o = rope_1d(4, 16, offset=6)
        torch.testing.assert_close(cos_o, cos[6:]), torch.testing.assert_close(sin_o, sin[6:])

    def test_3d_relative_position(self):
        """Shifting both tokens by the same (dt, dh, dw) leaves their rotated dot product unchanged."""
        t, h, w, hd = 4, 5, 6, 48
        cos, sin = rope_3d(t, h, w, hd, ratios=(1.0, 3.0, 3.0))
        index = lambda a, b, c: (a * h + b) * w + c  # noqa: E731 - tokens are ordered t-major
        g = torch.Generator().manual_seed(2)
        q, k = torch.randn(1, hd, generator=g), torch.randn(1, hd, generator=g)
        dot = lambda p1, p2: (_rotate(q, cos, sin, [index(*p1)]) * _rotate(k, cos, sin, [index(*p2)])).sum()  # noqa: E731
        base = dot((0, 1, 2), (1, 0, 4))
        for s in [(1, 0, 0), (0, 2, 0), (0, 0, 1), (2, 3, 1)]:
            shifted = dot((s[0], 1 + s[1], 2 + s[2]), (1 + s[0], s[1], 4 + s[2]))
            torch.testing.assert_close(shifted, base, atol=1e-4, rtol=1e-4)
        for other in [((0, 1, 2), (2, 0, 4)), ((0, 1, 2), (1, 1, 4)), ((0, 1, 2), (1, 0, 5))]:
            assert abs(dot(*other) - base) > 1e-3  # every axis moves the angle

    def test_3d_axis_layout(self):
        """Cosmos layout cat([t, h, w] * 2): at head_dim 128, t gets 44 dims, h and w 42 each."""
        cos, _ = rope_3d(2, 2, 2, 128)
        index = lambda a, b, c: (a * 2 + b) * 2 + c  # noqa: E731
        half = cos[:, :64]
        t_dims, h_dims, w_dims = slice(0, 22), slice(22, 43), slice(43, 64)
        moved_t = (half[index(1, 0, 0)] != half[index(0, 0, 0)])
        moved_h = (half[index(0, 1, 0)] != half[index(0, 0, 0)])
        moved_w = (half[index(0, 0, 1)] != half[index(0, 0, 0)])
        assert moved_t[t_dims].any() and not moved_t[h_dims].any() and not moved_t[w_dims].any()
        assert moved_h[h_dims].any() and not moved_h[t_dims].any() and not moved_h[w_dims].any()
        assert moved_w[w_dims].any() and not moved_w[t_dims].any() and not moved_w[h_dims].any()
        torch.testing.assert_close(cos[:, 64:], cos[:, :64])  # rotate-half: both halves share the angles


def _nets():
    sizes = preset("tiny", latent_channels=12)
    return {"world_model": WorldModelNet(sizes.world_model), "action": ActionExpertNet(sizes.action_expert),
            "force": ForcePredictorNet(sizes.force_predictor)}


def _stream_inputs(name: str, b: int = 2):
    g = torch.Generator().manual_seed(3)
    if name == "world_model":
        x = torch.randn(b, 1, 3, 12, 4, 4, generator=g)
        mask = torch.tensor([1.0, 1.0, 0.0]).expand(b, 1, 3)
    else:
        n, f = (8, 2) if name == "action" else (10, 6)
        x = torch.randn(b, n, f, generator=g)
        mask = torch.zeros(b, n)
    t = torch.rand(mask.shape, generator=g) * (1 - mask)
    return x, mask, t, torch.randn(b, 2, generator=g)


class TestAdaLNZero:
    @pytest.mark.parametrize("name", ["world_model", "action", "force"])
    def test_blocks_are_identity_and_output_is_zero_at_init(self, name):
        net = _nets()[name]
        x, mask, t, state = _stream_inputs(name)
        st = net.embed(x, mask, t, state)
        assert st.tokens.abs().max() > 0.1
        for block in net.blocks:
            # the zero-initialised adaLN heads give zero gates: every residual branch is off
            torch.testing.assert_close(block(st.tokens, st.emb, None, st.rope), st.tokens, atol=0, rtol=0)
            for head in (block.adaln_modulation_self_attn, block.adaln_modulation_mlp):
                assert torch.count_nonzero(head[2].weight) == 0
                assert torch.count_nonzero(head[1].weight) > 0  # only the last linear is zero
        assert torch.count_nonzero(net.final_layer.linear.weight) == 0
        v = net(x, mask, t, state)
        assert v.shape == x.shape and torch.count_nonzero(v) == 0

    def test_trained_gates_open_the_block(self):
        """The identity is due to the zero heads: non-zero heads change the tokens."""
        block = _nets()["action"].blocks[0]
        x, emb = torch.randn(2, 6, 48), torch.randn(2, 3, 48)
        torch.testing.assert_close(block(x, emb), x, atol=0, rtol=0)
        with torch.no_grad():
            block.adaln_modulation_mlp[2].weight.normal_()
        assert (block(x, emb) - x).abs().max() > 1e-2


class TestQKNorm:
    def test_per_head_rmsnorm_on_q_and_k(self):
        attn = Attention(32, None, num_heads=4, head_dim=8)
        assert isinstance(attn.q_norm, torch.nn.RMSNorm) and isinstance(attn.k_norm, torch.nn.RMSNorm)
        assert attn.q_norm.normalized_shape == (8,) and attn.q_norm.eps == 1e-6
        x = torch.randn(2, 5, 32, generator=torch.Generator().manual_seed(4))
        q, k, v = attn.qkv(x)
        rms = lambda z: z.pow(2).mean(-1).sqrt()  # noqa: E731
        torch.testing.assert_close(rms(q), torch.ones(2, 4, 5), atol=1e-3, rtol=0)
        torch.testing.assert_close(rms(k), torch.ones(2, 4, 5), atol=1e-3, rtol=0)
        # scale invariance of q and k (v is not normalised)
        q2, k2, v2 = attn.qkv(x * 1000)
        torch.testing.assert_close(q2, q, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(k2, k, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(v2, v * 1000, rtol=1e-4, atol=1e-3)

    def test_every_stream_block_has_qk_norm_in_self_and_cross_attention(self):
        from dataclasses import replace

        cfg = replace(preset("tiny", latent_channels=12).world_model, text_dim=16)
        net = WorldModelNet(cfg)
        for block in net.blocks:
            for attn in (block.self_attn, block.cross_attn):
                assert attn.q_norm.eps == attn.k_norm.eps == 1e-6
                assert attn.q_norm.weight.shape == (cfg.head_dim,)
        for name, stream in _nets().items():
            assert all(b.self_attn.q_norm.normalized_shape == (stream.cfg.head_dim,) for b in stream.blocks), name

    def test_blocks_are_bias_free(self):
        for name, net in _nets().items():
            for mod_name, mod in net.blocks.named_modules():
                if isinstance(mod, torch.nn.Linear):
                    assert mod.bias is None, f"{name}.blocks.{mod_name}"
