"""awp_rl — AdaWorldPolicy on TorchRL."""
__version__ = "0.1.0"
