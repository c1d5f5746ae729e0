"""Euler integration of the rectified-flow ODE (Cosmos-Predict2 convention).

x_t = (1 - t) x0 + t eps, v = eps - x0, t in [0, 1], t = 0 is data. Sampling starts from noise at
t = 1 and steps ``x <- x + (t_next - t) v`` down to t = 0. Only target entries (mask 0) move; known
entries are the inputs, bit for bit.
"""
from __future__ import annotations

from typing import Callable

import torch

from awp_rl._checks import is_int

Flow = dict[str, tuple[torch.Tensor, torch.Tensor]]  # name -> (x, mask); mask 1 = known


def expand_mask(mask: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Broadcast a token mask (``[B, ...]``, a prefix of ``x``'s shape) over ``x``; bool."""
    return mask.bool().view(*mask.shape, *([1] * (x.dim() - mask.dim())))


def noise_targets(flow: Flow, generator: torch.Generator | None = None) -> Flow:
    """Replace every target entry by standard normal noise (the t = 1 end of the flow)."""
    out = {}
    for name, (x, mask) in flow.items():
        # drawn where the generator lives (a CPU generator with a CUDA policy: the AdaOL hook's, the
        # protocol's planner seeds), then moved; the same numbers as before wherever the two agree
        where = x.device if generator is None else generator.device
        eps = torch.randn(x.shape, generator=generator, device=where, dtype=x.dtype).to(x.device)
        out[name] = (torch.where(expand_mask(mask, x), x, eps), mask)
    return out


@torch.no_grad()
def euler_sample(velocity: Callable[[Flow, torch.Tensor], dict[str, torch.Tensor]], flow: Flow,
                 num_steps: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Integrate from noise (t = 1) to data (t = 0) in ``num_steps`` uniform Euler steps.

    Args:
        velocity: ``f(flow, t[B]) -> {name: v}``, the model's predicted velocity.
        flow: per stream ``(x, mask)``; known entries of ``x`` are kept, targets are re-drawn as noise.
        num_steps: number of Euler steps (>= 1).
        generator: optional RNG for the initial noise.

    Returns:
        ``{name: x0}`` with known entries identical to the inputs.

    Example:
        >>> import torch
        >>> x0 = torch.tensor([[1.0, -2.0]])
        >>> def v(flow, t):  # the exact velocity towards x0 along the straight path
        ...     x, _ = flow["a"]
        ...     return {"a": (x - x0) / t.clamp_min(1e-6)[:, None]}
        >>> out = euler_sample(v, {"a": (torch.zeros(1, 2), torch.tensor([[0, 1]]))}, num_steps=4)
        >>> out["a"][0, 0].item(), out["a"][0, 1].item()
        (1.0, 0.0)
    """
    if not is_int(num_steps) or num_steps < 1:
        raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
    known = {name: (x, mask) for name, (x, mask) in flow.items()}
    state = noise_targets(flow, generator)
    b = next(iter(flow.values()))[0].shape[0]
    device = next(iter(flow.values()))[0].device
    ts = torch.linspace(1.0, 0.0, int(num_steps) + 1, device=device)
    for i in range(num_steps):
        v = velocity(state, ts[i].expand(b))
        dt = ts[i + 1] - ts[i]
        state = {name: (torch.where(expand_mask(m, x), x, x + dt * v[name].to(x.dtype)), m)
                 for name, (x, m) in state.items()}
    # copy the known tokens back from the input (they never moved; this makes it explicit)
    return {name: torch.where(expand_mask(m, x), known[name][0], x) for name, (x, m) in state.items()}
