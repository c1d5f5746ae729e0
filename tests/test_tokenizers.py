"""Tokenizers E(.): the pixel-patch tokenizer is an exact inverse, the conv autoencoder has the
configured down-sampling and channels and learns, both rebuild from their config; multi-view
frames are encoded per view."""
import pytest
import torch
from tensordict import TensorDict

from awp_rl.modules import AdaWorldPolicy, AWPKeys, ConvAutoencoderTokenizer, PixelPatchTokenizer, make_tokenizer


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is faster, and the machine's cores are shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _frames(b=2, t=3, h=32, w=32, seed=0, dtype=torch.uint8):
    g = torch.Generator().manual_seed(seed)
    px = torch.randint(0, 256, (b, t, 3, h, w), dtype=torch.uint8, generator=g)
    return px if dtype == torch.uint8 else px.to(dtype) / 255


class TestPixelPatch:
    @pytest.mark.parametrize("patch", [1, 4, 8])
    def test_exact_inverse(self, patch):
        tok = PixelPatchTokenizer(patch)
        px = _frames()
        z = tok.encode(px)
        assert z.shape == (2, 3, 3 * patch * patch, 32 // patch, 32 // patch) == (2, *tok.latent_shape(3, 32, 32))
        assert z.min() >= -1 and z.max() <= 1
        assert torch.equal((tok.decode(z) * 255).round().to(torch.uint8), px)

    def test_uint8_and_float_pixels_agree(self):
        tok = PixelPatchTokenizer(4)
        torch.testing.assert_close(tok.encode(_frames()), tok.encode(_frames(dtype=torch.float32)))

    def test_patches_are_local(self):
        """Changing one pixel changes one latent position only."""
        tok = PixelPatchTokenizer(4)
        px = _frames()
        px2 = px.clone()
        px2[0, 0, 1, 9, 22] = 255 - px2[0, 0, 1, 9, 22]
        changed = (tok.encode(px) != tok.encode(px2)).any(dim=2)  # [B, T, h, w]
        assert changed.sum() == 1 and changed[0, 0, 9 // 4, 22 // 4]


class TestConvAutoencoder:
    @pytest.mark.parametrize("downsample, channels", [(8, 4), (16, 8)])
    def test_shapes(self, downsample, channels):
        tok = ConvAutoencoderTokenizer(latent_channels=channels, downsample=downsample, base_channels=4)
        px = _frames(h=64, w=32)
        z = tok.encode(px)
        assert z.shape == (2, 3, channels, 64 // downsample, 32 // downsample)
        assert tok.decode(z).shape == px.shape
        assert 0 <= tok.decode(z).min() and tok.decode(z).max() <= 1

    def test_learns_to_reconstruct(self):
        torch.manual_seed(0)
        tok = ConvAutoencoderTokenizer(latent_channels=8, downsample=8, base_channels=8)
        # smooth frames (a few colour blobs) that an 8x autoencoder can reconstruct
        g = torch.Generator().manual_seed(1)
        px = torch.nn.functional.interpolate(torch.rand(8, 3, 4, 4, generator=g), size=(32, 32), mode="bilinear",
                                             align_corners=False).view(4, 2, 3, 32, 32)
        opt = torch.optim.Adam(tok.parameters(), lr=3e-3)
        first = tok.loss(px).item()
        for _ in range(60):
            loss = tok.loss(px)
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert loss.item() < 0.3 * first, (first, loss.item())

    def test_calibrate_standardises_latents(self):
        tok = ConvAutoencoderTokenizer(latent_channels=4, downsample=8, base_channels=4)
        px = _frames(b=4)
        tok.calibrate(px)
        z = tok.encode(px)
        torch.testing.assert_close(z.mean(dim=(0, 1, 3, 4)), torch.zeros(4), atol=1e-4, rtol=0)
        torch.testing.assert_close(z.std(dim=(0, 1, 3, 4)), torch.ones(4), atol=1e-3, rtol=0)
        # decode undoes the standardisation: reconstructions do not depend on the calibration
        raw = ConvAutoencoderTokenizer(latent_channels=4, downsample=8, base_channels=4)
        raw.load_state_dict({k: v for k, v in tok.state_dict().items() if not k.startswith("latent_")}, strict=False)
        torch.testing.assert_close(tok.decode(tok.encode(px)), raw.decode(raw.encode(px)), atol=1e-5, rtol=1e-5)
        assert {"latent_mean", "latent_std"} <= set(tok.state_dict())  # saved with the model


@pytest.mark.parametrize("tok", [PixelPatchTokenizer(4), ConvAutoencoderTokenizer(latent_channels=6, downsample=16,
                                                                                     base_channels=4)],
                         ids=["pixel_patch", "conv_autoencoder"])
def test_config_rebuilds_the_tokenizer(tok):
    again = make_tokenizer(tok.config())
    assert type(again) is type(tok) and again.config() == tok.config()
    assert again.latent_channels == tok.latent_channels and again.spatial_factor == tok.spatial_factor
    again.load_state_dict(tok.state_dict())
    torch.testing.assert_close(again.encode(_frames()), tok.encode(_frames()))


def test_errors_are_named():
    tok = PixelPatchTokenizer(8)
    with pytest.raises(ValueError, match=r"expected pixels \[B, T, 3, H, W\], got \(2, 32, 32, 3\)"):
        tok.encode(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="image size 30x32 must be divisible by 8"):
        tok.encode(torch.zeros(1, 1, 3, 30, 32, dtype=torch.uint8))
    with pytest.raises(TypeError, match="pixels must be uint8 or floating point, got torch.int64"):
        tok.encode(torch.zeros(1, 1, 3, 32, 32, dtype=torch.int64))
    unit = _frames(dtype=torch.float32)
    with_nan = unit.clone()
    with_nan[0, 0, 0, 0, 0] = float("nan")
    for px in (unit * 255, unit * 2 - 1, with_nan):  # latents far off their range, silently
        with pytest.raises(ValueError, match=r"float pixels must be in \[0, 1\]"):
            tok.encode(px)
    with pytest.raises(ValueError, match="downsample must be a power of two >= 2, got 12"):
        ConvAutoencoderTokenizer(downsample=12)
    with pytest.raises(ValueError, match="patch must be >= 1, got 0"):
        PixelPatchTokenizer(0)
    with pytest.raises(ValueError, match="unknown tokenizer kind 'vqgan'"):
        make_tokenizer({"kind": "vqgan"})


def test_multi_view_frames_are_encoded_per_view():
    torch.manual_seed(0)
    tok = ConvAutoencoderTokenizer(latent_channels=8, downsample=8, base_channels=4)
    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=tok, keys=AWPKeys(views=("pixels", "pixels_wrist")))
    td = TensorDict({"pixels": _frames(t=2, seed=1), "pixels_wrist": _frames(t=2, seed=2),
                     ("next", "pixels"): _frames(t=2, seed=3), ("next", "pixels_wrist"): _frames(t=2, seed=4)},
                    batch_size=[2])
    z = policy.encode(td)  # [B, V, T, C, h, w]
    assert z.shape == (2, 2, 2, 8, 4, 4)
    torch.testing.assert_close(z[:, 0], tok.encode(td["pixels"]))
    torch.testing.assert_close(z[:, 1], tok.encode(td["pixels_wrist"]))
    torch.testing.assert_close(policy.encode(td, future=True)[:, 1], tok.encode(td["next", "pixels_wrist"]))
    # the policy keeps the (separately trained) tokenizer frozen
    assert not any(p.requires_grad for p in policy.tokenizer.parameters())


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_conv_autoencoder_computes_in_its_own_dtype(dtype):
    """A tokenizer (or a policy holding one) moved to float64 / bf16 encodes and decodes in that dtype."""
    tok = ConvAutoencoderTokenizer(latent_channels=4, downsample=8, base_channels=8).to(dtype)
    px = _frames(t=2)
    z = tok.encode(px)
    assert z.dtype == dtype and z.shape == (2, 2, 4, 4, 4)
    assert tok.decode(z).dtype == dtype
    assert torch.isfinite(tok.loss(px))
    pol = AdaWorldPolicy.from_preset("tiny", tokenizer=ConvAutoencoderTokenizer(4, 8, 8), num_steps=1).to(dtype)
    td = TensorDict({"pixels": px, "state": torch.randn(2, 2, 2, dtype=dtype)}, batch_size=[2])
    assert pol.act(td)["action"].dtype == dtype
