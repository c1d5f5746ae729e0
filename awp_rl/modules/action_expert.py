"""The action-expert stream: a light DiT over the action chunk (one token per step, horizon T_a)."""
from __future__ import annotations

from awp_rl.modules.stream import SequenceStreamNet, StreamModule


class ActionExpertNet(SequenceStreamNet):
    """DiT over action tokens ``[B, T_a, A]``; in mode I they are targets, in mode II known."""


class ActionExpert(StreamModule):
    """The action expert as a TensorDictModule: ``("action", "x"|"mask"|"t") -> ("action", "velocity")``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules.config import StreamConfig
        >>> ae = ActionExpert(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=2))
        >>> td = TensorDict({("action", "x"): torch.randn(3, 8, 2), ("action", "mask"): torch.zeros(3, 8),
        ...                  ("action", "t"): torch.rand(3, 8)}, batch_size=[3])
        >>> ae(td)["action", "velocity"].shape
        torch.Size([3, 8, 2])
    """

    net_class = ActionExpertNet
    prefix = "action"
