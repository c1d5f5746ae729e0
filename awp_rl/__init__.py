"""awp_rl — AdaWorldPolicy on TorchRL."""
import os as _os
import sys as _sys

__version__ = "0.1.0"

# MuJoCo fixes its GL backend when it is first imported, and torchrl.envs imports it: set the
# headless default here, before any submodule (awp_rl.data, .evaluation, .envs ...) pulls torchrl in.
# Linux only: mujoco refuses MUJOCO_GL=egl elsewhere (macOS, Windows), at import.
MUJOCO_IMPORTED_FIRST = "mujoco" in _sys.modules and "MUJOCO_GL" not in _os.environ
if _sys.platform.startswith("linux"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
