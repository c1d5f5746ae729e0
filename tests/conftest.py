"""Shared test set-up."""
import os

# mujoco picks its GL backend at first import: headless EGL before anything imports it
os.environ.setdefault("MUJOCO_GL", "egl")
