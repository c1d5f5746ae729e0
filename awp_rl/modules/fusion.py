"""How streams exchange information, layer by layer (paper eq. 4 and its ablation baselines).

- ``mmsa`` (default): multi-modal self-attention. Each stream computes its own q, k, v (its own
  norms, projections, RoPE); the streams' q, k, v are concatenated token-wise, ONE attention runs,
  and each stream takes its slice back to its own output projection, cross-attention and MLP.
- ``cross_attention``: each stream attends to its own tokens and, across streams, only to the other
  streams' known (condition) tokens: conditioning flows into every stream (history into the action
  chunk in mode I, the given action into the imagined future in mode II), and no attention runs
  jointly over the generated tokens. Within a layer a stream's targets do not see another stream's;
  across layers they still do, through the known tokens, which attend to their own stream's targets
  (a world-model target reaches a force target from the second layer on). With ``known_only`` (the
  policy's ``known_attends_known``) the known tokens see only known tokens, and the streams' targets
  are generated fully apart (``tests/test_policy_modes.py`` checks both).
- ``concat``: all tokens share ONE set of blocks (the primary stream's): features are forced into a
  shared space; the other streams keep only their embedders and final layers.

Known-token caching (``known_only=True``): known tokens attend only to known tokens, so their
keys and values do not depend on the noisy targets.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from awp_rl.modules.blocks import attention
from awp_rl.modules.stream import StreamTokens

FUSIONS = ("mmsa", "cross_attention", "concat")


def attention_mask(streams: Sequence[StreamTokens], fusion: str, known_only: bool = False) -> torch.Tensor | None:
    """Boolean mask ``[B or 1, 1, N, N]`` (True = may attend) for the concatenated token sequence,
    or ``None`` when every token may attend to every token."""
    if fusion not in FUSIONS:
        raise ValueError(f"unknown fusion {fusion!r}; expected one of {FUSIONS}")
    if fusion != "cross_attention" and not known_only:
        return None
    device = streams[0].tokens.device
    sizes = [s.tokens.shape[1] for s in streams]
    allowed = None
    known = torch.cat([s.known for s in streams], dim=1).bool()  # [B, N]
    if fusion == "cross_attention":
        owner = torch.cat([torch.full((n,), i, device=device) for i, n in enumerate(sizes)])
        same = owner[:, None] == owner[None, :]  # [N, N]
        allowed = (same[None] | known[:, None, :])[:, None]  # [B, 1, N, N]: own tokens, others' conditions
    if known_only:
        # a known query sees known keys only; a target query sees everything
        k_mask = (~known[:, :, None]) | known[:, None, :]  # [B, N, N]
        k_mask = k_mask[:, None]
        allowed = k_mask if allowed is None else allowed & k_mask
    return allowed


def owner_mask(q_owner: torch.Tensor, k_owner: torch.Tensor, fusion: str,
               k_known: torch.Tensor) -> torch.Tensor | None:
    """Attention mask ``[1, 1, Nq, Nk]`` from the stream index of each query and key token and
    whether each key is a known token (the same for the whole batch)."""
    if fusion != "cross_attention":
        return None
    same = q_owner[:, None] == k_owner[None, :]
    return (same | k_known.bool()[None, :])[None, None]


def group_index(st: StreamTokens, known: bool) -> torch.Tensor:
    """Indices of the known (or target) token groups; the layout must be the same for the whole batch."""
    b, n_tok = st.known.shape
    g = st.emb.shape[1]
    flags = st.known.view(b, g, n_tok // g)[0, :, 0]
    return (flags if known else ~flags).nonzero().squeeze(1)


def select_groups(st: StreamTokens, idx: torch.Tensor) -> StreamTokens:
    """The sub-sequence of ``st`` made of the token groups ``idx`` (tokens, conditioning, RoPE, mask)."""
    b, n_tok, d = st.tokens.shape
    g = st.emb.shape[1]
    n = n_tok // g
    tokens = st.tokens.view(b, g, n, d)[:, idx].reshape(b, -1, d)  # [B, G, n, D] -> [B, G', n, D] -> [B, N', D]
    rope = None
    if st.rope is not None:
        rope = tuple(r.view(g, n, -1)[idx].reshape(idx.numel() * n, -1) for r in st.rope)
    lora = st.adaln_lora[:, idx] if st.adaln_lora is not None else None
    known = st.known.view(b, g, n)[:, idx].reshape(b, -1)
    return StreamTokens(tokens, st.emb[:, idx], lora, rope, known, st.context, st.layout)


def scatter_groups(full: torch.Tensor, idx: torch.Tensor, part: torch.Tensor, st: StreamTokens) -> torch.Tensor:
    """Put the tokens of groups ``idx`` (``part`` [B, N', D]) back into ``full`` [B, N, D]."""
    b, n_tok, d = full.shape
    g = st.emb.shape[1]
    out = full.view(b, g, n_tok // g, d).clone()
    out[:, idx] = part.view(b, idx.numel(), n_tok // g, d)
    return out.view(b, n_tok, d)


def run_blocks(block_lists: Sequence[nn.ModuleList], streams: Sequence[StreamTokens],
               mask: torch.Tensor | None = None, *, past_kv: list | None = None, return_kv: bool = False):
    """Run the streams' blocks layer by layer with one joint attention per layer.

    Args:
        block_lists: the blocks each stream uses (all of the same depth).
        streams: the embedded tokens of each stream.
        mask: optional boolean attention mask over the concatenated tokens (keys: past first).
        past_kv: per layer ``(k, v)`` of tokens computed earlier (e.g. cached known tokens) that
            the queries also attend to.
        return_kv: also return this call's per-layer ``(k, v)``.

    Returns:
        the output tokens of each stream (and the per-layer keys/values if ``return_kv``).
    """
    depth = len(block_lists[0])
    if any(len(b) != depth for b in block_lists):
        raise ValueError(f"joined streams must have equal depth, got {[len(b) for b in block_lists]}")
    xs = [s.tokens for s in streams]
    sizes = [x.shape[1] for x in xs]
    kv = []
    for layer in range(depth):
        parts = [blocks[layer].attention_inputs(x, s.emb, s.adaln_lora, s.rope)
                 for blocks, x, s in zip(block_lists, xs, streams)]
        q, k, v = (torch.cat([p[i] for p in parts], dim=2) for i in range(3))  # [B, H, sum N, hd]
        if return_kv:
            kv.append((k, v))
        if past_kv is not None:
            k = torch.cat([past_kv[layer][0], k], dim=2)
            v = torch.cat([past_kv[layer][1], v], dim=2)
        o = attention(q, k, v, mask)  # SDPA, or matmul attention for short bf16 sequences on CPU
        outs = o.split(sizes, dim=2)
        xs = [blocks[layer].attention_output(x, o_i, p[3], s.emb, s.adaln_lora, s.context)
              for blocks, x, o_i, p, s in zip(block_lists, xs, outs, parts, streams)]
    return (xs, kv) if return_kv else xs
