"""AdaOL: the chunked mode-I actor, the online transition buffer, LoRA adaptation as a TorchRL trainer
hook, and the adapt-then-frozen evaluation protocol. Names are imported on first use (the hook pulls
in ``torchrl.trainers``; the actor alone does not)."""
from importlib import import_module

_EXPORTS = {
    "ChunkActor": "actor", "ChunkPlanner": "actor", "add_init_tracker": "actor", "make_chunk_actor": "actor",
    "OnlineTransitionBuffer": "online",
    "AdaOLHook": "adaol", "AdaOLStepper": "adaol", "make_adaol_trainer": "adaol",
    "ProtocolResult": "protocol", "TrialRecord": "protocol", "run_adaol_protocol": "protocol",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f"awp_rl.collectors.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'awp_rl.collectors' has no attribute {name!r}")
