"""AdaOL: the chunked mode-I actor, LoRA online adaptation as a TorchRL trainer hook, the evaluation protocol."""
from awp_rl.collectors.actor import ChunkActor, ChunkPlanner, add_init_tracker, make_chunk_actor

__all__ = ["ChunkActor", "ChunkPlanner", "add_init_tracker", "make_chunk_actor"]
