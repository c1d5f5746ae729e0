"""Environments: PushT (gym-pusht) with visual shifts, the MuJoCo wiping task with a wrist F/T sensor,
and their scripted experts. Names are imported on first use, so a missing extra (``pusht``,
``contact``) only matters for the env that needs it."""
from importlib import import_module

_EXPORTS = {
    "make_pusht_env": "pusht", "PushTEnv": "pusht", "get_sim_state": "pusht", "set_sim_state": "pusht",
    "make_shift": "pusht", "parse_shift": "pusht", "BackgroundTexture": "shifts", "RandomLighting": "shifts", "RandomColor": "shifts",
    "PixelShift": "shifts", "make_texture": "textures", "TEXTURE_KINDS": "textures",
    "PushTExpert": "pusht_expert", "run_expert_episode": "pusht_expert", "DEMO_SEED_OFFSET": "pusht_expert",
    "make_contact_env": "contact", "ContactWipeEnv": "contact", "ContactShift": "contact",
    "ContactExpert": "contact_expert",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f"awp_rl.envs.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'awp_rl.envs' has no attribute {name!r}")
