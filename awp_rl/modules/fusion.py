"""How streams exchange information, layer by layer (paper eq. 4 and its ablation baselines).

- ``mmsa`` (default): multi-modal self-attention. Each stream computes its own q, k, v (its own
  norms, projections, RoPE); the streams' q, k, v are concatenated token-wise, ONE attention runs,
  and each stream takes its slice back to its own output projection, cross-attention and MLP.
- ``cross_attention``: the primary stream (the world model) attends only to itself; every other
  stream attends to its own tokens and to the primary stream's tokens (one-way conditioning).
- ``concat``: all tokens share ONE set of blocks (the primary stream's): features are forced into a
  shared space; the other streams keep only their embedders and final layers.

Known-token caching (``known_only=True``): known tokens attend only to known tokens, so their
keys and values do not depend on the noisy targets.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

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
    if fusion == "cross_attention":
        owner = torch.cat([torch.full((n,), i, device=device) for i, n in enumerate(sizes)])
        same = owner[:, None] == owner[None, :]
        to_primary = (owner[:, None] != 0) & (owner[None, :] == 0)
        allowed = (same | to_primary)[None, None]  # [1, 1, N, N]
    if known_only:
        known = torch.cat([s.known for s in streams], dim=1)  # [B, N]
        # a known query sees known keys only; a target query sees everything
        k_mask = (~known[:, :, None]) | known[:, None, :]  # [B, N, N]
        k_mask = k_mask[:, None]
        allowed = k_mask if allowed is None else allowed & k_mask
    return allowed


def run_blocks(block_lists: Sequence[nn.ModuleList], streams: Sequence[StreamTokens],
               mask: torch.Tensor | None = None) -> list[torch.Tensor]:
    """Run the streams' blocks layer by layer with one joint attention per layer.

    Args:
        block_lists: the blocks each stream uses (all of the same depth).
        streams: the embedded tokens of each stream.
        mask: optional boolean attention mask over the concatenated tokens.

    Returns:
        the output tokens of each stream.
    """
    depth = len(block_lists[0])
    if any(len(b) != depth for b in block_lists):
        raise ValueError(f"joined streams must have equal depth, got {[len(b) for b in block_lists]}")
    xs = [s.tokens for s in streams]
    sizes = [x.shape[1] for x in xs]
    for layer in range(depth):
        parts = [blocks[layer].attention_inputs(x, s.emb, s.adaln_lora, s.rope)
                 for blocks, x, s in zip(block_lists, xs, streams)]
        if len(parts) == 1:
            q, k, v, _ = parts[0]
        else:
            q, k, v = (torch.cat([p[i] for p in parts], dim=2) for i in range(3))  # [B, H, sum N, hd]
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        outs = o.split(sizes, dim=2)
        xs = [blocks[layer].attention_output(x, o_i, p[3], s.emb, s.adaln_lora, s.context)
              for blocks, x, o_i, p, s in zip(block_lists, xs, outs, parts, streams)]
    return xs
