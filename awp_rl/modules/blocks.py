"""DiT building blocks with the Cosmos-Predict2 structure and parameter names (REFERENCE.md §2).

A block has three pre-norm sub-layers (self-attention, optional cross-attention to text tokens,
MLP), each modulated by adaLN-LoRA: ``(shift, scale, gate) = adaln_modulation_*(emb) + adaln_lora``
and ``x += gate * f(LN(x) * (1 + scale) + shift)``. Every linear is bias-free.

The self-attention sub-layer is split in two halves (:meth:`DiTBlock.attention_inputs` and
:meth:`DiTBlock.attention_output`) so that several streams can run ONE joint attention between
them (multi-modal self-attention, see :mod:`awp_rl.modules.fusion`).

Modulation vectors are per *group* of tokens: ``emb`` is ``[B, G, D]`` and the ``N`` tokens of a
stream form ``G`` equal consecutive groups (one latent frame, or one action step).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from awp_rl.modules.rope import apply_rope


def _adaln(dim: int, lora_dim: int, n: int) -> nn.Sequential:
    """Cosmos adaLN-LoRA modulation head: SiLU -> Linear(D, r) -> Linear(r, n*D)."""
    return nn.Sequential(nn.SiLU(), nn.Linear(dim, lora_dim, bias=False), nn.Linear(lora_dim, n * dim, bias=False))


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``x * (1 + scale) + shift`` with per-group vectors: x [B, N, D], shift/scale [B, G, D].

    One fused pass over ``x`` (``addcmul``) instead of a multiply and an add."""
    b, n, d = x.shape
    g = shift.shape[1]
    x = x.view(b, g, n // g, d)  # [B, N, D] -> [B, G, n, D]
    scale, shift = _like(scale, x), _like(shift, x)
    return torch.addcmul(shift.unsqueeze(2), x, 1 + scale.unsqueeze(2)).view(b, n, d)


def gated(x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """``gate * x`` with per-group gates: x [B, N, D], gate [B, G, D]."""
    b, n, d = x.shape
    g = gate.shape[1]
    return (x.view(b, g, n // g, d) * gate.unsqueeze(2)).view(b, n, d)


def add_gated(residual: torch.Tensor, x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """``residual + gate * x`` in one fused pass (per-group gates): residual, x [B, N, D], gate [B, G, D].

    >>> import torch
    >>> r, x, g = torch.randn(2, 6, 4), torch.randn(2, 6, 4), torch.randn(2, 3, 4)
    >>> torch.allclose(add_gated(r, x, g), r + gated(x, g))
    True
    """
    b, n, d = x.shape
    g = gate.shape[1]
    out = torch.addcmul(residual.view(b, g, n // g, d), x.view(b, g, n // g, d), _like(gate, x).unsqueeze(2))
    return out.view(b, n, d)


def _like(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``v`` in ``x``'s dtype when ``x`` is in reduced precision (bf16 autocast: the modulation comes
    out of fp32 maths, the activations out of bf16 matmuls; mixing them would promote to fp32)."""
    return v.to(x.dtype) if v.dtype != x.dtype and x.dtype in (torch.bfloat16, torch.float16) else v


def _rms_norm(norm: nn.RMSNorm, x: torch.Tensor) -> torch.Tensor:
    """``norm(x)`` through the fused kernel also under autocast (a bf16 input with the fp32 weight
    falls back to an unfused fp32 composite, ~5 passes over ``x``, and warns)."""
    weight = norm.weight
    if weight is not None and weight.dtype != x.dtype:
        weight = weight.to(x.dtype)
    return F.rms_norm(x, norm.normalized_shape, weight, norm.eps)


# Score tensors up to this many elements (batch * heads * queries * keys) take the matmul path of
# :func:`attention` in reduced precision on CPU; larger ones use SDPA's flash kernel (memory O(N)).
MATH_ATTENTION_MAX_SCORES = 1 << 23


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Scaled dot-product attention of ``q`` [B, H, Nq, hd] over ``k``/``v`` [B, H, Nk, hd];
    ``mask`` (bool, True = may attend) broadcasts to [B, H, Nq, Nk].

    Same result as ``F.scaled_dot_product_attention`` (up to rounding), faster on CPU in bf16 for
    the short sequences of the ``tiny``/``small`` presets: there SDPA's flash kernel costs far more
    than its FLOPs (its backward took ~23 % of a ``small`` bf16 training step at 48-80 tokens, see
    ``benchmarks/README.md``), while two AMX batched matmuls and a softmax do not.
    Scores are rounded to bf16 before the fp32 softmax, as in autocast matmul attention on GPUs.
    Long sequences (score tensor > :data:`MATH_ATTENTION_MAX_SCORES` elements), fp32 inputs and
    other devices use SDPA.

    >>> import torch, torch.nn.functional as F
    >>> q, k, v = torch.randn(3, 2, 4, 40, 16, generator=torch.Generator().manual_seed(0)).unbind(0)
    >>> ref = F.scaled_dot_product_attention(q, k, v)
    >>> bool(torch.equal(attention(q, k, v), ref))  # fp32: SDPA itself
    True
    >>> fast = attention(q.bfloat16(), k.bfloat16(), v.bfloat16())
    >>> fast.dtype, bool((fast.float() - ref).abs().max() < 0.03)
    (torch.bfloat16, True)
    """
    reduced = q.dtype in (torch.bfloat16, torch.float16)
    if not (reduced and q.device.type == "cpu" and
            q.shape[0] * q.shape[1] * q.shape[2] * k.shape[2] <= MATH_ATTENTION_MAX_SCORES):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    k, v = k.to(q.dtype), v.to(q.dtype)
    scores = torch.matmul(q * (q.shape[-1] ** -0.5), k.transpose(-1, -2))  # [B, H, Nq, Nk]
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    probs = torch.softmax(scores, dim=-1, dtype=torch.float32).to(q.dtype)
    return torch.matmul(probs, v)  # [B, H, Nq, hd]


class Attention(nn.Module):
    """Projections of an attention layer with per-head QK-RMSNorm; the attention itself is done by
    the caller (so that it can be joint across streams).

    Args:
        dim: query-side width.
        context_dim: key/value-side width (``None`` = self-attention, same as ``dim``).
        num_heads, head_dim: attention layout; ``num_heads * head_dim`` may differ from ``dim``.
    """

    def __init__(self, dim: int, context_dim: int | None, num_heads: int, head_dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        inner = num_heads * head_dim
        context_dim = dim if context_dim is None else context_dim
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.q_proj = nn.Linear(dim, inner, bias=False)
        self.q_norm = nn.RMSNorm(head_dim, eps=eps)
        self.k_proj = nn.Linear(context_dim, inner, bias=False)
        self.k_norm = nn.RMSNorm(head_dim, eps=eps)
        self.v_proj = nn.Linear(context_dim, inner, bias=False)
        self.output_proj = nn.Linear(inner, dim, bias=False)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim)  # [B, N, H*hd] -> [B, N, H, hd] (a view)

    def qkv(self, x: torch.Tensor, context: torch.Tensor | None = None, rope=None):
        """Normalised (and rotated) q, k, v, each ``[B, H, N, hd]``.

        QK-norm and RoPE run on the contiguous ``[B, N, H, hd]`` projections; the returned tensors
        are transposed views of them (SDPA and ``torch.cat`` take strided inputs)."""
        context = x if context is None else context
        q = _rms_norm(self.q_norm, self._split(self.q_proj(x)))
        k = _rms_norm(self.k_norm, self._split(self.k_proj(context)))
        v = self._split(self.v_proj(context))
        if rope is not None:
            cos, sin = (r.unsqueeze(1) for r in rope)  # [N, hd] -> [N, 1, hd]: broadcast over heads
            q = apply_rope(q, cos, sin)
            k = apply_rope(k, cos, sin)
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)  # [B, N, H, hd] -> [B, H, N, hd]

    def out(self, o: torch.Tensor) -> torch.Tensor:
        """``[B, H, N, hd]`` attention output -> ``[B, N, dim]``."""
        b, h, n, d = o.shape
        return self.output_proj(o.transpose(1, 2).reshape(b, n, h * d))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, rope=None) -> torch.Tensor:
        q, k, v = self.qkv(x, context, rope)
        return self.out(attention(q, k, v))


class FeedForward(nn.Module):
    """Cosmos ``GPT2FeedForward``: Linear(D, 4D) -> exact GELU -> Linear(4D, D), bias-free."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.layer1 = nn.Linear(dim, hidden, bias=False)
        self.activation = nn.GELU()
        self.layer2 = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer2(self.activation(self.layer1(x)))


class DiTBlock(nn.Module):
    """One Cosmos-Predict2 block: self-attn, optional cross-attn to text tokens, MLP (adaLN-LoRA)."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, mlp_ratio: float, adaln_lora_dim: int,
                 text_dim: int | None = None, eps: float = 1e-6) -> None:
        super().__init__()
        self.layer_norm_self_attn = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(dim, None, num_heads, head_dim, eps)
        self.adaln_modulation_self_attn = _adaln(dim, adaln_lora_dim, 3)
        if text_dim is not None:
            self.layer_norm_cross_attn = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
            self.cross_attn = Attention(dim, text_dim, num_heads, head_dim, eps)
            self.adaln_modulation_cross_attn = _adaln(dim, adaln_lora_dim, 3)
        else:
            self.cross_attn = None
        self.layer_norm_mlp = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = FeedForward(dim, int(dim * mlp_ratio))
        self.adaln_modulation_mlp = _adaln(dim, adaln_lora_dim, 3)

    @staticmethod
    def _mod(head: nn.Module, emb: torch.Tensor, adaln_lora: torch.Tensor | None):
        m = head(emb)
        if adaln_lora is not None:
            m = m + adaln_lora
        return m.chunk(3, dim=-1)  # shift, scale, gate, each [B, G, D]

    def attention_inputs(self, x: torch.Tensor, emb: torch.Tensor, adaln_lora: torch.Tensor | None, rope):
        """First half of self-attention: returns (q, k, v, gate)."""
        shift, scale, gate = self._mod(self.adaln_modulation_self_attn, emb, adaln_lora)
        h = modulate(self.layer_norm_self_attn(x), shift, scale)
        q, k, v = self.self_attn.qkv(h, rope=rope)
        return q, k, v, gate

    def attention_output(self, x: torch.Tensor, o: torch.Tensor, gate: torch.Tensor, emb: torch.Tensor,
                         adaln_lora: torch.Tensor | None, context: torch.Tensor | None) -> torch.Tensor:
        """Second half: residual of the attention output, then cross-attention and the MLP."""
        x = add_gated(x, self.self_attn.out(o), gate)
        if self.cross_attn is not None and context is not None:
            shift, scale, gate = self._mod(self.adaln_modulation_cross_attn, emb, adaln_lora)
            h = modulate(self.layer_norm_cross_attn(x), shift, scale)
            x = add_gated(x, self.cross_attn(h, context), gate)
        shift, scale, gate = self._mod(self.adaln_modulation_mlp, emb, adaln_lora)
        h = modulate(self.layer_norm_mlp(x), shift, scale)
        return add_gated(x, self.mlp(h), gate)

    def forward(self, x, emb, adaln_lora=None, rope=None, context=None) -> torch.Tensor:
        q, k, v, gate = self.attention_inputs(x, emb, adaln_lora, rope)
        return self.attention_output(x, attention(q, k, v), gate, emb, adaln_lora, context)


class FinalLayer(nn.Module):
    """Cosmos final layer: LN, (shift, scale) from adaLN-LoRA (first 2D of the shared vector), Linear."""

    def __init__(self, dim: int, out_features: int, adaln_lora_dim: int) -> None:
        super().__init__()
        self.layer_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(dim, out_features, bias=False)
        self.adaln_modulation = _adaln(dim, adaln_lora_dim, 2)

    def forward(self, x: torch.Tensor, emb: torch.Tensor, adaln_lora: torch.Tensor | None) -> torch.Tensor:
        m = self.adaln_modulation(emb)
        if adaln_lora is not None:
            m = m + adaln_lora[..., : m.shape[-1]]
        shift, scale = m.chunk(2, dim=-1)
        return self.linear(modulate(self.layer_norm(x), shift, scale))
