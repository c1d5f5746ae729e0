"""The common machinery of a DiT stream, and the 1-D sequence stream (actions, forces).

A stream turns its inputs (data ``x``, token mask, per-group flow time) into tokens
(:meth:`StreamNet.embed`), runs DiT blocks (alone, or jointly with other streams through
:func:`awp_rl.modules.fusion.run_blocks`) and maps tokens back to a velocity (:meth:`StreamNet.head`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from awp_rl.modules.blocks import DiTBlock, FinalLayer
from awp_rl.modules.config import StreamConfig
from awp_rl.modules.embeddings import ConditionEmbedder, TimestepEmbedding, Timesteps
from awp_rl.modules.rope import rope_1d


@dataclass
class StreamTokens:
    """What a stream hands to the blocks: tokens and their conditioning.

    Attributes:
        tokens: ``[B, N, D]``.
        emb: ``[B, G, D]`` block conditioning per group of ``N // G`` tokens.
        adaln_lora: ``[B, G, 3D]`` shared adaLN-LoRA vector.
        rope: ``(cos, sin)`` each ``[N, head_dim]``.
        known: ``[B, N]`` bool, True for known (condition) tokens.
        context: text tokens ``[B, L, text_dim]`` for cross-attention, or ``None``.
        layout: shape information the stream's head needs.
    """

    tokens: torch.Tensor
    emb: torch.Tensor
    adaln_lora: torch.Tensor | None
    rope: tuple[torch.Tensor, torch.Tensor] | None
    known: torch.Tensor
    context: torch.Tensor | None
    layout: tuple


class StreamNet(nn.Module):
    """Base of the three streams: timestep + shared-condition embedding, blocks, final layer.

    Subclasses define :meth:`embed` (data -> :class:`StreamTokens`) and :meth:`head`.
    """

    def __init__(self, cfg: StreamConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.t_embedder = nn.Sequential(Timesteps(d, cfg.timestep_scale), TimestepEmbedding(d))
        self.t_embedding_norm = nn.RMSNorm(d, eps=1e-6)
        self.cond_embedder = ConditionEmbedder(d, cfg.state_dim, cfg.text_pool_dim)
        self.blocks = nn.ModuleList(
            DiTBlock(d, cfg.num_heads, cfg.head_dim, cfg.mlp_ratio, cfg.adaln_lora_dim, cfg.text_dim, cfg.qk_norm_eps)
            for _ in range(cfg.depth)
        )
        self.final_layer = FinalLayer(d, self.patch_features * cfg.out_features, cfg.adaln_lora_dim)

    patch_features = 1  # output elements per token and channel (the world model: t*h*w patch)

    def initialize_weights(self) -> None:
        """Xavier linears; adaLN-Zero: zero the second adaLN linears, the final linear and the
        conditioning MLPs' last layers (DiT's ``initialize_weights``)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.t_embedder[1].linear_1.weight, std=0.02)
        nn.init.normal_(self.t_embedder[1].linear_2.weight, std=0.02)
        for block in self.blocks:
            for name in ("adaln_modulation_self_attn", "adaln_modulation_cross_attn", "adaln_modulation_mlp"):
                head = getattr(block, name, None)
                if head is not None:
                    nn.init.zeros_(head[2].weight)
        nn.init.zeros_(self.final_layer.adaln_modulation[2].weight)
        nn.init.zeros_(self.final_layer.linear.weight)
        self.cond_embedder.reset_parameters()

    # -- conditioning ---------------------------------------------------------------------------
    def conditioning(self, t: torch.Tensor, state: torch.Tensor | None, text_pooled: torch.Tensor | None):
        """Per-group flow time ``t`` [B, G] -> (emb [B, G, D], adaln_lora [B, G, 3D])."""
        sinusoid = self.t_embedder[0](t)  # [B, G, D]
        sinusoid, adaln_lora = self.t_embedder[1](sinusoid.to(self.t_embedding_norm.weight.dtype))
        emb = self.t_embedding_norm(sinusoid)
        cond = self.cond_embedder(state, text_pooled)
        if cond is not None:
            emb = emb + cond.unsqueeze(1)
        return emb, adaln_lora

    def _text(self, text: torch.Tensor | None):
        """text tokens [B, L, Dt] -> (cross-attention context or None, pooled [B, Dt] or None)."""
        if text is None:
            return None, None
        context = text if self.cfg.text_dim is not None else None
        pooled = None
        if self.cfg.text_pool_dim is not None:  # the mean over the prompt's tokens, not its zero padding
            real = (text != 0).any(dim=-1, keepdim=True).to(text.dtype)  # [B, L, 1]
            pooled = (text * real).sum(dim=1) / real.sum(dim=1).clamp(min=1)
        return context, pooled

    # -- interface ------------------------------------------------------------------------------
    def embed(self, x, mask, t, state=None, text=None) -> StreamTokens:  # pragma: no cover - abstract
        raise NotImplementedError

    def head(self, tokens: torch.Tensor, st: StreamTokens) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, x, mask, t, state=None, text=None) -> torch.Tensor:
        """Velocity of this stream alone (it attends only to its own tokens)."""
        from awp_rl.modules.fusion import run_blocks

        st = self.embed(x, mask, t, state, text)
        (tokens,) = run_blocks([self.blocks], [st])
        return self.head(tokens, st)

    def without_blocks(self) -> "StreamNet":
        """A new stream sharing this one's embedders and final layer but no blocks (concat fusion);
        ``self`` is not changed."""
        twin = self.__class__.__new__(self.__class__)
        twin.__dict__ = dict(self.__dict__)
        twin._modules = dict(self._modules)
        twin._modules["blocks"] = nn.ModuleList()
        return twin


