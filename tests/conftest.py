"""Shared test set-up."""
import os

# mujoco picks its GL backend at first import: headless EGL before anything imports it
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

# tiny models: one thread is faster than two (thread start-up dominates), and steadier on a busy machine
torch.set_num_threads(1)
