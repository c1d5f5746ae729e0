"""The force-predictor stream: a light DiT over force-torque tokens (history known, future targets)."""
from __future__ import annotations

from awp_rl.modules.stream import SequenceStreamNet, StreamModule


class ForcePredictorNet(SequenceStreamNet):
    """DiT over force tokens ``[B, T_fh + T_a, 6]``: force history (known) then future force (targets)."""


class ForcePredictor(StreamModule):
    """The force predictor as a TensorDictModule: ``("force", "x"|"mask"|"t") -> ("force", "velocity")``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from awp_rl.modules.config import StreamConfig
        >>> fp = ForcePredictor(StreamConfig(dim=32, depth=1, num_heads=2, head_dim=16, in_channels=6))
        >>> td = TensorDict({("force", "x"): torch.randn(3, 10, 6), ("force", "mask"): torch.ones(3, 10),
        ...                  ("force", "t"): torch.zeros(3, 10)}, batch_size=[3])
        >>> fp(td)["force", "velocity"].shape
        torch.Size([3, 10, 6])
    """

    net_class = ForcePredictorNet
    prefix = "force"