def check_mask_and_t(owner: str, mask: torch.Tensor, t: torch.Tensor, layout: tuple[int, ...], what: str) -> None:
    """Refuse a mask or flow time ``t`` whose shape is not the token layout ``layout`` (named ValueError):
    another shape would regroup the tokens' flow times silently (or fail with a bare IndexError)."""
    want = tuple(int(n) for n in layout)
    if tuple(mask.shape) != want or tuple(t.shape) != want:
        raise ValueError(f"{owner}: mask and t must both have shape {list(want)} ({what}), "
                         f"got mask {list(mask.shape)} and t {list(t.shape)}")


def uniform_groups(t: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """Per-token flow times ``t`` [B, N] -> ``[B, 1]`` (one conditioning group per sample) when every
    token of each sample is of one kind (all known or all targets) and has one time; else ``t``.

    A sequence stream gives each token its own group; in mode I (all action tokens targets at the
    sample's t) and mode II (all known) the groups are identical, so computing the adaLN
    modulation once per sample instead of once per token gives the same result with T_a times
    less modulation work. The choice depends only on the mask, so it is the same at every
    denoising step.

    >>> import torch
    >>> uniform_groups(torch.full((2, 5), 0.3), torch.zeros(2, 5, dtype=torch.bool)).shape
    torch.Size([2, 1])
    >>> uniform_groups(torch.rand(2, 5), torch.tensor([[1, 1, 0, 0, 0]] * 2).bool()).shape
    torch.Size([2, 5])
    """
    if t.shape[1] > 1 and bool((known == known[:, :1]).all()) and bool((t == t[:, :1]).all()):
        return t[:, :1]
    return t


class SequenceStreamNet(StreamNet):
    """A stream over a 1-D token sequence ``x`` [B, N, F] (one token per action or force step).

    Each token carries its mask bit as an extra input feature and its own flow time; 1-D RoPE over
    the sequence index, plus a learned absolute position embedding: RoPE alone gives relative
    positions only, and the tokens of an action chunk start as i.i.d. noise, so without it the
    stream can hardly tell step 0 from step 7 (an action-only tiny model overfitting 4 chunks:
    RMSE 0.59 without, 0.11 with).
    """

    def __init__(self, cfg: StreamConfig) -> None:
        super().__init__(cfg)
        self.x_embedder = nn.Linear(cfg.in_channels + 1, cfg.dim, bias=False)
        self.pos_embed = nn.Parameter(torch.zeros(cfg.max_len, cfg.dim))  # [max_len, D]
        self.initialize_weights()
        nn.init.normal_(self.pos_embed, std=0.02)

    def embed(self, x, mask, t, state=None, text=None) -> StreamTokens:
        b, n, f = x.shape
        if f != self.cfg.in_channels:
            raise ValueError(f"{type(self).__name__}: expected {self.cfg.in_channels} features per token, got x of shape {tuple(x.shape)}")
        if n > self.cfg.max_len:
            raise ValueError(f"{type(self).__name__}: sequence of {n} tokens exceeds max_len={self.cfg.max_len}")
        check_mask_and_t(type(self).__name__, mask, t, (b, n), "[B, N]: one per token of x")
        known = mask.bool()
        tokens = self.x_embedder(torch.cat([x, known.unsqueeze(-1).to(x.dtype)], dim=-1))  # [B, N, F+1] -> [B, N, D]
        tokens = tokens + self.pos_embed[:n].to(tokens.dtype)
        context, pooled = self._text(text)
        emb, adaln_lora = self.conditioning(uniform_groups(t, known), state, pooled)
        rope = rope_1d(n, self.cfg.head_dim, device=x.device)
        return StreamTokens(tokens, emb, adaln_lora, rope, known, context, (n,))

    def head(self, tokens, st) -> torch.Tensor:
        return self.final_layer(tokens, st.emb, st.adaln_lora)  # [B, N, F_out]


class StreamModule(TensorDictModule):
    """A stream as a TensorDictModule: ``(prefix, "x"|"mask"|"t")`` [+ state, text] -> ``(prefix, "velocity")``.

    Subclasses set ``net_class`` (the plain ``nn.Module``) and ``prefix`` (the key namespace).

    Args:
        cfg: stream config.
        in_keys: mapping of the net's ``forward`` argument -> tensordict key; defaults to
            ``{"x": (prefix, "x"), "mask": (prefix, "mask"), "t": (prefix, "t")}`` plus
            ``"state"`` / ``"text_embedding"`` when the config uses them.
        out_keys: defaults to ``[(prefix, "velocity")]``.
    """

    net_class: type[StreamNet]
    prefix: str

    def __init__(self, cfg: StreamConfig, in_keys: dict | None = None, out_keys: list | None = None) -> None:
        if not isinstance(cfg, StreamConfig):
            raise TypeError(f"{type(self).__name__}: expected a StreamConfig, got {type(cfg).__name__}")
        net = self.net_class(cfg)
        keys = {"x": (self.prefix, "x"), "mask": (self.prefix, "mask"), "t": (self.prefix, "t")}
        if cfg.state_dim:
            keys["state"] = "state"
        if cfg.text_dim or cfg.text_pool_dim:
            keys["text"] = "text_embedding"
        super().__init__(net, in_keys=in_keys or keys, out_keys=out_keys or [(self.prefix, "velocity")])

    @property
    def cfg(self) -> StreamConfig:
        return self.module.cfg
