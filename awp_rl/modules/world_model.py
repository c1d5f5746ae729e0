"""The world-model stream: a Cosmos-Predict2 Video2World DiT over multi-view latent video.

Tokens: each view's latents ``[T, C, h, w]`` get the condition-mask channel (1 = known frame) and
Cosmos' padding-mask channel, are cut into (t, h, w) patches and linearly embedded; the views are
concatenated along time, each view with its own 3-D RoPE positions and a learned (zero-initialised)
view embedding. Every latent frame has its own flow time (known frames: t ~ 0).

Parameter names are the NVIDIA checkpoint names without the ``net.`` prefix, so Cosmos weights
load without reshaping (:mod:`awp_rl.modules.cosmos`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from awp_rl.modules.config import StreamConfig
from awp_rl.modules.rope import rope_3d
from awp_rl.modules.stream import StreamModule, StreamNet, StreamTokens, check_mask_and_t


class PatchEmbed(nn.Module):
    """Cosmos ``x_embedder``: (c, t, h, w)-major patch flatten, then a bias-free Linear (``proj.1``)."""

    def __init__(self, in_features: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Identity(), nn.Linear(in_features, dim, bias=False))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.proj(patches)


class WorldModelNet(StreamNet):
    """Cosmos-structured DiT over latent video, multi-view.

    Args:
        cfg: the stream config; ``in_channels`` = latent channels (Cosmos: 16).

    Example:
        >>> import torch
        >>> from awp_rl.modules.config import StreamConfig
        >>> net = WorldModelNet(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4))
        >>> x = torch.randn(2, 1, 3, 4, 8, 8)  # [B, V, T, C, h, w]
        >>> mask = torch.tensor([[[1, 0, 0]], [[1, 1, 0]]])
        >>> net(x, mask, t=torch.rand(2, 1, 3) * (1 - mask)).shape
        torch.Size([2, 1, 3, 4, 8, 8])
    """

    def __init__(self, cfg: StreamConfig) -> None:
        self.patch_features = cfg.patch_size[0] * cfg.patch_size[1] * cfg.patch_size[2]
        super().__init__(cfg)
        in_ch = cfg.in_channels + 1 + int(cfg.concat_padding_mask)
        self.x_embedder = PatchEmbed(in_ch * self.patch_features, cfg.dim)
        self.view_embed = nn.Parameter(torch.zeros(cfg.max_views, cfg.dim))
        self.initialize_weights()

    def embed(self, x, mask, t, state=None, text=None, padding_mask=None) -> StreamTokens:
        """x [B, V, T, C, h, w], mask and t [B, V, T] -> tokens [B, V*T'*h'*w', D]."""
        cfg = self.cfg
        if x.dim() != 6:
            raise ValueError(f"WorldModelNet: expected latents [B, V, T, C, h, w], got shape {tuple(x.shape)}")
        b, v, tt, c, h, w = x.shape
        pt, ph, pw = cfg.patch_size
        if c != cfg.in_channels:
            raise ValueError(f"WorldModelNet: expected {cfg.in_channels} latent channels, got {c} (shape {tuple(x.shape)})")
        if tt % pt or h % ph or w % pw:
            raise ValueError(f"WorldModelNet: latent grid (T={tt}, h={h}, w={w}) must be divisible by patch {cfg.patch_size}")
        if v > cfg.max_views:
            raise ValueError(f"WorldModelNet: {v} views exceed max_views={cfg.max_views}")
        check_mask_and_t("WorldModelNet", mask, t, (b, v, tt), "[B, V, T]: one per latent frame of x")
        known = mask.bool()
        if pt > 1:  # a token spans pt latent frames: they must share the mask bit and the flow time
            for name, val in (("mask", known), ("t", t)):
                groups = val.reshape(b, v, tt // pt, pt)
                if not (groups == groups[..., :1]).all():
                    raise ValueError(f"WorldModelNet: with temporal patch size {pt}, {name} must be constant within "
                                     f"each group of {pt} latent frames (one token spans them; a known and a target "
                                     f"frame cannot share one), got {name} {val.tolist() if val.numel() <= 64 else list(val.shape)}")
        chans = [x, known[..., None, None, None].to(x.dtype).expand(b, v, tt, 1, h, w)]
        if cfg.concat_padding_mask:
            pad = torch.zeros(b, v, tt, 1, h, w, dtype=x.dtype, device=x.device)
            if padding_mask is not None:  # [B, 1, H, W] at any resolution -> latent size
                pm = F.interpolate(padding_mask.to(x.dtype), size=(h, w), mode="nearest")
                pad = pad + pm[:, None, None]  # [B, 1, 1, 1, h, w] broadcast
            chans.append(pad)
        xin = torch.cat(chans, dim=3)  # [B, V, T, C+2, h, w]
        patches = rearrange(xin, "b v (t r) c (h m) (w n) -> b v (t h w) (c r m n)", r=pt, m=ph, n=pw)
        tokens = self.x_embedder(patches)
        tokens = tokens + self.view_embed[:v, None, :].to(tokens.dtype)  # [B, V, T'h'w', D] (bf16 stays bf16 under autocast)
        tokens = tokens.flatten(1, 2)
        t_groups = t[:, :, ::pt].flatten(1)  # one flow time per latent (patch) frame: [B, V*T']
        context, pooled = self._text(text)
        emb, adaln_lora = self.conditioning(t_groups, state, pooled)
        grid = (tt // pt, h // ph, w // pw)
        cos, sin = rope_3d(*grid, cfg.head_dim, cfg.rope_scale, device=x.device)
        rope = (cos.repeat(v, 1), sin.repeat(v, 1))  # each view restarts its positions
        known_tokens = known[:, :, ::pt].flatten(1).repeat_interleave(grid[1] * grid[2], dim=1)  # [B, N]
        return StreamTokens(tokens, emb, adaln_lora, rope, known_tokens, context, (v,) + grid)

    def head(self, tokens, st) -> torch.Tensor:
        v, tt, h, w = st.layout
        pt, ph, pw = self.cfg.patch_size
        out = self.final_layer(tokens, st.emb, st.adaln_lora)  # [B, N, ph*pw*pt*C]
        return rearrange(out, "b (v t h w) (m n r c) -> b v (t r) c (h m) (w n)", v=v, t=tt, h=h, w=w, m=ph, n=pw, r=pt)

    def forward(self, x, mask, t, state=None, text=None) -> torch.Tensor:
        return super().forward(x, mask, t, state, text)

    def forward_video(self, x_B_C_T_H_W, timesteps_B_T, condition_mask_B_T=None, crossattn_emb=None,
                      padding_mask=None, state=None) -> torch.Tensor:
        """Cosmos-Predict2's call signature (single view): velocity ``[B, C_out, T, H, W]``."""
        from awp_rl.modules.fusion import run_blocks

        b, _, tt = x_B_C_T_H_W.shape[:3]
        x = rearrange(x_B_C_T_H_W, "b c t h w -> b 1 t c h w")
        if condition_mask_B_T is None:
            condition_mask_B_T = torch.zeros(b, tt, device=x.device)
        st = self.embed(x, condition_mask_B_T[:, None], timesteps_B_T[:, None], state, crossattn_emb, padding_mask)
        (tokens,) = run_blocks([self.blocks], [st])
        return rearrange(self.head(tokens, st), "b 1 t c h w -> b c t h w")


class WorldModel(StreamModule):
    """The world-model stream as a TensorDictModule: (noisy latents, mask, flow time) -> velocity.

    Args:
        cfg: stream config.
        in_keys: mapping of ``WorldModelNet.forward`` argument -> tensordict key; defaults to
            ``{"x": ("world_model", "x"), "mask": ("world_model", "mask"), "t": ("world_model", "t")}``
            plus ``"state"`` / ``"text_embedding"`` when the config uses them.
        out_keys: defaults to ``[("world_model", "velocity")]``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules.config import StreamConfig
        >>> wm = WorldModel(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=4))
        >>> td = TensorDict({("world_model", "x"): torch.randn(2, 1, 3, 4, 8, 8),
        ...                  ("world_model", "mask"): torch.ones(2, 1, 3),
        ...                  ("world_model", "t"): torch.zeros(2, 1, 3)}, batch_size=[2])
        >>> wm(td)["world_model", "velocity"].shape
        torch.Size([2, 1, 3, 4, 8, 8])
    """

    net_class = WorldModelNet
    prefix = "world_model"
