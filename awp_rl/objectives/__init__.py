"""Training objectives."""
from awp_rl.objectives.awp_loss import AWPLoss

__all__ = ["AWPLoss"]
