"""Neural building blocks, the three AWP streams, the composite policy and tokenizers."""
from awp_rl.modules.action_expert import ActionExpert, ActionExpertNet
from awp_rl.modules.config import Horizons, StreamConfig, preset
from awp_rl.modules.force_predictor import ForcePredictor, ForcePredictorNet
from awp_rl.modules.policy import AdaWorldPolicy, AWPKeys
from awp_rl.modules.sampler import euler_sample
from awp_rl.modules.tokenizers import ConvAutoencoderTokenizer, PixelPatchTokenizer, Tokenizer, make_tokenizer
from awp_rl.modules.world_model import WorldModel, WorldModelNet

__all__ = [
    "ActionExpert", "ActionExpertNet", "AdaWorldPolicy", "AWPKeys", "ConvAutoencoderTokenizer", "ForcePredictor",
    "ForcePredictorNet", "Horizons", "PixelPatchTokenizer", "StreamConfig", "Tokenizer", "WorldModel",
    "WorldModelNet", "euler_sample", "make_tokenizer", "preset",
]
